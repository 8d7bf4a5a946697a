"""GPR residual model (trainer/gpr.py): held to the paper's kernel formula (eq. 9,
via scipy's Bessel function), to a second implementation (predict_from_spec),
to known functions and known noise, and to the estimator contract."""

import math

import numpy as np
import pytest
from scipy.special import gamma, kv

from runtime.errors import InputError
from trainer.gpr import GPRResidual, matern15, predict_from_spec
from trainer.residual import NotFittedError

SPEC_KEYS = {"kind", "x_offset", "x_scale", "length_scale", "signal_var", "X", "alpha", "K_inv", "y_offset", "y_scale"}


def smooth_residual(q):
    """A smooth, position-like residual of 6 joints [m] (~0.1 mm), independent of q6."""
    return 1e-4 * np.stack(
        [np.sin(2 * q[:, 0]) + 0.5 * np.cos(2 * q[:, 1]), np.cos(1.5 * (q[:, 1] + q[:, 2])),
         np.sin(2 * q[:, 3]) - np.sin(2 * q[:, 4])],
        axis=1,
    )


def data(n, seed, noise_m=0.0, k=3):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, (n, 6))
    y = smooth_residual(q)
    if k == 6:
        y = np.concatenate([y, 0.5 * y[:, ::-1]], axis=1)  # "rad" columns, same magnitude
    return q, y + rng.normal(0.0, noise_m, y.shape) if noise_m else y


def matern_eq9(r, rho, nu):
    """The paper's eq. (9), the general Matérn covariance with the Bessel function K_nu."""
    r = np.asarray(r, dtype=float)
    s = math.sqrt(2 * nu) * r / rho
    out = np.ones_like(s)
    nz = s > 0
    out[nz] = 2 ** (1 - nu) / gamma(nu) * s[nz] ** nu * kv(nu, s[nz])
    return out


def test_matern15_is_the_papers_eq9_at_nu_1_5():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 6)), rng.normal(size=(5, 6))
    ls = np.array([0.5, 1.0, 2.0, 0.7, 1.3, 3.0])
    K = matern15(a, b, ls, 2.5)
    r = np.linalg.norm((a[:, None, :] - b[None, :, :]) / ls, axis=2)
    np.testing.assert_allclose(K, 2.5 * matern_eq9(r, 1.0, 1.5), rtol=1e-12, atol=1e-14)
    # and at r = 0 it is the signal variance
    np.testing.assert_allclose(np.diag(matern15(a, a, ls, 2.5)), 2.5, rtol=1e-12)


def test_fit_predict_round_trip_learns_a_known_function():
    q, y = data(100, seed=1)
    gpr = GPRResidual(random_state=0, n_restarts_optimizer=0).fit(q, y)
    assert gpr.n_inputs == 6 and gpr.n_outputs == 3
    # at the training points: the targets (noise-free data, the noise level fitted small)
    np.testing.assert_allclose(gpr.predict(q), y, atol=1e-8)
    # held out, inside the sampled box: the function to < 25 % rms of its spread (5 active joints, 100 points)
    qt = 0.9 * data(300, seed=2)[0]
    yt = smooth_residual(qt)
    rel = np.sqrt(np.mean((gpr.predict(qt) - yt) ** 2)) / np.sqrt(np.mean((yt - yt.mean(axis=0)) ** 2))
    assert rel < 0.25, rel
    # and far better than the training mean alone
    assert rel < 0.2 * np.sqrt(np.mean((y.mean(axis=0) - yt) ** 2)) / np.sqrt(np.mean((yt - yt.mean(axis=0)) ** 2))


def test_predict_from_spec_matches_predict_to_1e_10():
    for k in (3, 6):
        q, y = data(40, seed=3, noise_m=2e-6, k=k)
        gpr = GPRResidual(random_state=0).fit(q, y)
        qt = np.random.default_rng(4).uniform(-1.5, 1.5, (500, 6))
        qt = np.vstack([qt, q[:5]])  # also at training points, where sigma is smallest
        m1, s1 = gpr.predict(qt, return_std=True)
        m2, s2 = predict_from_spec(gpr.to_spec(), qt, return_std=True)
        assert m1.shape == (505, k) and s1.shape == (505, 1) and s2.shape == (505, 1)
        np.testing.assert_allclose(m2, m1, rtol=0, atol=1e-10)
        np.testing.assert_allclose(s2, s1, rtol=0, atol=1e-10)
        np.testing.assert_allclose(predict_from_spec(gpr.to_spec(), qt), m1, rtol=0, atol=1e-10)


def test_spec_has_exactly_the_interface_keys_and_shapes():
    q, y = data(30, seed=5, k=6)
    spec = GPRResidual(random_state=0).fit(q, y).to_spec()
    assert set(spec) == SPEC_KEYS
    assert spec["kind"] == "gpr"
    assert spec["X"].shape == (30, 6) and spec["alpha"].shape == (30, 6) and spec["K_inv"].shape == (30, 30)
    for key in ("x_offset", "x_scale", "length_scale"):
        assert spec[key].shape == (6,) and spec[key].dtype == np.float64
    assert spec["y_offset"].shape == (6,) and spec["y_scale"].shape == (6,)
    assert isinstance(spec["signal_var"], float)
    # X is the scaled training input, alpha solves K alpha = y_s
    np.testing.assert_allclose(spec["X"], (q - spec["x_offset"]) / spec["x_scale"], rtol=1e-12)
    y_s = (y - spec["y_offset"]) / spec["y_scale"]
    np.testing.assert_allclose(spec["K_inv"] @ y_s, spec["alpha"], rtol=1e-6, atol=1e-8)


def test_sigma_is_the_latent_position_std():
    q, y = data(25, seed=6, noise_m=5e-6, k=6)
    gpr = GPRResidual(random_state=0).fit(q, y)
    far = np.full((1, 6), 50.0)  # far from every training point: the prior
    _, s_far = gpr.predict(far, return_std=True)
    expect = math.sqrt(gpr.signal_var_ * np.sum(gpr.y_scale_[:3] ** 2))
    np.testing.assert_allclose(s_far[0, 0], expect, rtol=1e-9)
    # scikit-learn's own std (standardised outputs) includes the white noise; without it,
    # scaled per output, the norm of the three position stds is sigma
    qt = np.random.default_rng(7).uniform(-1, 1, (50, 6))
    _, std_s = gpr.gp_.predict((qt - gpr.x_offset_) / gpr.x_scale_, return_std=True)
    std_s = std_s.reshape(50, -1)[:, :1]
    latent = (std_s**2 - gpr.noise_var_) * gpr.y_scale_[:3] ** 2
    _, sigma = gpr.predict(qt, return_std=True)
    np.testing.assert_allclose(sigma[:, 0], np.sqrt(np.sum(latent, axis=1)), rtol=1e-8)
    # sigma shrinks where the data are
    _, s_train = gpr.predict(q, return_std=True)
    assert s_train.max() < 0.5 * sigma.mean()


def test_noise_level_is_fitted_adaptively():
    # a smooth function of two joints with two known noise levels: the fitted white noise follows
    rng = np.random.default_rng(8)
    q = rng.uniform(-1.0, 1.0, (150, 2))
    f = 1e-4 * np.stack([np.sin(2 * q[:, 0]) * np.cos(q[:, 1]), np.cos(2 * q[:, 1]), q[:, 0] * q[:, 1]], axis=1)
    for noise in (2e-6, 1e-5):
        y = f + rng.normal(0.0, noise, f.shape)
        gpr = GPRResidual(random_state=0, n_restarts_optimizer=0).fit(q, y)
        fitted = math.sqrt(gpr.noise_var_ * np.mean(gpr.y_scale_**2))
        assert 0.7 * noise < fitted < 1.4 * noise, (noise, fitted)


def test_ard_finds_the_joint_the_residual_ignores():
    q, y = data(120, seed=9)
    gpr = GPRResidual(random_state=0).fit(q, y)
    ls = gpr.length_scale_
    assert ls[5] > 5 * ls[:5].max(), ls  # q6 does not enter smooth_residual
    iso = GPRResidual(ard=False, random_state=0).fit(q, y)
    assert np.ptp(iso.length_scale_) == 0


def test_not_fitted_raises():
    gpr = GPRResidual()
    for call in (lambda: gpr.predict(np.zeros((1, 6))), lambda: gpr.predict(np.zeros((1, 6)), return_std=True),
                 gpr.to_spec, gpr.describe):
        with pytest.raises(NotFittedError):
            call()
    assert isinstance(NotFittedError("x"), InputError)


def test_seeded_reproducibility():
    q, y = data(30, seed=10, noise_m=3e-6)
    qt = np.random.default_rng(11).uniform(-1, 1, (20, 6))
    a = GPRResidual(random_state=3).fit(q, y)
    b = GPRResidual(random_state=3).fit(q, y)
    ma, sa = a.predict(qt, return_std=True)
    mb, sb = b.predict(qt, return_std=True)
    assert np.array_equal(ma, mb) and np.array_equal(sa, sb)
    assert np.array_equal(a.length_scale_, b.length_scale_)


def test_wrong_inputs_raise_input_error():
    q, y = data(20, seed=12)
    gpr = GPRResidual(random_state=0).fit(q, y)
    with pytest.raises(InputError, match="expected 6 columns"):
        gpr.predict(np.zeros((3, 7)))
    with pytest.raises(InputError, match="expected 6 columns"):
        gpr.predict(np.zeros((3, 5)), return_std=True)
    with pytest.raises(InputError, match="not finite"):
        gpr.predict(np.array([[0, 0, 0, 0, 0, np.nan]]))
    with pytest.raises(InputError, match="rows"):
        GPRResidual().fit(q, y[:-1])
    with pytest.raises(InputError, match="x_scaling"):
        GPRResidual(x_scaling=(np.zeros(5), np.ones(5))).fit(q, y)
    with pytest.raises(InputError, match="length_scale_bounds"):
        GPRResidual(length_scale_bounds=(1.0, 0.1)).fit(q, y)
    with pytest.raises(InputError, match="expected 6 columns"):
        predict_from_spec(gpr.to_spec(), np.zeros((2, 3)))


def test_bad_spec_raises_input_error():
    q, y = data(20, seed=13)
    spec = GPRResidual(random_state=0).fit(q, y).to_spec()
    with pytest.raises(InputError, match="not a GPR spec"):
        predict_from_spec({**spec, "kind": "elm"}, q)
    bad = dict(spec)
    del bad["K_inv"]
    with pytest.raises(InputError, match="K_inv"):
        predict_from_spec(bad, q)
    with pytest.raises(InputError, match="alpha"):
        predict_from_spec({**spec, "alpha": spec["alpha"][:-1]}, q)
    # a scalar length scale broadcasts (an isotropic spec)
    iso = {**spec, "length_scale": float(spec["length_scale"][0])}
    ref = {**spec, "length_scale": np.full(6, float(spec["length_scale"][0]))}
    np.testing.assert_array_equal(predict_from_spec(iso, q[:3]), predict_from_spec(ref, q[:3]))


def test_fixed_x_scaling_is_used():
    q, y = data(20, seed=14)
    off, sc = np.full(6, 0.1), np.full(6, 2.0)
    gpr = GPRResidual(x_scaling=(off, sc), random_state=0).fit(q, y)
    spec = gpr.to_spec()
    np.testing.assert_array_equal(spec["x_offset"], off)
    np.testing.assert_array_equal(spec["x_scale"], sc)
    np.testing.assert_allclose(predict_from_spec(spec, q), gpr.predict(q), atol=1e-10)
