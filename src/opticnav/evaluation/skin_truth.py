"""Skin features scored against a skin phantom's ground truth (``opticnav.phantom.skin``).

Per detector and frame, from the inlier matches of each camera pair (their 3-D points and
their RAW pixels in both cameras, as in ``features.csv`` or ``PairResult``):

* **per-mole RMS** (mm): in each camera pair, the inlier nearest to each true feature
  centre (``gt/skin_features.csv``) seen by both cameras, within ``match_mm`` (1 mm); the
  RMS of those distances over all pairs (``n`` of them);
* **precision**: the share of inliers within ``surface_mm`` (0.25 mm) of the true surface
  (``gt/surface.json``);
* **recall**: the share of features of ``min_diameter_mm`` (1.5 mm) or more, seen by >= 2
  cameras, with an inlier within ``match_mm`` in some pair that sees them; moles and pigment
  spots alike (the faint spots are the hardest);
* **mole-only figures** (``rms_moles_mm``, ``recall_moles``): the same restricted to the rows
  of ``kind`` ``mole`` (the issues' acceptance counts "moles >= 1.5 mm"); NaN when the
  ground truth has no ``kind`` column;
* **off features**: inliers farther than ``match_mm`` from every true feature (skin
  texture, pores, freckles, iodine brush streaks, ... that became features);
* **on distractors**: those of them whose pixel in either camera is flagged in
  ``gt/masks`` as a highlight, hair or blood (``DISTRACTOR_BITS``). Zero when the phantom
  has no masks (ideal conditions without an occluder). Iodine is not among the bits: it
  paints most of the patch (85 % in ``realistic``), so its flag says nothing about a
  feature; its streaks show in ``off features``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from opticnav.io.tables import read_table
from opticnav.phantom.skin import MASK_BITS

__all__ = ["DISTRACTOR_BITS", "InlierSet", "SkinScore", "inliers_of_table", "load_truth",
           "inliers_of_result", "score_skin", "surface_distance_mm"]

#: gt/masks bits of marks that are not features
DISTRACTOR_BITS = MASK_BITS["highlight"] | MASK_BITS["hair"] | MASK_BITS["blood"]


@dataclass(frozen=True)
class InlierSet:
    """One camera pair's inliers: points (N, 3) mm world, px_a, px_b (N, 2) RAW pixels."""

    cam_a: str
    cam_b: str
    points: np.ndarray
    px_a: np.ndarray
    px_b: np.ndarray


@dataclass(frozen=True)
class SkinScore:
    rms_mm: float
    n: int
    precision: float
    recall: float
    n_inliers: int
    n_off_features: int
    n_on_distractors: int
    rms_moles_mm: float = float("nan")
    n_moles: int = 0
    recall_moles: float = float("nan")

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def inliers_of_table(table, detector: str, frame: int = 0) -> list[InlierSet]:
    """The inliers of ``detector`` in ``frame`` of a ``FeatureTable`` (features.csv)."""
    out = []
    sel = (table.detector == detector) & (table.frame == frame) & table.inlier
    for pair in sorted(set(table.pair[sel])):
        k = sel & (table.pair == pair)
        a, b = pair.split("|")
        out.append(InlierSet(a, b, table.xyz_mm[k], table.px_a[k], table.px_b[k]))
    return out


def inliers_of_result(detector_result) -> list[InlierSet]:
    """The inliers of a ``DetectorResult`` (``process_frame``)."""
    return [InlierSet(p.cam_a, p.cam_b, p.points[p.inlier], p.px_a[p.inlier],
                      p.px_b[p.inlier]) for p in detector_result.pairs]


def load_truth(root: str | Path, frame: int = 0):
    """(xyz (N, 3) mm, diameter_mm (N,), visible: list of camera-name sets, surface.json
    frame) of the features to find in ``frame``."""
    root = Path(root)
    t = read_table(root / "gt" / "skin_features.csv",
                   required=("frame", "x_mm", "y_mm", "z_mm", "diameter_mm", "visible"),
                   numeric=("frame", "x_mm", "y_mm", "z_mm", "diameter_mm"))
    k = t["frame"] == frame
    xyz = np.column_stack([t["x_mm"][k], t["y_mm"][k], t["z_mm"][k]])
    diam = t["diameter_mm"][k]
    vis = [set(v.split("|")) if v else set() for v in t["visible"][k]]
    surf = json.loads((root / "gt" / "surface.json").read_text())["frames"][frame]
    return xyz.reshape(-1, 3), diam, vis, surf


def truth_kinds(root: str | Path, frame: int = 0) -> np.ndarray | None:
    """The ``kind`` (mole, spot) of each row of ``load_truth``, or None without the column."""
    t = read_table(Path(root) / "gt" / "skin_features.csv", required=("frame",),
                   numeric=("frame",))
    if "kind" not in t:
        return None
    return np.asarray(t["kind"])[t["frame"] == frame].astype(str)


def surface_distance_mm(surf: dict, p: np.ndarray) -> np.ndarray:
    """Distance (mm) of points to the phantom's true surface (a surface.json frame)."""
    if surf["type"] == "plane":
        n = np.asarray(surf["normal"], float)
        n = n / np.linalg.norm(n)
        return np.abs((p - np.asarray(surf["point_mm"])) @ n)
    a = np.asarray(surf["axis_point_mm"], float)
    u = np.asarray(surf["axis_dir"], float)
    u = u / np.linalg.norm(u)
    v = p - a
    v = v - (v @ u)[:, None] * u
    return np.abs(np.linalg.norm(v, axis=1) - surf["radius_mm"])


def _flagged(mask: np.ndarray | None, px: np.ndarray) -> np.ndarray:
    if mask is None or len(px) == 0:
        return np.zeros(len(px), bool)
    ij = np.rint(px).astype(np.int64)
    h, w = mask.shape
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    out = np.zeros(len(px), bool)
    out[ok] = (mask[ij[ok, 1], ij[ok, 0]] & DISTRACTOR_BITS) != 0
    return out


def score_skin(root: str | Path, inliers: Iterable[InlierSet], *, frame: int = 0,
               match_mm: float = 1.0, surface_mm: float = 0.25,
               min_diameter_mm: float = 1.5) -> SkinScore:
    """Score one detector's inliers of ``frame`` against the phantom at ``root``."""
    root = Path(root)
    xyz, diam, vis, surf = load_truth(root, frame)
    tree = cKDTree(xyz) if len(xyz) else None
    masks: dict[str, np.ndarray | None] = {}

    def mask(cam: str):
        if cam not in masks:
            p = root / "gt" / "masks" / f"{frame:06d}" / f"{cam}.png"
            masks[cam] = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.exists() else None
        return masks[cam]

    kinds = truth_kinds(root, frame)
    mole = (kinds == "mole") if kinds is not None else np.zeros(len(xyz), bool)
    dists, mole_d, pts, found, n_off, n_dis = [], [], [], np.zeros(len(xyz), bool), 0, 0
    for s in inliers:
        p = np.asarray(s.points, float).reshape(-1, 3)
        if len(p) == 0 or tree is None:
            pts.append(p)
            continue
        pts.append(p)
        d, _ = cKDTree(p).query(xyz)
        ok = np.array([s.cam_a in v and s.cam_b in v for v in vis]) & (d <= match_mm)
        dists.append(d[ok])
        mole_d.append(d[ok & mole])
        found |= ok
        far = tree.query(p)[0] > match_mm
        n_off += int(far.sum())
        n_dis += int(np.sum(far & (_flagged(mask(s.cam_a), s.px_a)
                                   | _flagged(mask(s.cam_b), s.px_b))))
    d = np.concatenate(dists) if dists else np.zeros(0)
    p = np.concatenate(pts) if pts else np.zeros((0, 3))
    big = (diam >= min_diameter_mm) & np.array([len(v) >= 2 for v in vis], bool)
    dm = np.concatenate(mole_d) if mole_d else np.zeros(0)
    big_moles = big & mole
    return SkinScore(
        rms_mm=float(np.sqrt(np.mean(d ** 2))) if len(d) else float("nan"), n=len(d),
        precision=float(np.mean(surface_distance_mm(surf, p) <= surface_mm))
        if len(p) else float("nan"),
        recall=float(found[big].mean()) if big.any() else float("nan"),
        n_inliers=len(p), n_off_features=n_off, n_on_distractors=n_dis,
        rms_moles_mm=float(np.sqrt(np.mean(dm ** 2))) if len(dm) else float("nan"),
        n_moles=len(dm),
        recall_moles=float(found[big_moles].mean()) if big_moles.any() else float("nan"))
