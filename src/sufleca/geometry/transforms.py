"""Operations on 9D transforms and rotations.

Quaternions are (w, x, y, z), unit norm, ``w >= 0`` after canonicalisation (Scan2CAD order).
A 9D transform ``T = (R, t, s)`` maps ``X -> R diag(s) X + t`` (see ``types.Transform9D``).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import Transform9D


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) -> unit quaternion (4,) as (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        S = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * S, (R[2, 1] - R[1, 2]) / S, (R[0, 2] - R[2, 0]) / S, (R[1, 0] - R[0, 1]) / S])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        S = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / S, 0.25 * S, (R[0, 1] + R[1, 0]) / S, (R[0, 2] + R[2, 0]) / S])
    elif R[1, 1] > R[2, 2]:
        S = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / S, (R[0, 1] + R[1, 0]) / S, 0.25 * S, (R[1, 2] + R[2, 1]) / S])
    else:
        S = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / S, (R[0, 2] + R[2, 0]) / S, (R[1, 2] + R[2, 1]) / S, 0.25 * S])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Quaternion (4,) as (w, x, y, z), any norm > 0 -> rotation matrix (3,3)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(n) or n < 1e-12:
        raise InputError(f"quaternion: expected 4 finite values with nonzero norm, got {q.tolist()}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues: rotation (3,3) by ``angle_rad`` about the unit direction of ``axis`` (3,)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * (Kx @ Kx)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle in degrees between two rotations (3,3)."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation (3,3) drawn uniformly on SO(3) (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    return matrix_from_quat(q)


def from_matrix(M: np.ndarray, atol: float = 1e-6) -> Transform9D:
    """4x4 ``[A | t]`` with ``A = R diag(s)`` -> ``Transform9D``; raises if A has another form.

    The columns of ``A`` are ``s_k R[:, k]``, so ``s_k = ||A[:, k]||`` and ``R = A diag(1/s)``.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise InputError(f"transform: expected a finite 4x4 matrix, got shape {M.shape}")
    A = M[:3, :3]
    s = np.linalg.norm(A, axis=0)
    if np.any(s <= 1e-12):
        raise InputError("transform: singular linear part")
    R = A / s
    if not np.allclose(R.T @ R, np.eye(3), atol=atol) or np.linalg.det(R) < 0:
        raise InputError("transform: linear part is not a rotation times a diagonal scale")
    return Transform9D(R, M[:3, 3].copy(), s)


def compose(T_a_from_b: Transform9D, T_b_from_c: Transform9D) -> Transform9D:
    """``T_a_from_c = T_a_from_b ∘ T_b_from_c``.

    Exact as a 9D transform when ``T_a_from_b`` has isotropic scale (a rigid or similarity
    transform, e.g. a camera pose), which is the case the pipeline needs. Otherwise the product
    ``R_ab S_ab R_bc S_bc`` is no longer ``R diag(s)`` in general and this raises ``InputError``;
    use ``compose_matrix`` for a general 4x4.
    """
    s_ab = T_a_from_b.s
    if np.ptp(s_ab) > 1e-9 * max(1.0, float(np.max(s_ab))):
        M = compose_matrix(T_a_from_b, T_b_from_c)
        return from_matrix(M)  # succeeds only when the product keeps the form
    return Transform9D(T_a_from_b.R @ T_b_from_c.R, T_a_from_b.apply(T_b_from_c.t[None])[0],
                       s_ab[0] * T_b_from_c.s)


def compose_matrix(*transforms: Transform9D) -> np.ndarray:
    """4x4 product of the transforms' matrices, left to right."""
    M = np.eye(4)
    for T in transforms:
        M = M @ T.matrix()
    return M


def inverse(T: Transform9D) -> Transform9D:
    """Inverse of a transform with isotropic scale (rigid or similarity); raises otherwise.

    For anisotropic scale the inverse ``diag(1/s) R^T`` is not ``R' diag(s')`` in general: use
    ``inverse_apply`` to map points back, or ``np.linalg.inv(T.matrix())``.
    """
    if np.ptp(T.s) > 1e-9 * max(1.0, float(np.max(T.s))):
        raise InputError("inverse: anisotropic scale has no inverse of the form R diag(s); "
                         "use inverse_apply or the 4x4 matrix")
    s_inv = 1.0 / T.s[0]
    R_inv = T.R.T
    return Transform9D(R_inv, -s_inv * (R_inv @ T.t), np.full(3, s_inv))


def inverse_apply(T: Transform9D, Y: np.ndarray) -> np.ndarray:
    """Points (N,3) in the ``to`` frame -> the ``from`` frame: ``diag(1/s) R^T (Y - t)``."""
    Y = np.asarray(Y, dtype=np.float64)
    return ((Y - T.t) @ T.R) / T.s
