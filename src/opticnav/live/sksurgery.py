"""SciKit-Surgery's tracker interface over opticnav poses, without depending on scikit-surgery.

``SksTracker``: a tracker with the interface of sksurgerycore's
``SKSBaseTracker`` (duck-typed, no import): ``start_tracking()``,
``stop_tracking()``, ``get_frame()`` returning ``(port_handles, time_stamps,
frame_numbers, tracking, tracking_quality)``, ``get_tool_descriptions()`` and
``close()``, wrapping an opticnav pose source.
SciKit-Surgery's calibration files are ``opticnav.calib.export``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from opticnav.geometry.rigid import Rigid3

PoseFrame = Mapping[int | str, Rigid3 | np.ndarray]
PoseSource = Callable[[], PoseFrame | None] | Iterable[PoseFrame]


class SksTracker:
    """SciKit-Surgery tracker (``SKSBaseTracker`` interface, duck-typed) over opticnav poses.

    ``source``: a callable returning the current frame's ``{marker_id: world_from_marker}``
    (``Rigid3`` or 4x4, mm; ``None`` or ``{}`` when nothing is seen), or an iterable
    yielding such dicts (a replay: after its end every tool is reported unseen and
    ``exhausted`` is True).

    ``get_frame()`` follows ``SKSBaseTracker.get_frame``: lists, one entry per tool,
    of port handles (``str(marker_id)`` or ``port_handle(marker_id)``), timestamps
    (``clock()``, seconds), frame numbers (a counter of ``get_frame`` calls),
    tracking (4x4 float64; with ``use_quaternions`` a 1x7 ``[qw qx qy qz x y z]``)
    and quality (1.0 seen, 0.0 not seen). Tools listed in ``tools`` are always
    reported, NaN-filled with quality 0 when not seen (as scikit-surgery's ArUco
    tracker does); markers seen but not listed are appended after them.
    State machine as in scikit-surgery's trackers: ``get_frame`` before
    ``start_tracking`` is a ``ValueError``, as are starting twice or stopping
    when not tracking.
    """

    def __init__(self, source: PoseSource, *, tools: Sequence[int | str] = (),
                 port_handle: Callable[[int | str], str] = str,
                 use_quaternions: bool = False, clock: Callable[[], float] = time.time):
        if callable(source):
            self._next: Callable[[], PoseFrame | None] = source
        else:
            it: Iterator[PoseFrame] = iter(source)

            def _next() -> PoseFrame | None:
                try:
                    return next(it)
                except StopIteration:
                    self.exhausted = True
                    return None

            self._next = _next
        self.tools = list(tools)
        self.port_handle = port_handle
        self.use_quaternions = use_quaternions
        self.clock = clock
        self.exhausted = False
        self._frame_number = 0
        self._state: str | None = "ready"

    def start_tracking(self) -> None:
        if self._state != "ready":
            raise ValueError("Attempted to start tracking, when not ready")
        self._state = "tracking"

    def stop_tracking(self) -> None:
        if self._state != "tracking":
            raise ValueError("Attempted to stop tracking, when not tracking")
        self._state = "ready"

    def close(self) -> None:
        self._state = None

    def get_tool_descriptions(self) -> tuple[list[str], list[str]]:
        handles = [self.port_handle(t) for t in self.tools]
        return handles, [f"opticnav marker {t}" for t in self.tools]

    def _encode(self, pose: Rigid3 | np.ndarray | None) -> np.ndarray:
        if pose is None:
            return np.full((1, 7) if self.use_quaternions else (4, 4), np.nan)
        T = pose if isinstance(pose, Rigid3) else Rigid3.from_matrix(pose)
        if self.use_quaternions:
            return np.concatenate([T.quaternion, T.t]).reshape(1, 7)
        return T.as_matrix()

    def get_frame(self):
        """``(port_handles, time_stamps, frame_numbers, tracking, tracking_quality)``."""
        if self._state != "tracking":
            raise ValueError("Attempted to get frame, when not tracking")
        poses = dict(self._next() or {})
        now = float(self.clock())
        order = self.tools + [m for m in poses if m not in self.tools]
        handles, stamps, numbers, tracking, quality = [], [], [], [], []
        for m in order:
            pose = poses.get(m)
            handles.append(self.port_handle(m))
            stamps.append(now)
            numbers.append(self._frame_number)
            tracking.append(self._encode(pose))
            quality.append(0.0 if pose is None else 1.0)
        self._frame_number += 1
        return handles, stamps, numbers, tracking, quality
