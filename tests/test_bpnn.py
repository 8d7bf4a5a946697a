"""The BPNN compensator with the IK trick (trainer/bpnn.py), held to outside references.

- the sign convention: a simulated robot whose joints really sit at
  ``q + δ(q)`` (the simulator's cyclic gear errors, enlarged) must get
  ``Δq ≈ −δ`` (the simulator's own ``gear_error``), ``q + Δq`` must remove the
  error and ``q − Δq`` must double it;
- the IK-trick pairs against forward kinematics (``FK_nominal(q_m)`` is the
  measured pose) and the dropped rows against unreachable poses planted in
  the data;
- position-only data: the orientation is held at the nominal one, so the
  nominal orientation of the command equals that of the target;
- predict_from_spec (numpy) against predict (torch) to 1e-10, from_spec round
  trip; the exported ONNX file (trainer/export.py) sends the same command;
  the closed-form Levenberg–Marquardt Jacobian against torch autograd;
- the validation split by measurement for motion-decomposed data, and the
  optional geometric stage (identified model + BPNN);
- the estimator contract: NotFittedError, seeded reproducibility, InputError
  for wrong widths / values, a 7-joint robot;
- a fast version of the must-show (bench/bpnn.py has the full one): motion
  decomposition on the simulated KR300 (default SimConfig, measured 6-D
  probe poses with noise), TRUE errors on held-out targets.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.kinematics import fk_tool
from runtime.robot import load_robot
from runtime.transforms import rotvec_from_matrix
from trainer.bpnn import (
    BPNNCompensator,
    _LMStepper,
    check_mlp_spec,
    decomposition_groups,
    ik_trick_pairs,
    predict_from_spec,
)
from trainer.compensation import hybrid_compensate
from trainer.decomposition import compose, plan_decomposition, poses_from_measurements, sample_groups
from trainer.residual import NotFittedError
from trainer.simulator import SimConfig, SimulatedRobot

D = np.deg2rad
# a cell of the KR300 workspace away from the stretched elbow (rad)
CELL = D([[-40, 40], [-100, -50], [40, 110], [-60, 60], [30, 100], [-60, 60]])
FAST = dict(max_epochs=25, iter_per_epoch=15, patience=8)


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


def _angle(Ra, Rb):
    return np.linalg.norm(rotvec_from_matrix(Ra @ np.swapaxes(Rb, 1, 2)), axis=1)


@pytest.fixture(scope="module")
def gear_case(kr300):
    """A robot with (enlarged) cyclic joint errors only: the truth is FK_nominal(q + δ(q))."""
    sim = SimulatedRobot(kr300, SimConfig.ideal(gear_amp_urad=1500.0))
    rng = np.random.default_rng(3)
    q = sim.sample_joints(500, rng=rng, region=CELL)
    q_t = sim.sample_joints(100, rng=rng, region=CELL)
    est = BPNNCompensator(kr300, hidden=(16,), random_state=0, **FAST).fit(q, sim.true_tool_pose(q))
    return sim, q, q_t, est


def _pos_err(sim, robot, q_target, q_cmd):
    return np.linalg.norm(sim.true_point(q_cmd) - fk_tool(robot, q_target)[:, :3, 3], axis=1)


# -- the sign convention -------------------------------------------------------------------
def test_dq_is_minus_the_joint_error(gear_case):
    sim, _, q_t, est = gear_case
    delta = sim.gear_error(q_t)  # the robot really sits at q + delta
    dq = est.predict(q_t)
    rel = np.sqrt(np.mean((dq + delta) ** 2)) / np.sqrt(np.mean(delta**2))
    assert rel < 0.05, rel
    # the opposite sign would be far off
    assert np.sqrt(np.mean((dq - delta) ** 2)) > 1.5 * np.sqrt(np.mean(delta**2))


def test_command_is_q_plus_dq(gear_case, kr300):
    sim, _, q_t, est = gear_case
    e0 = _pos_err(sim, kr300, q_t, q_t)
    e_plus = _pos_err(sim, kr300, q_t, est.command(q_t))
    e_minus = _pos_err(sim, kr300, q_t, q_t - est.predict(q_t))
    np.testing.assert_array_equal(est.command(q_t), q_t + est.predict(q_t))
    assert e_plus.mean() < 0.03 * e0.mean(), (e_plus.mean(), e0.mean())
    assert e_minus.mean() > 1.8 * e0.mean(), (e_minus.mean(), e0.mean())  # first order: twice


# -- the IK trick ------------------------------------------------------------------------------
def test_ik_trick_pairs_reproduce_the_measured_pose(gear_case, kr300):
    sim, q, _, _ = gear_case
    T = sim.true_tool_pose(q[:50])
    d = ik_trick_pairs(kr300, q[:50], T)
    assert d.keep.all() and not d.position_only
    T_m = fk_tool(kr300, d.q_m)
    assert np.abs(T_m[:, :3, 3] - T[:, :3, 3]).max() < 1e-8
    assert _angle(T_m[:, :3, :3], T[:, :3, :3]).max() < 1e-8
    np.testing.assert_allclose(d.dq, q[:50] - d.q_m, atol=0, rtol=0)
    # joint errors only: the IK of the true pose is q + delta(q), so dq = -delta(q_n)
    np.testing.assert_allclose(d.dq, -sim.gear_error(q[:50]), atol=1e-8)


def test_failed_ik_rows_are_dropped_and_counted(kr300, capsys):
    sim = SimulatedRobot(kr300, SimConfig.ideal(gear_amp_urad=500.0))
    rng = np.random.default_rng(5)
    q = sim.sample_joints(60, rng=rng, region=CELL)
    T = sim.true_tool_pose(q)
    bad = np.array([4, 17, 33])
    T[bad, :3, 3] += [10.0, 0.0, 0.0]  # 10 m away: unreachable
    est = BPNNCompensator(kr300, hidden=(4,), max_epochs=2, iter_per_epoch=2, progress=True).fit(q, T)
    assert "bpnn" in capsys.readouterr().err  # the tqdm bar
    assert est.n_dropped_ == 3
    np.testing.assert_array_equal(est.dropped_, bad)
    assert est.ik_["kept"] == 57 and est.n_train_ + est.n_val_ == 57
    T[:, :3, 3] += [10.0, 0.0, 0.0]
    with pytest.raises(InputError, match="converged inverse kinematics"):
        BPNNCompensator(kr300, hidden=(4,), max_epochs=2).fit(q, T)


# -- position-only data -----------------------------------------------------------------------
def test_position_only_holds_the_nominal_orientation(kr300):
    # gear errors move position and orientation; points say nothing about the orientation
    sim = SimulatedRobot(kr300, SimConfig.ideal(gear_amp_urad=1500.0))
    rng = np.random.default_rng(8)
    q = sim.sample_joints(500, rng=rng, region=CELL)
    q_t = sim.sample_joints(100, rng=rng, region=CELL)
    d = ik_trick_pairs(kr300, q[:40], sim.true_point(q[:40]))
    assert d.position_only and d.keep.all()
    T_m, T_n = fk_tool(kr300, d.q_m), fk_tool(kr300, q[:40])
    assert np.abs(T_m[:, :3, 3] - sim.true_point(q[:40])).max() < 1e-8  # the measured point
    assert _angle(T_m[:, :3, :3], T_n[:, :3, :3]).max() < 1e-8  # the nominal orientation of q_n

    pts = BPNNCompensator(kr300, hidden=(16,), **FAST).fit(q, sim.true_point(q))
    pose = BPNNCompensator(kr300, hidden=(16,), **FAST).fit(q, sim.true_tool_pose(q))
    assert pts.position_only_ and not pose.position_only_
    R_t = fk_tool(kr300, q_t)[:, :3, :3]
    turn_pts = _angle(fk_tool(kr300, pts.command(q_t))[:, :3, :3], R_t)
    turn_pose = _angle(fk_tool(kr300, pose.command(q_t))[:, :3, :3], R_t)
    # the pose model turns the tool (to fix the orientation), the point model keeps it
    assert turn_pts.mean() < 0.1 * turn_pose.mean(), (turn_pts.mean(), turn_pose.mean())
    e0 = _pos_err(sim, kr300, q_t, q_t)
    assert _pos_err(sim, kr300, q_t, pts.command(q_t)).mean() < 0.2 * e0.mean()


# -- spec, second implementation, LM Jacobian ------------------------------------------------
def test_predict_from_spec_matches_predict(gear_case):
    _, _, q_t, est = gear_case
    spec = est.to_spec()
    assert spec["kind"] == "mlp" and [L["activation"] for L in spec["layers"]] == ["tanh", "linear"]
    assert spec["layers"][0]["W"].shape == (6, 16) and spec["layers"][-1]["W"].shape == (16, 6)
    np.testing.assert_allclose(predict_from_spec(spec, q_t), est.predict(q_t), rtol=0, atol=1e-10)
    # far outside the training range too (the spec is the whole model)
    q_far = q_t + 2.0
    np.testing.assert_allclose(predict_from_spec(spec, q_far), est.predict(q_far), rtol=0, atol=1e-10)
    back = BPNNCompensator.from_spec(spec)
    np.testing.assert_allclose(back.predict(q_t), est.predict(q_t), rtol=0, atol=1e-15)
    spec["x_offset"][0] += 1.0  # to_spec returns copies
    assert not np.array_equal(est.to_spec()["x_offset"], spec["x_offset"])


def test_exported_onnx_sends_the_same_command(gear_case, kr300, tmp_path):
    """The seam with trainer/export.py: the ONNX q_cmd is this estimator's command, q + Δq(q)."""
    ort = pytest.importorskip("onnxruntime", reason="the runtime extra (onnxruntime) is not installed")
    from trainer.export import export_compensator

    _, q, q_t, est = gear_case
    out = tmp_path / "bpnn.onnx"
    export_compensator("bpnn", nominal=kr300, residual_spec=est.to_spec(), out=out, region_q=q[:100])
    q_cmd = ort.InferenceSession(str(out)).run(["q_cmd"], {"q": q_t})[0]
    np.testing.assert_allclose(q_cmd, est.command(q_t), rtol=0, atol=1e-12)


def test_spec_is_validated(gear_case):
    spec = gear_case[3].to_spec()
    with pytest.raises(InputError, match="mlp"):
        check_mlp_spec({**spec, "kind": "elm"})
    with pytest.raises(InputError, match="layers"):
        check_mlp_spec({**spec, "layers": [spec["layers"][1]]})
    with pytest.raises(InputError, match="activation"):
        check_mlp_spec({**spec, "layers": [{**spec["layers"][0], "activation": "swish"}, spec["layers"][1]]})
    with pytest.raises(InputError, match="y_scale"):
        check_mlp_spec({**spec, "y_scale": -spec["y_scale"]})


@pytest.mark.parametrize("metric", ["task", "joint"])
def test_lm_jacobian_matches_autograd(metric):
    torch = pytest.importorskip("torch", reason="the trainer extra (torch) is not installed")
    rng = np.random.default_rng(0)
    sizes = [3, 5, 4, 3]
    params = [
        (torch.tensor(rng.normal(size=(a, b)), requires_grad=True), torch.tensor(rng.normal(size=b), requires_grad=True))
        for a, b in zip(sizes[:-1], sizes[1:])
    ]
    X = torch.tensor(rng.normal(size=(7, 3)))
    Y = torch.tensor(rng.normal(size=(7, 3)))
    C = torch.tensor(rng.normal(size=(7, 5, 3))) if metric == "task" else None
    lm = _LMStepper(torch, params, "tanh", X, Y, C, 1.0)
    with torch.no_grad():
        G, g = lm._normal_equations()
    theta0 = lm._flat()

    def resid(theta):  # the same network, written independently, as a function of the flat weights
        h, i = X, 0
        for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            W = theta[i:i + a * b].reshape(a, b)
            i += a * b
            h = h @ W + theta[i:i + b]
            i += b
            if k < len(sizes) - 2:
                h = torch.tanh(h)
        e = h - Y
        return (e if C is None else torch.einsum("nij,nj->ni", C, e)).reshape(-1)

    J = torch.autograd.functional.jacobian(resid, theta0)
    r = resid(theta0)
    np.testing.assert_allclose(G.numpy(), (J.T @ J).numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g.numpy(), (J.T @ r).numpy(), rtol=1e-12, atol=1e-12)


def test_lm_solver_trains(gear_case, kr300):
    sim, q, q_t, _ = gear_case
    est = BPNNCompensator(kr300, hidden=(8,), solver="lm", max_epochs=12, patience=12)
    est.fit(q[:300], sim.true_tool_pose(q[:300]))
    h = est.history_
    assert h["val_rms"][h["best_epoch"]] < 0.2 * h["val_rms"][0]
    e0 = _pos_err(sim, kr300, q_t, q_t)
    assert _pos_err(sim, kr300, q_t, est.command(q_t)).mean() < 0.3 * e0.mean()


# -- the estimator contract -----------------------------------------------------------------------
def test_history_is_a_learning_curve(gear_case):
    est = gear_case[3]
    h = est.history_
    n = len(h["epoch"])
    assert n >= 2 and len(h["train_rms"]) == len(h["val_rms"]) == len(h["time_s"]) == n
    assert h["unit"] == "m" and h["train_rms"][-1] < h["train_rms"][0]
    assert h["best_val_rms"] == pytest.approx(min(h["val_rms"]))
    assert est.stop_reason_ in ("early_stopping", "max_epochs", "converged", "max_time_s")
    assert est.n_train_ > 0 and est.n_val_ == pytest.approx(0.15 * (est.n_train_ + est.n_val_), abs=1)


def test_not_fitted(kr300):
    est = BPNNCompensator(kr300)
    for call in (lambda: est.predict(np.zeros((1, 6))), lambda: est.command(np.zeros((1, 6))), est.to_spec):
        with pytest.raises(NotFittedError, match="not fitted"):
            call()
    assert isinstance(NotFittedError("x"), InputError)


def test_seeded_reproducibility(gear_case, kr300):
    sim, q, q_t, _ = gear_case
    T = sim.true_tool_pose(q[:200])
    kw = dict(hidden=(6,), max_epochs=4, iter_per_epoch=5)
    a = BPNNCompensator(kr300, random_state=7, **kw).fit(q[:200], T).predict(q_t)
    b = BPNNCompensator(kr300, random_state=7, **kw).fit(q[:200], T).predict(q_t)
    c = BPNNCompensator(kr300, random_state=8, **kw).fit(q[:200], T).predict(q_t)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-9


def test_wrong_inputs(gear_case, kr300):
    sim, q, _, est = gear_case
    with pytest.raises(InputError, match="6 columns"):
        est.predict(np.zeros((3, 5)))
    with pytest.raises(InputError, match="not finite"):
        est.predict(np.array([[0.0, 0.0, np.nan, 0.0, 0.0, 0.0]]))
    assert est.predict(q[0]).shape == (1, 6)  # a single configuration
    new = BPNNCompensator(kr300, hidden=(4,), max_epochs=1)
    with pytest.raises(InputError, match="q_n"):
        new.fit(q[:20, :5], sim.true_tool_pose(q[:20]))
    with pytest.raises(InputError, match=r"\(n, 4, 4\).*\(n, 3\)"):
        new.fit(q[:20], sim.true_tool_pose(q[:19]))
    with pytest.raises(InputError, match="proper rotation"):
        T = sim.true_tool_pose(q[:20])
        T[3, :3, :3] *= 2.0
        new.fit(q[:20], T)
    for bad in (dict(hidden=()), dict(hidden=(0,)), dict(activation="swish"), dict(solver="adam"),
                dict(loss="l1"), dict(validation_fraction=0.9), dict(random_state=-1), dict(max_epochs=0)):
        with pytest.raises(InputError):
            BPNNCompensator(kr300, **bad).fit(q[:20], sim.true_tool_pose(q[:20]))
    with pytest.raises(InputError, match="RobotModel"):
        BPNNCompensator("kuka").fit(q[:20], sim.true_tool_pose(q[:20]))


def test_seven_joints():
    iiwa = load_robot("kuka-lbr-iiwa14-r820")
    sim = SimulatedRobot(iiwa, SimConfig.ideal(gear_amp_urad=1500.0))
    rng = np.random.default_rng(2)
    region = np.array(iiwa.limits) * 0.4
    q = sim.sample_joints(400, rng=rng, region=region)
    q_t = sim.sample_joints(80, rng=rng, region=region)
    est = BPNNCompensator(iiwa, hidden=(16,), **FAST).fit(q, sim.true_tool_pose(q))
    assert est.n_inputs == est.n_outputs == 7 and est.predict(q_t).shape == (80, 7)
    assert est.to_spec()["layers"][0]["W"].shape == (7, 16)
    e0 = _pos_err(sim, iiwa, q_t, q_t)
    assert _pos_err(sim, iiwa, q_t, est.command(q_t)).mean() < 0.3 * e0.mean()


def test_group_split_keeps_shared_measurements_apart(gear_case, kr300):
    sim, q, _, _ = gear_case
    g = decomposition_groups(20, 25)
    assert g.shape == (500, 2)
    q0 = kr300.limits.mean(axis=1)
    u = q0[:3] + 1e-3 * np.arange(20.0)[:, None]
    v = q0[3:] + 1e-3 * np.arange(25.0)[:, None]
    plan = plan_decomposition(kr300, q0, u, v)  # the row order of compose()
    np.testing.assert_array_equal(np.round((plan.composed_q[:, [0, 3]] - q0[[0, 3]]) * 1e3).astype(int), g)
    est = BPNNCompensator(kr300, hidden=(4,), max_epochs=2, iter_per_epoch=2).fit(q, sim.true_tool_pose(q), groups=g)
    tr, va = g[est.train_rows_], g[est.val_rows_]
    for c in (0, 1):  # no T1_i (row) and no T2_j (column) is in both sets
        assert not set(tr[:, c]) & set(va[:, c])
    assert va.shape[0] == 3 * 4 and tr.shape[0] == 17 * 21  # 15 % of the rows and of the columns
    with pytest.raises(InputError, match="groups"):
        BPNNCompensator(kr300, max_epochs=1).fit(q, sim.true_tool_pose(q), groups=g[:10])


def test_geometric_stage_then_dq(kr300):
    """target_model given: robot is the identified geometry, the network learns what it leaves."""
    geometry = {k: v for k, v in vars(SimConfig()).items() if k.startswith("sigma_")}
    sim = SimulatedRobot(kr300, SimConfig.ideal(gear_amp_urad=1500.0, **geometry))
    rng = np.random.default_rng(4)
    q = sim.sample_joints(500, rng=rng, region=CELL)
    q_t = sim.sample_joints(100, rng=rng, region=CELL)
    est = BPNNCompensator(sim.true_model, target_model=kr300, hidden=(16,), **FAST).fit(q, sim.true_tool_pose(q))
    q_g = est.geometric_stage(q_t)
    np.testing.assert_allclose(q_g, hybrid_compensate(sim.true_model, q_t, target_model=kr300).q_cmd, rtol=0, atol=0)
    np.testing.assert_allclose(est.command(q_t), q_g + est.predict(q_g), rtol=0, atol=0)
    spec = est.to_spec()
    assert spec["geometric_stage"] == {"n_iter": 4, "position_only": True}
    with pytest.raises(InputError, match="geometric_stage"):
        BPNNCompensator.from_spec(spec)  # the MLP alone is not this compensator
    back = BPNNCompensator.from_spec(spec, sim.true_model, target_model=kr300)
    np.testing.assert_allclose(back.command(q_t), est.command(q_t), rtol=0, atol=1e-15)
    e0 = _pos_err(sim, kr300, q_t, q_t)
    e_geo = _pos_err(sim, kr300, q_t, q_g)  # the perfect geometry leaves the joint errors
    e1 = _pos_err(sim, kr300, q_t, est.command(q_t))
    assert e1.mean() < 0.2 * e_geo.mean() and e_geo.mean() < 0.8 * e0.mean(), (e0.mean(), e_geo.mean(), e1.mean())


# -- the must-show, fast -----------------------------------------------------------------------------
def test_decomposed_poses_compensate_the_simulated_kr300(kr300):
    """Fast must-show: 1 + 20 + 30 measured probe poses (noise) -> 600 composed poses in a cell.

    Default SimConfig (geometry, compliance, gear errors; the nominal model's
    error is millimetres), TRUE errors on 200 held-out targets in the cell.
    Bound (looser than bench/bpnn.py's full run on 21,875 poses): mean reduced
    by >= 92 %, max by >= 80 % (measured: 3.01 -> 0.141 mm mean, 4.51 -> 0.53 mm max).
    """
    sim = SimulatedRobot(kr300, SimConfig())
    rng = np.random.default_rng(21)
    q_ref = D([0.0, -75.0, 75.0, 0.0, 65.0, 0.0])
    u, v = sample_groups(kr300, 20, 30, rng=rng, q_ref=q_ref, region=CELL, admissible=sim.admissible)
    plan = plan_decomposition(kr300, q_ref, u, v)
    meas = sim.measure(plan.configurations, "pose", rng=rng)
    q, T = compose(plan, poses_from_measurements(meas), q_measured=meas.q)
    assert q.shape == (600, 6)
    est = BPNNCompensator(kr300, hidden=(30, 15), max_epochs=60, iter_per_epoch=20, patience=10).fit(q, T)
    q_t = sim.sample_joints(200, rng=rng, region=CELL)
    e0 = _pos_err(sim, kr300, q_t, q_t)
    e1 = _pos_err(sim, kr300, q_t, est.command(q_t))
    assert e0.mean() > 1e-3  # millimetres before
    assert e1.mean() <= 0.08 * e0.mean(), (e1.mean(), e0.mean())
    assert e1.max() <= 0.20 * e0.max(), (e1.max(), e0.max())
