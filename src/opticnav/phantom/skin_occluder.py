"""The skin phantom's occluder: an instrument shaft sweeping over the skin, and what it hides.

The shaft is a capsule (a cylinder of ``diameter_mm`` with round ends, ``length_mm``
long) held above the exposed skin patch by the surgeon, in the world (it does not move
with the patient). Its geometry comes from the reference skin (frame 0, before any
patient motion): the patch centre ``c``, the skin normal ``n`` there (towards the
cameras) and the skin's tangents ``e_u`` (lateral) and ``e_v`` (along the spine). Its
axis runs in the direction ``cos(angle) e_v + sin(angle) e_u``; the underside of one end is
``height_mm[0]`` above the tangent plane at ``c`` and that of the other ``height_mm[1]`` (so
it hangs 60-120 mm above the skin by default, whatever its diameter), and its middle
sweeps laterally (along ``e_u``) from ``sweep_mm[0]`` at the first frame to ``sweep_mm[1]``
at the last, linearly.

What it hides, per frame and camera, measured on the skin patch (``patch_fractions``):

* ``occluded``: the share of the patch's area whose line of sight to the camera the
  shaft cuts;
* ``shadowed``: the share, not occluded, whose irradiance the shaft's shadow lowers by
  more than half (a point light at the detector casts a hard shadow);
* ``hidden``: occluded or shadowed, the skin the camera does not see lit.

Shares are of the patch area that the camera sees at all (facing it, inside its image),
sampled on a regular grid of the skin's material coordinates (area-uniform: the
parametrization is isometric).

With ``hidden_fraction`` set, the phantom chooses ``diameter_mm`` (by bisection) so that
the largest per-frame hidden share (mean over the cameras) equals it: so tests can hide
~30 % or >= 80 % of the patch on purpose. A shaft of tens of mm then stands for the
surgeon's hand or forearm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from opticnav.phantom._options import number, pair
from opticnav.phantom._skin_kernels import occlusion_kernel

#: a point whose irradiance the shaft lowers below this share of its unshadowed value is
#: 'shadowed' (hidden): under the phantom's single point light the shadow is black.
LIT_MIN = 0.5


@dataclass(frozen=True)
class OccluderOptions:
    """The instrument shaft over the skin (validated; mm, degrees)."""

    diameter_mm: float = 10.0
    height_mm: tuple[float, float] = (60.0, 120.0)  # above the skin at its two ends
    sweep_mm: tuple[float, float] = (-60.0, 60.0)  # lateral offset, first -> last frame
    angle_deg: float = 20.0  # axis direction from the spine (v) towards u
    length_mm: float = 400.0
    albedo: float = 0.08  # matte black (laparoscopic instruments are)
    hidden_fraction: float | None = None  # target: solve diameter_mm for it

    def __post_init__(self):
        own = "OccluderOptions"
        for name, lo, hi in (("diameter_mm", 1.0, 300.0), ("angle_deg", -90.0, 90.0),
                             ("length_mm", 50.0, 1000.0), ("albedo", 0.0, 1.0)):
            object.__setattr__(self, name, number(own, name, getattr(self, name), lo, hi))
        object.__setattr__(self, "height_mm", pair(own, "height_mm", self.height_mm, 20.0,
                                                   400.0, ordered=False))
        object.__setattr__(self, "sweep_mm", pair(own, "sweep_mm", self.sweep_mm, -300.0,
                                                  300.0, ordered=False))
        f = self.hidden_fraction
        if f is not None and (number(own, "hidden_fraction", f, 0.0, 1.0) in (0.0, 1.0)):
            raise ValueError(f"{own}.hidden_fraction: None or in (0, 1), got {f!r}")


def reference_frame_of(surface) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(c, n, e_u, e_v) of a surface at its (u, v) = (0, 0)."""
    c = surface.point_at(np.zeros((1, 2)))
    n = surface.normal_at(c)[0]
    e_u, e_v = surface.tangents_at(c)
    return c[0], n, e_u[0], e_v[0]


def shaft_segments(options: OccluderOptions, reference_surface, n_frames: int, *,
                   diameter_mm: float | None = None) -> np.ndarray:
    """(n_frames, 7) capsules ``(ax, ay, az, bx, by, bz, radius_mm)`` (world mm)."""
    c, n, e_u, e_v = reference_frame_of(reference_surface)
    # the normal of the phantom's surfaces points at the cameras: 'above' is +n
    a = math.radians(options.angle_deg)
    axis = math.cos(a) * e_v + math.sin(a) * e_u
    half = 0.5 * options.length_mm
    h0, h1 = options.height_mm
    d = options.diameter_mm if diameter_mm is None else float(diameter_mm)
    h0, h1 = h0 + 0.5 * d, h1 + 0.5 * d  # of the axis
    out = np.empty((n_frames, 7))
    for k in range(n_frames):
        s = k / (n_frames - 1) if n_frames > 1 else 0.5
        off = options.sweep_mm[0] + s * (options.sweep_mm[1] - options.sweep_mm[0])
        mid = c + off * e_u
        out[k, :3] = mid - half * axis + h0 * n
        out[k, 3:6] = mid + half * axis + h1 * n
        out[k, 6] = 0.5 * d
    return out


def occlusion(points, normals, camera_centre, capsule, lights, d_ref_mm: float):
    """Per point: (occluded (N,) bool, lit (N,) share of its unshadowed irradiance)."""
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    nrm = np.ascontiguousarray(normals, np.float64).reshape(-1, 3)
    return occlusion_kernel(p, nrm, np.ascontiguousarray(camera_centre, np.float64),
                            np.ascontiguousarray(capsule, np.float64),
                            np.ascontiguousarray(lights, np.float64), float(d_ref_mm))


def patch_fractions(rig, points, normals, capsule, lights, d_ref_mm: float) -> np.ndarray:
    """(n_cameras, 3): (occluded, shadowed, hidden) shares of the patch samples that each
    camera sees (``points``, ``normals``: (N, 3) area-uniform samples of the patch)."""
    out = np.zeros((len(rig), 3))
    for j, cam in enumerate(rig.cameras):
        c = cam.center_world
        to_cam = c - points
        facing = np.einsum("ij,ij->i", to_cam, normals) > 0
        px = cam.project(points)
        seen = facing & np.isfinite(px).all(axis=1)
        seen[seen] = cam.in_image(px[seen])
        if not seen.any():
            continue
        occ, lit = occlusion(points[seen], normals[seen], c, capsule, lights, d_ref_mm)
        shadow = ~occ & (lit < LIT_MIN)
        out[j] = (occ.mean(), shadow.mean(), (occ | shadow).mean())
    return out


def solve_diameter(hidden_of_diameter, target: float, *, lo_mm: float = 1.0,
                   hi_mm: float = 300.0, tol: float = 2e-4) -> float:
    """The diameter (mm) at which the increasing ``hidden_of_diameter(d)`` equals ``target``
    (bisection); ValueError if even ``hi_mm`` hides less or ``lo_mm`` already more."""
    f_lo, f_hi = hidden_of_diameter(lo_mm), hidden_of_diameter(hi_mm)
    if not f_lo <= target <= f_hi:
        raise ValueError(f"OccluderOptions.hidden_fraction: {target} is out of reach "
                         f"(a shaft of {lo_mm:g}-{hi_mm:g} mm hides {f_lo:.3f}-{f_hi:.3f})")
    for _ in range(60):
        mid = 0.5 * (lo_mm + hi_mm)
        f = hidden_of_diameter(mid)
        if abs(f - target) <= tol:
            return mid
        lo_mm, hi_mm = (mid, hi_mm) if f < target else (lo_mm, mid)
    return 0.5 * (lo_mm + hi_mm)
