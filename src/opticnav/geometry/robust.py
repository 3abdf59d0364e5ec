"""Robust model fitting: MSAC (Torr & Zisserman, 2000), generic over models.

MSAC is RANSAC with a truncated quadratic cost: a sample's model is scored by
``sum(min(r_i**2, T**2))`` over all data, where ``r_i`` are the model's residuals
and ``T`` is the inlier threshold (in the model's residual units). The inliers
of the best model are the data with ``r_i <= T``; optionally the model is refitted
on them (least squares) until the inlier set stops changing.

A model is anything satisfying the ``Model`` protocol: ``min_samples``,
``fit(data) -> params | None`` (``None`` for a degenerate sample) and
``residuals(params, data) -> (N,)``. Data is an array whose first axis indexes
the observations (e.g. (N, 3) points, or (N, 4) stacked correspondences).

Models here: ``PlaneModel`` (residual: point-plane distance, mm),
``QuadricModel`` (general quadric, Taubin-fitted, residual: first-order geometric
distance, mm) and ``RigidModel`` (a rigid motion from 3-D/3-D correspondences, residual:
the distance, or with information matrices the Mahalanobis distance).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from opticnav._checks import as_array, as_points
from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.rotation import matrix_from_rodrigues, project_to_rotation, skew_rows

P = TypeVar("P")


class Model(Protocol[P]):
    """What ``msac`` needs from a model."""

    min_samples: int

    def fit(self, data: np.ndarray) -> P | None:
        """Least-squares fit to ``len(data) >= min_samples`` observations; None if degenerate."""
        ...

    def residuals(self, params: P, data: np.ndarray) -> np.ndarray:
        """(N,) non-negative residuals in the model's units."""
        ...


@dataclass(frozen=True)
class MsacOptions:
    """Options of ``msac``.

    threshold: inlier threshold in the model's residual units (mm for planes and
        quadrics, px for the fundamental matrix's Sampson error); > 0.
    max_iterations: hard cap on the number of random samples; >= 1.
    confidence: probability of drawing at least one all-inlier sample, used for
        the adaptive iteration count; in (0, 1).
    min_inliers: fewest inliers for success (None: the model's min_samples).
    refit: refit the best model on its inliers (least squares), repeatedly, until the
        inlier set stops changing or ``max_refits`` is reached.
    max_refits: >= 1.
    """

    threshold: float
    max_iterations: int = 1000
    confidence: float = 0.999
    min_inliers: int | None = None
    refit: bool = True
    max_refits: int = 5

    def __post_init__(self):
        t = float(self.threshold)
        if not (math.isfinite(t) and t > 0):
            raise ValueError(
                f"MsacOptions.threshold: must be finite and > 0, got {self.threshold!r}")
        object.__setattr__(self, "threshold", t)
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(
                f"MsacOptions.max_iterations: must be an integer >= 1, got {self.max_iterations!r}")
        object.__setattr__(self, "max_iterations", int(self.max_iterations))
        c = float(self.confidence)
        if not (0.0 < c < 1.0):
            raise ValueError(f"MsacOptions.confidence: must be in (0, 1), got {self.confidence!r}")
        object.__setattr__(self, "confidence", c)
        if self.min_inliers is not None:
            if int(self.min_inliers) != self.min_inliers or self.min_inliers < 1:
                raise ValueError(
                    f"MsacOptions.min_inliers: must be an integer >= 1, got {self.min_inliers!r}")
            object.__setattr__(self, "min_inliers", int(self.min_inliers))
        if int(self.max_refits) != self.max_refits or self.max_refits < 1:
            raise ValueError(
                f"MsacOptions.max_refits: must be an integer >= 1, got {self.max_refits!r}")
        object.__setattr__(self, "max_refits", int(self.max_refits))


@dataclass(frozen=True, eq=False)
class MsacResult(Generic[P]):
    """Result of ``msac``; falsy (``ok=False``) when no acceptable model was found."""

    params: P | None
    inliers: np.ndarray  # (N,) bool
    residuals: np.ndarray  # (N,) residuals of ``params`` (NaN on failure)
    n_iterations: int
    cost: float  # MSAC cost of ``params`` (sum of truncated squared residuals)
    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def required_iterations(inlier_ratio: float, min_samples: int, confidence: float) -> float:
    """Samples needed to draw one all-inlier sample with probability ``confidence``."""
    p_good = inlier_ratio**min_samples
    if p_good >= 1.0:
        return 1.0
    if p_good <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log1p(-p_good)


def msac(model: Model[P], data, *, options: MsacOptions, rng: np.random.Generator) -> MsacResult[P]:
    """Robustly fit ``model`` to ``data`` (first axis = observations) with MSAC.

    The iteration count adapts to the best inlier ratio seen so far (capped at
    ``options.max_iterations``). Never raises on degenerate data: returns a falsy
    result with a ``reason``.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng: expected a numpy.random.Generator")
    data = np.asarray(data, dtype=np.float64)
    if data.ndim < 1:
        raise ValueError(f"data: expected an array with observations on axis 0, got {data.shape}")
    n = len(data)
    s = int(model.min_samples)
    min_inl = options.min_inliers if options.min_inliers is not None else s
    t2 = options.threshold**2

    def fail(reason: str, iters: int) -> MsacResult[P]:
        return MsacResult(None, np.zeros(n, bool), np.full(n, np.nan), iters, math.inf, False,
                          reason)

    if n < s or n < min_inl:
        return fail(f"too few observations ({n} < {max(s, min_inl)})", 0)
    finite = np.all(np.isfinite(data.reshape(n, -1)), axis=1)

    def score(params) -> tuple[float, np.ndarray]:
        r = np.asarray(model.residuals(params, data), dtype=np.float64)
        r = np.where(finite & np.isfinite(r), r, np.inf)
        return float(np.sum(np.minimum(r * r, t2))), r

    best_cost = math.inf
    best_params = None
    best_r = None
    needed = float(options.max_iterations)
    it = 0
    while it < min(needed, options.max_iterations):
        it += 1
        idx = rng.choice(n, size=s, replace=False)
        sample = data[idx]
        if not np.all(np.isfinite(sample)):
            continue
        params = model.fit(sample)
        if params is None:
            continue
        cost, r = score(params)
        if cost < best_cost:
            best_cost, best_params, best_r = cost, params, r
            ratio = np.count_nonzero(r <= options.threshold) / n
            needed = required_iterations(ratio, s, options.confidence)
    if best_params is None:
        return fail("every sample was degenerate", it)

    inl = best_r <= options.threshold
    if options.refit:
        for _ in range(options.max_refits):
            if np.count_nonzero(inl) < s:
                break
            params = model.fit(data[inl])
            if params is None:
                break
            cost, r = score(params)
            new_inl = r <= options.threshold
            if cost > best_cost and np.count_nonzero(new_inl) < np.count_nonzero(inl):
                break  # the refit made things worse: keep the sample's model
            best_cost, best_params, best_r = cost, params, r
            if np.array_equal(new_inl, inl):
                break
            inl = new_inl
        inl = best_r <= options.threshold
    if np.count_nonzero(inl) < min_inl:
        return MsacResult(best_params, inl, best_r, it, best_cost, False,
                          f"too few inliers ({np.count_nonzero(inl)} < {min_inl})")
    return MsacResult(best_params, inl, best_r, it, best_cost, True)


# -- planes -------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Plane:
    """The plane ``normal . x = offset_mm`` (unit normal).

    Sign convention: ``offset_mm >= 0`` (the normal points away from the origin);
    for a plane through the origin the normal's largest component is positive.
    """

    normal: np.ndarray
    offset_mm: float

    def __post_init__(self):
        n = as_array(self.normal, (3,), "Plane.normal")
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            raise ValueError("Plane.normal: zero vector")
        n = n / norm
        d = float(self.offset_mm) / norm
        if d < 0 or (abs(d) < 1e-12 and n[np.argmax(np.abs(n))] < 0):
            n, d = -n, -d
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "offset_mm", d)

    @staticmethod
    def from_point_normal(point_mm, normal) -> Plane:
        n = as_array(normal, (3,), "normal")
        n = n / np.linalg.norm(n)
        return Plane(n, float(n @ as_array(point_mm, (3,), "point_mm")))

    @property
    def origin_mm(self) -> np.ndarray:
        """The plane's point nearest the world origin (3,)."""
        return self.offset_mm * self.normal

    def signed_distance(self, points) -> np.ndarray:
        """(N,) signed distances (mm), positive on the normal's side."""
        return as_points(points, 3, "points") @ self.normal - self.offset_mm

    def basis(self) -> np.ndarray:
        """(2, 3) orthonormal in-plane axes e1, e2 with e1 x e2 = normal."""
        n = self.normal
        helper = np.eye(3)[int(np.argmin(np.abs(n)))]
        e1 = np.cross(helper, n)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        return np.stack([e1, e2])

    def to_2d(self, points) -> np.ndarray:
        """Project (N, 3) points onto the plane: (N, 2) coordinates (mm) in ``basis()``."""
        p = as_points(points, 3, "points")
        return (p - self.origin_mm) @ self.basis().T

    def from_2d(self, uv) -> np.ndarray:
        """(N, 2) in-plane coordinates -> (N, 3) points on the plane."""
        q = as_points(uv, 2, "uv")
        return self.origin_mm + q @ self.basis()

    def project(self, points) -> np.ndarray:
        """Orthogonal projection of (N, 3) points onto the plane."""
        p = as_points(points, 3, "points")
        return p - self.signed_distance(p)[:, None] * self.normal


def _fit_plane_lsq(points: np.ndarray, *, rel_tol: float = 1e-9) -> Plane | None:
    if len(points) < 3 or not np.all(np.isfinite(points)):
        return None
    c = points.mean(axis=0)
    _, S, Vt = np.linalg.svd(points - c, full_matrices=False)
    if S[0] <= 0 or S[1] < rel_tol * S[0]:
        return None  # coincident or collinear
    n = Vt[2]
    return Plane(n, float(n @ c))


class PlaneModel:
    """Plane model for ``msac``: data (N, 3) mm, residual = |point-plane distance| (mm)."""

    min_samples = 3

    def fit(self, data: np.ndarray) -> Plane | None:
        return _fit_plane_lsq(data)

    def residuals(self, params: Plane, data: np.ndarray) -> np.ndarray:
        return np.abs(data @ params.normal - params.offset_mm)


def fit_plane(points) -> Plane | None:
    """Total-least-squares plane through (N, 3) points (SVD); None if < 3 or collinear."""
    return _fit_plane_lsq(as_points(points, 3, "points", allow_nan=False))


def fit_plane_msac(points, *, max_distance_mm: float, rng: np.random.Generator,
                   max_iterations: int = 1000, confidence: float = 0.999,
                   min_inliers: int | None = None) -> MsacResult[Plane]:
    """MSAC plane fit of (N, 3) points (mm); inliers lie within ``max_distance_mm``. Falsy on
    failure."""
    p = as_points(points, 3, "points")
    opts = MsacOptions(threshold=max_distance_mm, max_iterations=max_iterations,
                       confidence=confidence, min_inliers=min_inliers)
    return msac(PlaneModel(), p, options=opts, rng=rng)


# -- quadrics -----------------------------------------------------------------

def _quadric_design(q: np.ndarray) -> np.ndarray:
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    one = np.ones_like(x)
    return np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z,
                     2 * x, 2 * y, 2 * z, one], axis=1)


@dataclass(frozen=True, eq=False)
class Quadric:
    """The quadric surface ``Q(p) = u^T A u + 2 b . u + c = 0``, ``u = (p - origin_mm) / scale_mm``.

    Stored relative to a centre and scale (the fitted data's centroid and RMS radius)
    so that evaluating it near the data does not lose precision. The coefficient
    vector (the fit's unit singular vector) is defined up to scale: only the zero
    set matters, and ``distance`` is scale-invariant.
    """

    A: np.ndarray  # (3, 3) symmetric
    b: np.ndarray  # (3,)
    c: float
    origin_mm: np.ndarray  # (3,)
    scale_mm: float

    def value(self, points) -> np.ndarray:
        """(N,) algebraic value Q(p) (dimensionless, in the normalised frame)."""
        u = (as_points(points, 3, "points") - self.origin_mm) / self.scale_mm
        return np.einsum("ni,ij,nj->n", u, self.A, u) + 2 * u @ self.b + self.c

    def gradient(self, points) -> np.ndarray:
        """(N, 3) gradient dQ/dp (per mm)."""
        u = (as_points(points, 3, "points") - self.origin_mm) / self.scale_mm
        return 2 * (u @ self.A + self.b) / self.scale_mm

    def distance(self, points, *, iterations: int = 1) -> np.ndarray:
        """(N,) unsigned distance (mm) to the surface.

        ``iterations=1`` is the first-order (Sampson) distance |Q| / |grad Q|, whose
        relative error is about d / (2 R) for a surface of curvature radius R at
        distance d. More iterations walk the gradient to the surface (a few steps
        give the exact foot point distance for points near the surface).
        """
        p0 = as_points(points, 3, "points")
        p = p0.copy()
        for _ in range(max(1, int(iterations))):
            q = self.value(p)
            g = self.gradient(p)
            g2 = np.sum(g * g, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                p = p - (q / g2)[:, None] * g
        return np.linalg.norm(p - p0, axis=1)

    def normal(self, points) -> np.ndarray:
        """(N, 3) unit normals (gradient direction) at (or near) the surface."""
        g = self.gradient(points)
        return g / np.linalg.norm(g, axis=1, keepdims=True)


def _quadric_gradient_design(u: np.ndarray) -> tuple[np.ndarray, ...]:
    """d/dx, d/dy, d/dz of the first 9 columns of ``_quadric_design`` (the constant's is 0)."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    o, two = np.zeros_like(x), np.full_like(x, 2.0)
    return (np.stack([2 * x, o, o, 2 * y, 2 * z, o, two, o, o], axis=1),
            np.stack([o, 2 * y, o, 2 * x, o, 2 * z, o, two, o], axis=1),
            np.stack([o, o, 2 * z, o, 2 * x, 2 * y, o, o, two], axis=1))


def _fit_quadric_lsq(points: np.ndarray, *, rel_tol: float = 1e-9) -> Quadric | None:
    """Quadric through (N >= 9, 3) points, fitted on centred, scaled data.

    Nine points (a minimal MSAC sample): the quadric through them (the design matrix's null
    vector). More points: Taubin's fit (1991), min sum Q(p_i)^2 / sum |grad Q(p_i)|^2, the
    first-order approximation of the sum of squared geometric distances. NOT the plain
    algebraic fit (min sum Q^2 with |coefficients| = 1): that one is biased towards
    quadrics whose gradient is small over the data -- on a shallow skin patch it bends the
    sheet away from the data by up to ~1 mm (measured: median first-order distance of the
    true-surface points 0.34 mm after an algebraic refit of the MSAC inliers, 0.035 mm
    after Taubin's), so MSAC's refit on the inliers made things worse and was discarded,
    and the result was the quadric of one random 9-point sample, locally ~0.1-0.3 mm off.
    """
    if len(points) < 9 or not np.all(np.isfinite(points)):
        return None
    o = points.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((points - o) ** 2, axis=1))))
    if not s > 0:
        return None
    u = (points - o) / s
    D = _quadric_design(u)
    if len(D) < 10:  # a minimal sample: pad so that the SVD yields the null vector
        D = np.vstack([D, np.zeros((10 - len(D), 10))])
        _, S, Vt = np.linalg.svd(D, full_matrices=False)
        if S[-2] < rel_tol * S[0]:
            return None  # a family of quadrics fits (e.g. coplanar points)
        v = Vt[-1]
    else:
        # Taubin: the constant term is eliminated (c = -mean(D9) . v9), then
        # min |Dc v9|^2 / v9^T N v9 with N = sum of the gradient designs' Gram matrices;
        # N = L L^T, w = L^T v9: the smallest right singular vector of Dc L^-T.
        mu = D[:, :9].mean(axis=0)
        Dc = D[:, :9] - mu
        N = sum(G.T @ G for G in _quadric_gradient_design(u))
        try:
            L = np.linalg.cholesky(N)
        except np.linalg.LinAlgError:
            return None
        B = np.linalg.solve(L, Dc.T).T  # Dc L^-T
        _, S, Vt = np.linalg.svd(B, full_matrices=False)
        if S[-2] < rel_tol * S[0]:
            return None  # a family of quadrics fits (e.g. coplanar points)
        v9 = np.linalg.solve(L.T, Vt[-1])
        v = np.concatenate([v9, [-mu @ v9]])
        v /= np.linalg.norm(v)
    A = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    return Quadric(A, v[6:9].copy(), float(v[9]), o, s)


class QuadricModel:
    """General quadric for ``msac``: data (N, 3) mm, residual = first-order distance (mm).

    Choice (measured, see tests): the height-field quadratic z' = f(x', y') over the
    best plane cannot represent a cylinder (its x^4 / (8 R^3) term is ~0.8 mm over a
    200 mm patch of R = 250 mm), so the general quadric (10 coefficients; exact through a
    minimal sample, Taubin's fit on more points, centred, scaled data) is used; it
    contains the cylinder exactly.
    """

    min_samples = 9

    def fit(self, data: np.ndarray) -> Quadric | None:
        return _fit_quadric_lsq(data)

    def residuals(self, params: Quadric, data: np.ndarray) -> np.ndarray:
        return params.distance(data, iterations=1)


def fit_quadric(points) -> Quadric | None:
    """Least-squares quadric through (N >= 9, 3) points (Taubin's fit above 9); None if
    degenerate."""
    return _fit_quadric_lsq(as_points(points, 3, "points", allow_nan=False))


def fit_quadric_msac(points, *, max_distance_mm: float, rng: np.random.Generator,
                     max_iterations: int = 2000, confidence: float = 0.999,
                     min_inliers: int | None = None) -> MsacResult[Quadric]:
    """MSAC general-quadric fit of (N, 3) points (mm). Falsy on failure."""
    p = as_points(points, 3, "points")
    opts = MsacOptions(threshold=max_distance_mm, max_iterations=max_iterations,
                       confidence=confidence, min_inliers=min_inliers)
    return msac(QuadricModel(), p, options=opts, rng=rng)


@dataclass(frozen=True)
class FunctionModel(Generic[P]):
    """Adapter: a ``Model`` from two plain functions."""

    min_samples: int
    fit_fn: Callable[[np.ndarray], Any]
    residuals_fn: Callable[[Any, np.ndarray], np.ndarray]

    def fit(self, data: np.ndarray) -> P | None:
        return self.fit_fn(data)

    def residuals(self, params: P, data: np.ndarray) -> np.ndarray:
        return self.residuals_fn(params, data)


# -- rigid motions ------------------------------------------------------------------------

def _rigid_rows(src: np.ndarray, dst: np.ndarray, information: np.ndarray | None) -> np.ndarray:
    n = len(src)
    W = (np.broadcast_to(np.eye(3), (n, 3, 3)) if information is None else information)
    return np.concatenate([src, dst, W.reshape(n, 9)], axis=1)


def fit_rigid_weighted(src, dst, information=None, *, iterations: int = 5) -> Rigid3 | None:
    """``dst ≈ R src + t`` minimising ``sum d_i^T W_i d_i`` (d_i = dst_i - R src_i - t).

    src, dst (N >= 3, 3) mm; information W (N, 3, 3) symmetric positive definite (e.g. the
    inverse covariance of each correspondence's difference), None = identity (Kabsch).
    Kabsch start, then Gauss-Newton on the 6 pose parameters (left rotation perturbation).
    None for fewer than 3 points or a collinear set.
    """
    src = as_points(src, 3, "src", allow_nan=False)
    dst = as_points(dst, 3, "dst", allow_nan=False)
    if src.shape != dst.shape:
        raise ValueError(f"dst: expected shape {src.shape} like src, got {dst.shape}")
    a = align(src, dst)
    if not a:
        return None
    if information is None:
        return a.dst_from_src
    W = as_array(information, (len(src), 3, 3), "information")
    R, t = a.dst_from_src.R, a.dst_from_src.t
    for _ in range(int(iterations)):
        x = src @ R.T
        d = dst - x - t
        # d(p) = d + [x]_x w - dt for x -> exp(w) x + t + dt
        J = np.concatenate([skew_rows(x), np.broadcast_to(-np.eye(3), (len(x), 3, 3))],
                           axis=2)
        JW = np.einsum("nki,nkl->nil", J, W)
        H = np.einsum("nil,nlj->ij", JW, J)
        g = np.einsum("nil,nl->i", JW, d)
        try:
            step = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(step)):
            return None
        R = project_to_rotation(matrix_from_rodrigues(step[:3]) @ R)
        t = t + step[3:]
        if np.linalg.norm(step[:3]) < 1e-12 and np.linalg.norm(step[3:]) < 1e-9:
            break
    return Rigid3(R, t)


class RigidModel:
    """Rigid motion for ``msac`` from rows ``[src (3), dst (3), W (9)]`` (``rigid_rows``):
    minimal sample 3 (Kabsch), refit ``fit_rigid_weighted``; residual
    ``sqrt(d^T W d)`` (mm for W = I, else the Mahalanobis distance)."""

    min_samples = 3

    def fit(self, data: np.ndarray) -> Rigid3 | None:
        W = data[:, 6:].reshape(-1, 3, 3)
        return fit_rigid_weighted(data[:, :3], data[:, 3:6],
                                  None if len(data) == 3 else W)

    def residuals(self, params: Rigid3, data: np.ndarray) -> np.ndarray:
        d = data[:, 3:6] - params.apply(data[:, :3])
        W = data[:, 6:].reshape(-1, 3, 3)
        return np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", d, W, d), 0.0))


def fit_rigid_msac(src, dst, *, information=None, threshold: float,
                   rng: np.random.Generator, max_iterations: int = 1000,
                   confidence: float = 0.999, min_inliers: int | None = None
                   ) -> MsacResult[Rigid3]:
    """MSAC rigid motion ``dst ≈ R src + t`` from (N, 3) correspondences (mm).

    ``information`` (N, 3, 3): inverse covariances of the differences; then ``threshold``
    is a Mahalanobis distance (e.g. 3.4 keeps 99 % of inliers of 3-D Gaussian noise), else
    a distance in mm. Falsy on failure.
    """
    src = as_points(src, 3, "src")
    dst = as_points(dst, 3, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"dst: expected shape {src.shape} like src, got {dst.shape}")
    W = None if information is None else as_array(information, (len(src), 3, 3),
                                                  "information")
    opts = MsacOptions(threshold=threshold, max_iterations=max_iterations,
                       confidence=confidence, min_inliers=min_inliers)
    return msac(RigidModel(), _rigid_rows(src, dst, W), options=opts, rng=rng)
