"""IgtlServer on loopback: several clients, bounded queues, faults closed alone."""

from __future__ import annotations

import errno
import socket
import struct
import threading
import time

import numpy as np
import pytest

from opticnav.live import protocol as p
from opticnav.live.client import IgtlClient
from opticnav.live.server import IgtlServer, ServerOptions

T0 = 1_797_000_000.0


def numbered(i: int, device: str = "Tool", version: int = 2) -> bytes:
    """A TRANSFORM whose x translation is its sequence number (exact in float32)."""
    M = np.eye(4)
    M[0, 3] = float(i)
    return p.transform_message(device, M, timestamp_s=T0 + i / 30, header_version=version)


def number_of(m: p.Message) -> int:
    return int(p.decode_transform(m.content)[0, 3])


class Collector(threading.Thread):
    """Reads a connected client until ``n`` messages or ``stop`` (a background reader)."""

    def __init__(self, client: IgtlClient, n: int | None = None, timeout_s: float = 10.0):
        super().__init__(daemon=True)
        self.client, self.n, self.timeout_s = client, n, timeout_s
        self.messages: list[p.Message] = []
        self.stop = False

    def run(self):
        deadline = time.monotonic() + self.timeout_s
        while not self.stop and not self.client.closed and time.monotonic() < deadline:
            if self.n is not None and len(self.messages) >= self.n:
                return
            self.messages += self.client.receive(timeout_s=0.05)


@pytest.fixture
def server():
    srv = IgtlServer(ServerOptions(port=0))
    srv.start()
    yield srv
    srv.close()


def client_stats(srv: IgtlServer, cid: int):
    st = srv.stats()
    for c in st.clients + st.closed:
        if c.id == cid:
            return c
    raise KeyError(cid)


def test_two_clients_served_while_a_third_comes_and_goes(server, capfd):
    a, b = IgtlClient(port=server.port).connect(), IgtlClient(port=server.port).connect()
    assert server.wait_for_clients(2)
    n_frames, per_frame = 300, 3
    ca, cb = Collector(a, n_frames * per_frame), Collector(b, n_frames * per_frame)
    ca.start()
    cb.start()
    stop = threading.Event()
    visits = []

    def come_and_go():
        while not stop.is_set():
            with IgtlClient(port=server.port) as c:
                visits.append(len(c.receive(timeout_s=0.03)))
            time.sleep(0.01)

    t = threading.Thread(target=come_and_go, daemon=True)
    t.start()
    for f in range(n_frames):
        server.broadcast([numbered(f * per_frame + k, f"Tool{k}") for k in range(per_frame)])
        time.sleep(0.002)
    stop.set()
    t.join()
    assert server.flush(5.0)
    ca.join()
    cb.join()
    for col in (ca, cb):
        assert [number_of(m) for m in col.messages] == list(range(n_frames * per_frame))
        assert [m.device for m in col.messages[:3]] == ["Tool0", "Tool1", "Tool2"]
        assert all(m.metadata == {"TransformStatus": "OK"} and m.crc_ok for m in col.messages)
    st = server.stats()
    assert len(visits) >= 5 and sum(visits) > 0
    assert st.connections == 2 + len(visits)
    for c in st.clients:
        assert c.produced == c.sent == n_frames * per_frame and c.dropped == 0
    assert all(c.produced == c.sent + c.dropped
               and c.closed_reason in ("disconnected", "reset by peer") for c in st.closed)
    assert st.closed_by_fault == 0
    a.close()
    b.close()
    assert "Traceback" not in capfd.readouterr().err


def test_slow_client_loses_its_oldest_messages_only(capfd):
    opts = ServerOptions(port=0, queue_messages=64, send_buffer_bytes=8192)
    with IgtlServer(opts) as srv:
        slow = IgtlClient(port=srv.port, recv_buffer_bytes=4096).connect()
        fast = IgtlClient(port=srv.port).connect()
        assert srv.wait_for_clients(2)
        n = 3000
        cf = Collector(fast, n)
        cf.start()
        msgs = [numbered(j) for j in range(n)]
        for i in range(0, n, 10):
            srv.broadcast(msgs[i:i + 10])
            time.sleep(0.002)
        cf.join()
        assert [number_of(m) for m in cf.messages] == list(range(n))
        # now the slow one reads what it was given: an increasing subsequence ending
        # with the newest message, and exactly what the server counts as sent
        got = []
        while True:
            batch = slow.receive(timeout_s=0.3)
            if not batch:
                break
            got += batch
        nums = [number_of(m) for m in got]
        st = {c.peer: c for c in srv.stats().clients}
        s = st[f"127.0.0.1:{slow.sock.getsockname()[1]}"]
        f = st[f"127.0.0.1:{fast.sock.getsockname()[1]}"]
        assert f.sent == n and f.dropped == 0
        assert s.produced == n and s.sent + s.dropped == n and s.dropped > 0
        assert len(nums) == s.sent
        assert nums == sorted(set(nums)) and nums[-1] == n - 1
        # the lost ones are the oldest queued: what arrived is a prefix (in the socket
        # buffers before the queue overflowed) and the newest queue-full
        gaps = np.flatnonzero(np.diff(nums) > 1)
        assert len(gaps) == 1 and nums[gaps[0] + 1:] == list(range(nums[gaps[0] + 1], n))
        slow.close()
        fast.close()
    assert "Traceback" not in capfd.readouterr().err


def test_faulty_clients_are_closed_alone(capfd):
    server = IgtlServer(ServerOptions(port=0, max_clients=8)).start()
    good = IgtlClient(port=server.port).connect()
    assert server.wait_for_clients(1)
    col = Collector(good, 20)
    col.start()

    def raw(data: bytes, *, linger_reset: bool = False):
        s = socket.create_connection(("127.0.0.1", server.port))
        if data:
            s.sendall(data)
        if linger_reset:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        return s

    header = p.transform_message("X", np.eye(4), timestamp_s=1.0, header_version=1)[:58]
    absurd = struct.pack(">H12s20sQQQ", 1, b"IMAGE", b"cam", 0, 2**40, 0)
    socks = [raw(b"GET /index.html HTTP/1.1\r\nHost: x\r\n\r\n" + bytes(40)),  # not IGTL
             raw(absurd),                                                     # absurd body
             raw(header + b"\x00" * 10),                                      # cut mid-body
             raw(b"", linger_reset=True)]                                     # reset
    deadline = time.monotonic() + 5
    while server.stats().connections < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    for s in socks:
        s.close()
    deadline = time.monotonic() + 5
    while len(server.stats().closed) < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    for i in range(20):
        server.broadcast([numbered(i)])
    col.join()
    assert [number_of(m) for m in col.messages] == list(range(20))
    st = server.stats()
    reasons = sorted(c.closed_reason for c in st.closed)
    assert len(reasons) == 4, st
    assert sum(r.startswith("garbage: unknown header version") for r in reasons) == 1
    assert sum(r.startswith("garbage: body of 1099511627776 bytes") for r in reasons) == 1
    assert sum(r in ("disconnected", "reset by peer") for r in reasons) == 2
    assert st.closed_by_fault == 2 and [c.id for c in st.clients] == [1] and st.refused == 0
    good.close()
    server.close()
    assert "Traceback" not in capfd.readouterr().err


def test_connections_beyond_max_clients_are_refused_cleanly():
    with IgtlServer(ServerOptions(port=0, max_clients=2)) as srv:
        a, b = IgtlClient(port=srv.port).connect(), IgtlClient(port=srv.port).connect()
        assert srv.wait_for_clients(2)
        c = IgtlClient(port=srv.port).connect()
        got = c.receive(timeout_s=2.0)
        assert c.closed and [m.type for m in got] == ["STATUS"]
        assert p.decode_status(got[0].content).code == p.STATUS_BUSY
        srv.broadcast([numbered(1)])
        assert [number_of(m) for m in a.receive(1)] == [1]
        assert [number_of(m) for m in b.receive(1)] == [1]
        a.close()
        deadline = time.monotonic() + 5
        while srv.n_clients > 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        d = IgtlClient(port=srv.port).connect()
        assert srv.wait_for_clients(2)
        srv.broadcast([numbered(2)])
        assert [number_of(m) for m in d.receive(1)] == [2]
        st = srv.stats()
        assert st.refused == 1 and st.connections == 3
        for x in (b, c, d):
            x.close()


def test_messages_from_clients_are_answered_or_ignored(server):
    with IgtlClient(port=server.port) as c:
        assert server.wait_for_clients(1)
        c.send(p.pack_message("GET_STATUS", "Q", b"", timestamp_s=1.0))
        c.send(p.pack_message("GET_CAPABIL", "", b"", timestamp_s=1.0, header_version=1))
        c.send(p.transform_message("SlicerTool", np.eye(4), timestamp_s=1.0))
        bad = bytearray(p.pack_message("STRING", "s", b"\x00\x03\x00\x02hi", timestamp_s=1.0,
                                       header_version=1))
        bad[-1] ^= 0xFF
        c.send(bytes(bad))
        c.send(p.pack_message("IMAGE", "big", bytes(200_000), timestamp_s=1.0, header_version=1))
        got = c.receive(2, timeout_s=2.0)
        assert [m.type for m in got] == ["STATUS", "CAPABILITY"]
        assert got[0].device == "Q" and p.decode_status(got[0].content).code == p.STATUS_OK
        assert "TRANSFORM" in p.decode_capability(got[1].content)
        deadline = time.monotonic() + 5
        while server.stats().clients[0].received < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        s = server.stats().clients[0]
        assert (s.received, s.ignored, s.crc_errors) == (5, 2, 1)
        server.broadcast([numbered(9)])
        assert [number_of(m) for m in c.receive(1)] == [9]


def test_port_in_use_and_bind_address(server):
    assert server.address == ("127.0.0.1", server.port)
    other = IgtlServer(ServerOptions(port=server.port))
    with pytest.raises(OSError) as e:
        other.start()
    assert e.value.errno == errno.EADDRINUSE
    assert not other.running
    with IgtlServer(ServerOptions(host="0.0.0.0", port=0)) as any_if:
        assert any_if.address[0] == "0.0.0.0"
    with pytest.raises(ValueError, match="neither an address nor a network interface"):
        IgtlServer(ServerOptions(host="no-such-iface-xyz", port=0)).start()


def test_disconnect_drops_what_was_queued_and_counts_it(server):
    c = IgtlClient(port=server.port, recv_buffer_bytes=4096).connect()
    assert server.wait_for_clients(1)
    for i in range(2000):  # more than the socket buffers hold: some stay queued
        server.broadcast([numbered(i)])
    c.close()
    deadline = time.monotonic() + 5
    while not server.stats().closed and time.monotonic() < deadline:
        server.broadcast([numbered(0)])
        time.sleep(0.01)
    (s,) = server.stats().closed
    assert s.dropped > 0 and s.sent + s.dropped == s.produced


def test_options_and_life_cycle_errors():
    with pytest.raises(ValueError, match="max_clients"):
        ServerOptions(max_clients=0)
    with pytest.raises(ValueError, match="port"):
        ServerOptions(port=70000)
    with pytest.raises(ValueError, match="header_version"):
        ServerOptions(header_version=3)
    with pytest.raises(ValueError, match="queue_messages"):
        ServerOptions(queue_messages=0)
    srv = IgtlServer(ServerOptions(port=0))
    with pytest.raises(RuntimeError, match="not started"):
        srv.broadcast([numbered(0)])
    srv.start()
    srv.close()
    srv.close()  # idempotent
    assert not srv.running
