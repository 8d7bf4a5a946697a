"""Motion decomposition (trainer/decomposition.py), held to direct forward kinematics.

The composition T1 T0^-1 T2 must equal the direct pose at (u_i, v_j) to
rounding (<= 1e-9 m / rad) whenever every link transform depends on its own
joint only: pure geometry on the simulated KR300 (compared with FK of its TRUE
model and with its TRUE pose), per-joint gear errors, standard-DH and 7-joint
arms with moved base and tool and every split. The other group order is
wrong (a test that would catch swapping T1 and T2), and gravity compliance
(which couples the groups) leaves a deviation that is measured, reported and
bounded. Plus the plan's layout and the API's input errors.
"""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from synthetic_robots import synthetic_6r_dh, synthetic_7r
from runtime.errors import InputError
from runtime.kinematics import fk_tool
from runtime.robot import load_robot
from runtime.transforms import invert_T
from trainer.decomposition import (
    compose,
    default_split,
    group_grid,
    group_indices,
    plan_decomposition,
    pose_errors,
    poses_from_measurements,
    sample_groups,
)
from trainer.simulator import SimConfig, SimulatedRobot

D = np.deg2rad
Q_REF = D([0.0, -90.0, 90.0, 0.0, 45.0, 0.0])
EXACT = 1e-9  # m and rad


def _geometry_only(**extra) -> SimConfig:
    d = SimConfig()
    g = {f.name: getattr(d, f.name) for f in fields(SimConfig) if f.name.startswith("sigma_")}
    return SimConfig.ideal(**g, **extra)


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


def _plan(robot, sim, m, n, seed=0, q_ref=Q_REF, split=None):
    rng = np.random.default_rng(seed)
    q1, q2 = sample_groups(robot, m, n, rng=rng, q_ref=q_ref, split=split, admissible=sim.admissible)
    return plan_decomposition(robot, q_ref, q1, q2, split=split)


# -- exactness where the algebra says so -------------------------------------------------------------


def test_exact_for_pure_geometry_on_the_simulated_kr300(kr300):
    sim = SimulatedRobot(kr300, _geometry_only())
    assert np.abs(sim.true_model.to_vector() - kr300.to_vector()).max() > 1e-4  # the geometry IS perturbed
    plan = _plan(kr300, sim, 30, 40)
    q, T = compose(plan, sim.true_tool_pose(plan.configurations))
    assert q.shape == (1200, 6) and T.shape == (1200, 4, 4)
    # against FK of the true geometry (an independent evaluation) and the simulator's TRUE pose
    for T_direct in (fk_tool(sim.true_model, q), sim.true_tool_pose(q)):
        dp, dr = pose_errors(T, T_direct)
        assert dp.max() <= EXACT and dr.max() <= EXACT
    # and the nominal model is far from it: the composition did not just return nominal poses
    dp_nom, _ = pose_errors(T, fk_tool(kr300, q))
    assert dp_nom.mean() > 1e-3


def test_exact_for_per_joint_gear_errors(kr300):
    """Gear errors q_i -> q_i + d_i(q_i) keep every link a function of its own joint: still exact."""
    sim = SimulatedRobot(kr300, _geometry_only(gear_amp_urad=20.0, motor_amp_urad=1.0))
    plan = _plan(kr300, sim, 20, 25, seed=1)
    q, T = compose(plan, sim.true_tool_pose(plan.configurations))
    T_direct = sim.true_tool_pose(q)
    dp, dr = pose_errors(T, T_direct)
    assert dp.max() <= EXACT and dr.max() <= EXACT
    dp_geo, _ = pose_errors(T_direct, fk_tool(sim.true_model, q))
    assert dp_geo.mean() > 1e-5  # the gear errors are there (tens of um)


@pytest.mark.parametrize("make", [synthetic_6r_dh, synthetic_7r], ids=["6r-dh", "7r-mdh"])
def test_exact_for_any_split_base_and_tool(make):
    nominal = make()
    rng = np.random.default_rng(3)
    true = nominal.with_vector(nominal.to_vector() + rng.normal(0.0, 2e-3, nominal.n_params))
    dof = nominal.dof
    lo, hi = nominal.limits[:, 0], nominal.limits[:, 1]
    q_ref = lo + (hi - lo) * rng.random(dof)
    for k in range(1, dof):
        u = lo[:k] + (hi[:k] - lo[:k]) * rng.random((7, k))
        v = lo[k:] + (hi[k:] - lo[k:]) * rng.random((6, dof - k))
        plan = plan_decomposition(nominal, q_ref, u, v, split=k)
        q, T = compose(plan, fk_tool(true, plan.configurations))
        dp, dr = pose_errors(T, fk_tool(true, q))
        assert dp.max() <= EXACT and dr.max() <= EXACT, f"split {k}"


def test_the_other_order_is_wrong(kr300):
    """T2 T0^-1 T1 (distal-moved pose on the left) is not the pose at (u, v) for a serial arm."""
    sim = SimulatedRobot(kr300, _geometry_only())
    plan = _plan(kr300, sim, 10, 10, seed=2)
    T = sim.true_tool_pose(plan.configurations)
    m = plan.m
    T1, T0i, T2 = T[1 : 1 + m], invert_T(T[0]), T[1 + m :]
    swapped = (T2[None, :] @ T0i @ T1[:, None]).reshape(-1, 4, 4)
    dp, _ = pose_errors(swapped, sim.true_tool_pose(plan.composed_q))
    assert dp.mean() > 0.05  # tens of centimetres off


def test_fixed_group_must_match_the_reference(kr300):
    """A wrist that is not exactly at the reference in the group-1 measurements breaks the composition."""
    sim = SimulatedRobot(kr300, _geometry_only())
    plan = _plan(kr300, sim, 5, 6, seed=4)
    Q = plan.configurations.copy()
    Q[1 : 1 + plan.m, 4] += D(0.05)  # joint 5 off by 0.05 deg while group 1 moves
    q, T = compose(plan, sim.true_tool_pose(Q))
    dp, _ = pose_errors(T, sim.true_tool_pose(q))
    assert dp.mean() > 5e-5  # ~ 0.05 deg x the lever of the wrist and tool


# -- where it is not exact: gravity compliance -----------------------------------------------------------


def test_compliance_deviation_is_measured_and_bounded(kr300):
    """Gravity compliance couples the groups: the composition is off, by much less than the effect itself.

    Bounds from bench/decomposition.py (docs/motion-decomposition.md): 0.040 mean / 0.16 max mm,
    0.006 / 0.024 deg with 125 x 175 poses.
    """
    sim = SimulatedRobot(kr300, SimConfig(robot_seed=0))  # geometry + compliance + gear
    plan = _plan(kr300, sim, 40, 50, seed=5)
    q, T = compose(plan, sim.true_tool_pose(plan.configurations))
    T_direct = sim.true_tool_pose(q)
    dp, dr = pose_errors(T, T_direct)
    effect, _ = pose_errors(T_direct, fk_tool(sim.true_model, q))  # the non-geometric part itself
    print(f"compliance: composed vs direct TRUE {1e3 * dp.mean():.4f} mean / {1e3 * dp.max():.4f} max mm, "
          f"{np.rad2deg(dr.mean()):.4f} / {np.rad2deg(dr.max()):.4f} deg; "
          f"the non-geometric effect itself {1e3 * effect.mean():.4f} mm mean")
    assert 5e-6 < dp.mean() < 0.08e-3 and dp.max() < 0.3e-3
    assert dr.max() < D(0.05)
    assert dp.mean() < 0.5 * effect.mean()
    # no compliance, same robot otherwise: exact again
    sim0 = SimulatedRobot(kr300, replace(SimConfig(robot_seed=0), compliance_max_urad=0.0, repeatability_mm=0.0))
    q0, T0 = compose(plan, sim0.true_tool_pose(plan.configurations))
    assert pose_errors(T0, sim0.true_tool_pose(q0))[0].max() <= EXACT


def test_measured_poses_compose(kr300):
    """Noisy 6-D probe measurements through poses_from_measurements and the q_measured check."""
    sim = SimulatedRobot(kr300, SimConfig(robot_seed=0))
    plan = _plan(kr300, sim, 15, 20, seed=6)
    rng = np.random.default_rng(7)
    meas = sim.measure(plan.configurations, "pose", rng=rng)
    q, T = compose(plan, poses_from_measurements(meas), q_measured=meas.q)
    np.testing.assert_array_equal(q, plan.composed_q)
    dp, _ = pose_errors(T, sim.true_tool_pose(q))
    assert dp.mean() < 0.2e-3  # noise of three measurements + the compliance term


# -- the plan and the API ---------------------------------------------------------------------------------


def test_plan_layout(kr300):
    u = D([[10.0, -80.0, 80.0], [20.0, -70.0, 70.0]])
    v = D([[5.0, 30.0, 1.0], [6.0, 40.0, 2.0], [7.0, 50.0, 3.0]])
    plan = plan_decomposition(kr300, Q_REF, u, v)
    assert (plan.split, plan.m, plan.n, plan.n_measurements) == (3, 2, 3, 6)
    Q = plan.configurations
    np.testing.assert_array_equal(Q[0], Q_REF)
    np.testing.assert_array_equal(Q[1:3, :3], u)
    np.testing.assert_array_equal(Q[1:3, 3:], np.tile(Q_REF[3:], (2, 1)))
    np.testing.assert_array_equal(Q[3:, 3:], v)
    np.testing.assert_array_equal(Q[3:, :3], np.tile(Q_REF[:3], (3, 1)))
    C = plan.composed_q
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(C[i * 3 + j], np.concatenate([u[i], v[j]]))
    with pytest.raises(ValueError):  # a frozen value object: read-only arrays
        plan.q_ref[0] = 1.0
    Q[0, 0] = 1.0  # configurations is a fresh array each time
    assert plan.configurations[0, 0] == Q_REF[0]


def test_default_split_and_groups():
    assert default_split(6) == 3 and default_split(7) == 4 and default_split(2) == 1
    i1, i2 = group_indices(6)
    assert list(i1) == [0, 1, 2] and list(i2) == [3, 4, 5]
    assert [list(g) for g in group_indices(7, 2)] == [[0, 1], [2, 3, 4, 5, 6]]
    for bad in (0, 6, 2.5, True, (0, 1)):
        with pytest.raises(InputError):
            group_indices(6, bad)


def test_sampling_and_grid(kr300):
    sim = SimulatedRobot(kr300, SimConfig.ideal())
    a = sample_groups(kr300, 50, 60, rng=np.random.default_rng(1), q_ref=Q_REF, admissible=sim.admissible)
    b = sample_groups(kr300, 50, 60, rng=np.random.default_rng(1), q_ref=Q_REF, admissible=sim.admissible)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].shape == (50, 3) and a[1].shape == (60, 3)
    plan = plan_decomposition(kr300, Q_REF, *a)
    assert sim.admissible(plan.configurations).all()
    region = D([[-30, 30], [-100, -60], [60, 110], [-60, 60], [30, 90], [-60, 60]])
    u, v = sample_groups(kr300, 20, 20, rng=np.random.default_rng(2), q_ref=Q_REF, region=region)
    assert np.all((u >= region[:3, 0]) & (u <= region[:3, 1])) and np.all((v >= region[3:, 0]) & (v <= region[3:, 1]))
    g1 = group_grid(kr300, (5, 5, 5), group=1)  # the paper's 125 and 175
    g2 = group_grid(kr300, (7, 5, 5), group=2)
    assert g1.shape == (125, 3) and g2.shape == (175, 3)
    np.testing.assert_allclose(g1.min(0), kr300.limits[:3, 0])
    np.testing.assert_allclose(g2.max(0), kr300.limits[3:, 1])
    with pytest.raises(InputError):
        group_grid(kr300, (5, 5), group=1)
    with pytest.raises(InputError):
        group_grid(kr300, (5, 5, 5), group=3)


def test_input_errors(kr300):
    u = D([[10.0, -80.0, 80.0]])
    v = D([[5.0, 30.0, 1.0]])
    with pytest.raises(InputError, match="q_group1"):
        plan_decomposition(kr300, Q_REF, u[:, :2], v)
    with pytest.raises(InputError, match="q_ref"):
        plan_decomposition(kr300, Q_REF[:5], u, v)
    with pytest.raises(InputError, match="outside the limits"):
        plan_decomposition(kr300, Q_REF, D([[10.0, 0.0, 80.0]]), v)  # joint 2 limit is -5 deg
    with pytest.raises(InputError, match="not finite"):
        plan_decomposition(kr300, Q_REF, u, np.full((1, 3), np.nan))
    plan = plan_decomposition(kr300, Q_REF, u, v)
    T = fk_tool(kr300, plan.configurations)
    with pytest.raises(InputError, match="shape"):
        compose(plan, T[:2])
    bad = T.copy()
    bad[1, :3, :3] *= 1.01
    with pytest.raises(InputError, match="rigid"):
        compose(plan, bad)
    with pytest.raises(InputError, match="differs from the plan"):
        compose(plan, T, q_measured=plan.configurations[::-1])
    sim = SimulatedRobot(kr300, SimConfig.ideal())
    with pytest.raises(InputError, match="full poses"):
        poses_from_measurements(sim.measure(plan.configurations, "point", rng=np.random.default_rng(0)))
