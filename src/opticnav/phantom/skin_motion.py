"""The skin phantom's patient motion: a smooth rigid shift of the whole patient over the frames.

``world_k_from_reference`` maps a point of the patient where it was at frame 0 (the
reference frame) to where it is at frame k: ``x_k = R_k @ x_ref + t_k`` (the contract's
``patient_motion.csv``). It is a rotation by ``angle_k`` about the unit ``axis`` through the
``pivot_mm`` (a point under the skin, inside the patient), followed by a translation of
``shift_k`` along the unit ``direction``:

    x_k = R_k (x_ref - pivot) + pivot + shift_k * direction

Both ramp smoothly from 0 at frame 0 to their maximum at the last frame with the profile
``s(k) = (1 - cos(pi k / (n - 1))) / 2`` (zero velocity at both ends), so
``shift_k = shift_mm * s(k)`` and ``angle_k = rotation_rad * s(k)``.

Breathing is not part of this motion: it is a deformation of the skin relative to the
patient's body (see ``opticnav.phantom.skin``), applied before it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class PatientMotion:
    """A smooth rigid patient motion over ``n_frames`` frames (identity when static)."""

    n_frames: int
    pivot_mm: np.ndarray  # (3,) world, at the reference frame
    direction: np.ndarray  # (3,) unit
    axis: np.ndarray  # (3,) unit
    shift_mm: float  # translation at the last frame
    rotation_rad: float  # rotation angle at the last frame

    @staticmethod
    def static(n_frames: int) -> PatientMotion:
        z = np.array([0.0, 0.0, 1.0])
        return PatientMotion(int(n_frames), np.zeros(3), z, z, 0.0, 0.0)

    @staticmethod
    def random(n_frames: int, *, pivot_mm, shift_mm: float, rotation_rad: float,
               rng: np.random.Generator) -> PatientMotion:
        """Direction and rotation axis uniform on the sphere, drawn from ``rng``."""
        d = _unit(rng.standard_normal(3))
        a = _unit(rng.standard_normal(3))
        return PatientMotion(int(n_frames), np.asarray(pivot_mm, np.float64).copy(), d, a,
                             float(shift_mm), float(rotation_rad))

    def profile(self, frame: int) -> float:
        """s(frame) in [0, 1]: 0 at frame 0, 1 at the last frame."""
        if self.n_frames <= 1:
            return 0.0
        return float(0.5 * (1.0 - np.cos(np.pi * frame / (self.n_frames - 1))))

    def world_k_from_reference(self, frame: int) -> Rigid3:
        s = self.profile(frame)
        R = matrix_from_rodrigues(self.axis * (self.rotation_rad * s))
        t = self.pivot_mm - R @ self.pivot_mm + self.direction * (self.shift_mm * s)
        return Rigid3(R, t)
