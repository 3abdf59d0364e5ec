"""Overlay of a patient model (a triangle mesh, e.g. MRI-derived) on the camera images.

Meshes: PLY (ASCII and binary, either endianness), OBJ and STL (ASCII and binary)
are read by the small numpy loaders here (``load_mesh``); polygons are split into
triangle fans. Units: mm.

Frames: the mesh's vertices are in the *model* frame; the model is placed by
``world_from_model = world_from_anchor @ anchor_from_model``, where the anchor is a
tracked marker or rigid body (``world_from_marker`` / ``world_from_body``) or the
world itself (identity), and ``anchor_from_model`` is the registration. A mesh
exported from 3D Slicer is in RAS: ``model_space="RAS"`` converts its vertices to
LPS (``conventions.points_lps_from_ras``), opticnav's frames being LPS by
convention; the registration then maps LPS model coordinates.

Drawing (``draw_overlay``): the vertices are projected with ``Camera.project``
(lens distortion included; with ``edge_samples > 1`` each edge is sampled, so
straight 3-D edges become the curves the lens makes of them). ``fill`` blends a
semi-transparent colour into the silhouette (the union of all projected
triangles), ``wireframe`` draws the edges, ``both`` does both. A triangle or edge
with a vertex behind the camera (or, for a distorting lens, outside the field of
view where the distortion model folds over) is not drawn.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from opticnav import conventions
from opticnav._checks import as_array
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3

MESH_SUFFIXES = (".ply", ".obj", ".stl")
OVERLAY_MODES = ("fill", "wireframe", "both")
MODEL_SPACES = ("LPS", "RAS")
_SHIFT = 4  # sub-pixel bits for cv2 drawing
_MAX_PX = 1 << 20  # primitives beyond this many pixels are dropped (int32 with shift bits)


# -- meshes ------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: vertices (N, 3) mm and faces (M, 3) vertex indices."""

    vertices_mm: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        v = as_array(self.vertices_mm, (None, 3), "Mesh.vertices_mm").copy()
        f = np.asarray(self.faces)
        if f.size == 0:
            f = np.zeros((0, 3), np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"Mesh.faces: expected (M, 3) integers, got {f.dtype} {f.shape}")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"Mesh.faces: indices must be in [0, {len(v)})")
        if not np.all(np.isfinite(v)):
            raise ValueError("Mesh.vertices_mm: must be finite")
        object.__setattr__(self, "vertices_mm", v)
        object.__setattr__(self, "faces", f.astype(np.int64))

    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) unique undirected edges of the triangles (smaller index first)."""
        return _unique_edges(self.faces, len(self.vertices_mm))

    def transformed(self, b_from_a: Rigid3) -> Mesh:
        return Mesh(b_from_a.apply(self.vertices_mm), self.faces)


def _unique_edges(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    if not len(faces):
        return np.zeros((0, 2), np.int64)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = np.unique(e[:, 0] * np.int64(n_vertices) + e[:, 1])  # 1-D unique: fast
    return np.stack([key // n_vertices, key % n_vertices], axis=1)


def box_mesh(size_mm, *, center_mm=(0.0, 0.0, 0.0)) -> Mesh:
    """An axis-aligned box (8 vertices, 12 outward-facing counter-clockwise triangles)."""
    s = np.broadcast_to(np.asarray(size_mm, dtype=np.float64), (3,)) / 2
    v = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)]) * s
    v += np.asarray(center_mm, dtype=np.float64)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    faces = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return Mesh(v, np.array(faces))


def _fan(polys: list[list[int]]) -> np.ndarray:
    tris = [(p[0], p[k], p[k + 1]) for p in polys for k in range(1, len(p) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_type(name: str, path: Path) -> str:
    if name not in _PLY_TYPES:
        raise InputError(f"unknown PLY property type {name!r}", path=path)
    return _PLY_TYPES[name]


def _read_ply(path: Path, data: bytes) -> Mesh:
    end = re.search(rb"end_header[ \t]*\r?\n", data)
    if not data.startswith(b"ply") or end is None:
        raise InputError("not a PLY file (no 'ply' ... 'end_header')", path=path)
    header = data[:end.start()].decode("ascii", "replace").splitlines()
    body = data[end.end():]
    fmt = None
    elements: list[tuple[str, int, list[tuple]]] = []  # name, count, properties
    for line in header[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format":
            fmt = w[1] if len(w) > 1 else None
        elif w[0] == "element" and len(w) == 3:
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements:
            if w[1] == "list" and len(w) == 5:
                elements[-1][2].append(("list", w[4], _ply_type(w[2], path),
                                        _ply_type(w[3], path)))
            elif len(w) == 3:
                elements[-1][2].append(("scalar", w[2], _ply_type(w[1], path)))
            else:
                raise InputError(f"malformed header line {line!r}", path=path)
        else:
            raise InputError(f"malformed header line {line!r}", path=path)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unknown PLY format {fmt!r}", path=path)
    verts = None
    faces = np.zeros((0, 3), np.int64)
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = []
                for p in props:
                    if p[0] == "scalar":
                        row.append(float(tokens[pos]))
                        pos += 1
                    else:
                        n = int(tokens[pos])
                        row.append([int(t) for t in tokens[pos + 1:pos + 1 + n]])
                        pos += 1 + n
                rows.append(row)
            if pos > len(tokens):
                raise InputError(f"truncated element {name!r}", path=path)
            verts, faces = _ply_element(name, props, rows, verts, faces, path)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        pos = 0
        for name, count, props in elements:
            if all(p[0] == "scalar" for p in props):
                dt = np.dtype([(p[1], order + p[2]) for p in props])
                need = dt.itemsize * count
                if pos + need > len(body):
                    raise InputError(f"truncated element {name!r}", path=path)
                arr = np.frombuffer(body, dt, count, pos)
                pos += need
                if name == "vertex":
                    verts = _ply_vertices(props, arr, path)
                continue
            rows = []
            for _ in range(count):
                row = []
                for p in props:
                    if p[0] == "scalar":
                        dt = np.dtype(order + p[2])
                        row.append(float(np.frombuffer(body, dt, 1, pos)[0]))
                        pos += dt.itemsize
                    else:
                        ct, it = np.dtype(order + p[2]), np.dtype(order + p[3])
                        if pos + ct.itemsize > len(body):
                            raise InputError(f"truncated element {name!r}", path=path)
                        n = int(np.frombuffer(body, ct, 1, pos)[0])
                        pos += ct.itemsize
                        if pos + n * it.itemsize > len(body):
                            raise InputError(f"truncated element {name!r}", path=path)
                        row.append(np.frombuffer(body, it, n, pos).astype(int).tolist())
                        pos += n * it.itemsize
                rows.append(row)
            verts, faces = _ply_element(name, props, rows, verts, faces, path)
    if verts is None:
        raise InputError("no vertex element", path=path)
    return _mesh(verts, faces, path)


def _ply_vertices(props, arr, path: Path) -> np.ndarray:
    names = [p[1] for p in props]
    if not all(c in names for c in "xyz"):
        raise InputError("vertex element without x, y, z properties", path=path)
    if isinstance(arr, np.ndarray) and arr.dtype.names:
        return np.stack([arr[c].astype(np.float64) for c in "xyz"], axis=1)
    a = np.array(arr, dtype=np.float64).reshape(len(arr), len(names))
    return a[:, [names.index(c) for c in "xyz"]]


def _ply_element(name, props, rows, verts, faces, path: Path):
    if name == "vertex":
        if any(p[0] == "list" for p in props):
            raise InputError("list properties in the vertex element", path=path)
        verts = _ply_vertices(props, rows, path)
    elif name == "face":
        k = next((j for j, p in enumerate(props)
                  if p[0] == "list" and p[1] in ("vertex_indices", "vertex_index")), None)
        if k is None:
            raise InputError("face element without a vertex_indices list", path=path)
        faces = _fan([r[k] for r in rows])
    return verts, faces


def _read_obj(path: Path, data: bytes) -> Mesh:
    verts, polys = [], []
    for n, line in enumerate(data.decode("utf-8", "replace").splitlines(), start=1):
        w = line.split()
        if not w:
            continue
        try:
            if w[0] == "v":
                verts.append([float(x) for x in w[1:4]])
            elif w[0] == "f":
                idx = [int(t.split("/")[0]) for t in w[1:]]
                polys.append([i - 1 if i > 0 else len(verts) + i for i in idx])
        except (ValueError, IndexError):
            raise InputError(f"line {n}: malformed {w[0]!r} record", path=path) from None
    if any(len(v) != 3 for v in verts):
        raise InputError("a vertex with fewer than 3 coordinates", path=path)
    return _mesh(np.array(verts, dtype=np.float64).reshape(-1, 3), _fan(polys), path)


def _read_stl(path: Path, data: bytes) -> Mesh:
    if len(data) >= 84:
        n = int(np.frombuffer(data, "<u4", 1, 80)[0])
        if len(data) == 84 + 50 * n:
            dt = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
            tri = np.frombuffer(data, dt, n, 84)["v"].astype(np.float64).reshape(-1, 3)
            return _weld(tri, path)
    text = data.decode("ascii", "replace")
    if not text.lstrip().startswith("solid"):
        raise InputError("not an STL file (neither binary nor ASCII 'solid')", path=path)
    vals = re.findall(r"vertex\s+(\S+)\s+(\S+)\s+(\S+)", text)
    try:
        tri = np.array(vals, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise InputError("malformed vertex line", path=path) from None
    if len(tri) % 3:
        raise InputError("vertex count is not a multiple of 3", path=path)
    return _weld(tri, path)


def _weld(tri_vertices: np.ndarray, path: Path) -> Mesh:
    """STL triangles (3M, 3) -> shared vertices (exactly equal coordinates merged)."""
    v, inv = np.unique(tri_vertices, axis=0, return_inverse=True)
    return _mesh(v, inv.reshape(-1, 3), path)


def _mesh(verts: np.ndarray, faces: np.ndarray, path: Path) -> Mesh:
    if not len(verts):
        raise InputError("mesh has no vertices", path=path)
    try:
        return Mesh(verts, faces)
    except ValueError as e:
        raise InputError(str(e), path=path) from None


def load_mesh(path: str | Path, *, model_space: str = "LPS") -> Mesh:
    """Read a PLY / OBJ / STL triangle mesh (mm); RAS vertices are converted to LPS."""
    path = Path(path)
    if model_space not in MODEL_SPACES:
        raise InputError(f"expected RAS or LPS, got {model_space!r}", field="model-space")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"unknown mesh format {suffix!r} (PLY, OBJ or STL)", path=path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read mesh ({e.strerror})", path=path) from None
    reader = {".ply": _read_ply, ".obj": _read_obj, ".stl": _read_stl}[suffix]
    try:
        mesh = reader(path, data)
    except (ValueError, IndexError, TypeError) as e:
        raise InputError(f"malformed {suffix[1:].upper()} ({e})", path=path) from None
    if model_space == "RAS":
        mesh = Mesh(conventions.points_lps_from_ras(mesh.vertices_mm), mesh.faces)
    return mesh


def write_ply(path: str | Path, mesh: Mesh, *, binary: bool = False) -> None:
    """Write a PLY (ASCII or binary little-endian): float64 x y z, int32 triangle lists."""
    from opticnav.io.atomic import write_bytes

    fmt = "binary_little_endian" if binary else "ascii"
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(mesh.vertices_mm)}\n"
            "property double x\nproperty double y\nproperty double z\n"
            f"element face {len(mesh.faces)}\nproperty list uchar int vertex_indices\n"
            "end_header\n").encode("ascii")
    if binary:
        fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])
        f = np.zeros(len(mesh.faces), fdt)
        f["n"], f["i"] = 3, mesh.faces
        body = mesh.vertices_mm.astype("<f8").tobytes() + f.tobytes()
    else:
        lines = [" ".join(repr(float(x)) for x in v) for v in mesh.vertices_mm]
        lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
        body = ("\n".join(lines) + "\n").encode("ascii")
    write_bytes(path, head + body)


# -- projection and drawing -----------------------------------------------------------------

def _parse_colour(v) -> tuple[int, int, int]:
    try:
        c = tuple(int(x) for x in v)
    except (TypeError, ValueError):
        raise InputError(f"expected three integers b,g,r, got {v!r}", field="colour") from None
    if len(c) != 3 or not all(0 <= x <= 255 for x in c):
        raise InputError(f"expected three integers b,g,r in [0, 255], got {v!r}", field="colour")
    return c  # type: ignore[return-value]


@dataclass(frozen=True)
class OverlayStyle:
    """How the model is drawn (validated). colour_bgr: OpenCV's channel order."""

    mode: str = "fill"
    colour_bgr: tuple[int, int, int] = (0, 200, 255)
    alpha: float = 0.4  # opacity of the fill
    thickness_px: int = 1  # wireframe line width
    antialias: bool = True  # wireframe lines anti-aliased (the fill never is)
    edge_samples: int = 1  # segments per edge (> 1: follow the lens distortion)
    cull_back_faces: bool = False  # wireframe: only edges of front faces (CCW outward)

    def __post_init__(self):
        if self.mode not in OVERLAY_MODES:
            raise InputError(f"unknown overlay mode {self.mode!r}; valid: "
                             f"{', '.join(OVERLAY_MODES)}", field="style")
        object.__setattr__(self, "colour_bgr", _parse_colour(self.colour_bgr))
        if not 0 < self.alpha <= 1:
            raise InputError(f"must be in (0, 1], got {self.alpha!r}", field="alpha")
        if int(self.thickness_px) != self.thickness_px or not 1 <= self.thickness_px <= 50:
            raise InputError("must be an integer in [1, 50]", field="thickness-px")
        if int(self.edge_samples) != self.edge_samples or not 1 <= self.edge_samples <= 64:
            raise InputError("must be an integer in [1, 64]", field="edge-samples")


def _fov_limit(camera: Camera) -> float:
    """Largest normalized radius kept for a distorting lens (1.5 x the image corners')."""
    w, h = camera.width, camera.height
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    xy = camera.normalize(corners)
    r = np.linalg.norm(xy, axis=1)
    return 1.5 * float(np.nanmax(r)) if np.any(np.isfinite(r)) else np.inf


def project_points(camera: Camera, points_world) -> np.ndarray:
    """Camera.project, with NaN for points outside the region where the lens model is
    valid (a distorting lens only; see the module docstring)."""
    px = camera.project(points_world)
    if np.any(camera.dist):
        pc = camera.world_to_cam(points_world)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.linalg.norm(pc[:, :2] / pc[:, 2:3], axis=1)
        px[~(r <= _fov_limit(camera))] = np.nan
    return px


def project_mesh(camera: Camera, mesh: Mesh, world_from_model: Rigid3) -> np.ndarray:
    """(N, 2) raw pixels of the mesh's vertices (NaN where not drawable)."""
    return project_points(camera, world_from_model.apply(mesh.vertices_mm))


def _sampled(camera: Camera, a_world: np.ndarray, b_world: np.ndarray, k: int) -> np.ndarray:
    """(P, k + 1, 2) pixels along the segments a -> b (k sub-segments each)."""
    s = np.linspace(0.0, 1.0, k + 1)
    pts = a_world[:, None] + s[None, :, None] * (b_world - a_world)[:, None]
    return project_points(camera, pts.reshape(-1, 3)).reshape(len(a_world), k + 1, 2)


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * (1 << _SHIFT)).astype(np.int32)


def _drawable(px: np.ndarray) -> np.ndarray:
    """(P,) rows whose points are all finite and within the drawing range."""
    flat = px.reshape(len(px), -1)
    return np.all(np.isfinite(flat), axis=1) & np.all(np.abs(np.nan_to_num(flat)) < _MAX_PX,
                                                       axis=1)


def silhouette_mask(camera: Camera, mesh: Mesh, world_from_model: Rigid3, *,
                    edge_samples: int = 1) -> np.ndarray:
    """uint8 (H, W) mask, 255 inside the union of the projected triangles."""
    mask = np.zeros((camera.height, camera.width), np.uint8)
    if not len(mesh.faces):
        return mask
    X = world_from_model.apply(mesh.vertices_mm)
    f = mesh.faces
    k = int(edge_samples)
    if k == 1:
        polys = project_points(camera, X)[f]  # (M, 3, 2)
    else:
        sides = [_sampled(camera, X[f[:, i]], X[f[:, (i + 1) % 3]], k)[:, :-1] for i in range(3)]
        polys = np.concatenate(sides, axis=1)  # (M, 3k, 2)
    # one fill per triangle: a single fillPoly of overlapping polygons leaves holes (its
    # scan-line rule is even-odd), and the silhouette is their union
    for p in _fixed(polys[_drawable(polys)]):
        if k == 1:
            cv2.fillConvexPoly(mask, p, 255, lineType=cv2.LINE_8, shift=_SHIFT)
        else:  # sampled curved sides: not necessarily convex
            cv2.fillPoly(mask, [p], 255, lineType=cv2.LINE_8, shift=_SHIFT)
    return mask


def _front_faces(camera: Camera, X: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = X[faces[:, 0]], X[faces[:, 1]], X[faces[:, 2]]
    n = np.cross(b - a, c - a)
    return np.einsum("ij,ij->i", n, camera.center_world - (a + b + c) / 3) > 0


def draw_overlay(image: np.ndarray, camera: Camera, mesh: Mesh, world_from_model: Rigid3,
                 style: OverlayStyle = OverlayStyle()) -> np.ndarray:
    """A BGR copy of ``image`` (grey or BGR uint8, the camera's size) with the model drawn."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image: expected uint8 of {camera.width}x{camera.height} for camera "
                         f"{camera.name}, got {img.dtype} {img.shape}")
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    colour = np.array(style.colour_bgr, dtype=np.float64)
    if style.mode in ("fill", "both"):
        inside = silhouette_mask(camera, mesh, world_from_model,
                                 edge_samples=style.edge_samples) > 0
        blend = out[inside].astype(np.float64) * (1 - style.alpha) + colour * style.alpha
        out[inside] = np.clip(np.round(blend), 0, 255).astype(np.uint8)
    if style.mode in ("wireframe", "both") and len(mesh.faces):
        X = world_from_model.apply(mesh.vertices_mm)
        faces = mesh.faces
        if style.cull_back_faces:
            faces = faces[_front_faces(camera, X, faces)]
        edges = (_unique_edges(faces, len(X)) if style.cull_back_faces else mesh.edges)
        if style.edge_samples == 1:  # project each vertex once
            lines = project_points(camera, X)[edges]
        else:
            lines = _sampled(camera, X[edges[:, 0]], X[edges[:, 1]], int(style.edge_samples))
        lines = lines[_drawable(lines)]
        if len(lines):
            cv2.polylines(out, list(_fixed(lines)), False, tuple(int(c) for c in colour),
                          int(style.thickness_px),
                          cv2.LINE_AA if style.antialias else cv2.LINE_8, _SHIFT)
    return out


def place_model(world_from_anchor: Rigid3, anchor_from_model: Rigid3) -> Rigid3:
    """The model's pose: ``world_from_anchor @ anchor_from_model``."""
    return world_from_anchor @ anchor_from_model


def load_registration(path: str | Path, *, invert: bool = False) -> Rigid3:
    """A 4x4 rigid transform from a text file (``anchor_from_model``; ``invert`` if the file
    holds ``model_from_anchor``). A rotation part orthonormal to 1e-4 (a file's rounding) is
    projected onto the nearest rotation; InputError when not a rigid 4x4."""
    path = Path(path)
    try:
        m = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise InputError(f"not a text 4x4 matrix ({e})", path=path) from None
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise InputError(f"expected a finite 4x4 matrix, got shape {m.shape}", path=path)
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise InputError("not a rigid transform (last row must be 0 0 0 1)", path=path)
    R = m[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-4 or np.linalg.det(R) < 0:
        raise InputError(f"not a rigid transform (rotation part: max |R^T R - I| = {err:.1e}, "
                         f"det = {np.linalg.det(R):.3f})", path=path)
    U, _, Vt = np.linalg.svd(R)  # rounding of a written file: nearest rotation
    T = Rigid3(U @ Vt, m[:3, 3])
    return T.inverse() if invert else T
