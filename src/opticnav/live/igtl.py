"""OpenIGTLink device names and matrices, and POINT / IMAGE messages (pyigtl's classes).

opticnav serves OpenIGTLink as PLUS does (``live.server.IgtlServer``, the wire
format in ``live.protocol``): Slicer connects as a client (OpenIGTLinkIF: new
connector, type client, host, port 18944). Device names are ``Marker<id>`` for a
marker or the rigid body's name, at most 20 ASCII characters (the header field):
longer names are an error here rather than silently cut.

Poses are ``world_from_marker`` in opticnav's world (the rig's frame). Every axis
change goes through ``opticnav.conventions.igtl_matrix`` (the one home of the
convention): OpenIGTLink carries LPS and Slicer's OpenIGTLinkIF converts it to
its RAS scene, and opticnav's world frame is taken as LPS by default
(``frames_space="LPS"``: sent unchanged); ``frames_space="RAS"`` flips x and y.

``point_message`` (fiducials, features) and ``image_message`` (camera frames) build
pyigtl messages; ``IgtlServer.broadcast([m.pack()])`` sends them."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import pyigtl

from opticnav import conventions
from opticnav._checks import as_array, as_points
from opticnav.conventions import Space
from opticnav.geometry.rigid import Rigid3
from opticnav.live.protocol import check_device_name

DEFAULT_PORT = 18944


def device_name(marker: int | str, prefix: str = "Marker") -> str:
    """``7 -> "Marker7"``; a string (rigid body name) is used as it is."""
    if isinstance(marker, str):
        return check_device_name(marker)
    if isinstance(marker, bool) or int(marker) != marker:
        raise ValueError(f"marker: expected an integer id or a name, got {marker!r}")
    return check_device_name(f"{prefix}{int(marker)}")


def _as_rigid(pose) -> Rigid3:
    return pose if isinstance(pose, Rigid3) else Rigid3.from_matrix(pose)


def pose_matrix(world_from_marker: Rigid3 | np.ndarray, *,
                frames_space: Space = "LPS") -> np.ndarray:
    """4x4 float64 matrix (mm) to send for a pose: ``conventions.igtl_matrix``."""
    T = conventions.igtl_matrix(_as_rigid(world_from_marker), frames_space=frames_space)
    return as_array(T, (4, 4), "igtl_matrix")


def point_message(name: str, points_mm, *, labels: Sequence[str] | None = None,
                  frames_space: Space = "LPS", timestamp: float | None = None,
                  diameter_mm: float = 2.0) -> pyigtl.PointMessage:
    """A ``POINT`` message for (N, 3) world points (mm); NaN rows are skipped."""
    p = as_points(points_mm, 3, "points_mm")
    keep = np.all(np.isfinite(p), axis=1)
    if labels is not None and len(labels) != len(p):
        raise ValueError(f"labels: expected {len(p)} labels, got {len(labels)}")
    idx = np.flatnonzero(keep)
    p = p[idx]
    # A point is the origin of a translated frame: convert it as that frame's pose.
    p = np.array([pose_matrix(Rigid3(np.eye(3), x), frames_space=frames_space)[:3, 3]
                  for x in p]).reshape(-1, 3)
    names = [labels[i] if labels is not None else str(i) for i in idx]
    return pyigtl.PointMessage(positions=p, names=names, diameters=[diameter_mm] * len(p),
                               timestamp=timestamp, device_name=check_device_name(name))


def image_message(name: str, image, *, pixel_mm: float = 1.0,
                  timestamp: float | None = None) -> pyigtl.ImageMessage:
    """An ``IMAGE`` message of a camera frame: grey (H, W) or BGR (H, W, 3) uint8.

    Sent as a single slice (1, H, W[, 3]); colour is reordered to RGB.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image: expected uint8 (H, W) or (H, W, 3), got {img.dtype} "
                         f"{img.shape}")
    voxels = (cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img)[np.newaxis]
    ijk = np.diag([pixel_mm, pixel_mm, pixel_mm, 1.0])
    return pyigtl.ImageMessage(np.ascontiguousarray(voxels), ijk_to_world_matrix=ijk,
                               timestamp=timestamp, device_name=check_device_name(name))
