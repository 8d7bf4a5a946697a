"""Identification on synthetic data with known geometry (no simulator needed).

Held to: finite differences (the residual Jacobian), exact recovery from
noise-free data (the fitted model reproduces the true one), and the
structure of the robot (parallel axes 2/3 of the KR300 make d2/d3 redundant).
"""

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.kinematics import fk_point, fk_tool
from runtime.measurements import Measurements
from runtime.robot import load_robot
from runtime.transforms import T_to_xyz_rpy, matrix_from_rotvec, xyz_rpy_to_T
from trainer.identify import holdout_stats, identify, prepare_problem
from trainer.problem import IdentificationProblem, candidate_parameters


def perturbed(robot, rng, *, base_T=None):
    v = robot.to_vector().copy()
    n = robot.dof
    for i in range(n):
        v[4 * i + 0] += np.deg2rad(rng.normal(0, 0.03))
        v[4 * i + 1] += rng.normal(0, 4e-4)
        v[4 * i + 2] += np.deg2rad(rng.normal(0, 0.05))
        v[4 * i + 3] += rng.normal(0, 4e-4)
    if base_T is None:
        v[4 * n : 4 * n + 3] += rng.normal(0, 3e-4, 3)
        v[4 * n + 3 : 4 * n + 6] += np.deg2rad(rng.normal(0, 0.02, 3))
    else:
        xyz, rpy = T_to_xyz_rpy(base_T)
        v[4 * n : 4 * n + 3], v[4 * n + 3 : 4 * n + 6] = xyz, rpy
    v[-6:-3] += rng.normal(0, 5e-4, 3)
    v[-3:] += np.deg2rad(rng.normal(0, 0.1, 3))
    return robot.with_vector(v)


def sample(robot, rng, n):
    return rng.uniform(robot.limits[:, 0], robot.limits[:, 1], (n, robot.dof))


def make_data(kind, true, q, rng, *, noise=0.0, anchor=(1.0, 0.5, 0.2)):
    n = len(q)
    T = fk_tool(true, q)
    sig = np.full(n, 2e-5)
    if kind == "point":
        return Measurements(kind="point", q=q, p=T[:, :3, 3] + rng.normal(0, noise, (n, 3)), sigma=sig, source="syn.csv")
    if kind == "pose":
        R = matrix_from_rotvec(rng.normal(0, noise * 10, (n, 3))) @ T[:, :3, :3]
        return Measurements(kind="pose", q=q, p=T[:, :3, 3] + rng.normal(0, noise, (n, 3)), R=R, sigma=sig, source="syn.csv")
    L = np.linalg.norm(T[:, :3, 3] - np.asarray(anchor), axis=1) + rng.normal(0, noise, n)
    return Measurements(kind="distance", q=q, L=L, sigma=sig, source="syn.csv")


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


@pytest.mark.parametrize("kind", ["point", "pose", "distance"])
def test_residual_jacobian_matches_finite_differences(kr300, kind):
    rng = np.random.default_rng(3)
    true = perturbed(kr300, rng)
    q = sample(kr300, rng, 7)
    data = make_data(kind, true, q, rng)
    cand, _ = candidate_parameters(kr300, kind)
    prob = IdentificationProblem(perturbed(kr300, rng), data, cand, anchor=np.array([0.9, 0.4, 0.3]))
    x = prob.x0
    J = prob.jacobian(x)
    h = 1e-6
    for k in range(len(x)):
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        fd = (prob.residuals(xp) - prob.residuals(xm)) / (2 * h)
        scale = max(np.abs(fd).max(), 1.0)
        assert np.abs(fd - J[:, k]).max() / scale < 1e-6, (kind, cand[k])


@pytest.mark.parametrize("kind,frame", [("point", "base"), ("pose", "base"), ("pose", "tracker"), ("point", "tracker"), ("distance", "base")])
def test_noise_free_data_are_reproduced_exactly(kr300, kind, frame):
    rng = np.random.default_rng(11)
    base_T = xyz_rpy_to_T([2.6, 1.4, -0.4], np.deg2rad([1.0, -2.0, 30.0])) if frame == "tracker" else None
    true = perturbed(kr300, rng, base_T=base_T)
    q = sample(kr300, rng, 60)
    cal = identify(kr300, make_data(kind, true, q, rng), frame=frame)
    assert cal.fit["converged"]
    qh = sample(kr300, rng, 100)
    model = cal.world_model()
    if kind == "distance":
        a = cal.anchor
        err = np.abs(np.linalg.norm(fk_point(model, qh) - a, axis=1) - np.linalg.norm(fk_point(true, qh) - [1.0, 0.5, 0.2], axis=1))
    else:
        err = np.linalg.norm(fk_point(model, qh) - fk_point(true, qh), axis=1)
    # Pose data determine every parameter: exact. Point / distance data leave
    # wrist parameters redundant to first order only (alpha6, a6, theta6 vs the
    # tool point); their true deltas leave a second-order remainder below 2 um.
    assert err.max() < (1e-8 if kind == "pose" else 2e-6), err.max()
    nominal_err = np.linalg.norm(fk_point(cal.baseline_model(), qh) - fk_point(true, qh), axis=1)
    if kind != "distance":
        assert nominal_err.mean() > 1e-3  # the perturbation was real


def test_parallel_axes_d2_d3_reported_redundant_not_returned(kr300):
    rng = np.random.default_rng(5)
    true = perturbed(kr300, rng)
    q = sample(kr300, rng, 50)
    cal = identify(kr300, make_data("pose", true, q, rng, noise=2e-5), frame="base")
    by = {p.name: p for p in cal.parameters}
    assert by["d3"].status == "fixed"
    assert "redundant" in by["d3"].reason and "d2" in by["d3"].reason
    assert by["d3"].value == kr300.d[2]  # nominal, never an arbitrary value
    assert by["d2"].status == "identified"
    assert np.isfinite(cal.condition_number) and cal.condition_number < 1e3


def test_too_few_rows_is_a_clear_error(kr300):
    rng = np.random.default_rng(0)
    q = sample(kr300, rng, 5)
    with pytest.raises(InputError, match="equations for .* candidate parameters"):
        identify(kr300, make_data("point", perturbed(kr300, rng), q, rng))


def test_robust_loss_flags_and_resists_outliers(kr300):
    rng = np.random.default_rng(8)
    true = perturbed(kr300, rng)
    q = sample(kr300, rng, 80)
    data = make_data("point", true, q, rng, noise=2e-5)
    p = data.p.copy()
    bad = [7, 33, 61]
    p[bad] += np.array([3e-3, -2e-3, 4e-3])
    data = Measurements(kind="point", q=q, p=p, sigma=data.sigma, lines=np.arange(10, 90), source="syn.csv")
    plain = identify(kr300, data)
    robust = identify(kr300, data, loss="soft_l1")
    assert sorted(o["line"] for o in robust.outliers) == [17, 43, 71]
    qh = sample(kr300, rng, 200)
    hold = Measurements(kind="point", q=qh, p=fk_point(true, qh), source="hold")
    e_plain = holdout_stats(plain, hold)["geometric"]["mean_mm"]
    e_robust = holdout_stats(robust, hold)["geometric"]["mean_mm"]
    assert e_robust < 0.5 * e_plain
    assert e_robust < 0.05


def test_fix_pattern_keeps_nominal_and_unknown_pattern_errors(kr300):
    rng = np.random.default_rng(2)
    true = perturbed(kr300, rng)
    data = make_data("point", true, sample(kr300, rng, 40), rng)
    cal = identify(kr300, data, fix=["tool_*"])
    by = {p.name: p for p in cal.parameters}
    assert by["tool_x"].status == "fixed" and "user" in by["tool_x"].reason
    with pytest.raises(InputError, match="matches no free parameter"):
        prepare_problem(kr300, data, fix=["nonsense*"])
