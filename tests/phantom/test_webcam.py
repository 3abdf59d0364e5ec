"""The webcam pipeline: ideal = the plain sensor, the tone curve, white balance, the
colour-filter noise, and the MJPEG stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from opticnav.phantom.bayer import channel_map
from opticnav.phantom.compression import jpeg_roundtrip
from opticnav.phantom.render import SensorOptions, sensor
from opticnav.phantom.webcam import WebcamOptions, webcam_image

QUIET = SensorOptions(supersample=1, blur_sigma_px=0.0, vignetting=0.0, read_noise_e=0.0,
                      black_level_dn=0.0, full_well_e=1e9)


def _radiance(seed=0, shape=(48, 64)):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.05, 0.9, shape).astype(np.float32)


def test_every_effect_off_is_the_plain_sensor():
    rad = _radiance()
    opts = SensorOptions(supersample=1)
    a = webcam_image(rad, options=WebcamOptions(), sensor_options=opts,
                     rng=np.random.default_rng(5), colour=False)
    b = sensor(rad, options=opts, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert WebcamOptions().is_ideal


def test_tone_curve_is_the_power_law():
    rad = np.linspace(0.0, 1.0, 256, dtype=np.float32)[None, :].repeat(4, axis=0)
    out = webcam_image(rad, options=WebcamOptions(gamma=2.2, adc_bits=16), sensor_options=QUIET,
                       rng=np.random.default_rng(0), colour=False)
    expected = np.rint(255 * rad ** (1 / 2.2))
    assert np.max(np.abs(out.astype(float) - expected)) <= 1


@pytest.mark.parametrize("pattern", ["RGGB", "GBRG"])
def test_white_balance_makes_a_grey_scene_grey(pattern):
    rad = np.full((32, 32), 0.4, np.float32)
    out = webcam_image(rad, options=WebcamOptions(bayer=pattern, adc_bits=12),
                       sensor_options=QUIET, rng=np.random.default_rng(0), colour=True)
    assert out.shape == (32, 32, 3)
    np.testing.assert_allclose(out[4:-4, 4:-4].reshape(-1, 3).mean(axis=0), 0.4 * 255, atol=1)


def test_colour_filter_noise_follows_the_channel_sensitivity():
    # B pixels collect 0.5 of G's electrons; white balance multiplies them by 2, so their
    # relative noise (shot noise) is sqrt(2) times G's at the same output level
    rad = np.full((200, 200), 0.5, np.float32)
    opts = WebcamOptions(bayer="RGGB", sensitivity_bgr=(0.5, 1.0, 1.0), demosaic="bilinear",
                         adc_bits=16)
    s = dataclasses.replace(QUIET, full_well_e=4000.0)
    out = webcam_image(rad, options=opts, sensor_options=s, rng=np.random.default_rng(1),
                       colour=True).astype(float)
    ch = channel_map("RGGB", 200, 200)
    inner = np.zeros((200, 200), bool)
    inner[2:-2, 2:-2] = True
    std_b = out[:, :, 0][(ch == 0) & inner].std()  # B at its own sites: the raw sample
    std_g = out[:, :, 1][(ch == 1) & inner].std()
    assert std_b / std_g == pytest.approx(np.sqrt(2), rel=0.08)
    assert std_g == pytest.approx(np.sqrt(0.5 * 4000) / 4000 * 255, rel=0.08)


def test_mjpeg_is_the_last_stage():
    rad = np.repeat(_radiance(2)[:, :, None], 3, axis=2)
    raw = WebcamOptions(bayer="RGGB", gamma=2.2)
    jpeg = dataclasses.replace(raw, jpeg_quality=60)
    s = SensorOptions(supersample=1)
    a = webcam_image(rad, options=raw, sensor_options=s, rng=np.random.default_rng(3),
                     colour=True)
    b = webcam_image(rad, options=jpeg, sensor_options=s, rng=np.random.default_rng(3),
                     colour=True)
    np.testing.assert_array_equal(b, jpeg_roundtrip(a, quality=60, chroma="420"))
    grey = webcam_image(rad, options=jpeg, sensor_options=s, rng=np.random.default_rng(3),
                        colour=False)
    assert grey.ndim == 2 and abs(float(grey.mean()) - float(b.mean())) < 3


def test_options_are_validated():
    for bad in ({"bayer": "RGBG"}, {"jpeg_quality": 101}, {"gamma": 0}, {"adc_bits": 7},
                {"demosaic": "vng"}, {"sensitivity_bgr": (0, 1, 1)}, {"lens": 3}):
        with pytest.raises(ValueError, match="WebcamOptions"):
            WebcamOptions(**bad)
    o = WebcamOptions(bayer="BGGR", jpeg_quality=70)
    assert WebcamOptions.from_json(o.to_json()) == o
