"""The stereo-webcam ArUco thesis' evaluation, re-run on opticnav's markers phantom.

The thesis (two 1080p webcams 123 mm apart, 500-700 mm from the target, OpenCV
ArUco, colour masks by ``cv2.inRange`` in RGB / HSV / HLS, an XY positioning
platform moving the marker on a square with its diagonals, a robot arm moving it on
an inclined circle, 15-40 mm markers) is repeated here, cell by cell, on rendered
phantoms with exact ground truth, and its Tables 5.1-5.5 are rebuilt with
opticnav's values beside the thesis' published ones (``THESIS``; every other thesis
cell is ``n/a``: no number is made up).

**Renders.** One rig (the phantom's, drawn from ``seed``) films every cell, as one
physical rig would; it is calibrated once by opticnav (``opticnav calibrate``) from a
chessboard recording rendered by the same phantom seed. The renders are

* ``grey-square-m<S>-d<D>``: a grey card on the XY platform, every marker size S x
  every distance D (Table 5.4, error plots);
* ``colour-<trajectory>-m<S>-d<ref>``: a coloured card (and coloured clutter of the
  card's brightness) for every trajectory and marker size at the reference
  distance (Tables 5.1-5.3, 5.5).

**Sampling.** Frames sample one whole loop of the path. The square (A B C D A C D B
A, 100 mm side) is sampled every ``side / square_samples_per_side`` mm, so the four
corners A, B, C, D are frames (the thesis' homography uses them); the circle in
``circle_frames`` equal steps. The frame rate is 1 fps and the speed is the step per
frame; the exposure is set so the marker moves ``motion_blur_mm`` during it (0.2 mm
= the platform's 20 mm/s over a 10 ms exposure; at 25 mm steps: 25 mm/s, 8 ms).

**Tracking variants** of every render: corner refinement (OpenCV ``subpix`` as the
thesis, opticnav's ``edge`` fit) x rig (``true``: the phantom's; ``calibrated``:
opticnav's calibration) x colour mask (``none`` = the grey image; on a colour
render also each colour space). The pose method is opticnav's default
(``refine``). The inRange bounds of each colour space are chosen from the card's
pixels (the ring between the white paper and the card's edge, located by the true
marker corners) in ``threshold_frames`` frames spread evenly over the recording,
widened by ``threshold_margin`` (``hue_margin`` for hue) counts: the step the thesis
did by hand, done the same way for every space. (From frame 0 alone, RGB and HSV
lost the card where the inclined circle turns it away from the light: 30 % darker,
79-93 % detection.)

**Measures** (``opticnav.evaluation.poses``): detection percentage, position error
with no alignment, RMSE after the SVD (Kabsch) alignment, and on the square the
thesis' homography error. NB the homography maps the four corner frames exactly, so
those frames have zero error by construction (as in the thesis' method).

Outputs (atomic): ``OUT/tables.md``, ``tables.json``, ``tables.csv`` (one row per
table cell), ``OUT/plots/*.png``, ``OUT/records.json`` (every variant's
evaluation), per render ``OUT/renders/<key>/`` (capture, gt, ``done.json``) and per
variant ``OUT/tracks/<key>/<rig>-<refine>-<space>/{poses.csv,evaluation.json}``,
``OUT/calibration/{rig.yaml,calibration_report.json}``. Renders and the calibration
are reused when ``done.json`` says they were made with the same settings.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError
from opticnav.io.atomic import atomic_path, write_csv, write_json, write_text

REFINEMENTS = ("subpix", "edge")
COLOUR_SPACES = ("rgb", "hsv", "hls")
NO_MASK = "none"
RIGS = ("true", "calibrated")
TRAJECTORIES = ("square", "circle")
NA = "n/a"

# The thesis' published figures we know; every other thesis cell is n/a.
THESIS = {
    "xy_platform_accuracy_mm": 5.5,      # XY platform, RGB colour space, white marker
    "robot_rmse_aligned_mm": 2.27,       # robot arm circle, RMSE after SVD, RGB, white marker
    "paper_hsl_mean_error_mm": 5.38,     # related paper: HSL positional mean error
    "paper_best_detection_space": "rgb",  # related paper: RGB gave the highest detection %
    "infrared_accuracy_mm": 0.25,        # infrared trackers, about
}

SQUARE_PATH_SIDES = 6 + 2 * math.sqrt(2)  # A B C D A C D B A: six sides and two diagonals


def _fmt_mm(v: float) -> str:
    return f"{v:g}"


# -- options ------------------------------------------------------------------------

@dataclass(frozen=True)
class ExperimentOptions:
    """Settings of the sweep (validated on construction; ValueError naming the field)."""

    seed: int = 0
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
        """The smoke-test sweep: one size and distance, few frames (< 2 min on 2 cores)."""
        base = {"marker_sizes_mm": (30.0,), "distances_mm": (600.0,),
                "square_samples_per_side": 1, "circle_frames": 6, "calib_views": 10}
        base.update(changes)
        return ExperimentOptions(**base)

    @property
    def rigs(self) -> tuple[str, ...]:
        return RIGS if self.calibrate else RIGS[:1]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


# -- the plan (pure) ------------------------------------------------------------------

@dataclass(frozen=True)
class RenderSpec:
    """One phantom render: what ``make_markers_phantom`` is given."""

    key: str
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


def _render_spec(options: ExperimentOptions, *, colour: bool, trajectory: str,
                 marker_mm: float, distance_mm: float) -> RenderSpec:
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
    key = (f"{'colour' if colour else 'grey'}-{trajectory}-m{_fmt_mm(marker_mm)}"
           f"-d{_fmt_mm(distance_mm)}")
    return RenderSpec(key, colour, trajectory, float(marker_mm), float(distance_mm), n, fps,
                      speed, exposure_ms)


def plan_renders(options: ExperimentOptions) -> list[RenderSpec]:
    """The renders of the sweep (see the module docstring), in a stable order."""
    out = []
    if "square" in options.trajectories:
        for s in options.marker_sizes_mm:
            for d in options.distances_mm:
                out.append(_render_spec(options, colour=False, trajectory="square",
                                        marker_mm=s, distance_mm=d))
    if options.colour_spaces:
        for traj in options.trajectories:
            for s in options.marker_sizes_mm:
                out.append(_render_spec(options, colour=True, trajectory=traj, marker_mm=s,
                                        distance_mm=options.reference_distance_mm))
    if "square" not in options.trajectories:
        # the circle alone: a grey circle at the reference cell for the grey comparisons
        out.append(_render_spec(options, colour=False, trajectory="circle",
                                marker_mm=options.reference_marker_mm,
                                distance_mm=options.reference_distance_mm))
    return out


def plan_tracks(render: RenderSpec, options: ExperimentOptions) -> list[TrackSpec]:
    spaces = (NO_MASK, *options.colour_spaces) if render.colour else (NO_MASK,)
    return [TrackSpec(render.key, rig, ref, sp) for rig in options.rigs
            for ref in options.refinements for sp in spaces]


def phantom_fields(spec: RenderSpec, options: ExperimentOptions, *, calib_views: int = 0,
                   ) -> dict:
    """Keyword fields of ``MarkersPhantomOptions`` for a render (JSON-able)."""
    return {"marker_mm": spec.marker_mm, "distance_mm": spec.distance_mm,
            "trajectory": spec.trajectory, "n_frames": spec.n_frames, "fps": spec.fps,
            "speed_mm_s": spec.speed_mm_s, "exposure_ms": spec.exposure_ms,
            "square_mm": options.square_mm, "circle_radius_mm": options.circle_radius_mm,
            "colour": spec.colour, "calib_views": calib_views,
            "render_scale": options.render_scale,
            "object_supersample": options.object_supersample,
            "background_supersample": options.background_supersample}


def calibration_spec(options: ExperimentOptions) -> RenderSpec:
    """The chessboard recording: one marker frame (unused) and ``calib_views`` views."""
    s = _render_spec(options, colour=False, trajectory="square",
                     marker_mm=options.reference_marker_mm,
                     distance_mm=options.reference_distance_mm)
    return dataclasses.replace(s, key="calib", n_frames=1)


# -- colour thresholds (pure) ------------------------------------------------------------

_CVT = {"rgb": cv2.COLOR_BGR2RGB, "hsv": cv2.COLOR_BGR2HSV, "hls": cv2.COLOR_BGR2HLS}


def card_ring_pixels(image_bgr: np.ndarray, corners_px: np.ndarray, *, marker_mm: float,
                     paper_half_mm: float, card_half_mm: float, inset_mm: float = 1.0,
                     step_mm: float = 0.5) -> np.ndarray:
    """BGR samples (M, 3) of the card between the white paper and the card's edge.

    corners_px: the marker's corners TL, TR, BR, BL (4, 2) in the image; the card's
    plane is mapped by the homography of the marker's square (lens distortion over a
    card is well under a pixel).
    """
    h = marker_mm / 2
    src = np.array([[-h, h], [h, h], [h, -h], [-h, -h]], np.float32)
    H = cv2.getPerspectiveTransform(src, np.asarray(corners_px, np.float32))
    g = np.arange(-card_half_mm + inset_mm, card_half_mm - inset_mm + 1e-9, step_mm)
    X, Y = np.meshgrid(g, g)
    ring = np.maximum(np.abs(X), np.abs(Y)) >= paper_half_mm + inset_mm
    pts = np.stack([X[ring], Y[ring]], axis=1).astype(np.float64)
    if not len(pts):
        return np.zeros((0, 3), np.uint8)
    px = cv2.perspectiveTransform(pts[None], H.astype(np.float64))[0]
    u = np.rint(px[:, 0]).astype(int)
    v = np.rint(px[:, 1]).astype(int)
    ok = (u >= 0) & (v >= 0) & (u < image_bgr.shape[1]) & (v < image_bgr.shape[0])
    return np.asarray(image_bgr)[v[ok], u[ok]]


def colour_bounds(samples_bgr: np.ndarray, space: str, *, margin: int, hue_margin: int,
                  ) -> dict:
    """inRange bounds of ``space`` from BGR samples: 1st-99th percentile, widened.

    Hue (HSV/HLS channel 0, OpenCV's [0, 180)) is circular: a card hue across the
    0/180 seam cannot be one inRange interval, so hue is then left unconstrained
    (``hue_wraps``).
    """
    if space not in _CVT:
        raise ValueError(f"space: one of {tuple(_CVT)}, got {space!r}")
    s = np.asarray(samples_bgr, np.uint8).reshape(1, -1, 3)
    if s.shape[1] == 0:
        raise ValueError("samples_bgr: no card pixels")
    conv = cv2.cvtColor(s, _CVT[space]).reshape(-1, 3).astype(np.float64)
    lower, upper = [], []
    wraps = False
    for c in range(3):
        x = conv[:, c]
        is_hue = space != "rgb" and c == 0
        top = 179 if is_hue else 255
        m = hue_margin if is_hue else margin
        lo, hi = np.percentile(x, [1, 99])
        if is_hue:
            shifted = np.mod(x + 90, 180)
            slo, shi = np.percentile(shifted, [1, 99])
            if shi - slo < hi - lo:  # the samples sit across the seam
                wraps = True
                lo, hi = 0.0, 179.0
            elif lo - m < 0 or hi + m > 179:  # the widened interval crosses the seam
                wraps = True
                lo, hi = 0.0, 179.0
        lower.append(int(max(0, math.floor(lo - m))))
        upper.append(int(min(top, math.ceil(hi + m))))
    return {"lower": lower, "upper": upper, "hue_wraps": wraps, "n_pixels": int(s.shape[1])}


# -- workers -----------------------------------------------------------------------------

def _done_file(d: Path) -> Path:
    return d / "done.json"


def _read_done(d: Path) -> dict | None:
    p = _done_file(d)
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def render_identity(spec: RenderSpec, options: ExperimentOptions, calib_views: int) -> dict:
    from opticnav.phantom.render import RENDERER_VERSION

    return {"seed": options.seed, "renderer": RENDERER_VERSION,
            "fields": phantom_fields(spec, options, calib_views=calib_views),
            "threshold_margin": options.threshold_margin, "hue_margin": options.hue_margin,
            "threshold_frames": options.threshold_frames,
            "colour_spaces": list(COLOUR_SPACES) if spec.colour else []}


def _render_task(spec: RenderSpec, options: ExperimentOptions, out_dir: str,
                 calib_views: int) -> dict:
    """Render one phantom into out_dir (reused if done.json matches); returns done.json."""
    from opticnav.phantom.markers import make_markers_phantom
    from opticnav.phantom.render import SensorOptions

    d = Path(out_dir)
    ident = render_identity(spec, options, calib_views)
    done = _read_done(d)
    if done is not None and done.get("identity") == ident:
        return {**done, "reused": True}
    if d.exists():
        shutil.rmtree(d)
    t0 = time.perf_counter()
    fields = phantom_fields(spec, options, calib_views=calib_views)
    ss = fields.pop("background_supersample")
    p = make_markers_phantom(d, seed=options.seed, workers=1,
                             sensor=SensorOptions(supersample=ss), **fields)
    thresholds = {}
    if spec.colour:
        samples = []
        n = len(p.world_from_marker)
        frames = sorted({int(i * n / options.threshold_frames)
                         for i in range(min(options.threshold_frames, n))})
        for f in frames:
            for cam in p.rig.cameras:
                img = cv2.imread(str(d / "capture" / "frames" / f"{f:06d}" / f"{cam.name}.png"),
                                 cv2.IMREAD_COLOR)
                corners = cam.project(p.world_from_marker[f].apply(p.card.corners_mm()))
                samples.append(card_ring_pixels(img, corners, marker_mm=spec.marker_mm,
                                                paper_half_mm=p.card.paper_half_mm,
                                                card_half_mm=p.card.half_extent_mm[0]))
        samples = np.concatenate(samples)
        thresholds = {sp: colour_bounds(samples, sp, margin=options.threshold_margin,
                                        hue_margin=options.hue_margin)
                      for sp in COLOUR_SPACES}
    done = {"identity": ident, "spec": spec.to_json(), "thresholds": thresholds,
            "card_bgr": list(p.card.card_bgr), "render_s": time.perf_counter() - t0,
            "phantom_seconds": p.seconds}
    write_json(_done_file(d), done)
    return {**done, "reused": False}


def _calibrate_task(calib_render_dir: str, out_dir: str, identity: dict) -> dict:
    """``opticnav calibrate`` the calib recording into out_dir/rig.yaml (reused if done)."""
    import contextlib
    import io

    from opticnav.cli.main import main

    d = Path(out_dir)
    done = _read_done(d)
    if done is not None and done.get("identity") == identity and (d / "rig.yaml").is_file():
        return {**done, "reused": True}
    t0 = time.perf_counter()
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["calibrate", str(Path(calib_render_dir) / "calib"), "--out",
                   str(d / "rig.yaml"), "--quiet"])
    result = {"identity": identity, "rc": int(rc), "stderr": err.getvalue().strip(),
              "calibrate_s": time.perf_counter() - t0}
    report = d / "calibration_report.json"
    if rc == 0 and report.is_file():
        result["report"] = _calibration_digest(json.loads(report.read_text(encoding="utf-8")))
    write_json(_done_file(d), result)
    return {**result, "reused": False}


def _calibration_digest(report: dict) -> dict:
    """The few numbers of the calibration report worth a table line (as available)."""
    out = {}
    for k in ("rms_px", "stereo_rms_px", "n_views_used"):
        if k in report:
            out[k] = report[k]
    for k in ("cameras", "pairs"):
        if k in report:
            out[k] = report[k]
    return out


def _track_task(track: TrackSpec, render_dir: str, rig_path: str, marker_mm: float,
                trajectory: str, bounds: dict | None, out_dir: str) -> dict:
    """Track one variant, write its poses.csv and evaluation.json; returns the record."""
    from opticnav.capture.reader import open_capture
    from opticnav.geometry.rig import load_rig
    from opticnav.markers.aruco import DetectorOptions
    from opticnav.markers.poses_io import rows_from_results, write_poses
    from opticnav.markers.tracking import ColourMask, Tracker, TrackingOptions

    t0 = time.perf_counter()
    rig = load_rig(rig_path)
    mask = None
    if track.colour_space != NO_MASK:
        mask = ColourMask(track.colour_space, tuple(bounds["lower"]), tuple(bounds["upper"]))
    opts = TrackingOptions(marker_length_mm=marker_mm,
                           detector=DetectorOptions(refine=track.refine), colour_mask=mask)
    cap = open_capture(Path(render_dir) / "capture", rig=rig)
    tracker = Tracker(rig, opts)
    results = [tracker.track(fr.index, fr.images) for fr in cap.frames(colour=mask is not None)]
    out = Path(out_dir)
    write_poses(out / "poses.csv", rows_from_results(results))
    ev = evaluate_variant(out / "poses.csv", Path(render_dir) / "gt" / "poses.csv",
                          xy_platform=trajectory == "square")
    write_json(out / "evaluation.json", _json_value(ev))
    return {"track_s": time.perf_counter() - t0, "evaluation": ev}


def evaluate_variant(poses_csv: str | Path, truth_csv: str | Path, *, xy_platform: bool,
                     ) -> dict:
    """``evaluate`` of the phantom's one marker, as a JSON-able dict.

    A square whose corners cannot be found gives a NaN homography error (noted in
    ``extra``) rather than an exception.
    """
    from opticnav.evaluation.poses import evaluate, read_poses

    tracked, truth = read_poses(poses_csv), read_poses(truth_csv)
    try:
        res = evaluate(tracked, truth, xy_platform=xy_platform)
    except ValueError as e:
        res = evaluate(tracked, truth, xy_platform=False)
        res = [dataclasses.replace(r, extra={"homography_failed": str(e)}) for r in res]
    if len(res) != 1:
        raise ValueError(f"{truth_csv}: expected one marker in the truth, got {len(res)}")
    return res[0].as_dict()


# -- scheduler -------------------------------------------------------------------------

class _Inline:
    """An executor that runs each task at submit (jobs = 1; no process start-up)."""

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller as a future would
            f.set_exception(e)
        return f

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


@dataclass(frozen=True)
class ExperimentResult:
    out_dir: Path
    options: ExperimentOptions
    records: list
    tables: dict
    calibration: dict
    seconds: dict


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a directory", path=out)
    if out.is_dir() and any(out.iterdir()) and not (out / "experiment.json").is_file():
        raise InputError("is not empty and holds no experiment.json (not an experiment "
                         "folder); give a new or empty OUT", path=out)


def run_experiment(out_dir: str | Path, options: ExperimentOptions, *,
                   on_event: Callable[[str, int, int], None] | None = None,
                   ) -> ExperimentResult:
    """Run the sweep into ``out_dir``; ``on_event(message, done, total)`` reports progress."""
    out = Path(out_dir)
    _check_out(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "experiment.json", {"kind": "markers", "options": options.to_json(),
                                         "thesis": THESIS})
    t_start = time.perf_counter()
    renders = plan_renders(options)
    by_key = {r.key: r for r in renders}
    tracks = {r.key: plan_tracks(r, options) for r in renders}
    calib = calibration_spec(options) if options.calibrate else None
    total = len(renders) + sum(len(t) for t in tracks.values()) + (2 if calib else 0)
    n_done = 0

    def event(msg):
        if on_event is not None:
            on_event(msg, n_done, total)

    executor = (_Inline() if options.jobs == 1 else
                ProcessPoolExecutor(max_workers=options.jobs))
    pending: dict[Future, tuple] = {}
    render_done: dict[str, dict] = {}
    calib_state: dict = {}
    records: list[dict] = []
    waiting_tracks: list[TrackSpec] = []
    timings = {"render_s": 0.0, "track_s": 0.0, "calibrate_s": 0.0}
    true_rig = None

    def submit_render(spec, calib_views):
        d = out / "renders" / spec.key
        f = executor.submit(_render_task, spec, options, str(d), calib_views)
        pending[f] = ("render", spec)

    def submit_track(t: TrackSpec):
        spec = by_key[t.render]
        rig_path = (true_rig if t.rig == "true" else
                    str(out / "calibration" / "rig.yaml"))
        bounds = render_done[t.render]["thresholds"].get(t.colour_space)
        f = executor.submit(_track_task, t, str(out / "renders" / t.render), rig_path,
                            spec.marker_mm, spec.trajectory, bounds,
                            str(out / "tracks" / t.render / t.key))
        pending[f] = ("track", t)

    def release_tracks():
        for t in list(waiting_tracks):
            if t.render not in render_done:
                continue
            if t.rig == "calibrated" and "rc" not in calib_state:
                continue
            waiting_tracks.remove(t)
            if t.rig == "calibrated" and calib_state["rc"] != 0:
                records.append(_record(t, by_key[t.render], None,
                                       note="calibration failed"))
                continue
            submit_track(t)

    try:
        if calib is not None:
            submit_render(calib, options.calib_views)
        for spec in renders:
            submit_render(spec, 0)
        while pending:
            done_set, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for f in done_set:
                kind, what = pending.pop(f)
                result = f.result()  # a worker's exception ends the run (with its traceback)
                n_done += 1
                if kind == "render":
                    timings["render_s"] += 0.0 if result["reused"] else result["render_s"]
                    rig_file = out / "renders" / what.key / "gt" / "rig_true.yaml"
                    if true_rig is None:
                        true_rig = str(rig_file)
                    _check_same_rig(rig_file, Path(true_rig))
                    if what.key == "calib":
                        ident = {"render": result["identity"], "corner_refine": "xfit"}
                        cf = executor.submit(_calibrate_task, str(out / "renders" / "calib"),
                                             str(out / "calibration"), ident)
                        pending[cf] = ("calibrate", None)
                        event("rendered the calibration recording"
                              + (" (reused)" if result["reused"] else ""))
                        continue
                    render_done[what.key] = result
                    waiting_tracks.extend(tracks[what.key])
                    event(f"rendered {what.key}" + (" (reused)" if result["reused"] else ""))
                elif kind == "calibrate":
                    calib_state.update(result)
                    timings["calibrate_s"] += result.get("calibrate_s", 0.0)
                    event("calibrated the rig" if result["rc"] == 0 else
                          f"calibration failed: {result['stderr']}")
                else:
                    timings["track_s"] += result["track_s"]
                    records.append(_record(what, by_key[what.render], result["evaluation"]))
                    event(f"tracked {what.render} {what.key}")
                release_tracks()
    except BaseException:
        executor.shutdown(wait=False, cancel_futures=True)
        raise
    executor.shutdown()

    records.sort(key=lambda r: (r["render"], r["rig"], r["refine"], r["colour_space"]))
    tables = build_tables(records, options)
    calibration = _calibration_summary(calib_state, out)
    seconds = {**timings, "wall_s": time.perf_counter() - t_start}
    write_outputs(out, options, records, tables, calibration, seconds,
                  {k: v.get("thresholds", {}) for k, v in render_done.items()})
    write_plots(out, options, records)
    return ExperimentResult(out, options, records, tables, calibration, seconds)


def _check_same_rig(a: Path, b: Path) -> None:
    """Every render of one seed must have the same rig (the calibration relies on it)."""
    if a == b:
        return
    from opticnav.geometry.rig import load_rig

    ra, rb = load_rig(a), load_rig(b)
    for ca, cb in zip(ra.cameras, rb.cameras, strict=True):
        if not (ca.name == cb.name and np.allclose(ca.K, cb.K) and np.allclose(ca.dist, cb.dist)
                and np.allclose(ca.cam_from_world.R, cb.cam_from_world.R)
                and np.allclose(ca.cam_from_world.t, cb.cam_from_world.t)):
            raise RuntimeError(f"{a} and {b}: renders of one seed have different rigs")


def _calibration_summary(state: dict, out: Path) -> dict:
    if not state:
        return {"calibrated": False}
    s = {"calibrated": state.get("rc") == 0, "stderr": state.get("stderr", "")}
    if state.get("rc") == 0:
        from opticnav.geometry.rig import load_rig

        true = load_rig(out / "renders" / "calib" / "gt" / "rig_true.yaml")
        est = load_rig(out / "calibration" / "rig.yaml")
        s["baseline_true_mm"] = true.baseline_mm(*true.names[:2])
        s["baseline_calibrated_mm"] = est.baseline_mm(*est.names[:2])
        s["focal_error_px"] = {c.name: float(est[c.name].K[0, 0] - c.K[0, 0])
                               for c in true.cameras}
        s["report"] = state.get("report", {})
    return s


def _record(t: TrackSpec, spec: RenderSpec, ev: dict | None, *, note: str = "") -> dict:
    r = {"render": spec.key, "phantom": "colour" if spec.colour else "grey",
         "trajectory": spec.trajectory, "marker_mm": spec.marker_mm,
         "distance_mm": spec.distance_mm, "rig": t.rig, "refine": t.refine,
         "colour_space": t.colour_space,
         "poses_csv": f"tracks/{spec.key}/{t.key}/poses.csv", "note": note}
    if ev is None:
        from opticnav.evaluation.stats import describe

        empty = describe([])
        ev = {"n_truth": spec.n_frames, "n_tracked": 0, "detection_rate": float("nan"),
              "error_mm": empty, "aligned_error_mm": empty, "homography_error_mm": None}
        r["poses_csv"] = None
    for k in ("n_truth", "n_tracked", "detection_rate", "error_mm", "aligned_error_mm",
              "homography_error_mm", "rotation_error_deg", "aligned_rotation_error_deg",
              "correlation_before", "correlation_after", "axis_scale", "extra"):
        if k in ev:
            r[k] = ev[k]
    return r


# -- tables (pure) -----------------------------------------------------------------------

def _find(records: Sequence[dict], **kw) -> dict | None:
    hits = [r for r in records if all(r.get(k) == v for k, v in kw.items())]
    if len(hits) > 1:
        raise ValueError(f"{kw}: {len(hits)} records, expected at most one")
    return hits[0] if hits else None


def _stat(r: dict | None, what: str, stat: str) -> float:
    if r is None or r.get(what) is None:
        return float("nan")
    return float(r[what][stat])


def _pooled_detection(rs: Sequence[dict | None]) -> float:
    rs = [r for r in rs if r is not None and r.get("n_truth")]
    n = sum(r["n_truth"] for r in rs)
    if not n or any(r["poses_csv"] is None for r in rs):
        return float("nan")
    return 100.0 * sum(r["n_tracked"] for r in rs) / n


def _pooled_mean(rs: Sequence[dict | None], what: str) -> float:
    rs = [r for r in rs if r is not None]
    n = sum(r[what]["n"] for r in rs)
    if not n:
        return float("nan")
    return sum(r[what]["n"] * r[what]["mean"] for r in rs if r[what]["n"]) / n


def _table(title: str, columns: list[str], rows: list[list], note: str = "", *,
           label_columns: int = 2) -> dict:
    """A table: rows of cells (float, or str), the first ``label_columns`` name the row."""
    return {"title": title, "columns": columns, "rows": rows, "note": note,
            "label_columns": label_columns}


def _space_label(sp: str) -> str:
    return {"none": "none (grey)", "rgb": "RGB", "hsv": "HSV", "hls": "HLS (HSL)"}[sp]


def build_tables(records: Sequence[dict], options: ExperimentOptions) -> dict:
    """Tables 5.1-5.5 from the variants' records (floats; the thesis' cells or ``n/a``)."""
    o = options
    spaces = (NO_MASK, *o.colour_spaces)
    ref_s, ref_d = o.reference_marker_mm, o.reference_distance_mm
    tables = {}
    cal = "calibrated" if "calibrated" in o.rigs else None

    # 5.1 detection % per colour space and marker size (colour renders, trajectories pooled)
    if o.colour_spaces:
        cols = ["colour space", "refinement"] + [f"{_fmt_mm(s)} mm (%)"
                                                 for s in o.marker_sizes_mm] + ["thesis"]
        rows = []
        for sp in spaces:
            for ref in o.refinements:
                vals = [_pooled_detection([_find(records, phantom="colour", trajectory=t,
                                                 marker_mm=s, rig="true", refine=ref,
                                                 colour_space=sp)
                                           for t in o.trajectories])
                        for s in o.marker_sizes_mm]
                rows.append([_space_label(sp), ref, *vals, NA])
        tables["5.1"] = _table(
            "Table 5.1: detection percentage per colour space and marker size "
            f"(colour card at {_fmt_mm(ref_d)} mm, {' + '.join(o.trajectories)} pooled, "
            "true rig)", cols, rows,
            "Thesis cells: no per-cell numbers known (n/a); the related paper reports RGB "
            "as the colour space of highest detection percentage.")

    # 5.2 XY-platform homography error per colour space
    if o.colour_spaces and "square" in o.trajectories:
        cols = ["colour space", "refinement", "detection (%)",
                "true rig: mean (mm)", "true rig: RMS (mm)",
                "calibrated rig: mean (mm)", "calibrated rig: RMS (mm)", "thesis accuracy (mm)"]
        rows = []
        for sp in spaces:
            for ref in o.refinements:
                rt = _find(records, phantom="colour", trajectory="square", marker_mm=ref_s,
                           rig="true", refine=ref, colour_space=sp)
                rc = _find(records, phantom="colour", trajectory="square", marker_mm=ref_s,
                           rig="calibrated", refine=ref, colour_space=sp) if cal else None
                thesis = (THESIS["xy_platform_accuracy_mm"] if (sp, ref) == ("rgb", "subpix")
                          else NA)
                rows.append([_space_label(sp), ref, _pooled_detection([rt]),
                             _stat(rt, "homography_error_mm", "mean"),
                             _stat(rt, "homography_error_mm", "rms"),
                             _stat(rc, "homography_error_mm", "mean"),
                             _stat(rc, "homography_error_mm", "rms"), thesis])
        tables["5.2"] = _table(
            "Table 5.2: XY-platform homography error per colour space "
            f"({_fmt_mm(ref_s)} mm colour marker at {_fmt_mm(ref_d)} mm, square with diagonals)",
            cols, rows,
            "Thesis: 5.5 mm accuracy with RGB (white marker, OpenCV SUBPIX), other cells "
            "n/a. The homography maps the four corner frames exactly (zero error there).")

    # 5.3 RMSE after SVD alignment on the inclined circle per colour space
    if o.colour_spaces and "circle" in o.trajectories:
        cols = ["colour space", "refinement", "detection (%)",
                "true rig: RMSE aligned (mm)", "calibrated rig: RMSE aligned (mm)",
                "calibrated rig: mean error, no alignment (mm)", "thesis RMSE (mm)"]
        rows = []
        for sp in spaces:
            for ref in o.refinements:
                rt = _find(records, phantom="colour", trajectory="circle", marker_mm=ref_s,
                           rig="true", refine=ref, colour_space=sp)
                rc = _find(records, phantom="colour", trajectory="circle", marker_mm=ref_s,
                           rig="calibrated", refine=ref, colour_space=sp) if cal else None
                thesis = (THESIS["robot_rmse_aligned_mm"] if (sp, ref) == ("rgb", "subpix")
                          else NA)
                rows.append([_space_label(sp), ref, _pooled_detection([rt]),
                             _stat(rt, "aligned_error_mm", "rms"),
                             _stat(rc, "aligned_error_mm", "rms"),
                             _stat(rc, "error_mm", "mean"), thesis])
        tables["5.3"] = _table(
            "Table 5.3: RMSE after SVD (Kabsch) alignment on the inclined circle per colour "
            f"space ({_fmt_mm(ref_s)} mm colour marker at {_fmt_mm(ref_d)} mm)", cols, rows,
            "Thesis: 2.27 mm with RGB (white marker, robot arm), other cells n/a.")

    # 5.4 error per marker size x distance (grey card, XY platform)
    if "square" in o.trajectories:
        cols = ["marker (mm)", "distance (mm)", "detection (%)"]
        for rig in o.rigs:
            for ref in o.refinements:
                cols.append(f"{rig} rig, {ref}: mean error (mm)")
        if cal:
            cols += [f"calibrated rig, {ref}: homography mean (mm)" for ref in o.refinements]
        cols.append("thesis")
        rows = []
        for s in o.marker_sizes_mm:
            for d in o.distances_mm:
                rec = {(rig, ref): _find(records, phantom="grey", trajectory="square",
                                         marker_mm=s, distance_mm=d, rig=rig, refine=ref,
                                         colour_space=NO_MASK)
                       for rig in o.rigs for ref in o.refinements}
                row = [s, d, _pooled_detection([rec[("true", o.refinements[0])]])]
                row += [_stat(rec[(rig, ref)], "error_mm", "mean")
                        for rig in o.rigs for ref in o.refinements]
                if cal:
                    row += [_stat(rec[("calibrated", ref)], "homography_error_mm", "mean")
                            for ref in o.refinements]
                rows.append([*row, NA])
        tables["5.4"] = _table(
            "Table 5.4: position error (no alignment) per marker size and distance "
            "(grey card, XY platform square)", cols, rows,
            "Thesis cells: n/a (no per-cell numbers known).")

    # 5.5 summary: opticnav vs thesis vs infrared
    conf = [("calibrated", "subpix"), ("calibrated", "edge"), ("true", "edge")]
    conf = [(rig, ref) for rig, ref in conf if rig in o.rigs and ref in o.refinements]
    cols = ["quantity"] + [f"opticnav ({ref}, {rig} rig)" for rig, ref in conf] + \
        ["thesis", "infrared"]
    rows = []

    def cell(rig, ref, traj, sp):
        return _find(records, phantom="colour", trajectory=traj, marker_mm=ref_s, rig=rig,
                     refine=ref, colour_space=sp)

    ir = THESIS["infrared_accuracy_mm"]
    if "rgb" in o.colour_spaces and "square" in o.trajectories:
        rows.append(["XY platform accuracy, RGB: homography error mean (mm)"]
                    + [_stat(cell(rig, ref, "square", "rgb"), "homography_error_mm", "mean")
                       for rig, ref in conf] + [THESIS["xy_platform_accuracy_mm"], ir])
    if "rgb" in o.colour_spaces and "circle" in o.trajectories:
        rows.append(["Robot circle, RGB: RMSE after SVD alignment (mm)"]
                    + [_stat(cell(rig, ref, "circle", "rgb"), "aligned_error_mm", "rms")
                       for rig, ref in conf] + [THESIS["robot_rmse_aligned_mm"], ir])
    if "hls" in o.colour_spaces:
        rows.append(["HLS (HSL): positional mean error, no alignment, trajectories pooled (mm)"]
                    + [_pooled_mean([cell(rig, ref, t, "hls") for t in o.trajectories],
                                    "error_mm") for rig, ref in conf]
                    + [THESIS["paper_hsl_mean_error_mm"], ir])
    if o.colour_spaces:
        best = []
        for _rig, ref in conf:  # detection is measured with the true rig
            det = {sp: _pooled_detection([_find(records, phantom="colour", trajectory=t,
                                                marker_mm=s, rig="true", refine=ref,
                                                colour_space=sp)
                                          for t in o.trajectories for s in o.marker_sizes_mm])
                   for sp in o.colour_spaces}
            fin = {k: v for k, v in det.items() if np.isfinite(v)}
            top = max(fin.values()) if fin else None
            best.append(" = ".join(_space_label(k) for k, v in fin.items() if v == top)
                        if fin else NA)
        rows.append(["Colour space of highest detection percentage"] + best
                     + [_space_label(THESIS["paper_best_detection_space"]), NA])
    tables["5.5"] = _table(
        f"Table 5.5: summary, opticnav vs thesis vs infrared ({_fmt_mm(ref_s)} mm colour "
        f"marker at {_fmt_mm(ref_d)} mm)", cols, rows,
        "Thesis: 5.5 mm (XY platform, RGB, white marker), 2.27 mm (robot, RMSE after SVD, "
        "RGB, white marker); related paper: HSL mean error 5.38 mm, RGB highest detection. "
        "Infrared trackers: about 0.25 mm. The phantom's card is coloured, not white.",
        label_columns=1)
    return tables


# -- outputs -----------------------------------------------------------------------------

def _cell_text(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def _json_value(v):
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    return v


def tables_markdown(tables: dict, options: ExperimentOptions, calibration: dict,
                    seconds: dict) -> str:
    lines = ["# Markers experiment: the stereo-webcam ArUco thesis on opticnav's phantom", "",
             f"seed {options.seed}; marker sizes "
             f"{', '.join(_fmt_mm(s) for s in options.marker_sizes_mm)} mm; distances "
             f"{', '.join(_fmt_mm(d) for d in options.distances_mm)} mm; trajectories "
             f"{', '.join(options.trajectories)}; colour spaces "
             f"{', '.join(options.colour_spaces) or 'none'}; refinements "
             f"{', '.join(options.refinements)}; render scale {options.render_scale:g}.",
             "'-' = not measured (no frames), 'n/a' = the thesis has no published number.", ""]
    if calibration.get("calibrated"):
        lines.append(f"Calibrated rig: baseline {calibration['baseline_calibrated_mm']:.2f} mm "
                     f"(true {calibration['baseline_true_mm']:.2f} mm); fx error "
                     + ", ".join(f"{k} {v:+.2f} px"
                                 for k, v in calibration["focal_error_px"].items()) + ".")
        lines.append("")
    elif options.calibrate:
        lines += [f"Calibration failed: {calibration.get('stderr', '')}", ""]
    for key in sorted(tables):
        t = tables[key]
        lines += [f"## {t['title']}", "", "| " + " | ".join(t["columns"]) + " |",
                  "|" + "---|" * len(t["columns"])]
        for row in t["rows"]:
            lines.append("| " + " | ".join(_cell_text(v) for v in row) + " |")
        if t["note"]:
            lines += ["", t["note"]]
        lines.append("")
    lines.append(f"Wall time {seconds['wall_s']:.0f} s (render {seconds['render_s']:.0f} s, "
                 f"track {seconds['track_s']:.0f} s, calibrate {seconds['calibrate_s']:.0f} s "
                 "of worker time).")
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, options, records, tables, calibration, seconds, thresholds):
    write_json(out / "records.json", _json_value(records))
    write_json(out / "tables.json", _json_value({
        "options": options.to_json(), "thesis": THESIS, "tables": tables,
        "calibration": calibration, "thresholds": thresholds, "seconds": seconds}))
    rows = []
    for key in sorted(tables):
        t = tables[key]
        for i, row in enumerate(t["rows"]):
            label = " / ".join(_cell_text(v) for v in row[:t["label_columns"]])
            for c, v in zip(t["columns"], row):
                rows.append([key, i, label, c, v if isinstance(v, str) else
                             (float(v) if v is not None else float("nan"))])
    write_csv(out / "tables.csv", ["table", "row", "row_label", "column", "value"], rows)
    write_text(out / "tables.md", tables_markdown(tables, options, calibration, seconds))


def _plane_basis(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c)
    return c, Vt[:2]


def _savefig(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def _plot_frame_errors(ax, tracked, truth, marker: str, label: str) -> None:
    from opticnav.geometry.rigid import align

    common, it, ig = np.intersect1d(tracked.frames, truth.frames, return_indices=True)
    P, G = tracked.positions_mm[it], truth.positions_mm[ig]
    ax.plot(common, np.linalg.norm(P - G, axis=1), "-" + marker, ms=4, mfc="none",
            label=f"{label}, no alignment")
    al = align(P, G)
    if al:
        ax.plot(common, al.residuals_mm, ":" + marker, ms=4, mfc="none",
                label=f"{label}, after SVD")


def write_plots(out: Path, options: ExperimentOptions, records: Sequence[dict]) -> list[Path]:
    """Trajectory plots (square, circle) and error vs distance / marker size (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from opticnav.geometry.rigid import align
    from opticnav.evaluation.poses import read_poses

    written = []
    rig = "calibrated" if "calibrated" in options.rigs else "true"
    sp = "rgb" if "rgb" in options.colour_spaces else NO_MASK
    ref_s = options.reference_marker_mm

    def track_and_truth(r):
        tr = read_poses(out / r["poses_csv"]).get(0)
        gt = read_poses(out / "renders" / r["render"] / "gt" / "poses.csv")[0]
        traj = json.loads((out / "renders" / r["render"] / "gt" / "trajectory.json")
                          .read_text(encoding="utf-8"))
        return tr, gt, traj

    for traj_kind in ("square", "circle"):
        cands = [r for r in records if r["trajectory"] == traj_kind and r["rig"] == rig
                 and r["marker_mm"] == ref_s and r["poses_csv"]
                 and r["distance_mm"] == options.reference_distance_mm
                 and r["colour_space"] == (sp if r["phantom"] == "colour" else NO_MASK)]
        cands.sort(key=lambda r: (r["phantom"] != "colour", r["refine"]))
        if not cands:
            continue
        phantom = cands[0]["phantom"]
        cands = [r for r in cands if r["phantom"] == phantom]
        _, gt, traj = track_and_truth(cands[0])
        if traj_kind == "square":
            dense = np.asarray(traj["waypoints_mm"])
            c, B = _plane_basis(np.asarray(traj["corners_mm"]))
            fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(11, 5.2),
                                             gridspec_kw={"width_ratios": [1.2, 1]})
            d2 = (dense - c) @ B.T
            ax.plot(d2[:, 0], d2[:, 1], "k-", lw=1, label="truth (platform path)")
            g2 = (gt.positions_mm - c) @ B.T
            ax.plot(g2[:, 0], g2[:, 1], "k.", ms=4)
            for r, m in zip(cands, ("o", "x", "+", "s")):
                tr, _, _ = track_and_truth(r)
                if tr is None:
                    continue
                p2 = (tr.positions_mm - c) @ B.T
                ax.plot(p2[:, 0], p2[:, 1], m, ms=5, mfc="none",
                        label=f"tracked, {r['refine']} ({r['rig']} rig, "
                              f"{r['colour_space']})")
                _plot_frame_errors(ax_err, tr, gt, m, r["refine"])
            ax.set_aspect("equal")
            ax.set_xlabel("platform plane u (mm)")
            ax.set_ylabel("platform plane v (mm)")
            ax.set_title(f"XY platform: {_fmt_mm(ref_s)} mm {phantom} marker at "
                         f"{_fmt_mm(options.reference_distance_mm)} mm (no alignment)")
        else:
            phi = np.linspace(0, 2 * np.pi, 200)
            cen, e1, e2 = (np.asarray(traj[k]) for k in ("centre_mm", "e1", "e2"))
            dense = cen + traj["radius_mm"] * (np.cos(phi)[:, None] * e1
                                               + np.sin(phi)[:, None] * e2)
            fig = plt.figure(figsize=(12, 5.5))
            ax = fig.add_subplot(1, 2, 1, projection="3d")
            ax_err = fig.add_subplot(1, 2, 2)
            ax.plot(*dense.T, "k-", lw=1, label="truth (circle)")
            for r, m in zip(cands, ("o", "x", "+", "s")):
                tr, _, _ = track_and_truth(r)
                if tr is None:
                    continue
                ax.scatter(*tr.positions_mm.T, marker=m, s=18,
                           label=f"tracked, {r['refine']} ({r['rig']} rig, "
                                 f"{r['colour_space']})")
                _plot_frame_errors(ax_err, tr, gt, m, r["refine"])
                common, it, ig = np.intersect1d(tr.frames, gt.frames, return_indices=True)
                al = align(tr.positions_mm[it], gt.positions_mm[ig])
                if al:
                    ax.scatter(*al.apply(tr.positions_mm[it]).T, marker=".", s=10,
                               label=f"tracked, {r['refine']}, after SVD alignment")
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
            ax.set_zlabel("z (mm)")
            ax.set_title(f"Robot circle: {_fmt_mm(ref_s)} mm {phantom} marker at "
                         f"{_fmt_mm(options.reference_distance_mm)} mm")
        ax.legend(fontsize=7, loc="best")
        ax_err.set_xlabel("frame")
        ax_err.set_ylabel("position error (mm)")
        ax_err.set_title("per-frame error: no alignment (solid), after SVD (dotted)")
        ax_err.grid(alpha=0.3)
        ax_err.legend(fontsize=7)
        fig.tight_layout()
        path = out / "plots" / f"trajectory_{traj_kind}.png"
        _savefig(fig, path)
        plt.close(fig)
        written.append(path)

    grey = [r for r in records if r["phantom"] == "grey" and r["trajectory"] == "square"]
    if grey:
        for xname, lname in (("distance_mm", "marker_mm"), ("marker_mm", "distance_mm")):
            fig, axes = plt.subplots(1, len(options.rigs), figsize=(5.5 * len(options.rigs), 4.2),
                                     squeeze=False)
            for ax, rg in zip(axes[0], options.rigs):
                for li, lv in enumerate(sorted({r[lname] for r in grey})):
                    for ref, ls in zip(options.refinements, ("-", "--")):
                        pts = sorted((r[xname], _nan(r["error_mm"]["mean"])) for r in grey
                                     if r[lname] == lv and r["rig"] == rg and r["refine"] == ref)
                        if not pts:
                            continue
                        x, y = zip(*pts)
                        ax.plot(x, y, ls, marker="o", color=f"C{li}",
                                label=f"{_fmt_mm(lv)} mm {lname.split('_')[0]}, {ref}")
                ax.set_xlabel(xname.replace("_mm", " (mm)").replace("_", " "))
                ax.set_ylabel("mean position error, no alignment (mm)")
                ax.set_title(f"{rg} rig (grey card, XY platform)")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
            fig.tight_layout()
            path = out / "plots" / f"error_vs_{xname.split('_')[0]}.png"
            _savefig(fig, path)
            plt.close(fig)
            written.append(path)
    return written


def default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def progress_printer(stream=sys.stderr) -> Callable[[str, int, int], None]:
    """An ``on_event`` that prints one line per finished task (for logs)."""
    t0 = time.perf_counter()

    def on_event(msg, done, total):
        print(f"[{time.perf_counter() - t0:7.1f} s] {done}/{total} {msg}", file=stream,
              flush=True)
    return on_event
