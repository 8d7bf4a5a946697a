"""The simulated robot (trainer/simulator.py) and ``edgecomp simulate``.

Each error source is switched on alone and held to something outside the
simulator: the gravity torque to finite differences of the potential
energy, the gear error to a Fourier analysis of the joint error recovered
from the TRUE tool orientation, the noise to its stated statistics, smr3 to
eq. 6, distance to |p - anchor|, the floor estimate's Gauss-Newton to an
exact recovery of pure geometry.
"""

import json
import math
import time
from dataclasses import replace

import numpy as np
import pytest

from edgecomp.cli import main
from runtime.errors import InputError
from runtime.kinematics import fk_point, fk_tool, frames
from runtime.measurements import pose_from_smr3, read_measurements
from runtime.robot import load_robot
from runtime.transforms import invert_T, rotvec_from_matrix
from trainer.simulator import (
    Region,
    SimConfig,
    SimulatedRobot,
    estimate_floor,
    load_region,
    tracker_pose,
)

KR300 = "kuka-kr300-r2500"
ROBOTS = ["kuka-kr300-r2500", "kuka-kr210-r2700", "abb-irb120", "ur10", "kuka-lbr-iiwa14-r820"]


@pytest.fixture(scope="module")
def kr300():
    return load_robot(KR300)


@pytest.fixture(scope="module")
def q_ws(kr300):
    return SimulatedRobot(kr300).sample_joints(2000, rng=np.random.default_rng(11))


def _dist(a, b):
    return np.linalg.norm(a - b, axis=-1)


# ---------------------------------------------------------------------------
# the robot instance
# ---------------------------------------------------------------------------


def test_instance_fixed_by_robot_seed(kr300):
    a, b = SimulatedRobot(kr300), SimulatedRobot(kr300, SimConfig(robot_seed=0))
    c = SimulatedRobot(kr300, SimConfig(robot_seed=1))
    np.testing.assert_array_equal(a.true_model.to_vector(), b.true_model.to_vector())
    assert not np.allclose(a.true_model.to_vector(), c.true_model.to_vector())
    # switching one term off leaves the others of the instance unchanged
    g = SimulatedRobot(kr300, SimConfig.ideal(gear_amp_urad=20.0))
    np.testing.assert_array_equal(g.gear_amp, a.gear_amp)
    np.testing.assert_array_equal(g.gear_phase, a.gear_phase)


def test_geometry_perturbation_statistics(kr300):
    """Over many robot instances the deltas have the configured sigmas."""
    cfg = SimConfig()
    d = np.array([
        SimulatedRobot(kr300, SimConfig.ideal(robot_seed=s, sigma_length_mm=0.4, sigma_alpha_deg=0.03,
                                              sigma_joint_offset_deg=0.05)).truth_dict()["delta"]
        for s in range(120)
    ])
    j = d[:, : 4 * 6].reshape(-1, 6, 4)
    assert np.std(np.rad2deg(j[:, :, 0])) == pytest.approx(cfg.sigma_alpha_deg, rel=0.08)
    assert np.std(j[:, :, 1]) * 1e3 == pytest.approx(cfg.sigma_length_mm, rel=0.08)
    assert np.std(np.rad2deg(j[:, :, 2])) == pytest.approx(cfg.sigma_joint_offset_deg, rel=0.08)
    assert np.std(j[:, :, 3]) * 1e3 == pytest.approx(cfg.sigma_length_mm, rel=0.08)
    assert np.all(d[:, 24:] == 0.0)  # base and tool were switched off


def test_geometry_only_is_the_true_model(kr300, q_ws):
    cfg = SimConfig(compliance_max_urad=0, gear_amp_urad=0, motor_amp_urad=0)
    sim = SimulatedRobot(kr300, cfg)
    np.testing.assert_allclose(sim.true_tool_pose(q_ws), fk_tool(sim.true_model, q_ws), atol=1e-12)


def test_nominal_error_in_the_published_band(kr300, q_ws):
    """Whole-workspace nominal error 2-5 mm mean (hybrid-GPR paper: 3.06 mm on a KR300)."""
    means = []
    for s in range(5):
        sim = SimulatedRobot(kr300, SimConfig(robot_seed=s))
        e = _dist(sim.true_point(q_ws), fk_point(kr300, q_ws)) * 1e3
        assert 2.0 <= e.mean() <= 5.0, (s, e.mean())
        means.append(e.mean())
    assert 2.5 <= np.mean(means) <= 4.0


def test_truth_dict_is_json_and_consistent(kr300):
    sim = SimulatedRobot(kr300, SimConfig(robot_seed=3), T_world_base=tracker_pose())
    t = json.loads(json.dumps(sim.truth_dict()))
    v = np.array(t["true_vector"])
    np.testing.assert_allclose(v, sim.true_model.to_vector())
    np.testing.assert_allclose(np.array(t["nominal_vector"]) + np.array(t["delta"]), v, atol=1e-15)
    assert t["param_names"] == kr300.param_names()
    assert t["frame"] == "tracker" and t["config"]["robot_seed"] == 3
    np.testing.assert_allclose(t["T_world_base_true"], sim.true_model.T_world_base)


# ---------------------------------------------------------------------------
# gravity compliance
# ---------------------------------------------------------------------------


def _potential_torque(robot, q, masses, payload, g_robot):
    """Generalised gravity force -dV/dq by central differences, mass points rebuilt from frames."""

    def V(qq):
        F = frames(robot, qq)
        P = F[:, :, :3, 3]
        if robot.convention == "mdh":
            com = np.concatenate([(P[:, 1:-1] + P[:, 2:]) / 2, P[:, -1:]], axis=1)
        else:
            com = (P[:, :-1] + P[:, 1:]) / 2
        tool = fk_tool(robot, qq)[:, :3, 3]
        return -np.einsum("njk,k,j->n", com, g_robot, masses) - payload * tool @ g_robot

    h = 1e-6
    tau = np.zeros_like(q)
    for i in range(q.shape[1]):
        e = np.zeros(q.shape[1])
        e[i] = h
        tau[:, i] = -(V(q + e) - V(q - e)) / (2 * h)
    return tau


@pytest.mark.parametrize("name", ["kuka-kr300-r2500", "abb-irb120", "kuka-lbr-iiwa14-r820"])
def test_compliance_matches_finite_difference_torque(name):
    robot = load_robot(name)
    sim = SimulatedRobot(robot, SimConfig.ideal(compliance_max_urad=100.0))
    t = sim.truth_dict()["compliance"]
    q = sim.sample_joints(50, rng=np.random.default_rng(1))
    tau = _potential_torque(robot, q, np.array(t["link_masses_kg"]), t["payload_kg"], np.array(t["gravity_robot_mps2"]))
    np.testing.assert_allclose(sim.gravity_torque(q), tau, atol=1e-6 * np.abs(tau).max())
    expect = fk_point(robot, q + np.array(t["c_rad_per_Nm"]) * tau)
    np.testing.assert_allclose(sim.true_point(q), expect, atol=1e-9)


def test_compliance_magnitude(kr300, q_ws):
    sim = SimulatedRobot(kr300, SimConfig.ideal(compliance_max_urad=100.0))
    d = _dist(sim.true_point(q_ws), fk_point(kr300, q_ws)) * 1e3
    assert 0.3 <= d.max() <= 0.6  # docs: ~0.5 mm at worst for the KR300
    dq = np.abs(sim.compliance_deflection(q_ws)).max(axis=0)
    assert dq.max() <= 100e-6 * 1.2 * 1.05  # each joint at most compliance_max_urad x 1.2
    heavy = SimulatedRobot(kr300, SimConfig.ideal(compliance_max_urad=100.0, payload_kg=2 * sim.payload_kg))
    assert _dist(heavy.true_point(q_ws), fk_point(kr300, q_ws)).mean() * 1e3 > 1.1 * d.mean()
    small = SimulatedRobot(load_robot("abb-irb120"), SimConfig.ideal(compliance_max_urad=100.0))
    qs = small.sample_joints(500, rng=np.random.default_rng(2))
    assert _dist(small.true_point(qs), fk_point(small.nominal, qs)).max() < 0.5 * d.max()  # scaled to size


# ---------------------------------------------------------------------------
# gear errors
# ---------------------------------------------------------------------------


def test_gear_error_period_and_amplitude(kr300):
    """Sweep one joint, recover its angle error from the TRUE orientation, Fourier-analyse it."""
    sim = SimulatedRobot(kr300, SimConfig.ideal(gear_amp_urad=20.0, motor_amp_urad=1.0, robot_seed=5))
    t = sim.truth_dict()["gear"]
    n = 720
    s = np.arange(n) * 2 * np.pi / n
    for i in (0, 3):  # a base and a wrist joint
        q = np.tile(np.deg2rad([10.0, -60.0, 80.0, 20.0, 45.0, 30.0]), (n, 1))
        q[:, i] = s
        R_nom = fk_tool(kr300, q)[:, :3, :3]
        R_true = sim.true_tool_pose(q)[:, :3, :3]
        F = frames(kr300, q)
        axis = F[:, i + 1, :3, 2] * kr300.sign[i]  # mdh: joint i+1 turns about z of frame i+1
        dq = np.einsum("ni,ni->n", rotvec_from_matrix(R_true @ np.swapaxes(R_nom, 1, 2)), axis)
        c = np.fft.rfft(dq) * 2 / n
        amp = np.abs(c)
        np.testing.assert_allclose(amp[1:3], t["amp_rad"][i], rtol=2e-3)
        N = t["motor_ratio"][i]
        assert amp[N] == pytest.approx(t["motor_amp_rad"][i], rel=2e-2)
        others = np.delete(amp[1:], [0, 1, N - 1])
        assert others.max() < 0.02 * max(t["amp_rad"][i])  # nothing else
        a1 = np.array(t["amp_rad"])[:, 0] * 1e6
        assert np.all((a1 >= 10.0) & (a1 <= 20.0))  # U(0.5, 1) x gear_amp_urad


# ---------------------------------------------------------------------------
# thermal drift
# ---------------------------------------------------------------------------


def test_thermal_drift_knob_and_shape(kr300, q_ws):
    still = SimulatedRobot(kr300)
    np.testing.assert_array_equal(still.true_point(q_ws, 0.0), still.true_point(q_ws, 1e6))
    sim = SimulatedRobot(kr300, SimConfig(drift_mm=0.3))
    q = q_ws[:1000]  # not the sample the knob was calibrated on
    full = _dist(sim.true_point(q, np.inf), sim.true_point(q, 0.0)) * 1e3
    assert full.mean() == pytest.approx(0.3, rel=0.05)
    at_tau = _dist(sim.true_point(q, sim.config.thermal_tau_s), sim.true_point(q, 0.0)) * 1e3
    assert at_tau.mean() / full.mean() == pytest.approx(1 - math.exp(-1), rel=1e-3)
    m = sim.measure(q[:10], "point", rng=np.random.default_rng(0))
    assert np.all(np.diff(m.temp_c) > 0) and m.temp_c[0] == sim.config.ambient_temp_c


# ---------------------------------------------------------------------------
# measurement noise
# ---------------------------------------------------------------------------


def test_tracker_noise_statistics(kr300):
    cfg = SimConfig.ideal(tracker_sigma_um=15.0, tracker_sigma_um_per_m=5.0)
    sim = SimulatedRobot(kr300, cfg)
    rng = np.random.default_rng(3)
    q = sim.sample_joints(20000, rng=rng)
    m = sim.measure(q, "point", rng=rng)
    p = sim.true_point(q)
    d = _dist(p, np.asarray(invert_T(tracker_pose(3.0, 30.0, height_m=1.0))[:3, 3]))
    res = m.p - p
    expect = (15.0 + 5.0 * d) * 1e-6
    np.testing.assert_allclose(m.sigma, expect, rtol=1e-12)
    z = res / expect[:, None]
    assert np.abs(z.mean()) < 0.02
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.03)
    for lo, hi in ((0.0, 2.5), (2.5, 4.0), (4.0, 10.0)):
        sel = (d >= lo) & (d < hi)
        assert sel.sum() > 1000
        assert res[sel].std() * 1e6 == pytest.approx(np.sqrt(np.mean((15 + 5 * d[sel]) ** 2)), rel=0.04)


def test_repeatability_fresh_each_visit(kr300):
    sim = SimulatedRobot(kr300, SimConfig.ideal(repeatability_mm=0.015))
    q = np.repeat(sim.sample_joints(1, rng=np.random.default_rng(0)), 20000, axis=0)
    m = sim.measure(q, "point", rng=np.random.default_rng(1))
    np.testing.assert_allclose(m.p.std(axis=0) * 1e3, 0.015, rtol=0.04)
    np.testing.assert_allclose(m.sigma, 15e-6)


def test_pose_orientation_noise(kr300):
    sim = SimulatedRobot(kr300, SimConfig.ideal(probe_sigma_deg=0.003))
    rng = np.random.default_rng(4)
    q = sim.sample_joints(20000, rng=rng)
    m = sim.measure(q, "pose", rng=rng)
    T = sim.true_tool_pose(q)
    w = rotvec_from_matrix(m.R @ np.swapaxes(T[:, :3, :3], 1, 2))
    np.testing.assert_allclose(np.rad2deg(w.std(axis=0)), 0.003, rtol=0.04)
    np.testing.assert_allclose(m.p, T[:, :3, 3], atol=1e-15)  # only orientation noise is on


def test_smr3_frame_is_a_fixed_transform_of_the_tool(kr300):
    sim = SimulatedRobot(kr300, SimConfig(robot_seed=2))
    rng = np.random.default_rng(5)
    q = sim.sample_joints(200, rng=rng)
    T = sim.true_tool_pose(q)
    exact = sim.measure(q, "smr3", rng=rng, noise=False)
    rel = invert_T(T) @ pose_from_smr3(exact.smr[:, 0], exact.smr[:, 1], exact.smr[:, 2])
    np.testing.assert_allclose(rel, np.broadcast_to(rel[0], rel.shape), atol=1e-12)  # constant
    local = np.einsum("nba,njb->nja", T[:, :3, :3], exact.smr - T[:, None, :3, 3])
    np.testing.assert_allclose(local, np.broadcast_to(sim.smr_tool, local.shape), atol=1e-12)
    side = np.linalg.norm(sim.smr_tool[0] - sim.smr_tool[1]) * 1e3
    assert 100 <= side <= 150
    noisy = sim.measure(q, "smr3", rng=rng)
    Tc = pose_from_smr3(noisy.smr[:, 0], noisy.smr[:, 1], noisy.smr[:, 2])
    np.testing.assert_allclose(noisy.p, Tc[:, :3, 3])
    np.testing.assert_allclose(noisy.R, Tc[:, :3, :3])
    err = _dist(noisy.p, (T @ rel[0])[:, :3, 3]) * 1e3
    assert 0.01 < err.mean() < 0.1  # tracker + repeatability noise, nothing systematic


def test_distance_is_length_to_anchor_plus_noise(kr300):
    cfg = SimConfig()
    sim = SimulatedRobot(kr300, cfg)
    rng = np.random.default_rng(6)
    q = sim.sample_joints(20000, rng=rng)
    m = sim.measure(q, "distance", rng=rng)
    r = m.L - _dist(sim.true_point(q), sim.anchor_world)
    s = math.hypot(cfg.wire_sigma_mm, cfg.repeatability_mm)
    assert abs(r.mean()) * 1e3 < 0.001
    assert r.std() * 1e3 == pytest.approx(s, rel=0.04)
    np.testing.assert_allclose(m.sigma * 1e3, s)
    assert abs(sim.anchor_world[2]) < 1e-12  # on the floor of the base
    assert np.all(m.L > 0.0) and 0.5 < np.median(m.L) / sim.size_m < 1.5  # on the floor, inside the reach


def test_tracker_frame_is_a_rigid_transform_of_base_data(kr300, q_ws):
    T_tb = tracker_pose(3.0, 30.0)
    base = SimulatedRobot(kr300, SimConfig(robot_seed=4))
    trk = SimulatedRobot(kr300, SimConfig(robot_seed=4), T_world_base=T_tb)
    p_b = base.true_point(q_ws[:100])
    p_t = trk.true_point(q_ws[:100])
    np.testing.assert_allclose(p_t, p_b @ T_tb[:3, :3].T + T_tb[:3, 3], atol=1e-12)
    assert np.linalg.norm(T_tb[:3, 3]) > 2.5
    np.testing.assert_allclose(trk.tracker_world, 0.0)
    # the tracker stands at the same place physically, so the noise model is the same
    np.testing.assert_allclose(trk.tracker_sigma(p_t), base.tracker_sigma(p_b), rtol=1e-9)


def test_measure_10000_is_fast(kr300):
    sim = SimulatedRobot(kr300)
    rng = np.random.default_rng(0)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        q = sim.sample_joints(10000, rng=rng)
        sim.measure(q, "point", rng=rng)
        best = min(best, time.perf_counter() - t0)
    assert best < 1.0


# ---------------------------------------------------------------------------
# sampling and regions
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
def test_workspace_sampling(name):
    robot = load_robot(name)
    sim = SimulatedRobot(robot)
    q = sim.sample_joints(1000, rng=np.random.default_rng(8))
    assert q.shape == (1000, robot.dof)
    assert robot.within_limits(q).all()
    assert np.all(fk_point(robot, q)[:, 2] > 0.0)
    F = frames(robot, q)
    k = 1 if robot.convention == "mdh" else 0
    z_a, z_b = F[:, robot.dof - 3 + k, :3, 2], F[:, robot.dof - 1 + k, :3, 2]
    assert np.all(np.abs(np.einsum("ni,ni->n", z_a, z_b)) < math.cos(math.radians(5.0)))
    # it covers the joint ranges (not stuck in a corner)
    span = (q.max(0) - q.min(0)) / (robot.limits[:, 1] - robot.limits[:, 0])
    assert np.all(span > 0.8)


def test_region_file_and_sampling(kr300, tmp_path):
    f = tmp_path / "r.toml"
    f.write_text('description = "cell"\nq1 = [-30, 30]\nq3 = [60.5, 110]\n')
    reg = load_region(f, kr300)
    b = reg.bounds(kr300)
    np.testing.assert_allclose(np.rad2deg(b[[0, 2]]), [[-30, 30], [60.5, 110]])
    np.testing.assert_allclose(b[[1, 3, 4, 5]], kr300.limits[[1, 3, 4, 5]])
    sim = SimulatedRobot(kr300)
    q = sim.sample_joints(500, rng=np.random.default_rng(1), region=reg)
    assert np.all((q >= b[:, 0]) & (q <= b[:, 1]))
    assert np.ptp(q[:, 0]) > np.deg2rad(50)


@pytest.mark.parametrize(
    "text, key",
    [
        ("q1 = [30, -30]\n", "q1"),
        ("q2 = [-150, -60]\n", "q2"),  # below the -140 deg limit
        ("q1 = [0, 10]\nspeed = 3\n", "speed"),
        ("q7 = [0, 10]\n", "q7"),  # the KR300 has 6 joints
        ("q1 = [0, 'a']\n", "q1"),
        ("q1 = [0, 10\n", "invalid TOML"),
        ("", "no joint range"),
    ],
)
def test_bad_region_files(kr300, tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError) as e:
        load_region(f, kr300)
    assert str(f) in str(e.value) and key in str(e.value)


def test_region_without_room_is_refused(kr300):
    sim = SimulatedRobot(kr300)
    b = np.array(kr300.limits)
    b[4] = np.deg2rad([-2, 2])  # the wrist singularity: never admissible
    with pytest.raises(InputError):
        sim.sample_joints(10, rng=np.random.default_rng(0), region=b)
    assert isinstance(Region(ranges=((0, 0.0, 0.1),)), Region)


# ---------------------------------------------------------------------------
# the floor
# ---------------------------------------------------------------------------


def test_floor_estimate(kr300):
    geo = estimate_floor(kr300, SimConfig.ideal(sigma_joint_offset_deg=0.05, sigma_length_mm=0.4, sigma_tool_mm=0.5),
                         n_fit=60, n_test=200, rng=np.random.default_rng(0))
    assert geo["nominal"]["mean_mm"] > 0.5
    assert geo["floor"]["max_mm"] < 1e-6  # pure geometry: Gauss-Newton recovers it exactly
    r = estimate_floor(kr300, SimConfig(), n_fit=300, n_test=1000, rng=np.random.default_rng(1))
    assert 0.05 <= r["floor"]["mean_mm"] <= 0.3
    assert 0.1 <= r["floor_measured"]["mean_mm"] <= 0.3
    assert r["floor"]["mean_mm"] < r["nongeometric"]["mean_mm"]  # the geometry absorbs part of it
    assert 2.0 <= r["nominal"]["mean_mm"] <= 5.0


# ---------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------


def _sim(tmp_path, name, *extra):
    out = tmp_path / name
    rc = main(["simulate", "--robot", KR300, "--n", "40", "--out", str(out), *extra])
    return rc, out


def test_cli_deterministic_same_robot_other_samples(tmp_path):
    rc1, a = _sim(tmp_path, "a.csv", "--kind", "pose", "--truth-out", str(tmp_path / "ta.json"))
    rc2, b = _sim(tmp_path, "b.csv", "--kind", "pose", "--truth-out", str(tmp_path / "tb.json"))
    rc3, c = _sim(tmp_path, "c.csv", "--kind", "pose", "--seed", "1", "--truth-out", str(tmp_path / "tc.json"))
    assert rc1 == rc2 == rc3 == 0
    assert a.read_bytes() == b.read_bytes()
    assert (tmp_path / "ta.json").read_bytes() == (tmp_path / "tb.json").read_bytes()
    assert (tmp_path / "ta.json").read_bytes() == (tmp_path / "tc.json").read_bytes()  # same robot
    ma, mc = read_measurements(a, dof=6), read_measurements(c, dof=6)
    assert not np.allclose(ma.q, mc.q)
    rc4, d = _sim(tmp_path, "d.csv", "--robot-seed", "1", "--truth-out", str(tmp_path / "td.json"))
    assert rc4 == 0
    assert json.loads((tmp_path / "td.json").read_text())["true_vector"] != json.loads(
        (tmp_path / "ta.json").read_text())["true_vector"]


@pytest.mark.parametrize("kind", ["point", "pose", "smr3", "distance"])
def test_cli_file_reads_back(tmp_path, kind):
    rc, out = _sim(tmp_path, f"{kind}.csv", "--kind", kind, "--seed", "3")
    assert rc == 0
    m = read_measurements(out, dof=6)
    assert m.kind == kind and len(m) == 40
    np.testing.assert_allclose(m.t_s, 20.0 * np.arange(40))
    assert np.all(m.sigma > 1e-6) and np.all(m.sigma < 1e-4)
    # the same file from the API: the CLI is a thin shell
    robot = load_robot(KR300)
    sim = SimulatedRobot(robot)
    ss_q, ss_n = np.random.SeedSequence(3).spawn(2)
    q = np.deg2rad(np.round(np.rad2deg(sim.sample_joints(40, rng=np.random.default_rng(ss_q))), 6))
    ref = sim.measure(q, kind, rng=np.random.default_rng(ss_n))
    np.testing.assert_allclose(m.q, ref.q, atol=1e-8)
    if kind == "distance":
        np.testing.assert_allclose(m.L, ref.L, atol=2e-9)
    else:
        np.testing.assert_allclose(m.p, ref.p, atol=2e-9)


def test_cli_true_is_the_noise_free_truth(tmp_path):
    rc1, noisy = _sim(tmp_path, "n.csv", "--seed", "2")
    rc2, truth = _sim(tmp_path, "t.csv", "--seed", "2", "--true")
    assert rc1 == rc2 == 0
    mn, mt = read_measurements(noisy, dof=6), read_measurements(truth, dof=6)
    np.testing.assert_array_equal(mn.q, mt.q)
    sim = SimulatedRobot(load_robot(KR300))
    np.testing.assert_allclose(mt.p, sim.true_point(mt.q), atol=2e-9)
    e = _dist(mn.p, mt.p) * 1e3
    assert 0.01 < e.mean() < 0.15


def test_cli_frame_tracker(tmp_path):
    rc, out = _sim(tmp_path, "t.csv", "--frame", "tracker", "--true")
    assert rc == 0
    m = read_measurements(out, dof=6)
    T = tracker_pose()
    robot = load_robot(KR300)
    # a rigid transform of the base-frame truth, roughly the tracker pose
    p_nom = fk_point(robot, m.q) @ T[:3, :3].T + T[:3, 3]
    assert _dist(m.p, p_nom).mean() * 1e3 < 10
    assert _dist(m.p, fk_point(robot, m.q)).mean() > 1.0


def test_cli_refuses_overwrite(tmp_path, capsys):
    rc, out = _sim(tmp_path, "a.csv")
    before = out.read_bytes()
    rc2, _ = _sim(tmp_path, "a.csv", "--seed", "5")
    assert rc == 0 and rc2 == 2
    assert out.read_bytes() == before
    assert "--force" in capsys.readouterr().err
    rc3, _ = _sim(tmp_path, "a.csv", "--seed", "5", "--force")
    assert rc3 == 0 and out.read_bytes() != before


def test_cli_bad_region_exit_2(tmp_path, capsys):
    reg = tmp_path / "region.toml"
    reg.write_text("q2 = [-200, -60]\n")
    rc, out = _sim(tmp_path, "a.csv", "--region", str(reg))
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert str(reg) in err and "q2" in err and "limits" in err
    assert main(["simulate", "--robot", KR300, "--n", "0", "--out", str(tmp_path / "x.csv")]) == 2


def test_cli_region_and_drift(tmp_path):
    reg = tmp_path / "region.toml"
    reg.write_text("q1 = [-30, 30]\nq5 = [30, 90]\n")
    rc, out = _sim(tmp_path, "a.csv", "--region", str(reg), "--drift-mm", "0.3", "--dt-s", "60")
    assert rc == 0
    m = read_measurements(out, dof=6)
    assert np.all(np.abs(np.rad2deg(m.q[:, 0])) <= 30) and np.all(np.rad2deg(m.q[:, 4]) >= 30)
    np.testing.assert_allclose(m.t_s, 60.0 * np.arange(40))
    assert m.temp_c is not None and np.all(np.diff(m.temp_c) > 0)


def test_cli_help_teaches(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = capsys.readouterr().out
    assert "Examples:" in out and "--robot-seed" in out and "q1 = [-30, 30]" in out


def test_replace_keeps_instance(kr300):
    """A thin check that replacing the config's noise keeps the robot: the truth of noise-only changes."""
    a = SimulatedRobot(kr300, SimConfig())
    b = SimulatedRobot(kr300, replace(SimConfig(), tracker_sigma_um=30.0, repeatability_mm=0.03))
    np.testing.assert_array_equal(a.true_point(np.zeros((1, 6)) + 0.1), b.true_point(np.zeros((1, 6)) + 0.1))


def test_cli_measures_given_joints(tmp_path):
    from runtime.measurements import write_joints

    robot = load_robot(KR300)
    q = np.deg2rad([[10.0, -80.0, 90.0, 0.0, 45.0, 0.0], [-20.0, -60.0, 70.0, 30.0, -50.0, 10.0]])
    j = tmp_path / "j.csv"
    write_joints(j, q)
    out = tmp_path / "m.csv"
    assert main(["simulate", "--robot", KR300, "--joints", str(j), "--true", "--out", str(out)]) == 0
    m = read_measurements(out, dof=6)
    np.testing.assert_allclose(m.q, q, atol=1e-12)
    np.testing.assert_allclose(m.p, SimulatedRobot(robot).true_point(q), atol=1e-9)
    assert main(["simulate", "--robot", KR300, "--joints", str(j), "--n", "3", "--out", str(tmp_path / "x.csv")]) == 2
