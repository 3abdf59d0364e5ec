"""The sweep: its options and its plan of renders and tracking variants (pure)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from opticnav.phantom.markers import CONDITIONS as PHANTOM_CONDITIONS

REFINEMENTS = ("subpix", "edge")


COLOUR_SPACES = ("rgb", "hsv", "hls")


NO_MASK = "none"


RIGS = ("true", "calibrated")


TRAJECTORIES = ("square", "circle")


# the markers phantom's presets (phantom.markers_conditions): ideal, realistic
CONDITIONS = PHANTOM_CONDITIONS


NA = "n/a"


THESIS = {
    "xy_platform_accuracy_mm": 5.5,      # XY platform, RGB colour space, white marker
    "robot_rmse_aligned_mm": 2.27,       # robot arm circle, RMSE after SVD, RGB, white marker
    "paper_hsl_mean_error_mm": 5.38,     # related paper: HSL positional mean error
    "paper_best_detection_space": "rgb",  # related paper: RGB gave the highest detection %
    "infrared_accuracy_mm": 0.25,        # infrared trackers, about
}


SQUARE_PATH_SIDES = 6 + 2 * math.sqrt(2)  # A B C D A C D B A: six sides and two diagonals


def fmt_mm(v: float) -> str:
    return f"{v:g}"


@dataclass(frozen=True)
class ExperimentOptions:
    """Settings of the sweep (validated on construction; ValueError naming the field)."""

    seed: int = 0
    conditions: tuple[str, ...] = CONDITIONS  # image conditions: every cell under each
    marker_sizes_mm: tuple[float, ...] = (15.0, 20.0, 30.0, 40.0)
    distances_mm: tuple[float, ...] = (500.0, 600.0, 700.0)
    trajectories: tuple[str, ...] = TRAJECTORIES
    colour_spaces: tuple[str, ...] = COLOUR_SPACES
    refinements: tuple[str, ...] = REFINEMENTS
    reference_marker_mm: float = 30.0   # the cell of Tables 5.2, 5.3, 5.5
    reference_distance_mm: float = 600.0  # the distance of the colour renders
    square_mm: float = 100.0
    circle_radius_mm: float = 60.0
    square_samples_per_side: int = 4   # square frames every side / this mm (corners are frames)
    circle_frames: int = 24
    motion_blur_mm: float = 0.2        # marker travel during one exposure
    calibrate: bool = True
    calib_views: int = 20  # as the phantom; 16 views left the principal point 1.8 px off (seed 0)
    render_scale: float = 1.0          # < 1: a scaled-down rig (tests only; 1 = 1080p)
    background_supersample: int = 1   # the static backdrop (the object: object_supersample)
    object_supersample: int = 4
    threshold_margin: int = 25         # inRange widening, counts (non-hue channels)
    hue_margin: int = 8                # inRange widening of hue, counts (OpenCV H in [0, 180))
    threshold_frames: int = 4          # frames (spread over the recording) the bounds come from
    jobs: int = 2

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"ExperimentOptions.{name}: {why}, got {getattr(self, name)!r}")

        def numbers(name, lo, hi):
            v = getattr(self, name)
            try:
                t = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                bad(name, "must be a sequence of numbers")
            if not t:
                bad(name, "must not be empty")
            if not all(np.isfinite(x) and lo <= x <= hi for x in t):
                bad(name, f"every value must be in [{lo:g}, {hi:g}]")
            if len(set(t)) != len(t):
                bad(name, "has duplicates")
            object.__setattr__(self, name, tuple(sorted(t)))

        def names(name, valid, *, allow_empty=False):
            v = getattr(self, name)
            if isinstance(v, str):
                bad(name, "must be a sequence of names")
            t = tuple(v)
            if not t and not allow_empty:
                bad(name, "must not be empty")
            unknown = [x for x in t if x not in valid]
            if unknown:
                bad(name, f"unknown {unknown}; valid: {', '.join(valid)}")
            if len(set(t)) != len(t):
                bad(name, "has duplicates")
            object.__setattr__(self, name, tuple(x for x in valid if x in t))

        def number(name, lo, hi):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) \
                    or not lo <= v <= hi:
                bad(name, f"must be a number in [{lo:g}, {hi:g}]")
            object.__setattr__(self, name, float(v))

        def integer(name, lo, hi):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                bad(name, f"must be an integer in [{lo}, {hi}]")
            object.__setattr__(self, name, int(v))

        integer("seed", 0, 2**63 - 1)
        numbers("marker_sizes_mm", 15, 40)      # the phantom's marker range
        numbers("distances_mm", 500, 700)       # the thesis' working range
        names("conditions", CONDITIONS)
        names("trajectories", TRAJECTORIES)
        names("colour_spaces", COLOUR_SPACES, allow_empty=True)
        names("refinements", REFINEMENTS)
        number("reference_marker_mm", 15, 40)
        number("reference_distance_mm", 500, 700)
        number("square_mm", 20, 200)
        number("circle_radius_mm", 10, 150)
        integer("square_samples_per_side", 1, 100)
        integer("circle_frames", 4, 10_000)
        number("motion_blur_mm", 0, 50)
        integer("calib_views", 3, 200)
        number("render_scale", 0.1, 1.0)
        integer("background_supersample", 1, 8)
        integer("object_supersample", 1, 16)
        integer("threshold_margin", 0, 255)
        integer("hue_margin", 0, 90)
        integer("threshold_frames", 1, 10_000)
        integer("jobs", 1, 64)
        if not isinstance(self.calibrate, bool):
            bad("calibrate", "must be a bool")
        if self.reference_marker_mm not in self.marker_sizes_mm:
            # the reference cell falls back to the sizes of the sweep
            object.__setattr__(self, "reference_marker_mm",
                               min(self.marker_sizes_mm,
                                   key=lambda s: (abs(s - 30.0), s)))
        if self.reference_distance_mm not in self.distances_mm:
            object.__setattr__(self, "reference_distance_mm",
                               min(self.distances_mm, key=lambda d: (abs(d - 600.0), d)))

    @staticmethod
    def quick(**changes) -> ExperimentOptions:
        """The smoke-test sweep: one size and distance, few frames (ideal alone: < 2 min on
        2 cores; every condition of ``conditions``, both by default, adds its renders)."""
        base = {"marker_sizes_mm": (30.0,), "distances_mm": (600.0,),
                "square_samples_per_side": 1, "circle_frames": 6, "calib_views": 10}
        base.update(changes)
        return ExperimentOptions(**base)

    @property
    def rigs(self) -> tuple[str, ...]:
        return RIGS if self.calibrate else RIGS[:1]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class RenderSpec:
    """One phantom render: what ``make_markers_phantom`` is given (its ``conditions``
    preset, then these fields over it)."""

    key: str  # "<conditions>/<name>": also the render's folder under OUT/renders/
    conditions: str
    colour: bool
    trajectory: str
    marker_mm: float
    distance_mm: float
    n_frames: int
    fps: float
    speed_mm_s: float
    exposure_ms: float

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TrackSpec:
    """One tracking variant of a render."""

    render: str
    rig: str
    refine: str
    colour_space: str  # NO_MASK or a colour space

    @property
    def key(self) -> str:
        return f"{self.rig}-{self.refine}-{self.colour_space}"


def _render_spec(options: ExperimentOptions, *, conditions: str, colour: bool,
                 trajectory: str, marker_mm: float, distance_mm: float) -> RenderSpec:
    fps = 1.0
    if trajectory == "square":
        step = options.square_mm / options.square_samples_per_side
        length = options.square_mm * SQUARE_PATH_SIDES
        n = int(math.ceil(length / step - 1e-9))
    else:
        n = options.circle_frames
        step = 2 * math.pi * options.circle_radius_mm / n
    speed = step * fps
    exposure_ms = 1000.0 * options.motion_blur_mm / speed
    key = (f"{conditions}/{'colour' if colour else 'grey'}-{trajectory}-m{fmt_mm(marker_mm)}"
           f"-d{fmt_mm(distance_mm)}")
    return RenderSpec(key, conditions, colour, trajectory, float(marker_mm), float(distance_mm),
                      n, fps, speed, exposure_ms)


def plan_renders(options: ExperimentOptions) -> list[RenderSpec]:
    """The renders of the sweep (see the module docstring), in a stable order: the same
    cells under every condition."""
    out = []
    for cond in options.conditions:
        def spec(cond=cond, **kw):
            return _render_spec(options, conditions=cond, **kw)

        if "square" in options.trajectories:
            for s in options.marker_sizes_mm:
                for d in options.distances_mm:
                    out.append(spec(colour=False, trajectory="square", marker_mm=s,
                                    distance_mm=d))
        if options.colour_spaces:
            for traj in options.trajectories:
                for s in options.marker_sizes_mm:
                    out.append(spec(colour=True, trajectory=traj, marker_mm=s,
                                    distance_mm=options.reference_distance_mm))
        if "square" not in options.trajectories:
            # the circle alone: a grey circle at the reference cell for the grey comparisons
            out.append(spec(colour=False, trajectory="circle",
                            marker_mm=options.reference_marker_mm,
                            distance_mm=options.reference_distance_mm))
    return out


def plan_tracks(render: RenderSpec, options: ExperimentOptions) -> list[TrackSpec]:
    spaces = (NO_MASK, *options.colour_spaces) if render.colour else (NO_MASK,)
    return [TrackSpec(render.key, rig, ref, sp) for rig in options.rigs
            for ref in options.refinements for sp in spaces]


def phantom_fields(spec: RenderSpec, options: ExperimentOptions, *, calib_views: int = 0,
                   ) -> dict:
    """Keyword fields of ``MarkersPhantomOptions`` for a render (JSON-able), set over the
    render's ``conditions`` preset. The exposure is the sweep's (``motion_blur_mm`` of
    travel) under every condition, so that conditions differ in the image only; with
    auto-exposure it is the longest exposure, and the brightness does not depend on it."""
    return {"marker_mm": spec.marker_mm, "distance_mm": spec.distance_mm,
            "trajectory": spec.trajectory, "n_frames": spec.n_frames, "fps": spec.fps,
            "speed_mm_s": spec.speed_mm_s, "exposure_ms": spec.exposure_ms,
            "square_mm": options.square_mm, "circle_radius_mm": options.circle_radius_mm,
            "colour": spec.colour, "calib_views": calib_views,
            "render_scale": options.render_scale,
            "object_supersample": options.object_supersample,
            "background_supersample": options.background_supersample}


def calibration_spec(options: ExperimentOptions, conditions: str) -> RenderSpec:
    """The chessboard recording under ``conditions`` (the board as printed there): one
    marker frame (unused) and ``calib_views`` views."""
    s = _render_spec(options, conditions=conditions, colour=False, trajectory="square",
                     marker_mm=options.reference_marker_mm,
                     distance_mm=options.reference_distance_mm)
    return dataclasses.replace(s, key=calib_key(conditions), n_frames=1)


def calib_key(conditions: str) -> str:
    """The calibration recording's render key (its folder under OUT/renders/)."""
    return f"{conditions}/calib"

