"""Forward kinematics and Jacobians for standard and modified DH robots.

Pure numpy, batched over a leading axis ``n``; ``q`` has shape ``(n, dof)``
in radians, positions are metres, everything is expressed in the *world*
frame of the model (the measurement frame: ``T_world_base`` of the robot,
the identity unless a base / tracker transform was identified).

Conventions per joint ``i`` (``theta_i = sign_i * q_i + theta_offset_i``):

- ``dh``:  ``F_i = F_{i-1} RotZ(theta) TransZ(d) TransX(a) RotX(alpha)``;
  joint ``i`` turns about ``z`` of frame ``i-1``.
- ``mdh``: ``F_i = F_{i-1} RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``;
  joint ``i`` turns about ``z`` of frame ``i``.

``F_0 = T_world_base``; the flange is ``F_dof``; the tool is
``F_dof @ T_flange_tool``.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .robot import RobotModel
from .transforms import euler_xyz_rate_axes, matrix_to_euler_xyz

__all__ = [
    "joint_transforms",
    "frames",
    "fk_flange",
    "fk_tool",
    "fk_point",
    "jacobian",
    "identification_jacobian",
    "tool_pose_and_jacobian",
    "check_q",
]


def check_q(robot: RobotModel, q) -> np.ndarray:
    """Validate joint vectors: float64 array of shape ``(n, dof)`` (1-D input becomes ``(1, dof)``).

    Raises
    ------
    InputError
        (a ``ValueError``) when the shape does not fit the robot.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != robot.dof:
        raise InputError(f"q must have shape (n, {robot.dof}) for {robot.name}, got {q.shape}")
    return q


def joint_transforms(robot: RobotModel, q) -> np.ndarray:
    """Per-joint link transforms ``F_{i-1} -> F_i``, shape ``(n, dof, 4, 4)``."""
    return _links(robot, check_q(robot, q)).transpose(1, 0, 2, 3)


def _links(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Link transforms, joint-major ``(dof, n, 4, 4)`` so each joint's block is contiguous."""
    th = (robot.sign * q + robot.theta_offset).T
    ct, st = np.cos(th), np.sin(th)
    ca = np.cos(robot.alpha)[:, None]
    sa = np.sin(robot.alpha)[:, None]
    a = robot.a[:, None]
    d = robot.d[:, None]
    T = np.zeros(th.shape + (4, 4))
    if robot.convention == "mdh":
        T[..., 0, 0] = ct
        T[..., 0, 1] = -st
        T[..., 0, 3] = a
        T[..., 1, 0] = st * ca
        T[..., 1, 1] = ct * ca
        T[..., 1, 2] = -sa
        T[..., 1, 3] = -sa * d
        T[..., 2, 0] = st * sa
        T[..., 2, 1] = ct * sa
        T[..., 2, 2] = ca
        T[..., 2, 3] = ca * d
    else:
        T[..., 0, 0] = ct
        T[..., 0, 1] = -st * ca
        T[..., 0, 2] = st * sa
        T[..., 0, 3] = a * ct
        T[..., 1, 0] = st
        T[..., 1, 1] = ct * ca
        T[..., 1, 2] = -ct * sa
        T[..., 1, 3] = a * st
        T[..., 2, 1] = sa
        T[..., 2, 2] = ca
        T[..., 2, 3] = d
    T[..., 3, 3] = 1.0
    return T


def _frames_joint_major(robot: RobotModel, q) -> np.ndarray:
    """World poses of frames ``0..dof``, joint-major ``(dof + 1, n, 4, 4)``."""
    L = _links(robot, check_q(robot, q))
    dof, n = L.shape[:2]
    F = np.empty((dof + 1, n, 4, 4))
    F[0] = robot.T_world_base
    for i in range(dof):
        np.matmul(F[i], L[i], out=F[i + 1])
    return F


def frames(robot: RobotModel, q) -> np.ndarray:
    """World poses of frames ``0..dof`` (0 is the base), shape ``(n, dof + 1, 4, 4)``."""
    return _frames_joint_major(robot, q).transpose(1, 0, 2, 3)


def fk_flange(robot: RobotModel, q) -> np.ndarray:
    """Flange poses ``T_world_flange``, shape ``(n, 4, 4)``."""
    L = _links(robot, check_q(robot, q))
    T = robot.T_world_base @ L[0]
    for i in range(1, L.shape[0]):
        np.matmul(T, L[i], out=T)
    return T


def fk_tool(robot: RobotModel, q) -> np.ndarray:
    """Tool poses ``T_world_tool``, shape ``(n, 4, 4)``."""
    return fk_flange(robot, q) @ robot.T_flange_tool


def fk_point(robot: RobotModel, q) -> np.ndarray:
    """Tool point (TCP / reflector) positions in the world frame, shape ``(n, 3)`` [m]."""
    T = fk_flange(robot, q)
    return T[:, :3, :3] @ robot.T_flange_tool[:3, 3] + T[:, :3, 3]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` over the last axis of two ``(..., 3)`` arrays, without its per-call overhead."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def _axes(robot: RobotModel, F: np.ndarray):
    """Per joint: (joint axis, point on it, 'alpha/a' axis, point on it), each ``(n, dof, 3)``."""
    if robot.convention == "mdh":
        z, oz = F[:, 1:, :3, 2], F[:, 1:, :3, 3]
        x, ox = F[:, :-1, :3, 0], F[:, :-1, :3, 3]
    else:
        z, oz = F[:, :-1, :3, 2], F[:, :-1, :3, 3]
        x, ox = F[:, 1:, :3, 0], F[:, 1:, :3, 3]
    return z, oz, x, ox


def jacobian(robot: RobotModel, q, *, F=None) -> np.ndarray:
    """Geometric Jacobian of the tool frame, world frame.

    Returns
    -------
    J : ndarray, shape (n, 6, dof)
        Rows ``[v; omega]``: linear velocity of the tool point [m/rad] and
        angular velocity [rad/rad] per unit joint rate.
    """
    if F is None:
        F = frames(robot, q)
    z, oz, _, _ = _axes(robot, F)
    Tf = F[:, -1]
    p = Tf[:, :3, :3] @ robot.T_flange_tool[:3, 3] + Tf[:, :3, 3]
    s = robot.sign[None, :, None]
    J = np.empty((F.shape[0], 6, F.shape[1] - 1))
    J[:, :3] = (_cross(z, p[:, None, :] - oz) * s).transpose(0, 2, 1)
    J[:, 3:] = (z * s).transpose(0, 2, 1)
    return J


def tool_pose_and_jacobian(robot: RobotModel, q) -> tuple[np.ndarray, np.ndarray]:
    """Tool poses and geometric Jacobians in one pass (the inner loop of IK).

    Returns
    -------
    T_world_tool : ndarray, shape (n, 4, 4)
    J : ndarray, shape (n, 6, dof)
        As :func:`jacobian`.
    """
    F = _frames_joint_major(robot, q)
    dof, n = F.shape[0] - 1, F.shape[1]
    T = F[dof] @ robot.T_flange_tool
    Fz = F[1:] if robot.convention == "mdh" else F[:-1]  # frames holding the joint axes
    z = Fz[..., :3, 2] * robot.sign[:, None, None]  # (dof, n, 3)
    r = T[:, :3, 3] - Fz[..., :3, 3]
    J = np.empty((n, 6, dof))
    J[:, :3] = _cross(z, r).transpose(1, 2, 0)
    J[:, 3:] = z.transpose(1, 2, 0)
    return T, J


def identification_jacobian(robot: RobotModel, q, *, F=None) -> np.ndarray:
    """Analytic Jacobian of the tool pose with respect to every model parameter.

    Columns follow :func:`runtime.robot.param_names` (per joint alpha, a,
    theta, d; base x..rz; tool x..rz). Rows are ``[dp; dtheta]``: the
    change of the tool point [m] and the small rotation of the tool frame,
    world frame [rad], per unit parameter change.

    Returns
    -------
    J : ndarray, shape (n, 6, 4 * dof + 12)
    """
    if F is None:
        F = frames(robot, q)
    n, dof = F.shape[0], F.shape[1] - 1
    z, oz, x, ox = _axes(robot, F)
    Tf = F[:, -1]
    Rf = Tf[:, :3, :3]
    p = Rf @ robot.T_flange_tool[:3, 3] + Tf[:, :3, 3]
    P = p[:, None, :]
    J = np.zeros((n, 6, 4 * dof + 12))
    cols = np.zeros((n, dof, 4, 6))
    cols[:, :, 0, :3] = _cross(x, P - ox)  # alpha
    cols[:, :, 0, 3:] = x
    cols[:, :, 1, :3] = x  # a
    cols[:, :, 2, :3] = _cross(z, P - oz)  # theta
    cols[:, :, 2, 3:] = z
    cols[:, :, 3, :3] = z  # d
    J[:, :, : 4 * dof] = cols.reshape(n, 4 * dof, 6).transpose(0, 2, 1)
    # base: T_world_base = Trans(xyz) Rot(rpy)
    b0 = 4 * dof
    tb = robot.T_world_base[:3, 3]
    Eb = euler_xyz_rate_axes(matrix_to_euler_xyz(robot.T_world_base[:3, :3]))
    J[:, :3, b0 : b0 + 3] = np.eye(3)
    J[:, :3, b0 + 3 : b0 + 6] = _cross(Eb.T[None, :, :], (p - tb)[:, None, :]).transpose(0, 2, 1)
    J[:, 3:, b0 + 3 : b0 + 6] = Eb
    # tool: T_flange_tool = Trans(xyz) Rot(rpy); the tool point moves with xyz only
    t0 = b0 + 6
    Et = euler_xyz_rate_axes(matrix_to_euler_xyz(robot.T_flange_tool[:3, :3]))
    J[:, :3, t0 : t0 + 3] = Rf
    J[:, 3:, t0 + 3 : t0 + 6] = Rf @ Et
    return J
