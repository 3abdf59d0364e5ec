"""The sensor model and the ray caster of the phantom, against analytic answers."""

import numpy as np
import pytest

from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.phantom.render import (
    SensorOptions,
    camera_rays_band,
    render_radiance,
    sensor,
    subpixel_offsets,
)
from opticnav.phantom.surfaces import Plane


@pytest.mark.parametrize("level", [0.02, 0.3, 0.8])
def test_sensor_noise_matches_shot_and_read_noise(level):
    o = SensorOptions(vignetting=0.0, blur_sigma_px=0.0, full_well_e=6000, read_noise_e=6)
    img = sensor(np.full((400, 500), level, np.float32), options=o,
                 rng=np.random.default_rng(1)).astype(float)
    e = level * o.full_well_e
    k = 255.0 / o.full_well_e
    assert img.mean() == pytest.approx(e * k + o.black_level_dn, abs=0.02)
    # shot + read noise, plus the uniform quantization noise of one 8-bit step
    expect = np.sqrt((e + o.read_noise_e**2) * k**2 + 1 / 12)
    assert img.std() == pytest.approx(expect, rel=0.05)


def test_sensor_vignetting_and_saturation():
    o = SensorOptions(vignetting=0.3, blur_sigma_px=0.0, read_noise_e=0.0)
    img = sensor(np.full((301, 401), 0.5, np.float32), options=o, rng=np.random.default_rng(0))
    centre = img[140:161, 190:211].mean()
    corner = img[:8, :8].mean()
    assert corner / centre == pytest.approx(0.7, abs=0.03)
    sat = sensor(np.full((10, 10), 5.0, np.float32), options=o, rng=np.random.default_rng(0))
    assert sat.max() == 255


def test_options_validated():
    with pytest.raises(ValueError, match="supersample"):
        SensorOptions(supersample=0)
    with pytest.raises(ValueError, match="vignetting"):
        SensorOptions(vignetting=1.5)


def test_rays_hit_what_the_camera_projects():
    K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    cam = Camera("c", 640, 480, K, np.array([-0.2, 0.08, 0.001, -0.001, 0.0]),
                 Rigid3.from_rodrigues([0.05, -0.1, 0.02], [5, -3, 400]))
    origin, dirs, rows = camera_rays_band(cam, 10, 12, 2)
    assert dirs.shape == (2 * 2 * 640 * 2, 3) and rows.min() == 10 and rows.max() == 11
    plane = Plane(np.array([0.0, 0, 0]), np.array([0.0, 0, 1]))
    pts = origin + plane.intersect(origin, dirs)[:, None] * dirs
    px = cam.project(pts).reshape(2, 2, 640, 2, 2)  # [row, j, column, i, (u, v)]
    ox, oy = subpixel_offsets(2)
    u = np.arange(640)[None, None, :, None] + ox[None, :, None, :]
    v = np.arange(10, 12)[:, None, None, None] + oy[None, :, None, :]
    assert np.allclose(px[..., 0], u, atol=1e-6) and np.allclose(px[..., 1], v, atol=1e-6)
    assert np.allclose(rows.reshape(2, 2, 640, 2), np.arange(10, 12)[:, None, None, None])


@pytest.mark.parametrize("s", [2, 3, 6])
def test_subpixel_pattern_is_n_rooks(s):
    ox, oy = subpixel_offsets(s)
    # one sample per s x s cell, and s*s distinct columns and rows evenly spaced
    cells = {(int((x + 0.5) * s), int((y + 0.5) * s)) for x, y in zip(ox.ravel(), oy.ravel())}
    assert len(cells) == s * s
    for o in (ox, oy):
        levels = np.sort(o.ravel())
        assert np.allclose(levels, (np.arange(s * s) + 0.5) / (s * s) - 0.5)


@pytest.mark.parametrize("s", [3, 6])
def test_axis_aligned_edge_is_located_to_the_pattern_resolution(s):
    """The coverage of a vertical edge places it within 1 / (2 s^2) px for every sub-pixel
    position (a regular grid: only within 1 / (2 s) px)."""
    K = np.array([[500.0, 0, 9.5], [0, 500.0, 9.5], [0, 0, 1]])
    cam = Camera("c", 20, 20, K)
    worst = 0.0
    for edge_u in np.linspace(9.0, 10.0, 23):
        x_mm = (edge_u - 9.5) * 500.0 / 500.0
        def shade(o, d, rows, x_mm=x_mm):
            p = o + (500.0 / d[:, 2])[:, None] * d
            return (p[:, 0] > x_mm).astype(float)
        rad = render_radiance(cam, shade, supersample=s)
        found = 20 - 0.5 - rad[10].sum()  # dark pixels' total width, from the left edge at -0.5
        worst = max(worst, abs(found - edge_u))
    assert worst <= 1 / (2 * s * s) + 1e-9


def test_radiance_of_a_half_plane_edge_is_area_weighted():
    K = np.array([[500.0, 0, 49.5], [0, 500.0, 49.5], [0, 0, 1]])
    cam = Camera("c", 100, 100, K)
    # bright where world x > 0.1 mm at z = 500: the edge falls at u = 49.5 + 0.1 (x 500/500)
    def shade(o, d, rows):
        p = o + (500.0 / d[:, 2])[:, None] * d
        return (p[:, 0] > 0.1).astype(float)
    rad = render_radiance(cam, shade, supersample=8)
    # pixel 49 covers [48.5, 49.5]: dark; in pixel 50, 58 of the 64 sub-pixel columns
    # (centres 49.5 + (k + 0.5) / 64, k = 0..63) lie beyond the edge at 49.6
    assert rad[50, 49] == 0.0
    assert rad[50, 50] == pytest.approx(58 / 64, abs=1e-6)
    assert rad[50, 51] == 1.0
