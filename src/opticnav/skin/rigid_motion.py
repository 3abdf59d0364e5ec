"""The patient's rigid motion from the reference grid's features seen again in one frame.

``estimate_motion(grid, cameras, pixels)``: ``pixels`` (C, N, 2) are the raw pixels at
which the grid's N features were found in the frame's C cameras (NaN = not found).

1. **3-D/3-D MSAC**: features found in >= 2 cameras are triangulated (DLT + reprojection
   refinement; a reprojection RMS above ``max_triangulation_rms_px`` marks a wrong match
   and drops it) with their covariance ``S_k``; MSAC (``geometry.robust.fit_rigid_msac``)
   fits ``y ≈ R x + t`` between the reference points x and these points y, residual the
   Mahalanobis distance under ``S_ref + S_k + e^2 I`` (e = ``model_error_mm``: what no
   covariance of the pixel noise holds: the skin's non-rigid motion, detector biases
   under a changed view). With ``adaptive_model_error`` e is then re-estimated from the
   MSAC pose's residuals (their median, beyond the measurement noise): a breathing
   cylinder's skin stretches by a few tenths of a mm across the patch, and a fixed
   e = 0.05 mm would reject its edges and fit the centre only.
2. **Refinement, all cameras at once, in 2-D**: the maximum-likelihood pose
   (``geometry.pose.refine_pose_weighted``) of the reference points, each with its
   covariance ``S_ref + e^2 I``, from every inlier observation, features seen in one
   camera included. Each observation (a feature in one camera) is an inlier if its
   whitened residual under the pose is within the ``inlier_quantile`` of chi^2 with 2
   degrees of freedom (so a feature hidden in one camera, where its window found something
   else, keeps its other views); refinement and inliers are iterated until the set is
   stable (at most 5 times). A feature is an inlier if any of its observations is.
3. **The pose** (``isotropic_pose``, the default): the rigid motion of the skin patch
   (``skin.patch_motion.patch_rigid_motion``, ``patch_degree``) from the inlier features
   with two or more inlier views, triangulated from those views only: a smooth
   (quadratic) displacement field over the patch is fitted to their 3-D residuals under
   the ML pose, weighted by their covariances and robustly (Tukey, ``patch_cutoff``), as
   much of it as the frame's evidence supports (``patch_selection``: no deformation,
   degree 1, 2, each step shrunk by its significance for the pose), and
   the pose is the least-squares rigid motion of a uniform sampling of the patch under
   it; its covariance is that linear estimator's under the points' covariances. With
   too few points for the field (< 12) or ``patch_degree=None``: the least-squares rigid
   motion (Kabsch, every point alike) of the points themselves, with its sandwich
   covariance ``H^-1 (sum B^T S B) H^-1``.
   Why not the maximum-likelihood pose of step 2, nor the points' own rigid fit: the skin
   is not rigid (a breathing cylinder stretches by tenths of a mm across the patch), and
   the least-squares rigid motion of a stretching patch depends on where the points it is
   fitted to lie. The covariance weighting of the ML pose trusts some points many times
   more than others (seen by four cameras against two; the coverage varies across the
   patch), so it fits another rigid approximation of the stretch (with exact pixels of
   the true moved points it erred by 0.11 mm on seed 91's last frame, the Kabsch fit of
   the same points by 0.03 mm); the plain fit of the points is the rigid motion of where
   the features happen to be, and cannot give its noisy features less weight without the
   same bias. Measured on realistic half-size cylinders (diagnosis seed 74, tuning seeds
   91, 92; 3 frames each, the tracker's own matches): the rotation error RMS of the
   points' fit was 0.027-0.038 deg (SURF) and 0.024-0.032 deg (MSER), of which the
   sampling alone (the same fit to the points' exact motion) 0.020 deg on seed 74 (SURF),
   the rest the depth errors of the SURF features on no mole (median 3-D error 0.21-0.24
   mm against 0.05 for moles, in depth mostly); the patch's motion 0.005-0.018 deg, both
   detectors (``skin.patch_motion``).
   Off (``isotropic_pose=False``): the maximum-likelihood pose and its covariance.
4. **Quality**: inliers (features), residual (RMS 3-D distance of the features with
   two or more inlier observations, triangulated from those only, to the moved
   reference points, mm; RMS reprojection error of all inlier
   observations, px), chi^2 per degree of freedom, spread (RMS extent of the inliers'
   reference points along their second principal axis, mm) and the predicted uncertainty
   (RMS 3-D standard error, mm, of the grid's target point under the pose covariance);
   all at the final pose.
   The pose is trusted (``status`` OK) only when each is within its bound; otherwise the
   result is LOST with the reason, and carries no pose.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2 as chi2_dist

from opticnav.geometry.camera import Camera
from opticnav.geometry.pose import point_covariance_under_pose, refine_pose_weighted
from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.robust import fit_rigid_msac
from opticnav.geometry.rotation import skew_rows
from opticnav.geometry.triangulation import (
    point_covariance,
    projection_jacobian,
    triangulate_points,
)
from opticnav.skin.patch_motion import MEDIAN_NORM_3D, SELECTIONS, patch_rigid_motion

__all__ = ["STATUS_OK", "STATUS_LOST", "MotionOptions", "MotionEstimate", "estimate_motion"]

STATUS_OK = "OK"
STATUS_LOST = "LOST"


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class MotionOptions:
    """Estimation and trust bounds (validated; see the module docstring).

    model_error_mm:           isotropic 3-D error added to every point's covariance (the
                              smallest, with ``adaptive_model_error``).
    adaptive_model_error:     estimate the frame's model error from the MSAC pose's 3-D
                              residuals (robustly: their median), at most
                              ``max_model_error_mm``; a breathing skin that stretches
                              (a cylinder's) then keeps its whole patch as inliers.
    msac_threshold:           MSAC inlier bound, Mahalanobis distance (3 dof).
    msac_max_iterations:      cap on MSAC samples.
    max_triangulation_rms_px: a frame's multi-view feature with a larger reprojection
                              RMS is a wrong match.
    inlier_quantile:          chi^2 quantile of the refinement's inliers.
    min_inliers:              fewest inlier features of a trusted pose.
    min_inlier_ratio:         fewest inliers per found feature.
    min_spread_mm:            smallest spread of the inliers (second principal axis, RMS).
    max_residual_mm:          largest RMS 3-D residual.
    max_chi2_per_dof:         largest chi^2 per degree of freedom (the residual measured
                              against what the covariances predict).
    max_uncertainty_mm:       largest predicted RMS error at the target.
    isotropic_pose:           the pose is the rigid motion of the inlier features' 3-D
                              points (the patch's, or their least-squares fit), not the
                              maximum-likelihood pose (module docstring, step 3); False:
                              the latter.
    patch_degree:             (keyword) the highest degree of the smooth displacement field the
                              patch's rigid motion is separated from
                              (``skin.patch_motion``); None: the least-squares rigid fit of
                              the inlier points, every point alike.
    patch_cutoff:             (keyword) Tukey's biweight cutoff of that fit, in robust
                              standard deviations of the whitened 3-D residual (4.685:
                              the usual constant).
    patch_step_mm:            (keyword) spacing of the patch's uniform sampling, mm.
    patch_selection:          (keyword) how much of the field the frame's evidence
                              admits (``skin.patch_motion``, step 3): "shrink" (James-Stein
                              shrinkage of each model's change of the pose, no deformation
                              -> degree 1 -> .. -> ``patch_degree``), "test" (each kept at
                              95 %), "fixed" (``patch_degree`` always).
    """

    model_error_mm: float = 0.05
    adaptive_model_error: bool = True
    max_model_error_mm: float = 0.5
    msac_threshold: float = 3.5
    msac_max_iterations: int = 300
    max_triangulation_rms_px: float = 1.5
    inlier_quantile: float = 0.999
    min_inliers: int = 12
    min_inlier_ratio: float = 0.3
    min_spread_mm: float = 10.0
    max_residual_mm: float = 0.5
    max_chi2_per_dof: float = 4.0
    max_uncertainty_mm: float = 0.25
    isotropic_pose: bool = field(default=True, kw_only=True)
    patch_degree: int | None = field(default=2, kw_only=True)
    patch_cutoff: float = field(default=4.685, kw_only=True)
    patch_step_mm: float = field(default=4.0, kw_only=True)
    patch_selection: str = field(default="shrink", kw_only=True)

    def __post_init__(self):
        if not isinstance(self.isotropic_pose, bool):
            raise ValueError("MotionOptions.isotropic_pose: expected a bool")
        d = self.patch_degree
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= 3):
            raise ValueError(f"MotionOptions.patch_degree: expected None or an integer in "
                             f"1..3, got {d!r}")
        if self.patch_selection not in SELECTIONS:
            raise ValueError(f"MotionOptions.patch_selection: expected one of {SELECTIONS}, "
                             f"got {self.patch_selection!r}")
        for f in ("patch_cutoff", "patch_step_mm"):
            if not (_num(getattr(self, f)) and getattr(self, f) > 0):
                raise ValueError(f"MotionOptions.{f}: expected a number > 0, got "
                                 f"{getattr(self, f)!r}")
        for f in ("model_error_mm",):
            if not (_num(getattr(self, f)) and getattr(self, f) >= 0):
                raise ValueError(f"MotionOptions.{f}: expected a number >= 0, got "
                                 f"{getattr(self, f)!r}")
        if not isinstance(self.adaptive_model_error, bool):
            raise ValueError("MotionOptions.adaptive_model_error: expected a bool")
        if not (_num(self.max_model_error_mm)
                and self.max_model_error_mm >= self.model_error_mm):
            raise ValueError(f"MotionOptions.max_model_error_mm: expected >= model_error_mm, "
                             f"got {self.max_model_error_mm!r}")
        for f in ("msac_threshold", "max_triangulation_rms_px", "min_spread_mm",
                  "max_residual_mm", "max_chi2_per_dof", "max_uncertainty_mm"):
            if not (_num(getattr(self, f)) and getattr(self, f) > 0):
                raise ValueError(f"MotionOptions.{f}: expected a number > 0, got "
                                 f"{getattr(self, f)!r}")
        if not (_num(self.inlier_quantile) and 0.5 < self.inlier_quantile < 1):
            raise ValueError(f"MotionOptions.inlier_quantile: expected in (0.5, 1), got "
                             f"{self.inlier_quantile!r}")
        if not (_num(self.min_inlier_ratio) and 0 <= self.min_inlier_ratio <= 1):
            raise ValueError(f"MotionOptions.min_inlier_ratio: expected in [0, 1], got "
                             f"{self.min_inlier_ratio!r}")
        for f, lo in (("msac_max_iterations", 1), ("min_inliers", 4)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"MotionOptions.{f}: expected an integer >= {lo}, got {v!r}")


@dataclass(frozen=True, eq=False)
class MotionEstimate:
    """One frame's motion ``world_k_from_reference`` (None unless OK; falsy when LOST).

    inlier (N,) bool per grid feature (some observation of it used); used (C, N) the
    observations used; found: features found in >= 1 camera; residual_mm,
    residual_px, chi2_per_dof, spread_mm, uncertainty_mm as in the module docstring (NaN
    where not reached); candidate: the pose before the trust checks (None if none), for
    diagnostics only; reason: why it is LOST ("" when OK).
    """

    status: str
    world_k_from_reference: Rigid3 | None
    inlier: np.ndarray
    found: int
    residual_mm: float
    residual_px: float
    chi2_per_dof: float
    spread_mm: float
    uncertainty_mm: float
    covariance: np.ndarray
    candidate: Rigid3 | None
    reason: str = ""
    used: np.ndarray | None = None
    model_error_mm: float = math.nan

    def __bool__(self) -> bool:
        return self.status == STATUS_OK

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier))


def _lost(n: int, found: int, reason: str, candidate=None, **kw) -> MotionEstimate:
    vals = dict(residual_mm=math.nan, residual_px=math.nan, chi2_per_dof=math.nan,
                spread_mm=math.nan, uncertainty_mm=math.nan)
    vals.update(kw)
    inl = vals.pop("inlier", np.zeros(n, bool))
    cov = vals.pop("covariance", np.full((6, 6), np.nan))
    used = vals.pop("used", None)
    e = vals.pop("model_error_mm", math.nan)
    return MotionEstimate(STATUS_LOST, None, inl, found, candidate=candidate, covariance=cov,
                          reason=reason, used=used, model_error_mm=e, **vals)


def _spread(points: np.ndarray) -> float:
    if len(points) < 3:
        return 0.0
    ev = np.linalg.eigvalsh(np.cov((points - points.mean(axis=0)).T))
    return float(math.sqrt(max(ev[1], 0.0)))


def _view_chi2(cams, X, px, obs, S_ref, sigma: float, pose: Rigid3) -> np.ndarray:
    """(C, N) squared Mahalanobis residual of every observation under ``pose`` (its
    covariance sigma^2 I + J R S R^T J^T); inf where not observed."""
    out = np.full(obs.shape, np.inf)
    x = pose.apply(X)
    S = np.einsum("ij,njk,lk->nil", pose.R, S_ref, pose.R)
    for ci, cam in enumerate(cams):
        o = obs[ci]
        if not o.any():
            continue
        proj, J = projection_jacobian(cam, x[o])
        r = proj - px[ci, o]
        C = sigma ** 2 * np.eye(2) + np.einsum("nai,nij,nbj->nab", J, S[o], J)
        m = np.einsum("na,nab,nb->n", r, np.linalg.inv(C), r)
        out[ci, o] = np.where(np.isfinite(m), m, np.inf)
    return out


def _model_error(d: np.ndarray, cov: np.ndarray, options: MotionOptions) -> float:
    """The model error (mm) the residuals ``d`` (M, 3) show beyond their measurement
    covariances ``cov`` (M, 3, 3): robust (the median residual length, so up to half of
    them may be wrong matches), within [model_error_mm, max_model_error_mm]."""
    if len(d) == 0:
        return options.model_error_mm
    s2 = (np.median(np.linalg.norm(d, axis=1)) / MEDIAN_NORM_3D) ** 2
    noise = np.median(np.trace(cov, axis1=1, axis2=2) / 3.0)
    e = math.sqrt(max(s2 - noise, 0.0))
    return float(min(max(e, options.model_error_mm), options.max_model_error_mm))


def _isotropic_pose(X, Y, S):
    """The least-squares rigid motion ``Y ~ R X + t`` (Kabsch, every point alike) and its
    (6, 6) covariance (``WeightedPose.covariance``'s parametrisation) for the covariances
    ``S`` (M, 3, 3) of ``Y - R X - t``: ``H^-1 (sum B^T S B) H^-1``, B = [-[R x]x, I]."""
    al = align(X, Y)
    if not al:
        return None, None
    pose = al.dst_from_src
    xr = X @ pose.R.T
    B = np.concatenate([-skew_rows(xr), np.broadcast_to(np.eye(3), (len(X), 3, 3))], axis=2)
    H = np.einsum("nai,naj->ij", B, B)
    if np.linalg.cond(H) > 1e12:
        return None, None
    Hi = np.linalg.inv(H)
    return pose, Hi @ np.einsum("nai,nab,nbj->ij", B, S, B) @ Hi


def estimate_motion(grid, cameras: Sequence[Camera], pixels, *, options: MotionOptions,
                    rng: np.random.Generator) -> MotionEstimate:
    """The motion of ``grid`` (``skin.reference_grid.ReferenceGrid``) from its features'
    ``pixels`` (C, N, 2) in ``cameras`` (the grid's, in order). See the module docstring."""
    cams = list(cameras)
    X = grid.points_mm
    N, C = len(X), len(cams)
    px = np.asarray(pixels, np.float64)
    if px.shape != (C, N, 2):
        raise ValueError(f"pixels: expected shape ({C}, {N}, 2), got {px.shape}")
    obs = np.all(np.isfinite(px), axis=2)
    n_views = obs.sum(axis=0)
    found = int(np.count_nonzero(n_views))
    sigma = float(grid.sigma_px)
    e2 = options.model_error_mm ** 2
    S_ref = grid.cov_mm2 + e2 * np.eye(3)
    multi = np.flatnonzero(n_views >= 2)
    if len(multi) < 3:
        return _lost(N, found, f"{len(multi)} features found in two or more cameras")
    tri = triangulate_points(cams, px[:, multi])
    good = (np.all(np.isfinite(tri.points), axis=1)
            & (tri.rms_px <= options.max_triangulation_rms_px))
    multi, Y = multi[good], tri.points[good]
    if len(multi) < 3:
        return _lost(N, found, f"{len(multi)} consistent multi-view features")
    S_k = point_covariance(cams, Y, sigma_px=sigma, observed=obs[:, multi])
    W = np.linalg.inv(S_ref[multi] + S_k)
    ms = fit_rigid_msac(X[multi], Y, information=W, threshold=options.msac_threshold, rng=rng,
                        max_iterations=options.msac_max_iterations,
                        min_inliers=options.min_inliers)
    if ms.params is None:
        return _lost(N, found, f"MSAC: {ms.reason}")
    pose = ms.params
    e_eff = options.model_error_mm
    if options.adaptive_model_error:
        e_eff = _model_error(Y - pose.apply(X[multi]), grid.cov_mm2[multi] + S_k, options)
        S_ref = grid.cov_mm2 + e_eff ** 2 * np.eye(3)
    # every observation is judged on its own (a hand hides a feature in one camera, the
    # window there finds something else): kept if its residual is within the chi^2(2)
    # bound under the pose; the pose is refined on the kept ones, until they are stable
    b2 = chi2_dist.ppf(options.inlier_quantile, 2)
    used = obs & (_view_chi2(cams, X, px, obs, S_ref, sigma, pose) <= b2)
    res = None
    for _ in range(5):
        res = refine_pose_weighted(cams, X, np.where(used[..., None], px, np.nan), pose,
                                   sigma_px=sigma, point_covariance=S_ref)
        if not res:
            return _lost(N, found, "refinement failed (degenerate inliers)", candidate=pose)
        pose = res.world_from_object
        new = obs & (_view_chi2(cams, X, px, obs, S_ref, sigma, pose) <= b2)
        if np.array_equal(new, used):
            break
        used = new
        if np.count_nonzero(used.any(axis=0)) < 3:
            return _lost(N, found, "too few inliers after refinement", candidate=pose)
    else:
        res = refine_pose_weighted(cams, X, np.where(used[..., None], px, np.nan), pose,
                                   sigma_px=sigma, point_covariance=S_ref, max_iterations=0)
    use = used.any(axis=0)
    dof = 2.0 * used.sum(axis=0)
    n_inl = int(np.count_nonzero(use))
    # the features with two or more inlier views, triangulated from those views only (an
    # outlier view along the epipolar line would move the point in depth with no
    # reprojection error to show it)
    m_in = np.flatnonzero(used.sum(axis=0) >= 2)
    Yi = (triangulate_points(cams, np.where(used[:, m_in, None], px[:, m_in], np.nan)).points
          if len(m_in) else np.zeros((0, 3)))
    pose_cov = res.covariance
    chi2_used = res.chi2
    if options.isotropic_pose:
        ok = np.all(np.isfinite(Yi), axis=1)
        S = np.einsum("ij,njk,lk->nil", pose.R, S_ref[m_in[ok]], pose.R) + point_covariance(
            cams, Yi[ok], sigma_px=sigma, observed=used[:, m_in[ok]])
        iso, iso_cov = None, None
        if options.patch_degree is not None:
            pm = patch_rigid_motion(X[m_in[ok]], Yi[ok], pose, information=np.linalg.inv(S),
                                    covariance=S, degree=options.patch_degree,
                                    cutoff=options.patch_cutoff,
                                    step_mm=options.patch_step_mm,
                                    selection=options.patch_selection)
            if pm:
                iso, iso_cov = pm.pose, pm.covariance
        if iso is None and np.count_nonzero(ok) >= 3:
            iso, iso_cov = _isotropic_pose(X[m_in[ok]], Yi[ok], S)
        if iso is None:
            return _lost(N, found, "too few multi-view inliers for the pose", candidate=pose)
        pose, pose_cov = iso, iso_cov
        chi2_used = np.where(used, _view_chi2(cams, X, px, obs, S_ref, sigma, pose),
                             0.0).sum(axis=0)
    # residuals
    moved = pose.apply(X)
    d3 = np.linalg.norm(Yi - moved[m_in], axis=1) if len(m_in) else np.zeros(0)
    residual_mm = float(np.sqrt(np.mean(d3 ** 2))) if len(d3) else math.nan
    r2, n_obs = 0.0, 0
    for ci, cam in enumerate(cams):
        o = used[ci]
        if o.any():
            r2 += float(np.sum((cam.project(moved[o]) - px[ci, o]) ** 2))
            n_obs += int(o.sum())
    residual_px = math.sqrt(r2 / max(n_obs, 1))
    chi2_per_dof = float(np.sum(chi2_used[use]) / max(np.sum(dof[use]) - 6, 1))
    spread = _spread(X[use])
    cov_t = point_covariance_under_pose(pose, pose_cov, grid.target_mm)
    unc = float(math.sqrt(max(np.trace(cov_t), 0.0)))
    stats = dict(residual_mm=residual_mm, residual_px=residual_px, chi2_per_dof=chi2_per_dof,
                 spread_mm=spread, uncertainty_mm=unc, inlier=use, covariance=pose_cov,
                 used=used, model_error_mm=e_eff)
    checks = [
        (n_inl >= options.min_inliers, f"{n_inl} inliers < {options.min_inliers}"),
        (n_inl >= options.min_inlier_ratio * found,
         f"{n_inl} inliers of {found} found features (< {options.min_inlier_ratio:.0%})"),
        (spread >= options.min_spread_mm,
         f"inliers spread {spread:.1f} mm < {options.min_spread_mm} mm"),
        (not residual_mm > options.max_residual_mm,
         f"residual {residual_mm:.3f} mm > {options.max_residual_mm} mm"),
        (chi2_per_dof <= options.max_chi2_per_dof,
         f"chi2/dof {chi2_per_dof:.2f} > {options.max_chi2_per_dof}"),
        (unc <= options.max_uncertainty_mm,
         f"predicted uncertainty {unc:.3f} mm > {options.max_uncertainty_mm} mm"),
    ]
    failed = [why for ok, why in checks if not ok]
    if failed:
        return _lost(N, found, "; ".join(failed), candidate=pose, **stats)
    return MotionEstimate(STATUS_OK, pose, use, found, residual_mm, residual_px, chi2_per_dof,
                          spread, unc, pose_cov, pose, used=used, model_error_mm=e_eff)
