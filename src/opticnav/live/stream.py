"""The live stream (``opticnav stream``): track frames from live sources and send the poses to
OpenIGTLink clients (3D Slicer), with rate and latency statistics (stream.json)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.geometry.rig import Rig
from opticnav.io.atomic import write_json
from opticnav.live.igtl import IgtlSender, device_name
from opticnav.live.tracker import LiveFrame, LiveTracker
from opticnav.markers.bodies import BodyTrackingOptions, rows_from_bodies, write_bodies
from opticnav.markers.poses_io import rows_from_results, write_poses
from opticnav.markers.rigid_body import RigidBodyModel
from opticnav.markers.tracking import TrackingOptions


@dataclass(frozen=True)
class StreamOptions:
    """How ``run_stream`` serves and reports (validated)."""

    port: int = 18944
    host: str = "127.0.0.1"
    frames_space: str = "LPS"
    wait_for_client_s: float = 0.0
    linger_s: float = 0.5
    report_every_s: float = 1.0
    max_frames: int | None = None
    bodies_only: bool = False
    min_tags: int = 1

    def __post_init__(self):
        if self.max_frames is not None and self.max_frames <= 0:
            raise ValueError("StreamOptions.max_frames: must be positive")
        if not 0 <= self.port <= 65535:
            raise ValueError("StreamOptions.port: expected 0..65535")
        for f in ("wait_for_client_s", "linger_s", "report_every_s"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"StreamOptions.{f}: must be >= 0")
        if self.min_tags < 1:
            raise ValueError("StreamOptions.min_tags: must be >= 1")


def _stats(latency_s: list[float], wall_s: float, n: int) -> dict:
    lat = 1000 * np.asarray(latency_s) if latency_s else np.full(1, np.nan)
    return {"n_frames": n, "wall_s": wall_s, "fps": n / wall_s if wall_s > 0 else float("nan"),
            "latency_ms_mean": float(np.mean(lat)), "latency_ms_p95": float(np.percentile(lat, 95)),
            "latency_ms_max": float(np.max(lat))}


def run_stream(rig: Rig, specs: Mapping[str, str], *, tracking: TrackingOptions,
               options: StreamOptions = StreamOptions(),
               bodies: Sequence[RigidBodyModel] = (), tips: Mapping[str, np.ndarray] | None = None,
               out: str | Path | None = None,
               say: Callable[[str], None] = print) -> dict:
    """Stream until the sources end (or Ctrl-C); returns the statistics (stream.json).
    ``say`` gets the progress lines. With ``out``: poses.csv, bodies.csv and stream.json."""
    o = options
    live = LiveTracker.from_sources(rig, specs, max_frames=o.max_frames, tracking=tracking,
                                    bodies=list(bodies),
                                    body_options=BodyTrackingOptions(min_tags=o.min_tags),
                                    tips=dict(tips or {}))
    sender = IgtlSender(o.port, host=o.host, frames_space=o.frames_space)
    frames: list[LiveFrame] = []
    latency: list[float] = []
    sent = 0
    seen_names: set[str] = set()
    try:
        sender.start()
    except OSError as e:
        raise InputError(f"cannot open the OpenIGTLink server ({e.strerror or e})",
                         field="igtl-port") from None
    port = sender.port  # the bound one (0 asks for any free port)
    t_start = time.perf_counter()
    try:
        say(f"OpenIGTLink server on port {port}")
        if o.wait_for_client_s > 0:
            ok = sender.wait_for_client(o.wait_for_client_s)
            say("client connected" if ok else
                f"no client after {o.wait_for_client_s:g} s: streaming anyway")
        t_start = time.perf_counter()
        t_report, n_report = t_start, 0
        for lf in live:
            poses = lf.poses(markers=not o.bodies_only)
            sent += sender.send_poses(poses, timestamp=time.time())
            t_sent = time.perf_counter()
            latency.append(t_sent - lf.t_read_start_s)
            seen_names.update(device_name(k) for k in poses)
            frames.append(lf)
            n_report += 1
            if o.report_every_s > 0 and t_sent - t_report >= o.report_every_s:
                rate = n_report / (t_sent - t_report)
                say(f"frame {lf.index}: {rate:.1f} fps, latency "
                    f"{1000 * np.mean(latency[-n_report:]):.1f} ms, "
                    f"{len(lf.result.markers)} markers, {len(lf.bodies)} bodies")
                t_report, n_report = t_sent, 0
        if sender.is_connected() and o.linger_s > 0:
            time.sleep(o.linger_s)  # let the queued messages go out
    except KeyboardInterrupt:
        say("interrupted")
    finally:
        wall = time.perf_counter() - t_start
        sender.close()
        live.close()
    stats = _stats(latency, wall, len(frames))
    stats.update({"messages_sent": sent, "devices": sorted(seen_names),
                  "igtl_port": port})
    if out is not None:
        out = Path(out)
        write_poses(out / "poses.csv", rows_from_results(lf.result for lf in frames))
        write_bodies(out / "bodies.csv", [r for lf in frames
                                         for r in rows_from_bodies(lf.index, lf.bodies)])
        write_json(out / "stream.json", stats)
    return stats
