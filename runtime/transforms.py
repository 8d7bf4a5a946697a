"""Rigid transforms: homogeneous matrices, rotations and Euler angles.

Pure numpy, batched over leading axes. Names carry frames
(``T_base_flange`` is the flange pose in the base frame). Angles are radians.

The Euler convention of the CONTRACT is *intrinsic XYZ*:
``R = Rx(rx) @ Ry(ry) @ Rz(rz)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "euler_xyz_to_matrix",
    "matrix_to_euler_xyz",
    "euler_xyz_rate_axes",
    "make_T",
    "xyz_rpy_to_T",
    "T_to_xyz_rpy",
    "invert_T",
    "rotvec_from_matrix",
    "matrix_from_rotvec",
    "skew",
]


def _c_s(angle):
    angle = np.asarray(angle, dtype=np.float64)
    return np.cos(angle), np.sin(angle)


def rot_x(angle):
    """Rotation matrices about x, shape ``angle.shape + (3, 3)``."""
    c, s = _c_s(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(c.shape + (3, 3))


def rot_y(angle):
    """Rotation matrices about y, shape ``angle.shape + (3, 3)``."""
    c, s = _c_s(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(c.shape + (3, 3))


def rot_z(angle):
    """Rotation matrices about z, shape ``angle.shape + (3, 3)``."""
    c, s = _c_s(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(c.shape + (3, 3))


def euler_xyz_to_matrix(rpy):
    """Intrinsic XYZ Euler angles to rotation matrices.

    Parameters
    ----------
    rpy : array_like, shape (..., 3)
        Angles ``(rx, ry, rz)`` [rad]; ``R = Rx(rx) Ry(ry) Rz(rz)``.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    """
    rpy = np.asarray(rpy, dtype=np.float64)
    return rot_x(rpy[..., 0]) @ rot_y(rpy[..., 1]) @ rot_z(rpy[..., 2])


def matrix_to_euler_xyz(R):
    """Rotation matrices to intrinsic XYZ Euler angles, shape (..., 3) [rad].

    Inverse of :func:`euler_xyz_to_matrix` for ``|ry| < pi/2``.
    """
    R = np.asarray(R, dtype=np.float64)
    ry = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    rx = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    rz = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return np.stack([rx, ry, rz], axis=-1)


def euler_xyz_rate_axes(rpy):
    """Axes about which each intrinsic XYZ angle rotates, in the outer frame.

    ``omega = E @ d(rpy)/dt`` with ``E[..., :, k]`` the k-th axis: this is
    what the analytic identification Jacobian needs for Euler parameters.

    Returns
    -------
    E : ndarray, shape (..., 3, 3)
        Columns are ``x``, ``Rx(rx) y`` and ``Rx(rx) Ry(ry) z``.
    """
    rpy = np.asarray(rpy, dtype=np.float64)
    Rx = rot_x(rpy[..., 0])
    Rxy = Rx @ rot_y(rpy[..., 1])
    ex = np.broadcast_to(np.array([1.0, 0.0, 0.0]), Rx.shape[:-1])
    return np.stack([ex, Rx[..., :, 1], Rxy[..., :, 2]], axis=-1)


def make_T(R, p):
    """Homogeneous transforms from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def xyz_rpy_to_T(xyz, rpy):
    """Transform from a translation [m] and intrinsic XYZ Euler angles [rad]."""
    return make_T(euler_xyz_to_matrix(rpy), xyz)


def T_to_xyz_rpy(T):
    """Split transforms into translations ``(..., 3)`` and Euler angles ``(..., 3)``."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), matrix_to_euler_xyz(T[..., :3, :3])


def invert_T(T):
    """Inverse of rigid transforms, shape (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def skew(v):
    """Skew-symmetric matrices ``[v]x`` with ``[v]x @ w == cross(v, w)``."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z],
        axis=-1,
    ).reshape(v.shape[:-1] + (3, 3))


def matrix_from_rotvec(w):
    """Rodrigues: rotation vectors ``(..., 3)`` [rad] to matrices ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


_VI, _VJ = np.array([2, 0, 1]), np.array([1, 2, 0])


def rotvec_from_matrix(R):
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)`` [rad].

    The angle is in ``[0, pi]``. Accurate near the identity (the case for
    pose residuals) and near ``pi``, where the axis is taken from the
    symmetric part of ``R`` (at exactly ``pi`` either sign of the axis is a
    valid answer).
    """
    R = np.asarray(R, dtype=np.float64)
    v = 0.5 * (R[..., _VI, _VJ] - R[..., _VJ, _VI])
    s = np.sqrt(np.einsum("...i,...i->...", v, v))
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-12
    scale = np.where(small, 1.0 + th**2 / 6.0, th / np.where(small, 1.0, s))
    w = v * scale[..., None]
    near_pi = c < -0.5
    if near_pi.any():
        # sin(th) is small there and v loses relative accuracy: the axis u
        # follows from (R + R^T) / 2 - c I = (1 - c) u u^T instead.
        Rn, cn, vn, thn = R[near_pi], c[near_pi], v[near_pi], th[near_pi]
        B = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        diag = np.diagonal(B, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(B, k[:, None, None], axis=-1)[..., 0]
        u = col / np.linalg.norm(col, axis=-1, keepdims=True)
        flip = np.einsum("...i,...i->...", u, vn) < 0.0
        u = np.where(flip[:, None], -u, u)
        w = w.copy()
        w[near_pi] = u * thn[:, None]
    return w
