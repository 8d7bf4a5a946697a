"""The ELM residual model (trainer/elm.py), held to the paper and to independent references.

- the paper's protocol on the simulated KR300 (default SimConfig, measured
  points with noise): 1000 training points, model-free (residual to the
  NOMINAL model, as the paper: the error of the controller's own model),
  200 held-out targets in the same region; the TRUE mean position error must
  drop by >= 80 % (paper, KR210: 83 %) with the one-shot target correction
  p' = p - e and with the iterative compensation;
- Theorem 1 of the paper (h = N nodes, random parameters: H invertible,
  zero training error) and eq. 15 (beta = pinv(H) T) against numpy's pinv;
  the ridge solution against an augmented least-squares problem;
- to_spec / predict_from_spec (a second implementation) against predict to 1e-10;
- the estimator contract: NotFittedError, seeded reproducibility, InputError
  on wrong widths, auto size == the fixed size it chose.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.kinematics import fk_point, fk_tool
from runtime.robot import load_robot
from runtime.transforms import rotvec_from_matrix
from trainer.compensation import hybrid_compensate
from trainer.elm import ELMResidual, one_shot_correction, predict_from_spec
from trainer.residual import NotFittedError
from trainer.simulator import SimConfig, SimulatedRobot

D = np.deg2rad
# the test region (a large cell of the KR300 workspace), deg
REGION = D([[-60, 60], [-110, -40], [30, 130], [-90, 90], [20, 110], [-90, 90]])


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


@pytest.fixture(scope="module")
def paper_case(kr300):
    """1000 measured training points and 200 held-out targets, nominal-model residuals."""
    sim = SimulatedRobot(kr300, SimConfig(robot_seed=0))
    rng = np.random.default_rng(11)
    q = sim.sample_joints(1000, rng=rng, region=REGION)
    y = sim.measure(q, "point", rng=rng).p - fk_point(kr300, q)  # measured (noisy) - nominal
    q_t = sim.sample_joints(200, rng=rng, region=REGION)
    return sim, q, y, q_t


def _smooth_data(n, dof=6, seed=0, k=3):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, (n, dof))
    A = 0.4 * rng.normal(size=(dof, k))
    y = 1e-3 * np.sin(q @ A) + 1e-4 * np.cos(q[:, :1] * 2.0)
    return q, y


# -- the paper's result ----------------------------------------------------------------


@pytest.mark.parametrize("activation", ["sigmoid", "rbf"])
def test_reduces_true_error_by_80_percent(kr300, paper_case, activation):
    sim, q, y, q_t = paper_case
    est = ELMResidual(activation=activation, random_state=0).fit(q, y)
    p_des = fk_point(kr300, q_t)
    e_before = np.linalg.norm(sim.true_point(q_t) - p_des, axis=1)

    one = one_shot_correction(kr300, q_t, est)
    assert one.converged.all()
    e_one = np.linalg.norm(sim.true_point(one.q_cmd) - p_des, axis=1)

    # iterative: position rows only (the compensation's default) and the full 6-D pose
    its = [hybrid_compensate(kr300, q_t, target_model=kr300, residual=est.predict, n_iter=4,
                             position_only=po) for po in (True, False)]
    red_one = 1.0 - e_one.mean() / e_before.mean()
    msg = (f"{activation}: h={est.n_hidden_}, TRUE mean error {1e3 * e_before.mean():.3f} mm -> "
           f"one-shot {1e3 * e_one.mean():.3f} mm ({100 * red_one:.1f} %)")
    assert e_before.mean() > 1e-3  # the nominal model is millimetres off: the test is not trivial
    assert red_one >= 0.80
    for po, it in zip((True, False), its):
        e_it = np.linalg.norm(sim.true_point(it.q_cmd) - p_des, axis=1)
        red_it = 1.0 - e_it.mean() / e_before.mean()
        msg += f", iterative{' position-only' if po else ' 6-D'} {1e3 * e_it.mean():.3f} mm ({100 * red_it:.1f} %)"
        assert red_it >= 0.80
    print(msg + f"; max {1e3 * e_before.max():.3f} -> {1e3 * e_one.max():.3f} mm (one-shot)")
    # the orientation is untouched by a position-only residual (full-pose IK / compensation keep it)
    R_des = fk_tool(kr300, q_t)[:, :3, :3]
    for q_cmd in (one.q_cmd, its[1].q_cmd):
        R_cmd = fk_tool(kr300, q_cmd)[:, :3, :3]
        assert np.linalg.norm(rotvec_from_matrix(R_cmd @ np.swapaxes(R_des, 1, 2)), axis=1).max() < 1e-6


def test_one_shot_is_the_papers_correction(kr300, paper_case):
    """p' = p - e(q) (eqs. 16-18), and the nominal IK lands on p' exactly; the hybrid model then
    misses by e(q') - e(q), which the iterative compensation removes."""
    sim, q, y, q_t = paper_case
    est = ELMResidual(n_hidden=200, random_state=3).fit(q, y)
    q_t = q_t[:50]
    for position_only in (False, True):
        r = one_shot_correction(kr300, q_t, est, position_only=position_only)
        assert r.converged.all()
        np.testing.assert_allclose(r.e, est.predict(q_t), atol=0)
        np.testing.assert_allclose(r.p_target, fk_point(kr300, q_t) - est.predict(q_t), atol=1e-15)
        np.testing.assert_allclose(fk_point(kr300, r.q_cmd), r.p_target, atol=1e-8)
        miss = fk_point(kr300, r.q_cmd) + est.predict(r.q_cmd) - r.p_des
        np.testing.assert_allclose(miss, est.predict(r.q_cmd) - est.predict(q_t), atol=1e-8)
    it = hybrid_compensate(kr300, q_t, target_model=kr300, residual=est.predict, n_iter=4, position_only=False)
    assert it.pos_err_m.max() < 1e-7 and it.rot_err_rad.max() < 1e-7


def test_one_shot_exact_for_a_constant_offset(kr300):
    """A robot whose error is a constant offset: p - e is reached exactly (e(q') = e(q))."""
    off = np.array([1.5e-3, -0.7e-3, 2.0e-3])
    rng = np.random.default_rng(5)
    sim = SimulatedRobot(kr300, SimConfig.ideal())
    q_t = sim.sample_joints(20, rng=rng, region=REGION)

    def residual(c):
        return np.tile(off, (c.shape[0], 1))

    r = one_shot_correction(kr300, q_t, residual)
    reached = fk_point(kr300, r.q_cmd) + off
    np.testing.assert_allclose(reached, fk_point(kr300, q_t), atol=1e-8)


def test_one_shot_rejects_a_bad_residual(kr300):
    q = np.zeros((2, 6)) + D([0, -90, 90, 0, 45, 0])
    with pytest.raises(InputError, match="residual returned shape"):
        one_shot_correction(kr300, q, lambda c: np.zeros((c.shape[0], 2)))
    with pytest.raises(InputError):
        one_shot_correction(kr300, np.zeros((2, 5)), lambda c: np.zeros((c.shape[0], 3)))


# -- the paper's equations ---------------------------------------------------------------


@pytest.mark.parametrize("activation", ["sigmoid", "rbf"])
def test_theorem_1_interpolates_with_n_nodes(activation):
    """h = N random nodes: H is invertible and the training error is zero (paper, Theorem 1)."""
    q, y = _smooth_data(40, seed=1)
    est = ELMResidual(n_hidden=40, activation=activation, alpha=0.0, random_state=2).fit(q, y)
    assert np.abs(est.predict(q) - y).max() < 1e-6 * np.abs(y).max()


@pytest.mark.parametrize("activation", ["sigmoid", "rbf"])
def test_output_weights_are_the_regularised_pseudo_inverse(activation):
    q, y = _smooth_data(120, seed=4)
    for alpha in (0.0, 1e-3):
        est = ELMResidual(n_hidden=60, activation=activation, alpha=alpha, random_state=1).fit(q, y)
        s = est.to_spec()
        xs = (q - s["x_offset"]) / s["x_scale"]
        ys = (y - s["y_offset"]) / s["y_scale"]
        if activation == "sigmoid":
            H = 1.0 / (1.0 + np.exp(-(xs @ s["W"] + s["b"])))
        else:
            H = np.exp(-s["gamma"] * ((xs[:, None] - s["centers"][None]) ** 2).sum(-1))
        if alpha == 0.0:
            ref = np.linalg.pinv(H) @ ys  # eq. 15
        else:  # ridge = least squares on [H; sqrt(alpha n) I] beta = [Y; 0]
            A = np.vstack([H, np.sqrt(alpha * q.shape[0]) * np.eye(H.shape[1])])
            ref = np.linalg.lstsq(A, np.vstack([ys, np.zeros((H.shape[1], ys.shape[1]))]), rcond=None)[0]
        np.testing.assert_allclose(H @ s["beta"], H @ ref, atol=1e-9)


def test_more_regularisation_shrinks_the_weights():
    q, y = _smooth_data(200, seed=6)
    norms = [np.linalg.norm(ELMResidual(n_hidden=100, alpha=a).fit(q, y).beta_) for a in (1e-8, 1e-4, 1e-1)]
    assert norms[0] > norms[1] > norms[2]


# -- hidden size by validation ---------------------------------------------------------------


def test_auto_size_is_the_validated_one():
    q, y = _smooth_data(400, seed=7)
    rng = np.random.default_rng(0)
    y = y + rng.normal(0, 2e-5, y.shape)
    est = ELMResidual(hidden_grid=(5, 20, 80, 160), random_state=4).fit(q, y)
    assert set(est.validation_) == {5, 20, 80, 160}
    best = min(est.validation_, key=est.validation_.get)
    assert est.n_hidden_ == best
    assert est.validation_[5] > est.validation_[best]  # too few nodes underfit
    fixed = ELMResidual(n_hidden=best, random_state=4).fit(q, y)  # the same nodes: the first h of one draw
    q2, _ = _smooth_data(30, seed=8)
    np.testing.assert_allclose(est.predict(q2), fixed.predict(q2), rtol=0, atol=1e-12)


def test_auto_grid_is_capped_by_the_data():
    q, y = _smooth_data(50, seed=9)
    est = ELMResidual(hidden_grid=(10, 20, 1000)).fit(q, y)
    assert max(est.validation_) <= 40  # 40 fitting rows after the 20 % hold-out


# -- spec and second implementation -------------------------------------------------------------


@pytest.mark.parametrize("activation", ["sigmoid", "rbf"])
def test_predict_from_spec_matches_predict(activation):
    q, y = _smooth_data(300, seed=10)
    est = ELMResidual(n_hidden=150, activation=activation, weight_scale=3.0, random_state=5).fit(q, y)
    spec = est.to_spec()
    keys = {"kind", "x_offset", "x_scale", "activation", "beta", "y_offset", "y_scale"}
    keys |= {"W", "b"} if activation == "sigmoid" else {"centers", "gamma"}
    assert set(spec) == keys and spec["kind"] == "elm" and spec["activation"] == activation
    for k, v in spec.items():
        if isinstance(v, np.ndarray):
            assert v.dtype == np.float64
    h, dof = 150, 6
    if activation == "sigmoid":
        assert spec["W"].shape == (dof, h) and spec["b"].shape == (h,)
    else:
        assert spec["centers"].shape == (h, dof) and spec["gamma"].shape == (h,)
    assert spec["beta"].shape == (h, 3)
    rng = np.random.default_rng(1)
    q_new = rng.uniform(-6.0, 6.0, (500, dof))  # well outside the training range too (saturation)
    np.testing.assert_allclose(predict_from_spec(spec, q_new), est.predict(q_new), rtol=0, atol=1e-10)
    again = ELMResidual.from_spec(spec)
    np.testing.assert_allclose(again.predict(q_new), est.predict(q_new), rtol=0, atol=1e-15)
    assert again.n_inputs == 6 and again.n_outputs == 3


def test_spec_is_validated():
    q, y = _smooth_data(60, seed=2)
    spec = ELMResidual(n_hidden=10).fit(q, y).to_spec()
    bad = dict(spec, W=spec["W"][:, :5])
    with pytest.raises(InputError, match="'W'"):
        predict_from_spec(bad, q)
    with pytest.raises(InputError, match="not an ELM spec"):
        predict_from_spec(dict(spec, kind="gpr"), q)
    with pytest.raises(InputError, match="columns"):
        predict_from_spec(spec, q[:, :5])


# -- the estimator contract --------------------------------------------------------------------------


def test_fit_predict_round_trip_and_shapes():
    q, y = _smooth_data(300, seed=12)
    est = ELMResidual(n_hidden=200, random_state=0)
    assert est.fit(q, y) is est
    p = est.predict(q)
    assert p.shape == (300, 3) and p.dtype == np.float64
    assert np.sqrt(np.mean((p - y) ** 2)) < 0.05 * np.sqrt(np.mean(y**2))
    assert est.predict(q[0]).shape == (1, 3)  # one configuration
    assert est.n_inputs == 6 and est.n_outputs == 3
    q7, y7 = _smooth_data(200, dof=7, seed=13, k=6)  # 7 joints, 6 outputs
    est7 = ELMResidual(n_hidden=50).fit(q7, y7)
    assert est7.predict(q7).shape == (200, 6)


def test_not_fitted():
    est = ELMResidual()
    with pytest.raises(NotFittedError):
        est.predict(np.zeros((1, 6)))
    with pytest.raises(NotFittedError):
        est.to_spec()
    assert isinstance(NotFittedError("x"), InputError)


@pytest.mark.parametrize("activation", ["sigmoid", "rbf"])
def test_seeded_reproducibility(activation):
    q, y = _smooth_data(200, seed=14)
    a = ELMResidual(activation=activation, random_state=7).fit(q, y).predict(q)
    b = ELMResidual(activation=activation, random_state=7).fit(q, y).predict(q)
    c = ELMResidual(activation=activation, random_state=8).fit(q, y).predict(q)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-9


def test_wrong_input_width_and_bad_values():
    q, y = _smooth_data(100, seed=15)
    est = ELMResidual(n_hidden=20).fit(q, y)
    with pytest.raises(InputError, match="expected 6 columns"):
        est.predict(np.zeros((3, 5)))
    with pytest.raises(InputError, match="not finite"):
        est.predict(np.full((2, 6), np.nan))
    with pytest.raises(InputError):
        ELMResidual().fit(q, y[:50])
    with pytest.raises(InputError):
        ELMResidual().fit(q, np.zeros((100, 2)))
    for bad in (dict(activation="tanh"), dict(n_hidden=0), dict(n_hidden="many"), dict(alpha=-1.0),
                dict(validation_fraction=1.0), dict(hidden_grid=()), dict(random_state=-1)):
        with pytest.raises(InputError):
            ELMResidual(**bad).fit(q, y)
