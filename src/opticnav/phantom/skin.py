"""Skin phantom: a C-arm's four detector cameras looking at a textured back, with exact GT.

World frame (mm), documented here and used by every file the phantom writes:

* origin at the centre of the flat detector (the centre of the camera rectangle),
* z normal to the detector, pointing towards the patient (the cameras look along +z),
* x along the spine (head-feet), y lateral; right-handed.

The patient lies prone, the back ~``distance_mm`` (650 mm) from the detector. The
skin is a tilted ``plane`` or a back-like ``cylinder`` (axis along the spine, x);
its surface coordinates are (u lateral, v along the spine), isometric, in mm. The
exposed skin patch (``patch_width_mm`` x ``patch_length_mm``, centred at u = v = 0)
is framed by a dark surgical drape.

Four cameras (``cam1``..``cam4``, 2592 x 1920, 2.2 um pixels, f ~ 3450 px, i.e. a
7.6 mm lens) sit at the corners of a ``baseline_x_mm`` x ``baseline_y_mm`` rectangle in
the detector plane and converge on the patch centre, each with its own K, slight
distortion and small mounting errors. A diffuse light at the detector centre
illuminates the skin (Lambert, inverse square). Markers are flat white stickers.

Breathing (optional): the surface moves along its normal, ``d(k) = A (1 - cos(2 pi k
dt / T)) / 2`` (frame 0 at rest, towards the cameras). For the plane the texture moves
rigidly; for the cylinder the radius grows by d(k) about a fixed axis and the skin
stretches around it (material points keep their angle), while the rigid markers keep
their size. The ground truth is written per frame.

Patient motion (``motion="patient"``): breathing as above, then the whole patient moves
rigidly (``opticnav.phantom.skin_motion``): a smooth shift of up to ``patient_shift_mm``
and a rotation of up to ``patient_rotation_deg`` about a pivot ``patient_pivot_depth_mm``
under the skin at the patch centre, reached at the last frame. Everything on the patient
(skin, moles, markers, surface.json) moves with it. ``gt/patient_motion.csv`` holds the
rigid part, ``world_k_from_reference`` (the body's motion: what moves the points beneath
the skin), and, as extra columns, ``breathing_mm`` (the skin's own offset along its
normal, in the patient's frame, before the rigid motion) and ``hidden_fraction``.

Occluder (``occluder=OccluderOptions(...)``, ``opticnav.phantom.skin_occluder``): an
instrument shaft 60-120 mm above the skin sweeps over the patch, ray-cast in every camera
(so each camera sees it hide other skin) with its shadow. The ``visible`` column of the
ground truth leaves out the cameras in which a feature is hidden or in the shaft's shadow;
``gt/occlusion.csv`` gives the hidden share of the patch per frame and camera, and
``gt/occluder.csv`` the shaft's geometry per frame.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_csv, write_image, write_json
from opticnav.phantom._skin_kernels import shade_kernel
from opticnav.phantom.render import SensorOptions, render
from opticnav.phantom.skin_motion import PatientMotion
from opticnav.phantom.skin_occluder import (
    LIT_MIN,
    OccluderOptions,
    occlusion,
    patch_fractions,
    shaft_segments,
    solve_diameter,
)
from opticnav.phantom.skin_texture import KIND_NAMES, MODELS, SkinTexture
from opticnav.phantom.surfaces import Cylinder, Plane

FULL_WIDTH_PX = 2592
FULL_HEIGHT_PX = 1920
PIXEL_PITCH_MM = 0.0022
BACKGROUND_RADIANCE = 0.02  # rays that miss the surface (dark room)

FEATURE_HEADER = ("frame", "id", "x_mm", "y_mm", "z_mm", "diameter_mm", "kind", "visible",
                  "semi_major_mm", "semi_minor_mm", "angle_rad", "contrast", "u_mm", "v_mm")
FIDUCIAL_HEADER = ("frame", "marker", "x_mm", "y_mm", "z_mm", "diameter_mm", "visible",
                   "u_mm", "v_mm")
MOTION_HEADER = ("frame", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz", "breathing_mm",
                 "hidden_fraction")
#: gt/distractors.csv: marks on the skin that are NOT features to find (freckles, blood
#: drops, hairs): (x, y, z) its centre (a hair's root), (x2, y2, z2) its other end
DISTRACTOR_HEADER = ("frame", "kind", "id", "x_mm", "y_mm", "z_mm", "size_mm", "contrast",
                     "visible", "u_mm", "v_mm", "x2_mm", "y2_mm", "z2_mm")
OCCLUSION_HEADER = ("frame", "camera", "hidden_fraction", "occluded_fraction",
                    "shadowed_fraction")
OCCLUDER_HEADER = ("frame", "a_x_mm", "a_y_mm", "a_z_mm", "b_x_mm", "b_y_mm", "b_z_mm",
                   "diameter_mm")
#: the light at the detector centre: (x, y, z, intensity, radius_mm), a point light
DETECTOR_LIGHT = (0.0, 0.0, 0.0, 1.0, 0.0)
#: spacing (mm, material coordinates) of the patch samples of the hidden shares
PATCH_SAMPLE_MM = 1.0


def _default_sensor() -> SensorOptions:
    return SensorOptions(supersample=2, blur_sigma_px=0.6, vignetting=0.2)


@dataclass(frozen=True)
class SkinPhantomOptions:
    """Options of the skin phantom (validated). ``supersample`` overrides ``sensor``'s."""

    surface: str = "plane"  # 'plane' or 'cylinder'
    plane_tilt_deg: float = 12.0
    plane_tilt_azimuth_deg: float = 30.0  # direction of the tilt axis in the x-y plane
    cylinder_radius_mm: float = 320.0
    patch_width_mm: float = 180.0  # lateral (u)
    patch_length_mm: float = 250.0  # along the spine (v)
    distance_mm: float = 650.0  # detector to the skin at the patch centre
    n_moles: int = 275
    texture: str = "noise"  # skin texture model: 'noise' or 'pores' (skin_pores.py)
    n_markers: int = 8
    marker_diameter_mm: tuple[float, float] = (8.0, 12.0)
    n_frames: int = 1
    breathing_amplitude_mm: float = 0.0
    breathing_period_s: float = 4.0
    frame_interval_s: float = 0.5
    motion: str = "breathing"  # 'breathing' (as set above; 0 = static) or 'patient'
    patient_shift_mm: float = 10.0  # rigid shift at the last frame (motion='patient')
    patient_rotation_deg: float = 3.0  # rotation at the last frame
    patient_pivot_depth_mm: float = 60.0  # pivot under the skin at the patch centre
    occluder: OccluderOptions | None = None
    focal_px: float = 3450.0  # nominal, full resolution
    baseline_x_mm: float = 300.0
    baseline_y_mm: float = 230.0
    supersample: int = 2
    sensor: SensorOptions = field(default_factory=_default_sensor)
    image_scale: float = 1.0  # < 1 for tests: image size and K scaled
    visible_margin_px: float = 3.0  # beyond the feature's own radius
    workers: int = 1  # processes rendering the cameras of a frame in parallel

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"SkinPhantomOptions.{name}: {why}")

        if self.surface not in ("plane", "cylinder"):
            bad("surface", f"'plane' or 'cylinder', got {self.surface!r}")
        if not 0 <= self.plane_tilt_deg <= 30:
            bad("plane_tilt_deg", "in [0, 30]")
        if not 250 <= self.cylinder_radius_mm <= 400:
            bad("cylinder_radius_mm", "in [250, 400]")
        for f in ("patch_width_mm", "patch_length_mm"):
            if not 60 <= getattr(self, f) <= 400:
                bad(f, "in [60, 400]")
        if not 300 <= self.distance_mm <= 1500:
            bad("distance_mm", "in [300, 1500]")
        if self.texture not in MODELS:
            bad("texture", f"one of {MODELS}, got {self.texture!r}")
        if int(self.n_moles) != self.n_moles or not 150 <= self.n_moles <= 400:
            bad("n_moles", "integer in [150, 400]")
        if int(self.n_markers) != self.n_markers or not 6 <= self.n_markers <= 10:
            bad("n_markers", "integer in [6, 10]")
        lo, hi = self.marker_diameter_mm
        if not 4 <= lo <= hi <= 20:
            bad("marker_diameter_mm", "(min, max) with 4 <= min <= max <= 20")
        if int(self.n_frames) != self.n_frames or self.n_frames < 1:
            bad("n_frames", "integer >= 1")
        if not 0 <= self.breathing_amplitude_mm <= 30:
            bad("breathing_amplitude_mm", "in [0, 30]")
        if not self.breathing_period_s > 0 or not self.frame_interval_s > 0:
            bad("breathing_period_s/frame_interval_s", "must be > 0")
        if self.motion not in ("breathing", "patient"):
            bad("motion", f"'breathing' or 'patient', got {self.motion!r}")
        if not 0 <= self.patient_shift_mm <= 30:
            bad("patient_shift_mm", "in [0, 30]")
        if not 0 <= self.patient_rotation_deg <= 10:
            bad("patient_rotation_deg", "in [0, 10]")
        if not 0 <= self.patient_pivot_depth_mm <= 300:
            bad("patient_pivot_depth_mm", "in [0, 300]")
        if self.occluder is not None and not isinstance(self.occluder, OccluderOptions):
            bad("occluder", "None or an OccluderOptions")
        if not 1500 <= self.focal_px <= 6000:
            bad("focal_px", "in [1500, 6000]")
        if not (50 <= self.baseline_x_mm <= 600 and 50 <= self.baseline_y_mm <= 600):
            bad("baseline_x_mm/baseline_y_mm", "in [50, 600]")
        if int(self.supersample) != self.supersample or not 1 <= self.supersample <= 8:
            bad("supersample", "integer in [1, 8]")
        if not isinstance(self.sensor, SensorOptions):
            bad("sensor", "a SensorOptions")
        if not 0.05 <= self.image_scale <= 1.0:
            bad("image_scale", "in [0.05, 1]")
        if not self.visible_margin_px >= 0:
            bad("visible_margin_px", "must be >= 0")
        if int(self.workers) != self.workers or not 1 <= self.workers <= 8:
            bad("workers", "integer in [1, 8]")
        object.__setattr__(self, "marker_diameter_mm", (float(lo), float(hi)))

    @property
    def sensor_options(self) -> SensorOptions:
        return dataclasses.replace(self.sensor, supersample=int(self.supersample))

    @property
    def texel_mm(self) -> float:
        """Background texel: half a sub-pixel ray's footprint at the patch, 0.02-0.4 mm
        (0.047 mm at full size with supersample 2); finer texture than the rays resolve
        would only alias, so scaled-down phantoms get a coarser (low-passed) texture."""
        foot = self.distance_mm / (self.focal_px * self.image_scale * self.supersample)
        return float(np.clip(0.5 * foot, 0.02, 0.4))

    @property
    def patch_mm(self) -> tuple[float, float, float, float]:
        return (-self.patch_width_mm / 2, self.patch_width_mm / 2,
                -self.patch_length_mm / 2, self.patch_length_mm / 2)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["marker_diameter_mm"] = list(self.marker_diameter_mm)
        return d

    @staticmethod
    def from_settings(settings: dict) -> SkinPhantomOptions:
        """Options from flat ``{name: value}`` settings (the CLI's ``--set``): a field name,
        or ``occluder.<field>`` for the occluder (``occluder=True`` for the default
        shaft, ``False``/``None`` for none). ValueError naming an unknown field."""
        top, nested = {}, {}
        for key, value in settings.items():
            head, dot, rest = key.partition(".")
            if dot:
                if head != "occluder":
                    raise ValueError(f"SkinPhantomOptions.{head}: has no fields to set "
                                     f"({key!r})")
                nested.setdefault(head, {})[rest] = value
            else:
                top[key] = value
        names = {f.name for f in dataclasses.fields(SkinPhantomOptions)}
        for key in top:
            if key not in names:
                raise ValueError(f"SkinPhantomOptions.{key}: no such option")
        occ = top.pop("occluder", None)
        occ_fields = {f.name for f in dataclasses.fields(OccluderOptions)}
        for key in nested.get("occluder", {}):
            if key not in occ_fields:
                raise ValueError(f"OccluderOptions.{key}: no such option")
        if occ not in (None, True, False):
            raise ValueError(f"SkinPhantomOptions.occluder: True, False or None, got {occ!r}")
        if occ is True or (occ is None and "occluder" in nested):
            top["occluder"] = OccluderOptions(**nested.get("occluder", {}))
        elif "occluder" in nested:
            raise ValueError("SkinPhantomOptions.occluder: occluder.* set with occluder off")
        return SkinPhantomOptions(**top)


# -- rig ------------------------------------------------------------------------------

def _look_at(center, target, roll_rad: float) -> Rigid3:
    """cam_from_world of a camera at ``center`` looking at ``target``, image x ~ world x."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return Rigid3(R, -R @ center)


def make_rig(options: SkinPhantomOptions, rng: np.random.Generator) -> Rig:
    """The four detector cameras, with per-camera K, distortion and mounting errors."""
    s = options.image_scale
    w = int(round(FULL_WIDTH_PX * s))
    h = int(round(FULL_HEIGHT_PX * s))
    target0 = np.array([0.0, 0.0, options.distance_mm])
    bx, by = options.baseline_x_mm / 2, options.baseline_y_mm / 2
    corners = [(-bx, -by), (bx, -by), (-bx, by), (bx, by)]
    cams = []
    for i, (x, y) in enumerate(corners):
        f = options.focal_px * (1 + rng.normal(0, 0.01))
        fx, fy = f, f * (1 + rng.normal(0, 5e-4))
        cx = (FULL_WIDTH_PX - 1) / 2 + rng.normal(0, 8.0)
        cy = (FULL_HEIGHT_PX - 1) / 2 + rng.normal(0, 8.0)
        # scale the full-resolution K (pixel centres: x_s + 0.5 = (x + 0.5) s)
        K = np.array([[fx * s, 0.0, (cx + 0.5) * s - 0.5],
                      [0.0, fy * s, (cy + 0.5) * s - 0.5],
                      [0.0, 0.0, 1.0]])
        dist = np.array([-0.07 + rng.normal(0, 0.01), 0.04 + rng.normal(0, 0.01),
                         rng.normal(0, 2e-4), rng.normal(0, 2e-4), 0.0])
        center = np.array([x, y, 0.0]) + rng.normal(0, 1.0, 3)
        target = target0 + rng.normal(0, 5.0, 3)
        pose = _look_at(center, target, rng.normal(0, np.radians(0.5)))
        cams.append(Camera(f"cam{i + 1}", w, h, K, dist, pose))
    return Rig(tuple(cams))


# -- surface and scene ------------------------------------------------------------------

def breathing_offset_mm(options: SkinPhantomOptions, frame: int) -> float:
    """Displacement of the surface along its normal (towards the cameras) at ``frame``."""
    ph = 2 * np.pi * frame * options.frame_interval_s / options.breathing_period_s
    return float(options.breathing_amplitude_mm * 0.5 * (1 - np.cos(ph)))


def _plane_normal(options: SkinPhantomOptions) -> np.ndarray:
    """Unit normal of the tilted plane, pointing towards the cameras (-z tilted)."""
    az = np.radians(options.plane_tilt_azimuth_deg)
    axis = np.array([np.cos(az), np.sin(az), 0.0])
    th = np.radians(options.plane_tilt_deg)
    n0 = np.array([0.0, 0.0, -1.0])
    # Rodrigues rotation of n0 about axis by th
    return (n0 * np.cos(th) + np.cross(axis, n0) * np.sin(th)
            + axis * (axis @ n0) * (1 - np.cos(th)))


def surface_at(options: SkinPhantomOptions, frame: int,
               motion: PatientMotion | None = None) -> Plane | Cylinder:
    """The true skin surface of ``frame`` (u lateral, v along the spine): breathing, then
    ``motion`` (``make_patient_motion``; required with ``options.motion == 'patient'``)."""
    surf = _breathing_surface_at(options, frame)
    if motion is None:
        if options.motion == "patient" and options.n_frames > 1:
            raise ValueError("surface_at: motion='patient' needs the PatientMotion "
                             "(make_patient_motion)")
        return surf
    return surf.moved(motion.world_k_from_reference(frame))


def make_patient_motion(options: SkinPhantomOptions, rng: np.random.Generator
                        ) -> PatientMotion | None:
    """The patient's rigid motion (None unless ``options.motion == 'patient'``)."""
    if options.motion != "patient":
        return None
    ref = _breathing_surface_at(options, 0)
    c = ref.point_at(np.zeros((1, 2)))
    pivot = c[0] - options.patient_pivot_depth_mm * ref.normal_at(c)[0]
    return PatientMotion.random(options.n_frames, pivot_mm=pivot,
                                shift_mm=options.patient_shift_mm,
                                rotation_rad=np.radians(options.patient_rotation_deg), rng=rng)


def _breathing_surface_at(options: SkinPhantomOptions, frame: int) -> Plane | Cylinder:
    d = breathing_offset_mm(options, frame)
    D = options.distance_mm
    if options.surface == "plane":
        n = _plane_normal(options)
        return Plane(np.array([0.0, 0.0, D]) + d * n, n, u_axis=np.array([0.0, 1.0, 0.0]))
    R0 = options.cylinder_radius_mm
    return Cylinder(np.array([0.0, 0.0, D + R0]), np.array([1.0, 0.0, 0.0]), R0 + d,
                    np.array([0.0, 0.0, -1.0]))


def _stretch(options: SkinPhantomOptions, surf) -> float:
    """Frame u / material u (the cylinder's skin stretches with the radius)."""
    if isinstance(surf, Cylinder):
        return surf.radius_mm / options.cylinder_radius_mm
    return 1.0


@dataclass(frozen=True, eq=False)
class SkinScene:
    """Everything needed to shade one frame (picklable for a process pool).

    ``motion``: the patient's rigid motion (None: static); ``occluder``: the shaft's
    capsule (7,) of this frame (``skin_occluder.shaft_segments``) or None; ``lights``:
    (L, 5) rows (x, y, z, intensity, radius_mm), default the detector light.
    """

    options: SkinPhantomOptions
    texture: SkinTexture
    frame: int
    motion: PatientMotion | None = None
    occluder: np.ndarray | None = None
    lights: np.ndarray | None = None

    @property
    def surface(self):
        return surface_at(self.options, self.frame, self.motion)

    @property
    def light_rows(self) -> np.ndarray:
        return (np.array([DETECTOR_LIGHT]) if self.lights is None
                else np.ascontiguousarray(self.lights, np.float64))

    def marker_uv_frame(self) -> np.ndarray:
        """Marker centres in the frame's surface coordinates (rigid stickers)."""
        k = _stretch(self.options, self.surface)
        return self.texture.markers.uv_mm * np.array([k, 1.0])

    def feature_uv_frame(self) -> np.ndarray:
        k = _stretch(self.options, self.surface)
        return self.texture.features.uv_mm * np.array([k, 1.0])

    def shader(self, camera: Camera):
        """``shade(origin, dirs, rows)`` for ``camera`` (render.Shade).

        One fused numba kernel per band (``_skin_kernels.shade_kernel``): ray-surface and
        ray-shaft intersection, surface coordinates, footprint, irradiance with shadows
        and albedo (same formulas as ``surfaces.py``).
        """
        surf = self.surface
        k = _stretch(self.options, surf)
        targs = self.texture.kernel_args(marker_uv_mm=self.marker_uv_frame())
        alpha = 1.0 / (camera.focal_px * self.options.supersample)  # sub-pixel ray (rad)
        stype, geo = surface_geometry(surf)
        lights = self.light_rows
        d_ref = float(self.options.distance_mm)
        has_occ = self.occluder is not None
        occ = (np.zeros(7) if self.occluder is None
               else np.ascontiguousarray(self.occluder, np.float64))
        occ_albedo = self.options.occluder.albedo if has_occ else 0.0

        def shade(origin, dirs, rows):
            return shade_kernel(np.ascontiguousarray(origin, np.float64),
                                np.ascontiguousarray(dirs, np.float64), stype, geo, alpha,
                                lights, d_ref, k, BACKGROUND_RADIANCE, targs, occ, has_occ,
                                occ_albedo)

        return shade


def surface_geometry(surf) -> tuple[int, np.ndarray]:
    """(type, parameters) of a surface for the kernels: 0 = plane (point, normal, u, v),
    1 = cylinder (axis point, axis direction, ref, axis x ref, radius)."""
    if isinstance(surf, Plane):
        return 0, np.concatenate([surf.point_mm, surf.normal, surf.u_axis, surf.v_axis])
    b = np.cross(surf.axis_dir, surf.ref)
    return 1, np.concatenate([surf.axis_point_mm, surf.axis_dir, surf.ref, b,
                              [surf.radius_mm]])


def _render_one(args):
    scene, camera, rng = args
    return render(camera, scene.shader(camera), options=scene.options.sensor_options, rng=rng)


# -- ground truth -------------------------------------------------------------------------

def _visible(rig: Rig, points, normals, radius_mm, margin_px, *, surface=None,
             occluder=None, lights=None, d_ref_mm: float = 0.0) -> list[str]:
    """Per point: the cameras that see it ('|'-joined): facing, inside with a margin, and
    (with an ``occluder``) neither hidden by it nor in its shadow at the centre and at 8
    points of its rim (``radius_mm`` along the ``surface``'s tangents), with the same
    margin (px) from the shaft's and its shadow's edges."""
    names = [[] for _ in range(len(points))]
    radius_mm = np.broadcast_to(np.asarray(radius_mm, float), (len(points),))
    if occluder is not None and len(points):
        e_u, e_v = surface.tangents_at(points)
        th = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        rim = [points]
        for a in th:
            rim.append(points + radius_mm[:, None] * (np.cos(a) * e_u + np.sin(a) * e_v))
        samples = np.concatenate(rim)  # (9 N, 3), sample j of point i at j * N + i
        snormals = np.tile(normals, (9, 1))
    for cam in rig.cameras:
        c = cam.center_world
        to_cam = c - points
        dist = np.linalg.norm(to_cam, axis=1)
        facing = np.einsum("ij,ij->i", to_cam, normals) / dist > np.cos(np.radians(80))
        px = cam.project(points)
        depth = cam.world_to_cam(points)[:, 2]
        r_px = radius_mm * cam.focal_px / np.maximum(depth, 1e-9)
        ok = facing & np.isfinite(px).all(axis=1)
        inside = np.zeros(len(points), bool)
        for i in np.flatnonzero(ok):
            inside[i] = cam.in_image(px[i:i + 1], margin_px=r_px[i] + margin_px)[0]
        seen = ok & inside
        if occluder is not None and len(points):
            # the shaft widened by the margin (at its distance), as the image border is
            grown = np.array(occluder, np.float64)
            grown[6] += margin_px * np.linalg.norm(0.5 * (grown[:3] + grown[3:6]) - c) \
                / cam.focal_px
            occ, lit = occlusion(samples, snormals, c, grown, lights, d_ref_mm)
            hidden = (occ | (lit < LIT_MIN)).reshape(9, len(points)).any(axis=0)
            seen &= ~hidden
        for i in np.flatnonzero(seen):
            names[i].append(cam.name)
    return ["|".join(x) for x in names]


def ground_truth(options: SkinPhantomOptions, texture: SkinTexture, rig: Rig, frame: int,
                 scene: SkinScene | None = None):
    """(feature rows, fiducial rows, surface json, distractor rows) of ``frame``
    (``scene``: its motion, occluder and lights; default a static scene)."""
    scene = SkinScene(options, texture, frame) if scene is None else scene
    surf = scene.surface
    k = _stretch(options, surf)
    occ = dict(surface=surf, occluder=scene.occluder, lights=scene.light_rows,
               d_ref_mm=float(options.distance_mm))
    f = texture.features
    fuv = scene.feature_uv_frame()
    fp = surf.point_at(fuv)
    diam = f.diameter_mm * np.sqrt(k)  # stretched around the cylinder
    vis = _visible(rig, fp, surf.normal_at(fp), 0.5 * diam, options.visible_margin_px, **occ)
    kinds = f.kind_names
    frows = []
    for i in range(len(f)):
        frows.append((frame, i, float(fp[i, 0]), float(fp[i, 1]), float(fp[i, 2]),
                      float(diam[i]), kinds[i], vis[i], float(f.semi_major_mm[i]),
                      float(f.semi_minor_mm[i]), float(f.angle_rad[i]), float(f.contrast[i]),
                      float(fuv[i, 0]), float(fuv[i, 1])))
    m = texture.markers
    muv = scene.marker_uv_frame()
    mp = surf.point_at(muv)
    mvis = _visible(rig, mp, surf.normal_at(mp), 0.5 * m.diameter_mm, options.visible_margin_px,
                    **occ)
    mrows = [(frame, j, float(mp[j, 0]), float(mp[j, 1]), float(mp[j, 2]),
              float(m.diameter_mm[j]), mvis[j], float(muv[j, 0]), float(muv[j, 1]))
             for j in range(len(m))]
    drows = []
    marks = texture.marks
    if marks is not None and len(marks):
        duv = marks.uv_mm * np.array([k, 1.0])
        dp = surf.point_at(duv)
        dd = marks.diameter_mm * np.sqrt(k)
        dvis = _visible(rig, dp, surf.normal_at(dp), 0.5 * dd, options.visible_margin_px, **occ)
        for i in range(len(marks)):
            x = tuple(float(c) for c in dp[i])
            drows.append((frame, KIND_NAMES[marks.kind[i]], i, *x, float(dd[i]),
                          float(marks.contrast[i]), dvis[i], float(duv[i, 0]),
                          float(duv[i, 1]), *x))
    return frows, mrows, {"frame": frame, **surf.to_json()}, drows


def patch_samples(options: SkinPhantomOptions, surf, *, spacing_mm: float = PATCH_SAMPLE_MM):
    """(points, normals) (N, 3): the exposed patch on a regular grid of the skin's material
    coordinates (cell centres, ``spacing_mm``), on the frame's surface ``surf``."""
    u0, u1, v0, v1 = options.patch_mm
    us = np.arange(u0 + 0.5 * spacing_mm, u1, spacing_mm)
    vs = np.arange(v0 + 0.5 * spacing_mm, v1, spacing_mm)
    uu, vv = np.meshgrid(us, vs)
    uv = np.stack([uu.ravel() * _stretch(options, surf), vv.ravel()], axis=1)
    p = surf.point_at(uv)
    return p, surf.normal_at(p)


def occluder_capsules(options: SkinPhantomOptions, rig: Rig, motion: PatientMotion | None,
                      lights_of_frame) -> np.ndarray | None:
    """(n_frames, 7) shaft capsules, the diameter solved for ``hidden_fraction`` if set."""
    oc = options.occluder
    if oc is None:
        return None
    ref = _breathing_surface_at(options, 0)
    n = options.n_frames
    if oc.hidden_fraction is None:
        return shaft_segments(oc, ref, n)
    samples = [patch_samples(options, surface_at(options, k, motion), spacing_mm=2.0)
               for k in range(n)]
    d_ref = float(options.distance_mm)

    def worst_hidden(diameter_mm):
        caps = shaft_segments(oc, ref, n, diameter_mm=diameter_mm)
        return max(patch_fractions(rig, p, nrm, caps[k], lights_of_frame(k), d_ref)[:, 2].mean()
                   for k, (p, nrm) in enumerate(samples))

    return shaft_segments(oc, ref, n, diameter_mm=solve_diameter(worst_hidden,
                                                                 oc.hidden_fraction))


# -- the phantom ----------------------------------------------------------------------------

def make_skin_phantom(out_dir: str | Path, *, seed: int,
                      options: SkinPhantomOptions | None = None) -> dict:
    """Render the skin phantom into ``out_dir`` (must be empty or absent); return a summary.

    Writes ``capture/rig.yaml``, ``capture/frames/NNNNNN/camK.png``, ``gt/skin_features.csv``,
    ``gt/fiducials.csv``, ``gt/surface.json``, ``gt/patient_motion.csv``,
    ``gt/rig_true.yaml`` and ``gt/phantom.json`` (options, seed, summary), with an
    occluder ``gt/occluder.csv`` and ``gt/occlusion.csv``, and where the skin carries
    marks that are not features (freckles, ...) ``gt/distractors.csv``.
    Every file is written atomically.
    """
    options = SkinPhantomOptions() if options is None else options
    if not isinstance(options, SkinPhantomOptions):
        raise ValueError("options: expected SkinPhantomOptions")
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError("output directory exists and is not empty", path=out)
    rng = np.random.default_rng(seed)
    rig = make_rig(options, rng)
    texture = SkinTexture.generate(options.patch_mm, n_features=options.n_moles,
                                   n_markers=options.n_markers, rng=rng,
                                   marker_diameter_mm=options.marker_diameter_mm,
                                   texel_mm=options.texel_mm, model=options.texture)
    noise_rngs = rng.spawn(options.n_frames * len(rig))
    # drawn after everything above, so that the options added since leave the
    # phantoms of the earlier options unchanged
    motion = make_patient_motion(options, rng)

    def lights_of_frame(k):
        return np.array([DETECTOR_LIGHT])

    capsules = occluder_capsules(options, rig, motion, lights_of_frame)
    scenes = [SkinScene(options, texture, fr, motion,
                        None if capsules is None else capsules[fr], lights_of_frame(fr))
              for fr in range(options.n_frames)]

    cap = out / "capture"
    gt = out / "gt"
    save_rig(rig, cap / "rig.yaml")
    save_rig(rig, gt / "rig_true.yaml")
    feat_rows, fid_rows, surfaces, motion_rows, occl_rows, dis_rows = [], [], [], [], [], []
    d_ref = float(options.distance_mm)
    for sc in scenes:
        fr = sc.frame
        a, b, s, d = ground_truth(options, texture, rig, fr, sc)
        feat_rows += a
        fid_rows += b
        dis_rows += d
        surfaces.append(s)
        hidden = 0.0
        if sc.occluder is not None:
            p, nrm = patch_samples(options, sc.surface)
            fr_occ = patch_fractions(rig, p, nrm, sc.occluder, sc.light_rows, d_ref)
            hidden = float(fr_occ[:, 2].mean())
            occl_rows += [(fr, cam.name, float(h), float(o), float(sh))
                          for cam, (o, sh, h) in zip(rig.cameras, fr_occ)]
        m = Rigid3() if motion is None else motion.world_k_from_reference(fr)
        motion_rows.append((fr, *(float(x) for x in m.t), *(float(x) for x in m.rvec),
                            breathing_offset_mm(options, fr), hidden))
    write_csv(gt / "skin_features.csv", FEATURE_HEADER, feat_rows)
    write_csv(gt / "fiducials.csv", FIDUCIAL_HEADER, fid_rows)
    write_json(gt / "surface.json", {"frames": surfaces})
    write_csv(gt / "patient_motion.csv", MOTION_HEADER, motion_rows)
    if dis_rows:
        write_csv(gt / "distractors.csv", DISTRACTOR_HEADER, dis_rows)
    if capsules is not None:
        write_csv(gt / "occluder.csv", OCCLUDER_HEADER,
                  [(fr, *(float(x) for x in c[:6]), float(2 * c[6]))
                   for fr, c in enumerate(capsules)])
        write_csv(gt / "occlusion.csv", OCCLUSION_HEADER, occl_rows)

    t0 = time.perf_counter()
    frame_s = []
    pool = None
    if options.workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("fork").Pool(options.workers)
    try:
        for sc in scenes:
            fr = sc.frame
            t1 = time.perf_counter()
            jobs = [(sc, cam, noise_rngs[fr * len(rig) + i])
                    for i, cam in enumerate(rig.cameras)]
            images = pool.map(_render_one, jobs) if pool else [_render_one(j) for j in jobs]
            for cam, img in zip(rig.cameras, images):
                write_image(cap / "frames" / f"{fr:06d}" / f"{cam.name}.png", img)
            frame_s.append(time.perf_counter() - t1)
    finally:
        if pool is not None:
            pool.close()
            pool.join()

    n_vis = [len(v.split("|")) if v else 0 for v in (r[7] for r in feat_rows if r[0] == 0)]
    summary = {
        "out_dir": str(out), "seed": int(seed), "surface": options.surface,
        "n_frames": options.n_frames, "n_moles": len(texture.features),
        "n_markers": len(texture.markers), "cameras": rig.names,
        "image_size": [rig.cameras[0].width, rig.cameras[0].height],
        "moles_visible_ge2": int(sum(n >= 2 for n in n_vis)),
        "moles_visible_all": int(sum(n == len(rig) for n in n_vis)),
        "render_s": time.perf_counter() - t0, "render_s_per_frame": frame_s,
    }
    if capsules is not None:
        summary["occluder_diameter_mm"] = float(2 * capsules[0, 6])
        summary["hidden_fraction"] = [r[-1] for r in motion_rows]
    write_text_json = {"seed": int(seed), "options": options.to_json(), "summary": summary}
    write_json(gt / "phantom.json", json.loads(json.dumps(write_text_json, default=str)))
    return summary


# -- verification helpers (tests, benchmarks) ------------------------------------------------

def marker_image_centroid_px(camera: Camera, surface, uv_mm, diameter_mm: float,
                             n_boundary: int = 720) -> np.ndarray:
    """Exact centroid (2,) of the image region of a uniform disc on ``surface``.

    The disc (centre ``uv_mm`` in the surface's coordinates, geodesic radius
    ``diameter_mm / 2``) is traced along its boundary, projected through ``camera``
    (distortion included) and the area centroid of the image polygon returned. Unlike
    the projection of the centre, this includes the perspective shift of the centroid.
    """
    th = np.linspace(0, 2 * np.pi, n_boundary, endpoint=False)
    r = 0.5 * diameter_mm
    uv = np.asarray(uv_mm, float) + r * np.stack([np.cos(th), np.sin(th)], axis=1)
    px = camera.project(surface.point_at(uv))
    x, y = px[:, 0], px[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = 0.5 * cross.sum()
    return np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)


def measure_bright_disc_px(image: np.ndarray, guess_px, radius_px: float) -> np.ndarray | None:
    """Intensity-weighted centroid (2,) of the bright blob nearest ``guess_px``.

    Local background = median of an annulus around the blob; threshold halfway to the
    blob's level; the connected component at the guess, dilated by 3 px to take in the
    blurred edge, weighted by (intensity - background - 10 % of the contrast), clipped
    at 0. None if nothing bright is found.
    """
    import cv2

    img = np.asarray(image, np.float64)
    h, w = img.shape
    half = int(np.ceil(1.6 * radius_px + 6))
    gx, gy = int(round(guess_px[0])), int(round(guess_px[1]))
    x0, x1 = max(0, gx - half), min(w, gx + half + 1)
    y0, y1 = max(0, gy - half), min(h, gy + half + 1)
    if x1 - x0 < 5 or y1 - y0 < 5:
        return None
    roi = img[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    rr = np.hypot(xx - guess_px[0], yy - guess_px[1])
    in_ring = (rr > 1.3 * radius_px + 2) & (rr < 1.6 * radius_px + 5)
    ring = roi[in_ring]
    core = roi[rr < 0.6 * radius_px]
    if ring.size < 8 or core.size < 1:
        return None
    bg = float(np.median(ring))
    peak = float(np.percentile(core, 90))
    if peak - bg < 20:
        return None
    mask = (roi > 0.5 * (bg + peak)).astype(np.uint8)
    n, lab = cv2.connectedComponents(mask, connectivity=8)
    cand = lab[rr < 0.6 * radius_px]
    cand = cand[cand > 0]
    if cand.size == 0:
        return None
    comp = (lab == np.bincount(cand).argmax()).astype(np.uint8)
    comp = cv2.dilate(comp, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))).astype(bool)
    # weights above 10 % of the blob's contrast: the skin texture around it adds nothing.
    # (No sloped background model: under an opaque sticker there is no skin gradient,
    # and subtracting one would tilt the flat top's weights.)
    wgt = np.where(comp, np.maximum(roi - bg - 0.1 * (peak - bg), 0.0), 0.0)
    s = wgt.sum()
    return np.array([(wgt * xx).sum() / s, (wgt * yy).sum() / s])
