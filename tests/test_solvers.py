"""Global identification solvers (DE, PSO, SGA, RLSGA) beside Levenberg–Marquardt.

Held to: a second forward-kinematics implementation (the vectorised
``batch_cost`` against the per-candidate ``cost``), held-out data the solvers
never saw (synthetic IRB 120 draw-wire data, the rlsga paper's robot and
kind, and KR300 point data), LM from the nominal start (``refine`` may never
be worse), and the search box (every evaluated point is inside it).
"""

import json

import numpy as np
import pytest

from edgecomp.cli import main
from runtime.errors import InputError
from runtime.kinematics import fk_tool
from runtime.measurements import Measurements, write_measurements
from runtime.robot import load_robot
from runtime.transforms import T_to_xyz_rpy, matrix_from_rotvec, xyz_rpy_to_T
from trainer.calibration import load_calibration
from trainer.identify import holdout_stats, identify, prepare_problem
from trainer.solvers import GLOBAL_SOLVERS, SOLVERS, Bounds, default_bounds, make_solver
from trainer.solvers.rlsga import PolicyNetwork

ANCHOR = np.array([0.45, 0.15, 0.0])


def perturbed(robot, rng, *, base_T=None):
    """The robot with realistic geometric errors (0.4 mm lengths, 0.05 deg offsets, tool 0.5 mm)."""
    v = robot.to_vector().copy()
    n = robot.dof
    v[0 : 4 * n : 4] += np.deg2rad(rng.normal(0, 0.03, n))
    v[1 : 4 * n : 4] += rng.normal(0, 4e-4, n)
    v[2 : 4 * n : 4] += np.deg2rad(rng.normal(0, 0.05, n))
    v[3 : 4 * n : 4] += rng.normal(0, 4e-4, n)
    if base_T is not None:
        xyz, rpy = T_to_xyz_rpy(base_T)
        v[4 * n : 4 * n + 3], v[4 * n + 3 : 4 * n + 6] = xyz, rpy
    v[-6:-3] += rng.normal(0, 5e-4, 3)
    return robot.with_vector(v)


def make_data(kind, true, q, rng, *, noise=2e-5):
    n = len(q)
    T = fk_tool(true, q)
    sig = np.full(n, 2e-5)
    if kind == "point":
        return Measurements(kind="point", q=q, p=T[:, :3, 3] + rng.normal(0, noise, (n, 3)), sigma=sig, source="syn.csv")
    if kind == "pose":
        R = matrix_from_rotvec(rng.normal(0, 1e-5, (n, 3))) @ T[:, :3, :3]
        return Measurements(kind="pose", q=q, p=T[:, :3, 3] + rng.normal(0, noise, (n, 3)), R=R, sigma=sig, source="syn.csv")
    L = np.linalg.norm(T[:, :3, 3] - ANCHOR, axis=1) + rng.normal(0, noise, n)
    return Measurements(kind="distance", q=q, L=L, sigma=sig, source="syn.csv")


def _case(name, kind, seed):
    robot = load_robot(name)
    rng = np.random.default_rng(seed)
    true = perturbed(robot, rng)
    sample = lambda n: rng.uniform(robot.limits[:, 0], robot.limits[:, 1], (n, robot.dof))  # noqa: E731
    train = make_data(kind, true, sample(80), rng)
    hold = make_data(kind, true, sample(100), rng, noise=0.0)
    return robot, train, hold


@pytest.fixture(scope="module")
def cases():
    return {
        "irb120-distance": _case("abb-irb120", "distance", 7),
        "kr300-point": _case("kuka-kr300-r2500", "point", 7),
    }


@pytest.fixture(scope="module")
def lm_results(cases):
    out = {}
    for key, (robot, train, hold) in cases.items():
        cal = identify(robot, train)
        out[key] = (cal, holdout_stats(cal, hold))
    return out


def _rms(stats, stage):
    return stats[stage]["rms_mm"]


# -- the vectorised cost is a second implementation of the forward kinematics ---------


@pytest.mark.parametrize("name", ["abb-irb120", "kuka-kr300-r2500"])  # dh and mdh
@pytest.mark.parametrize("kind,frame", [("point", "base"), ("pose", "tracker"), ("distance", "base")])
def test_batch_cost_equals_cost_of_each_candidate(name, kind, frame):
    robot = load_robot(name)
    rng = np.random.default_rng(1)
    base_T = xyz_rpy_to_T([2.6, 1.4, -0.4], np.deg2rad([1.0, -2.0, 30.0])) if frame == "tracker" else None
    true = perturbed(robot, rng, base_T=base_T)
    q = rng.uniform(robot.limits[:, 0], robot.limits[:, 1], (60, robot.dof))
    prob, _, _ = prepare_problem(robot, make_data(kind, true, q, rng), frame=frame)
    b = default_bounds(prob)
    X = b.from_unit(rng.random((70, prob.n_free)))  # more than one chunk
    ref = np.array([prob.cost(x) for x in X])
    got = prob.batch_cost(X, chunk=32)
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    assert got.shape == (70,) and prob.batch_cost(X[0]).shape == (1,)


def test_default_bounds_are_8_mm_and_8_deg_by_unit(cases):
    robot, train, _ = cases["irb120-distance"]
    prob, _, _ = prepare_problem(robot, train)
    b = default_bounds(prob, bounds_mm=8, bounds_deg=8, frame_mm=20)
    half = 0.5 * b.width
    for name, unit, h, c in zip(prob.free, prob.units(), half, 0.5 * (b.lower + b.upper)):
        if unit == "deg":
            assert h == pytest.approx(np.deg2rad(8.0)), name
        elif name.startswith("anchor"):
            assert h == pytest.approx(0.020), name  # around the closed-form anchor
        else:
            assert h == pytest.approx(0.008), name
    np.testing.assert_allclose(0.5 * (b.lower + b.upper), prob.x0, atol=1e-15)
    assert set(prob.units()) == {"mm", "deg"}
    with pytest.raises(InputError, match="bounds-mm"):
        default_bounds(prob, bounds_mm=0)
    with pytest.raises(ValueError):
        Bounds([0.0, 1.0], [1.0, 1.0])


# -- every solver: better than nominal on data it never saw ----------------------------


@pytest.mark.parametrize("key", ["irb120-distance", "kr300-point"])
@pytest.mark.parametrize("solver", GLOBAL_SOLVERS)
def test_global_solver_beats_nominal_on_held_out_data(cases, key, solver):
    robot, train, hold = cases[key]
    cal = identify(robot, train, solver=solver, seed=3, budget=15000, solver_options={"population": 50})
    stats = holdout_stats(cal, hold)
    assert _rms(stats, "geometric") < 0.75 * _rms(stats, "nominal"), stats
    si = cal.fit["solver"]
    assert si["name"] == solver and si["seed"] == 3 and si["budget"] == 15000
    assert si["nfev"] == 15000 and si["wall_s"] > 0 and si["global"]["within_bounds"]


@pytest.mark.parametrize("key", ["irb120-distance", "kr300-point"])
@pytest.mark.parametrize("solver", GLOBAL_SOLVERS)
def test_refine_is_never_worse_than_lm_from_nominal(cases, lm_results, key, solver):
    robot, train, hold = cases[key]
    lm_cal, lm_stats = lm_results[key]
    cal = identify(robot, train, solver=solver, refine=True, seed=5, budget=1000, solver_options={"population": 20})
    stats = holdout_stats(cal, hold)
    assert _rms(lm_stats, "geometric") < 0.05 * _rms(lm_stats, "nominal")  # LM itself works here
    assert _rms(stats, "geometric") <= _rms(lm_stats, "geometric") + 1e-6
    assert cal.fit["geometric"]["rms_mm"] <= lm_cal.fit["geometric"]["rms_mm"] + 1e-6
    si = cal.fit["solver"]
    assert si["refine"] and si["nfev"] == 1000 + si["refined"]["nfev"]
    # LM from the global best reaches LM's minimum by itself (the start is only a safeguard)
    assert si["refined"]["cost_from_global"] <= si["refined"]["cost_from_start"] * (1 + 1e-8)


def test_lm_default_is_unchanged_unbounded_minpack(cases):
    robot, train, _ = cases["kr300-point"]
    prob, _, _ = prepare_problem(robot, train)
    res = make_solver("lm").solve(prob)
    J, r = prob.jacobian(res.x), prob.residuals(res.x)
    assert res.info["method"] == "lm" and res.success
    # the normal equations hold at the solution: J^T r ~ 0 relative to |J^T| |r|
    assert np.abs(J.T @ r).max() < 1e-6 * np.linalg.norm(J, axis=0).max() * np.linalg.norm(r)
    si = identify(robot, train).fit["solver"]
    assert (si["name"], si["refine"], si["seed"], si["budget"], si["nfev"]) == ("lm", False, None, None, res.nfev)
    assert 0 < si["wall_s"] < 5


# -- bounds, seeds ---------------------------------------------------------------------


class _Recorder:
    """Wraps a problem and records every candidate a solver evaluates."""

    def __init__(self, prob):
        self.prob, self.X = prob, []

    def __getattr__(self, name):
        return getattr(self.prob, name)

    def batch_cost(self, X):
        self.X.append(np.array(X))
        return self.prob.batch_cost(X)


@pytest.mark.parametrize("solver", list(SOLVERS))
def test_bounds_are_respected_even_when_they_bind(cases, solver):
    robot, train, _ = cases["kr300-point"]
    prob, _, _ = prepare_problem(robot, train)
    # a box far narrower than the errors: the unbounded optimum lies outside it
    b = default_bounds(prob, bounds_mm=0.05, bounds_deg=0.002)
    assert not b.contains(make_solver("lm").solve(prob).x)
    rec = _Recorder(prob)
    res = make_solver(solver, **({} if solver == "lm" else {"population": 20})).solve(
        rec, b, rng=np.random.default_rng(0), budget=600
    )
    assert b.contains(res.x)
    assert res.cost < prob.cost(prob.x0)
    if solver != "lm":
        X = np.concatenate(rec.X)
        assert len(X) == res.nfev == 600 and b.contains(X).all()
        assert res.history.shape == (30,) and np.all(np.diff(res.history) <= 0)
        assert res.cost == pytest.approx(prob.cost(res.x), rel=1e-12)


@pytest.mark.parametrize("solver", GLOBAL_SOLVERS)
def test_same_seed_same_result_different_seed_different(cases, solver):
    robot, train, _ = cases["irb120-distance"]
    prob, _, _ = prepare_problem(robot, train)
    b = default_bounds(prob)
    s = make_solver(solver, population=20, **({"train_steps": 100} if solver == "rlsga" else {}))
    runs = [s.solve(prob, b, rng=np.random.default_rng(seed), budget=800) for seed in (11, 11, 12)]
    np.testing.assert_array_equal(runs[0].x, runs[1].x)
    np.testing.assert_array_equal(runs[0].history, runs[1].history)
    assert not np.array_equal(runs[0].x, runs[2].x)
    opts = {"population": 20, **({"train_steps": 50} if solver == "rlsga" else {})}
    a = identify(robot, train, solver=solver, seed=4, budget=400, solver_options=opts)
    c = identify(robot, train, solver=solver, seed=4, budget=400, solver_options=opts)
    assert [p.value for p in a.parameters] == [p.value for p in c.parameters]


def test_global_solver_needs_bounds_rng_and_budget(cases):
    robot, train, _ = cases["irb120-distance"]
    prob, _, _ = prepare_problem(robot, train)
    with pytest.raises(InputError, match="needs bounds"):
        make_solver("sga").solve(prob, None, rng=np.random.default_rng(0))
    with pytest.raises(InputError, match="needs an rng"):
        make_solver("sga").solve(prob, default_bounds(prob))
    with pytest.raises(InputError, match="too small"):
        make_solver("pso", population=50).solve(prob, default_bounds(prob), rng=np.random.default_rng(0), budget=60)
    with pytest.raises(InputError, match="unknown solver"):
        identify(robot, train, solver="ga")
    with pytest.raises(InputError, match="nothing to refine"):
        identify(robot, train, refine=True)
    with pytest.raises(InputError, match="budget"):
        identify(robot, train, solver="de", budget=0)


# -- RLSGA: the paper's network, trained on SGA's own velocities -----------------------


def test_rlsga_policy_is_the_papers_network_and_learns_sga_velocities(cases):
    net = PolicyNetwork()
    shapes = [tuple(m.weight.shape) for m in net if hasattr(m, "weight")]
    assert shapes == [(30, 4), (30, 30), (30, 30), (30, 30), (30, 30), (1, 30)]  # 4-30-30-30-30-30-1
    robot, train, _ = cases["irb120-distance"]
    prob, _, _ = prepare_problem(robot, train)
    res = make_solver("rlsga", population=20, retrain_every=15, train_steps=150).solve(
        prob, default_bounds(prob), rng=np.random.default_rng(0), budget=1000
    )
    info = res.info
    assert info["warmup_generations"] == 12 and len(info["policy_mse"]) >= 2
    # on standardised SGA velocities (1.0 = predicting their mean): the policy imitates SGA
    assert max(info["policy_mse"]) < 0.05
    assert info["n_samples"] > 12 * 20 * prob.n_free


# -- the command line ------------------------------------------------------------------


def test_cli_global_solver_with_refine_records_the_run(cases, tmp_path, capsys):
    robot, train, hold = cases["irb120-distance"]
    write_measurements(tmp_path / "train.csv", train)
    write_measurements(tmp_path / "hold.csv", hold)
    out = tmp_path / "cal.json"
    argv = ["identify", "--robot", "abb-irb120", "--data", tmp_path / "train.csv", "--holdout", tmp_path / "hold.csv"]
    argv += ["--solver", "pso", "--refine", "--seed", "9", "--budget", "1000", "--bounds-mm", "6", "--bounds-deg", "4"]
    code = main([str(a) for a in argv + ["--out", out, "--json"]])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    si = summary["fit"]["solver"]
    assert (si["name"], si["seed"], si["budget"], si["refine"], si["bounds_mm"], si["bounds_deg"]) == ("pso", 9, 1000, True, 6.0, 4.0)
    assert load_calibration(out).fit["solver"]["seed"] == 9
    assert summary["holdout"]["geometric"]["rms_mm"] < 0.05 * summary["holdout"]["nominal"]["rms_mm"]
    code = main([str(a) for a in argv[:5] + ["--solver", "sga", "--budget", "10", "--out", tmp_path / "x.json"]])
    assert code == 2 and "too small" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
