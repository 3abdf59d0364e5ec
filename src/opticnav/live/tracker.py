"""Real-time tracking loop: frames -> Tracker -> rigid bodies (+ tips), one frame at a time.

``LiveTracker`` pulls frames from any iterable of ``SourceFrame`` (``open_sources``:
video files or live cameras, opened only when iteration starts) or of
``(index, images)`` pairs, runs the same ``Tracker`` code path as
``opticnav markers`` and fits the rigid bodies (``markers.bodies``). It is

- an iterator of ``LiveFrame`` (used by ``opticnav stream``), and
- a SciKit-Surgery tracker (``SKSBaseTracker`` interface, through ``SksTracker``):
  ``start_tracking()``, ``get_frame()`` -> ``(port_handles, time_stamps,
  frame_numbers, tracking, tracking_quality)``, ``stop_tracking()``,
  ``get_tool_descriptions()``, ``close()``; each ``get_frame()`` processes the next
  frame. Tools: the rigid bodies (port handle = name), then ``<name>Tip`` for those
  with a tip, then markers (``str(id)``) as they are seen.

Poses are world_from_marker / world_from_body (mm, the rig's frame); the tip is
reported as a frame with the body's axes and its origin at the tip
(``world_from_tip = world_from_body @ Translation(tip_body)``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.live.sksurgery import SksTracker
from opticnav.markers.bodies import BodyResult, BodyTracker, BodyTrackingOptions
from opticnav.markers.rigid_body import RigidBodyModel
from opticnav.markers.tracking import FrameResult, Tracker, TrackingOptions, marker_model_mm

TIP_SUFFIX = "Tip"


@dataclass(frozen=True, eq=False)
class LiveFrame:
    """One processed frame.

    stamps_s: per camera the source's timestamp (s; live cameras: the clock at grab);
    t_read_start_s: the loop clock when reading this frame began; read_s: grabbing and
    decoding; process_s: tracking and body fitting.
    """

    index: int
    result: FrameResult
    bodies: dict[str, BodyResult]
    stamps_s: dict[str, float]
    t_read_start_s: float
    read_s: float
    process_s: float

    def poses(self, *, markers: bool = True, bodies: bool = True,
              tips: bool = True) -> dict[int | str, Rigid3]:
        """{marker id: world_from_marker, body name: world_from_body, "<name>Tip": tip frame}."""
        out: dict[int | str, Rigid3] = {}
        if markers:
            out.update({mid: m.world_from_marker for mid, m in self.result.markers.items()})
        for name, b in self.bodies.items():
            if bodies:
                out[name] = b.world_from_body
            if tips and b.world_from_tip is not None:
                out[name + TIP_SUFFIX] = b.world_from_tip
        return out


class LiveTracker:
    """Markers and rigid bodies through a stream of frames (see the module docstring)."""

    def __init__(self, rig: Rig, frames: Iterable, *,
                 tracking: TrackingOptions | None = None,
                 bodies: Sequence[RigidBodyModel] = (),
                 body_options: BodyTrackingOptions | None = None,
                 tips: Mapping[str, np.ndarray] | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 sks_clock: Callable[[], float] = time.time):
        self.rig = rig
        self.tracker = Tracker(rig, TrackingOptions() if tracking is None else tracking)
        self.body_tracker = BodyTracker(
            rig, bodies, BodyTrackingOptions() if body_options is None else body_options,
            tips=tips)
        self.clock = clock
        self._frames = frames
        self._it: Iterator | None = None
        self.frames_processed = 0
        tools: list[int | str] = [m.name for m in self.body_tracker.models]
        tools += [n + TIP_SUFFIX for n in self.body_tracker.tips]
        self._sks = SksTracker((lf.poses() for lf in self), tools=tools, clock=sks_clock)

    @classmethod
    def from_sources(cls, rig: Rig, specs: Mapping[str, int | str], *,
                     max_frames: int | None = None, colour: bool = False,
                     **kwargs) -> LiveTracker:
        """Cameras / video files ``{"left": "0", "right": "right.mp4"}`` (opened lazily)."""
        from opticnav.capture.reader import open_sources

        return cls(rig, open_sources(specs, colour=colour, max_frames=max_frames, rig=rig),
                   **kwargs)

    # -- the loop --
    def step(self) -> LiveFrame | None:
        """Read and process the next frame; None at the end of the stream."""
        if self._it is None:
            self._it = iter(self._frames)
        t0 = self.clock()
        try:
            item = next(self._it)
        except StopIteration:
            return None
        t1 = self.clock()
        if hasattr(item, "images"):
            index, images = item.index, item.images
            stamps = dict(getattr(item, "timestamps", {}))
        else:
            index, images = item
            stamps = {}
        return self.process(index, images, stamps_s=stamps, t_read_start_s=t0,
                            read_s=t1 - t0)

    def process(self, index: int, images: Mapping[str, np.ndarray], *,
                stamps_s: Mapping[str, float] | None = None,
                t_read_start_s: float | None = None, read_s: float = 0.0) -> LiveFrame:
        """Track one frame set given by the caller (``images``: the cameras that delivered)."""
        t1 = self.clock()
        fr = self.tracker.track(index, images)
        bodies = self.body_tracker.track(fr)
        t2 = self.clock()
        self.frames_processed += 1
        t0 = t1 if t_read_start_s is None else t_read_start_s
        return LiveFrame(int(index), fr, bodies, dict(stamps_s or {}), t0, read_s, t2 - t1)

    def warm_up(self) -> None:
        """Track one synthetic frame with throw-away trackers (numba compilation, caches):
        the first live frame is then not seconds late. The frame shows the first rigid
        body's tags (or one marker) about 20 tag sides in front of the first camera."""
        from opticnav.markers.aruco import render_marker_image

        L = self.tracker.options.marker_length_mm
        models = self.body_tracker.models
        quads = ({i: c for i, c in models[0].corners_by_id.items()} if models
                 else {0: marker_model_mm(L)})
        side = max(float(np.linalg.norm(q[1] - q[0])) for q in quads.values())
        first = self.rig.cameras[0]
        facing = Rigid3.from_rodrigues(np.array([np.pi, 0.0, 0.0]), np.array([0, 0, 20 * side]))
        world_from_scene = first.cam_from_world.inverse() @ facing
        images = {}
        for cam in self.rig.cameras:
            img = np.full((cam.height, cam.width), 255, np.uint8)
            for mid, q in quads.items():
                px = cam.project(world_from_scene.apply(q))
                inside = np.all(np.isfinite(px)) and np.all(px >= 10) and \
                    np.all(px < np.array(cam.size) - 10)
                if inside:
                    img = np.minimum(img, render_marker_image(px, cam.size, marker_id=mid,
                                                              pad_px=8))
            # a colour mask wants colour images (it then hides the grey scene: no harm)
            images[cam.name] = (img if self.tracker.options.colour_mask is None
                                else np.repeat(img[:, :, None], 3, axis=2))
        result = Tracker(self.rig, self.tracker.options).track(0, images)
        BodyTracker(self.rig, models, self.body_tracker.options,
                    tips=self.body_tracker.tips).track(result)

    def __iter__(self) -> Iterator[LiveFrame]:
        while True:
            lf = self.step()
            if lf is None:
                return
            yield lf

    # -- SciKit-Surgery tracker interface --
    @property
    def exhausted(self) -> bool:
        return self._sks.exhausted

    def start_tracking(self) -> None:
        self._sks.start_tracking()

    def stop_tracking(self) -> None:
        self._sks.stop_tracking()

    def get_frame(self):
        """Process the next frame: ``(port_handles, time_stamps, frame_numbers, tracking,
        tracking_quality)`` as ``SKSBaseTracker.get_frame``."""
        return self._sks.get_frame()

    def get_tool_descriptions(self):
        return self._sks.get_tool_descriptions()

    def close(self) -> None:
        self._sks.close()
        close = getattr(self._it, "close", None)
        if close is not None:  # a generator (SourceSet iteration): releases the cameras
            close()
