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

Skin texture (``texture``): ``'noise'`` (band-limited fine noise, ``skin_texture``) or
``'pores'``, a second, independent model (pores 0.5-1 mm apart, furrows, mottling, faint
freckles, irregular mole outlines: ``skin_pores``). The features to find are exactly the
rows of ``gt/skin_features.csv``: moles and pigment spots (``kind`` ``mole`` / ``spot``,
``diameter_mm`` for size cuts). Pores, furrows, freckles, hair, blood and iodine are not
features and are never listed there.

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

Surgery conditions (``conditions=SurgeryConditions.preset('realistic')``,
``opticnav.phantom.skin_conditions``): wet skin with view-dependent specular highlights
from surgical lamps, body hair, iodine and blood stains, a raised, wavy, woven drape edge,
and lamps that move and dim between frames; ``'ideal'`` (the default) has none. Their
parameters are written to ``gt/phantom.json``. What is not a feature is in the ground
truth: blood drops, freckles and hairs in ``gt/distractors.csv``, and per frame and camera
``gt/masks/NNNNNN/<camera>.png`` (with conditions or an occluder), a uint8 image whose
bits flag the pixels that any sub-pixel ray of which met: 1 a specular highlight, 2 a hair,
4 blood, 8 the occluder, 16 its shadow, 32 the drape, 64 iodine (``MASK_BITS``).
The lamps of every frame are in ``gt/lights.csv``; the ``visible`` column also leaves out
the cameras in which a feature lies under the drape or behind its raised edge.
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
from opticnav.phantom import _skin_kernels as K
from opticnav.phantom.render import SensorOptions, render
from opticnav.phantom.skin_conditions import (
    HAIR_POINTS,
    PRESETS,
    Hairs,
    SurgeryConditions,
    bump_rasters,
    drape_fold_raster,
    drape_wave,
    hair_cells,
    iodine_raster,
    lamp_rows,
    make_blood,
    make_hairs,
)
from opticnav.phantom.skin_motion import PatientMotion
from opticnav.phantom.skin_occluder import (
    LIT_MIN,
    OccluderOptions,
    occlusion,
    patch_fractions,
    shaft_segments,
    solve_diameter,
)
from opticnav.phantom.skin_texture import (
    DRAPE_ALBEDO,
    KIND_NAMES,
    MODELS,
    SkinTexture,
    _band_limited_noise,
)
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
LIGHTS_HEADER = ("frame", "light", "x_mm", "y_mm", "z_mm", "intensity", "radius_mm")
#: gt/masks bits (the kernel's per-ray flags)
MASK_BITS = {"highlight": K.F_HIGHLIGHT, "hair": K.F_HAIR, "blood": K.F_BLOOD,
             "occluder": K.F_OCCLUDER, "shadow": K.F_SHADOW, "drape": K.F_DRAPE,
             "iodine": K.F_IODINE}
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
    conditions: SurgeryConditions = field(default_factory=SurgeryConditions)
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
        if not isinstance(self.conditions, SurgeryConditions):
            bad("conditions", "a SurgeryConditions (SurgeryConditions.preset(name))")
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
        ``occluder.<field>`` for the occluder (``occluder=True`` for the default shaft,
        ``False``/``None`` for none), ``conditions`` a preset name (``'ideal'``,
        ``'realistic'``) and ``conditions.<field>`` a change to it. ValueError naming an
        unknown or bad field."""
        top, nested = {}, {}
        for key, value in settings.items():
            head, dot, rest = key.partition(".")
            if dot:
                if head not in ("occluder", "conditions"):
                    raise ValueError(f"SkinPhantomOptions.{head}: has no fields to set "
                                     f"({key!r})")
                nested.setdefault(head, {})[rest] = value
            else:
                top[key] = value
        names = {f.name for f in dataclasses.fields(SkinPhantomOptions)}
        for key in top:
            if key not in names:
                raise ValueError(f"SkinPhantomOptions.{key}: no such option")
        for head, cls in (("occluder", OccluderOptions), ("conditions", SurgeryConditions)):
            fields = {f.name for f in dataclasses.fields(cls)}
            for key in nested.get(head, {}):
                if key not in fields:
                    raise ValueError(f"{cls.__name__}.{key}: no such option")
        occ = top.pop("occluder", None)
        if occ not in (None, True, False):
            raise ValueError(f"SkinPhantomOptions.occluder: True, False or None, got {occ!r}")
        if occ is True or (occ is None and "occluder" in nested):
            top["occluder"] = OccluderOptions(**nested.get("occluder", {}))
        elif "occluder" in nested:
            raise ValueError("SkinPhantomOptions.occluder: occluder.* set with occluder off")
        cond = top.pop("conditions", "ideal")
        if isinstance(cond, str):
            if cond not in PRESETS:
                raise ValueError(f"SkinPhantomOptions.conditions: one of {PRESETS}, "
                                 f"got {cond!r}")
            cond = SurgeryConditions.preset(cond)
        if not isinstance(cond, SurgeryConditions):
            raise ValueError(f"SkinPhantomOptions.conditions: a preset name, got {cond!r}")
        top["conditions"] = dataclasses.replace(cond, **nested.get("conditions", {}))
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
class SceneExtras:
    """The surgery conditions' data of a phantom, drawn once and shared by its frames
    (all in the skin's material coordinates, carried with the patient)."""

    conditions: SurgeryConditions
    hairs: Hairs
    hair_grid: tuple  # skin_conditions.hair_cells
    bump: tuple | None  # (slope_u, slope_v, origin, texel) of the wet film
    folds: tuple | None  # (raster, origin, texel) of the drape
    wave: np.ndarray  # (4, 3, 3) drape edge

    @staticmethod
    def none() -> SceneExtras:
        z = np.zeros(0)
        return SceneExtras(SurgeryConditions(), Hairs(np.zeros((0, HAIR_POINTS, 3)), z, z),
                           ((0.0, 0.0), 1.0, 1, 1, np.zeros(2, np.int64),
                            np.zeros(0, np.int64)), None, None, np.zeros((4, 3, 3)))


def make_extras(options: SkinPhantomOptions, texture: SkinTexture, rng: np.random.Generator
                ) -> tuple[SceneExtras, SkinTexture]:
    """The conditions' hairs, film, drape (SceneExtras) and the texture with their stains."""
    c = options.conditions
    patch = options.patch_mm
    bln = _band_limited_noise
    # one generator each: turning one condition off leaves the others as they were
    r_hair, r_blood, r_iodine, r_bump, r_folds, r_wave = rng.spawn(6)
    hairs = make_hairs(c, patch, r_hair)
    blood = None
    if c.blood_drops_per_cm2 > 0 or c.blood_smears > 0:
        blood = make_blood(c, patch, r_blood, features=texture.features,
                           markers=texture.markers, marks=texture.marks)
    stain = (iodine_raster(c, patch, r_iodine, band_limited_noise=bln)
             if c.iodine_coverage > 0 else None)
    bump = bump_rasters(c, patch, r_bump, band_limited_noise=bln) if c.wet else None
    folds = (drape_fold_raster(c, patch, r_folds, band_limited_noise=bln)
             if c.has_drape_model else None)
    wave = drape_wave(c, r_wave)
    if blood is not None or stain is not None:
        texture = texture.with_additions(marks=blood, stain=stain)
    return SceneExtras(c, hairs, hair_cells(hairs, patch), bump, folds, wave), texture


@dataclass(frozen=True, eq=False)
class SkinScene:
    """Everything needed to shade one frame (picklable for a process pool).

    ``motion``: the patient's rigid motion (None: static); ``occluder``: the shaft's
    capsule (7,) of this frame (``skin_occluder.shaft_segments``) or None; ``lights``:
    (L, 5) rows (x, y, z, intensity, radius_mm), default the detector light; ``extras``:
    the surgery conditions (default none); ``masks``: also render the flag channels.
    """

    options: SkinPhantomOptions
    texture: SkinTexture
    frame: int
    motion: PatientMotion | None = None
    occluder: np.ndarray | None = None
    lights: np.ndarray | None = None
    extras: SceneExtras | None = None
    masks: bool = False

    @property
    def surface(self):
        return surface_at(self.options, self.frame, self.motion)

    @property
    def light_rows(self) -> np.ndarray:
        return (np.array([DETECTOR_LIGHT]) if self.lights is None
                else np.ascontiguousarray(self.lights, np.float64))

    @property
    def extras_or_none(self) -> SceneExtras:
        return SceneExtras.none() if self.extras is None else self.extras

    def marker_uv_frame(self) -> np.ndarray:
        """Marker centres in the frame's surface coordinates (rigid stickers)."""
        k = _stretch(self.options, self.surface)
        return self.texture.markers.uv_mm * np.array([k, 1.0])

    def feature_uv_frame(self) -> np.ndarray:
        k = _stretch(self.options, self.surface)
        return self.texture.features.uv_mm * np.array([k, 1.0])

    def hair_points(self) -> np.ndarray:
        """(H, HAIR_POINTS, 3) the hairs' polylines in world mm at this frame."""
        hairs = self.extras_or_none.hairs
        if len(hairs) == 0:
            return np.zeros((0, HAIR_POINTS, 3))
        surf = self.surface
        k = _stretch(self.options, surf)
        uv = hairs.uvh[:, :, :2].reshape(-1, 2) * np.array([k, 1.0])
        p = surf.point_at(uv)
        return (p + hairs.uvh[:, :, 2].reshape(-1, 1) * surf.normal_at(p)).reshape(
            len(hairs), HAIR_POINTS, 3)

    def condition_args(self) -> tuple:
        """(cp, geo_d, wave, bump_u, bump_v, folds, hair points, widths, albedos, start,
        items): the surgery conditions for ``_skin_kernels.shade_kernel``."""
        ex = self.extras_or_none
        c = ex.conditions
        surf = self.surface
        cp = np.zeros(K.N_CP)
        cp[K.CP_WET] = float(c.wet)
        cp[K.CP_F0] = c.film_f0
        cp[K.CP_ROUGH] = c.film_roughness
        cp[K.CP_AMBIENT] = c.ambient
        cp[K.CP_DRAPE] = float(c.has_drape_model)
        cp[K.CP_RAISED] = c.drape_raised_mm
        cp[K.CP_DRAPE_ALB] = DRAPE_ALBEDO
        cp[K.CP_WEAVE] = c.drape_weave
        cp[K.CP_WEAVE_MM] = c.drape_weave_mm
        cp[K.CP_OPENING:K.CP_OPENING + 4] = self.options.patch_mm
        # the drape's layer: the skin surface offset along its normal
        raised = c.drape_raised_mm
        if isinstance(surf, Plane):
            off = Plane(surf.point_mm + raised * surf.normal, surf.normal, u_axis=surf.u_axis)
            cp[K.CP_USCALE] = 1.0
        else:
            off = Cylinder(surf.axis_point_mm, surf.axis_dir, surf.radius_mm + raised, surf.ref)
            cp[K.CP_USCALE] = surf.radius_mm / off.radius_mm  # angle x the skin's radius
        geo_d = surface_geometry(off)[1]
        one = np.ones((2, 2), np.float32)
        bump_u = bump_v = one
        if ex.bump is not None:
            bump_u, bump_v, (cp[K.CP_BUMP_U0], cp[K.CP_BUMP_V0]), cp[K.CP_BUMP_TEXEL] = ex.bump
        else:
            cp[K.CP_BUMP_TEXEL] = 1.0
        folds = one
        if ex.folds is not None:
            folds, (cp[K.CP_FOLD_U0], cp[K.CP_FOLD_V0]), cp[K.CP_FOLD_TEXEL] = ex.folds
        else:
            cp[K.CP_FOLD_TEXEL] = 1.0
        (cp[K.CP_HAIR_U0], cp[K.CP_HAIR_V0]), cp[K.CP_HAIR_CELL], ncu, ncv, start, items = \
            ex.hair_grid
        cp[K.CP_HAIR_NCU], cp[K.CP_HAIR_NCV] = ncu, ncv
        cp[K.CP_NHAIR] = len(ex.hairs)
        f32 = np.float32
        return (cp, geo_d, wave_table(ex.wave, self.options.patch_mm),
                np.ascontiguousarray(bump_u, f32), np.ascontiguousarray(bump_v, f32),
                np.ascontiguousarray(folds, f32),
                np.ascontiguousarray(self.hair_points(), np.float64),
                np.ascontiguousarray(ex.hairs.width_mm, np.float64),
                np.ascontiguousarray(ex.hairs.albedo, np.float64),
                np.ascontiguousarray(start, np.int64), np.ascontiguousarray(items, np.int64))

    def drape_args(self):
        """The arguments of ``_skin_kernels.drape_kernel`` after the camera centre, or None
        without a drape model."""
        if not self.extras_or_none.conditions.has_drape_model:
            return None
        cp, geo_d, wave = self.condition_args()[:3]
        stype = surface_geometry(self.surface)[0]
        return (stype, geo_d, float(cp[K.CP_USCALE]),
                float(_stretch(self.options, self.surface)), cp, wave, bool(cp[K.CP_RAISED] > 0))

    def shader(self, camera: Camera):
        """``shade(origin, dirs, rows)`` for ``camera`` (render.Shade): radiance (M,). With
        ``masks`` it also ORs each ray's flags into ``shade.mask`` (H, W) uint8, per pixel
        (the rays in ``render.camera_rays_band``'s order: [row, j, column, i]).

        One fused numba kernel per band (``_skin_kernels.shade_kernel``): ray-surface,
        ray-drape, ray-shaft and ray-hair intersection, surface coordinates, footprint,
        irradiance with shadows, the wet film's highlights and albedo (same formulas as
        ``surfaces.py``).
        """
        surf = self.surface
        k = _stretch(self.options, surf)
        ex = self.extras_or_none
        targs = self.texture.kernel_args(marker_uv_mm=self.marker_uv_frame(),
                                         no_drape=ex.conditions.has_drape_model)
        s = self.options.supersample
        alpha = 1.0 / (camera.focal_px * s)  # sub-pixel ray (rad)
        stype, geo = surface_geometry(surf)
        lights = self.light_rows
        d_ref = float(self.options.distance_mm)
        has_occ = self.occluder is not None
        occ = (np.zeros(7) if self.occluder is None
               else np.ascontiguousarray(self.occluder, np.float64))
        occ_albedo = self.options.occluder.albedo if has_occ else 0.0
        cargs = self.condition_args()
        masks = self.masks
        w = camera.width

        def shade(origin, dirs, rows):
            rad, flags = K.shade_kernel(np.ascontiguousarray(origin, np.float64),
                                        np.ascontiguousarray(dirs, np.float64), stype, geo,
                                        alpha, lights, d_ref, k, BACKGROUND_RADIANCE, targs, occ,
                                        has_occ, occ_albedo, *cargs, masks)
            if masks and len(rows):
                r0 = int(rows[0])
                n_rows = len(rows) // (s * w * s)
                shade.mask[r0:r0 + n_rows] = np.bitwise_or.reduce(
                    np.bitwise_or.reduce(flags.reshape(n_rows, s, w, s), axis=3), axis=1)
            return rad

        shade.mask = np.zeros((camera.height, w), np.uint8) if masks else None
        return shade


def wave_table(wave: np.ndarray, patch_mm, *, step_mm: float = 0.25) -> np.ndarray:
    """(4, N + 3) the drape edge's offsets (``skin_conditions.drape_wave``) tabulated per
    side along the side (u for the v sides, v for the u sides), from 50 mm before the patch
    to 50 mm after it: columns (x0, 1 / step, offsets...)."""
    u0, u1, v0, v1 = patch_mm
    out = []
    spans = [(v0, v1), (v0, v1), (u0, u1), (u0, u1)]
    n = int(np.ceil((max(u1 - u0, v1 - v0) + 100.0) / step_mm)) + 1
    for side, (a, _) in enumerate(spans):
        x = a - 50.0 + step_mm * np.arange(n)
        off = (wave[side, :, 0, None] * np.sin(2 * np.pi * wave[side, :, 1, None] * x
                                                + wave[side, :, 2, None])).sum(axis=0)
        out.append(np.concatenate([[a - 50.0, 1.0 / step_mm], off]))
    return np.ascontiguousarray(out, np.float64)


def surface_geometry(surf) -> tuple[int, np.ndarray]:
    """(type, parameters) of a surface for the kernels: 0 = plane (point, normal, u, v),
    1 = cylinder (axis point, axis direction, ref, axis x ref, radius)."""
    if isinstance(surf, Plane):
        return 0, np.concatenate([surf.point_mm, surf.normal, surf.u_axis, surf.v_axis])
    b = np.cross(surf.axis_dir, surf.ref)
    return 1, np.concatenate([surf.axis_point_mm, surf.axis_dir, surf.ref, b,
                              [surf.radius_mm]])


def _render_one(args):
    """(8-bit image, uint8 mask or None) of one camera."""
    scene, camera, rng = args
    shade = scene.shader(camera)
    return render(camera, shade, options=scene.options.sensor_options, rng=rng), shade.mask


# -- ground truth -------------------------------------------------------------------------

def _visible(rig: Rig, points, normals, radius_mm, margin_px, *, surface=None,
             occluder=None, lights=None, d_ref_mm: float = 0.0, drape=None,
             uv_material=None) -> list[str]:
    """Per point: the cameras that see it ('|'-joined): facing, inside with a margin, and
    (with an ``occluder``) neither hidden by it nor in its shadow at the centre and at 8
    points of its rim (``radius_mm`` along the ``surface``'s tangents), with the same
    margin (px) from the shaft's and its shadow's edges; (with a ``drape``, the arguments
    of ``_skin_kernels.drape_kernel`` after the camera centre) nowhere under the drape or
    behind its raised edge (``uv_material``: the points' material (u, v))."""
    names = [[] for _ in range(len(points))]
    radius_mm = np.broadcast_to(np.asarray(radius_mm, float), (len(points),))
    if (occluder is not None or drape is not None) and len(points):
        e_u, e_v = surface.tangents_at(points)
        th = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        rim = [points]
        for a in th:
            rim.append(points + radius_mm[:, None] * (np.cos(a) * e_u + np.sin(a) * e_v))
        samples = np.concatenate(rim)  # (9 N, 3), sample j of point i at j * N + i
        snormals = np.tile(normals, (9, 1))
        if drape is not None:
            k = drape[3]
            suv = np.concatenate([uv_material] + [
                uv_material + radius_mm[:, None] * np.array([np.cos(a) / k, np.sin(a)])
                for a in th])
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
        if drape is not None and len(points):
            stype, geo_d, u_scale, k, cp, wave, raised = drape
            blocked = K.drape_kernel(samples, np.ascontiguousarray(suv, np.float64),
                                     np.ascontiguousarray(c, np.float64), stype, geo_d,
                                     u_scale, k, cp, wave, raised)
            seen &= ~blocked.reshape(9, len(points)).any(axis=0)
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
               d_ref_mm=float(options.distance_mm), drape=scene.drape_args())
    f = texture.features
    fuv = scene.feature_uv_frame()
    fp = surf.point_at(fuv)
    diam = f.diameter_mm * np.sqrt(k)  # stretched around the cylinder
    vis = _visible(rig, fp, surf.normal_at(fp), 0.5 * diam, options.visible_margin_px,
                   uv_material=f.uv_mm, **occ)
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
                    uv_material=muv / np.array([k, 1.0]), **occ)
    mrows = [(frame, j, float(mp[j, 0]), float(mp[j, 1]), float(mp[j, 2]),
              float(m.diameter_mm[j]), mvis[j], float(muv[j, 0]), float(muv[j, 1]))
             for j in range(len(m))]
    drows = []
    marks = texture.marks
    if marks is not None and len(marks):
        duv = marks.uv_mm * np.array([k, 1.0])
        dp = surf.point_at(duv)
        dd = marks.diameter_mm * np.sqrt(k)
        dvis = _visible(rig, dp, surf.normal_at(dp), 0.5 * dd, options.visible_margin_px,
                        uv_material=marks.uv_mm, **occ)
        for i in range(len(marks)):
            x = tuple(float(c) for c in dp[i])
            drows.append((frame, KIND_NAMES[marks.kind[i]], i, *x, float(dd[i]),
                          float(marks.contrast[i]), dvis[i], float(duv[i, 0]),
                          float(duv[i, 1]), *x))
    hairs = scene.extras_or_none.hairs
    if len(hairs):
        hp = scene.hair_points()
        root = hp[:, 0]
        hvis = _visible(rig, root, surf.normal_at(root), 0.0, options.visible_margin_px,
                        uv_material=hairs.uvh[:, 0, :2], **occ)
        contrast = 1.0 - hairs.albedo / texture.skin_albedo
        for i in range(len(hairs)):
            duv = hairs.uvh[i, 0, :2] * np.array([k, 1.0])
            drows.append((frame, "hair", i, *(float(c) for c in root[i]),
                          float(hairs.length_mm[i]), float(contrast[i]), hvis[i],
                          float(duv[0]), float(duv[1]), *(float(c) for c in hp[i, -1])))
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


def make_lights(options: SkinPhantomOptions) -> list[np.ndarray]:
    """Per frame, the (L, 5) light rows: the detector light and the conditions' lamps,
    placed from the reference skin (frame 0, before any patient motion: the lamps are in
    the room)."""
    cond = options.conditions
    if cond.is_ideal:
        return [np.array([DETECTOR_LIGHT]) for _ in range(options.n_frames)]
    ref = _breathing_surface_at(options, 0)
    c = ref.point_at(np.zeros((1, 2)))
    n = ref.normal_at(c)[0]
    spine = ref.tangents_at(c)[1][0]
    return [lamp_rows(cond, k, options.n_frames, centre=c[0], normal=n, spine=spine,
                      d_ref_mm=float(options.distance_mm)) for k in range(options.n_frames)]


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
    ``gt/lights.csv``, ``gt/rig_true.yaml`` and ``gt/phantom.json`` (options, seed,
    summary), with an occluder ``gt/occluder.csv`` and ``gt/occlusion.csv``, where the
    skin carries marks that are not features (freckles, blood, hair) ``gt/distractors.csv``,
    and with conditions or an occluder ``gt/masks/``. Every file is written atomically.
    """
    options = SkinPhantomOptions() if options is None else options
    if not isinstance(options, SkinPhantomOptions):
        raise ValueError("options: expected SkinPhantomOptions")
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError("output directory exists and is not empty", path=out)
    rng = np.random.default_rng(seed)
    rig = make_rig(options, rng)
    cond = options.conditions
    texture = SkinTexture.generate(options.patch_mm, n_features=options.n_moles,
                                   n_markers=options.n_markers, rng=rng,
                                   marker_diameter_mm=options.marker_diameter_mm,
                                   texel_mm=options.texel_mm, model=options.texture,
                                   pad_mm=2.0 + cond.drape_wave_mm)
    noise_rngs = rng.spawn(options.n_frames * len(rig))
    # drawn after everything above, so that the options added since leave the
    # phantoms of the earlier options unchanged
    motion = make_patient_motion(options, rng)
    extras = None
    if not cond.is_ideal:
        extras, texture = make_extras(options, texture, rng)
    lights = make_lights(options)
    capsules = occluder_capsules(options, rig, motion, lambda k: lights[k])
    masks = extras is not None or capsules is not None
    scenes = [SkinScene(options, texture, fr, motion,
                        None if capsules is None else capsules[fr], lights[fr], extras, masks)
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
    write_csv(gt / "lights.csv", LIGHTS_HEADER,
              [(fr, j, *(float(x) for x in row)) for fr, rows in enumerate(lights)
               for j, row in enumerate(rows)])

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
            for cam, (img, mask) in zip(rig.cameras, images):
                write_image(cap / "frames" / f"{fr:06d}" / f"{cam.name}.png", img)
                if mask is not None:
                    write_image(gt / "masks" / f"{fr:06d}" / f"{cam.name}.png", mask)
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
    if extras is not None:
        summary["n_hairs"] = len(extras.hairs)
        summary["n_marks"] = {KIND_NAMES[k]: int(np.sum(texture.marks.kind == k))
                              for k in np.unique(texture.marks.kind)} \
            if texture.marks is not None else {}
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
