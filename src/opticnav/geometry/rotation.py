"""Rotation representations: matrices, Rodrigues vectors, quaternions.

Quaternions are scalar-first, ``(w, x, y, z)``, unit norm, Hamilton product (as
pytransform3d and Eigen's constructor; see docs/conventions.md). Rodrigues vectors
are axis * angle in radians (as cv2.Rodrigues).
"""

from __future__ import annotations

import numpy as np

from opticnav._checks import as_array

# What ``check_rotation`` (and so ``Rigid3``) accepts: computed rotations are orthonormal
# to rounding error, far below this.
ROTATION_TOL = 1e-6
# What ``rotation_from_printed`` accepts: a rotation printed with d decimals deviates by up
# to about 1.7 * 10**-d (max |R^T R - I|; 1.6e-4 measured over 20 000 random rotations
# printed with 4 decimals, 1.6e-5 with 5), so 4 or more decimals pass and 3 do not.
PRINTED_ROTATION_TOL = 2e-4
_DOUBLE_ROUNDING = 1e-12  # deviation of a rotation computed or written in double precision


def orthonormality_error(R) -> float:
    """max |R^T R - I| of a (3, 3) matrix."""
    R = as_array(R, (3, 3), "R")
    return float(np.abs(R.T @ R - np.eye(3)).max())


def check_rotation(R, name: str = "R", *, tol: float = ROTATION_TOL) -> np.ndarray:
    """Return R as float64 (3, 3), raising ValueError unless it is a proper rotation."""
    R = as_array(R, (3, 3), name)
    err = orthonormality_error(R)
    if err > tol:
        raise ValueError(f"{name}: not orthonormal (max |R^T R - I| = {err:.2e})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name}: a reflection (det < 0), not a rotation")
    return R


def rotation_from_printed(R, name: str = "R", *,
                          tol: float = PRINTED_ROTATION_TOL) -> tuple[np.ndarray, float]:
    """A rotation read from a file, where it was printed with finitely many decimals.

    Returns ``(rotation, deviation)``: ``deviation`` is max |R^T R - I| of the input;
    ``rotation`` is R itself when it is orthonormal to double rounding (deviation <=
    1e-12, as a rotation written with 17 digits), else the nearest rotation
    (``project_to_rotation``, det +1). Projecting even deviations that ``check_rotation``
    would accept matters: R^T and products of such matrices can exceed ``ROTATION_TOL``.
    ``ValueError`` naming ``name`` for a reflection (det < 0) or a deviation above
    ``tol``: such a matrix is not a rotation, rounded or not. Only readers of files
    use this; computed rotations go through ``check_rotation`` unchanged.
    """
    R = as_array(R, (3, 3), name)
    err = orthonormality_error(R)
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name}: a reflection (det < 0), not a rotation")
    if err > tol:
        raise ValueError(f"{name}: not a rotation (max |R^T R - I| = {err:.2e}, more than "
                         f"the {tol:.0e} that printed values' rounding explains)")
    if err <= _DOUBLE_ROUNDING:
        return R, err
    return project_to_rotation(R), err


def project_to_rotation(M) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to a 3x3 matrix, by SVD."""
    M = as_array(M, (3, 3), "M")
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def matrix_from_rodrigues(rvec) -> np.ndarray:
    """3x3 rotation from a Rodrigues vector (3,) in radians."""
    r = as_array(rvec, (3,), "rvec")
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        k = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        return project_to_rotation(np.eye(3) + k)
    k = r / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def rodrigues_from_matrix(R) -> np.ndarray:
    """Rodrigues vector (3,) in radians from a rotation matrix (angle in [0, pi])."""
    q = quaternion_from_matrix(R)
    w, v = q[0], q[1:]
    s = np.linalg.norm(v)
    if s < 1e-15:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, w)
    return v / s * angle


def quaternion_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 from a rotation matrix."""
    R = check_rotation(R)
    tr = np.trace(R)
    # Shepperd's method: pick the largest diagonal term for stability.
    cand = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    i = int(np.argmax(cand))
    if i == 0:
        w = np.sqrt(1.0 + tr) / 2
        q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                      (R[1, 0] - R[0, 1]) / (4 * w)])
    elif i == 1:
        x = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) / 2
        q = np.array([(R[2, 1] - R[1, 2]) / (4 * x), x, (R[0, 1] + R[1, 0]) / (4 * x),
                      (R[0, 2] + R[2, 0]) / (4 * x)])
    elif i == 2:
        y = np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2]) / 2
        q = np.array([(R[0, 2] - R[2, 0]) / (4 * y), (R[0, 1] + R[1, 0]) / (4 * y), y,
                      (R[1, 2] + R[2, 1]) / (4 * y)])
    else:
        z = np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2]) / 2
        q = np.array([(R[1, 0] - R[0, 1]) / (4 * z), (R[0, 2] + R[2, 0]) / (4 * z),
                      (R[1, 2] + R[2, 1]) / (4 * z), z])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quaternion(q) -> np.ndarray:
    """Rotation matrix from a quaternion (w, x, y, z); normalised first."""
    q = as_array(q, (4,), "q")
    n = np.linalg.norm(q)
    if n < 1e-12:
        raise ValueError("q: zero quaternion")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_angle(R) -> float:
    """Rotation angle of R in radians, in [0, pi]."""
    return float(np.linalg.norm(rodrigues_from_matrix(R)))


def skew_rows(v) -> np.ndarray:
    """(N, 3) vectors -> (N, 3, 3) cross-product matrices: skew(v) @ x = v x x."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1),
                     np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)
