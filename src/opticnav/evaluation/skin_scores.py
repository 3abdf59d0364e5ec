"""The skin pipeline's acceptance scores against a phantom's ground truth (plain data).

For each detector, over the frames of ``features.csv`` (``skin.results_io``) and the
phantom's ``gt/skin_features.csv`` and ``gt/surface.json``:

* **per-mole RMS** (mm): in each camera pair, the distance from each true mole centre
  seen by both cameras of the pair to the nearest inlier, counted when within
  ``match_mm`` (1 mm); the RMS of these distances over pairs and frames;
* **precision**: the share of the inliers within ``surface_mm`` (0.25 mm) of the true
  skin surface (plane or cylinder of the frame);
* **recall**: the share of the moles at least ``recall_diameter_mm`` (1.5 mm) across and
  seen by at least two cameras that some pair found (an inlier within ``match_mm``).

These are the criteria of the skin pipeline's acceptance (issue 12: per-mole RMS <= 0.15
mm, precision >= 0.99, recall >= 0.9 on the realistic phantom).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.io.tables import read_table
from opticnav.skin.results_io import FeatureTable


def read_truth(gt_dir: str | Path) -> tuple[dict, dict[int, dict]]:
    """(skin_features columns with ``visible`` as sets, surface of each frame)."""
    gt = Path(gt_dir)
    t = read_table(gt / "skin_features.csv",
                   required=("frame", "x_mm", "y_mm", "z_mm", "diameter_mm", "visible"),
                   numeric=("frame", "x_mm", "y_mm", "z_mm", "diameter_mm"))
    t["visible"] = [set(str(v).split("|")) - {""} for v in t["visible"]]
    path = gt / "surface.json"
    try:
        frames = json.loads(path.read_text(encoding="utf-8"))["frames"]
        surfaces = {int(s["frame"]): s for s in frames}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"cannot read the surface per frame: {e}", path=path,
                         field="frames") from None
    return t, surfaces


def surface_distance_mm(surface: dict, points_mm: np.ndarray) -> np.ndarray:
    """(N,) distance of points (N, 3) to a gt/surface.json surface (plane or cylinder)."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    if surface["type"] == "plane":
        n = np.asarray(surface["normal"], float)
        n = n / np.linalg.norm(n)
        return np.abs((p - np.asarray(surface["point_mm"], float)) @ n)
    if surface["type"] == "cylinder":
        a = np.asarray(surface["axis_point_mm"], float)
        u = np.asarray(surface["axis_dir"], float)
        u = u / np.linalg.norm(u)
        v = p - a
        v = v - (v @ u)[:, None] * u
        return np.abs(np.linalg.norm(v, axis=1) - float(surface["radius_mm"]))
    raise ValueError(f"surface type: 'plane' or 'cylinder', got {surface['type']!r}")


def skin_scores(features: FeatureTable, gt_dir: str | Path, *, match_mm: float = 1.0,
                surface_mm: float = 0.25, recall_diameter_mm: float = 1.5) -> dict:
    """Per detector: ``per_mole_rms_mm``, ``n_mole_matches``, ``precision``, ``recall``,
    ``n_inliers``, ``n_recall_moles`` (see the module docstring; NaN where nothing to
    count)."""
    from scipy.spatial import cKDTree

    truth, surfaces = read_truth(gt_dir)
    xyz_all = np.stack([truth["x_mm"], truth["y_mm"], truth["z_mm"]], axis=1)
    out = {}
    for det in dict.fromkeys(features.detector.tolist()):
        dists, near, n_in, n_big, n_found = [], 0, 0, 0, 0
        for fr in np.unique(features.frame):
            sel = (features.detector == det) & (features.frame == fr) & features.inlier
            rows = np.flatnonzero(truth["frame"] == fr)
            if fr not in surfaces:
                raise InputError(f"no surface for frame {int(fr)}",
                                 path=Path(gt_dir) / "surface.json", field="frames")
            pts = features.xyz_mm[sel]
            n_in += len(pts)
            near += int((surface_distance_mm(surfaces[int(fr)], pts) <= surface_mm).sum())
            xyz = xyz_all[rows]
            vis = [truth["visible"][i] for i in rows]
            found = np.zeros(len(rows), bool)
            for pair in dict.fromkeys(features.pair[sel].tolist()):
                p = pts[features.pair[sel] == pair]
                if len(p) == 0 or len(xyz) == 0:
                    continue
                a, b = pair.split("|")
                d, _ = cKDTree(p).query(xyz)
                ok = np.array([a in v and b in v for v in vis]) & (d <= match_mm)
                dists.append(d[ok])
                found |= ok
            big = (truth["diameter_mm"][rows] >= recall_diameter_mm) & \
                np.array([len(v) >= 2 for v in vis], bool)
            n_big += int(big.sum())
            n_found += int((found & big).sum())
        d = np.concatenate(dists) if dists else np.zeros(0)
        out[det] = {"per_mole_rms_mm": float(np.sqrt(np.mean(d ** 2))) if len(d) else
                    float("nan"),
                    "n_mole_matches": int(len(d)),
                    "precision": near / n_in if n_in else float("nan"),
                    "n_inliers": int(n_in),
                    "recall": n_found / n_big if n_big else float("nan"),
                    "n_recall_moles": int(n_big)}
    return out
