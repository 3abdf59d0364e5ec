"""Regions of interest: ``CAPTURE/rois.json`` (``shared/capture-format.md``).

The file maps camera names to lists of pixel boxes ``[x, y, w, h]`` in the raw
(distorted) image: ``{"cam1": [[x, y, w, h], ...], "cam2": [...]}``. Where a camera
is absent (or its list is empty) the whole image is used.

Boxes are validated (known camera, 4 finite numbers, positive ``w`` and ``h``),
rounded outwards to whole pixels and clipped to the image. A box partly outside
the image is clipped; a box wholly outside is an ``InputError`` naming
``rois.json`` and the camera.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError

ROIS_FILE = "rois.json"


@dataclass(frozen=True)
class Roi:
    """A box of whole pixels: columns ``x .. x+w-1``, rows ``y .. y+h-1``."""

    x: int
    y: int
    w: int
    h: int

    @property
    def slices(self) -> tuple[slice, slice]:
        """``image[roi.slices]`` is the box's (rows, columns) crop."""
        return (slice(self.y, self.y + self.h), slice(self.x, self.x + self.w))

    def as_list(self) -> list[int]:
        return [self.x, self.y, self.w, self.h]

    @staticmethod
    def whole(size: tuple[int, int]) -> Roi:
        """The whole image of ``size = (width, height)``."""
        return Roi(0, 0, int(size[0]), int(size[1]))


def _is_number(v) -> bool:
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def _shown(value, limit: int = 60) -> str:
    """``repr`` of a value for a message, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def clip_box(box, size: tuple[int, int]) -> Roi | None:
    """Round ``[x, y, w, h]`` outwards to whole pixels and clip to ``size = (width, height)``.

    Returns ``None`` when nothing of the box lies inside the image.
    """
    x, y, w, h = (float(v) for v in box)
    width, height = size
    x0 = max(0, math.floor(x))
    y0 = max(0, math.floor(y))
    # x + w may overflow to inf (x = w = 1e308): clip before rounding
    x1 = min(int(width), math.ceil(min(x + w, float(width))))
    y1 = min(int(height), math.ceil(min(y + h, float(height))))
    if x1 <= x0 or y1 <= y0:
        return None
    return Roi(x0, y0, x1 - x0, y1 - y0)


def parse_rois(obj, *, path: str | Path, cameras: Iterable[str],
               sizes: Mapping[str, tuple[int, int] | None]) -> dict[str, tuple[Roi, ...]]:
    """Validate a decoded ``rois.json`` object; return ``camera -> boxes`` (non-empty only).

    ``sizes`` gives each camera's ``(width, height)`` for clipping; a camera whose
    size is unknown (``None``) keeps its rounded boxes unclipped (only their form
    is checked).
    """
    cameras = list(cameras)
    if not isinstance(obj, dict):
        raise InputError('expected an object {"camera": [[x, y, w, h], ...]}', path=path)
    out: dict[str, tuple[Roi, ...]] = {}
    for cam, boxes in obj.items():
        if cam not in cameras:
            raise InputError(f"unknown camera {_shown(cam)} (cameras: {', '.join(cameras)})",
                             path=path, field=_shown(cam)[1:-1] if len(cam) > 60 else cam)
        if not isinstance(boxes, list):
            raise InputError("expected a list of [x, y, w, h] boxes", path=path, field=cam)
        rois = []
        for i, box in enumerate(boxes):
            where = f"{cam}[{i}]"
            if not (isinstance(box, list) and len(box) == 4 and all(map(_is_number, box))):
                raise InputError("expected a box [x, y, w, h] of 4 finite numbers, got "
                                 f"{_shown(box)}", path=path, field=where)
            if not (box[2] > 0 and box[3] > 0):
                raise InputError(f"box {_shown(box)}: width and height must be positive",
                                 path=path, field=where)
            size = sizes.get(cam)
            # Unknown size: clip at the top-left only.
            roi = clip_box(box, size if size is not None else (2**31 - 1, 2**31 - 1))
            if roi is None:
                shape = "image" if size is None else f"{size[0]}x{size[1]} image"
                raise InputError(f"box {_shown(box)} of camera {cam!r} lies wholly outside the "
                                 f"{shape}", path=path, field=where)
            rois.append(roi)
        if rois:
            out[cam] = tuple(rois)
    return out


def load_rois(path: str | Path, *, cameras: Iterable[str],
              sizes: Mapping[str, tuple[int, int] | None]) -> dict[str, tuple[Roi, ...]]:
    """Read and validate ``rois.json``; an absent file means no ROIs (``{}``)."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ({e})", path=path) from None
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})",
                         path=path) from None
    except RecursionError:
        raise InputError("not valid JSON for rois.json (nested too deeply)", path=path) from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise InputError(f"not valid JSON ({e})", path=path) from None
    return parse_rois(obj, path=path, cameras=cameras, sizes=sizes)


def roi_mask(rois: Iterable[Roi], size: tuple[int, int]) -> np.ndarray:
    """uint8 mask (H, W), 255 inside the union of ``rois`` (as OpenCV detectors take).

    No ROIs means the whole image.
    """
    width, height = size
    rois = list(rois)
    if not rois:
        return np.full((height, width), 255, np.uint8)
    mask = np.zeros((height, width), np.uint8)
    for r in rois:
        mask[r.slices] = 255
    return mask
