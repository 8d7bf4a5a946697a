"""Inverse kinematics: damped least squares, batched, locked to the seed's branch.

Pure numpy. All ``n`` targets iterate together (finished ones are masked
out), so a thousand targets cost little more than one.

Method (Levenberg-Marquardt style damped least squares):

- error in the world frame: ``e = [p_target - p; rotvec(R_target R^T)]``
  (position-only: the first three rows), rows scaled by ``weights``;
- step ``dq = beta c + J^T (J J^T + lam I)^-1 (e - beta J c)`` with
  ``c = q_seed - q``: the damped minimum-norm step that, for redundant
  problems, also pulls the null-space motion back toward the seed, so the
  answer is the solution locally nearest to the seed (``beta = damping /
  (damping + lam)`` fades the pull out while the damping is high);
- adaptive damping ``lam`` per target, starting at ``min(damping, |e|^2)``:
  a step is accepted only if it lowers the weighted error (and keeps the
  branch), then ``lam`` shrinks a hundredfold and to at most the new
  ``|e|^2`` (down to ``1e-12``: Gauss-Newton, quadratic convergence near
  the solution); otherwise ``lam`` grows tenfold and the step is retried.
  A target stops when the tolerances are met and ``q`` is settled (the
  error is far below tolerance, or a further step no longer moves the
  joints: for redundant problems the pull toward the seed has settled), or
  when it has stalled: ``lam`` above ``1e8``, or less than 0.1 % progress
  in 10 iterations (an unreachable target, or one blocked by a limit or
  the branch);
- steps are scaled so no joint moves more than ``max_step_rad``; joints at a
  limit whose step points outward are frozen for that step, and the result
  is clipped to ``robot.limits``.

Branch locking. The *configuration sign* is the sign of a determinant that
changes only where the arm passes a singularity:

- 6 joints, full pose *and* position-only: ``det`` of the 6x6 geometric
  Jacobian (independent of reference point and world frame; it flips at the
  shoulder, elbow and wrist singularities of a 6R arm, which is what a
  controller's configuration / status bits describe). Position-only is
  redundant here (3 equations), so the pull toward the seed applies too;
- other square problems (e.g. 3 joints, position-only): ``det`` of the task
  Jacobian;
- redundant arms (7 joints): there is no discrete branch (generically the
  singular set does not cut the joint space into pieces); minimum-norm
  steps and the pull toward the seed return the solution nearest the seed,
  and ``branch_kept`` is true.

A step that would change the sign is rejected. A configuration within
``1e-10`` (Hadamard ratio ``|det| / prod(column norms)``) of a singularity
has no sign: it may be reached but not crossed; a seed at a singularity
takes the branch of the first non-singular configuration it reaches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .kinematics import jacobian, tool_pose_and_jacobian
from .robot import RobotModel
from .transforms import rotvec_from_matrix

__all__ = ["IKResult", "ik", "config_sign"]

_LAM_MIN = 1e-12
_DOWN = 0.01
_LAM_MAX = 1e8
_SING_TOL = 1e-10
_STALL_EVERY = 10
_STALL_REL = 1e-3
_ORTHO_TOL = 1e-6


@dataclass(frozen=True)
class IKResult:
    """Result of :func:`ik` for ``n`` targets.

    Attributes
    ----------
    q : ndarray, shape (n, dof)
        Joint solution [rad] (the best iterate if not converged), within limits.
    converged : ndarray, shape (n,), bool
        Position and orientation errors below tolerance, within joint limits
        and on the seed's branch.
    iterations : ndarray, shape (n,), int
        Iterations spent (accepted and rejected steps).
    pos_err : ndarray, shape (n,)
        Final tool point position error [m].
    rot_err : ndarray, shape (n,)
        Final orientation error [rad] (0 for position-only).
    branch_kept : ndarray, shape (n,), bool
        The configuration sign of ``q`` equals the seed's (true where either
        is singular or the problem has no discrete branch).
    """

    q: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    branch_kept: np.ndarray


# -- input checks --------------------------------------------------------------
def _check_target(target, position_only: bool) -> np.ndarray:
    t = np.asarray(target, dtype=np.float64)
    if position_only:
        if t.ndim == 1:
            t = t[None, :]
        if t.ndim != 2 or t.shape[1] != 3:
            raise InputError(f"position-only target must have shape (n, 3) [m], got {t.shape}")
    else:
        if t.ndim == 2:
            t = t[None]
        if t.ndim != 3 or t.shape[1:] != (4, 4):
            raise InputError(f"target must have shape (n, 4, 4) (tool poses, world frame), got {t.shape}")
    bad = ~np.isfinite(t).reshape(t.shape[0], -1).all(axis=1) if t.size else np.zeros(0, dtype=bool)
    if bad.any():
        raise InputError(f"target[{int(np.flatnonzero(bad)[0])}]: not finite")
    if not position_only and t.shape[0]:
        R = t[:, :3, :3]
        dev = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
        bad = (dev > _ORTHO_TOL) | (det < 0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(
                f"target[{i}]: rotation part is not a proper rotation "
                f"(max |R^T R - I| = {dev[i]:.3g}, det = {det[i]:.6g})"
            )
    return t


def _check_seed(robot: RobotModel, q_seed, n: int) -> np.ndarray:
    q = np.asarray(q_seed, dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != robot.dof or q.shape[0] not in (1, n):
        raise InputError(f"q_seed must have shape ({robot.dof},), (1, {robot.dof}) or ({n}, {robot.dof}), got {q.shape}")
    if not np.isfinite(q).all():
        raise InputError("q_seed: not finite")
    return np.array(np.broadcast_to(q, (n, robot.dof)))


def _check_weights(weights, rows: int) -> np.ndarray:
    if weights is None:
        return np.ones(rows)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (rows,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError(f"weights must be {rows} positive finite numbers (x, y, z[, rx, ry, rz]), got {weights!r}")
    return w


def _check_number(name: str, v, *, positive: bool) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        x = float("nan")
    if not np.isfinite(x) or (x <= 0 if positive else x < 0):
        raise InputError(f"{name} must be a finite number {'>' if positive else '>='} 0, got {v!r}")
    return x


# -- configuration sign ----------------------------------------------------------
def _det_sign(M: np.ndarray) -> np.ndarray:
    """Sign of ``det M`` (``(m, k, k)``), 0 where the Hadamard ratio is below the singular tolerance."""
    det = np.linalg.det(M)
    norms = np.sqrt(np.prod(np.einsum("mij,mij->mj", M, M), axis=1))
    ratio = np.abs(det) / np.where(norms > 0, norms, 1.0)
    return np.where((norms > 0) & (ratio > _SING_TOL), np.sign(det), 0.0)


class _Config:
    """Which determinant defines the branch (see the module docstring)."""

    def __init__(self, dof: int, rows: int):
        self.mode = "full" if dof == 6 else "task" if dof == rows else None

    def sign(self, J_full: np.ndarray, J_task: np.ndarray) -> np.ndarray:
        if self.mode == "full":
            return _det_sign(J_full)
        if self.mode == "task":
            return _det_sign(J_task)
        return np.zeros(J_full.shape[0])


def config_sign(robot: RobotModel, q) -> np.ndarray:
    """Configuration sign of joint vectors for a 6-joint robot (``+1``, ``-1``; 0 at a singularity).

    The sign of the determinant of the 6x6 geometric Jacobian: two
    configurations with different signs lie on different branches
    (shoulder / elbow / wrist), which :func:`ik` never crosses.

    Parameters
    ----------
    q : array_like, shape (n, 6)
        Joint angles [rad].

    Returns
    -------
    s : ndarray, shape (n,)
    """
    if robot.dof != 6:
        raise InputError(f"config_sign needs a 6-joint robot, {robot.name} has {robot.dof}")
    return _det_sign(jacobian(robot, q))


# -- the solver -------------------------------------------------------------------
def _evaluate(robot, q, tgt, position_only, w):
    """Weighted error, task Jacobian, full Jacobian and the unweighted error norms at ``q``."""
    T, J = tool_pose_and_jacobian(robot, q)
    if position_only:
        e = tgt - T[:, :3, 3]
        Jt = J[:, :3]
        rot = np.zeros(q.shape[0])
    else:
        e = np.empty((q.shape[0], 6))
        e[:, :3] = tgt[:, :3, 3] - T[:, :3, 3]
        e[:, 3:] = rotvec_from_matrix(tgt[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2))
        Jt = J
        rot = np.sqrt(np.einsum("mi,mi->m", e[:, 3:], e[:, 3:]))
    pos = np.sqrt(np.einsum("mi,mi->m", e[:, :3], e[:, :3]))
    return e * w, Jt * w[:, None], J, pos, rot


def _step(Jw, ew, c, lam, beta):
    """Damped step ``beta c + J^T (J J^T + lam I)^-1 (e - beta J c)``, batched."""
    r = Jw.shape[1]
    JT = np.swapaxes(Jw, 1, 2)
    A = Jw @ JT
    A[:, np.arange(r), np.arange(r)] += lam[:, None]
    bc = beta[:, None] * c
    rhs = ew - (Jw @ bc[..., None])[..., 0]
    y = np.linalg.solve(A, rhs[..., None])
    return bc + (JT @ y)[..., 0]


def ik(
    robot: RobotModel,
    target,
    q_seed,
    *,
    position_only: bool = False,
    tol_pos_m: float = 1e-9,
    tol_rot_rad: float = 1e-9,
    max_iter: int = 100,
    damping: float = 1e-3,
    max_step_rad: float = 0.2,
    weights=None,
) -> IKResult:
    """Inverse kinematics of the tool frame, batched over ``n`` targets.

    Parameters
    ----------
    robot : RobotModel
    target : array_like, shape (n, 4, 4) or (n, 3)
        Tool poses ``T_world_tool`` [m], or tool points [m] when
        ``position_only``; a single ``(4, 4)`` / ``(3,)`` target is ``n = 1``.
    q_seed : array_like, shape (n, dof) or (dof,)
        Start configuration [rad]; it fixes the branch. Clipped to the limits.
    position_only : bool
        Solve for the tool point only (3 equations, redundant for 6 joints).
    tol_pos_m, tol_rot_rad : float
        Convergence tolerances on the position [m] and orientation [rad] error.
    max_iter : int
        Iteration limit (accepted and rejected steps count).
    damping : float
        Largest initial damping ``lam`` [m^2 in weighted units]; adapted per
        target (a target close to its seed starts lower).
    max_step_rad : float
        Largest change of any joint in one step [rad].
    weights : array_like, shape (6,) or (3,), optional
        Row weights of ``[x, y, z, rx, ry, rz]``: the default ones make
        1 rad of orientation error weigh like 1 m of position error.

    Returns
    -------
    IKResult
        With ``q`` of shape ``(n, dof)``. Never raises on unreachable
        targets: they come back with ``converged`` false.

    Raises
    ------
    InputError
        On wrongly shaped or non-finite input, or a target whose rotation
        is not a proper rotation matrix.
    """
    rows = 3 if position_only else 6
    tgt = _check_target(target, position_only)
    n, dof = tgt.shape[0], robot.dof
    seed = _check_seed(robot, q_seed, n)
    w = _check_weights(weights, rows)
    tol_pos_m = _check_number("tol_pos_m", tol_pos_m, positive=False)
    tol_rot_rad = _check_number("tol_rot_rad", tol_rot_rad, positive=False)
    damping = _check_number("damping", damping, positive=True)
    max_step_rad = _check_number("max_step_rad", max_step_rad, positive=True)
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise InputError(f"max_iter must be an integer >= 0, got {max_iter!r}")
    max_iter = int(max_iter)

    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    q = np.clip(seed, lo, hi)
    step_tol = max(tol_pos_m, tol_rot_rad)
    redundant = rows < dof

    ew, Jw, J, pos, rot = _evaluate(robot, q, tgt, position_only, w)
    cfg = _Config(dof, rows)
    sign0 = cfg.sign(J, Jw)
    # results, filled in as targets finish
    Q, POS, ROT, SIGN = q.copy(), pos.copy(), rot.copy(), sign0.copy()
    ITERS = np.zeros(n, dtype=np.int64)

    # the working set: unfinished targets only, compacted when some finish
    widx = np.flatnonzero((pos > tol_pos_m) | (rot > tol_rot_rad))  # a solved seed is done
    sub = widx.size < n
    q_ref = q[widx] if sub else q.copy()
    q, tgt_w = (q[widx], tgt[widx]) if sub else (q, tgt)
    ew, Jw, J, pos, rot = (a[widx] for a in (ew, Jw, J, pos, rot)) if sub else (ew, Jw, J, pos, rot)
    ref = sign0[widx]  # the branch to keep (0: not yet known, the seed is singular)
    s_cur = ref.copy()
    merit = np.einsum("mi,mi->m", ew, ew)
    # damping: at most `damping`, and no more than the squared error, so a
    # target already close to its seed starts (and ends) as Gauss-Newton
    lam = np.maximum(np.minimum(damping, merit), _LAM_MIN)
    checkpoint = merit.copy()  # for the stall test every _STALL_EVERY iterations

    for it in range(1, max_iter + 1):
        if widx.size == 0:
            break
        beta = damping / (damping + lam)
        c = q_ref - q
        d = _step(Jw, ew, c, lam, beta)
        # joints at a limit whose step points outward: freeze them and redo the step
        at_lo, at_hi = q <= lo, q >= hi
        if at_lo.any() or at_hi.any():
            blocked = (at_lo & (d < 0)) | (at_hi & (d > 0))
            rb = np.flatnonzero(blocked.any(axis=1))
        else:
            rb = ()
        if len(rb):
            free = ~blocked[rb]
            d[rb] = _step(Jw[rb] * free[:, None, :], ew[rb], c[rb] * free, lam[rb], beta[rb]) * free
        big = np.abs(d).max(axis=1)
        d *= np.minimum(1.0, max_step_rad / np.where(big > 0, big, 1.0))[:, None]
        q_new = np.clip(q + d, lo, hi)

        ew_n, Jw_n, J_n, pos_n, rot_n = _evaluate(robot, q_new, tgt_w, position_only, w)
        merit_n = np.einsum("mi,mi->m", ew_n, ew_n)
        s_n = cfg.sign(J_n, Jw_n)
        branch_ok = (ref == 0) | (s_n == 0) | (s_n == ref)
        tiny = (pos_n <= 0.25 * tol_pos_m) & (rot_n <= 0.25 * tol_rot_rad)
        ok = branch_ok & ((merit_n < merit) | tiny) & np.isfinite(merit_n)

        # polish: a target is done once a step no longer moves the joints (one
        # step after the tolerance is met, so q itself is accurate, and for
        # redundant problems the pull toward the seed has settled)
        moved = np.where(ok, np.abs(q_new - q).max(axis=1), np.inf)
        if ok.all():
            q, ew, Jw, J, pos, rot, merit, s_cur = q_new, ew_n, Jw_n, J_n, pos_n, rot_n, merit_n, s_n
            ref = np.where(ref == 0, s_n, ref)
            lam = np.maximum(np.minimum(lam * _DOWN, merit), _LAM_MIN)
        elif not ok.any():
            lam = lam * 10.0
        else:
            o1, o2 = ok[:, None], ok[:, None, None]
            q = np.where(o1, q_new, q)
            ew = np.where(o1, ew_n, ew)
            Jw = np.where(o2, Jw_n, Jw)
            J = np.where(o2, J_n, J)
            pos = np.where(ok, pos_n, pos)
            rot = np.where(ok, rot_n, rot)
            merit = np.where(ok, merit_n, merit)
            s_cur = np.where(ok, s_n, s_cur)
            ref = np.where(ok & (ref == 0), s_n, ref)
            lam = np.where(ok, np.maximum(np.minimum(lam * _DOWN, merit), _LAM_MIN), lam * 10.0)

        settled = moved <= step_tol
        if not redundant:
            # far below tolerance already: q is as accurate as the pose, no polish step needed
            settled |= (pos <= 1e-3 * tol_pos_m) & (rot <= 1e-3 * tol_rot_rad)
        done = ((pos <= tol_pos_m) & (rot <= tol_rot_rad) & settled) | (lam > _LAM_MAX)
        if it % _STALL_EVERY == 0:
            # no real progress for a while: a local minimum (unreachable target,
            # or one blocked by a limit or the branch)
            done |= merit > (1.0 - _STALL_REL) * checkpoint
            checkpoint = merit
        if it == max_iter:
            done[:] = True
        if done.any():
            g = widx[done]
            Q[g], POS[g], ROT[g], SIGN[g], ITERS[g] = q[done], pos[done], rot[done], s_cur[done], it
            k = ~done
            widx, q, q_ref, tgt_w = widx[k], q[k], q_ref[k], tgt_w[k]
            ew, Jw, J, pos, rot, merit = ew[k], Jw[k], J[k], pos[k], rot[k], merit[k]
            ref, s_cur, lam, checkpoint = ref[k], s_cur[k], lam[k], checkpoint[k]

    branch_kept = (sign0 == 0) | (SIGN == 0) | (SIGN == sign0)
    within = robot.within_limits(Q) if n else np.zeros(0, dtype=bool)
    converged = (POS <= tol_pos_m) & (ROT <= tol_rot_rad) & within & branch_kept & np.isfinite(Q).all(axis=1)
    return IKResult(q=Q, converged=converged, iterations=ITERS, pos_err=POS, rot_err=ROT, branch_kept=branch_kept)
