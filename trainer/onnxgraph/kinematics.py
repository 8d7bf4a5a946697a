"""Forward kinematics and the geometric Jacobian as ONNX graph pieces.

There is one definition of the kinematics: the link matrices come from
:func:`runtime.kinematics.link_coefficients` (``L_i = cos(theta_i) C[i,0] +
sin(theta_i) C[i,1] + C[i,2]``) and the joint axes from
:func:`runtime.kinematics.joint_axes_local`, the same functions the numpy
FK and Jacobians use. What is written here is only matrix algebra on them:

- all joints at once: ``[cos theta_i, sin theta_i, 1]`` is one ``Cos`` of
  ``[theta_i, theta_i - pi/2, 0]`` (``theta = sign q + offset``, a MatMul and
  an Add), contracted with the coefficients in one MatMul -> ``(N, dof, 4, 4)``
  (``sin`` as a shifted ``cos`` differs from ``np.sin`` by ~1e-16);
- ``T_world_base`` is folded into the first link's coefficients and
  ``T_flange_tool`` into the last one's (both enter linearly), so the chain is
  ``dof - 1`` MatMuls and ends at the tool frame;
- Jacobian columns ``[s_i z_i x (p - o_i); s_i z_i]`` from the frames before
  each joint: one MatMul gives every ``[s_i z_i, o_i]``, the cross products
  are one outer product and one constant contraction.

Shapes: joints ``(N, dof)`` or ``(N, 1, dof)``; poses ``(N, 1, 4, 4)``;
transposed Jacobian ``(N, dof, rows)`` (rows ``[v; omega]``, first 3 or all 6).
"""

from __future__ import annotations

import math

import numpy as np

from runtime.kinematics import joint_axes_local, link_coefficients
from runtime.robot import RobotModel

from .builder import GraphBuilder

__all__ = ["forward", "position", "jacobian_t"]


def forward(g: GraphBuilder, robot: RobotModel, c: str, *, frames: bool = False):
    """Tool pose ``T_world_tool`` ``(N, 1, 4, 4)`` at joints ``c``.

    With ``frames=True`` returns ``(T, [F_1 .. F_{dof-1}])``: the world frames
    after joints ``1 .. dof-1`` (``(N, 1, 4, 4)`` each), for :func:`jacobian_t`.
    """
    dof = robot.dof
    C = np.array(link_coefficients(robot))  # (dof, 3, 4, 4)
    C[0] = robot.T_world_base @ C[0]
    C[-1] = C[-1] @ robot.T_flange_tool
    S = np.zeros((dof, 3 * dof))
    off = np.zeros(3 * dof)
    for i in range(dof):
        S[i, 3 * i] = S[i, 3 * i + 1] = robot.sign[i]
        off[3 * i] = robot.theta_offset[i]
        off[3 * i + 1] = robot.theta_offset[i] - math.pi / 2  # cos(theta - pi/2) = sin(theta)
    trig = g.op("Cos", g.op("Add", g.matmul(c, g.const(S)), g.const(off)))  # [cos, sin, 1] per joint
    trig = g.reshape(trig, [0, dof, 1, 3])
    links = g.reshape(g.matmul(trig, g.const(C.reshape(dof, 3, 16))), [0, dof, 4, 4])
    parts = [links] if dof == 1 else list(g.op("Split", links, n_out=dof, axis=1))
    F = parts[0]
    chain = [F]
    for L in parts[1:]:
        F = g.matmul(F, L)
        chain.append(F)
    if frames:
        return F, chain[:-1]
    return F


def position(g: GraphBuilder, T: str) -> str:
    """Translation of poses ``(N, 1, 4, 4)`` as rows ``(N, 1, 3)``."""
    return g.reshape(g.slice(T, [2, 3], [0, 3], [3, 4]), [0, 1, 3])


# Cross products and the angular rows from the outer product z4 [r; 1]^T (4x4, flattened):
# (z x r)_k = sum_ij eps_kij z_i r_j, and z_k = (z4 [r; 1]^T)_{k,3}.
_E = np.zeros((16, 6))
for _k, _i, _j in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _E[4 * _i + _j, _k] = 1.0
    _E[4 * _j + _i, _k] = -1.0
for _k in range(3):
    _E[4 * _k + 3, 3 + _k] = 1.0


def jacobian_t(g: GraphBuilder, robot: RobotModel, T: str, frames: list, *, rows: int) -> str:
    """Transposed geometric Jacobian of the tool, ``(N, dof, rows)``, world frame.

    ``T`` and ``frames`` are the outputs of :func:`forward` with ``frames=True``;
    ``rows`` is 3 (linear velocity of the tool point only) or 6 (``[v; omega]``),
    the rows of :func:`runtime.kinematics.jacobian`.
    """
    A = joint_axes_local(robot)  # (dof, 4, 2): [s z, o] of joint i in frame i-1
    p4 = g.slice(T, [3], [3], [4])  # (N, 1, 4, 1): [p; 1]
    # joint 1 hangs on the constant frame 0 = T_world_base: expand it to the batch
    axes = g.op("Expand", g.const((robot.T_world_base @ A[0])[None, None]), g.op("Shape", p4))
    if robot.dof > 1:
        Fs = frames[0] if len(frames) == 1 else g.op("Concat", *frames, axis=1)
        axes = g.op("Concat", axes, g.matmul(Fs, g.const(A[1:])), axis=1)  # (N, dof, 4, 2)
    z4, o4 = g.op("Split", axes, n_out=2, axis=3)  # (N, dof, 4, 1) each: [s z; 0], [o; 1]
    r1 = g.op("Sub", g.op("Add", p4, g.const([[0.0], [0.0], [0.0], [1.0]])), o4)  # [p - o; 1]
    outer = g.matmul(z4, g.op("Transpose", r1, perm=[0, 1, 3, 2]))  # (N, dof, 4, 4)
    return g.matmul(g.reshape(outer, [0, robot.dof, 16]), g.const(_E[:, :rows]))
