"""Scene of the markers phantom: a moving planar object (an ArUco card or a board) before a
textured backdrop, shaded per ray, with exposure time (motion blur) and rolling shutter.

Textures are looked up per ray in the object's own coordinates (mm), so every edge is
exact and the renderer's supersampling antialiases it:

* ``MarkerCard``: the exact ArUco bit grid of ``cv2.aruco`` (``generateImageMarker`` at
  one pixel per cell, black border included), a white paper quiet zone and a card
  (backing) around it. Marker axes are OpenCV's ArUco: x right, y up on the printed
  face, z out of the face; the marker's corners TL, TR, BR, BL are (-L/2, L/2, 0),
  (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0).
* ``Backdrop``: a static plane (a wall) with a smooth shading pattern and clutter
  discs. In a colour scene the clutter is coloured with the same brightness as the
  card but other hues, so that a grey threshold cannot separate card from clutter
  and colour-space (RGB/HSV/HLS) thresholds matter.

Radiances are BGR (OpenCV's channel order); a grey scene returns OpenCV's luminance
``0.114 B + 0.587 G + 0.299 R``. Lighting is Lambertian (ambient plus one distant
light, two-sided); there are no shadows.

Time: a camera exposes image row ``r`` of a frame over
``[start_s + r * line_s, start_s + r * line_s + exposure_s]`` (``Exposure``); the
radiance of a ray is the mean over ``samples`` stratified instants of that interval
(motion blur), each instant with the object's pose at that time (rolling shutter when
``line_s > 0``).

Rendering is windowed and exact: the static backdrop is rendered once per camera
(``render_radiance`` of the lead's renderer) and, per image, only the pixels whose
sub-pixel rays can hit the object during the exposure are ray cast again, through a
window camera that has the same rays (principal point shifted). ``sensor`` then makes
the 8-bit image of the whole frame.
"""

from __future__ import annotations

import colorsys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from opticnav.geometry.camera import Camera
from opticnav.phantom.render import SensorOptions, render_radiance, sensor
from opticnav.phantom.surfaces import Plane

BGR_TO_GREY = np.array([0.114, 0.587, 0.299])


# -- ArUco -----------------------------------------------------------------------------

def aruco_dictionary(name: str):
    """``cv2.aruco`` predefined dictionary by name (``DICT_4X4_50`` ...); ValueError if unknown."""
    if not (isinstance(name, str) and name.startswith("DICT_")
            and isinstance(getattr(cv2.aruco, name, None), int)):
        raise ValueError(f"dictionary: unknown cv2.aruco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """(n+2, n+2) bool cell grid of a marker, True = white, row 0 at the top (y = +L/2).

    Taken from ``generateImageMarker`` at one pixel per cell with a one-cell black border,
    i.e. exactly OpenCV's bits.
    """
    d = aruco_dictionary(dictionary)
    n_dict = d.bytesList.shape[0]
    if int(marker_id) != marker_id or not 0 <= marker_id < n_dict:
        raise ValueError(f"marker_id: must be an integer in [0, {n_dict}) for {dictionary}")
    n = d.markerSize + 2
    img = d.generateImageMarker(int(marker_id), n, borderBits=1)
    return np.asarray(img) > 127


@dataclass(frozen=True)
class MarkerCard:
    """An ArUco marker printed on white paper with a quiet zone, glued on a card.

    Local frame: the marker's (x right, y up, z out of the printed face), origin at its
    centre; mm.
    """

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    marker_mm: float = 30.0
    quiet_cells: float = 2.0  # white paper beyond the black border, in marker cells
    card_margin_mm: float = 8.0  # card visible around the paper
    ink_bgr: tuple[float, float, float] = (0.05, 0.05, 0.055)
    paper_bgr: tuple[float, float, float] = (0.86, 0.88, 0.88)
    card_bgr: tuple[float, float, float] = (0.30, 0.30, 0.30)
    cells: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (np.isfinite(self.marker_mm) and self.marker_mm > 0):
            raise ValueError("MarkerCard.marker_mm: must be > 0")
        if not self.quiet_cells >= 0 or not self.card_margin_mm >= 0:
            raise ValueError("MarkerCard.quiet_cells/card_margin_mm: must be >= 0")
        object.__setattr__(self, "cells", marker_cells(self.dictionary, self.marker_id))

    @property
    def cell_mm(self) -> float:
        return self.marker_mm / self.cells.shape[0]

    @property
    def paper_half_mm(self) -> float:
        return self.marker_mm / 2 + self.quiet_cells * self.cell_mm

    @property
    def half_extent_mm(self) -> tuple[float, float]:
        h = self.paper_half_mm + self.card_margin_mm
        return (h, h)

    def corners_mm(self) -> np.ndarray:
        """(4, 3) marker corners TL, TR, BR, BL in the marker frame (OpenCV's ArUco order)."""
        h = self.marker_mm / 2
        return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], float)

    def outline_xy(self) -> np.ndarray:
        hx, hy = self.half_extent_mm
        return np.array([[-hx, hy], [hx, hy], [hx, -hy], [-hx, -hy]], float)

    def albedo(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """BGR albedo (M, 3) at local points (M, 2) and (M,) bool: on the card."""
        x, y = xy[:, 0], xy[:, 1]
        hx, hy = self.half_extent_mm
        with np.errstate(invalid="ignore"):
            on_card = (np.abs(x) <= hx) & (np.abs(y) <= hy)
            on_paper = (np.abs(x) <= self.paper_half_mm) & (np.abs(y) <= self.paper_half_mm)
            n = self.cells.shape[0]
            half = self.marker_mm / 2
            col = np.floor((x + half) / self.cell_mm)
            row = np.floor((half - y) / self.cell_mm)
            in_marker = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        white = np.ones(len(xy), bool)
        ci = np.where(in_marker, col, 0).astype(np.intp)
        ri = np.where(in_marker, row, 0).astype(np.intp)
        white[in_marker] = self.cells[ri[in_marker], ci[in_marker]]
        out = np.empty((len(xy), 3))
        out[:] = self.card_bgr
        out[on_paper] = self.paper_bgr
        out[on_paper & ~white] = self.ink_bgr
        return out, on_card


# -- backdrop and light ----------------------------------------------------------------

@dataclass(frozen=True)
class Backdrop:
    """A static textured plane: smooth shading waves and clutter discs (uv in mm)."""

    plane: Plane
    base_bgr: tuple[float, float, float]
    waves: np.ndarray  # (K, 4): amplitude, k_u (rad/mm), k_v (rad/mm), phase
    disc_uv_mm: np.ndarray  # (D, 2)
    disc_radius_mm: np.ndarray  # (D,)
    disc_bgr: np.ndarray  # (D, 3)

    @staticmethod
    def random(rng: np.random.Generator, *, depth_mm: float, colour: bool,
               card_bgr: tuple[float, float, float], n_discs: int = 48) -> Backdrop:
        """A wall at ``depth_mm`` (world z) facing the cameras, with clutter.

        In a colour scene the clutter has the card's brightness (HSV value) and other
        hues (at least 60 degrees away), so only colour separates card from clutter.
        """
        plane = Plane(np.array([60.0, 0.0, depth_mm]), np.array([0.0, 0.0, -1.0]),
                      u_axis=np.array([1.0, 0.0, 0.0]))
        waves = np.column_stack([
            rng.uniform(0.03, 0.08, 4),
            rng.uniform(-1, 1, 4) * 2 * np.pi / rng.uniform(80, 400, 4),
            rng.uniform(-1, 1, 4) * 2 * np.pi / rng.uniform(80, 400, 4),
            rng.uniform(0, 2 * np.pi, 4)])
        half_u = 1.1 * depth_mm * 0.75
        half_v = 1.1 * depth_mm * 0.45
        uv = np.column_stack([rng.uniform(-half_u, half_u, n_discs),
                              rng.uniform(-half_v, half_v, n_discs)])
        radius = rng.uniform(10.0, 45.0, n_discs)
        if colour:
            card_h, _, card_v = colorsys.rgb_to_hsv(card_bgr[2], card_bgr[1], card_bgr[0])
            cols = []
            for _ in range(n_discs):
                h = (card_h + rng.uniform(60, 300) / 360.0) % 1.0
                v = float(np.clip(card_v * rng.uniform(0.85, 1.15), 0.05, 0.95))
                r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(0.5, 0.95), v)
                cols.append((b, g, r))
            bgr = np.array(cols)
            base = (0.50, 0.52, 0.55)
        else:
            bgr = np.repeat(rng.uniform(0.12, 0.85, n_discs)[:, None], 3, axis=1)
            base = (0.5, 0.5, 0.5)
        return Backdrop(plane, base, waves, uv, radius, bgr)

    def intersect(self, origin, dirs) -> np.ndarray:
        return self.plane.intersect(origin, dirs)

    def albedo(self, points: np.ndarray) -> np.ndarray:
        uv = self.plane.uv(points)
        shade = np.ones(len(uv))
        for a, ku, kv, ph in self.waves:
            shade += a * np.sin(ku * uv[:, 0] + kv * uv[:, 1] + ph)
        out = np.empty((len(uv), 3))
        out[:] = self.base_bgr
        if len(uv):
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            c, r = self.disc_uv_mm, self.disc_radius_mm
            near = np.all((c + r[:, None] >= lo) & (c - r[:, None] <= hi), axis=1)
            for k in np.flatnonzero(near):  # later discs lie on top of earlier ones
                m = (uv[:, 0] - c[k, 0]) ** 2 + (uv[:, 1] - c[k, 1]) ** 2 <= r[k] ** 2
                out[m] = self.disc_bgr[k]
        return out * shade[:, None]


@dataclass(frozen=True)
class Lighting:
    """Ambient plus one distant light (two-sided Lambertian); ``to_light`` is unit, world."""

    to_light: np.ndarray = field(default_factory=lambda: np.array([0.2, -0.5, -1.0]))
    ambient: float = 0.35
    diffuse: float = 0.65

    def __post_init__(self):
        v = np.asarray(self.to_light, float)
        object.__setattr__(self, "to_light", v / np.linalg.norm(v))

    def irradiance(self, normals: np.ndarray) -> np.ndarray:
        return self.ambient + self.diffuse * np.abs(np.asarray(normals) @ self.to_light)


# -- motion and exposure ---------------------------------------------------------------

class Motion(Protocol):
    def pose_at(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """world_from_object at (N,) times: R (N, 3, 3), t (N, 3) mm."""
        ...


@dataclass(frozen=True)
class StaticPose:
    """A motionless object: world_from_object ``R``, ``t``."""

    R: np.ndarray
    t: np.ndarray

    def pose_at(self, times_s):
        n = len(np.atleast_1d(times_s))
        return (np.broadcast_to(self.R, (n, 3, 3)).copy(),
                np.broadcast_to(self.t, (n, 3)).copy())


@dataclass(frozen=True)
class Exposure:
    """Row ``r`` integrates over [start_s + r line_s, ... + exposure_s] at ``samples`` instants."""

    start_s: float = 0.0
    line_s: float = 0.0
    exposure_s: float = 0.0
    samples: int = 1

    def __post_init__(self):
        if int(self.samples) != self.samples or self.samples < 1:
            raise ValueError("Exposure.samples: integer >= 1")
        if not (self.line_s >= 0 and self.exposure_s >= 0):
            raise ValueError("Exposure.line_s/exposure_s: must be >= 0")

    def offsets_s(self) -> np.ndarray:
        """(samples,) instants within the exposure, stratified (centres of equal parts)."""
        return (np.arange(self.samples) + 0.5) / self.samples * self.exposure_s

    def times(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), samples) instants at which the given image rows are sampled."""
        rows = np.asarray(rows, float)
        return self.start_s + rows[:, None] * self.line_s + self.offsets_s()[None, :]

    def span_s(self, height: int) -> tuple[float, float]:
        return self.start_s, self.start_s + (height - 1) * self.line_s + self.exposure_s

    def row_mid_s(self, row: float) -> float:
        """Centre of the exposure of ``row``."""
        return self.start_s + row * self.line_s + 0.5 * self.exposure_s


class PlanarObject(Protocol):
    """A printed object in its local frame: albedo over the z = 0 plane and its outline.

    An object that is not quite flat (a warped board) also has ``surface_z(xy)`` (local
    z of its surface) and ``intersect_local(origin, dirs)`` (ray parameters of the hits).
    """

    def albedo(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def outline_xy(self) -> np.ndarray: ...


def _intersect_local(obj, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray parameters of the hits with the object's surface (local frame)."""
    f = getattr(obj, "intersect_local", None)
    if f is not None:
        return f(origin, dirs)
    return -origin[..., 2] / dirs[:, 2]


def _surface_z(obj, xy: np.ndarray) -> np.ndarray:
    f = getattr(obj, "surface_z", None)
    return np.zeros(len(xy)) if f is None else f(xy)


# -- the scene -------------------------------------------------------------------------

@dataclass(frozen=True)
class PlanarScene:
    """One moving planar object (local z = 0 plane) before a backdrop, one light."""

    obj: PlanarObject
    motion: Motion
    backdrop: Backdrop
    lighting: Lighting = field(default_factory=Lighting)
    colour: bool = False

    def _finish(self, bgr: np.ndarray) -> np.ndarray:
        bgr = np.clip(bgr, 0.0, None)
        return bgr if self.colour else np.einsum("mc,c->m", bgr, BGR_TO_GREY)

    def _backdrop_radiance(self, origin, dirs):
        t = self.backdrop.intersect(origin, dirs)
        hit = np.isfinite(t)
        rad = np.full((len(dirs), 3), 0.08)
        if np.any(hit):
            pts = origin + t[hit, None] * dirs[hit]
            irr = self.lighting.irradiance(self.backdrop.plane.normal)
            rad[hit] = self.backdrop.albedo(pts) * irr
        return t, rad

    def shade_static(self, origin, dirs, rows) -> np.ndarray:
        """The backdrop alone (what every pixel the object cannot reach sees)."""
        return self._finish(self._backdrop_radiance(origin, dirs)[1])

    def shader(self, exposure: Exposure, *, row_offset: int = 0) -> Callable:
        """``shade(origin, dirs, rows)`` of the scene for one camera exposure."""

        def shade(origin, dirs, rows):
            t_bg = self.backdrop.intersect(origin, dirs)
            rows = np.asarray(rows)
            if exposure.line_s == 0 or len(rows) == 0:  # global shutter: one pose per instant
                urows, inv = np.zeros(1), None
            else:
                urows, inv = np.unique(rows + row_offset, return_inverse=True)
            times = exposure.times(urows)  # (U, K)
            u, k = times.shape
            R, t = self.motion.pose_at(times.ravel())
            R = R.reshape(u, k, 3, 3)
            t = t.reshape(u, k, 3)
            acc = np.zeros((len(dirs), 3))
            misses = np.zeros(len(dirs))
            for j in range(k):
                Rj = R[:, j]  # world_from_object per unique row
                o_l = np.einsum("uji,uj->ui", Rj, origin[None, :] - t[:, j])
                if inv is None:
                    o_l = o_l[0]
                    d_l = np.einsum("mj,ji->mi", dirs, Rj[0])  # (faster than BLAS here)
                    n_w = Rj[0][:, 2]
                else:
                    o_l = o_l[inv]
                    Rr = Rj[inv]
                    d_l = np.einsum("mji,mj->mi", Rr, dirs)
                    n_w = Rr[:, :, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    s = _intersect_local(self.obj, o_l, d_l)
                    hit = (s > 0) & ~(s >= t_bg)  # in front of the camera and of the backdrop
                idx = np.flatnonzero(hit)
                if inv is not None:
                    o_l, n_w = o_l[idx], n_w[idx]
                xy = o_l[..., :2] + s[idx, None] * d_l[idx, :2]
                alb, inside = self.obj.albedo(xy)
                irr = np.atleast_1d(self.lighting.irradiance(n_w))
                rad = alb * (irr[:, None] if irr.size > 1 else irr[0])
                acc[idx[inside]] += rad[inside]
                misses += 1.0
                misses[idx[inside]] -= 1.0
            bg = np.flatnonzero(misses)
            if len(bg):
                acc[bg] += misses[bg, None] * self._backdrop_radiance(origin, dirs[bg])[1]
            return self._finish(acc / k)

        return shade

    def window(self, camera: Camera, exposure: Exposure, *, n_times: int = 65,
               margin_px: float = 2.0) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1) holding every pixel a ray of which can hit the object.

        The outline is sampled densely along its edges (lens distortion bends them) at
        ``n_times`` instants over the frame's exposure span; the box grows by the margin
        plus the largest motion between two instants. None if never in view; the whole
        image if any outline point is behind the camera.
        """
        outline = self.obj.outline_xy()
        nxt = np.roll(outline, -1, axis=0)
        f = np.linspace(0, 1, 17)[:-1]
        pts = (outline[:, None] * (1 - f)[None, :, None] + nxt[:, None] * f[None, :, None])
        pts = pts.reshape(-1, 2)
        pts = np.column_stack([pts, _surface_z(self.obj, pts)])
        t0, t1 = exposure.span_s(camera.height)
        times = np.linspace(t0, t1, n_times if t1 > t0 else 1)
        R, t = self.motion.pose_at(times)
        world = np.einsum("nij,pj->npi", R, pts) + t[:, None, :]
        px = camera.project(world.reshape(-1, 3)).reshape(len(times), len(pts), 2)
        full = (0, 0, camera.width, camera.height)
        if not np.all(np.isfinite(px)):
            return full
        step = 0.0 if len(times) == 1 else float(np.max(np.linalg.norm(np.diff(px, axis=0),
                                                                      axis=2)))
        m = margin_px + step + 0.5
        lo = px.reshape(-1, 2).min(axis=0) - m
        hi = px.reshape(-1, 2).max(axis=0) + m
        x0, y0 = max(0, int(np.floor(lo[0]))), max(0, int(np.floor(lo[1])))
        x1 = min(camera.width, int(np.ceil(hi[0])) + 1)
        y1 = min(camera.height, int(np.ceil(hi[1])) + 1)
        if x1 <= x0 or y1 <= y0:
            return None
        return (x0, y0, x1, y1)


def _pixel_rays(camera: Camera, x0: int, y0: int, x1: int, y1: int):
    """Origin (3,), unit world dirs (M, 3) and camera-z per unit ray length (M,) of the
    pixel centres of the box, row-major."""
    v, u = np.mgrid[y0:y1, x0:x1]
    px = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    d_cam = camera.rays_cam(px)
    dirs = d_cam @ camera.cam_from_world.R  # world directions (R^T d per row)
    return camera.center_world, dirs, d_cam[:, 2]


def backdrop_depth(camera: Camera, scene: PlanarScene) -> np.ndarray:
    """(H, W) float32 camera z (mm) of the backdrop at each pixel centre (inf: none)."""
    origin, dirs, dz = _pixel_rays(camera, 0, 0, camera.width, camera.height)
    t = scene.backdrop.intersect(origin, dirs)
    depth = np.where(np.isfinite(t), t * dz, np.inf)
    return depth.reshape(camera.height, camera.width).astype(np.float32)


def scene_depth(camera: Camera, scene: PlanarScene, exposure: Exposure, *,
                background_depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 camera z (mm) of what each pixel centre sees, the object at its pose
    at the middle row's mid-exposure (the depth a defocus model needs: its change
    during one exposure is far below the depth of field)."""
    depth = background_depth.copy()
    box = scene.window(camera, exposure)
    if box is None:
        return depth
    x0, y0, x1, y1 = box
    origin, dirs, dz = _pixel_rays(camera, x0, y0, x1, y1)
    R, t = scene.motion.pose_at(np.array([exposure.row_mid_s((camera.height - 1) / 2)]))
    R, t = R[0], t[0]
    o_l = R.T @ (origin - t)
    d_l = dirs @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        s = _intersect_local(scene.obj, o_l, d_l)
        hit = s > 0
    xy = o_l[:2] + np.where(hit, s, 0.0)[:, None] * d_l[:, :2]
    _, inside = scene.obj.albedo(xy)
    z = np.where(hit & inside, s * dz, np.inf)
    sub = depth[y0:y1, x0:x1]
    depth[y0:y1, x0:x1] = np.minimum(sub, z.reshape(sub.shape)).astype(np.float32)
    return depth


def window_camera(camera: Camera, x0: int, y0: int, x1: int, y1: int) -> Camera:
    """A camera whose pixel (u, v) has the ray of ``camera``'s pixel (u + x0, v + y0)."""
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(camera.name, x1 - x0, y1 - y0, K, camera.dist, camera.cam_from_world)


def render_background(camera: Camera, scene: PlanarScene, *, supersample: int) -> np.ndarray:
    """Pixel-integrated radiance of the static backdrop, the whole image (float32)."""
    return render_radiance(camera, scene.shade_static, supersample=supersample)


def render_scene_radiance(camera: Camera, scene: PlanarScene, exposure: Exposure, *,
                          background: np.ndarray, supersample: int) -> np.ndarray:
    """Radiance of the whole image: the background with the object's window ray cast again."""
    rad = background.copy()
    box = scene.window(camera, exposure)
    if box is not None:
        x0, y0, x1, y1 = box
        sub = window_camera(camera, x0, y0, x1, y1)
        rad[y0:y1, x0:x1] = render_radiance(sub, scene.shader(exposure, row_offset=y0),
                                            supersample=supersample)
    return rad


def render_scene(camera: Camera, scene: PlanarScene, exposure: Exposure, *,
                 background: np.ndarray, options: SensorOptions, rng: np.random.Generator,
                 supersample: int | None = None) -> np.ndarray:
    """8-bit image (grey or BGR) of the scene through the sensor model.

    ``supersample`` (default ``options.supersample``) is the supersampling of the
    object's window; the background was rendered with its own.
    """
    ss = options.supersample if supersample is None else int(supersample)
    rad = render_scene_radiance(camera, scene, exposure, background=background,
                                supersample=ss)
    return sensor(rad, options=options, rng=rng)
