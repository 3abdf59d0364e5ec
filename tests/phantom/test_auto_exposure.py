"""Auto-exposure: the light curve's bounds, the loop's first-order lag, the exposure-then-
gain policy, and the noise that the gain costs (against the Poisson law)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from opticnav.phantom.auto_exposure import (
    AutoExposure,
    exposure_schedule,
    light_curve,
    sensor_scaling,
)
from opticnav.phantom.render import SensorOptions, sensor


def test_light_curve_is_smooth_and_bounded():
    ae = AutoExposure(light_variation=0.2, light_period_s=(2.0, 10.0))
    curve = light_curve(ae, np.random.default_rng(1))
    t = np.arange(0, 60, 1 / 30)
    light = curve(t)
    assert np.all(np.abs(light - 1) <= 0.2 + 1e-12) and np.ptp(light) > 0.1
    # a period of at least 2 s: a step of 1/30 s changes it by at most 2 pi 0.2 / 60
    assert np.max(np.abs(np.diff(light))) <= 2 * np.pi * 0.2 / 60 + 1e-12


def test_the_loop_follows_a_step_of_light_with_its_time_constant():
    ae = AutoExposure(time_constant_s=0.2, gain_nominal=2.0, gain_max=16.0)
    fps = 30.0
    light = np.ones(40)
    light[10:] = 0.8
    exposure, gain = exposure_schedule(light, fps=fps, ae=ae, exposure_max_ms=16.0)
    assert np.all(exposure == 16.0)  # dim: the exposure stays at its maximum
    a = 1 - np.exp(-1 / (fps * 0.2))
    k = np.arange(40)
    lag = np.where(k <= 10, 1.0, 0.8 + 0.2 * (1 - a) ** (k - 10))
    np.testing.assert_allclose(gain, 2.0 / lag, rtol=1e-12)
    brightness = light * exposure * gain / (16.0 * 2.0)
    assert brightness[10] == pytest.approx(0.8) and brightness[-1] == pytest.approx(1, abs=2e-3)
    # an instantaneous loop keeps the brightness exactly constant
    e0, g0 = exposure_schedule(light, fps=fps, ae=dataclasses.replace(ae, time_constant_s=0.0),
                               exposure_max_ms=16.0)
    np.testing.assert_allclose(light * e0 * g0, 32.0, rtol=1e-12)


def test_bright_light_shortens_the_exposure_at_unit_gain():
    ae = AutoExposure(time_constant_s=0.0, gain_nominal=2.0)
    exposure, gain = exposure_schedule(np.array([1.0, 2.0, 4.0]), fps=30, ae=ae,
                                       exposure_max_ms=16.0)
    np.testing.assert_allclose(exposure, [16.0, 16.0, 8.0])
    np.testing.assert_allclose(gain, [2.0, 1.0, 1.0])


def test_gain_costs_shot_noise_at_the_same_brightness():
    # flat radiance 0.5: the ideal sensor gets 0.5 * full_well electrons; the dim scene at
    # nominal gain g gets 1/g of them, amplified by g: same mean, g times the variance
    base = SensorOptions(supersample=1, blur_sigma_px=0.0, vignetting=0.0, read_noise_e=0.0,
                         black_level_dn=0.0, full_well_e=6000.0)
    rad = np.full((200, 200), 0.5, np.float32)
    ideal = sensor(rad, options=base, rng=np.random.default_rng(0)).astype(float)
    mult, gain = sensor_scaling(1.0, 16.0, 2.5, exposure_max_ms=16.0, gain_nominal=2.5)
    dim = sensor(rad, options=dataclasses.replace(base, exposure=mult, gain=gain),
                 rng=np.random.default_rng(0)).astype(float)
    assert dim.mean() == pytest.approx(ideal.mean(), abs=0.1)
    expected_var = 0.5 * 6000 * (255 / 6000) ** 2  # Poisson: var(e) = mean(e)
    assert ideal.var() == pytest.approx(expected_var + 1 / 12, rel=0.05)
    assert dim.var() == pytest.approx(2.5 * expected_var + 1 / 12, rel=0.05)


def test_options_are_validated():
    for bad in ({"light_variation": 1.0}, {"light_period_s": (3.0, 1.0)},
                {"gain_nominal": 0.5}, {"time_constant_s": -1}):
        with pytest.raises(ValueError, match="AutoExposure"):
            AutoExposure(**bad)
