"""Soak: the OpenIGTLink server under a simulated 30 fps pose stream with three clients.

Run from the repository root: ``python -m benchmarks.bench_stream_soak [--duration-s 600]``
(default 10 minutes). No rendering: each frame is a set of synthetic poses of
declared tools (some hidden now and then, sent ``INVALID``), packed and broadcast
as ``opticnav stream`` does. Three clients run in this process:

- *stays*: connected from the start, reads everything;
- *rejoins*: leaves and reconnects every 2 s;
- *slow*: reads about 40 messages a second (of ~120 produced), so its queue overflows.

Targets: resident memory (the whole process, clients included) grows by at most
5 MB after the warm-up (the first 10 % of the run, at least 3 s); no exception in
any thread; per client connection sent + dropped = produced; the staying client
receives exactly what was produced, in order. ``run_soak(duration_s=...)`` is also
the short soak test (tests/live/test_soak.py).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from opticnav.geometry.rigid import Rigid3
from opticnav.live import protocol
from opticnav.live.client import IgtlClient
from opticnav.live.server import IgtlServer, ServerOptions

FPS = 30.0
TOOLS = ("Marker3", "Marker7", "Pointer", "PointerTip")
MAX_RSS_GROWTH_MB = 5.0
REJOIN_EVERY_S = 2.0


def rss_mb() -> float:
    """Resident set size of this process (Linux /proc), MB."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def synthetic_frame(i: int, t_s: float, *, header_version: int = 2) -> list[bytes]:
    """One frame's messages: every declared tool, hidden ones INVALID."""
    a = 2 * np.pi * i / 300
    msgs = []
    for k, name in enumerate(TOOLS):
        hidden = (i + 5 * k) % 37 < 3  # each tool hidden 3 frames in 37
        pose = None
        if not hidden:
            pose = Rigid3.from_rodrigues(np.array([np.pi, 0.2 * np.sin(a + k), 0.1]),
                                         np.array([60 * np.cos(a) + 20 * k, 40 * np.sin(a),
                                                   600.0])).as_matrix()
        msgs.append(protocol.transform_message(name, pose, timestamp_s=t_s,
                                               header_version=header_version))
    return msgs


@dataclass
class _Reader:
    name: str
    port: int
    read_bytes: int = 65536
    pause_s: float = 0.0
    rcvbuf: int = 0
    received: int = 0
    sessions: list[tuple[int, int]] = field(default_factory=list)  # (local port, received)
    errors: list[str] = field(default_factory=list)
    local_port: int = 0

    def _session(self, stop: threading.Event, until_s: float | None) -> IgtlClient:
        c = IgtlClient(port=self.port, recv_buffer_bytes=self.rcvbuf).connect()
        local = c.sock.getsockname()[1]
        self.local_port = local
        n = 0
        while not stop.is_set() and (until_s is None or time.monotonic() < until_s):
            got = c.receive(1 if self.pause_s else None, timeout_s=0.05,
                            max_bytes=self.read_bytes)
            n += self._count(got)
            if c.closed:
                break
            if self.pause_s:
                time.sleep(self.pause_s)
        self.sessions.append((local, n))
        return c

    def _count(self, got) -> int:
        for m in got:
            if not m.crc_ok or m.type != "TRANSFORM":
                self.errors.append(f"{self.name}: bad message {m.type} crc={m.crc_ok}")
        self.received += len(got)
        return len(got)

    def drain(self, c: IgtlClient) -> None:
        """After the server closed: read what is left in the socket buffers."""
        n = 0
        while not c.closed:
            n += self._count(c.receive(timeout_s=1.0))
        local, before = self.sessions[-1]
        self.sessions[-1] = (local, before + n)
        c.close()


def run_soak(duration_s: float = 600.0, *, fps: float = FPS, report_every_s: float = 0.0,
             out=sys.stdout) -> dict:
    """Run the soak; returns the figures (see the module docstring)."""
    opts = ServerOptions(port=0, closed_history=4096)  # default queue: 256 messages
    errors: list[str] = []
    srv = IgtlServer(opts).start()
    stays = _Reader("stays", srv.port)
    rejoins = _Reader("rejoins", srv.port)
    slow = _Reader("slow", srv.port, read_bytes=512, pause_s=0.1, rcvbuf=4096)
    stop = threading.Event()
    kept: dict[str, IgtlClient] = {}

    def guard(name, fn):
        def run():
            try:
                fn()
            except BaseException as e:  # noqa: B036 - every failure is a soak failure
                errors.append(f"{name}: {type(e).__name__}: {e}")
        return threading.Thread(target=run, name=name, daemon=True)

    def stay():
        kept["stays"] = stays._session(stop, None)

    def slow_reader():
        kept["slow"] = slow._session(stop, None)

    def rejoin():
        while not stop.is_set():
            rejoins._session(stop, time.monotonic() + REJOIN_EVERY_S).close()

    threads = [guard("stays", stay), guard("slow", slow_reader), guard("rejoins", rejoin)]
    for t in threads:
        t.start()
    srv.wait_for_clients(3, 5.0)
    warmup_s = max(3.0, 0.1 * duration_s)
    n_frames = int(round(duration_s * fps))
    rss_warm = None
    rss_samples: list[tuple[float, float]] = []
    late_frames = 0
    t0 = time.monotonic()
    next_sample = 0.0
    next_report = report_every_s
    try:
        for i in range(n_frames):
            due = t0 + i / fps
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -1 / fps:
                late_frames += 1
            srv.broadcast(synthetic_frame(i, time.time()))
            el = time.monotonic() - t0
            if el >= next_sample:
                rss = rss_mb()
                rss_samples.append((el, rss))
                if rss_warm is None and el >= warmup_s:
                    rss_warm = rss
                next_sample += 1.0
            if report_every_s and el >= next_report:
                print(f"  {el:6.0f} s: rss {rss_samples[-1][1]:.1f} MB, "
                      f"{srv.stats().connections} connections", file=out, flush=True)
                next_report += report_every_s
    except BaseException as e:
        errors.append(f"producer: {type(e).__name__}: {e}")
    produced_total = len(TOOLS) * n_frames
    # the clients still read: let the staying one's queue empty before they stop
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        peer = f"127.0.0.1:{stays.local_port}"
        if all(c.sent == c.produced for c in srv.stats().clients if c.peer == peer):
            break
        time.sleep(0.01)
    stop.set()
    for t in threads:
        t.join(10.0)
    stats_before_close = srv.stats()
    srv.close()
    for name, reader in (("stays", stays), ("slow", slow)):
        if name in kept:
            reader.drain(kept[name])
    st = srv.stats()
    if srv._error is not None:
        errors.append(f"server thread: {srv._error!r}")
    sessions = {c.peer: c for c in st.closed}
    balance_ok = all(c.produced == c.sent + c.dropped for c in sessions.values())
    by_port = {int(peer.rsplit(":", 1)[1]): c for peer, c in sessions.items()}

    def server_side(reader):
        return [by_port.get(local) for local, _ in reader.sessions]

    stay_srv = server_side(stays)
    slow_srv = server_side(slow)
    rej_srv = [c for c in server_side(rejoins) if c is not None]
    rss_end = rss_samples[-1][1] if rss_samples else float("nan")
    after = [r for el, r in rss_samples if el >= warmup_s]
    growth = (max(after) - rss_warm) if (after and rss_warm is not None) else float("nan")
    res = {
        "duration_s": duration_s, "frames": n_frames, "late_frames": late_frames,
        "produced_total": produced_total,
        "rss_warm_mb": rss_warm, "rss_end_mb": rss_end, "rss_growth_mb": growth,
        "connections": st.connections, "refused": st.refused,
        "stays": {"produced": stay_srv[0].produced if stay_srv[0] else None,
                  "sent": stay_srv[0].sent if stay_srv[0] else None,
                  "dropped": stay_srv[0].dropped if stay_srv[0] else None,
                  "received": stays.received},
        "slow": {"produced": slow_srv[0].produced if slow_srv[0] else None,
                 "sent": slow_srv[0].sent if slow_srv[0] else None,
                 "dropped": slow_srv[0].dropped if slow_srv[0] else None,
                 "received": slow.received},
        "rejoins": {"sessions": len(rejoins.sessions), "matched": len(rej_srv),
                    "produced": sum(c.produced for c in rej_srv),
                    "sent": sum(c.sent for c in rej_srv),
                    "dropped": sum(c.dropped for c in rej_srv)},
        "balance_ok": balance_ok,
        "connected_during_run": len(stats_before_close.clients),
        "errors": errors + stays.errors + slow.errors + rejoins.errors,
    }
    res["ok"] = bool(
        not res["errors"] and balance_ok and growth <= MAX_RSS_GROWTH_MB
        and stay_srv[0] is not None and slow_srv[0] is not None
        and len(rej_srv) == len(rejoins.sessions)
        and stay_srv[0].produced == produced_total and stay_srv[0].dropped == 0
        and stays.received == produced_total and slow.received == slow_srv[0].sent)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=600.0)
    args = ap.parse_args(argv if argv is not None else [])
    print(f"soak: {args.duration_s:.0f} s at {FPS:g} fps, {len(TOOLS)} tools, 3 clients "
          f"(stays / rejoins every {REJOIN_EVERY_S:g} s / slow), pid {os.getpid()}, "
          f"{socket.gethostname()}", flush=True)
    r = run_soak(args.duration_s, report_every_s=60.0)
    s, w, j = r["stays"], r["slow"], r["rejoins"]
    print(f"frames {r['frames']} ({r['late_frames']} late), {r['produced_total']} messages "
          f"produced; {r['connections']} connections, {r['refused']} refused")
    print(f"stays:   produced {s['produced']}, sent {s['sent']}, dropped {s['dropped']}, "
          f"received {s['received']}")
    print(f"slow:    produced {w['produced']}, sent {w['sent']}, dropped {w['dropped']}, "
          f"received {w['received']}")
    print(f"rejoins: {j['sessions']} sessions, produced {j['produced']}, sent {j['sent']}, "
          f"dropped {j['dropped']}")
    print(f"sent + dropped = produced for every connection: {r['balance_ok']}")
    print(f"RSS {r['rss_warm_mb']:.1f} MB after warm-up -> {r['rss_end_mb']:.1f} MB at the end; "
          f"growth {r['rss_growth_mb']:.2f} MB (target <= {MAX_RSS_GROWTH_MB:g})")
    print(f"errors: {r['errors'] or 'none'}")
    print("soak target " + ("met" if r["ok"] else "MISSED"))
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
