"""Every axis flip and ordering convention of opticnav, in one place.

See ``docs/conventions.md``. In short:

- units: mm and px; camera axes OpenCV's (x right, y down, z forward);
  pixel (0, 0) is the *centre* of the top-left pixel (OpenCV).
- transforms are ``b_from_a``: ``x_b = R @ x_a + t``; ``c_from_a = c_from_b @ b_from_a``.
- quaternions are (w, x, y, z) (scipy uses (x, y, z, w)).
- ArUco marker frame: x right, y up on the printed face, z out of the face, origin at
  the centre; corners in the order TL, TR, BR, BL (as cv2.aruco).
- 3D Slicer works in RAS; OpenIGTLink carries LPS by convention.
  ``ras_from_lps = diag(-1, -1, 1)``; ``x_ras = ras_from_lps @ x_lps``.

No other module flips axes: they call these functions.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from opticnav._checks import as_array, as_points
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import rodrigues_from_matrix

Space = Literal["RAS", "LPS"]

# -- anatomical spaces ----------------------------------------------------------


def _const(m) -> np.ndarray:
    a = np.array(m, dtype=np.float64)
    a.setflags(write=False)
    return a


#: Point in LPS -> point in RAS: ``x_ras = ras_from_lps @ x_lps`` (its own inverse).
ras_from_lps = _const(np.diag([-1.0, -1.0, 1.0]))
lps_from_ras = ras_from_lps

# -- camera axes ----------------------------------------------------------------

#: OpenCV camera axes (x right, y down, z forward) -> OpenGL / VTK camera axes
#: (x right, y up, z backward, the camera looks along -z). Its own inverse.
opengl_from_opencv = _const(np.diag([1.0, -1.0, -1.0]))
opencv_from_opengl = opengl_from_opencv


def points_ras_from_lps(points) -> np.ndarray:
    """(N, 3) points in LPS -> RAS (negate x and y)."""
    return as_points(points, 3, "points") @ ras_from_lps.T


def points_lps_from_ras(points) -> np.ndarray:
    """(N, 3) points in RAS -> LPS (negate x and y)."""
    return as_points(points, 3, "points") @ lps_from_ras.T


def _as_matrix(T) -> np.ndarray:
    if isinstance(T, Rigid3):
        return T.as_matrix()
    M = as_array(T, (4, 4), "T")
    if not np.allclose(M[3], [0, 0, 0, 1]):
        raise ValueError("T: last row must be [0, 0, 0, 1]")
    return M.copy()


def convert_transform_space(T, *, src: Space, dst: Space) -> np.ndarray:
    """A 4x4 transform between two frames both expressed in ``src`` -> both in ``dst``.

    ``T_dst = S @ T_src @ S^-1`` with S = diag(-1, -1, 1, 1) when the spaces differ.
    Accepts a Rigid3 or a 4x4 matrix; returns a 4x4 matrix.
    """
    for name, s in (("src", src), ("dst", dst)):
        if s not in ("RAS", "LPS"):
            raise ValueError(f"{name}: expected 'RAS' or 'LPS', got {s!r}")
    M = _as_matrix(T)
    if src == dst:
        return M
    S = np.eye(4)
    S[:3, :3] = ras_from_lps
    return S @ M @ S


def igtl_matrix(b_from_a, *, frames_space: Space = "LPS", send_space: Space = "LPS") -> np.ndarray:
    """4x4 float64 matrix (mm) to send as an OpenIGTLink TRANSFORM.

    ``b_from_a`` is an opticnav transform (Rigid3 or 4x4), whose frames are taken
    to be in ``frames_space`` (opticnav treats its world/tracker frame as LPS by
    default: it has no anatomical meaning, and LPS is OpenIGTLink's convention).
    The result is expressed in ``send_space`` (OpenIGTLink: LPS; Slicer's
    OpenIGTLinkIF converts received LPS data to its RAS scene).
    """
    return convert_transform_space(b_from_a, src=frames_space, dst=send_space)


def slicer_matrix(b_from_a, *, frames_space: Space = "LPS") -> np.ndarray:
    """4x4 matrix for a Slicer transform node (RAS) set directly (not via OpenIGTLink)."""
    return convert_transform_space(b_from_a, src=frames_space, dst="RAS")


def rigid_from_igtl_matrix(M, *, frames_space: Space = "LPS",
                           send_space: Space = "LPS") -> Rigid3:
    """Inverse of ``igtl_matrix``."""
    return Rigid3.from_matrix(convert_transform_space(M, src=send_space, dst=frames_space))


# -- quaternions ----------------------------------------------------------------

def quat_xyzw_from_wxyz(q_wxyz) -> np.ndarray:
    """(w, x, y, z) [opticnav] -> (x, y, z, w) [scipy.spatial.transform.Rotation]."""
    q = as_array(q_wxyz, (4,), "q_wxyz")
    return np.array([q[1], q[2], q[3], q[0]])


def quat_wxyz_from_xyzw(q_xyzw) -> np.ndarray:
    """(x, y, z, w) [scipy] -> (w, x, y, z) [opticnav]."""
    q = as_array(q_xyzw, (4,), "q_xyzw")
    return np.array([q[3], q[0], q[1], q[2]])


# -- pixels ---------------------------------------------------------------------

def pixels_from_matlab(px_matlab) -> np.ndarray:
    """Matlab / 1-based pixels (centre of the top-left pixel at (1, 1)) -> opticnav (0, 0)."""
    return as_points(px_matlab, 2, "px_matlab") - 1.0


def pixels_to_matlab(px) -> np.ndarray:
    """opticnav pixels -> Matlab's 1-based pixels."""
    return as_points(px, 2, "px") + 1.0


def pixels_from_corner_origin(px_corner) -> np.ndarray:
    """Pixels with (0, 0) at the top-left *corner* of the image (centre of the first
    pixel at (0.5, 0.5), e.g. OpenGL textures, PIL's ImageDraw boxes) -> opticnav."""
    return as_points(px_corner, 2, "px_corner") - 0.5


def pixels_to_corner_origin(px) -> np.ndarray:
    """opticnav pixels -> corner-origin pixels (centre of the first pixel at (0.5, 0.5))."""
    return as_points(px, 2, "px") + 0.5


# -- ArUco markers ----------------------------------------------------------------

ARUCO_CORNER_ORDER = ("TL", "TR", "BR", "BL")


def aruco_marker_corners(size_mm: float) -> np.ndarray:
    """(4, 3) corners of a square marker in its own frame (mm), in cv2.aruco's order.

    Frame: origin at the centre, x right, y up on the printed face, z out of the face;
    order TL, TR, BR, BL, i.e. (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2)
    (as cv2.aruco's estimatePoseSingleMarkers and SOLVEPNP_IPPE_SQUARE).
    """
    if not (np.isfinite(size_mm) and size_mm > 0):
        raise ValueError(f"size_mm: must be finite and > 0, got {size_mm!r}")
    h = 0.5 * float(size_mm)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


#: Marker "image" axes (x right, y *down* on the printed face, z into it) -> ArUco frame.
aruco_from_marker_image = _const(np.diag([1.0, -1.0, -1.0]))


# -- poses.csv ------------------------------------------------------------------

def pose_row_from_rigid(world_from_marker: Rigid3) -> tuple[float, float, float, float, float,
                                                             float]:
    """(x_mm, y_mm, z_mm, rx, ry, rz) of poses.csv: centre and Rodrigues of world_from_marker."""
    if not isinstance(world_from_marker, Rigid3):
        raise ValueError("world_from_marker: expected a Rigid3")
    r = rodrigues_from_matrix(world_from_marker.R)
    t = world_from_marker.t
    return (float(t[0]), float(t[1]), float(t[2]), float(r[0]), float(r[1]), float(r[2]))


def rigid_from_pose_row(x_mm: float, y_mm: float, z_mm: float, rx: float, ry: float,
                        rz: float) -> Rigid3:
    """world_from_marker from a poses.csv row's values."""
    return Rigid3.from_rodrigues([rx, ry, rz], [x_mm, y_mm, z_mm])
