"""Markerless patient tracking: follow the reference grid's skin features frame by frame.

``PatientTracker(grid, rig)`` is the stateful shell; ``track(images, frame)`` returns a
``PatientPose``: ``world_k_from_reference`` (``x_k = R x_ref + t``, the contract's
``patient_motion.csv``), or LOST (never a pose the estimator does not trust,
``skin.rigid_motion``).

Per frame:

1. **predict**: the last trusted pose times the last frame-to-frame motion (constant
   velocity; the last pose alone after a gap; identity right after the reference frame).
2. **windows** (``skin.grid_features.detect_in_windows``): in every camera, around the
   predicted projection of each grid feature the camera saw at the reference, within
   ``search_radius_px`` plus ``radius_per_motion_px`` times the feature's predicted image
   motion since the last frame (at most ``max_search_radius_px``): the tracker's detector
   (SURF Fast-Hessian maxima at the feature's scale, or MSER regions), upright SURF
   descriptors; matched to the grid feature by descriptor (SSD, ratio test, same sign) and,
   by the window, by distance to the prediction. When fewer than ``refind_share`` of the
   features searched for are found (the prediction was off), the pass is repeated once
   around its own estimate.
3. **estimate** (``skin.rigid_motion.estimate_motion``): MSAC then the covariance-weighted
   refinement over all cameras, and the trust checks.
4. **loss and re-acquisition**: when the window pass is not trusted (or there is no
   prediction: the first frame from a grid of another recording, the frame after a LOST
   one), the whole of every image is searched (``detect_full``; descriptors matched to the
   grid's, mutual best), the motion estimated from those matches, and, if that is trusted,
   the window pass is run again around it for the final estimate. A frame where neither
   is trusted is LOST; the next frame re-acquires.

Occlusion needs nothing special: hidden features are not found (or found wrong and
rejected as outliers), the pose comes from the visible ones, and the trust checks (inliers,
spread, uncertainty) decide whether what is visible suffices.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.skin.grid_features import (
    FeatureOptions,
    detect_full,
    detect_in_windows,
    match_descriptors,
    match_windows,
)
from opticnav.skin.reference_grid import ReferenceGrid
from opticnav.skin.rigid_motion import (
    STATUS_OK,
    MotionEstimate,
    MotionOptions,
    estimate_motion,
)

__all__ = ["STAGES", "TrackingOptions", "PatientPose", "PatientTracker", "MODES"]

STAGES = ("predict", "detect", "match", "estimate", "acquire")
MODES = ("reference", "window", "acquire", "none")


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class TrackingOptions:
    """Options of the patient tracker (validated).

    features:             the detector (its ``detector`` must be the grid's).
    motion:               estimation and trust bounds (``MotionOptions``).
    search_radius_px:     window radius around a predicted feature.
    radius_per_motion_px: added per pixel of the feature's predicted image motion.
    max_search_radius_px: cap of the window radius.
    refind_share:         a window pass that found fewer than this share of the features
                          it searched for is repeated once around its estimate.
    reacquire:            search the whole frame when the window pass is not trusted.
    """

    features: FeatureOptions = field(default_factory=FeatureOptions)
    motion: MotionOptions = field(default_factory=MotionOptions)
    search_radius_px: float = 8.0
    radius_per_motion_px: float = 0.5
    max_search_radius_px: float = 40.0
    refind_share: float = 0.9
    reacquire: bool = True

    def __post_init__(self):
        if not isinstance(self.features, FeatureOptions):
            raise ValueError("TrackingOptions.features: expected FeatureOptions")
        if not isinstance(self.motion, MotionOptions):
            raise ValueError("TrackingOptions.motion: expected MotionOptions")
        for f in ("search_radius_px", "max_search_radius_px"):
            if not (_num(getattr(self, f)) and getattr(self, f) > 0):
                raise ValueError(f"TrackingOptions.{f}: expected a number > 0, got "
                                 f"{getattr(self, f)!r}")
        if not (_num(self.radius_per_motion_px) and self.radius_per_motion_px >= 0):
            raise ValueError(f"TrackingOptions.radius_per_motion_px: expected >= 0, got "
                             f"{self.radius_per_motion_px!r}")
        if self.max_search_radius_px < self.search_radius_px:
            raise ValueError("TrackingOptions.max_search_radius_px: must be >= "
                             "search_radius_px")
        if not (_num(self.refind_share) and 0 <= self.refind_share <= 1):
            raise ValueError(f"TrackingOptions.refind_share: expected in [0, 1], got "
                             f"{self.refind_share!r}")
        if not isinstance(self.reacquire, bool):
            raise ValueError("TrackingOptions.reacquire: expected a bool")


@dataclass(frozen=True, eq=False)
class PatientPose:
    """One frame's result (falsy when LOST).

    world_k_from_reference: the pose (None when LOST); inliers: features supporting it;
    found: grid features found in the frame; residual_mm / residual_px: RMS residuals of
    the inliers (3-D / reprojection); uncertainty_mm: predicted RMS error at the grid's
    target; mode: "reference" (the grid's own frame), "window" (tracked from the
    prediction), "acquire" (re-acquired by a full-frame search) or "none" (LOST);
    reason: why LOST; timings_s per stage.
    """

    frame: int
    status: str
    world_k_from_reference: Rigid3 | None
    inliers: int
    found: int
    residual_mm: float
    residual_px: float
    chi2_per_dof: float
    spread_mm: float
    uncertainty_mm: float
    mode: str
    reason: str
    timings_s: dict[str, float]

    def __bool__(self) -> bool:
        return self.status == STATUS_OK

    @staticmethod
    def from_estimate(frame: int, est: MotionEstimate, mode: str, timings: dict,
                      reason: str = "") -> PatientPose:
        return PatientPose(int(frame), est.status, est.world_k_from_reference,
                           est.n_inliers, est.found, est.residual_mm,
                           est.residual_px, est.chi2_per_dof, est.spread_mm, est.uncertainty_mm,
                           mode if est else "none", reason or est.reason, dict(timings))


class PatientTracker:
    """Tracks the patient by the reference grid (module docstring). The rig must be the
    grid's (``RigIdentity.check``: ``InputError`` naming the field otherwise)."""

    def __init__(self, grid: ReferenceGrid, rig: Rig, *, options: TrackingOptions | None = None,
                 rng: np.random.Generator | None = None, grid_path=None):
        if not isinstance(grid, ReferenceGrid):
            raise ValueError(f"grid: expected a ReferenceGrid, got {type(grid).__name__}")
        grid.rig.check(rig, path=grid_path)
        options = TrackingOptions() if options is None else options
        if not isinstance(options, TrackingOptions):
            raise ValueError("options: expected TrackingOptions")
        if options.features.detector != grid.detector:
            options = TrackingOptions(**{**options.__dict__, "features": FeatureOptions(
                **{**options.features.__dict__, "detector": grid.detector})})
        self.grid = grid
        self.rig = rig
        self.options = options
        self.cameras = [rig[n] for n in grid.rig.cameras]
        self._rng = np.random.default_rng(0) if rng is None else rng
        self._history: list[tuple[int, Rigid3]] = []  # the last two trusted poses

    # -- state ------------------------------------------------------------------------------
    def reset(self, frame: int | None = None, pose: Rigid3 | None = None) -> None:
        """Forget the motion; with ``pose``, continue from it as trusted at ``frame``."""
        self._history = [] if pose is None else [(int(frame), pose)]

    @property
    def history(self) -> tuple[tuple[int, Rigid3], ...]:
        """The last (up to two) trusted (frame, pose): what the next prediction uses."""
        return tuple(self._history)

    def restore(self, history) -> None:
        """Continue from a ``history`` (as returned by ``history``)."""
        h = [(int(f), p) for f, p in history]
        if len(h) > 2 or not all(isinstance(p, Rigid3) for _, p in h):
            raise ValueError("history: expected up to two (frame, Rigid3) pairs")
        self._history = h

    def predict(self, frame: int) -> tuple[Rigid3 | None, Rigid3 | None]:
        """(predicted pose, last trusted pose) for ``frame``; (None, None) without one."""
        if not self._history:
            return None, None
        f1, p1 = self._history[-1]
        if len(self._history) >= 2 and abs(frame - f1) == 1:
            f0, p0 = self._history[-2]
            if abs(f1 - f0) == 1 and (frame - f1) == (f1 - f0):
                return (p1 @ p0.inverse()) @ p1, p1
        return p1, p1

    def _remember(self, frame: int, pose: Rigid3) -> None:
        self._history = (self._history + [(int(frame), pose)])[-2:]

    # -- the frame's measurements -----------------------------------------------------------
    def _window_pixels(self, images, pred: Rigid3, last: Rigid3 | None, timings, *,
                       radius_px: float | None = None) -> tuple[np.ndarray, int]:
        """Per camera and grid feature, the matched pixel of the window pass around
        ``pred`` (radius ``radius_px``, else from the feature's motion since ``last``), and
        the number of features searched for (a window inside some image)."""
        g, o = self.grid, self.options
        N, C = len(g), len(self.cameras)
        px = np.full((C, N, 2), np.nan)
        searched = np.zeros(N, bool)
        Xp = pred.apply(g.points_mm)
        Xl = None if last is None else last.apply(g.points_mm)
        for ci, cam in enumerate(self.cameras):
            img = images.get(cam.name)
            if img is None:
                continue
            idx = np.flatnonzero(g.observed[ci])
            t0 = time.perf_counter()
            c = cam.project(Xp[idx])
            searched[idx[cam.in_image(np.nan_to_num(c, nan=-1e9))]] = True
            rad = np.full(len(idx), o.search_radius_px if radius_px is None else radius_px)
            if Xl is not None and radius_px is None:
                step = np.linalg.norm(c - cam.project(Xl[idx]), axis=1)
                rad = np.minimum(o.search_radius_px + o.radius_per_motion_px
                                 * np.nan_to_num(step), o.max_search_radius_px)
            timings["predict"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            cands = detect_in_windows(img, cam, c, g.scale_px[ci, idx], radius_px=rad,
                                      options=o.features)
            t1 = time.perf_counter()
            timings["detect"] += t1 - t0
            best, _ = match_windows(cands, len(idx), g.descriptors[ci, idx], g.sign[idx],
                                    options=o.features)
            ok = best >= 0
            px[ci, idx[ok]] = cands.keypoints.xy[best[ok]]
            timings["match"] += time.perf_counter() - t1
        return px, int(np.count_nonzero(searched))

    def _window_estimate(self, imgs, pred: Rigid3, last: Rigid3 | None, timings, *,
                         radius_px: float | None = None) -> MotionEstimate:
        """The window pass and its estimate; when it found fewer than ``refind_share`` of
        the features searched for (the prediction was off: they lay outside their windows),
        the pass is repeated once around the estimate."""
        px, searched = self._window_pixels(imgs, pred, last, timings, radius_px=radius_px)
        est = self._estimate(px, timings)
        if est.candidate is not None and est.found < self.options.refind_share * searched:
            px, _ = self._window_pixels(imgs, est.candidate, None, timings,
                                        radius_px=self.options.search_radius_px)
            again = self._estimate(px, timings)
            if again or not est:
                est = again
        return est

    def _full_pixels(self, images) -> np.ndarray:
        g, o = self.grid, self.options
        N, C = len(g), len(self.cameras)
        px = np.full((C, N, 2), np.nan)
        for ci, cam in enumerate(self.cameras):
            img = images.get(cam.name)
            if img is None:
                continue
            idx = np.flatnonzero(g.observed[ci])
            cands = detect_full(img, cam, options=o.features)
            best, _ = match_descriptors(cands, g.descriptors[ci, idx], g.sign[idx],
                                        options=o.features)
            ok = best >= 0
            px[ci, idx[ok]] = cands.keypoints.xy[best[ok]]
        return px

    def _estimate(self, px, timings) -> MotionEstimate:
        t0 = time.perf_counter()
        est = estimate_motion(self.grid, self.cameras, px, options=self.options.motion,
                              rng=self._rng)
        timings["estimate"] += time.perf_counter() - t0
        return est

    def _check_images(self, images: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for name, img in images.items():
            if name not in self.grid.rig.cameras:
                continue
            a = np.asarray(img)
            cam = self.rig[name]
            if a.dtype != np.uint8 or a.ndim != 2 or a.shape != (cam.height, cam.width):
                raise ValueError(f"images[{name!r}]: expected a grey uint8 image of "
                                 f"{cam.width}x{cam.height}, got {a.dtype} {a.shape}")
            out[name] = a
        return out

    # -- public -----------------------------------------------------------------------------
    def acquire(self, images: Mapping[str, np.ndarray], frame: int) -> PatientPose:
        """Find the patient by a full-frame search, then refine it by the window pass."""
        imgs = self._check_images(images)
        timings = {s: 0.0 for s in STAGES}
        pose = self._acquire(imgs, frame, timings)
        if pose:
            self._remember(frame, pose.world_k_from_reference)
        return pose

    def _acquire(self, imgs, frame: int, timings) -> PatientPose:
        t0 = time.perf_counter()
        px = self._full_pixels(imgs)
        est = estimate_motion(self.grid, self.cameras, px, options=self.options.motion,
                              rng=self._rng)
        timings["acquire"] += time.perf_counter() - t0
        if not est:
            return PatientPose.from_estimate(frame, est, "none", timings,
                                             f"re-acquisition: {est.reason}")
        fin = self._window_estimate(imgs, est.world_k_from_reference, None, timings,
                                    radius_px=self.options.search_radius_px)
        if not fin:
            return PatientPose.from_estimate(frame, fin, "none", timings,
                                             f"re-acquisition, window pass: {fin.reason}")
        return PatientPose.from_estimate(frame, fin, "acquire", timings)

    def track(self, images: Mapping[str, np.ndarray], frame: int) -> PatientPose:
        """The patient's pose in ``frame`` (``images``: camera name -> raw grey uint8)."""
        imgs = self._check_images(images)
        timings = {s: 0.0 for s in STAGES}
        t0 = time.perf_counter()
        pred, last = self.predict(frame)
        timings["predict"] += time.perf_counter() - t0
        result = None
        if pred is not None:
            # no motion known yet (the first frame after the reference or a re-acquisition):
            # the prediction is the last pose, as uncertain as a frame's motion can be
            r = 0.5 * self.options.max_search_radius_px if len(self._history) < 2 else None
            est = self._window_estimate(imgs, pred, last, timings, radius_px=r)
            result = PatientPose.from_estimate(frame, est, "window", timings)
        if (result is None or not result) and self.options.reacquire:
            first = result
            result = self._acquire(imgs, frame, timings)
            if not result and first is not None:
                result = replace(first, reason=f"window pass: {first.reason}; {result.reason}",
                                 mode="none", timings_s=dict(timings))
        if result:
            self._remember(frame, result.world_k_from_reference)
        else:
            self._history = []
        return result

    def reference_pose(self, frame: int | None = None) -> PatientPose:
        """The reference frame's own result: the identity, trusted by definition; the
        tracker continues from it."""
        f = self.grid.reference_frame if frame is None else int(frame)
        self.reset(f, Rigid3())
        n = len(self.grid)
        return PatientPose(f, STATUS_OK, Rigid3(), n, n, 0.0, 0.0, 0.0, math.nan, math.nan,
                           "reference", "", {s: 0.0 for s in STAGES})

