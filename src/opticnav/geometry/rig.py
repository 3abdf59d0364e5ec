"""A rig of named cameras, its pairs, and ``rig.yaml`` (OpenCV FileStorage) I/O.

The file format is fixed by ``shared/capture-format.md``: ``units: mm`` and a
sequence ``cameras`` of maps with ``name, width, height, K (3x3), dist (1x5), R
(3x3), t (3x1)``; R and t are ``cam_from_world``. Optional per camera:
``line_time_us``, the rolling shutter's row time (row r of a frame is exposed r x
line_time_us after row 0; 0 or absent: a global shutter), held by the rig as
``Rig.line_times_us`` and written only where it is not 0.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from opticnav.errors import InputError
from opticnav.geometry.camera import NAME_RE, Camera
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import atomic_path


@dataclass(frozen=True)
class Rig:
    """Named cameras sharing one world frame, and their rolling shutters' row times
    (``line_times_us``: camera name -> us per row; a camera not in it, or at 0, has a
    global shutter)."""

    cameras: tuple[Camera, ...]
    line_times_us: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self):
        cams = tuple(self.cameras)
        if not cams:
            raise ValueError("Rig.cameras: a rig needs at least one camera")
        names = [c.name for c in cams]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"Rig.cameras: duplicate camera names {sorted(dup)}")
        object.__setattr__(self, "cameras", cams)
        lt = {}
        for n, v in dict(self.line_times_us).items():
            if n not in names:
                raise ValueError(f"Rig.line_times_us: no camera named {n!r} in the rig")
            if isinstance(v, bool) or not isinstance(v, int | float) \
                    or not math.isfinite(v) or v < 0:
                raise ValueError(f"Rig.line_times_us[{n}]: a finite number >= 0, got {v!r}")
            if v > 0:
                lt[n] = float(v)
        object.__setattr__(self, "line_times_us", lt)

    def line_time_us(self, name: str) -> float:
        """Row time (us) of camera ``name``'s rolling shutter; 0 for a global shutter."""
        self[name]
        return self.line_times_us.get(name, 0.0)

    def with_line_times(self, line_times_us: Mapping[str, float]) -> Rig:
        """The same cameras with these row times (us; the cameras not named keep theirs)."""
        return Rig(self.cameras, {**self.line_times_us, **dict(line_times_us)})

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

def _mat(node, shape, path, field):
    if node.empty() or not node.isMap():
        raise InputError("missing or not an !!opencv-matrix", path=path, field=field)
    m = node.mat()
    if m is None:
        raise InputError("not a matrix", path=path, field=field)
    m = np.asarray(m, dtype=np.float64)
    if m.size != int(np.prod(shape)):
        raise InputError(f"expected {shape[0]}x{shape[1]} values, got {m.shape}",
                         path=path, field=field)
    m = m.reshape(shape)
    if not np.all(np.isfinite(m)):
        raise InputError("contains NaN or infinite values", path=path, field=field)
    return m


def _int(node, path, field):
    if node.empty() or not node.isInt():
        if node.isReal() and float(node.real()).is_integer():
            return int(node.real())
        raise InputError("missing or not an integer", path=path, field=field)
    return int(node.real())


def _line_time(node, path, field) -> float:
    """The optional ``line_time_us`` (us per row, finite, >= 0); 0 when absent."""
    if node.empty():
        return 0.0
    if not (node.isReal() or node.isInt()):
        raise InputError("expected a number (us per image row)", path=path, field=field)
    v = float(node.real())
    if not math.isfinite(v) or v < 0:
        raise InputError(f"must be a finite number >= 0 (us per image row), got {v!r}",
                         path=path, field=field)
    return v


def load_rig(path: str | Path) -> Rig:
    """Read ``rig.yaml``; ``InputError`` naming the file, camera and field on any problem."""
    path = Path(path)
    if not path.is_file():
        raise InputError("rig file not found", path=path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        # OpenCV 5's binding raises SystemError (caused by cv2.error) on a parse failure
        err = getattr(e, "err", None) or getattr(e.__cause__, "err", None) or str(e)
        raise InputError(f"not a readable OpenCV YAML file ({err})", path=path) from None
    if not fs.isOpened():
        raise InputError("not a readable OpenCV YAML file", path=path)
    try:
        units = fs.getNode("units")
        if not units.empty() and units.string() != "mm":
            raise InputError(f"units must be 'mm', got {units.string()!r}", path=path,
                             field="units")
        seq = fs.getNode("cameras")
        if seq.empty() or not seq.isSeq() or seq.size() == 0:
            raise InputError("missing or empty sequence", path=path, field="cameras")
        cams = []
        line_times: dict[str, float] = {}
        for i in range(seq.size()):
            node = seq.at(i)
            nn = node.getNode("name")
            if nn.empty() or not nn.isString():
                raise InputError("missing or not a string", path=path, field=f"cameras[{i}].name")
            name = nn.string()
            if not NAME_RE.match(name):
                raise InputError(f"camera name {name!r} must match [A-Za-z0-9_-]+", path=path,
                                 field=f"cameras[{i}].name")
            where = f"cameras[{name}]"
            w = _int(node.getNode("width"), path, f"{where}.width")
            h = _int(node.getNode("height"), path, f"{where}.height")
            if w <= 0 or h <= 0:
                raise InputError("image size must be positive", path=path,
                                 field=f"{where}.width/height")
            K = _mat(node.getNode("K"), (3, 3), path, f"{where}.K")
            dist = _mat(node.getNode("dist"), (1, 5), path, f"{where}.dist").ravel()
            R = _mat(node.getNode("R"), (3, 3), path, f"{where}.R")
            t = _mat(node.getNode("t"), (3, 1), path, f"{where}.t").ravel()
            try:
                pose = Rigid3(R, t)
            except ValueError as e:
                raise InputError(str(e), path=path, field=f"{where}.R") from None
            try:
                cams.append(Camera(name, w, h, K, dist, pose))
            except ValueError as e:
                raise InputError(str(e), path=path, field=f"{where}.K") from None
            lt = _line_time(node.getNode("line_time_us"), path, f"{where}.line_time_us")
            if lt:
                line_times[name] = lt
        try:
            return Rig(tuple(cams), line_times)
        except ValueError as e:
            raise InputError(str(e), path=path, field="cameras") from None
    finally:
        fs.release()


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
            if rig.line_time_us(c.name):
                fs.write("line_time_us", float(rig.line_time_us(c.name)))
            fs.endWriteStruct()
        fs.endWriteStruct()
        fs.release()
        # The contract's header is OpenCV 4's "%YAML:1.0"; OpenCV 5 writes "%YAML 1.2" and
        # reads both, so write the contract's for older readers.
        text = tmp.read_text(encoding="utf-8")
        if text.startswith("%YAML"):
            text = "%YAML:1.0" + text[text.index("\n"):]
        tmp.write_text(text, encoding="utf-8")
