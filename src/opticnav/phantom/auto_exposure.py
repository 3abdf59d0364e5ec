"""Auto-exposure and gain of a webcam under a room light that changes slowly.

The room light (``light_curve``) is ``1 + light_variation * m(t)``, ``m`` a sum of
three sinusoids of random phases and periods in ``light_period_s``, scaled so
that ``|m| <= 1``: a smooth change (a cloud, a lamp dimmed, a person's shadow).

Each camera's auto-exposure loop (``exposure_schedule``) sees the light through a
first-order lag of ``time_constant_s`` (it meters the previous frames), and asks
for the exposure-gain product ``P = exposure_max_ms * gain_nominal / L_lag``. It
lengthens the exposure first (up to ``exposure_max_ms``, the motion-blur budget),
then raises the analog gain (1 to ``gain_max``): ``exposure = min(P,
exposure_max_ms)``, ``gain = clip(P / exposure, 1, gain_max)``. Indoors (webcams
at ``gain_nominal`` about 2-4) the exposure stays at its maximum and the gain
follows the light.

The noise consequences are physical: the scene at the nominal light gives
``1 / gain_nominal`` of the ideal phantom's electrons per unit exposure, so the
image at nominal gain has the ideal phantom's brightness with ``gain_nominal``
times fewer electrons (more shot noise), and the gain multiplies read noise and
shot noise alike. ``sensor_scaling`` turns a frame's light, exposure and gain
into the ``SensorOptions.exposure`` and ``gain`` of the renderer's sensor.
The image brightness ``L / L_lag`` deviates from the target while the loop lags.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AutoExposure:
    """Room light variation and the camera's auto-exposure loop (validated)."""

    light_variation: float = 0.2  # relative amplitude of the light's change
    light_period_s: tuple[float, float] = (2.0, 10.0)
    time_constant_s: float = 0.25  # lag of the auto-exposure loop
    gain_nominal: float = 2.5  # analog gain at the nominal light
    gain_max: float = 16.0
    camera_spread: float = 0.08  # cameras' gain_nominal differ by up to this fraction

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"AutoExposure.{name}: {why}, got {getattr(self, name)!r}")

        if not 0 <= self.light_variation < 1:
            bad("light_variation", "must be in [0, 1)")
        lo, hi = self.light_period_s
        if not 0 < lo <= hi:
            bad("light_period_s", "must be (min, max) with 0 < min <= max")
        object.__setattr__(self, "light_period_s", (float(lo), float(hi)))
        if not self.time_constant_s >= 0:
            bad("time_constant_s", "must be >= 0")
        if not 1 <= self.gain_nominal <= self.gain_max:
            bad("gain_nominal", "must be in [1, gain_max]")
        if not 0 <= self.camera_spread < 0.5:
            bad("camera_spread", "must be in [0, 0.5)")


@dataclass(frozen=True)
class LightCurve:
    """``1 + variation * sum_k a_k sin(2 pi t / T_k + phi_k)`` with ``sum |a_k| = 1``."""

    variation: float
    periods_s: np.ndarray
    phases: np.ndarray
    weights: np.ndarray

    def __call__(self, times_s) -> np.ndarray:
        t = np.asarray(times_s, float)[..., None]
        m = np.sum(self.weights * np.sin(2 * np.pi * t / self.periods_s + self.phases), axis=-1)
        return 1.0 + self.variation * m

    def to_json(self) -> dict:
        return {"variation": self.variation, "periods_s": self.periods_s.tolist(),
                "phases_rad": self.phases.tolist(), "weights": self.weights.tolist(),
                "light": "1 + variation * sum_k weights_k sin(2 pi t / periods_k + phases_k)"}


def light_curve(ae: AutoExposure, rng: np.random.Generator) -> LightCurve:
    periods = rng.uniform(*ae.light_period_s, 3)
    w = rng.uniform(0.3, 1.0, 3)
    return LightCurve(float(ae.light_variation), periods, rng.uniform(0, 2 * np.pi, 3),
                      w / w.sum())


def exposure_schedule(light: np.ndarray, *, fps: float, ae: AutoExposure,
                      exposure_max_ms: float, gain_nominal: float | None = None,
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per frame exposure (ms) and gain of the loop, for the light ``light`` (N,) at
    consecutive frames; the loop starts converged on frame 0's light."""
    light = np.asarray(light, float)
    g0 = ae.gain_nominal if gain_nominal is None else float(gain_nominal)
    lag = np.empty_like(light)
    a = 1.0 if ae.time_constant_s == 0 else 1.0 - np.exp(-1.0 / (fps * ae.time_constant_s))
    est = light[0] if len(light) else 1.0
    for k, v in enumerate(light):
        lag[k] = est  # the loop sets frame k from what it metered up to frame k - 1
        est = est + a * (v - est)
    if ae.time_constant_s == 0:
        lag = light.copy()
    product = exposure_max_ms * g0 / lag
    exposure = np.minimum(product, exposure_max_ms)
    gain = np.clip(product / exposure, 1.0, ae.gain_max)
    return exposure, gain


def sensor_scaling(light: float, exposure_ms: float, gain: float, *,
                   exposure_max_ms: float, gain_nominal: float) -> tuple[float, float]:
    """(multiplier of ``SensorOptions.exposure``, analog gain) of one frame: electrons
    scale with ``light * exposure / (exposure_max * gain_nominal)``."""
    return light * exposure_ms / (exposure_max_ms * gain_nominal), gain
