"""Evaluation of tracked poses against ground truth (the thesis' methods and more).

* detection percentage: frames of the ground truth with a tracked pose;
* 3-D mode: position error with no alignment, after a rigid SVD (Kabsch) alignment
  of the tracked trajectory onto the truth, Pearson correlation per axis before and
  after, per-axis scale (regression slope of truth on tracked, after alignment), and
  the rotation error (angle of R_true^T R_tracked) before and after;
* XY-platform mode (the thesis' method): both trajectories are taken into their
  own best-fit planes, the homography from the tracked positions at the four square
  corners to the true corners maps the whole tracked trajectory, and the error is
  the distance of each mapped point to the true position at that frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError
from opticnav.evaluation.stats import describe
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import align
from opticnav.markers.poses_io import read_poses as read_pose_rows


@dataclass(frozen=True)
class PoseTrack:
    """Poses of one marker: frames (N,), positions (N, 3) mm, rotations (N, 3, 3)."""

    frames: np.ndarray
    positions_mm: np.ndarray
    rotations: np.ndarray


def read_poses(path: str | Path) -> dict[int, PoseTrack]:
    """Read a poses.csv (ours or a ground truth) into one PoseTrack per marker id."""
    by_id: dict[int, list] = {}
    for row in read_pose_rows(path):
        by_id.setdefault(row.marker_id, []).append(row)
    out: dict[int, PoseTrack] = {}
    for mid, rows in sorted(by_id.items()):
        rows.sort(key=lambda r: r.frame)
        frames = np.array([r.frame for r in rows], dtype=int)
        if np.any(np.diff(frames) == 0):
            raise InputError(f"marker {mid}: a frame appears twice", path=path, field="frame")
        out[mid] = PoseTrack(frames, np.array([r.world_from_marker.t for r in rows]),
                             np.array([r.world_from_marker.R for r in rows]))
    return out


def _rotation_errors_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (deg) of Ra^T Rb for stacks of rotations."""
    M = np.einsum("nji,njk->nik", Ra, Rb)
    c = np.clip((np.trace(M, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(c))


def _corr(a: np.ndarray, b: np.ndarray) -> list[float]:
    out = []
    for k in range(3):
        if np.std(a[:, k]) < 1e-12 or np.std(b[:, k]) < 1e-12:
            out.append(float("nan"))
        else:
            out.append(float(np.corrcoef(a[:, k], b[:, k])[0, 1]))
    return out


@dataclass(frozen=True)
class MarkerEvaluation:
    marker_id: int
    n_truth: int
    n_tracked: int
    detection_rate: float
    error_mm: dict  # describe() of |tracked - truth| with no alignment
    aligned_error_mm: dict  # after rigid (Kabsch) alignment
    rotation_error_deg: dict
    aligned_rotation_error_deg: dict
    correlation_before: list[float]
    correlation_after: list[float]
    axis_scale: list[float]
    homography_error_mm: dict | None = None
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _plane_coords(P: np.ndarray) -> np.ndarray:
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c)
    return (P - c) @ Vt[:2].T


def homography_error(tracked: np.ndarray, truth: np.ndarray, corner_index: np.ndarray,
                     ) -> np.ndarray:
    """The thesis' XY-platform error (mm) per frame.

    tracked, truth: (N, 3) time-matched positions; corner_index: (4,) indices of the
    frames at the square's corners. Each trajectory is taken into 2-D coordinates of
    its best-fit plane; the homography from the tracked corners to the true corners
    maps the tracked trajectory; returns the distances (N,) to the true positions.
    """
    m2 = _plane_coords(tracked)
    g2 = _plane_coords(truth)
    H, _ = cv2.findHomography(m2[corner_index], g2[corner_index], 0)
    if H is None:
        return np.full(len(tracked), np.nan)
    mapped = cv2.perspectiveTransform(m2[None].astype(np.float64), H)[0]
    return np.linalg.norm(mapped - g2, axis=1)


def square_corner_frames(truth: np.ndarray) -> np.ndarray:
    """Indices of the frames nearest to the four corners of a square trajectory.

    The corners are the vertices of the 2-D convex hull farthest from the centroid
    in four quadrants of the trajectory's plane.
    """
    g2 = _plane_coords(truth)
    c = g2.mean(axis=0)
    d = g2 - c
    # corners are the extreme points along the two diagonals' directions of the hull
    hull = cv2.convexHull(g2.astype(np.float32), returnPoints=False).ravel()
    hv = d[hull]
    ang = np.arctan2(hv[:, 1], hv[:, 0])
    r = np.linalg.norm(hv, axis=1)
    # take the 4 hull points of largest radius that are at least 60 degrees apart
    order = np.argsort(-r)
    picked: list[int] = []
    for i in order:
        if all(abs(np.angle(np.exp(1j * (ang[i] - ang[j])))) > np.radians(60) for j in picked):
            picked.append(i)
        if len(picked) == 4:
            break
    if len(picked) < 4:
        raise ValueError("truth: the trajectory has no four square corners")
    corners = hull[np.array(picked)][np.argsort(ang[np.array(picked)])]
    q = g2[corners]
    sides = np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)
    diags = np.linalg.norm(q[:2] - q[2:], axis=1)
    if np.ptp(sides) > 0.1 * sides.mean() or abs(diags[0] - diags[1]) > 0.1 * diags.mean():
        raise ValueError("truth: the trajectory's four extreme points do not form a square "
                         "(it does not cover the platform's whole square)")
    return corners


def evaluate_marker(tracked: PoseTrack | None, truth: PoseTrack, *, marker_id: int,
                    xy_platform: bool = False) -> MarkerEvaluation:
    """Compare one marker's tracked poses with the truth, matched by frame."""
    n_truth = len(truth.frames)
    if tracked is None or len(tracked.frames) == 0:
        empty = describe([])
        nan3 = [float("nan")] * 3
        return MarkerEvaluation(marker_id, n_truth, 0, 0.0, empty, empty, empty, empty,
                                nan3, nan3, nan3, empty if xy_platform else None)
    common, it, ig = np.intersect1d(tracked.frames, truth.frames, return_indices=True)
    P, G = tracked.positions_mm[it], truth.positions_mm[ig]
    Rt, Rg = tracked.rotations[it], truth.rotations[ig]
    err = np.linalg.norm(P - G, axis=1)
    rot = _rotation_errors_deg(Rg, Rt)
    al = align(P, G)
    if al:
        Pa = al.apply(P)
        aligned = al.residuals_mm
        Ra = np.einsum("ij,njk->nik", al.dst_from_src.R, Rt)
        rot_al = _rotation_errors_deg(Rg, Ra)
        scale = []
        for k in range(3):
            x = Pa[:, k] - Pa[:, k].mean()
            y = G[:, k] - G[:, k].mean()
            scale.append(float((x @ y) / (x @ x)) if x @ x > 1e-12 else float("nan"))
        corr_after = _corr(Pa, G)
    else:
        aligned, rot_al, scale = np.full(len(P), np.nan), np.full(len(P), np.nan), [np.nan] * 3
        corr_after = [float("nan")] * 3
    hom = None
    if xy_platform:
        ci = square_corner_frames(truth.positions_mm)
        # the tracked frames at the truth's corner frames must exist
        pos = {f: i for i, f in enumerate(common)}
        idx = [pos.get(int(truth.frames[c])) for c in ci]
        if any(i is None for i in idx):
            hom = describe([])
        else:
            hom = describe(homography_error(P, G, np.array(idx)))
    return MarkerEvaluation(
        marker_id=marker_id, n_truth=n_truth, n_tracked=int(len(common)),
        detection_rate=float(len(common) / n_truth) if n_truth else float("nan"),
        error_mm=describe(err), aligned_error_mm=describe(aligned),
        rotation_error_deg=describe(rot), aligned_rotation_error_deg=describe(rot_al),
        correlation_before=_corr(P, G), correlation_after=corr_after, axis_scale=scale,
        homography_error_mm=hom)


def evaluate(tracked: dict[int, PoseTrack], truth: dict[int, PoseTrack], *,
             xy_platform: bool = False) -> list[MarkerEvaluation]:
    """Evaluate every marker of the ground truth."""
    return [evaluate_marker(tracked.get(mid), tr, marker_id=mid, xy_platform=xy_platform)
            for mid, tr in sorted(truth.items())]


def rig_triangulation_error(rig_est: Rig, rig_true: Rig, points_a_mm, *, a: str,
                            b: str) -> np.ndarray:
    """Error (N,) mm of a calibrated stereo pair, free of any tracker or detector.

    ``points_a_mm`` (N, 3) are points in camera ``a``'s frame (OpenCV axes, mm).
    They are projected into ``a`` and ``b`` with the *true* rig (exact pixels), then
    triangulated (midpoint) with the *estimated* rig and taken back into its camera
    ``a`` frame; the result is the distance to the original point. It is what a
    perfect detector would get with ``rig_est``: a focal-length or baseline error
    shows as a depth scale, a rotation error as a shear. NaN where the pixels fall
    outside the true images or the rays are parallel.
    """
    from opticnav._checks import as_points
    from opticnav.geometry.triangulation import triangulate_pair

    P = as_points(points_a_mm, 3, "points_a_mm", allow_nan=False)
    for rig, what in ((rig_est, "rig_est"), (rig_true, "rig_true")):
        for c in (a, b):
            if c not in rig.names:
                raise ValueError(f"{what}: has no camera {c!r} (cameras {list(rig.names)})")
    ta, tb = rig_true[a], rig_true[b]
    world = ta.cam_from_world.inverse().apply(P)
    pa, pb = ta.project(world), tb.project(world)
    inside = ta.in_image(pa) & tb.in_image(pb)
    ea, eb = rig_est[a], rig_est[b]
    r = triangulate_pair(ea, eb, np.where(inside[:, None], pa, 0.0),
                         np.where(inside[:, None], pb, 0.0))
    back = ea.cam_from_world.apply(r.points)
    err = np.linalg.norm(back - P, axis=1)
    return np.where(inside & np.all(np.isfinite(back), axis=1), err, np.nan)
