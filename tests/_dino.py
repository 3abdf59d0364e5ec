"""The Middlebury dinoSparseRing views as opticnav captures (real calibrated images).

Shared by the matching tests and ``benchmarks/bench_matching.py``. The data set's README
(``../shared/data/middlebury_multiview_dinoSparseRing``) fixes the conversion: per view
``x = K [R | t] X`` with X in metres, so in a rig t goes in mm (x 1000) and R as is
(world-to-camera). The published rotations carry rounding (|R^T R - I| ~ 1e-6), which
``Rigid3`` rejects; they are projected to the nearest rotation here (the rig reader's own
tolerance is another branch's work). The object's tight bounding box (mm) bounds every
correct match.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from _data import SHARED_DATA

DINO = SHARED_DATA / "middlebury_multiview_dinoSparseRing"
#: the README's tight bounding box of the dino, in mm (world frame)
BOX_MM = (np.array([-0.061897, -0.018874, -0.057845]) * 1000.0,
          np.array([0.010897, 0.068227, 0.015495]) * 1000.0)
N_VIEWS = 16


def views() -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """View number (1-based, as the file names) -> (K, R, t_mm)."""
    from opticnav.geometry.rotation import project_to_rotation

    out = {}
    lines = (DINO / "dinoSR_par.txt").read_text().split("\n")
    for line in lines[1:1 + int(lines[0])]:
        f = line.split()
        v = np.array([float(x) for x in f[1:]])
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21] * 1000.0
        out[int(f[0][6:10])] = (K, project_to_rotation(R), t)
    return out


def rig(numbers):
    """A ``Rig`` of the given views, cameras named ``v03`` etc."""
    from opticnav.geometry.camera import Camera
    from opticnav.geometry.rig import Rig
    from opticnav.geometry.rigid import Rigid3

    vs = views()
    return Rig(tuple(Camera(f"v{n:02d}", 640, 480, vs[n][0], np.zeros(5),
                            Rigid3(vs[n][1], vs[n][2])) for n in numbers))


def images(numbers) -> dict[str, np.ndarray]:
    """Grey images of the views, by camera name."""
    return {f"v{n:02d}": cv2.imread(str(DINO / f"dinoSR{n:04d}.png"), cv2.IMREAD_GRAYSCALE)
            for n in numbers}


def write_capture(out: Path, numbers) -> Path:
    """A capture folder (rig.yaml, frames/000000/vNN.png) of the views; returns it."""
    from opticnav.geometry.rig import save_rig

    out = Path(out)
    (out / "frames" / "000000").mkdir(parents=True)
    save_rig(rig(numbers), out / "rig.yaml")
    for name, img in images(numbers).items():
        cv2.imwrite(str(out / "frames" / "000000" / f"{name}.png"), img)
    return out


def triples() -> list[tuple[int, int, int]]:
    """Every triple of neighbouring views on the ring (16 of them, wrapping 16 -> 1)."""
    return [tuple((i + k) % N_VIEWS + 1 for k in range(3)) for i in range(N_VIEWS)]


def inside_box(points_mm, *, margin_mm: float = 0.0) -> np.ndarray:
    """True for points inside the dino's bounding box (widened by ``margin_mm``)."""
    p = np.asarray(points_mm, np.float64).reshape(-1, 3)
    lo, hi = BOX_MM
    return np.all((p >= lo - margin_mm) & (p <= hi + margin_mm), axis=1)


def _silhouettes():
    """View number -> conservative silhouette mask, by the README's own recipe (threshold
    at 0.19, dilate by 10 px, erode by 7 px), for the views listed as good for it."""
    names = (DINO / "dinoSR_good_silhouette_images.txt").read_text().split()
    disc = {r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            for r in (7, 10)}
    out = {}
    for name in names:
        img = cv2.imread(str(DINO / name), cv2.IMREAD_GRAYSCALE)
        m = (img > 0.19 * 255).astype(np.uint8)
        out[int(name[6:10])] = cv2.erode(cv2.dilate(m, disc[10]), disc[7]) > 0
    return out


_SIL: dict = {}


def inside_hull(points_mm, *, tolerance_px: float = 2.0) -> np.ndarray:
    """True for points inside the visual hull: in every good view where they project into
    the image, they project onto the object's silhouette or within ``tolerance_px`` of it.
    A stricter test than the box (a wrong match can still land inside the box)."""
    if not _SIL:
        for n, sil in _silhouettes().items():
            _SIL[n] = cv2.distanceTransform((~sil).astype(np.uint8), cv2.DIST_L2, 5)
    p = np.asarray(points_mm, np.float64).reshape(-1, 3)
    ok = np.ones(len(p), bool)
    vs = views()
    for n, dist in _SIL.items():
        K, R, t = vs[n]
        x = (p @ R.T + t) @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            ui, vi = np.rint(x[:, 0] / x[:, 2]), np.rint(x[:, 1] / x[:, 2])
        inimg = (x[:, 2] > 0) & (ui >= 0) & (ui < 640) & (vi >= 0) & (vi < 480)
        d = np.zeros(len(p))
        d[inimg] = dist[vi[inimg].astype(int), ui[inimg].astype(int)]
        ok &= d <= tolerance_px
    return ok
