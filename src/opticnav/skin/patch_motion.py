"""The rigid motion of a skin patch that also deforms, from features scattered over it.

``patch_rigid_motion(X, Y, pose0, ...)``: X (M, 3) reference points of the patch, Y (M, 3)
the same features measured in a later frame, ``pose0`` a first rigid estimate (the
inliers' maximum-likelihood pose). Returns the patch's rigid motion, its covariance and the
features' robust weights.

Why not the least-squares rigid fit of the features themselves: the skin breathes, and on
a curved body it stretches (a cylinder's radius grows: its skin moves along its normal,
by tenths of a mm, and stretches across the spine). The least-squares rigid motion of a
stretching patch depends on where the points it is fitted to lie: two samplings of the
same patch give rigid motions that differ by hundredths of a degree (measured on a
realistic breathing cylinder, seed 74, exact motion of the points: the grid's 340 SURF
features against the truth's 275 moles and spots, 0.003 / 0.016 / 0.030 deg in three
frames; a dense uniform sampling of the patch against the same truth 0.002 / 0.007 /
0.011 deg). So the features' rigid fit is the rigid motion of *where the features happen
to be*, and any weighting (by covariance, by quality) moves it further; and a rigid fit
cannot give its noisy features (on realistic skin, many SURF features are localized
several times worse, mostly in depth, than the moles) less weight without that bias.

So the motion is separated from the deformation:

1. **Smooth displacement field**: the residuals ``r = Y - pose0(X)`` are fitted by a
   polynomial field of ``degree`` (2: quadratic; each of the three components) in the
   patch's coordinates (its principal axes), by weighted least squares under the
   features' information matrices ``information`` (M, 3, 3) (identity: every feature
   alike), robustly: Tukey's biweight on the whitened residual length, ``cutoff`` times
   its robust scale (median length / the median of a 3-D standard normal vector), iterated
   (``iterations``). A feature whose error is larger than the others' (a highlight, a
   stain edge, a hair) then counts less, whatever the deformation, because the
   deformation is in the model and not in its residual.
2. **The rigid motion of the patch**: the least-squares rigid motion (Kabsch) of a dense
   uniform sampling (``step_mm``) of the patch (the features' convex hull in patch
   coordinates, on the quadratic height surface through them) to its positions under
   ``pose0`` plus the fitted field: every area of the patch counts alike, whichever
   features were found where.

The covariance is the linearised estimator's, ``K (sum A^T W S W A) K^T``, under the
features' covariances ``covariance`` (M, 3, 3) (the parametrisation of
``WeightedPose.covariance``: rotation about the world origin, then translation).

With fewer points than ``points_per_coefficient`` times the field's coefficients per
component, the degree is lowered; below degree 1 (fewer than 12 points by default), or for
degenerate points, the result is falsy (the caller falls back to the points' own rigid
fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.rotation import skew_rows
from opticnav.skin.grid_selection import patch_frame

__all__ = ["PatchMotion", "patch_rigid_motion", "MEDIAN_NORM_3D"]

#: the median length of a 3-D standard normal vector
MEDIAN_NORM_3D = 1.5382


@dataclass(frozen=True, eq=False)
class PatchMotion:
    """The patch's rigid motion (None: degenerate points; the result is then falsy),
    its (6, 6) covariance, the features' final robust weights (M,) in [0, 1] and the
    field's degree used."""

    pose: Rigid3 | None
    covariance: np.ndarray
    weights: np.ndarray
    degree: int

    def __bool__(self) -> bool:
        return self.pose is not None


def _basis(ab: np.ndarray, degree: int) -> np.ndarray:
    a, b = ab[:, 0], ab[:, 1]
    cols = [np.ones_like(a)]
    for d in range(1, degree + 1):
        cols += [a ** (d - i) * b ** i for i in range(d + 1)]
    return np.column_stack(cols)


def _kron_sum(phi: np.ndarray, M: np.ndarray) -> np.ndarray:
    """sum_n kron(phi_n phi_n^T, M_n): (3k, 3k), the normal matrix of the field whose
    coefficient (l, j) (index 3 l + j) is the j-th component's l-th basis function, under
    the (M, 3, 3) weights M_n."""
    n, k = phi.shape
    pp = (phi[:, :, None] * phi[:, None, :]).reshape(n, k * k)
    out = np.einsum("np,nq->pq", pp, M.reshape(n, 9)).reshape(k, k, 3, 3)
    return out.transpose(0, 2, 1, 3).reshape(3 * k, 3 * k)


def _failed(m: int, degree: int) -> PatchMotion:
    return PatchMotion(None, np.full((6, 6), np.nan), np.zeros(m), degree)


def patch_rigid_motion(X, Y, pose0: Rigid3, *, information, covariance, degree: int,
                       cutoff: float, step_mm: float, iterations: int = 5,
                       points_per_coefficient: float = 4.0) -> PatchMotion:
    """The rigid motion of the patch the features X -> Y lie on (module docstring)."""
    X = np.asarray(X, np.float64)
    Y = np.asarray(Y, np.float64)
    m = len(X)
    W0 = np.asarray(information, np.float64)
    S = np.asarray(covariance, np.float64)
    if X.shape != (m, 3) or Y.shape != (m, 3) or W0.shape != (m, 3, 3) or S.shape != (m, 3, 3):
        raise ValueError(f"X, Y (M, 3), information, covariance (M, 3, 3) expected, got "
                         f"{X.shape}, {Y.shape}, {W0.shape}, {S.shape}")
    deg = int(degree)
    while deg > 0 and m < points_per_coefficient * (deg + 1) * (deg + 2) / 2:
        deg -= 1
    if deg < 1:
        return _failed(m, deg)
    centre, axes = patch_frame(X)
    P = (X - centre) @ axes
    half = float(np.max(np.abs(P[:, :2])))
    if not half > 0:
        return _failed(m, deg)
    ab = P[:, :2] / half  # coordinates in [-1, 1]: a well-conditioned basis
    phi = _basis(ab, deg)
    k = phi.shape[1]
    r = Y - pose0.apply(X)
    w = np.ones(m)
    C = np.zeros((k, 3))  # the field at a point: phi @ C
    for _ in range(max(int(iterations), 1)):
        W = W0 * w[:, None, None]
        N = _kron_sum(phi, W)
        if np.linalg.cond(N) > 1e12:
            return _failed(m, deg)
        Wr = np.einsum("nab,nb->na", W, r)
        C = np.linalg.solve(N, np.einsum("nk,na->ka", phi, Wr).ravel()).reshape(k, 3)
        res = r - phi @ C
        length = np.sqrt(np.maximum(np.einsum("na,nab,nb->n", res, W0, res), 0.0))
        scale = np.median(length) / MEDIAN_NORM_3D
        if not scale > 0:
            break
        u = length / (cutoff * scale)
        new = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
        if np.count_nonzero(new) < 3:
            break
        if np.allclose(new, w, atol=1e-3):
            break
        w = new
    # the patch: a uniform sampling of the points' hull, on the quadratic surface through them
    from scipy.spatial import ConvexHull  # lazily: the skin command loads no scipy.spatial

    try:
        hull = ConvexHull(P[:, :2])
    except Exception:  # scipy's QhullError: collinear patch coordinates
        return _failed(m, deg)
    lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
    g = np.stack(np.meshgrid(np.arange(lo[0], hi[0] + step_mm, step_mm),
                             np.arange(lo[1], hi[1] + step_mm, step_mm)), -1).reshape(-1, 2)
    eq = hull.equations  # inside: n . x + d <= 0 for every edge
    g = g[np.all(g @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1)]
    if len(g) < 3:
        return _failed(m, deg)
    hc, *_ = np.linalg.lstsq(_basis(ab, 2), P[:, 2], rcond=None)
    gab = g / half
    height = _basis(gab, 2) @ hc
    xs = centre + np.column_stack([g, height]) @ axes.T
    phi_s = _basis(gab, deg)
    al = align(xs, pose0.apply(xs) + phi_s @ C)
    if not al:
        return _failed(m, deg)
    pose = al.dst_from_src
    # covariance of the linearised estimator: pose = K r, K = Hs^-1 (sum Bs^T As) N^-1 A^T W
    # (As, A: the field's design at the samples and the points; Bs = [-[R x]x, I]; W the
    # weights of the last fit)
    xr = xs @ pose0.R.T
    Bs = np.concatenate([-skew_rows(xr), np.broadcast_to(np.eye(3), (len(xs), 3, 3))], axis=2)
    # sums over the samples by einsum's own loop, not BLAS: a threaded BLAS product with a
    # long inner dimension stalls for up to a second on a loaded machine
    Hs = np.einsum("nai,naj->ij", Bs, Bs)
    # (sum Bs^T As)[i, 3 l + j] = sum_s Bs[s, j, i] phi_s[s, l]
    BsAs = np.einsum("sji,sl->ilj", Bs, phi_s)
    W = W0 * w[:, None, None]
    K = np.linalg.solve(Hs, BsAs.reshape(6, 3 * k)) @ np.linalg.inv(_kron_sum(phi, W))
    cov = K @ _kron_sum(phi, np.einsum("nab,nbc,ncd->nad", W, S, W)) @ K.T
    if not np.all(np.isfinite(cov)):
        return _failed(m, deg)
    return PatchMotion(pose, cov, w, deg)

