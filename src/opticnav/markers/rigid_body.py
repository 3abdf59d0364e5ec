"""Rigid bodies of several ArUco tags: instrument "dice", SciKit-Surgery tag geometries.

A rigid body model holds, for each tag id, the 3-D positions (mm, body frame) of
the tag's four corners in the detector's order (TL, TR, BR, BL of the printed
tag). Its pose ``world_from_body`` is fitted to every corner seen at once: a rigid
(Kabsch) fit to triangulated corners, or PnP on one camera's detections.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from opticnav._checks import as_array
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rigid import Rigid3, align


@dataclass(frozen=True)
class RigidBodyModel:
    """name and {tag id: (4, 3) corner positions in the body frame, mm}."""

    name: str
    corners_by_id: dict[int, np.ndarray]

    def __post_init__(self):
        if not self.corners_by_id:
            raise ValueError("RigidBodyModel.corners_by_id: a rigid body needs a tag")
        c = {int(k): as_array(v, (4, 3), f"corners_by_id[{k}]").copy()
             for k, v in self.corners_by_id.items()}
        object.__setattr__(self, "corners_by_id", c)

    @property
    def ids(self) -> list[int]:
        return sorted(self.corners_by_id)


def load_sksurgery_tag_geometry(path: str | Path, *, name: str | None = None) -> RigidBodyModel:
    """Read SciKit-Surgery's tag geometry: rows ``id cx cy cz x1 y1 z1 ... x4 y4 z4`` (mm)."""
    path = Path(path)
    try:
        m = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise InputError(f"not a tag-geometry text file ({e})", path=path) from None
    if m.shape[1] != 16:
        raise InputError(f"expected 16 values per row (id, centre, 4 corners), got {m.shape[1]}",
                         path=path)
    ids = m[:, 0].astype(int)
    if len(set(ids)) != len(ids):
        raise InputError("a tag id appears twice", path=path, field="id")
    return RigidBodyModel(name or path.stem, {int(i): r[4:].reshape(4, 3)
                                              for i, r in zip(ids, m)})


def dice_model(*, cube_mm: float, marker_mm: float, ids: tuple[int, ...],
               name: str = "dice") -> RigidBodyModel:
    """A cube with one tag centred on each of up to six faces (body origin at its centre).

    Face order: +z, +x, -z, -x, +y, -y; each tag's z axis points out of its face, x
    and y lie in the face (tag axes as ArUco's: x right, y up on the printed face).
    """
    if not 0 < marker_mm <= cube_mm:
        raise ValueError("marker_mm: must be in (0, cube_mm]")
    if not 1 <= len(ids) <= 6:
        raise ValueError("ids: one to six tag ids, one per face")
    h, s = cube_mm / 2, marker_mm / 2
    local = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]])
    # body_from_face rotations: columns are the face's x, y, z axes in the body frame
    faces = [
        np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
        np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1]]),
        np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]]),
        np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]),
        np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]),
    ]
    corners = {}
    for tag, R in zip(ids, faces):
        R = R.astype(float).T  # rows given above are the axes: transpose to columns
        corners[int(tag)] = local @ R.T + h * R[:, 2]
    return RigidBodyModel(name, corners)


@dataclass(frozen=True)
class BodyPose:
    """The body's pose ``world_from_body``; falsy when too few tags were seen."""

    world_from_body: Rigid3 | None
    tag_ids: tuple[int, ...]
    residual_mm: float  # RMS corner residual of the rigid fit (NaN for PnP)
    reprojection_px: float  # RMS reprojection error (NaN for the rigid fit)
    ok: bool

    def __bool__(self) -> bool:
        return self.ok


def fit_rigid_body(model: RigidBodyModel, corners_world: dict[int, np.ndarray], *,
                   min_tags: int = 1) -> BodyPose:
    """Kabsch fit of the model's corners to triangulated corners {id: (4, 3) world mm}."""
    seen = tuple(i for i in model.ids if i in corners_world)
    if len(seen) < min_tags:
        return BodyPose(None, seen, float("nan"), float("nan"), False)
    src = np.concatenate([model.corners_by_id[i] for i in seen])
    dst = np.concatenate([as_array(corners_world[i], (4, 3), f"corners_world[{i}]")
                          for i in seen])
    al = align(src, dst)
    if not al:
        return BodyPose(None, seen, float("nan"), float("nan"), False)
    return BodyPose(al.dst_from_src, seen, al.rms_mm, float("nan"), True)


def rigid_body_pnp(camera: Camera, model: RigidBodyModel, corners_px: dict[int, np.ndarray],
                   *, min_tags: int = 1) -> BodyPose:
    """PnP of the body from one camera's detections {id: (4, 2) raw pixels}.

    Returns ``world_from_body`` (through the camera's cam_from_world).
    """
    seen = tuple(i for i in model.ids if i in corners_px)
    if len(seen) < min_tags:
        return BodyPose(None, seen, float("nan"), float("nan"), False)
    obj = np.concatenate([model.corners_by_id[i] for i in seen])
    img = np.concatenate([as_array(corners_px[i], (4, 2), f"corners_px[{i}]") for i in seen])
    planar = np.ptp((obj - obj.mean(0)) @ np.linalg.svd(obj - obj.mean(0))[2][2]) < 1e-9
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=flag)
    if not ok:
        return BodyPose(None, seen, float("nan"), float("nan"), False)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
    cam_from_body = Rigid3.from_rodrigues(rvec.ravel(), tvec.ravel())
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj[:, 0] - img) ** 2, axis=1))))
    world_from_body = camera.cam_from_world.inverse() @ cam_from_body
    return BodyPose(world_from_body, seen, float("nan"), rms, True)
