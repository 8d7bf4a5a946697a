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

import weakref

import numpy as np

from .errors import InputError
from .robot import RobotModel
from .transforms import euler_xyz_rate_axes, matrix_to_euler_xyz

__all__ = [
    "link_coefficients",
    "joint_axes_local",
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


def link_coefficients(robot: RobotModel) -> np.ndarray:
    """The link transforms as linear functions of ``cos theta`` and ``sin theta``.

    The one definition of the ``dh`` / ``mdh`` link matrices (see the module
    notes): every entry of a link transform is one of ``cos theta``,
    ``sin theta`` or a constant, times a constant, so

    ``F_{i-1} -> F_i = cos(theta_i) C[i, 0] + sin(theta_i) C[i, 1] + C[i, 2]``.

    The numpy kinematics below and the ONNX compensator graph
    (``trainer/onnxgraph``) both build their link matrices from these
    coefficients.

    Returns
    -------
    C : ndarray, shape (dof, 3, 4, 4)
        Coefficients of ``cos theta``, ``sin theta`` and ``1`` per joint
        (translations in m); read-only (cached per robot, which is immutable).
    """
    C = _LINK_COEFFICIENTS.get(robot)
    if C is None:
        C = _link_coefficients(robot)
        C.setflags(write=False)
        _LINK_COEFFICIENTS[robot] = C
    return C


_LINK_COEFFICIENTS: "weakref.WeakKeyDictionary[RobotModel, np.ndarray]" = weakref.WeakKeyDictionary()


def _link_coefficients(robot: RobotModel) -> np.ndarray:
    ca, sa = np.cos(robot.alpha), np.sin(robot.alpha)
    a, d = robot.a, robot.d
    C = np.zeros((robot.dof, 3, 4, 4))
    cos_, sin_, one = C[:, 0], C[:, 1], C[:, 2]
    if robot.convention == "mdh":  # RotX(alpha) TransX(a) RotZ(theta) TransZ(d)
        cos_[:, 0, 0], sin_[:, 0, 1], one[:, 0, 3] = 1.0, -1.0, a
        sin_[:, 1, 0], cos_[:, 1, 1], one[:, 1, 2], one[:, 1, 3] = ca, ca, -sa, -sa * d
        sin_[:, 2, 0], cos_[:, 2, 1], one[:, 2, 2], one[:, 2, 3] = sa, sa, ca, ca * d
    else:  # RotZ(theta) TransZ(d) TransX(a) RotX(alpha)
        cos_[:, 0, 0], sin_[:, 0, 1], sin_[:, 0, 2], cos_[:, 0, 3] = 1.0, -ca, sa, a
        sin_[:, 1, 0], cos_[:, 1, 1], cos_[:, 1, 2], sin_[:, 1, 3] = 1.0, ca, -sa, a
        one[:, 2, 1], one[:, 2, 2], one[:, 2, 3] = sa, ca, d
    one[:, 3, 3] = 1.0
    return C


def joint_axes_local(robot: RobotModel) -> np.ndarray:
    """Joint axes in the frame before each joint, homogeneous, sign applied.

    Joint ``i`` turns about ``z`` of frame ``i-1`` (``dh``) or of frame ``i``
    (``mdh``); for ``mdh`` that axis does not depend on ``theta_i``, so both
    are fixed in frame ``i-1``: ``F_{i-1} @ A[i]`` gives, in the world frame,
    the column ``[sign_i * z_i; 0]`` (the axis, oriented so that ``q`` turns
    positively about it) and ``[o_i; 1]`` (a point on it).

    Returns
    -------
    A : ndarray, shape (dof, 4, 2)
    """
    if robot.convention == "mdh":
        C = link_coefficients(robot)
        if np.any(C[:, :2, :, 2:]):  # pragma: no cover - a property of the mdh table above
            raise AssertionError("mdh link: z axis and origin of frame i must not depend on theta_i")
        A = C[:, 2, :, 2:].copy()
    else:
        A = np.zeros((robot.dof, 4, 2))
        A[:, 2, 0] = 1.0
        A[:, 3, 1] = 1.0
    A[:, :, 0] *= robot.sign[:, None]
    return A


def _links(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Link transforms, joint-major ``(dof, n, 4, 4)`` so each joint's block is contiguous."""
    th = (robot.sign * q + robot.theta_offset).T
    C = link_coefficients(robot)[:, :, None]  # (dof, 3, 1, 4, 4)
    T = np.cos(th)[..., None, None] * C[:, 0]
    T += np.sin(th)[..., None, None] * C[:, 1]
    T += C[:, 2]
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
