"""Inverse kinematics, held to the forward kinematics and to geometry.

Round trips FK(q) -> IK(seed near q) must give q back; for redundant
problems (7 joints, or position-only) the seed is moved off q along the
row space of the task Jacobian, so q is the solution nearest the seed and
must come back too, and for a general seed the answer must be the nearest
solution (seed - q orthogonal to the null space). The ``converged`` flag
is checked against an independent evaluation of the pose error (scipy's
rotation angle), the branch against the sign of det J, the limits against
the robot file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synthetic_robots import synthetic_6r_dh, synthetic_7r
from runtime import kinematics as K
from runtime.errors import InputError
from runtime.ik import IKResult, config_sign, ik
from runtime.robot import RobotModel, load_robot
from runtime.transforms import xyz_rpy_to_T

ROBOT_FILES = sorted((Path(__file__).resolve().parent.parent / "models" / "robots").glob("*.toml"))
D = np.deg2rad


ROBOTS = [load_robot(p) for p in ROBOT_FILES] + [synthetic_7r(), synthetic_6r_dh()]
R6 = [r for r in ROBOTS if r.dof == 6]
R7 = [r for r in ROBOTS if r.dof == 7]
assert R6 and R7, "the synthetic robots guarantee a 6- and a 7-joint arm"


def ids(robots):
    return [r.name for r in robots]


def hadamard(J: np.ndarray) -> np.ndarray:
    """``|det J| / prod(column norms)`` of square Jacobians: 0 at a singularity, at most 1."""
    return np.abs(np.linalg.det(J)) / np.prod(np.linalg.norm(J, axis=1), axis=1)


def inner_q(robot: RobotModel, n: int, rng, margin: float = 0.05) -> np.ndarray:
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return rng.uniform(lo + margin * (hi - lo), hi - margin * (hi - lo), (n, robot.dof))


def pose_errors(robot: RobotModel, q: np.ndarray, target: np.ndarray):
    """Position [m] and rotation angle [rad] errors, the angle computed by scipy."""
    T = K.fk_tool(robot, q)
    pos = np.linalg.norm(T[:, :3, 3] - target[:, :3, 3], axis=1)
    rot = Rotation.from_matrix(target[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2)).magnitude()
    return pos, rot


def well_conditioned(robot: RobotModel, n: int, rng, thr: float = 0.01) -> np.ndarray:
    q = inner_q(robot, 30 * n, rng)
    J = K.jacobian(robot, q)
    if robot.dof == 6:
        good = hadamard(J) > thr
    else:
        s = np.linalg.svd(J, compute_uv=False)
        good = s[:, -1] / s[:, 0] > thr
    q = q[good][:n]
    assert q.shape[0] == n
    return q


def row_space_offset(J: np.ndarray, size: float, rng) -> np.ndarray:
    """A joint offset in the row space of ``J`` (``(n, r, dof)``), largest component ``size``."""
    d = np.einsum("nij,ni->nj", J, rng.normal(size=J.shape[:2]))
    return d * (size / np.abs(d).max(axis=1, keepdims=True))


def null_space(J: np.ndarray) -> np.ndarray:
    """Orthonormal null-space bases of ``J`` (``(n, r, dof)`` of full row rank), ``(n, dof, dof - r)``."""
    _, _, Vt = np.linalg.svd(J)
    return np.swapaxes(Vt[:, J.shape[1] :], 1, 2)


# -- round trips ----------------------------------------------------------------------
@pytest.mark.parametrize("robot", R6, ids=ids(R6))
def test_round_trip_6_joints_full_pose(robot):
    rng = np.random.default_rng(1)
    q = well_conditioned(robot, 60, rng)
    seed = q + rng.uniform(-0.01, 0.01, q.shape)
    assert np.all(config_sign(robot, seed) == config_sign(robot, q))
    res = ik(robot, K.fk_tool(robot, q), seed)
    assert isinstance(res, IKResult)
    assert res.q.shape == q.shape and res.converged.shape == (60,)
    assert res.converged.all() and res.branch_kept.all()
    np.testing.assert_allclose(res.q, q, rtol=0, atol=1e-9)
    assert res.pos_err.max() <= 1e-9 and res.rot_err.max() <= 1e-9
    pos, rot = pose_errors(robot, res.q, K.fk_tool(robot, q))
    assert pos.max() <= 1e-9 and rot.max() <= 1e-9
    assert res.iterations.max() <= 15


@pytest.mark.parametrize("robot", R7, ids=ids(R7))
def test_round_trip_7_joints_full_pose(robot):
    rng = np.random.default_rng(2)
    q = well_conditioned(robot, 60, rng)
    J = K.jacobian(robot, q)
    seed = q + row_space_offset(J, 0.01, rng)  # q is the solution nearest this seed
    res = ik(robot, K.fk_tool(robot, q), seed)
    assert res.converged.all() and res.branch_kept.all()
    np.testing.assert_allclose(res.q, q, rtol=0, atol=1e-9)


@pytest.mark.parametrize("robot", ROBOTS, ids=ids(ROBOTS))
def test_round_trip_position_only(robot):
    rng = np.random.default_rng(3)
    q = well_conditioned(robot, 60, rng)
    J = K.jacobian(robot, q)[:, :3]
    seed = q + row_space_offset(J, 0.01, rng)
    p = K.fk_point(robot, q)
    res = ik(robot, p, seed, position_only=True)
    assert res.converged.all() and res.branch_kept.all()
    np.testing.assert_allclose(res.q, q, rtol=0, atol=1e-9)
    assert np.all(res.rot_err == 0.0)
    np.testing.assert_allclose(K.fk_point(robot, res.q), p, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "robot,position_only",
    [(r, False) for r in R7] + [(r, True) for r in ROBOTS],
    ids=[f"{r.name}-pose" for r in R7] + [f"{r.name}-point" for r in ROBOTS],
)
def test_redundant_answer_is_the_solution_nearest_the_seed(robot, position_only):
    rng = np.random.default_rng(4)
    q = well_conditioned(robot, 40, rng)
    seed = q + rng.uniform(-0.02, 0.02, q.shape)  # with a null-space component this time
    target = K.fk_point(robot, q) if position_only else K.fk_tool(robot, q)
    res = ik(robot, target, seed, position_only=position_only)
    assert res.converged.all()
    J = K.jacobian(robot, res.q)
    N = null_space(J[:, :3] if position_only else J)
    # first-order optimality of min |q - seed| on the solution manifold
    resid = np.einsum("nji,nj->ni", N, res.q - seed)
    assert np.abs(resid).max() < 1e-7
    # and it did move in the null space: q itself is not the answer
    assert np.abs(res.q - q).max() > 1e-3


@pytest.mark.parametrize("robot", R6[:2] + R7[:1], ids=ids(R6[:2] + R7[:1]))
def test_weights_do_not_change_an_exact_solution(robot):
    rng = np.random.default_rng(5)
    q = well_conditioned(robot, 20, rng)
    J = K.jacobian(robot, q)
    seed = q + row_space_offset(J, 0.01, rng)
    res = ik(robot, K.fk_tool(robot, q), seed, weights=[1.0, 1.0, 1.0, 0.2, 0.2, 0.2])
    assert res.converged.all()
    np.testing.assert_allclose(res.q, q, rtol=0, atol=1e-9)


# -- honesty: the flags say what FK says ------------------------------------------------------
@pytest.mark.parametrize("robot", ROBOTS, ids=ids(ROBOTS))
def test_converged_flag_is_honest(robot):
    rng = np.random.default_rng(6)
    n = 150
    q = inner_q(robot, n, rng)
    target = K.fk_tool(robot, q)
    seed = inner_q(robot, n, rng, margin=0.0)  # unrelated seeds: many will fail
    far = rng.normal(size=(20, 3))
    unreachable = target[:20].copy()
    unreachable[:, :3, 3] = robot.T_world_base[:3, 3] + 20.0 * far / np.linalg.norm(far, axis=1, keepdims=True)
    target = np.concatenate([target, unreachable])
    seed = np.concatenate([seed, seed[:20]])
    res = ik(robot, target, seed, max_iter=60)
    assert np.isfinite(res.q).all() and res.q.shape == (n + 20, robot.dof)
    pos, rot = pose_errors(robot, res.q, target)
    # reported errors are the real ones, converged or not
    np.testing.assert_allclose(res.pos_err, pos, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.rot_err, rot, rtol=1e-6, atol=1e-12)
    c = res.converged
    assert np.all(robot.within_limits(res.q))
    assert np.all(pos[c] <= 1e-9) and np.all(rot[c] <= 1e-9)
    assert np.all(c == ((pos <= 1e-9) & (rot <= 1e-9) & res.branch_kept))
    assert not c[n:].any() and np.all(res.pos_err[n:] > 15.0)
    assert 0.2 < c[:n].mean() < 1.0  # the batch really holds both kinds
    if robot.dof == 6:
        s0, s = config_sign(robot, np.clip(seed, *robot.limits.T)), config_sign(robot, res.q)
        assert np.all((s0 == 0) | (s == 0) | (s == s0))
        assert np.all(res.branch_kept == ((s0 == 0) | (s == 0) | (s == s0)))


def test_unreachable_single_target_reports_not_converged():
    robot = R6[0]
    q = inner_q(robot, 1, np.random.default_rng(7))[0]
    T = K.fk_tool(robot, q)[0]
    T[:3, 3] += [0.0, 0.0, 50.0]
    res = ik(robot, T, q)
    assert not res.converged[0]
    assert res.pos_err[0] > 45.0
    assert res.iterations[0] < 100  # stalls early rather than burning max_iter
    res = ik(robot, T[:3, 3], q, position_only=True)
    assert not res.converged[0] and res.pos_err[0] > 45.0


# -- limits ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("robot", ROBOTS, ids=ids(ROBOTS))
def test_limits_are_respected(robot):
    rng = np.random.default_rng(8)
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    q = inner_q(robot, 80, rng, margin=0.0)
    # half the targets come from configurations beyond a limit
    j = rng.integers(0, robot.dof, 40)
    q[np.arange(40), j] = np.where(rng.random(40) < 0.5, lo[j] - 0.3, hi[j] + 0.3)
    seed = q + rng.uniform(-0.05, 0.05, q.shape)
    seed[::3] = np.where(rng.random((len(seed[::3]), robot.dof)) < 0.5, lo - 1.0, hi + 1.0)  # seeds beyond limits
    target = K.fk_tool(robot, q)
    res = ik(robot, target, seed, max_iter=50)
    assert np.all((res.q >= lo) & (res.q <= hi))
    pos, rot = pose_errors(robot, res.q, target)
    assert np.all(pos[res.converged] <= 1e-9) and np.all(rot[res.converged] <= 1e-9)
    # within-limit targets with a near seed are all reached
    near = np.ones(80, dtype=bool)
    near[:40] = False
    near[::3] = False
    assert res.converged[near].mean() > 0.8


def test_solution_on_a_limit_is_reached():
    robot = next(r for r in R6 if np.ptp(r.limits[1]) < 2 * np.pi)  # a joint that really stops
    rng = np.random.default_rng(9)
    for _ in range(50):
        q = inner_q(robot, 1, rng, margin=0.2)[0]
        q[1] = robot.limits[1, 1]  # joint 2 exactly at its upper limit
        if hadamard(K.jacobian(robot, q))[0] > 0.01:
            break
    seed = q.copy()
    seed[1] -= 0.05
    seed[[0, 3]] += 0.02
    res = ik(robot, K.fk_tool(robot, q), seed)
    assert res.converged[0]
    np.testing.assert_allclose(res.q[0], q, rtol=0, atol=1e-9)


# -- branch -------------------------------------------------------------------------------------------
def singular_value_of_joint(robot: RobotModel, q0: np.ndarray, j: int) -> float:
    """A value of joint ``j`` (others as in ``q0``) where det J changes sign, found by scan and bisection."""
    lo, hi = robot.limits[j]
    grid = np.linspace(lo + 0.2, hi - 0.2, 2001)
    qs = np.tile(q0, (grid.size, 1))
    qs[:, j] = grid
    s = np.sign(np.linalg.det(K.jacobian(robot, qs)))
    k = np.flatnonzero(s[:-1] * s[1:] < 0)
    assert k.size, f"no sign change of det J along joint {j + 1}"
    k = k[np.argmin(np.abs(grid[k] - 0.5 * (lo + hi)))]
    a, b = grid[k], grid[k + 1]
    qa = q0.copy()
    for _ in range(60):
        qa[j] = 0.5 * (a + b)
        if np.sign(np.linalg.det(K.jacobian(robot, qa))[0]) == s[k]:
            a = qa[j]
        else:
            b = qa[j]
    return 0.5 * (a + b)


@pytest.mark.parametrize("position_only", [False, True], ids=["pose", "point"])
@pytest.mark.parametrize("joint", [2, 4], ids=["elbow", "wrist"])
@pytest.mark.parametrize("robot", R6, ids=ids(R6))
def test_branch_is_kept_even_if_the_other_branch_is_closer(robot, joint, position_only):
    rng = np.random.default_rng(10)
    q0 = inner_q(robot, 1, rng, margin=0.25)[0]
    qs = singular_value_of_joint(robot, q0, joint)
    seed, q_other = q0.copy(), q0.copy()
    seed[joint] = qs + 0.06
    q_other[joint] = qs - 0.03  # the target's solution across the singularity, 0.09 rad away
    s_seed, s_other = config_sign(robot, np.stack([seed, q_other]))
    assert s_seed != 0 and s_other == -s_seed
    target = K.fk_point(robot, q_other) if position_only else K.fk_tool(robot, q_other)
    res = ik(robot, target, seed, position_only=position_only)
    assert res.branch_kept[0]
    assert config_sign(robot, res.q)[0] in (0.0, s_seed)
    assert np.abs(res.q[0] - q_other).max() > 0.01  # not flipped onto the nearer solution
    if not res.converged[0]:
        assert max(res.pos_err[0], res.rot_err[0]) > 1e-9
    elif joint == 4 and not position_only:
        # the wrist-flipped partner on the seed's branch (q4 + pi, -q5, q6 + pi) is far away
        assert np.linalg.norm(res.q[0] - seed) > 1.0


@pytest.mark.parametrize("robot", R6, ids=ids(R6))
def test_same_branch_large_move_converges_on_the_branch(robot):
    rng = np.random.default_rng(11)
    q = well_conditioned(robot, 40, rng, thr=0.02)
    seed = q + rng.uniform(-0.15, 0.15, q.shape)
    keep = config_sign(robot, seed) == config_sign(robot, q)
    res = ik(robot, K.fk_tool(robot, q[keep]), seed[keep])
    assert res.converged.mean() > 0.9
    assert np.all(config_sign(robot, res.q) == config_sign(robot, seed[keep]))


# -- singular seeds --------------------------------------------------------------------------------
@pytest.mark.parametrize("robot", R6, ids=ids(R6))
def test_seed_at_a_singularity_does_not_crash(robot):
    rng = np.random.default_rng(12)
    q0 = inner_q(robot, 1, rng, margin=0.25)[0]
    seed = q0.copy()
    seed[4] = singular_value_of_joint(robot, q0, 4)  # wrist singularity
    assert config_sign(robot, seed)[0] == 0
    q = seed + rng.uniform(-0.05, 0.05, 6)
    res = ik(robot, K.fk_tool(robot, q), seed)
    assert np.isfinite(res.q).all() and robot.within_limits(res.q).all()
    assert res.converged[0] and res.branch_kept[0]
    res = ik(robot, K.fk_point(robot, q), seed, position_only=True)
    assert res.converged[0]
    res = ik(robot, K.fk_tool(robot, seed), seed)  # the seed is the answer
    assert res.converged[0] and res.iterations[0] == 0


@pytest.mark.parametrize("robot", R7, ids=ids(R7))
def test_7_joints_stretched_seed_does_not_crash(robot):
    seed = np.clip(np.zeros(7), *robot.limits.T)  # arm straight: every 6x6 minor is singular
    q = np.full(7, 0.3)
    for position_only in (False, True):
        target = K.fk_point(robot, q) if position_only else K.fk_tool(robot, q)
        res = ik(robot, target, seed, position_only=position_only)
        assert np.isfinite(res.q).all() and robot.within_limits(res.q).all()
        assert res.converged[0]


# -- batching, inputs ----------------------------------------------------------------------------
@pytest.mark.parametrize("robot", R6[:1] + R7[:1], ids=ids(R6[:1] + R7[:1]))
def test_batch_equals_one_by_one(robot):
    rng = np.random.default_rng(13)
    q = inner_q(robot, 12, rng)
    seed = q + rng.uniform(-0.3, 0.3, q.shape)
    target = K.fk_tool(robot, q)
    res = ik(robot, target, seed, max_iter=40)
    for i in range(12):
        one = ik(robot, target[i], seed[i], max_iter=40)
        np.testing.assert_allclose(one.q[0], res.q[i], rtol=0, atol=1e-12)
        assert one.converged[0] == res.converged[i]
        assert one.iterations[0] == res.iterations[i]


def test_seed_broadcast_and_inputs_not_mutated():
    robot = R6[0]
    rng = np.random.default_rng(14)
    q = inner_q(robot, 5, rng)
    target = K.fk_tool(robot, q)
    seed = q.mean(axis=0)
    t0, s0 = target.copy(), seed.copy()
    a = ik(robot, target, seed)
    b = ik(robot, target, np.tile(seed, (5, 1)))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(target, t0)
    np.testing.assert_array_equal(seed, s0)


def test_empty_batch():
    robot = R7[0]
    res = ik(robot, np.zeros((0, 4, 4)), np.zeros(7))
    assert res.q.shape == (0, 7) and res.converged.shape == (0,)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(target=np.eye(4)[:3]), r"target must have shape \(n, 4, 4\)"),
        (dict(target=np.zeros((2, 3))), r"target must have shape \(n, 4, 4\)"),
        (dict(target=np.diag([1.0, 2.0, 1.0, 1.0])), r"target\[0\]: rotation part is not a proper rotation"),
        (dict(target=np.diag([1.0, -1.0, 1.0, 1.0])), r"target\[0\]: rotation part is not a proper rotation"),
        (dict(target=np.full((4, 4), np.nan)), r"target\[0\]: not finite"),
        (dict(target=np.zeros((2, 4)), position_only=True), r"position-only target must have shape \(n, 3\)"),
        (dict(q_seed=np.zeros(5)), r"q_seed must have shape \(6,\)"),
        (dict(q_seed=np.zeros((3, 6))), r"q_seed must have shape"),
        (dict(q_seed=np.full(6, np.inf)), r"q_seed: not finite"),
        (dict(weights=[1.0, 1.0, 1.0]), r"weights must be 6 positive"),
        (dict(weights=[1.0, 1.0, 1.0, 1.0, 1.0, 0.0]), r"weights must be 6 positive"),
        (dict(max_iter=-1), r"max_iter must be an integer"),
        (dict(damping=0.0), r"damping must be a finite number > 0"),
        (dict(tol_pos_m=float("nan")), r"tol_pos_m must be"),
    ],
)
def test_bad_input_raises_input_error(kwargs, match):
    robot = R6[0]
    args = dict(target=np.eye(4), q_seed=np.zeros(6))
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        ik(robot, args.pop("target"), args.pop("q_seed"), **args)
