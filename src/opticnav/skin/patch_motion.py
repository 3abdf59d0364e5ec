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
3. **How much deformation the evidence supports** (``selection``): the field's
   complexity follows the frame's data instead of a fixed degree. Under the same robust
   weights, the models are, simplest first: no deformation (the weighted least-squares
   rigid correction of the residuals), then the fields of degree 1 .. ``degree``. Each
   gives the patch's pose as a linear function of the residuals (``pose = sum_n G_n
   r_n``, linearised), so the change of the pose from one model to the next, ``dp``, has
   the covariance ``V = s^2 sum_n dG_n S_n dG_n^T`` (``s``: the robust scale of the
   whitened residuals, 1 when the covariances are right). Without that deformation both
   models are consistent, so ``T = dp^T V^+ dp`` is Hausman's statistic, chi^2 with
   ``q = rank V`` (<= 6) degrees of freedom. ``"shrink"`` (the default): the step is kept
   with James-Stein's positive-part factor ``max(0, 1 - (q - 2) / T)`` (no stretch in
   evidence: the simpler, less variable pose; a clear stretch: all of it; no threshold
   to tune and no jump between models); ``"test"``: kept whole if ``T`` exceeds chi^2's
   95 % quantile, else dropped; ``"fixed"``: the field of ``degree``, whatever the
   evidence. ``PatchMotion.factors`` are the factors of the steps (rigid -> 1, 1 -> 2, ..).
   Chosen on the diagnosis and tuning seeds (74, 91, 92): "shrink", "test" and degree 1
   alone were within 0.0002 deg RMS of each other there (0.013 deg, both detectors),
   the fixed degree 2 0.0135 deg; the no-deformation step is always kept there (a
   breathing cylinder stretches; factor >= 0.98); on a rigid plane (analytic, the tests)
   the shrinkage lowers the rotation error by ~10 % against the fixed degree 2.

The covariance is the linearised estimator's, ``sum_n G_n S_n G_n^T`` (the factors taken
as fixed), under the features' covariances ``covariance`` (M, 3, 3) (the parametrisation
of ``WeightedPose.covariance``: rotation about the world origin, then translation).
The sums over the patch's samples are closed-form from their moments.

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

__all__ = ["PatchMotion", "patch_rigid_motion", "MEDIAN_NORM_3D", "SELECTIONS"]

#: the median length of a 3-D standard normal vector
MEDIAN_NORM_3D = 1.5382


@dataclass(frozen=True, eq=False)
class PatchMotion:
    """The patch's rigid motion (None: degenerate points; the result is then falsy),
    its (6, 6) covariance, the features' final robust weights (M,) in [0, 1], the
    field's highest degree and the factors each more complex model's change of the pose
    was kept with (module docstring, step 3; empty for ``"fixed"``)."""

    pose: Rigid3 | None
    covariance: np.ndarray
    weights: np.ndarray
    degree: int
    factors: tuple[float, ...] = ()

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
    return PatchMotion(None, np.full((6, 6), np.nan), np.zeros(m), degree, ())


#: how the field's higher degrees are admitted (``patch_rigid_motion(selection=...)``)
SELECTIONS = ("fixed", "shrink", "test")

#: chi^2 quantiles at 95 %, by degrees of freedom (the ``"test"`` selection)
_CHI2_95 = {1: 3.841, 2: 5.991, 3: 7.815, 4: 9.488, 5: 11.070, 6: 12.592}


def _field_step(phi, W, r, Lsamp):
    """The degree's field (C (k, 3)), its pose correction (6,) (linearised), and the
    influence (m, 6, 3) of each feature's residual on that correction."""
    k = phi.shape[1]
    N = _kron_sum(phi, W)
    if np.linalg.cond(N) > 1e12:
        return None
    Wr = np.einsum("nab,nb->na", W, r)
    C = np.linalg.solve(N, np.einsum("nk,na->ka", phi, Wr).ravel()).reshape(k, 3)
    M = np.linalg.solve(N, Lsamp.T).T.reshape(6, k, 3)  # L N^-1 (N symmetric)
    G = np.einsum("ilj,nl->nij", M, phi) @ W
    return C, Lsamp @ C.ravel(), G


def patch_rigid_motion(X, Y, pose0: Rigid3, *, information, covariance, degree: int,
                       cutoff: float, step_mm: float, selection: str = "shrink",
                       iterations: int = 5,
                       points_per_coefficient: float = 4.0) -> PatchMotion:
    """The rigid motion of the patch the features X -> Y lie on (module docstring)."""
    if selection not in SELECTIONS:
        raise ValueError(f"selection: expected one of {SELECTIONS}, got {selection!r}")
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
    scale = 1.0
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
        s = np.median(length) / MEDIAN_NORM_3D
        if not s > 0:
            break
        scale = float(s)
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
    # the linearised rigid motion of the samples under a field: pose = L vec(C),
    # L = Hs^-1 sum Bs^T As (As: the field's design at the samples; Bs = [-[R x]x, I]), in
    # closed form from the samples' moments: Hs = [[sum |x|^2 I - x x^T, [sum x]x],
    # [-[sum x]x, n I]], (sum Bs^T As)[:, 3 l + j] = ([q_l]x[:, j]; e_j sum phi_l),
    # q_l = sum x phi_l (sums by einsum's own loop, not BLAS: a threaded BLAS product with
    # a long inner dimension stalls for up to a second on a loaded machine)
    xr = xs @ pose0.R.T
    sxx = np.einsum("sa,sb->ab", xr, xr)
    sx = xr.sum(axis=0)
    ksx = skew_rows(sx[None])[0]
    Hs = np.block([[np.trace(sxx) * np.eye(3) - sxx, ksx], [-ksx, len(xr) * np.eye(3)]])
    q = np.einsum("sl,sa->la", phi_s, xr)
    BsAs = np.concatenate([skew_rows(q).transpose(1, 0, 2),
                           np.einsum("l,aj->alj", phi_s.sum(axis=0), np.eye(3))])
    L = np.linalg.solve(Hs, BsAs.reshape(6, 3 * k))
    W = W0 * w[:, None, None]
    # the models, simplest first, under the same robust weights: (the field at the samples,
    # the pose's linearised correction (6,), each feature's influence on it (m, 6, 3))
    nb = [(d + 1) * (d + 2) // 2 for d in range(deg + 1)]
    levels = []
    if selection != "fixed":
        # no deformation: the weighted least-squares rigid correction of the residuals
        # (the points' Jacobian is the samples' Bs at the points)
        Bp = np.concatenate([-skew_rows(X @ pose0.R.T), np.broadcast_to(np.eye(3), (m, 3, 3))],
                            axis=2)
        BW = np.einsum("nai,nab->nib", Bp, W)
        Hp = np.einsum("nia,naj->ij", BW, Bp)
        Gr = np.linalg.solve(Hp, BW.transpose(1, 0, 2).reshape(6, 3 * m)).reshape(6, m, 3)
        Gr = Gr.transpose(1, 0, 2)
        pr = np.einsum("nia,na->i", Gr, r)
        levels.append((np.cross(pr[:3], xr) + pr[3:], pr, Gr))
    for d in range(1, deg + 1):
        step = _field_step(phi[:, :nb[d]], W, r, L.reshape(6, k, 3)[:, :nb[d]].reshape(6, -1))
        if step is None:
            return _failed(m, deg)
        levels.append((phi_s[:, :nb[d]] @ step[0],) + step[1:])
    if selection == "fixed":
        levels = levels[-1:]  # the degree asked for, whatever the evidence
    F, p_f, G_f = levels[0]
    factors = []
    for F_d, p_d, G_d in levels[1:]:
        # a more complex model's change of the pose, against its own noise (a Hausman test:
        # both are consistent without that deformation): James-Stein's positive-part
        # shrinkage ("shrink"), or kept at 95 % ("test")
        dG = G_d - G_f
        V = scale ** 2 * np.einsum("nia,nja->ij", dG @ S, dG)
        dp = p_d - p_f
        ev, vec = np.linalg.eigh(V)
        keep = ev > 1e-9 * max(ev[-1], 1e-300)
        q = int(np.count_nonzero(keep))
        z = vec[:, keep].T @ dp
        T = float(np.sum(z * z / ev[keep]))
        if selection == "shrink":
            c = max(0.0, 1.0 - max(q - 2, 0) / T) if T > 0 else 0.0
        else:
            c = 1.0 if T > _CHI2_95.get(q, 12.592) else 0.0
        factors.append(c)
        F = F + c * (F_d - F)
        p_f = p_f + c * (p_d - p_f)
        G_f = G_f + c * (G_d - G_f)
    al = align(xs, pose0.apply(xs) + F)
    if not al:
        return _failed(m, deg)
    pose = al.dst_from_src
    # covariance of the linearised estimator: pose = sum_n G_n r_n
    cov = np.einsum("nia,nja->ij", G_f @ S, G_f)
    if not np.all(np.isfinite(cov)):
        return _failed(m, deg)
    return PatchMotion(pose, cov, w, deg, tuple(factors))
