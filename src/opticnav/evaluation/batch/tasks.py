"""The work of one batch task, run on a worker: one frame of one capture.

Each worker process opens a capture once (``capture.reader.open_capture``: it lists the
folders) and keeps it for the capture's other frames; the cache is keyed by the capture's
path and fingerprint, so a long-lived worker of an external cluster never reuses a capture
that has changed since. Images are read on the worker (the captures are on storage the
workers see); only the per-frame results travel back, with a skin frame's rows of
``features.csv`` already formatted (``results_io.feature_text``): the client only joins them,
so the write of the study's last capture, which nothing overlaps, stays short.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

from opticnav.capture.reader import Capture, open_capture
from opticnav.skin.fiducials import FiducialOptions, FrameFiducials, locate_frame
from opticnav.skin.pipeline import FrameResult, SkinOptions, process_capture_frame
from opticnav.skin.results_io import feature_text

__all__ = ["SkinFrame", "skin_frame", "fiducial_frame"]


@dataclass(frozen=True, eq=False)
class SkinFrame:
    """A skin task's result: the frame's ``FrameResult`` and its rows of features.csv
    (``feature_text``: row count, text without the header)."""

    result: FrameResult
    features: tuple[int, str]

_CACHE_SIZE = 8
_CAPTURES: OrderedDict[tuple[str, str], Capture] = OrderedDict()


def _capture(root: str, key: str) -> Capture:
    k = (root, key)
    cap = _CAPTURES.get(k)
    if cap is None:
        cap = open_capture(root)
        _CAPTURES[k] = cap
        while len(_CAPTURES) > _CACHE_SIZE:
            _CAPTURES.popitem(last=False)
    else:
        _CAPTURES.move_to_end(k)
    return cap


def skin_frame(root: str, key: str, frame: int, options: SkinOptions, use_rois: bool,
               seed: int) -> SkinFrame:
    """One frame through the skin pipeline, exactly as ``process_capture`` runs it, and its
    rows of features.csv."""
    cap = _capture(root, key)
    rois = dict(cap.rois) if use_rois else None
    result = process_capture_frame(cap, frame, options=options, rois=rois, seed=seed)
    return SkinFrame(result, feature_text([result]))


def fiducial_frame(root: str, key: str, frame: int, options: FiducialOptions
                   ) -> FrameFiducials:
    """One frame through the fiducial locator, as ``locate_capture`` runs it."""
    cap = _capture(root, key)
    return locate_frame(cap.rig, cap.read_frame(frame), frame=frame, options=options)
