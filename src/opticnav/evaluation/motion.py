"""The tracked patient motion against the ground truth: target registration error (TRE).

What "the patient's pose" is under breathing
--------------------------------------------
The skin does not move rigidly: it breathes. A phantom's ``gt/patient_motion.csv`` holds
the *body's* rigid motion (what moves the spine beneath the skin) and, as the extra column
``breathing_mm``, the skin's own offset along its normal before that motion. A tracker
that sees only the skin cannot tell the two apart where they look alike (on a plane,
breathing IS a translation along the normal; adhesive markers on the skin, the clinical
system today, are just as blind to it). So the tracker reports, and is judged on, the
**rigid motion of the skin**: the least-squares rigid motion (Kabsch) that takes the true
skin features of the reference frame (``gt/skin_features.csv``, every feature of the
patch by id, seen or not) to their true positions in frame k. On a plane this is exactly
the body's motion composed with the breathing shift; on a cylinder, whose skin stretches
as it breathes, it is the best rigid approximation, and the Kabsch fit's RMS residual (the
part no rigid pose can follow) is reported per frame as ``nonrigid_mm``. The TRE against
the body's motion is reported too: it adds the breathing offset that no skin-only tracker
sees, and is the error a navigation system following the skin would make at the spine.

Targets: the reference frame's true skin features (on the skin) and the same points
``depth`` mm beneath it, along the true surface's normal there, away from the cameras
(``gt/surface.json``, oriented with ``gt/rig_true.yaml`` or the capture's rig); without a
phantom's gt files, the reference grid's points and normal (``reference_grid.npz`` beside
the tracked motion) and the body truth only.

The TRE of a target p in frame k is ``|E_k p - T_k p|`` (E the estimate, T the truth,
both relative to the reference frame: ``T_k = G_k G_ref^-1`` for the body truth G).
Statistics are over every trusted (OK) frame but the tracker's own reference frame (its
identity row; a frame tracked by a grid built elsewhere counts, even at the reference
moment), and every target. The rotation error is the angle of ``R_E R_T^T`` (degrees).
The share of frames tracked is OK frames / frames, the reference row not counted.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.evaluation.stats import describe
from opticnav.geometry.rig import load_rig
from opticnav.geometry.rigid import Rigid3, align
from opticnav.geometry.rotation import rotation_angle
from opticnav.io.tables import read_table
from opticnav.skin.motion_io import read_motion
from opticnav.skin.reference_grid import load_grid

__all__ = ["DEPTHS_MM", "GroundTruth", "evaluate_motion", "evaluate_motion_files",
           "read_ground_truth", "reference_frame_of", "truth_motions"]

DEPTHS_MM = (0.0, 40.0, 60.0, 80.0)
TRUTHS = ("skin", "body")


def reference_frame_of(rows) -> int | None:
    """The frame whose row is exactly the identity (the tracker's reference), or None."""
    for r in rows:
        p = r.world_k_from_reference
        if p is not None and not np.any(p.t) and np.array_equal(p.R, np.eye(3)):
            return r.frame
    return None


def _skin_features(path: Path) -> dict[int, dict[int, np.ndarray]]:
    t = read_table(path, required=("frame", "id", "x_mm", "y_mm", "z_mm"),
                   numeric=("frame", "id", "x_mm", "y_mm", "z_mm"))
    out: dict[int, dict[int, np.ndarray]] = {}
    xyz = np.stack([t["x_mm"], t["y_mm"], t["z_mm"]], axis=1)
    for f, i, p in zip(t["frame"].astype(int), t["id"].astype(int), xyz):
        out.setdefault(int(f), {})[int(i)] = p
    return out


def _surface_normals(path: Path, frame: int, points: np.ndarray) -> np.ndarray:
    data = json.loads(path.read_text(encoding="utf-8"))
    for s in data.get("frames", []):
        if int(s.get("frame", -1)) != frame:
            continue
        if s.get("type") == "plane":
            n = np.asarray(s["normal"], np.float64)
            return np.broadcast_to(n / np.linalg.norm(n), points.shape).copy()
        if s.get("type") == "cylinder":
            a = np.asarray(s["axis_point_mm"], np.float64)
            d = np.asarray(s["axis_dir"], np.float64)
            d /= np.linalg.norm(d)
            r = points - a
            r -= (r @ d)[:, None] * d
            return r / np.linalg.norm(r, axis=1, keepdims=True)
        raise InputError(f"frame {frame}: unknown surface type {s.get('type')!r}", path=path,
                         field="type")
    raise InputError(f"no surface for frame {frame}", path=path, field="frames")


def _inward(normals: np.ndarray, points: np.ndarray, camera_centre: np.ndarray | None
            ) -> np.ndarray:
    """Normals oriented away from the cameras (into the patient)."""
    if camera_centre is None:
        return normals
    s = np.sign(np.einsum("ij,ij->i", normals, camera_centre - points))
    return -normals * np.where(s == 0, 1.0, s)[:, None]


def _relative(g: dict[int, Rigid3], ref: int) -> dict[int, Rigid3]:
    inv = g[ref].inverse()
    return {f: p @ inv for f, p in g.items()}


def truth_motions(gt_rows, *, reference_frame: int,
                  skin: dict[int, dict[int, np.ndarray]] | None = None
                  ) -> tuple[dict[str, dict[int, Rigid3]], dict[int, float]]:
    """The true motions relative to ``reference_frame``: {"skin": ..., "body": ...} (the
    skin truth only with ``skin``, the true skin features by frame and id), each
    {frame: world_k_from_reference}; and per frame the skin truth's non-rigidity (RMS
    residual of its Kabsch fit, mm)."""
    gt = {r.frame: r.world_k_from_reference for r in gt_rows if r}
    if reference_frame not in gt:
        raise InputError(f"the ground truth has no frame {reference_frame} (the reference)",
                         field="frame")
    body = _relative(gt, reference_frame)
    nonrigid: dict[int, float] = {}
    if skin is None or reference_frame not in skin:
        return {"body": body}, nonrigid
    ref = skin[reference_frame]
    st = {}
    for f, pts in skin.items():
        ids = sorted(set(ref) & set(pts))
        a = align(np.array([ref[i] for i in ids]), np.array([pts[i] for i in ids]))
        if a:
            st[f] = a.dst_from_src
            nonrigid[f] = a.rms_mm
    return {"skin": st, "body": body}, nonrigid


def evaluate_motion(est_rows, gt_rows, *, reference_frame: int, targets: np.ndarray,
                    normals: np.ndarray, skin: dict[int, dict[int, np.ndarray]] | None = None,
                    depths_mm: Sequence[float] = DEPTHS_MM) -> dict:
    """TRE tables of ``est_rows`` against ``gt_rows`` (``read_motion`` rows).

    targets (M, 3): points on the skin at the reference frame; normals (M, 3) into the
    patient; ``skin``: true skin features {frame: {id: point}} for the skin truth (else
    only the body truth). Returns a JSON-able dict (module docstring).
    """
    truths, nonrigid = truth_motions(gt_rows, reference_frame=reference_frame, skin=skin)
    body = truths["body"]
    # the tracker's own reference row (the identity by definition) is not a measurement;
    # a frame tracked by a grid from elsewhere (even of the reference moment) is
    own = reference_frame_of(est_rows) == reference_frame
    skip = reference_frame if own else None
    frames = [r.frame for r in est_rows if r.frame != skip]
    missing = [f for f in frames if f not in body]
    if missing:
        raise InputError(f"the ground truth has no frame(s) {missing[:5]}", field="frame")
    ok = [r for r in est_rows if r and r.frame != skip]
    lost = [r.frame for r in est_rows if not r and r.frame != skip]
    out: dict = {"reference_frame": int(reference_frame), "n_frames": len(frames),
                 "n_ok": len(ok), "lost_frames": lost,
                 "tracked_share": len(ok) / len(frames) if frames else math.nan,
                 "n_targets": int(len(targets)), "depths_mm": [float(d) for d in depths_mm],
                 "truths": {}}
    per_frame = {"frame": [r.frame for r in ok]}
    for name, truth in truths.items():
        tab = {}
        for d in depths_mm:
            p = targets + float(d) * normals
            errs, frame_rms, frame_max = [], [], []
            for r in ok:
                e = np.linalg.norm(r.world_k_from_reference.apply(p) - truth[r.frame].apply(p),
                                   axis=1)
                errs.append(e)
                frame_rms.append(float(np.sqrt(np.mean(e ** 2))))
                frame_max.append(float(e.max()))
            allv = np.concatenate(errs) if errs else np.zeros(0)
            s = describe(allv)
            tab[f"{d:g}"] = {**s, "rms": float(np.sqrt(np.mean(allv ** 2))) if allv.size
                             else math.nan}
            per_frame[f"{name}_tre_rms_{d:g}mm"] = frame_rms
            per_frame[f"{name}_tre_max_{d:g}mm"] = frame_max
        rot = [math.degrees(rotation_angle(r.world_k_from_reference.R @ truth[r.frame].R.T))
               for r in ok]
        rv = np.asarray(rot)
        out["truths"][name] = {
            "tre_mm": tab,
            "rotation_error_deg": {**describe(rv), "rms": float(np.sqrt(np.mean(rv ** 2)))
                                   if rv.size else math.nan},
        }
        per_frame[f"{name}_rotation_error_deg"] = rot
    if nonrigid:
        v = [nonrigid[f] for f in frames if f in nonrigid]
        out["nonrigid_mm"] = describe(v)
        per_frame["nonrigid_mm"] = [nonrigid.get(f, math.nan) for f in per_frame["frame"]]
    out["per_frame"] = per_frame
    return out


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """A ground-truth patient_motion.csv with what lies beside it: ``rows``; ``skin``, the
    true skin features {frame: {id: point}} (None without gt/skin_features.csv); the
    targets (M, 3) on the skin at the reference frame and their inward normals (M, 3);
    ``targets_from``: "gt" or "reference_grid"."""

    rows: list
    skin: dict[int, dict[int, np.ndarray]] | None
    targets: np.ndarray
    normals: np.ndarray
    targets_from: str


def read_ground_truth(gt_path: str | Path, *, reference_frame: int,
                      estimate: str | Path | None = None) -> GroundTruth:
    """The ground truth and its targets (module docstring): from the gt folder's
    skin_features.csv and surface.json, else from the reference_grid.npz beside
    ``estimate`` (InputError when neither exists)."""
    gt_path = Path(gt_path)
    rows = read_motion(gt_path)
    ref = int(reference_frame)
    gt_dir = gt_path.parent
    sf, surf = gt_dir / "skin_features.csv", gt_dir / "surface.json"
    if sf.is_file() and surf.is_file():
        skin = _skin_features(sf)
        if ref not in skin:
            raise InputError(f"no skin features of frame {ref}", path=sf, field="frame")
        ids = sorted(skin[ref])
        targets = np.array([skin[ref][i] for i in ids])
        normals = _surface_normals(surf, ref, targets)
        centre = None
        rig_file = gt_dir / "rig_true.yaml"
        if rig_file.is_file():
            rig = load_rig(rig_file)
            centre = np.mean([c.center_world for c in rig.cameras], axis=0)
        return GroundTruth(rows, skin, targets, _inward(normals, targets, centre), "gt")
    grid_file = None if estimate is None else Path(estimate).parent / "reference_grid.npz"
    if grid_file is None or not grid_file.is_file():
        raise InputError("no skin_features.csv and surface.json beside the ground truth, "
                         "and no reference_grid.npz beside the estimate: no targets",
                         path=gt_path)
    g = load_grid(grid_file)
    return GroundTruth(rows, None, g.points_mm, np.broadcast_to(g.beneath, g.points_mm.shape
                                                                ).copy(), "reference_grid")


def evaluate_motion_files(est_path: str | Path, gt_path: str | Path, *,
                          reference_frame: int | None = None,
                          depths_mm: Sequence[float] = DEPTHS_MM) -> dict:
    """``evaluate_motion`` of two patient_motion.csv files (the tracker's and a phantom's
    ``gt/patient_motion.csv``), with the targets and skin truth from the gt folder's
    ``skin_features.csv`` and ``surface.json`` where present (module docstring)."""
    est_path, gt_path = Path(est_path), Path(gt_path)
    est = read_motion(est_path)
    if not est:
        raise InputError("no rows", path=est_path)
    if not gt_path.is_file():
        raise InputError("ground truth not found", path=gt_path)
    ref = reference_frame if reference_frame is not None else reference_frame_of(est)
    if ref is None:
        summary = est_path.parent / "summary.json"
        if summary.is_file():
            try:
                ref = int(json.loads(summary.read_text(encoding="utf-8"))["reference_frame"])
            except (ValueError, KeyError, TypeError):
                ref = None
    if ref is None:
        raise InputError("no identity row (the reference frame) and no summary.json beside "
                         "it: give --reference-frame", path=est_path, field="frame")
    truth = read_ground_truth(gt_path, reference_frame=ref, estimate=est_path)
    gt, skin, targets, normals, source = (truth.rows, truth.skin, truth.targets, truth.normals,
                                          truth.targets_from)
    res = evaluate_motion(est, gt, reference_frame=ref, targets=targets, normals=normals,
                          skin=skin, depths_mm=depths_mm)
    res["targets_from"] = source
    res["estimate"] = str(est_path)
    res["ground_truth"] = str(gt_path)
    breathing = [r.extra.get("breathing_mm", math.nan) for r in gt]
    if any(math.isfinite(b) for b in breathing):
        res["breathing_mm"] = describe([b for b in breathing if math.isfinite(b)])
    return res
