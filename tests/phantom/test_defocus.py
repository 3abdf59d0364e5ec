"""Defocus: the circle of confusion against the thin-lens equation, the disc kernel's
moments, and the blur radius measured on a rendered edge."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.phantom.defocus import ThinLens, defocus, disc_kernel


def _coc_from_the_lens_equation(lens: ThinLens, depth_mm: float, f_px: float) -> float:
    """Independent derivation: image distances v = 1 / (1/f - 1/d); the sensor sits at the
    focus plane's image distance; a point's cone of aperture A meets it in a disc of
    diameter A |v - v_f| / v; pixels: divided by the pitch f / f_px."""
    f = lens.focal_length_mm
    v = 1 / (1 / f - 1 / depth_mm)
    v_f = 1 / (1 / f - 1 / lens.focus_mm)
    c_mm = lens.aperture_mm * abs(v - v_f) / v
    return c_mm / (f / f_px)


@pytest.mark.parametrize("depth", [300.0, 450.0, 650.0, 800.0, 2000.0])
def test_coc_is_the_thin_lens_circle_of_confusion(depth):
    lens = ThinLens(focus_mm=650.0, f_number=2.0, focal_length_mm=3.7)
    got = float(lens.coc_px(depth, 1400.0))
    assert got == pytest.approx(_coc_from_the_lens_equation(lens, depth, 1400.0), rel=1e-9,
                                abs=1e-12)
    assert float(lens.coc_px(650.0, 1400.0)) == 0.0


def test_disc_kernel_is_normalized_with_the_disc_second_moment():
    for r in (1.7, 3.2, 5.0):
        k = disc_kernel(r).astype(float)
        assert k.sum() == pytest.approx(1.0, abs=1e-6)
        n = k.shape[0] // 2
        x = np.arange(-n, n + 1)
        var_x = float(np.sum(k.sum(axis=0) * x ** 2))
        # a uniform disc has E[x^2] = r^2 / 4; gathered into unit pixels it gains about
        # Sheppard's 1/12 (exact in the limit of a smooth density)
        assert var_x == pytest.approx(r * r / 4 + 1 / 12, rel=0.05)
    assert disc_kernel(0.4).shape == (1, 1)


def _disc_edge(x, R):
    """Share of a disc of radius R centred at x on the bright side of the edge x = 0."""
    x = np.clip(x / R, -1, 1)
    return 0.5 + (x * np.sqrt(1 - x * x) + np.arcsin(x)) / np.pi


@pytest.mark.parametrize("depth", [430.0, 520.0, 1000.0])
def test_blur_radius_measured_on_an_edge_is_the_thin_lens_one(depth):
    lens = ThinLens(focus_mm=650.0, f_number=1.8, focal_length_mm=4.0)
    f_px = 1400.0
    img = np.zeros((40, 60), np.float32)
    img[:, 30:] = 1.0  # a step at the pixel boundary x = 29.5
    coc = np.full(img.shape, lens.coc_px(depth, f_px), np.float32)
    out = defocus(img, coc)
    profile = out[20].astype(float)
    x = np.arange(60) - 29.5
    radii = np.linspace(0.3, 6.0, 2000)
    err = [np.sum((profile - _disc_edge(x, R)) ** 2) for R in radii]
    R_fit = radii[int(np.argmin(err))]
    R_lens = float(coc[0, 0]) / 2
    assert R_lens > 0.6
    assert R_fit == pytest.approx(R_lens, abs=0.06)


def test_blur_follows_each_pixel_depth():
    lens = ThinLens(focus_mm=600.0)
    img = np.zeros((30, 80), np.float32)
    img[:, 20:] = 1.0
    img[:, 60:] = 0.0
    coc = np.zeros(img.shape, np.float32)
    coc[:, 40:] = float(lens.coc_px(400.0, 1400.0))  # the right half out of focus
    out = defocus(img, coc)
    np.testing.assert_allclose(out[:, :40], img[:, :40], atol=1e-6)  # in focus: untouched
    assert 0.2 < out[15, 59] < 0.8  # the defocused edge is spread
    with pytest.raises(ValueError, match="coc_px"):
        defocus(img, coc[:, :10])
    with pytest.raises(ValueError, match="focus_mm"):
        ThinLens(focus_mm=-1)
