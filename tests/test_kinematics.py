"""Forward kinematics, Jacobians and rigid transforms, held to things outside them.

- the analytic geometric and identification Jacobians against central
  finite differences of the forward kinematics, every column, position and
  orientation rows, on perturbed robots with non-zero base and tool rotations;
- the batched FK against a second implementation written here (a product of
  elementary rotations and translations, one configuration at a time);
- a configuration worked out by hand on the KR300's published table;
- transforms against scipy's independent ``Rotation`` and against
  finite differences, with hypothesis for the round trips.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from synthetic_robots import synthetic_6r_dh, synthetic_7r
from runtime import kinematics as K
from runtime.errors import InputError
from runtime.robot import RobotModel, load_robot
from runtime.transforms import (
    euler_xyz_rate_axes,
    euler_xyz_to_matrix,
    invert_T,
    make_T,
    matrix_from_rotvec,
    matrix_to_euler_xyz,
    rot_x,
    rot_z,
    rotvec_from_matrix,
    skew,
    xyz_rpy_to_T,
)

ROBOT_FILES = sorted((Path(__file__).resolve().parent.parent / "models" / "robots").glob("*.toml"))
D = np.deg2rad
HYP = settings(max_examples=60, deadline=None, derandomize=True)


def all_robots() -> list[RobotModel]:
    return [load_robot(p) for p in ROBOT_FILES] + [synthetic_7r(), synthetic_6r_dh()]


ROBOTS = all_robots()
IDS = [r.name for r in ROBOTS]


def perturbed(robot: RobotModel, seed: int) -> RobotModel:
    """The robot with every parameter disturbed, and a base and tool rotated about all axes."""
    rng = np.random.default_rng(seed)
    v = robot.to_vector().copy()
    dof = robot.dof
    j = v[: 4 * dof].reshape(dof, 4)
    j[:, [0, 2]] += rng.normal(0.0, 0.02, (dof, 2))  # alpha, theta [rad]
    j[:, [1, 3]] += rng.normal(0.0, 0.005, (dof, 2))  # a, d [m]
    v[: 4 * dof] = j.ravel()
    v[4 * dof : 4 * dof + 3] = rng.uniform(-1.0, 1.0, 3)  # base xyz [m]
    v[4 * dof + 3 : 4 * dof + 6] = rng.uniform(-0.6, 0.6, 3)  # base rpy [rad]
    v[4 * dof + 6 : 4 * dof + 9] += rng.normal(0.0, 0.05, 3)  # tool xyz [m]
    v[4 * dof + 9 :] = rng.uniform(-0.5, 0.5, 3)  # tool rpy [rad]
    return robot.with_vector(v)


def random_q(robot: RobotModel, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return rng.uniform(lo, hi, (n, robot.dof))


def pose_delta(T_plus: np.ndarray, T_minus: np.ndarray, h: float) -> np.ndarray:
    """Central difference of tool poses: ``[dp; dtheta]`` per unit parameter, world frame, ``(n, 6)``."""
    dp = (T_plus[:, :3, 3] - T_minus[:, :3, 3]) / (2 * h)
    dth = rotvec_from_matrix(T_plus[:, :3, :3] @ np.swapaxes(T_minus[:, :3, :3], 1, 2)) / (2 * h)
    return np.concatenate([dp, dth], axis=1)


# -- Jacobians vs finite differences -------------------------------------------------
@pytest.mark.parametrize("robot", ROBOTS, ids=IDS)
def test_identification_jacobian_matches_finite_differences(robot):
    rob = perturbed(robot, seed=11)
    assert np.abs(matrix_to_euler_xyz(rob.T_world_base[:3, :3])).min() > 0.01  # base really rotated
    q = random_q(rob, 6, seed=12)
    J = K.identification_jacobian(rob, q)
    assert J.shape == (6, 6, rob.n_params)
    v = rob.to_vector()
    h = 1e-6
    for k in range(rob.n_params):
        e = np.zeros_like(v)
        e[k] = h
        Tp = K.fk_tool(rob.with_vector(v + e), q)
        Tm = K.fk_tool(rob.with_vector(v - e), q)
        fd = pose_delta(Tp, Tm, h)
        np.testing.assert_allclose(J[:, :, k], fd, rtol=0, atol=1e-7, err_msg=rob.param_names()[k])


@pytest.mark.parametrize("robot", ROBOTS, ids=IDS)
def test_geometric_jacobian_matches_finite_differences(robot):
    rob = perturbed(robot, seed=21)
    q = random_q(rob, 8, seed=22)
    J = K.jacobian(rob, q)
    assert J.shape == (8, 6, rob.dof)
    h = 1e-6
    for j in range(rob.dof):
        e = np.zeros(rob.dof)
        e[j] = h
        fd = pose_delta(K.fk_tool(rob, q + e), K.fk_tool(rob, q - e), h)
        np.testing.assert_allclose(J[:, :, j], fd, rtol=0, atol=1e-7, err_msg=f"joint {j + 1}")


@pytest.mark.parametrize("robot", ROBOTS, ids=IDS)
def test_tool_pose_and_jacobian_agree_with_separate_calls(robot):
    rob = perturbed(robot, seed=31)
    q = random_q(rob, 5, seed=32)
    T, J = K.tool_pose_and_jacobian(rob, q)
    np.testing.assert_allclose(T, K.fk_tool(rob, q), rtol=0, atol=1e-14)
    np.testing.assert_allclose(J, K.jacobian(rob, q), rtol=0, atol=1e-14)


# -- forward kinematics -----------------------------------------------------------------
def _elem(R3: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R3
    return T


def _trans(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def fk_reference(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Tool pose of one configuration as a plain product of elementary transforms."""
    T = np.array(robot.T_world_base)
    for i in range(robot.dof):
        th = robot.sign[i] * q[i] + robot.theta_offset[i]
        if robot.convention == "mdh":
            T = T @ _elem(rot_x(robot.alpha[i])) @ _trans(x=robot.a[i]) @ _elem(rot_z(th)) @ _trans(z=robot.d[i])
        else:
            T = T @ _elem(rot_z(th)) @ _trans(z=robot.d[i]) @ _trans(x=robot.a[i]) @ _elem(rot_x(robot.alpha[i]))
    return T @ robot.T_flange_tool


@pytest.mark.parametrize("robot", ROBOTS, ids=IDS)
def test_fk_matches_elementary_product(robot):
    rob = perturbed(robot, seed=41)
    q = random_q(rob, 20, seed=42)
    ref = np.stack([fk_reference(rob, qi) for qi in q])
    np.testing.assert_allclose(K.fk_tool(rob, q), ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("robot", ROBOTS, ids=IDS)
def test_frames_flange_tool_point_are_consistent(robot):
    rob = perturbed(robot, seed=51)
    q = random_q(rob, 10, seed=52)
    F = K.frames(rob, q)
    assert F.shape == (10, rob.dof + 1, 4, 4)
    np.testing.assert_allclose(F[:, 0], np.broadcast_to(rob.T_world_base, (10, 4, 4)), atol=0)
    np.testing.assert_allclose(F[:, -1], K.fk_flange(rob, q), rtol=0, atol=1e-14)
    T_tool = K.fk_tool(rob, q)
    np.testing.assert_allclose(T_tool, K.fk_flange(rob, q) @ rob.T_flange_tool, rtol=0, atol=1e-14)
    np.testing.assert_allclose(K.fk_point(rob, q), T_tool[:, :3, 3], rtol=0, atol=1e-14)
    # each link transform takes frame i-1 to frame i
    L = K.joint_transforms(rob, q)
    np.testing.assert_allclose(F[:, :-1] @ L, F[:, 1:], rtol=0, atol=1e-14)
    # and all frames are rigid
    R = F[..., :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-13)


@pytest.mark.parametrize("robot", ROBOTS, ids=IDS)
def test_batched_equals_per_row(robot):
    rob = perturbed(robot, seed=61)
    q = random_q(rob, 7, seed=62)
    for f in (K.fk_tool, K.fk_point, K.frames, K.jacobian, K.identification_jacobian):
        batch = f(rob, q)
        rows = np.concatenate([f(rob, qi) for qi in q])  # 1-D input is one row
        np.testing.assert_allclose(batch, rows, rtol=0, atol=1e-13, err_msg=f.__name__)


def test_fk_does_not_mutate_input():
    rob = ROBOTS[0]
    q = random_q(rob, 4, seed=71)
    q0 = q.copy()
    K.fk_tool(rob, q)
    K.identification_jacobian(rob, q)
    np.testing.assert_array_equal(q, q0)


def test_kr300_hand_computed_pose():
    """KR300 R2500, modified DH (file table), at KUKA's A2 = -90, A3 = +90 position.

    Worked by hand from the table: the upper arm (1150) points up from the
    shoulder at (350, 0, 675), the forearm offset (-41) comes down along it,
    the forearm (1000), the wrist-to-flange distance (240) and the tool
    (180) all run along +x, and the tool z axis is world +x.
    """
    path = [p for p in ROBOT_FILES if p.stem == "kuka-kr300-r2500"]
    assert path, "the built-in KR300 file ships with the repository"
    rob = load_robot(path[0])
    T = K.fk_tool(rob, D([0.0, -90.0, 90.0, 0.0, 0.0, 0.0]))[0]
    np.testing.assert_allclose(T[:3, 3], [1.770, 0.0, 1.784], rtol=0, atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("robot", ROBOTS[:1] + ROBOTS[-2:], ids=IDS[:1] + IDS[-2:])
def test_check_q_rejects_wrong_width(robot):
    bad = np.zeros((3, robot.dof + 1))
    with pytest.raises(InputError, match=rf"q must have shape \(n, {robot.dof}\) for {robot.name}, got \(3, {robot.dof + 1}\)"):
        K.fk_tool(robot, bad)
    with pytest.raises(ValueError):  # InputError is a ValueError for callers that catch that
        K.jacobian(robot, np.zeros((2, 2, robot.dof)))
    assert K.check_q(robot, np.zeros(robot.dof)).shape == (1, robot.dof)


# -- transforms -------------------------------------------------------------------------------
angle = st.floats(-np.pi + 1e-6, np.pi - 1e-6)
pitch = st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)


@HYP
@given(rx=angle, ry=pitch, rz=angle)
def test_euler_round_trip_and_scipy(rx, ry, rz):
    rpy = np.array([rx, ry, rz])
    R = euler_xyz_to_matrix(rpy)
    np.testing.assert_allclose(R, Rotation.from_euler("XYZ", rpy).as_matrix(), atol=1e-14)  # intrinsic XYZ
    np.testing.assert_allclose(matrix_to_euler_xyz(R), rpy, atol=1e-9)


def test_euler_batched_shapes():
    rng = np.random.default_rng(81)
    rpy = rng.uniform(-1.0, 1.0, (4, 5, 3))
    R = euler_xyz_to_matrix(rpy)
    assert R.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(matrix_to_euler_xyz(R), rpy, atol=1e-12)


@HYP
@given(
    axis=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda a: np.linalg.norm(a) > 0.1),
    th=st.one_of(
        st.floats(0.0, np.pi - 1e-9),
        st.sampled_from([0.0, 1e-15, 1e-12, 1e-8, 1e-6, np.pi - 1e-6, np.pi - 1e-9, np.pi - 1e-12]),
    ),
)
def test_rotvec_round_trip_and_scipy(axis, th):
    u = np.array(axis) / np.linalg.norm(axis)
    w = u * th
    R = matrix_from_rotvec(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    w2 = rotvec_from_matrix(R)
    np.testing.assert_allclose(w2, w, atol=1e-9)
    np.testing.assert_allclose(matrix_from_rotvec(w2), R, atol=1e-14)


def test_rotvec_at_exactly_pi_is_a_valid_answer():
    for u in np.eye(3).tolist() + [[1 / np.sqrt(3)] * 3]:
        R = Rotation.from_rotvec(np.pi * np.array(u)).as_matrix()
        w = rotvec_from_matrix(R)
        assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-12)
        np.testing.assert_allclose(matrix_from_rotvec(w), R, atol=1e-12)


def test_rotvec_batched_and_not_mutating():
    rng = np.random.default_rng(82)
    w = rng.normal(size=(50, 3))
    w *= rng.uniform(0.0, np.pi - 1e-3, (50, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    R = matrix_from_rotvec(w)
    R0 = R.copy()
    np.testing.assert_allclose(rotvec_from_matrix(R), w, atol=1e-12)
    np.testing.assert_array_equal(R, R0)


@HYP
@given(
    rpy=st.tuples(angle, pitch, angle),
    p=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5)),
)
def test_invert_T(rpy, p):
    T = xyz_rpy_to_T(np.array(p), np.array(rpy))
    Ti = invert_T(T)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-12)


@HYP
@given(rx=angle, ry=pitch, rz=angle)
def test_euler_rate_axes_match_finite_differences(rx, ry, rz):
    rpy = np.array([rx, ry, rz])
    E = euler_xyz_rate_axes(rpy)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        Rp, Rm = euler_xyz_to_matrix(rpy + e), euler_xyz_to_matrix(rpy - e)
        # R(rpy + d) = exp([E d]x) R(rpy): the axes live in the outer frame
        np.testing.assert_allclose(rotvec_from_matrix(Rp @ Rm.T) / (2 * h), E[:, k], atol=1e-8)


def test_skew_and_make_T():
    rng = np.random.default_rng(83)
    v, w = rng.normal(size=(2, 10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", skew(v), w), np.cross(v, w), atol=1e-14)
    R = matrix_from_rotvec(w)
    T = make_T(R, v)
    assert T.shape == (10, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (10, 4)))
