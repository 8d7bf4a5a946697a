"""Hybrid iterative compensation (hybrid-gpr paper, Fig. 3): the Python reference.

The offline program was written on the nominal model: for a nominal joint
target ``q`` the robot is meant to reach ``T_des = fk_tool(target_model, q)``.
The calibrated (hybrid) model says where a command ``c`` really goes:

    p_model(c) = fk_tool(model, c)[:3, 3] + residual(c)[:, :3]
    R_model(c) = fk_tool(model, c)[:3, :3]            (orientation residual: below)

The command is the ``c`` whose hybrid-model pose equals ``T_des``. It is found
by a **chord-Newton** iteration, the same one the ONNX graph unrolls
(``trainer/export.py``), so the two agree to rounding:

    J   = jacobian(model, q)                     # (6, dof), computed ONCE at q
    A   = J Jᵀ + λ I                            # 6×6 (3×3 position-only), λ = damping
    c₀  = q
    e_k = [p_des − p_model(c_k);  ½ vee(R_des R_model(c_k)ᵀ − (R_des R_model(c_k)ᵀ)ᵀ) − drot(c_k)]
    c_{k+1} = c_k + Jᵀ A⁻¹ e_k                   # k = 0 .. n_iter − 1

- ``½ vee(M − Mᵀ)`` is ``sin θ · axis`` of the rotation error: the same
  fixed point as the rotation vector (zero iff the rotation is the identity for
  θ < π), without a log map in the graph.
- With a 6-row residual model, ``drot`` (its columns 3:6, rad, world frame) is
  the small rotation the geometric model misses, subtracted to first order.
- For 6 joints ``Jᵀ A⁻¹ = J⁻¹`` (up to λ); for 7 joints the step is the
  minimum-norm one.
- Why the chord and not full Newton: ``J`` changes by O(|c − q|) ≈ 1e-3 rad
  over the correction, so every step shrinks the error by about that factor —
  a 1–5 mm error is below 1 nm after 3 steps on a regular configuration — and
  one Jacobian per command keeps the graph small. Near a singularity the
  contraction is lost; the errors returned here (and the daemon's safety
  envelope) show it.

Position only by default. The papers compensate the TCP position, and the
measured 6D chord iteration is fragile near the wrist singularity (q5 ≈ 0):
on 5,000 random KR300 configurations with the default simulator geometry,
6D reached < 1 µm on 96 % with n_iter = 4 (the rest need joint swings of
tens of degrees — physically the wrong answer), position-only on 99.9 %
(the others sit at the stretched-arm boundary). ``position_only=False`` is
there for pose-measured robots used away from the wrist singularity.

Divergence guard: a row whose command ends further than
``max_correction_rad`` (0.1 rad) from ``q`` on any joint gets ``q`` back
(uncompensated) and ``converged = False`` — the graph does the same with a
``Where``.

Tolerance and cap: ``n_iter`` fixed steps (default 4); the returned
``pos_err_m`` / ``rot_err_rad`` are the hybrid-model errors after the last step,
and ``converged`` is ``pos_err_m <= tol_pos_m`` (default 1 µm) and
``rot_err_rad <= tol_rot_rad`` (default 1 µrad).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from runtime.errors import InputError
from runtime.kinematics import check_q, fk_tool, jacobian
from runtime.robot import RobotModel

__all__ = ["CompensationResult", "hybrid_compensate", "hybrid_pose", "DEFAULT_N_ITER", "DEFAULT_DAMPING",
           "MAX_CORRECTION_RAD"]

DEFAULT_N_ITER = 4
#: A command further than this from the target on any joint [rad] is not a
#: correction but a diverged iteration (stretched arm, singularity): the target
#: is returned unchanged and the row reported as not converged. Real corrections
#: are a few mrad; 0.1 rad (5.7 deg) leaves a wide margin.
MAX_CORRECTION_RAD = 0.1
#: λ of ``J Jᵀ + λ I`` [m² / rad²]; negligible against the 0.01–1 eigenvalues of a
#: regular configuration, keeps the solve finite at a singularity.
DEFAULT_DAMPING = 1e-6

Residual = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class CompensationResult:
    """Result of :func:`hybrid_compensate`.

    Attributes
    ----------
    q_cmd : ndarray, shape (n, dof)
        Joint commands [rad].
    pos_err_m, rot_err_rad : ndarray, shape (n,)
        Hybrid-model pose error left at ``q_cmd`` (position [m], ``|½ vee|`` [rad]).
    converged : ndarray of bool, shape (n,)
    iterations : int
    """

    q_cmd: np.ndarray
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray
    converged: np.ndarray
    iterations: int


def _vee_skew(M: np.ndarray) -> np.ndarray:
    """``½ vee(M − Mᵀ)`` for a stack of 3×3 matrices ``(n, 3, 3)`` -> ``(n, 3)``."""
    return 0.5 * np.stack(
        [M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1
    )


def _residual(residual: Residual | None, c: np.ndarray) -> np.ndarray | None:
    if residual is None:
        return None
    r = np.asarray(residual(c), dtype=float)
    if r.ndim != 2 or r.shape[0] != c.shape[0] or r.shape[1] not in (3, 6):
        raise InputError(f"residual model returned shape {r.shape}; expected ({c.shape[0]}, 3) or ({c.shape[0]}, 6)")
    return r


def hybrid_pose(model: RobotModel, c, residual: Residual | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Hybrid-model tool position ``(n, 3)`` [m], rotation ``(n, 3, 3)`` and orientation residual.

    The orientation residual ``(n, 3)`` [rad] is ``None`` for a position-only model.
    """
    c = check_q(model, c)
    T = fk_tool(model, c)
    r = _residual(residual, c)
    p = T[:, :3, 3] if r is None else T[:, :3, 3] + r[:, :3]
    drot = None if r is None or r.shape[1] < 6 else r[:, 3:6]
    return p, T[:, :3, :3], drot


def _error(model, c, p_des, R_des, residual, rows):
    p, R, drot = hybrid_pose(model, c, residual)
    e_p = p_des - p
    e_r = _vee_skew(R_des @ np.swapaxes(R, 1, 2))
    if drot is not None:
        e_r = e_r - drot
    e = np.concatenate([e_p, e_r], axis=1)
    return e[:, :rows], e_p, e_r


def hybrid_compensate(
    model: RobotModel,
    q,
    *,
    target_model: RobotModel,
    residual: Residual | None = None,
    n_iter: int = DEFAULT_N_ITER,
    position_only: bool = True,
    damping: float = DEFAULT_DAMPING,
    tol_pos_m: float = 1e-6,
    tol_rot_rad: float = 1e-6,
    max_correction_rad: float = MAX_CORRECTION_RAD,
) -> CompensationResult:
    """Joint commands whose hybrid-model pose equals the nominal pose of ``q``.

    Parameters
    ----------
    model : RobotModel
        Identified geometric model, world frame (``Calibration.world_model()``).
    q : array_like, shape (n, dof) or (dof,)
        Nominal joint targets [rad].
    target_model : RobotModel
        The nominal model the program was written on; ``fk_tool(target_model, q)``
        is the desired pose.
    residual : callable, optional
        ``residual(c) -> (n, 3 | 6)``: the learned residual at commands ``c``
        (``estimator.predict``). ``None``: geometric model only.
    n_iter : int
        Fixed number of chord-Newton steps (the ONNX graph unrolls the same count).
    position_only : bool
        Default True: match the position (3 rows, minimum-norm step), as the
        papers compensate; see the module notes for the 6D option.
    damping : float
        λ in ``J Jᵀ + λ I``.
    max_correction_rad : float
        Rows whose command moved further than this on any joint are diverged
        iterations: their command is the target ``q`` itself (uncompensated,
        never a wild command) and they are reported as not converged.

    Returns
    -------
    CompensationResult
    """
    if target_model.dof != model.dof:
        raise InputError(f"target model has {target_model.dof} joints, model has {model.dof}")
    if not (isinstance(n_iter, (int, np.integer)) and 0 <= n_iter <= 100):
        raise InputError(f"n_iter must be an integer in 0..100, got {n_iter!r}")
    q = check_q(model, q)
    T_des = fk_tool(target_model, q)
    p_des, R_des = T_des[:, :3, 3], T_des[:, :3, :3]
    rows = 3 if position_only else 6
    J = jacobian(model, q)[:, :rows]  # (n, rows, dof)
    Jt = np.swapaxes(J, 1, 2)
    A = J @ Jt + damping * np.eye(rows)
    c = q.copy()
    for _ in range(n_iter):
        e, _, _ = _error(model, c, p_des, R_des, residual, rows)
        y = np.linalg.solve(A, e[:, :, None])
        c = c + (Jt @ y)[:, :, 0]
    wild = ~(np.abs(c - q).max(axis=1) <= max_correction_rad)  # NaN counts as wild
    c[wild] = q[wild]
    _, e_p, e_r = _error(model, c, p_des, R_des, residual, rows)
    pos_err = np.linalg.norm(e_p, axis=1)
    rot_err = np.linalg.norm(e_r, axis=1)
    ok = (pos_err <= tol_pos_m) & ~wild
    if not position_only:
        ok &= rot_err <= tol_rot_rad
    return CompensationResult(q_cmd=c, pos_err_m=pos_err, rot_err_rad=rot_err, converged=ok, iterations=int(n_iter))
