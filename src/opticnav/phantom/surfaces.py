"""Analytic surfaces of the phantom: ray intersection and a 2-D parametrization (mm).

The (u, v) parametrization is isometric (arc length), so textures are laid in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opticnav._checks import as_array
from opticnav.geometry.rigid import Rigid3


def _unit(v, name):
    v = as_array(v, (3,), name)
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise ValueError(f"{name}: zero vector")
    return v / n


def _basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ normal) * normal
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


@dataclass(frozen=True)
class Plane:
    """Plane through ``point_mm`` with unit ``normal``; u, v along an in-plane basis."""

    point_mm: np.ndarray
    normal: np.ndarray
    u_axis: np.ndarray | None = None  # optional in-plane direction of u

    def __post_init__(self):
        n = _unit(self.normal, "Plane.normal")
        object.__setattr__(self, "point_mm", as_array(self.point_mm, (3,), "Plane.point_mm"))
        object.__setattr__(self, "normal", n)
        if self.u_axis is None:
            e1, _ = _basis(n)
        else:
            a = as_array(self.u_axis, (3,), "Plane.u_axis")
            e1 = a - (a @ n) * n
            e1 /= np.linalg.norm(e1)
        object.__setattr__(self, "u_axis", e1)

    @property
    def v_axis(self) -> np.ndarray:
        return np.cross(self.normal, self.u_axis)

    def intersect(self, origin, dirs) -> np.ndarray:
        """Ray parameter t (M,) of the hit (NaN where none in front)."""
        denom = dirs @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.point_mm - origin) @ self.normal) / denom
        t[~(t > 0)] = np.nan
        return t

    def uv(self, points) -> np.ndarray:
        d = points - self.point_mm
        return np.stack([d @ self.u_axis, d @ self.v_axis], axis=1)

    def point_at(self, uv) -> np.ndarray:
        uv = np.asarray(uv, float)
        return self.point_mm + uv[:, :1] * self.u_axis + uv[:, 1:2] * self.v_axis

    def normal_at(self, points) -> np.ndarray:
        return np.broadcast_to(self.normal, np.shape(points)).copy()

    def distance(self, points) -> np.ndarray:
        return np.abs((np.asarray(points) - self.point_mm) @ self.normal)

    def moved(self, b_from_a: Rigid3) -> Plane:
        """The plane carried by the rigid motion ``b_from_a`` (same (u, v) on the material)."""
        return Plane(b_from_a.apply(self.point_mm[None])[0], b_from_a.R @ self.normal,
                     u_axis=b_from_a.R @ self.u_axis)

    def tangents_at(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Unit (d point / du, d point / dv) at (N, 3) points on the surface."""
        n = len(np.atleast_2d(points))
        return np.tile(self.u_axis, (n, 1)), np.tile(self.v_axis, (n, 1))

    def to_json(self) -> dict:
        return {"type": "plane", "point_mm": self.point_mm.tolist(),
                "normal": self.normal.tolist()}


@dataclass(frozen=True)
class Cylinder:
    """Cylinder of ``radius_mm`` about the line (``axis_point_mm``, ``axis_dir``).

    The visible side is the one facing ``-view_dir`` (the outer surface towards the
    cameras). u = arc length around the axis from the reference direction ``ref``
    (perpendicular to the axis, pointing at the cameras), v = position along the axis.
    """

    axis_point_mm: np.ndarray
    axis_dir: np.ndarray
    radius_mm: float
    ref: np.ndarray  # unit, perpendicular to axis: where u = 0 (towards the cameras)

    def __post_init__(self):
        a = _unit(self.axis_dir, "Cylinder.axis_dir")
        r = as_array(self.ref, (3,), "Cylinder.ref")
        r = r - (r @ a) * a
        object.__setattr__(self, "axis_dir", a)
        object.__setattr__(self, "ref", _unit(r, "Cylinder.ref"))
        object.__setattr__(self, "axis_point_mm",
                           as_array(self.axis_point_mm, (3,), "Cylinder.axis_point_mm"))
        if not self.radius_mm > 0:
            raise ValueError("Cylinder.radius_mm: must be > 0")

    def intersect(self, origin, dirs) -> np.ndarray:
        """Nearest hit in front (outer surface), NaN where the ray misses."""
        a = self.axis_dir
        o = origin - self.axis_point_mm
        o_p = o - (o @ a) * a
        d_p = dirs - (dirs @ a)[:, None] * a
        A = np.einsum("ij,ij->i", d_p, d_p)
        B = 2 * (d_p @ o_p)
        C = o_p @ o_p - self.radius_mm**2
        disc = B * B - 4 * A * C
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(disc)
            t = (-B - sq) / (2 * A)
        t[~(t > 0)] = np.nan
        return t

    def uv(self, points) -> np.ndarray:
        a = self.axis_dir
        d = points - self.axis_point_mm
        v = d @ a
        radial = d - v[:, None] * a
        b = np.cross(a, self.ref)
        ang = np.arctan2(radial @ b, radial @ self.ref)
        return np.stack([ang * self.radius_mm, v], axis=1)

    def point_at(self, uv) -> np.ndarray:
        uv = np.asarray(uv, float)
        ang = uv[:, 0] / self.radius_mm
        b = np.cross(self.axis_dir, self.ref)
        radial = np.cos(ang)[:, None] * self.ref + np.sin(ang)[:, None] * b
        return self.axis_point_mm + self.radius_mm * radial + uv[:, 1:2] * self.axis_dir

    def normal_at(self, points) -> np.ndarray:
        d = np.asarray(points) - self.axis_point_mm
        radial = d - (d @ self.axis_dir)[:, None] * self.axis_dir
        return radial / np.linalg.norm(radial, axis=1, keepdims=True)

    def distance(self, points) -> np.ndarray:
        d = np.asarray(points) - self.axis_point_mm
        radial = d - (d @ self.axis_dir)[:, None] * self.axis_dir
        return np.abs(np.linalg.norm(radial, axis=1) - self.radius_mm)

    def moved(self, b_from_a: Rigid3) -> Cylinder:
        """The cylinder carried by the rigid motion ``b_from_a`` (same (u, v))."""
        return Cylinder(b_from_a.apply(self.axis_point_mm[None])[0], b_from_a.R @ self.axis_dir,
                        self.radius_mm, b_from_a.R @ self.ref)

    def tangents_at(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Unit (d point / du, d point / dv) at (N, 3) points on the surface."""
        n = self.normal_at(np.atleast_2d(points))
        return np.cross(self.axis_dir, n), np.tile(self.axis_dir, (len(n), 1))

    def to_json(self) -> dict:
        return {"type": "cylinder", "axis_point_mm": self.axis_point_mm.tolist(),
                "axis_dir": self.axis_dir.tolist(), "radius_mm": float(self.radius_mm)}
