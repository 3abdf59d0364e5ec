"""Blur rejection of calibration views, relative to the board's squares and to the other views.

The measure of a view is its board's *edge width* ``e`` (px, the 10-90 % rise of a
black-to-white edge, ``detection.edge_width_px``) divided by the board's *square size*
``s`` in that view (px: the median image distance of corners one square apart,
``square_size_px``): ``b = e / s``, the share of a square that an edge takes to rise.
It does not depend on the image's size or the board's distance: OpenCV's 640 x 480
stereo sample measures b = 0.05-0.10 (e = 2.5-3.5 px on 32-46 px squares), the same
images upscaled 2.25x to an endoscope's 1920 x 1080 measure b = 0.05-0.09 (e = 4.7-7.3
px, which a fixed 4 px limit would reject in full), and a Gaussian blur of sigma 3 px
on top gives b = 0.09-0.14.

Rules, per camera:

1. **Relative to the set** (``blur_relative_factor`` k, default 1.6): a view is rejected
   when its ``b`` exceeds both k x the median ``b`` of the camera's measured views and
   the floor ``blur_floor_frac`` (default 0.15: an edge that rises within 15 % of a
   square is sharp enough for the X-junction fit whatever the others are; the
   unreliable measure of ChArUco boards, whose markers cross the sampled profiles,
   reaches 0.11 on sharp views). Motion-blurred or defocused views
   among sharp ones go; a set that is blurred as a whole keeps its views, since the
   median cannot exceed itself.
2. **Absolute** (``max_edge_width_frac``, default 0.25: the edge takes a quarter of a
   square): views above it are *named in a warning and kept*, unless
   ``strict_blur``, which rejects them too.
3. **Never the whole set**, unless ``strict_blur``: when the rejections of rule 1 would
   leave fewer than ``min_views`` views, the least blurred of the rejected views are
   kept until ``min_views`` are (named in a warning). Under ``strict_blur`` the
   calibration then fails with an ``InputError`` naming the camera and the views.

Views whose edge width could not be measured (partial ChArUco views) are kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from opticnav.calib.detection import Detection


def square_size_px(det: Detection) -> float:
    """Median image distance (px) of the corner pairs of ``det`` that are one square apart
    on the board (the smallest non-zero object distance); NaN with fewer than 2 corners."""
    obj = det.object_points
    img = det.image_points
    if len(obj) < 2:
        return float("nan")
    d_obj = np.linalg.norm(obj[:, None, :] - obj[None, :, :], axis=2)
    iu = np.triu_indices(len(obj), 1)
    dd = d_obj[iu]
    step = dd[dd > 1e-9].min()
    near = np.abs(dd - step) <= 1e-3 * step
    d_img = np.linalg.norm(img[iu[0][near]] - img[iu[1][near]], axis=1)
    return float(np.median(d_img))


@dataclass(frozen=True)
class BlurDecision:
    """The blur measures and decisions of one camera's views (frame indices)."""

    edge_width_frac: dict[int, float]  # frame -> b (NaN: not measured)
    rejected: frozenset[int]           # dropped from the calibration
    blurred_kept: tuple[int, ...]      # above the absolute limit or rescued, but kept
    limit_frac: float | None           # the relative limit used (k x median, >= floor)
    warnings: tuple[str, ...]


def decide_blur(views: Sequence[Detection | None], *, camera: str,
                frame_ids: Sequence, relative_factor: float | None, floor_frac: float,
                max_frac: float | None, strict: bool, min_views: int) -> BlurDecision:
    """Apply the module's rules to one camera's views (None = board not found)."""
    b = {}
    for f, d in enumerate(views):
        if d is None:
            continue
        s = square_size_px(d)
        b[f] = float(d.sharpness_px / s) if np.isfinite(d.sharpness_px) and s > 0 \
            else float("nan")
    measured = {f: v for f, v in b.items() if np.isfinite(v)}
    warnings = []
    rejected: set[int] = set()
    limit = None

    def names(frames):
        return ", ".join(f"{frame_ids[f]} ({100 * b[f]:.0f} %)" for f in sorted(frames))

    if relative_factor is not None and measured:
        limit = max(relative_factor * float(np.median(list(measured.values()))), floor_frac)
        rejected = {f for f, v in measured.items() if v > limit}
    over = {f for f, v in measured.items() if max_frac is not None and v > max_frac}
    if strict:
        rejected |= over
    n_found = len(b)
    kept_blurred: set[int] = set()
    if rejected and n_found - len(rejected) < min_views:
        if strict:
            return BlurDecision(b, frozenset(rejected), (), limit, tuple(warnings))
        # never reject the whole set: keep the least blurred of the rejected views
        need = min(min_views, n_found) - (n_found - len(rejected))
        rescue = sorted(rejected, key=lambda f: b[f])[:need]
        rejected -= set(rescue)
        kept_blurred |= set(rescue)
        warnings.append(
            f"camera '{camera}': views {names(rescue)} are blurred relative to the others "
            f"(edge width over square size above {100 * limit:.0f} %) but kept, since "
            f"rejecting them would leave fewer than {min_views} views")
    if rejected:
        warnings.append(f"camera '{camera}': rejected as blurred (edge width over square "
                        f"size; limit {100 * (limit or 0):.0f} % or "
                        f"{100 * (max_frac or 0):.0f} % strict): views {names(rejected)}")
    soft = sorted(over - rejected)
    if soft:
        kept_blurred |= set(soft)
        warnings.append(
            f"camera '{camera}': views {names(soft)} are blurred (edges rise over more than "
            f"{100 * max_frac:.0f} % of a square) and kept; corner accuracy suffers (refocus, "
            "more light, shorter exposure; or --strict-blur to reject them)")
    return BlurDecision(b, frozenset(rejected), tuple(sorted(kept_blurred)), limit,
                        tuple(warnings))
