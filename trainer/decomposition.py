"""Motion decomposition measurement (bpnn paper, section 3): m + n measurements give m x n poses.

API
---
::

    default_split(dof) -> int                                   # 3 for 6 joints, 4 for 7
    group_indices(dof, split=None) -> (idx1, idx2)              # 0-based joint indices
    plan_decomposition(robot, q_ref, q_group1, q_group2, split=None) -> DecompositionPlan
        q_ref (dof,) rad; q_group1 (m, k) rad: joints 1..k; q_group2 (n, dof - k) rad: joints k+1..dof
    plan.configurations        (1 + m + n, dof)  what to measure, in this row order:
                               row 0 = q_ref, rows 1..m = group 1 moving, rows m+1..m+n = group 2 moving
    plan.composed_q            (m * n, dof)      row i * n + j = (q_group1[i], q_group2[j])
    compose(plan, T_measured, *, q_measured=None, atol_rad=1e-6) -> (q (m * n, dof), T (m * n, 4, 4))
        T_measured (1 + m + n, 4, 4): the measured tool poses at plan.configurations, same row order
    sample_groups(robot, m, n, *, rng, q_ref, split=None, region=None, admissible=None)
        -> (q_group1 (m, k), q_group2 (n, dof - k)), uniform over the region (default: joint limits)
    group_grid(robot, counts, *, group, split=None, region=None) -> (prod(counts), k_group)
        a full grid over one group's joints (the paper's 5 x 5 x 5 and 7 x 5 x 5)
    poses_from_measurements(meas) -> (n, 4, 4)                  # pose / smr3 Measurements
    pose_errors(T_a, T_b) -> (pos_m (n,), rot_rad (n,))

Typical use (simulated; a real robot is measured at ``plan.configurations``)::

    q1, q2 = sample_groups(robot, 125, 175, rng=rng, q_ref=q_ref, admissible=sim.admissible)
    plan = plan_decomposition(robot, q_ref, q1, q2)
    meas = sim.measure(plan.configurations, "pose", rng=rng)
    q, T = compose(plan, poses_from_measurements(meas), q_measured=meas.q)   # 21,875 poses

The algebra and where it holds
------------------------------
Split the joints into a proximal group ``u = (q_1 .. q_k)`` and a distal group
``v = (q_{k+1} .. q_dof)``. A serial chain measured in a fixed frame ``W``
with a tool frame ``C`` rigidly attached to the last link has

    T_W_C(u, v) = X · U(u) · V(v) · Y

with ``X = T_W_base`` (any fixed transform: base registration, tracker
frame), ``U(u) = A_1(q_1) … A_k(q_k)``, ``V(v) = A_{k+1}(q_{k+1}) … A_dof(q_dof)``
and ``Y = T_flange_tool`` (any fixed transform: the measured point or SMR
frame need not be known). With ``q0 = (ũ, ṽ)``, ``q1 = (u, ṽ)``, ``q2 = (ũ, v)``:

    T1 T0⁻¹ T2 = X U(u) V(ṽ) Y · Y⁻¹ V(ṽ)⁻¹ U(ũ)⁻¹ X⁻¹ · X U(ũ) V(v) Y = X U(u) V(v) Y = T(u, v)

exactly (up to rounding), whatever ``X``, ``Y`` and the link transforms are,
as long as

1. every ``A_i`` depends on its own joint only: any geometric error (DH /
   MDH parameters, base, tool) and any per-joint transmission error
   ``q_i -> q_i + δ_i(q_i)`` (the simulator's gear errors) keep this;
   a constant thermal state (uniform scaling of every translation) keeps
   it too, being a similarity ``S A_i S⁻¹`` link by link;
2. the groups are contiguous blocks of the chain, the first one proximal:
   ``split = k`` means joints ``1..k`` and ``k+1..dof``; the pose with the
   *proximal* group moved stands on the *left* (``T1 T0⁻¹ T2``; the other
   order is wrong for a serial arm — a test shows it);
3. all poses are full 6-D poses (position and orientation) of the same
   tool frame, in the same fixed frame (base-registered or tracker; the
   tracker must not move between the measurements);
4. the joints of the fixed group in ``q1`` / ``q2`` are *exactly* those of
   ``q0`` (a difference ``δ`` shows up as ``J δ``).

What breaks it is any error that couples the groups: gravity-dependent
joint compliance ``δq = c τ(q)`` (the torque on joints 2 and 3 depends on the
wrist, the torque on the wrist joints on joints 2 and 3), thermal drift
between the measurements, and measurement noise (three noisy poses compose
into one; the orientation noise of ``T0`` and ``T2`` is levered by the arm).
``docs/motion-decomposition.md`` has the measured size of each
(``bench/decomposition.py``).

Position-only data cannot be composed (``R1`` and ``R0`` enter the
position of the composed pose: ``p = p1 + R1 R0ᵀ (p2 − p0)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from runtime.errors import InputError
from runtime.robot import RobotModel
from runtime.transforms import invert_T, make_T, rotvec_from_matrix

__all__ = [
    "DecompositionPlan",
    "default_split",
    "group_indices",
    "plan_decomposition",
    "compose",
    "sample_groups",
    "group_grid",
    "poses_from_measurements",
    "pose_errors",
]

_ORTHO_TOL = 1e-6


def default_split(dof: int) -> int:
    """Size of the proximal group by default: all but the last three joints (the wrist), at least 1.

    6 joints: joints 1-3 and 4-6 (the paper's split); 7 joints: 1-4 and 5-7.
    """
    if dof < 2:
        raise InputError(f"motion decomposition needs at least 2 joints, got {dof}")
    return max(1, dof - 3)


def _check_split(dof: int, split) -> int:
    if split is None:
        return default_split(dof)
    if isinstance(split, bool) or not isinstance(split, (int, np.integer)):
        raise InputError(
            f"split must be an integer k (joints 1..k and k+1..{dof}), got {split!r}; "
            "the groups must be contiguous blocks of the chain, the first one proximal"
        )
    k = int(split)
    if not 1 <= k <= dof - 1:
        raise InputError(f"split must be in 1..{dof - 1} for {dof} joints, got {k}")
    return k


def group_indices(dof: int, split=None) -> tuple[np.ndarray, np.ndarray]:
    """0-based joint indices of the proximal (group 1) and distal (group 2) group."""
    k = _check_split(dof, split)
    return np.arange(k), np.arange(k, dof)


@dataclass(frozen=True, eq=False)
class DecompositionPlan:
    """The m + n (+1) configurations of a decomposition measurement.

    Attributes
    ----------
    q_ref : ndarray, shape (dof,)
        Reference configuration ``q0`` [rad].
    q_group1 : ndarray, shape (m, k)
        Values of joints ``1..k`` (the proximal group) [rad].
    q_group2 : ndarray, shape (n, dof - k)
        Values of joints ``k+1..dof`` (the distal group) [rad].
    split : int
        ``k``.
    """

    q_ref: np.ndarray
    q_group1: np.ndarray
    q_group2: np.ndarray
    split: int

    @property
    def dof(self) -> int:
        return int(self.q_ref.shape[0])

    @property
    def m(self) -> int:
        return int(self.q_group1.shape[0])

    @property
    def n(self) -> int:
        return int(self.q_group2.shape[0])

    @property
    def n_measurements(self) -> int:
        return 1 + self.m + self.n

    @property
    def configurations(self) -> np.ndarray:
        """What to measure, shape (1 + m + n, dof) [rad]: ``q0``, then group 1 moving, then group 2 moving."""
        k = self.split
        Q = np.tile(self.q_ref, (self.n_measurements, 1))
        Q[1 : 1 + self.m, :k] = self.q_group1
        Q[1 + self.m :, k:] = self.q_group2
        return Q

    @property
    def composed_q(self) -> np.ndarray:
        """Joints of the composed poses, shape (m * n, dof) [rad].

        Row ``i * n + j`` is ``(q_group1[i], q_group2[j])``.
        """
        return _combine(self.q_group1, self.q_group2)


def _combine(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    m, n = u.shape[0], v.shape[0]
    return np.concatenate([np.repeat(u, n, axis=0), np.tile(v, (m, 1))], axis=1)


def _joint_array(name: str, a, width: int) -> np.ndarray:
    try:
        x = np.array(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: not a numeric array") from None
    if x.ndim == 1 and width == 1 and name != "q_ref":
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != width or x.shape[0] < 1:
        raise InputError(f"{name}: expected shape (rows >= 1, {width}) [rad], got {x.shape}")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: row {int(np.flatnonzero(bad)[0])} is not finite")
    return x


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def plan_decomposition(robot: RobotModel, q_ref, q_group1, q_group2, split=None) -> DecompositionPlan:
    """Plan a decomposition measurement.

    Parameters
    ----------
    robot : RobotModel
        For the number of joints and the joint limits.
    q_ref : array_like, shape (dof,)
        Reference configuration ``q0`` [rad].
    q_group1 : array_like, shape (m, k)
        Configurations of joints ``1..k`` [rad] (measured with joints ``k+1..dof`` at ``q_ref``).
    q_group2 : array_like, shape (n, dof - k)
        Configurations of joints ``k+1..dof`` [rad] (measured with joints ``1..k`` at ``q_ref``).
    split : int, optional
        ``k``; default :func:`default_split`.

    Returns
    -------
    DecompositionPlan

    Raises
    ------
    InputError
        Wrong shapes, non-finite values, or a measured configuration outside
        the joint limits (the message names the row and joint).
    """
    dof = robot.dof
    k = _check_split(dof, split)
    q0 = np.array(q_ref, dtype=np.float64) if np.ndim(q_ref) else np.array([q_ref], dtype=np.float64)
    if q0.ndim == 2 and q0.shape[0] == 1:
        q0 = q0[0]
    if q0.shape != (dof,) or not np.isfinite(q0).all():
        raise InputError(f"q_ref: expected {dof} finite joint angles [rad], got shape {q0.shape}")
    u = _joint_array("q_group1", q_group1, k)
    v = _joint_array("q_group2", q_group2, dof - k)
    plan = DecompositionPlan(q_ref=_ro(q0), q_group1=_ro(u), q_group2=_ro(v), split=k)
    Q = plan.configurations
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    out = (Q < lo - 1e-12) | (Q > hi + 1e-12)
    if out.any():
        r, j = (int(x[0]) for x in np.nonzero(out))
        what = "q_ref" if r == 0 else f"q_group1[{r - 1}]" if r <= plan.m else f"q_group2[{r - 1 - plan.m}]"
        raise InputError(
            f"{what}: joint {j + 1} = {math.degrees(Q[r, j]):.6g} deg is outside the limits "
            f"[{math.degrees(lo[j]):g}, {math.degrees(hi[j]):g}] deg of {robot.name}"
        )
    return plan


def _check_poses(name: str, T, n: int) -> np.ndarray:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: not a numeric array") from None
    if T.shape != (n, 4, 4):
        raise InputError(f"{name}: expected shape ({n}, 4, 4) (one tool pose per planned configuration), got {T.shape}")
    bad = ~np.isfinite(T).reshape(n, -1).all(axis=1)
    if bad.any():
        raise InputError(f"{name}[{int(np.flatnonzero(bad)[0])}]: not finite")
    R = T[:, :3, :3]
    dev = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bottom = np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = (dev > _ORTHO_TOL) | (np.linalg.det(R) < 0) | (bottom > 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}[{i}]: not a rigid transform (max |RᵀR - I| = {dev[i]:.3g}, bottom row {T[i, 3]})")
    return T


def compose(plan: DecompositionPlan, T_measured, *, q_measured=None, atol_rad: float = 1e-6):
    """Compose the measured poses into ``m * n`` poses: ``T_ij = T1_i T0⁻¹ T2_j`` (bpnn paper, eq. 5).

    Parameters
    ----------
    plan : DecompositionPlan
    T_measured : array_like, shape (1 + m + n, 4, 4)
        Measured tool poses ``T_world_tool`` [m] at ``plan.configurations``
        (same row order), all in one fixed frame.
    q_measured : array_like, shape (1 + m + n, dof), optional
        The joints actually recorded with the measurements (e.g. a file
        rounded to 1e-6 deg). When given they must agree with the plan within
        ``atol_rad``, and the composed joints are built from them.
    atol_rad : float

    Returns
    -------
    q : ndarray, shape (m * n, dof)
        Joints of the composed poses [rad]; row ``i * n + j`` is group 1 of
        measurement ``1 + i`` with group 2 of measurement ``1 + m + j``.
    T : ndarray, shape (m * n, 4, 4)
        Composed tool poses, same frame as the measurements.

    Raises
    ------
    InputError
        Wrong shapes, non-finite or non-rigid poses, or joints that do not
        follow the plan.
    """
    if not isinstance(plan, DecompositionPlan):
        raise InputError(f"plan must be a DecompositionPlan, got {type(plan).__name__}")
    N, m, k = plan.n_measurements, plan.m, plan.split
    T = _check_poses("T_measured", T_measured, N)
    if q_measured is None:
        u, v = plan.q_group1, plan.q_group2
    else:
        Q = _joint_array("q_measured", q_measured, plan.dof)
        if Q.shape[0] != N:
            raise InputError(f"q_measured: expected {N} rows (the planned configurations), got {Q.shape[0]}")
        dev = np.abs(Q - plan.configurations)
        if dev.max() > atol_rad:
            r, j = np.unravel_index(int(np.argmax(dev)), dev.shape)
            raise InputError(
                f"q_measured[{r}]: joint {j + 1} differs from the plan by {dev[r, j]:.3g} rad "
                f"(> {atol_rad:g}); measure the planned configurations in the planned order"
            )
        u, v = Q[1 : 1 + m, :k], Q[1 + m :, k:]
    A = T[1 : 1 + m] @ invert_T(T[0])  # (m, 4, 4): T1_i T0⁻¹
    Tc = (A[:, None] @ T[None, 1 + m :]).reshape(-1, 4, 4)
    Tc[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return _combine(np.asarray(u), np.asarray(v)), Tc


def _bounds(robot: RobotModel, region) -> np.ndarray:
    if region is None:
        return np.array(robot.limits, dtype=np.float64)
    if hasattr(region, "bounds"):
        return np.asarray(region.bounds(robot), dtype=np.float64)
    b = np.asarray(region, dtype=np.float64)
    if b.shape != (robot.dof, 2) or not np.isfinite(b).all() or not np.all(b[:, 0] <= b[:, 1]):
        raise InputError(f"region must be a Region or bounds of shape ({robot.dof}, 2) [rad] with low <= high")
    return b


def sample_groups(robot: RobotModel, m: int, n: int, *, rng: np.random.Generator, q_ref, split=None,
                  region=None, admissible: Callable[[np.ndarray], np.ndarray] | None = None,
                  max_draws: int = 200):
    """Uniform random configurations of each group over a region.

    Parameters
    ----------
    robot : RobotModel
    m, n : int
        Number of configurations of group 1 (joints ``1..k``) and group 2.
    rng : numpy.random.Generator
    q_ref : array_like, shape (dof,)
        Reference configuration [rad]; with ``admissible`` the measured
        configurations (``q_ref`` with one group replaced) are checked.
    split : int, optional
    region : Region or array_like of shape (dof, 2) [rad], optional
        Default: the joint limits.
    admissible : callable, optional
        ``admissible(Q (r, dof)) -> bool (r,)`` (e.g. ``SimulatedRobot.admissible``):
        draws whose measured configuration is not admissible are replaced.
        The composed configurations are never visited and are not checked.
    max_draws : int
        Give up after this many times the requested number of draws.

    Returns
    -------
    q_group1 : ndarray, shape (m, k)
    q_group2 : ndarray, shape (n, dof - k)
    """
    dof = robot.dof
    idx1, idx2 = group_indices(dof, split)
    q0 = np.asarray(q_ref, dtype=np.float64).reshape(-1)
    if q0.shape != (dof,) or not np.isfinite(q0).all():
        raise InputError(f"q_ref: expected {dof} finite joint angles [rad], got shape {np.shape(q_ref)}")
    b = _bounds(robot, region)
    out = []
    for count, idx, name in ((m, idx1, "group 1"), (n, idx2, "group 2")):
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise InputError(f"number of {name} configurations must be an integer >= 1, got {count!r}")
        got, tried, chunks = 0, 0, []
        while got < count:
            r = max(64, 2 * (count - got))
            x = b[idx, 0] + rng.random((r, idx.size)) * (b[idx, 1] - b[idx, 0])
            tried += r
            if admissible is not None:
                Q = np.tile(q0, (r, 1))
                Q[:, idx] = x
                x = x[np.asarray(admissible(Q), dtype=bool)]
            x = x[: count - got]
            chunks.append(x)
            got += x.shape[0]
            if got < count and tried > max_draws * count:
                raise InputError(
                    f"{name}: only {got} of {tried} random configurations are admissible with the other "
                    "joints at q_ref; choose another reference or a larger region"
                )
        out.append(np.concatenate(chunks, axis=0))
    return out[0], out[1]


def group_grid(robot: RobotModel, counts, *, group: int, split=None, region=None) -> np.ndarray:
    """A full grid over one group's joints, bounds included (``np.linspace`` per joint).

    Parameters
    ----------
    robot : RobotModel
    counts : sequence of int
        Grid points per joint of the group (e.g. ``(5, 5, 5)``).
    group : {1, 2}
    split : int, optional
    region : Region or array_like of shape (dof, 2) [rad], optional

    Returns
    -------
    q : ndarray, shape (prod(counts), k_group) [rad]
        The first joint varies slowest.
    """
    if group not in (1, 2):
        raise InputError(f"group must be 1 or 2, got {group!r}")
    idx = group_indices(robot.dof, split)[group - 1]
    counts = tuple(counts)
    if len(counts) != idx.size or any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 1
                                       for c in counts):
        raise InputError(f"counts: expected {idx.size} integers >= 1 (one per joint of group {group}), got {counts!r}")
    b = _bounds(robot, region)[idx]
    axes = [np.linspace(lo, hi, c) if c > 1 else np.array([0.5 * (lo + hi)]) for (lo, hi), c in zip(b, counts)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in mesh], axis=1)


def poses_from_measurements(meas) -> np.ndarray:
    """Tool poses ``(n, 4, 4)`` of pose or smr3 :class:`~runtime.measurements.Measurements`."""
    if getattr(meas, "R", None) is None or getattr(meas, "p", None) is None:
        kind = getattr(meas, "kind", type(meas).__name__)
        raise InputError(
            f"motion decomposition needs full poses (kind pose or smr3), got {kind!r}: "
            "the orientation of T1 and T0 enters the composed position"
        )
    return make_T(meas.R, meas.p)


def pose_errors(T_a, T_b) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and orientation [rad] distance of two stacks of poses ``(n, 4, 4)``."""
    T_a = np.asarray(T_a, dtype=np.float64)
    T_b = np.asarray(T_b, dtype=np.float64)
    dp = np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=1)
    dr = np.linalg.norm(rotvec_from_matrix(T_a[:, :3, :3] @ np.swapaxes(T_b[:, :3, :3], 1, 2)), axis=1)
    return dp, dr
