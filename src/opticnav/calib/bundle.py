"""Bundle adjustment of a calibration: board poses, camera extrinsics, intrinsics and the
board's warp, minimizing the corner reprojection error (px).

Parameters: camera k >= 1's ``cam_from_world`` (camera 0's stays fixed: it defines the
world frame), each frame's ``world_from_board``, each camera's intrinsics (fx fy cx cy k1 k2
p1 p2 [k3]) when ``refine_intrinsics``, and the two curvatures of the board's warp
(``opticnav.calib.warp``) when ``estimate_warp``, and the board's cockle (one height
per corner, in the warp's ``cockle_basis``) when ``estimate_cockle``, and the print's
in-plane displacement of every corner (in the warp's ``print_basis``) when
``estimate_print``; one camera is a mono calibration.
The residual of a corner is ``projectPoints(world_from_board . warp(object point)) -
image point`` in raw pixels. Levenberg-Marquardt (``scipy.optimize.least_squares``)
with the analytic Jacobian: ``cv2.projectPoints``' derivatives chained through
``cv2.composeRT``'s, and for the warp ``d uv / d t`` (the derivative by a translation
of the camera frame) times the board's normal in the camera times ``xn^2`` or ``yn^2``
(or the cockle basis' entry of the corner).

The cockle's coefficients ``q`` (heights ``Q q``, ``Q`` orthonormal) have a Gaussian
prior of zero mean: one more residual ``cockle_prior_px_per_mm * q_k`` per coefficient,
i.e. heights of standard deviation ``sigma_px / cockle_prior_px_per_mm`` for corners of
noise ``sigma_px``. It matters only for corners seen in few views; the RMS values leave
these prior residuals out. The print's coefficients have a prior of the same kind
(``print_prior_px_per_mm``).

The standard deviations come from the Gauss-Newton covariance ``s^2 (J^T J)^-1`` at
the optimum, ``s^2`` the residual variance (sum of squares over the degrees of
freedom), as ``cv2.calibrateCameraExtended`` computes its own.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from opticnav.calib.detection import Detection
from opticnav.calib.warp import BoardWarp
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3

#: the parameters of the bundle's cameras (``BundleResult.camera_parameters``)
EXTRINSIC_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class BundleResult:
    """The refined rig, warp and board poses, with their residuals and uncertainties."""

    cameras: tuple[Camera, ...]
    warp: BoardWarp
    world_from_board: dict[int, Rigid3]     # frame -> pose
    rms_px: float                            # over every corner of every camera
    camera_rms_px: tuple[float, ...]
    per_view_rms_px: tuple[dict[int, float], ...]  # per camera: frame -> RMS
    intrinsics_std: tuple[np.ndarray, ...]   # per camera (9,) fx fy cx cy k1 k2 p1 p2 k3
    warp_std_mm: tuple[float, float]         # (kx, ky); NaN when not estimated
    depth_std_mm: float                      # of warp.depth_mm = kx + ky
    n_iterations: int
    cockle_std_mm: float = float("nan")      # RMS over the corners of the heights' sigmas
    # covariance (mm, rad, px) of the cameras' parameters, board poses and warp
    # marginalized; rows named by ``camera_parameters``; None if singular
    camera_covariance: np.ndarray | None = None
    camera_parameters: tuple[tuple[str, str], ...] = ()  # (camera name, parameter) per row
    print_std_mm: float = float("nan")      # RMS over corners and axes of the print's sigmas


def _rms(res: np.ndarray) -> float:
    res = np.asarray(res).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(res * res, axis=1)))) if len(res) else float("nan")


def _f(a, d):
    return np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 1, d)


def _initial_board_poses(cams, views, frames, warp):
    """world_from_board per frame: solvePnP in the first camera that sees the board."""
    poses = []
    for f in frames:
        for ci, c in enumerate(cams):
            d = views[ci][f]
            if d is None:
                continue
            ok, rv, tv = cv2.solvePnP(_f(warp.apply(d.object_points), 3), _f(d.image_points, 2),
                                      c.K, c.dist)
            cam_from_board = Rigid3.from_rodrigues(rv.ravel(), tv.ravel())
            poses.append(c.cam_from_world.inverse() @ cam_from_board)
            break
    return poses


def bundle_adjust(cameras: Sequence[Camera], views: Sequence[Sequence[Detection | None]], *,
                  warp: BoardWarp, refine_intrinsics: bool, estimate_warp: bool,
                  fix_k3: bool = False, max_iterations: int = 100,
                  world_from_board: dict[int, Rigid3] | None = None,
                  estimate_cockle: bool = False,
                  cockle_prior_px_per_mm: float = 0.2, estimate_print: bool = False,
                  print_prior_px_per_mm: float = 1.0) -> BundleResult:
    """Refine the rig ``cameras`` (camera 0 = world) on ``views[camera][frame]``.

    ``warp`` is the start (and, without ``estimate_warp``/``estimate_cockle``, the fixed)
    board warp; with ``estimate_cockle`` it must carry the cockle's corners
    (``BoardWarp.with_cockle``), and with ``estimate_print`` the print's displacements
    too (``BoardWarp.with_print``); ``world_from_board`` optional start poses per frame
    (else ``solvePnP``).
    """
    if estimate_cockle and not warp.has_cockle:
        raise ValueError("bundle_adjust: estimate_cockle needs a warp with the cockle's "
                         "corners (BoardWarp.with_cockle)")
    if not (np.isfinite(cockle_prior_px_per_mm) and cockle_prior_px_per_mm >= 0):
        raise ValueError("bundle_adjust: cockle_prior_px_per_mm must be >= 0")
    if estimate_print and not warp.has_print:
        raise ValueError("bundle_adjust: estimate_print needs a warp with the print's "
                         "displacements (BoardWarp.with_print)")
    if not (np.isfinite(print_prior_px_per_mm) and print_prior_px_per_mm >= 0):
        raise ValueError("bundle_adjust: print_prior_px_per_mm must be >= 0")
    cams = list(cameras)
    n = len(cams)
    n_frames = len(views[0])
    frames = [f for f in range(n_frames) if any(views[c][f] is not None for c in range(n))]
    if world_from_board is not None and all(f in world_from_board for f in frames):
        poses = [world_from_board[f] for f in frames]
    else:
        poses = _initial_board_poses(cams, views, frames, warp)
    n_in = (8 if fix_k3 else 9) if refine_intrinsics else 0
    n_w = 2 if estimate_warp else 0
    Q = warp.cockle_basis() if estimate_cockle else np.zeros((0, 0))
    n_q = Q.shape[1]
    # the print's in-plane displacements: (C, 2, n_p) basis, rows dx and dy of each corner
    Pb = warp.print_basis() if estimate_print else np.zeros((0, 0))
    n_p = Pb.shape[1]
    Pb = Pb.reshape(-1, 2, n_p) if n_p else np.zeros((0, 2, 0))
    obs = []
    for fi, f in enumerate(frames):
        for ci in range(n):
            d = views[ci][f]
            if d is None:
                continue
            basis = warp.basis(d.object_points)
            idx = warp.corner_index(d.object_points)
            if n_q:
                qb = np.where(idx[:, None] >= 0, Q[np.maximum(idx, 0)], 0.0)
                fixed = np.zeros(len(d))
            else:
                qb = np.zeros((len(d), 0))
                fixed = warp.cockle_z(d.object_points)
            if n_p:
                pb = np.where(idx[:, None, None] >= 0, Pb[np.maximum(idx, 0)], 0.0)
                fixed_xy = np.zeros((len(d), 2))
            else:
                pb = np.zeros((len(d), 2, 0))
                fixed_xy = warp.print_dxy(d.object_points)
            obs.append((ci, fi, d, np.column_stack([basis, qb]), fixed, pb, fixed_xy))
    n_ext = 6 * (n - 1)
    n_pose = 6 * len(frames)
    o_in = n_ext + n_pose
    o_w = o_in + n_in * n
    o_q = o_w + n_w
    o_p = o_q + n_q
    n_par = o_p + n_p
    n_data = 2 * sum(len(o[2]) for o in obs)

    x0 = [np.concatenate([c.cam_from_world.rvec, c.cam_from_world.t]) for c in cams[1:]]
    x0 += [np.concatenate([p.rvec, p.t]) for p in poses]
    if n_in:
        for c in cams:
            x0.append(np.array([c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *c.dist])[:n_in])
    if n_w:
        x0.append(np.array([warp.kx_mm, warp.ky_mm]))
    if n_q:
        x0.append(Q.T @ np.asarray(warp.cockle_z_mm))
    if n_p:
        x0.append(Pb.reshape(-1, n_p).T @ np.asarray(warp.print_dxy_mm).ravel())
    x0 = np.concatenate(x0)

    ext0 = np.concatenate([cams[0].cam_from_world.rvec, cams[0].cam_from_world.t])

    def unpack(x):
        ext = [ext0] + [x[6 * i:6 * i + 6] for i in range(n - 1)]
        ps = [x[n_ext + 6 * i:n_ext + 6 * i + 6] for i in range(len(frames))]
        Ks, ds = [], []
        for ci, c in enumerate(cams):
            if n_in:
                v = x[o_in + n_in * ci:o_in + n_in * (ci + 1)]
                Ks.append(np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]]))
                dist = np.zeros(5)
                dist[:n_in - 4] = v[4:]
                ds.append(dist)
            else:
                Ks.append(c.K)
                ds.append(c.dist)
        k = x[o_w:o_w + 2] if n_w else np.array([warp.kx_mm, warp.ky_mm])
        return ext, ps, Ks, ds, np.concatenate([k, x[o_q:o_q + n_q]]), x[o_p:o_p + n_p]

    def obj_points(d, basis, fixed, pb, fixed_xy, k, v):
        p = d.object_points.copy()
        p[:, 2] += basis @ k + fixed
        p[:, :2] += pb @ v + fixed_xy
        return p

    w_prior = float(cockle_prior_px_per_mm)
    w_print = float(print_prior_px_per_mm)

    def residuals(x):
        ext, ps, Ks, ds, k, v = unpack(x)
        out = []
        for ci, fi, d, basis, fixed, pb, fixed_xy in obs:
            rv, tv = cv2.composeRT(ps[fi][:3], ps[fi][3:], ext[ci][:3], ext[ci][3:])[:2]
            uv, _ = cv2.projectPoints(_f(obj_points(d, basis, fixed, pb, fixed_xy, k, v), 3),
                                      rv, tv, Ks[ci], ds[ci])
            out.append((uv.reshape(-1, 2) - d.image_points).ravel())
        if n_q:
            out.append(w_prior * x[o_q:o_q + n_q])
        if n_p:
            out.append(w_print * v)
        return np.concatenate(out)

    def jacobian(x):
        ext, ps, Ks, ds, k, v = unpack(x)
        rows = []
        for ci, fi, d, basis, fixed, pb, fixed_xy in obs:
            c = cv2.composeRT(ps[fi][:3], ps[fi][3:], ext[ci][:3], ext[ci][3:])
            rv, tv, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = c
            _, J = cv2.projectPoints(_f(obj_points(d, basis, fixed, pb, fixed_xy, k, v), 3),
                                     rv, tv, Ks[ci], ds[ci])
            Jr, Jt = J[:, 0:3], J[:, 3:6]
            block = np.zeros((J.shape[0], n_par))
            o = n_ext + 6 * fi
            block[:, o:o + 3] = Jr @ dr3dr1 + Jt @ dt3dr1
            block[:, o + 3:o + 6] = Jr @ dr3dt1 + Jt @ dt3dt1
            if ci > 0:
                o = 6 * (ci - 1)
                block[:, o:o + 3] = Jr @ dr3dr2 + Jt @ dt3dr2
                block[:, o + 3:o + 6] = Jr @ dr3dt2 + Jt @ dt3dt2
            if n_in:
                o = o_in + n_in * ci
                block[:, o:o + 2] = J[:, 6:8]       # fx, fy
                block[:, o + 2:o + 4] = J[:, 8:10]  # cx, cy
                block[:, o + 4:o + n_in] = J[:, 10:10 + n_in - 4]
            if n_w or n_q or n_p:
                # d uv / d (board axis) = d uv / d t_cam . (that axis in the camera)
                R = cv2.Rodrigues(rv)[0]
                dz = (Jt @ R[:, 2])[:, None]                  # (2N, 1)
                if n_w:
                    block[:, o_w:o_w + 2] = dz * np.repeat(basis[:, :2], 2, axis=0)
                if n_q:
                    block[:, o_q:o_q + n_q] = dz * np.repeat(basis[:, 2:], 2, axis=0)
                if n_p:
                    dx, dy = (Jt @ R[:, 0])[:, None], (Jt @ R[:, 1])[:, None]
                    block[:, o_p:o_p + n_p] = (dx * np.repeat(pb[:, 0], 2, axis=0)
                                               + dy * np.repeat(pb[:, 1], 2, axis=0))
            rows.append(block)
        if n_q:
            prior = np.zeros((n_q, n_par))
            prior[:, o_q:o_q + n_q] = w_prior * np.eye(n_q)
            rows.append(prior)
        if n_p:
            prior = np.zeros((n_p, n_par))
            prior[:, o_p:o_p + n_p] = w_print * np.eye(n_p)
            rows.append(prior)
        return np.concatenate(rows)

    sol = least_squares(residuals, x0, jac=jacobian, method="lm", x_scale="jac",
                        max_nfev=max(int(max_iterations), 2 * n_par), xtol=1e-10,
                        ftol=1e-12)
    ext, ps, Ks, ds, k, v_print = unpack(sol.x)
    out_cams = []
    for ci, c in enumerate(cams):
        pose = c.cam_from_world if ci == 0 else Rigid3.from_rodrigues(ext[ci][:3], ext[ci][3:])
        out_cams.append(Camera(c.name, c.width, c.height, Ks[ci], ds[ci], pose))
    res = sol.fun[:n_data].reshape(-1, 2)
    # per camera and per view residuals
    per_cam: list[list[np.ndarray]] = [[] for _ in range(n)]
    per_view: list[dict[int, float]] = [{} for _ in range(n)]
    i0 = 0
    for ci, fi, d, *_ in obs:
        r = res[i0:i0 + len(d)]
        i0 += len(d)
        per_cam[ci].append(r)
        per_view[ci][frames[fi]] = _rms(r)
    # covariance
    J = sol.jac
    dof = max(res.size - n_par, 1)
    s2 = float(np.sum(res ** 2) / dof)
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        cov = None
        std = np.full(n_par, np.nan)
    in_std = []
    for ci in range(n):
        v = np.full(9, np.nan)
        if n_in:
            v[:n_in] = std[o_in + n_in * ci:o_in + n_in * (ci + 1)]
        in_std.append(v)
    if n_w:
        w_std = (float(std[o_w]), float(std[o_w + 1]))
        depth_std = float(np.sqrt(max(cov[o_w, o_w] + cov[o_w + 1, o_w + 1]
                                      + 2 * cov[o_w, o_w + 1], 0.0))) if cov is not None \
            else float("nan")
    else:
        w_std, depth_std = (float("nan"), float("nan")), float("nan")
    board_poses = {f: Rigid3.from_rodrigues(ps[fi][:3], ps[fi][3:])
                   for fi, f in enumerate(frames)}
    out_warp = warp.with_curvatures(float(k[0]), float(k[1]))
    cockle_std = float("nan")
    if n_q:
        out_warp = out_warp.with_cockle(out_warp.cockle_xy_mm, Q @ k[2:])
        if cov is not None:
            cz = Q @ cov[o_q:o_p, o_q:o_p] @ Q.T
            cockle_std = float(np.sqrt(max(np.mean(np.diag(cz)), 0.0)))
    print_std = float("nan")
    if n_p:
        B = Pb.reshape(-1, n_p)
        out_warp = out_warp.with_print((B @ v_print).reshape(-1, 2))
        if cov is not None:
            print_std = float(np.sqrt(max(np.mean(np.diag(B @ cov[o_p:, o_p:] @ B.T)), 0.0)))
    # the cameras' parameters: extrinsics of cameras 1.. (cam_from_world's rvec, t), then
    # each camera's intrinsics, in the order of ``x``
    labels = [(c.name, p) for c in cams[1:] for p in EXTRINSIC_NAMES]
    labels += [(c.name, p) for c in cams for p in INTRINSIC_NAMES[:n_in]]
    sel = np.r_[0:n_ext, o_in:o_in + n_in * n]
    cam_cov = None if cov is None else cov[np.ix_(sel, sel)]
    return BundleResult(tuple(out_cams), out_warp, board_poses, _rms(res),
                        tuple(_rms(np.concatenate(r)) if r else float("nan") for r in per_cam),
                        tuple(per_view), tuple(in_std), w_std, depth_std, int(sol.nfev),
                        cockle_std, cam_cov, tuple(labels), print_std)
