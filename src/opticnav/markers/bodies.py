"""Track rigid bodies of several ArUco tags (instrument dice, SciKit-Surgery tag geometries).

Built on the ``Tracker``'s per-marker results: for each frame and each body model
(``RigidBodyModel``: {tag id: (4, 3) corners in the body frame, mm}) the tags of the
body that were seen give

1. ``kabsch``: a rigid fit (``fit_rigid_body``) of the model corners to the
   triangulated corners (world mm) of every tag seen by two or more cameras;
   optionally, tags whose RMS corner residual exceeds ``max_tag_residual_mm`` are
   dropped one by one (worst first) and the fit repeated;
2. ``pnp``: when no tag of the body was triangulated, PnP of all its tags in the
   camera that sees most of them (``rigid_body_pnp``);
3. ``refine`` (``BodyTrackingOptions.refine``, default): the pose of 1. or 2.
   refined by Levenberg-Marquardt on the reprojection error of every corner of
   every used tag in every camera that saw it (tags seen by one camera only
   included), the maximum-likelihood pose for pixel noise.

Frames: world = the rig's (mm); body = the model's. A pose is ``world_from_body``
(``x_world = R x_body + t``). With a tip ``tip_body`` (mm, body frame, from pivot
calibration) the tip in the world is ``world_from_body.apply(tip_body)``.

``bodies.csv`` (a file beside the contract's ``poses.csv``, which is unchanged):
``frame, body, x_mm, y_mm, z_mm, rx, ry, rz, residual_mm, n_tags, cameras,
tip_x_mm, tip_y_mm, tip_z_mm`` -- x/y/z the body origin in the world, rx/ry/rz the
Rodrigues vector of world_from_body (radians), residual_mm the RMS 3-D corner
residual against the triangulated corners (``nan`` when none was triangulated),
cameras joined with ``|``, tip columns empty when no tip is known.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opticnav._checks import as_array
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.pose import Observation, refine_pose
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_csv
from opticnav.io.tables import parse_number, read_records
from opticnav.markers.rigid_body import RigidBodyModel, fit_rigid_body, rigid_body_pnp

BODY_COLUMNS = ("frame", "body", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz", "residual_mm",
                "n_tags", "cameras", "tip_x_mm", "tip_y_mm", "tip_z_mm")
BODY_METHODS = ("kabsch", "pnp", "refine")


# -- options and results ----------------------------------------------------------------

@dataclass(frozen=True)
class BodyTrackingOptions:
    """Rigid-body fitting settings (validated).

    min_tags: tags needed for a pose; refine: reprojection refinement over all
    corners in all cameras; max_tag_residual_mm: drop tags of the Kabsch fit whose
    RMS corner residual exceeds it (None: keep all); max_iterations: of the
    refinement.
    """

    min_tags: int = 1
    refine: bool = True
    max_tag_residual_mm: float | None = None
    max_iterations: int = 20

    def __post_init__(self):
        if int(self.min_tags) != self.min_tags or self.min_tags < 1:
            raise ValueError("BodyTrackingOptions.min_tags: integer >= 1")
        if self.max_tag_residual_mm is not None and not (
                math.isfinite(self.max_tag_residual_mm) and self.max_tag_residual_mm > 0):
            raise ValueError("BodyTrackingOptions.max_tag_residual_mm: > 0 or None")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError("BodyTrackingOptions.max_iterations: integer >= 1")
        object.__setattr__(self, "refine", bool(self.refine))


@dataclass(frozen=True, eq=False)
class TagObservation:
    """One tag in one frame: triangulated corners (4, 3) world mm (NaN when a single
    camera saw it) and the detected raw corners (4, 2) per camera."""

    corners_world_mm: np.ndarray
    corners_px: Mapping[str, np.ndarray]


@dataclass(frozen=True, eq=False)
class BodyResult:
    """A tracked body in one frame.

    method: ``kabsch``, ``pnp`` or ``refine``; tag_ids: the tags used; cameras: those
    that saw them (rig order); residual_mm: RMS 3-D corner residual of the final pose
    against the triangulated corners (NaN when none); reprojection_rms_px: over all
    corners and cameras; tip_world_mm: (3,) or None.
    """

    name: str
    world_from_body: Rigid3
    method: str
    tag_ids: tuple[int, ...]
    cameras: tuple[str, ...]
    residual_mm: float
    reprojection_rms_px: float
    tip_world_mm: np.ndarray | None = None

    @property
    def position_mm(self) -> np.ndarray:
        return self.world_from_body.t

    @property
    def world_from_tip(self) -> Rigid3 | None:
        """The tip frame: the body's axes, origin at the tip (None without a tip)."""
        if self.tip_world_mm is None:
            return None
        return Rigid3(self.world_from_body.R, self.tip_world_mm)


# -- refinement (pure) --------------------------------------------------------------------





# (camera, (n, 3) body points mm, (n, 2) raw px): geometry.pose.Observation


def reprojection_rms_px(observations: Sequence[Observation], world_from_body: Rigid3) -> float:
    """RMS over all points of |projected - observed| (px)."""
    r = np.concatenate([cam.project(world_from_body.apply(X)) - px
                        for cam, X, px in observations])
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


def refine_body_pose(observations: Sequence[Observation], world_from_body: Rigid3, *,
                     max_iterations: int = 20) -> tuple[Rigid3, float]:
    """LM on the 6 pose parameters minimising the reprojection error of every observed
    body point (mm, body frame) in its camera. Returns the pose and its RMS (px)."""
    return refine_pose(observations, world_from_body, max_iterations=max_iterations,
                       step_tol_rad=1e-10, step_tol_mm=1e-8, cost_rtol=1e-14)


# -- fitting one body (pure) ----------------------------------------------------------------

def _corner_rms_mm(model: RigidBodyModel, pose: Rigid3, tri: Mapping[int, np.ndarray],
                   ids: Iterable[int]) -> float:
    d = [pose.apply(model.corners_by_id[i]) - tri[i] for i in ids if i in tri]
    if not d:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(np.concatenate(d) ** 2, axis=1))))


def fit_body(model: RigidBodyModel, cameras: Mapping[str, Camera],
             tags: Mapping[int, TagObservation],
             options: BodyTrackingOptions = BodyTrackingOptions(), *,
             tip_body_mm=None) -> BodyResult | None:
    """Pose of one body from its tags' observations in one frame (None: too few tags).

    cameras: {name: Camera} of the rig (in rig order); tags: {tag id: TagObservation}
    (tags not in the model are ignored).
    """
    seen = [i for i in model.ids if i in tags]
    if len(seen) < options.min_tags:
        return None
    tri = {i: np.asarray(tags[i].corners_world_mm, dtype=np.float64) for i in seen
           if np.all(np.isfinite(tags[i].corners_world_mm))}
    pose: Rigid3 | None = None
    used: list[int] = []
    method = ""
    if tri and len(tri) >= options.min_tags:
        keep = dict(tri)
        while True:
            bp = fit_rigid_body(model, keep)
            if not bp:
                break
            pose, used, method = bp.world_from_body, list(bp.tag_ids), "kabsch"
            if options.max_tag_residual_mm is None or len(keep) <= options.min_tags:
                break
            per_tag = {i: _corner_rms_mm(model, pose, keep, [i]) for i in keep}
            worst = max(per_tag, key=per_tag.__getitem__)
            if per_tag[worst] <= options.max_tag_residual_mm:
                break
            del keep[worst]
        # tags seen by one camera only join the refinement
        used += [i for i in seen if i not in tri]
    if pose is None:  # nothing triangulated (or a degenerate fit): PnP in the best camera
        best = None
        for name, cam in cameras.items():
            px = {i: tags[i].corners_px[name] for i in seen if name in tags[i].corners_px}
            if len(px) < options.min_tags or not px:
                continue
            bp = rigid_body_pnp(cam, model, px, min_tags=options.min_tags)
            if bp and (best is None or (len(bp.tag_ids), -bp.reprojection_px)
                       > (len(best.tag_ids), -best.reprojection_px)):
                best = bp
        if best is None:
            return None
        pose, used, method = best.world_from_body, list(seen), "pnp"
    obs = [(cameras[c], model.corners_by_id[i], np.asarray(tags[i].corners_px[c], np.float64))
           for i in used for c in cameras if c in tags[i].corners_px]
    if options.refine:
        pose, rms = refine_body_pose(obs, pose, max_iterations=options.max_iterations)
        method = "refine"
    else:
        rms = reprojection_rms_px(obs, pose)
    used_t = tuple(sorted(used))
    cams = tuple(c for c in cameras if any(c in tags[i].corners_px for i in used_t))
    tip = None
    if tip_body_mm is not None:
        tip = pose.apply(as_array(tip_body_mm, (3,), "tip_body_mm").reshape(1, 3))[0]
    return BodyResult(model.name, pose, method, used_t, cams,
                      _corner_rms_mm(model, pose, tri, used_t), rms, tip)


# -- the per-frame shell ----------------------------------------------------------------------

def tag_observations(frame_result) -> dict[int, TagObservation]:
    """{tag id: TagObservation} from a ``tracking.FrameResult``'s markers."""
    return {mid: TagObservation(m.corners_world_mm, dict(m.corners_px))
            for mid, m in frame_result.markers.items()}


class BodyTracker:
    """Fit every body model to each frame's tracked markers.

    ``BodyTracker(rig, [model, ...], tips={"Pointer": tip_body_mm}).track(frame_result)``
    -> {name: BodyResult} for the bodies found. Body names must be distinct and no tag
    id may belong to two bodies (it would be ambiguous).
    """

    def __init__(self, rig: Rig, models: Sequence[RigidBodyModel],
                 options: BodyTrackingOptions = BodyTrackingOptions(), *,
                 tips: Mapping[str, np.ndarray] | None = None):
        if not isinstance(rig, Rig):
            raise ValueError("rig: expected a Rig")
        if not isinstance(options, BodyTrackingOptions):
            raise ValueError("options: expected BodyTrackingOptions")
        models = list(models)
        names = [m.name for m in models]
        if len(set(names)) != len(names):
            raise InputError(f"rigid body names must be distinct, got {names}",
                             field="rigid-body")
        owner: dict[int, str] = {}
        for m in models:
            for i in m.ids:
                if i in owner:
                    raise InputError(f"tag {i} belongs to both {owner[i]!r} and {m.name!r}",
                                     field="rigid-body")
                owner[i] = m.name
        tips = dict(tips or {})
        unknown = [k for k in tips if k not in names]
        if unknown:
            raise InputError(f"tip for unknown rigid body {unknown[0]!r} (bodies: "
                             f"{', '.join(names) or 'none'})", field="tip")
        self.rig = rig
        self.models = tuple(models)
        self.options = options
        self.tips = {k: as_array(v, (3,), f"tips[{k}]").copy() for k, v in tips.items()}
        self._cameras = {c.name: c for c in rig.cameras}

    @property
    def tag_ids(self) -> tuple[int, ...]:
        return tuple(sorted(i for m in self.models for i in m.ids))

    def track(self, frame_result) -> dict[str, BodyResult]:
        tags = tag_observations(frame_result)
        out = {}
        for m in self.models:
            r = fit_body(m, self._cameras, tags, self.options, tip_body_mm=self.tips.get(m.name))
            if r is not None:
                out[m.name] = r
        return out


# -- bodies.csv ------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class BodyRow:
    """One row of bodies.csv."""

    frame: int
    body: str
    world_from_body: Rigid3
    residual_mm: float = float("nan")
    n_tags: int = 0
    cameras: tuple[str, ...] = ()
    tip_world_mm: np.ndarray | None = field(default=None)


def rows_from_bodies(frame: int, bodies: Mapping[str, BodyResult]) -> list[BodyRow]:
    """BodyRows of one frame (bodies in name order)."""
    return [BodyRow(int(frame), name, b.world_from_body, b.residual_mm, len(b.tag_ids),
                    b.cameras, b.tip_world_mm) for name, b in sorted(bodies.items())]


def write_bodies(path: str | Path, rows: Iterable[BodyRow]) -> None:
    """Write bodies.csv atomically (round-trip float precision)."""
    out = []
    for r in rows:
        t, rv = r.world_from_body.t, r.world_from_body.rvec
        tip = ["", "", ""] if r.tip_world_mm is None else [float(x) for x in r.tip_world_mm]
        out.append([int(r.frame), r.body, float(t[0]), float(t[1]), float(t[2]), float(rv[0]),
                    float(rv[1]), float(rv[2]), float(r.residual_mm), int(r.n_tags),
                    "|".join(r.cameras), *tip])
    write_csv(path, BODY_COLUMNS, out)


def _field(rec, idx, col, path, line, kind=float, *, finite=True):
    return parse_number(rec[idx[col]], path=path, line=line, column=col,
                        integer=kind is int, finite=finite)


def read_bodies(path: str | Path) -> list[BodyRow]:
    """Read bodies.csv; InputError naming the line and column on bad content."""
    path = Path(path)
    idx, records = read_records(path, required=BODY_COLUMNS[:8], what="bodies file")
    rows = []
    for line, rec in records:
        frame = _field(rec, idx, "frame", path, line, int)
        t = [_field(rec, idx, c, path, line) for c in ("x_mm", "y_mm", "z_mm")]
        rv = [_field(rec, idx, c, path, line) for c in ("rx", "ry", "rz")]
        res = (_field(rec, idx, "residual_mm", path, line, finite=False)
               if "residual_mm" in idx and rec[idx["residual_mm"]].strip() else float("nan"))
        n = (_field(rec, idx, "n_tags", path, line, int)
             if "n_tags" in idx and rec[idx["n_tags"]].strip() else 0)
        cams = tuple(c for c in rec[idx["cameras"]].strip().split("|") if c) \
            if "cameras" in idx else ()
        tip = None
        tip_cols = ("tip_x_mm", "tip_y_mm", "tip_z_mm")
        if all(c in idx for c in tip_cols) and all(rec[idx[c]].strip() for c in tip_cols):
            tip = np.array([_field(rec, idx, c, path, line) for c in tip_cols])
        rows.append(BodyRow(frame, rec[idx["body"]].strip(),
                            Rigid3.from_rodrigues(np.array(rv), np.array(t)), res, n,
                            cams, tip))
    return rows


# -- tip.json (written by ``opticnav pivot``) ----------------------------------------------

def load_tip(path: str | Path) -> np.ndarray:
    """``tip_body_mm`` (3,) of a tip.json written by ``opticnav pivot`` (InputError if bad)."""
    import json

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(f"cannot read tip file ({e.strerror})", path=path) from None
    except ValueError as e:
        raise InputError(f"not JSON ({e})", path=path) from None
    tip = data.get("tip_body_mm") if isinstance(data, dict) else None
    try:
        a = np.asarray(tip, dtype=np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError("expected three finite numbers", path=path, field="tip_body_mm")
    return a
