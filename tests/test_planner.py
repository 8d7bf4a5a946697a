"""Active-learning planner (trainer/planner.py).

The must-show (issue 3, hybrid-gpr paper V-A): on a simulated KR300 whose
geometry was identified over the whole workspace, active learning in a
sub-workspace starts from 5 Halton points, stops by itself with <= 30
measurements and reaches a TRUE hybrid-model error of mean <= 0.08 mm, max
<= 0.20 mm on 200 held-out targets of the same sub-workspace (paper: 0.080 /
0.182 mm with 24 measurements). The rest holds the pieces to outside
references: scipy's Halton sequence, the stopping rule on hand-made
sequences, the GP variance recomputed from the spec formulas, JSON round trips.
"""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import qmc

from runtime.errors import InputError
from runtime.kinematics import fk_point, fk_tool
from runtime.measurements import Measurements
from runtime.robot import load_robot
from trainer.gpr import matern15, predict_from_spec
from trainer.identify import identify
from trainer.planner import (
    PlanSession,
    PlanSettings,
    candidate_grid,
    halton_initial,
    hybrid_errors,
    run_auto,
    spread_settled,
    truth_on_holdout,
)
from trainer.simulator import Region, SimConfig, SimulatedRobot

# A KR300 with more non-geometric error than the simulator's default: after geometric
# calibration over the whole workspace the paper's KR300 kept 0.46 mm mean / 0.80 mm max
# on its (measured) training set (Table VII); the default simulator keeps ~0.09 mm mean,
# about the target already, so the protocol would show nothing. 4x the default gravity
# compliance and gear errors leave ~0.35 / 0.58 mm TRUE error in this sub-workspace
# (~0.4 / 0.6 mm against the measured training points; bench/gpr-results.md).
PAPER_LIKE = SimConfig(compliance_max_urad=400.0, gear_amp_urad=80.0)
SUB = Region(ranges=tuple((i, np.deg2rad(lo), np.deg2rad(hi)) for i, (lo, hi) in enumerate(
    [(-30, 30), (-90, -50), (60, 110), (-30, 30), (30, 90), (-30, 30)])), source="sub-workspace")


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


# -- the must-show --------------------------------------------------------------------------


def test_hybrid_gpr_protocol_stops_by_itself_and_reaches_the_papers_accuracy(kr300):
    sim = SimulatedRobot(kr300, PAPER_LIKE)
    # 1. geometric identification over the whole workspace (the paper's first step)
    rng = np.random.default_rng(1)
    q_id = sim.sample_joints(100, rng=rng)
    cal = identify(kr300, sim.measure(q_id, "pose", rng=rng))
    model = cal.world_model()
    # 2. active learning in the sub-workspace with the default settings
    S = candidate_grid(kr300, SUB.bounds(kr300), 2000, seed=0)
    session = PlanSession.create(kr300, S, settings=PlanSettings(), calibration=cal)
    q_hold = sim.sample_joints(200, rng=np.random.default_rng(2), region=SUB)
    p_true = sim.true_point(q_hold)  # TRUE, noise-free
    geometric = np.linalg.norm(p_true - fk_point(model, q_hold), axis=1) * 1e3
    run_auto(session, sim, rng=np.random.default_rng(5), truth=truth_on_holdout(sim, model, q_hold))
    assert session.stopped and session.stop_reason.startswith("sigma spread settled"), session.stop_reason
    assert session.history[0]["n"] == 5  # the 5 Halton points
    assert session.n_measured <= 30, session.n_measured
    # the hybrid model |p_true - (p_model + gpr)|, recomputed here from the final fit
    err = hybrid_errors(p_true, model, session.fit(), q_hold) * 1e3
    np.testing.assert_allclose(err.mean(), session.history[-1]["true_mean_mm"], rtol=1e-9)
    assert err.mean() <= 0.08, (err.mean(), err.max(), session.n_measured)
    assert err.max() <= 0.20, (err.mean(), err.max(), session.n_measured)
    # the geometric model alone is far from it: the gain is the GPR's
    assert geometric.mean() >= 4 * err.mean() and geometric.max() >= 3 * err.max(), (geometric.mean(), geometric.max())


# -- pieces ---------------------------------------------------------------------------------


def test_spread_settled_on_hand_made_sequences():
    s = [10.0, 8.0, 6.0, 5.0, 5.02, 4.99, 5.01]
    assert not spread_settled(s[:4], 3, 0.05)
    assert spread_settled(s, 3, 0.05)  # 5.0 .. 5.02 over the last 4 values
    assert not spread_settled(s, 4, 0.05)  # the window reaches back to 6.0
    assert spread_settled(s[:5], 1, 0.05)  # one step is easily fooled: 5.0 -> 5.02
    assert not spread_settled([1.0, 1.2, 1.0, 1.2], 3, 0.1)
    assert not spread_settled([], 1, 1.0)


def test_candidate_grid_is_admissible_deterministic_and_in_the_box(kr300):
    b = SUB.bounds(kr300)
    S = candidate_grid(kr300, b, 500, seed=3)
    assert S.shape == (500, 6)
    assert np.all((S >= b[:, 0]) & (S <= b[:, 1]))
    assert SimulatedRobot(kr300).admissible(S).all()
    np.testing.assert_array_equal(S, candidate_grid(kr300, b, 500, seed=3))
    assert not np.array_equal(S, candidate_grid(kr300, b, 500, seed=4))
    # the whole workspace has inadmissible configurations: they are dropped, the count kept
    S_all = candidate_grid(kr300, np.array(kr300.limits), 300, seed=0)
    assert S_all.shape == (300, 6) and SimulatedRobot(kr300).admissible(S_all).all()
    with pytest.raises(InputError, match="bounds"):
        candidate_grid(kr300, b[:5], 10)


def test_initial_points_are_the_halton_sequence_snapped_to_the_candidates():
    # candidates: a fine 2-D lattice on [0, 1]^2; the snapped points are the
    # lattice nodes nearest to scipy's scrambled Halton points
    g = np.linspace(0.0, 1.0, 41)
    S = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    idx = halton_initial(S, 5, seed=7)
    h = qmc.Halton(d=2, scramble=True, seed=7).random(5)
    assert len(set(idx.tolist())) == 5
    assert np.abs(S[idx] - h).max() <= 0.5 * (g[1] - g[0]) + 1e-12
    np.testing.assert_array_equal(idx, halton_initial(S, 5, seed=7))


def _session(kr300, n_cand=300, **kw):
    S = candidate_grid(kr300, SUB.bounds(kr300), n_cand, seed=0)
    return PlanSession.create(kr300, S, settings=PlanSettings(**kw))


def _measure(sim, session, idx, seed, kind="point"):
    m = sim.measure(session.candidates[idx], kind, rng=np.random.default_rng(seed))
    return Measurements(kind=m.kind, q=m.q, p=m.p, R=m.R, sigma=m.sigma, source=f"meas{seed}.csv")


def test_propose_maximises_sigma_and_a_batch_is_the_sequential_choice(kr300):
    sim = SimulatedRobot(kr300)
    s = _session(kr300)
    init = s.propose(5)
    np.testing.assert_array_equal(init, s.init)
    s.add(_measure(sim, s, init, 1))
    gpr = s.fit()
    sig = s.sigma_map(gpr)
    picks = s.propose(3, gpr=gpr)
    free = np.ones(len(sig), bool)
    free[init] = False
    assert picks[0] == np.argmax(np.where(free, sig, -1))
    assert len(set(picks.tolist()) | set(init.tolist())) == 8
    # the second pick maximises the variance once the first is in the training set
    # (same hyper-parameters): recomputed with the spec formulas of trainer/gpr.py
    spec = gpr.to_spec()
    Xa = np.vstack([spec["X"], (s.candidates[picks[:1]] - spec["x_offset"]) / spec["x_scale"]])
    K = matern15(Xa, Xa, spec["length_scale"], spec["signal_var"]) + (gpr.noise_var_ + 1e-10) * np.eye(len(Xa))
    aug = {**spec, "X": Xa, "alpha": np.zeros((len(Xa), 3)), "K_inv": np.linalg.inv(K)}
    _, sig2 = predict_from_spec(aug, s.candidates, return_std=True)
    free[picks[0]] = False
    assert picks[1] == np.argmax(np.where(free, sig2[:, 0], -1))


def test_session_json_round_trip_reproduces_the_fit(kr300, tmp_path):
    sim = SimulatedRobot(kr300)
    s = _session(kr300)
    s.add(_measure(sim, s, s.propose(5), 1))
    s.add(_measure(sim, s, s.propose(2), 2))
    path = s.save(tmp_path / "s.json")
    t = PlanSession.load(path)
    np.testing.assert_allclose(t.candidates, s.candidates, rtol=0, atol=1e-15)
    assert t.history == json.loads(json.dumps(s.history))
    assert t.nominal.sha256() == kr300.sha256() and t.settings == s.settings
    q1, y1 = s.residuals()
    q2, y2 = t.residuals()
    np.testing.assert_allclose(y2, y1, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(t.propose(1), s.propose(1))
    np.testing.assert_allclose(t.sigma_map(t.fit()), s.sigma_map(s.fit()), rtol=1e-8, atol=1e-12)
    # never overwritten without force
    with pytest.raises(FileExistsError):
        s.save(path)


def test_residuals_are_measured_minus_model_with_orientation_for_poses(kr300):
    sim = SimulatedRobot(kr300)
    s = _session(kr300)
    m = _measure(sim, s, s.propose(5), 3, kind="pose")
    s.add(m)
    q, y = s.residuals()
    assert y.shape == (5, 6) and s.fit().n_outputs == 6
    np.testing.assert_allclose(y[:, :3], m.p - fk_point(kr300, m.q), atol=1e-9)
    # orientation residual: the rotation vector of R_meas R_model^T (scipy's, as the reference)
    R = fk_tool(kr300, m.q)[:, :3, :3]
    ref = Rotation.from_matrix(m.R @ np.swapaxes(R, 1, 2)).as_rotvec()
    np.testing.assert_allclose(y[:, 3:], ref, atol=1e-12)
    assert 1e-4 < np.abs(ref).max() < 1e-2  # the tool's ~0.1 deg orientation error
    assert PlanSession.create(kr300, s.candidates, settings=PlanSettings(position_only=True)).n_outputs == 3


def test_add_matches_candidates_and_refuses_bad_data(kr300):
    sim = SimulatedRobot(kr300)
    s = _session(kr300)
    idx = s.propose(5)
    m = _measure(sim, s, idx, 4)
    off = sim.measure(np.array([[0.0, -1.2, 1.5, 0.0, 1.0, 0.0]]), "point", rng=np.random.default_rng(0))
    info = s.add_measurements(m)
    assert info == {"added": 5, "matched": 5, "off_grid": 0}
    assert s.add_measurements(off) == {"added": 1, "matched": 0, "off_grid": 1}
    assert sorted(s.measured_candidates().tolist()) == sorted(idx.tolist())
    with pytest.raises(InputError, match=r"meas4.csv:3: these joints were already measured"):
        s.add_measurements(m.subset([1]))
    assert s.add_measurements(m.subset([1]), allow_repeat=True)["added"] == 1
    wire = Measurements(kind="distance", q=m.q, L=np.ones(5), source="w.csv")
    with pytest.raises(InputError, match="w.csv: distance"):
        s.add_measurements(wire)
    with pytest.raises(InputError, match="q1..q5"):
        s.add_measurements(Measurements(kind="point", q=m.q[:, :5], p=m.p, source="x.csv"))
    with pytest.raises(InputError, match="outside the joint limits"):
        PlanSession.create(kr300, np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]))  # q2 = 0 is beyond -5 deg
    other = load_robot("abb-irb120")
    sim_other = SimulatedRobot(other)
    q_other = sim_other.sample_joints(30, rng=np.random.default_rng(0))
    cal = identify(other, sim_other.measure(q_other, "pose", rng=np.random.default_rng(1)))
    with pytest.raises(InputError, match="calibration of abb-irb120"):
        PlanSession.create(kr300, s.candidates, calibration=cal)


def test_stops_at_max_points_and_then_proposes_nothing(kr300):
    sim = SimulatedRobot(kr300)
    s = _session(kr300, n_cand=200, max_points=7, window=10)
    run_auto(s, sim, rng=np.random.default_rng(0))
    assert s.stopped and "max_points" in s.stop_reason and s.n_measured == 7
    assert [h["n"] for h in s.history] == [5, 6, 7]
    assert s.propose(1).size == 0


def test_settings_and_corrupt_sessions_are_refused(kr300, tmp_path):
    with pytest.raises(InputError, match="window"):
        PlanSettings(window=0)
    with pytest.raises(InputError, match="tol"):
        PlanSettings(tol=-1.0)
    with pytest.raises(InputError, match="max_points"):
        PlanSettings(n_init=5, max_points=3)
    s = _session(kr300, n_cand=50)
    d = s.to_json()
    for key, value, match in (("kind", "other", "not an edgecomp plan"), ("format", 9, "format"),
                              ("robot_sha256", "0" * 64, "robot_sha256"), ("candidates_deg", [[1, 2]], "candidates_deg"),
                              ("measured", [{"q_deg": [0] * 6}], r"measured\[0\]")):
        p = tmp_path / f"{key}.json"
        p.write_text(json.dumps({**d, key: value}))
        with pytest.raises(InputError, match=match):
            PlanSession.load(p)
    p = tmp_path / "settings.json"
    p.write_text(json.dumps({**d, "settings": {**d["settings"], "bogus": 1}}))
    with pytest.raises(InputError, match="bogus"):
        PlanSession.load(p)
    p = tmp_path / "trunc.json"
    p.write_text(json.dumps(d)[:100])
    with pytest.raises(InputError, match="invalid JSON"):
        PlanSession.load(p)
