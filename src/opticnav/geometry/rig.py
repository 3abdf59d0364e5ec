"""A rig of named cameras, its pairs, and ``rig.yaml`` (OpenCV FileStorage) I/O.

The file format is fixed by ``shared/capture-format.md``: ``units: mm`` and a
sequence ``cameras`` of maps with ``name, width, height, K (3x3), dist (1x5), R
(3x3), t (3x1)``; R and t are ``cam_from_world``.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError, InputWarning
from opticnav.geometry.camera import NAME_RE, Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import ROTATION_TOL, rotation_from_printed
from opticnav.io.atomic import atomic_path
from opticnav.io.filestorage import read_storage


@dataclass(frozen=True)
class Rig:
    """Named cameras sharing one world frame."""

    cameras: tuple[Camera, ...]

    def __post_init__(self):
        cams = tuple(self.cameras)
        if not cams:
            raise ValueError("Rig.cameras: a rig needs at least one camera")
        names = [c.name for c in cams]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"Rig.cameras: duplicate camera names {sorted(dup)}")
        object.__setattr__(self, "cameras", cams)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera named {name!r} in the rig (has {self.names})")

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def pairs(self) -> list[tuple[str, str]]:
        """Every unordered pair (N(N-1)/2), in rig order."""
        return list(itertools.combinations(self.names, 2))

    def b_from_a(self, a: str, b: str) -> Rigid3:
        """Relative pose: camera b's frame from camera a's frame."""
        return self[b].cam_from_world @ self[a].cam_from_world.inverse()

    def baseline_mm(self, a: str, b: str) -> float:
        return float(np.linalg.norm(self[a].center_world - self[b].center_world))

    def convergence_deg(self, a: str, b: str) -> float:
        """Angle between the two optical axes, degrees (for display only)."""
        za = self[a].cam_from_world.R[2]
        zb = self[b].cam_from_world.R[2]
        return float(np.degrees(np.arccos(np.clip(za @ zb, -1, 1))))


# -- rig.yaml -----------------------------------------------------------------

_MAX_SIZE_PX = 2**31 - 1  # OpenCV's image sizes are C ints


def load_rig(path: str | Path) -> Rig:
    """Read ``rig.yaml``; ``InputError`` naming the file, camera and field on any problem.

    Rotations are read as printed values (``rotation_from_printed``): one that deviates
    from a rotation by rounding only (max |R^T R - I| <= ``PRINTED_ROTATION_TOL``) is
    projected to the nearest rotation; where the deviation exceeds what ``Rigid3``
    accepts (``ROTATION_TOL``), one ``InputWarning`` per load names the file and the
    cameras. A reflection or a larger deviation is an ``InputError``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("rig file not found", path=path)
    root = read_storage(path)
    units = root.get("units")
    if not units.missing:
        if not units.node.isString():
            raise units.error("units must be the string 'mm'")
        text = units.string()
        if text != "mm":
            raise units.error(f"units must be 'mm', got {text[:40]!r}")
    seq = root.get("cameras")
    if not seq.is_seq or seq.node.size() == 0:
        raise seq.error("missing or empty sequence")
    cams = []
    projected: list[tuple[str, float, float]] = []  # (field, deviation, largest change)
    for node in seq.items():
        if not node.is_map:
            raise node.error("expected a map (name, width, height, K, dist, R, t)")
        name = node.get("name").string()
        if not NAME_RE.match(name):
            raise node.get("name").error(f"camera name {name[:40]!r} must match "
                                         "[A-Za-z0-9_-]+")
        where = f"cameras[{name}]"
        w = node.get("width", field=f"{where}.width").integer(lo=1, hi=_MAX_SIZE_PX)
        h = node.get("height", field=f"{where}.height").integer(lo=1, hi=_MAX_SIZE_PX)
        K = node.get("K", field=f"{where}.K").matrix((3, 3))
        dist = node.get("dist", field=f"{where}.dist").matrix((1, 5)).ravel()
        R_node = node.get("R", field=f"{where}.R")
        R_file = R_node.matrix((3, 3))
        t = node.get("t", field=f"{where}.t").matrix((3, 1)).ravel()
        try:
            R, deviation = rotation_from_printed(R_file, f"{where}.R")
        except ValueError as e:
            raise R_node.error(str(e).removeprefix(f"{where}.R: ")) from None
        if deviation > ROTATION_TOL:  # smaller projections are not worth a word
            projected.append((R_node.field, deviation, float(np.abs(R - R_file).max())))
        try:
            cams.append(Camera(name, w, h, K, dist, Rigid3(R, t)))
        except ValueError as e:
            raise InputError(str(e), path=path, field=f"{where}.K") from None
    try:
        rig = Rig(tuple(cams))
    except ValueError as e:
        raise InputError(str(e), path=path, field="cameras") from None
    if projected:
        fields = ", ".join(f for f, _, _ in projected[:3])
        if len(projected) > 3:
            fields += f" and {len(projected) - 3} more (of {len(cams)} cameras)"
        dev = max(d for _, d, _ in projected)
        change = max(c for _, _, c in projected)
        warnings.warn(InputWarning(
            f"{path}: {fields}: not exactly orthonormal (max |R^T R - I| = {dev:.1e}, "
            f"rounding of printed values); projected to the nearest rotation (entries "
            f"changed by at most {change:.1e})"), stacklevel=2)
    return rig


def save_rig(rig: Rig, path: str | Path) -> None:
    """Write ``rig.yaml`` atomically, readable by ``cv2.FileStorage``."""
    path = Path(path)
    with atomic_path(path.with_suffix(".yaml") if path.suffix not in (".yaml", ".yml")
                     else path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("units", "mm")
        fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
        for c in rig.cameras:
            fs.startWriteStruct("", cv2.FILE_NODE_MAP)
            fs.write("name", c.name)
            fs.write("width", int(c.width))
            fs.write("height", int(c.height))
            fs.write("K", c.K)
            fs.write("dist", c.dist.reshape(1, 5))
            fs.write("R", c.cam_from_world.R)
            fs.write("t", c.cam_from_world.t.reshape(3, 1))
            fs.endWriteStruct()
        fs.endWriteStruct()
        fs.release()
        # The contract's header is OpenCV 4's "%YAML:1.0"; OpenCV 5 writes "%YAML 1.2" and
        # reads both, so write the contract's for older readers.
        text = tmp.read_text(encoding="utf-8")
        if text.startswith("%YAML"):
            text = "%YAML:1.0" + text[text.index("\n"):]
        tmp.write_text(text, encoding="utf-8")
