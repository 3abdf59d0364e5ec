"""MSAC and its plane / quadric models."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.robust import (
    FunctionModel,
    MsacOptions,
    Plane,
    PlaneModel,
    fit_plane,
    fit_plane_msac,
    fit_quadric,
    fit_quadric_msac,
    fit_rigid_msac,
    fit_rigid_weighted,
    msac,
    required_iterations,
)
from opticnav.geometry.rotation import matrix_from_rodrigues, rotation_angle

SEEDS = [0, 1, 2, 3, 4, 5]


def random_unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def plane_data(rng, n=300, outlier_ratio=0.3, noise=0.2):
    normal = random_unit(rng)
    plane = Plane.from_point_normal(rng.uniform(-100, 100, 3) + [0, 0, 600], normal)
    uv = rng.uniform([-100, -75], [100, 75], (n, 2))
    pts = plane.from_2d(uv) + rng.normal(0, noise, (n, 1)) * plane.normal
    out = rng.random(n) < outlier_ratio
    off = rng.uniform(3, 60, out.sum()) * rng.choice([-1, 1], out.sum())
    pts[out] += off[:, None] * plane.normal + rng.uniform(-20, 20, (out.sum(), 3))
    # keep the outliers clearly off the plane (> 3 mm) after the lateral jitter
    d = np.abs(plane.signed_distance(pts[out]))
    pts[np.flatnonzero(out)[d < 3]] += 5 * plane.normal
    return plane, pts, ~out


def cylinder_patch(rng, radius, n=600, width=200.0, height=150.0, offset=None):
    """Points on a cylinder (axis along y of a random frame) over a width x height patch."""
    th = rng.uniform(-0.5 * width / radius, 0.5 * width / radius, n)
    yy = rng.uniform(-0.5 * height, 0.5 * height, n)
    r = radius if offset is None else radius + offset
    local = np.stack([r * np.sin(th), yy, r * np.cos(th) - radius], axis=1)
    R = matrix_from_rodrigues(rng.uniform(-0.6, 0.6, 3))
    t = np.array([0.0, 0.0, 600.0]) + rng.uniform(-50, 50, 3)
    return local @ R.T + t, (R, t)


# -- options ----------------------------------------------------------------------

@pytest.mark.parametrize(("kwargs", "match"), [
    ({"threshold": 0.0}, "MsacOptions.threshold"),
    ({"threshold": float("nan")}, "MsacOptions.threshold"),
    ({"threshold": 1.0, "max_iterations": 0}, "MsacOptions.max_iterations"),
    ({"threshold": 1.0, "max_iterations": 2.5}, "MsacOptions.max_iterations"),
    ({"threshold": 1.0, "confidence": 1.0}, "MsacOptions.confidence"),
    ({"threshold": 1.0, "confidence": 0.0}, "MsacOptions.confidence"),
    ({"threshold": 1.0, "min_inliers": 0}, "MsacOptions.min_inliers"),
    ({"threshold": 1.0, "max_refits": 0}, "MsacOptions.max_refits"),
])
def test_options_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MsacOptions(**kwargs)


def test_required_iterations():
    assert required_iterations(1.0, 3, 0.99) == 1.0
    assert required_iterations(0.0, 3, 0.99) == np.inf
    # 50% inliers, 3 samples, 99%: log(0.01) / log(1 - 1/8) = 34.5
    np.testing.assert_allclose(required_iterations(0.5, 3, 0.99), 34.486, rtol=1e-4)


# -- planes -----------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_plane_with_outliers(seed):
    rng = np.random.default_rng(seed)
    plane, pts, truth = plane_data(rng)
    res = fit_plane_msac(pts, max_distance_mm=1.0, rng=np.random.default_rng(seed + 100))
    assert res
    angle = np.arccos(min(1.0, abs(res.params.normal @ plane.normal)))
    assert angle < 2e-3  # rad
    np.testing.assert_array_equal(res.inliers, truth)
    assert abs(abs(res.params.offset_mm) - abs(plane.offset_mm)) < 0.1
    assert res.n_iterations < 1000  # adaptive stop well before the cap
    assert res.cost <= np.sum(np.minimum(res.residuals**2, 1.0)) + 1e-9


def test_plane_rng_reproducible():
    rng = np.random.default_rng(3)
    _, pts, _ = plane_data(rng)
    r1 = fit_plane_msac(pts, max_distance_mm=1.0, rng=np.random.default_rng(42))
    r2 = fit_plane_msac(pts, max_distance_mm=1.0, rng=np.random.default_rng(42))
    np.testing.assert_array_equal(r1.params.normal, r2.params.normal)
    np.testing.assert_array_equal(r1.inliers, r2.inliers)
    assert r1.n_iterations == r2.n_iterations
    with pytest.raises(ValueError, match="rng"):
        fit_plane_msac(pts, max_distance_mm=1.0, rng=42)


def test_plane_failures_are_falsy():
    rng = np.random.default_rng(0)
    res = fit_plane_msac(np.zeros((2, 3)), max_distance_mm=1.0, rng=rng)
    assert not res and res.params is None and "too few" in res.reason
    line = np.outer(np.linspace(0, 100, 20), [1.0, 2.0, 3.0]) + [0, 0, 500]
    res = fit_plane_msac(line, max_distance_mm=1.0, rng=rng)
    assert not res and "degenerate" in res.reason
    res = fit_plane_msac(np.ones((10, 3)), max_distance_mm=1.0, rng=rng)
    assert not res
    assert fit_plane(line) is None
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        fit_plane_msac(np.zeros((10, 2)), max_distance_mm=1.0, rng=rng)
    with pytest.raises(ValueError, match="threshold"):
        fit_plane_msac(np.zeros((10, 3)), max_distance_mm=-1.0, rng=rng)
    # too few inliers for min_inliers
    _, pts, _ = plane_data(rng, n=50)
    res = fit_plane_msac(pts, max_distance_mm=1.0, rng=rng, min_inliers=49)
    assert not res and "too few inliers" in res.reason


def test_plane_nan_points_are_outliers():
    rng = np.random.default_rng(1)
    plane, pts, truth = plane_data(rng, outlier_ratio=0.0)
    pts[:5] = np.nan
    res = fit_plane_msac(pts, max_distance_mm=1.0, rng=rng)
    assert res and not res.inliers[:5].any() and res.inliers[5:].all()


def test_plane_helpers():
    rng = np.random.default_rng(2)
    for _ in range(5):
        p = Plane.from_point_normal(rng.normal(size=3) * 100, random_unit(rng))
        e = p.basis()
        np.testing.assert_allclose(e @ e.T, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(np.cross(e[0], e[1]), p.normal, atol=1e-12)
        uv = rng.normal(size=(10, 2)) * 50
        on = p.from_2d(uv)
        np.testing.assert_allclose(p.signed_distance(on), 0, atol=1e-9)
        np.testing.assert_allclose(p.to_2d(on), uv, atol=1e-9)
        off = on + 7.0 * p.normal
        np.testing.assert_allclose(p.signed_distance(off), 7.0, atol=1e-9)
        np.testing.assert_allclose(p.project(off), on, atol=1e-9)
        assert p.offset_mm >= 0
    flipped = Plane(np.array([0.0, 0.0, -2.0]), -1000.0)
    np.testing.assert_allclose(flipped.normal, [0, 0, 1])
    assert flipped.offset_mm == 500.0
    with pytest.raises(ValueError, match="Plane.normal"):
        Plane(np.zeros(3), 1.0)


def test_noise_free_plane_exact_and_few_iterations():
    rng = np.random.default_rng(5)
    plane, pts, _ = plane_data(rng, outlier_ratio=0.0, noise=0.0)
    res = msac(PlaneModel(), pts, options=MsacOptions(threshold=0.01), rng=rng)
    assert res.n_iterations <= 3
    assert np.abs(res.params.signed_distance(pts)).max() < 1e-9


def test_generic_model_protocol():
    """A 1-D robust location model through FunctionModel."""
    rng = np.random.default_rng(0)
    data = np.r_[rng.normal(10.0, 0.1, 70), rng.uniform(-100, 100, 30)]
    model = FunctionModel(1, lambda d: float(np.mean(d)), lambda m, d: np.abs(d - m))
    res = msac(model, data, options=MsacOptions(threshold=0.5), rng=rng)
    assert res and abs(res.params - 10.0) < 0.05
    assert res.inliers[:70].all() and res.n_inliers < 75


# -- quadrics -----------------------------------------------------------------------

@pytest.mark.parametrize("radius", [250.0, 320.0, 400.0])
def test_quadric_fits_noise_free_cylinder(radius):
    for seed in SEEDS[:3]:
        rng = np.random.default_rng(seed)
        pts, _ = cylinder_patch(rng, radius)
        q = fit_quadric(pts)
        assert q is not None
        res = q.distance(pts)
        assert res.max() < 0.05  # required
        assert res.max() < 1e-6  # measured ~1e-13: the cylinder is a quadric


def test_height_field_quadratic_is_not_enough_for_a_cylinder():
    """Why QuadricModel is a general quadric: z' = quadratic(x', y') misses by > 0.05 mm."""
    rng = np.random.default_rng(0)
    pts, _ = cylinder_patch(rng, 250.0)
    plane = fit_plane(pts)
    uv = plane.to_2d(pts)
    h = plane.signed_distance(pts)
    A = np.stack([uv[:, 0] ** 2, uv[:, 1] ** 2, uv[:, 0] * uv[:, 1], uv[:, 0], uv[:, 1],
                  np.ones(len(uv))], axis=1)
    coef = np.linalg.lstsq(A, h, rcond=None)[0]
    assert np.abs(A @ coef - h).max() > 0.05


@pytest.mark.parametrize("offset", [-2.0, 0.5, 3.0])
def test_quadric_distance_first_order_and_iterated(offset):
    rng = np.random.default_rng(4)
    radius = 300.0
    surface, _ = cylinder_patch(rng, radius)
    q = fit_quadric(surface)
    off, _ = cylinder_patch(np.random.default_rng(4), radius, offset=offset)
    d1 = q.distance(off)
    # Sampson distance on a cylinder: |rho^2 - R^2| / (2 rho) = |d| (1 + d / (2 rho) ...)
    np.testing.assert_allclose(d1, abs(offset), rtol=abs(offset) / radius)
    np.testing.assert_allclose(q.distance(off, iterations=5), abs(offset), atol=1e-9)
    n = q.normal(surface)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


def test_quadric_degenerate_and_msac():
    rng = np.random.default_rng(0)
    planar = np.c_[rng.uniform(-50, 50, (30, 2)), np.full(30, 600.0)]
    assert fit_quadric(planar) is None
    res = fit_quadric_msac(planar[:8], max_distance_mm=0.5, rng=rng)
    assert not res and "too few" in res.reason
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        fit_quadric_msac(np.zeros((20, 2)), max_distance_mm=0.5, rng=rng)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_quadric_msac_noisy_cylinder_with_outliers(seed):
    rng = np.random.default_rng(seed)
    radius = rng.uniform(250, 400)
    out = rng.random(500) < 0.2
    # outliers: radial offsets of 4-30 mm either way (off the surface, not along it)
    offsets = np.where(out, rng.uniform(4, 30, 500) * rng.choice([-1, 1], 500), 0.0)
    pts, _ = cylinder_patch(np.random.default_rng(seed), radius, n=500, offset=offsets)
    clean, _ = cylinder_patch(np.random.default_rng(seed), radius, n=500)
    pts = pts + rng.normal(0, 0.05, pts.shape)
    res = fit_quadric_msac(pts, max_distance_mm=0.5, rng=rng)
    assert res
    assert np.mean(res.inliers == ~out) > 0.98
    # the fitted surface passes within the noise of the true surface
    assert np.sqrt(np.mean(res.params.distance(clean) ** 2)) < 0.05


# -- rigid motions ---------------------------------------------------------------------------

def _rigid_data(rng, n=120, outliers=0.3):
    src = rng.uniform(-100, 100, (n, 3)) + [0, 0, 650]
    truth = Rigid3.from_rodrigues(rng.normal(0, 0.05, 3), rng.normal(0, 10, 3))
    dst = truth.apply(src)
    bad = rng.random(n) < outliers
    dst[bad] += rng.normal(0, 20, (bad.sum(), 3))
    return src, dst, truth, bad


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_rigid_msac_exact_with_outliers(seed):
    rng = np.random.default_rng(seed)
    src, dst, truth, bad = _rigid_data(rng)
    r = fit_rigid_msac(src, dst, threshold=0.01, rng=rng)
    assert r
    assert np.array_equal(r.inliers, ~bad)
    assert np.abs(r.params.R - truth.R).max() < 1e-9
    assert np.abs(r.params.t - truth.t).max() < 1e-6


def test_rigid_weighted_follows_the_information():
    """Anisotropic noise, 10x larger along z: with the true information matrices the
    weighted fit's error at a target beneath the points is the minimum-variance one,
    (sum J^T W J)^-1 propagated to the target (an analytic figure), and smaller than
    unweighted Kabsch's (the Gauss-Markov property); with W = I it is Kabsch."""
    from opticnav.geometry.rotation import skew_rows

    rng = np.random.default_rng(3)
    n = 60
    src = rng.uniform(-100, 100, (n, 3)) + [0, 0, 650]
    truth = Rigid3.from_rodrigues([0.02, -0.01, 0.03], [1, 2, 3])
    cov = np.diag([0.01, 0.01, 1.0])
    W = np.broadcast_to(np.linalg.inv(cov), (n, 3, 3))
    target = np.array([0.0, 0.0, 710.0])
    x = src @ truth.R.T
    J = np.concatenate([skew_rows(x), np.broadcast_to(-np.eye(3), (n, 3, 3))], axis=2)
    H = np.einsum("nki,nkl,nlj->ij", J, W, J)
    Jt = np.concatenate([-skew_rows((truth.R @ target)[None])[0], np.eye(3)], axis=1)
    predicted = np.trace(Jt @ np.linalg.inv(H) @ Jt.T)
    e_w, e_k = [], []
    for _ in range(300):
        dst = truth.apply(src) + rng.multivariate_normal(np.zeros(3), cov, n)
        w = fit_rigid_weighted(src, dst, W)
        k = fit_rigid_weighted(src, dst)
        e_w.append(np.sum((w.apply(target[None]) - truth.apply(target[None])) ** 2))
        e_k.append(np.sum((k.apply(target[None]) - truth.apply(target[None])) ** 2))
    assert np.mean(e_w) == pytest.approx(predicted, rel=0.2)
    assert np.mean(e_w) < 0.8 * np.mean(e_k)
    dst = truth.apply(src) + rng.normal(0, 0.1, (n, 3))
    a = fit_rigid_weighted(src, dst)
    b = fit_rigid_weighted(src, dst, np.broadcast_to(np.eye(3), (n, 3, 3)))
    assert rotation_angle(a.R @ b.R.T) < 1e-10 and np.abs(a.t - b.t).max() < 1e-7


def test_rigid_mahalanobis_threshold_and_failures():
    rng = np.random.default_rng(4)
    src, dst, truth, bad = _rigid_data(rng, outliers=0.2)
    sigma = 0.05
    dst_noisy = dst + rng.normal(0, sigma, dst.shape)
    W = np.broadcast_to(np.eye(3) / sigma ** 2, (len(src), 3, 3))
    r = fit_rigid_msac(src, dst_noisy, information=W, threshold=4.0, rng=rng)
    assert r and np.array_equal(r.inliers, ~bad)
    # collinear data: no motion, a falsy result
    line = np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 3.0])
    assert not fit_rigid_msac(line, line + 1.0, threshold=0.1, rng=rng)
    assert fit_rigid_weighted(line[:3], line[:3]) is None
    with pytest.raises(ValueError, match="dst"):
        fit_rigid_msac(src, dst[:5], threshold=1.0, rng=rng)
