"""Hybrid iterative compensation (trainer/compensation.py) against independent references.

- a purely geometric simulated robot whose true model is known: the command,
  applied to the TRUE robot, must reach the nominal pose (the simulator is the
  reference, not the compensation code);
- the same command from a second solver (runtime.ik on the identified model);
- a known analytic residual: the TRUE robot of the simulator with gear errors
  (a joint-space function the test writes as a position residual by FK).
"""

from dataclasses import replace

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.ik import ik
from runtime.kinematics import fk_point, fk_tool, jacobian
from runtime.robot import load_robot
from runtime.transforms import rotvec_from_matrix
from trainer.compensation import hybrid_compensate
from trainer.simulator import SimConfig, SimulatedRobot


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


def _geometric_sim(robot, **kw):
    cfg = SimConfig.ideal(sigma_length_mm=0.4, sigma_alpha_deg=0.03, sigma_joint_offset_deg=0.05,
                          sigma_tool_mm=0.5, sigma_tool_deg=0.1, sigma_base_mm=0.3, sigma_base_deg=0.02, **kw)
    return SimulatedRobot(robot, cfg)


def _regular(robot, q, sigma_min=0.1):
    """Configurations away from singularities (smallest singular value of J > sigma_min).

    The 6D chord iteration needs them (see the module notes of trainer/compensation.py).
    """
    return q[np.linalg.svd(jacobian(robot, q), compute_uv=False)[:, -1] > sigma_min]


def test_command_reaches_nominal_pose_on_geometric_robot(kr300):
    sim = _geometric_sim(kr300)
    rng = np.random.default_rng(1)
    q = _regular(kr300, sim.sample_joints(300, rng=rng))[:200]
    res = hybrid_compensate(sim.true_model, q, target_model=kr300, position_only=False)
    T_des = fk_tool(kr300, q)
    T_got = sim.true_tool_pose(res.q_cmd)
    dp = np.linalg.norm(T_got[:, :3, 3] - T_des[:, :3, 3], axis=1)
    dr = np.linalg.norm(rotvec_from_matrix(T_des[:, :3, :3] @ np.swapaxes(T_got[:, :3, :3], 1, 2)), axis=1)
    # uncompensated error is mm-sized; compensated is at rounding level
    before = np.linalg.norm(sim.true_tool_pose(q)[:, :3, 3] - T_des[:, :3, 3], axis=1)
    assert before.mean() > 5e-4
    assert dp.max() < 1e-8
    assert dr.max() < 1e-8
    assert res.converged.all()
    assert res.pos_err_m.max() < 1e-8


def test_agrees_with_ik_on_the_identified_model(kr300):
    sim = _geometric_sim(kr300)
    rng = np.random.default_rng(2)
    q = _regular(kr300, sim.sample_joints(100, rng=rng))[:50]
    res = hybrid_compensate(sim.true_model, q, target_model=kr300, position_only=False)
    ref = ik(sim.true_model, fk_tool(kr300, q), q, tol_pos_m=1e-10, tol_rot_rad=1e-10, max_iter=50)
    ok = ref.converged
    assert ok.mean() >= 0.9  # the second solver must agree where it converges
    np.testing.assert_allclose(res.q_cmd[ok], ref.q[ok], atol=1e-8)


def test_position_residual_is_compensated(kr300):
    # TRUE robot: geometry + gear errors. Residual (the "learned" model, here exact):
    # p_true(c) - fk_point(true_model, c). The compensated command must hit the target.
    sim = _geometric_sim(kr300, gear_amp_urad=200.0)
    rng = np.random.default_rng(3)
    q = sim.sample_joints(100, rng=rng)

    def residual(c):
        return sim.true_point(c) - fk_point(sim.true_model, c)

    res = hybrid_compensate(sim.true_model, q, target_model=kr300, residual=residual)
    p_des = fk_point(kr300, q)
    err = np.linalg.norm(sim.true_point(res.q_cmd) - p_des, axis=1)
    geo_only = hybrid_compensate(sim.true_model, q, target_model=kr300)
    err_geo = np.linalg.norm(sim.true_point(geo_only.q_cmd) - p_des, axis=1)
    assert err_geo.mean() > 2e-5  # the gear error is visible without the residual
    assert err.max() < 1e-8
    assert res.converged.all()


def test_iiwa_minimum_norm(kr300):
    iiwa = load_robot("kuka-lbr-iiwa14-r820")
    sim = _geometric_sim(iiwa)
    rng = np.random.default_rng(4)
    q = _regular(iiwa, sim.sample_joints(100, rng=rng))[:50]
    res = hybrid_compensate(sim.true_model, q, target_model=iiwa, position_only=False)
    T_des = fk_tool(iiwa, q)
    T_got = sim.true_tool_pose(res.q_cmd)
    assert np.abs(T_got[:, :3, 3] - T_des[:, :3, 3]).max() < 1e-8
    # minimum norm: the null-space motion is not larger than the correction needs
    assert np.abs(res.q_cmd - q).max() < 0.05


def test_convergence_with_iterations(kr300):
    sim = _geometric_sim(kr300)
    q = _regular(kr300, sim.sample_joints(200, rng=np.random.default_rng(5)))
    errs = [hybrid_compensate(sim.true_model, q, target_model=kr300, n_iter=k).pos_err_m.max() for k in range(4)]
    assert errs[0] > 5e-4
    assert errs[1] < errs[0] * 1e-2 and errs[2] < errs[1] * 1e-1
    assert errs[3] < 1e-8


def test_bad_input(kr300):
    with pytest.raises(InputError):
        hybrid_compensate(kr300, np.zeros((2, 5)), target_model=kr300)
    with pytest.raises(InputError):
        hybrid_compensate(kr300, np.zeros((2, 6)), target_model=kr300, n_iter=-1)
    with pytest.raises(InputError):
        hybrid_compensate(kr300, np.zeros((2, 6)), target_model=kr300, residual=lambda c: np.zeros((2, 2)))
    iiwa = load_robot("kuka-lbr-iiwa14-r820")
    with pytest.raises(InputError):
        hybrid_compensate(kr300, np.zeros((2, 6)), target_model=iiwa)


def test_position_only_converges_on_almost_all_of_the_workspace(kr300):
    # the default (position only) reaches 1 um on >= 99.5 % of random configurations
    sim = _geometric_sim(kr300)
    q = sim.sample_joints(2000, rng=np.random.default_rng(6))
    res = hybrid_compensate(sim.true_model, q, target_model=kr300)
    err = np.linalg.norm(sim.true_point(res.q_cmd) - fk_point(kr300, q), axis=1)
    assert (err < 1e-6).mean() >= 0.995
    np.testing.assert_array_equal(res.converged, res.pos_err_m <= 1e-6)
    assert np.degrees(np.abs(res.q_cmd - q).max()) < 5.0  # bounded even where it does not converge


def test_divergence_guard_returns_the_target_unchanged(kr300):
    # an unreachable hybrid target (the model says the robot is 3 m off): the iteration
    # runs away; the guard must return q itself and flag the rows, never a wild command
    sim = _geometric_sim(kr300)
    q = sim.sample_joints(20, rng=np.random.default_rng(7))
    res = hybrid_compensate(sim.true_model, q, target_model=kr300, residual=lambda c: np.tile([3.0, 0.0, 0.0], (len(c), 1)))
    np.testing.assert_array_equal(res.q_cmd, q)
    assert not res.converged.any()
    # NaN from the residual model counts as wild too
    res = hybrid_compensate(sim.true_model, q, target_model=kr300, residual=lambda c: np.full((len(c), 3), np.nan))
    np.testing.assert_array_equal(res.q_cmd, q)
    assert not res.converged.any()
