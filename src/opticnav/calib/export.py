"""SciKit-Surgery calibration files, without depending on scikit-surgery.

Stereo calibration files as ``scikit-surgerycalibration``'s
``StereoCalibrationParams.save_data(dir, "calib")`` writes them (``np.savetxt``
with ``fmt='%.8f'``)::

    calib.left.intrinsics.txt    3x3 K of the left camera
    calib.left.distortion.txt    1x5 [k1 k2 p1 p2 k3]
    calib.right.intrinsics.txt
    calib.right.distortion.txt
    calib.l2r.txt                4x4 left-to-right, i.e. right_from_left
                                 (x_right = R x_left + t, mm; OpenCV stereoCalibrate's R, T)
    calib.essential.txt          3x3 E = [t]x R  (its load_data reads these too)
    calib.fundamental.txt        3x3 F = K_r^-T E K_l^-1

The files hold no image size, so reading takes it as an argument. The rig read
back has the left camera as its world (R = I, t = 0), as the capture format wants.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_text

SAVETXT_FMT = "%.8f"  # what scikit-surgerycalibration writes


def stereo_file_names(prefix: str = "calib") -> dict[str, str]:
    """The file names scikit-surgerycalibration uses for a stereo calibration."""
    return {
        "left_intrinsics": f"{prefix}.left.intrinsics.txt",
        "left_distortion": f"{prefix}.left.distortion.txt",
        "right_intrinsics": f"{prefix}.right.intrinsics.txt",
        "right_distortion": f"{prefix}.right.distortion.txt",
        "l2r": f"{prefix}.l2r.txt",
        "essential": f"{prefix}.essential.txt",
        "fundamental": f"{prefix}.fundamental.txt",
    }


def _savetxt(path: Path, a: np.ndarray, fmt: str) -> None:
    import io

    buf = io.StringIO()
    np.savetxt(buf, np.atleast_2d(a), fmt=fmt)
    write_text(path, buf.getvalue())


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def essential_fundamental(K_left, K_right, right_from_left: Rigid3) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """(E, F) of a stereo pair as OpenCV's stereoCalibrate defines them."""
    E = _skew(right_from_left.t) @ right_from_left.R
    F = np.linalg.inv(K_right).T @ E @ np.linalg.inv(K_left)
    if F[2, 2] != 0:
        F = F / F[2, 2]
    return E, F


def write_stereo_calibration(rig: Rig, directory: str | Path, *, left: str | None = None,
                             right: str | None = None, prefix: str = "calib",
                             fmt: str = SAVETXT_FMT) -> dict[str, Path]:
    """Write a rig's stereo pair as scikit-surgerycalibration files; returns the paths.

    ``left``/``right`` default to the rig's first two cameras. ``fmt='%.8f'`` is
    scikit-surgerycalibration's own; pass ``'%.18e'`` for an exact round trip.
    """
    names = rig.names
    left = names[0] if left is None else left
    if right is None:
        if len(names) < 2:
            raise ValueError("rig: a stereo calibration needs two cameras")
        right = names[1] if names[0] == left else names[0]
    if left == right:
        raise ValueError(f"left and right must differ, both {left!r}")
    cl, cr = rig[left], rig[right]
    r_from_l = rig.b_from_a(left, right)
    E, F = essential_fundamental(cl.K, cr.K, r_from_l)
    d = Path(directory)
    files = {k: d / v for k, v in stereo_file_names(prefix).items()}
    arrays = {
        "left_intrinsics": cl.K, "left_distortion": cl.dist.reshape(1, 5),
        "right_intrinsics": cr.K, "right_distortion": cr.dist.reshape(1, 5),
        "l2r": r_from_l.as_matrix(), "essential": E, "fundamental": F,
    }
    for k, a in arrays.items():
        _savetxt(files[k], a, fmt)
    return files


def _loadtxt(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{what} file not found", path=path)
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (ValueError, OSError) as e:
        raise InputError(f"not a numeric text matrix ({e})", path=path) from None
    if a.size != int(np.prod(shape)):
        raise InputError(f"expected {'x'.join(map(str, shape))} values, got "
                         f"{a.shape[0]}x{a.shape[1]}", path=path)
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise InputError("contains NaN or infinite values", path=path)
    return a


def read_stereo_calibration(directory: str | Path, image_size: tuple[int, int] | Mapping[
        str, tuple[int, int]], *, names: tuple[str, str] = ("left", "right"),
        prefix: str = "calib") -> Rig:
    """Read scikit-surgerycalibration stereo files into a two-camera ``Rig``.

    ``image_size``: ``(width, height)`` of both cameras, or ``{name: (w, h)}``. The
    left camera is the world (identity pose); the right one's pose is ``l2r``.
    The essential/fundamental files are not needed. ``InputError`` names the
    file on any problem.
    """
    d = Path(directory)
    files = {k: d / v for k, v in stereo_file_names(prefix).items()}
    sizes = (dict(image_size) if isinstance(image_size, Mapping)
             else {n: tuple(image_size) for n in names})
    cams = []
    T = _loadtxt(files["l2r"], (4, 4), "left-to-right transform")
    try:
        r_from_l = Rigid3.from_matrix(T)
    except ValueError as e:
        raise InputError(f"not a rigid transform: {e}", path=files["l2r"]) from None
    for side, name, pose in (("left", names[0], Rigid3.identity()),
                             ("right", names[1], r_from_l)):
        K = _loadtxt(files[f"{side}_intrinsics"], (3, 3), "intrinsics")
        dist_path = files[f"{side}_distortion"]
        dist = _loadtxt_dist(dist_path)
        w, h = sizes[name]
        try:
            cams.append(Camera(name, w, h, K, dist, pose))
        except ValueError as e:
            raise InputError(str(e), path=files[f"{side}_intrinsics"]) from None
    return Rig(tuple(cams))


def _loadtxt_dist(path: Path) -> np.ndarray:
    """1x5 as written; 1x4 (k3 = 0) and longer rows with zero tail are accepted."""
    if not path.is_file():
        raise InputError("distortion file not found", path=path)
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2).ravel()
    except (ValueError, OSError) as e:
        raise InputError(f"not a numeric text matrix ({e})", path=path) from None
    if a.size == 4:
        a = np.append(a, 0.0)
    if a.size < 5 or np.any(a[5:] != 0):
        raise InputError(f"expected 5 coefficients [k1 k2 p1 p2 k3], got {a.size}", path=path)
    if not np.all(np.isfinite(a)):
        raise InputError("contains NaN or infinite values", path=path)
    return a[:5]
