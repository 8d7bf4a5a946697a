"""trainer.imu against things outside itself.

* Held-out (later in time) TCP error on simulated trajectories with the
  default (calibrated BNO055) sensor errors, a fast version of
  ``bench/imu.py``: 10 min of motion, a 64-64 tanh network, 20 epochs. The
  bound is loose (RMSE < 15 mm, max < 80 mm; the paper: 0.82 mm RMSE,
  0.9 mm max with 6.2 M samples; bench/imu-results.md has the full runs)
  and still 20 times better than knowing only the mean position.
* Feature scaling: the training frames map onto [-1, 1] exactly.
* Two implementations of the network agree: torch (float32) against the
  numpy forward pass of the ``mlp`` spec (float64), the streaming
  ``ImuEstimator`` against the batch pass, ONNX against numpy.
* Time-series splits never validate on the past.
* ``train_imu`` from a CSV to an estimator JSON and an ONNX file that the
  runtime loads (self-test included).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.errors import InputError, ModelError
from runtime.imu import FEATURE_NAMES, ImuEstimator, load_estimator, predict_mlp_spec, window_matrix
from runtime.robot import load_robot
from trainer.imu import (
    ImuMLP,
    error_stats_mm,
    grid_search,
    holdout_split,
    predict_from_spec,
    time_series_splits,
    train_imu,
)
from trainer.imu_sim import simulate_imu, write_imu_csv
from trainer.residual import NotFittedError
from trainer.simulator import SimConfig, SimulatedRobot


@pytest.fixture(scope="module")
def sim():
    return SimulatedRobot(load_robot("kuka-kr300-r2500"), SimConfig())


@pytest.fixture(scope="module")
def small(sim):
    return simulate_imu(sim, 4000, rng=np.random.default_rng(21))


@pytest.fixture(scope="module")
def small_model(small):
    return ImuMLP(hidden=(16, 16), epochs=2, window=3, stride=2, random_state=1).fit(small.features, small.p_true)


def test_held_out_error_on_later_trajectories(sim):
    data = simulate_imu(sim, 60_000, rng=np.random.default_rng(11))  # default noise: a calibrated BNO055
    m = ImuMLP(hidden=(64, 64), epochs=20, batch_size=1024, lr=5e-3, window=4, stride=5, random_state=0)
    train, test = holdout_split(len(data), m.span, 0.15)
    assert test.min() > train.max() + m.span - 1  # later in time, no shared frame
    m.fit(data.features, data.p_true, index=train)
    hold = error_stats_mm(m.predict_windows(data.features, test), data.p_true[test])
    const = error_stats_mm(np.tile(data.p_true[train].mean(axis=0), (test.size, 1)), data.p_true[test])
    print(f"held-out: RMSE {hold['rms_mm']:.2f} mm, max {hold['max_mm']:.2f} mm "
          f"(constant: {const['rms_mm']:.1f} mm; paper 0.82 / 0.9 mm)")
    assert hold["rms_mm"] < 15.0 and hold["max_mm"] < 80.0
    assert hold["rms_mm"] < const["rms_mm"] / 20


def test_scaling_maps_the_training_frames_to_unit_range(small, small_model):
    spec = small_model.to_spec()
    assert set(spec) == {"kind", "x_offset", "x_scale", "layers", "y_offset", "y_scale"}
    assert spec["kind"] == "mlp" and spec["layers"][-1]["activation"] == "linear"
    X = window_matrix(small.features, window=3, stride=2)
    Xs = (X - spec["x_offset"]) / spec["x_scale"]
    assert Xs.min() >= -1.0 - 1e-12 and Xs.max() <= 1.0 + 1e-12
    varying = np.ptp(small.features, axis=0) > 0
    np.testing.assert_allclose(Xs.min(axis=0)[: 19][varying], -1.0, atol=1e-12)
    np.testing.assert_allclose(Xs.max(axis=0)[-19:][varying], 1.0, atol=1e-12)
    for L in spec["layers"]:
        assert L["W"].dtype == np.float64


def test_torch_numpy_and_streaming_agree(small, small_model):
    F = small.features
    p_torch = small_model.predict(F)
    span = small_model.span
    assert np.isnan(p_torch[: span - 1]).all() and np.isfinite(p_torch[span - 1 :]).all()
    p_np = predict_from_spec(small_model.to_spec(), window_matrix(F, window=3, stride=2))
    np.testing.assert_allclose(p_np, p_torch[span - 1 :], atol=2e-6)  # float32 vs float64
    est = ImuEstimator(small_model.to_spec(), window=3, stride=2)
    out = np.empty(3)
    for k in range(300):
        est.push(F[k], float(k))
        r = est.estimate(out)
        if k < span - 1:
            assert r is None and not est.ready
        else:
            np.testing.assert_allclose(r, p_np[k - span + 1], atol=1e-12)
    est.reset()
    assert not est.ready and est.estimate() is None


def test_time_series_splits_never_look_back():
    idx = np.arange(20, 10_000)
    splits = time_series_splits(idx, n_splits=4, gap=16)
    assert len(splits) == 4
    last_val = -1
    for tr, va in splits:
        assert tr.min() == 20 and np.all(np.diff(tr) == 1) and np.all(np.diff(va) == 1)
        assert va.min() > tr.max() + 16  # gap of one window span
        assert va.min() > last_val  # folds move forward in time
        last_val = va.min()
    train, test = holdout_split(10_000, 16, 0.15)
    assert test.size == round(0.15 * (10_000 - 15)) and test.max() == 9_999 and test.min() > train.max() + 15
    with pytest.raises(InputError):
        holdout_split(10, 16, 0.15)


def test_grid_search_takes_the_lowest_validation_error(small):
    grid = {"hidden_layers": (1,), "width": (8, 24), "lr": (1e-3,), "activation": ("tanh", "relu")}
    best, results = grid_search(small.features, small.p_true, np.arange(20, 4000), grid=grid, n_splits=2,
                                window=2, stride=3, epochs=1, max_train=2000)
    assert len(results) == 4 and all(len(r["val_rms_mm"]) == 2 for r in results)
    low = min(results, key=lambda r: r["mean_val_rms_mm"])
    assert best == {k: low[k] for k in ("hidden_layers", "width", "lr", "activation")}
    with pytest.raises(InputError, match="unknown key"):
        grid_search(small.features, small.p_true, np.arange(20, 4000), grid={"depth": (1,)})


def test_dropped_features_have_no_influence(small):
    m = ImuMLP(hidden=(8,), epochs=1, window=2, stride=1, drop_features=("temp", "mag_x")).fit(small.features,
                                                                                            small.p_true)
    F = small.features.copy()
    F[:, FEATURE_NAMES.index("temp")] += 5.0
    F[:, FEATURE_NAMES.index("mag_x")] *= 3.0
    np.testing.assert_allclose(m.predict(F), m.predict(small.features), atol=1e-12)
    spec = m.to_spec()
    np.testing.assert_allclose(predict_mlp_spec(spec, window_matrix(F, window=2, stride=1)),
                               m.predict(small.features)[1:], atol=2e-6)
    with pytest.raises(InputError, match="drop_features"):
        ImuMLP(drop_features=("speed",))


def test_bad_input_is_an_input_error(small):
    with pytest.raises(NotFittedError):
        ImuMLP().predict(small.features)
    with pytest.raises(InputError, match="features"):
        ImuMLP(epochs=1).fit(small.features[:, :18], small.p_true)
    F = small.features.copy()
    F[7, 3] = np.nan
    with pytest.raises(InputError, match="row 7"):
        ImuMLP(epochs=1).fit(F, small.p_true)
    with pytest.raises(InputError, match="p"):
        ImuMLP(epochs=1).fit(small.features, small.p_true[:10])
    with pytest.raises(InputError, match="activation"):
        ImuMLP(activation="gelu")


def test_train_imu_writes_an_estimator_the_runtime_loads(sim, tmp_path):
    data = simulate_imu(sim, 6000, rng=np.random.default_rng(22))
    csv = write_imu_csv(tmp_path / "imu.csv", data)
    grid = {"hidden_layers": (1,), "width": (12, 16), "lr": (3e-3,), "activation": ("tanh",)}
    out = tmp_path / "imu.onnx"
    summary = train_imu(csv, out, grid=grid, n_splits=2, cv_epochs=1, epochs=2, window=3, stride=2,
                        robot="kuka-kr300-r2500")
    assert summary["n"] == 6000 and len(summary["grid"]) == 2 and summary["best"]["width"] in (12, 16)
    assert summary["holdout"]["n"] == round(0.15 * (6000 - 4))
    doc = json.loads((tmp_path / "imu.json").read_text())
    assert doc["imu"]["window"] == 3 and doc["imu"]["features"] == list(FEATURE_NAMES)
    assert doc["imu"]["metrics"]["holdout"]["rms_mm"] == pytest.approx(summary["holdout"]["rms_mm"])
    est_json = load_estimator(tmp_path / "imu.json")
    est_onnx = load_estimator(out)
    F = data.features[-200:]
    a, b = est_json.estimate_batch(F), est_onnx.estimate_batch(F)
    np.testing.assert_allclose(b[4:], a[4:], atol=1e-9)
    for k in range(10):  # the single-frame hot path of the ONNX estimator
        est_onnx.push(F[k], 0.0)
    np.testing.assert_allclose(est_onnx.estimate(), a[9], atol=1e-9)
    # never overwrite without force; bad names
    with pytest.raises(FileExistsError):
        train_imu(csv, out, grid={}, epochs=1, window=3, stride=2)
    with pytest.raises(InputError, match=".json"):
        train_imu(csv, tmp_path / "imu.bin", grid={}, epochs=1)
    # a corrupted self-test is refused at load
    import onnx

    m = onnx.load(str(out))
    for prop in m.metadata_props:
        if prop.key == "edgecomp.selftest":
            st = json.loads(prop.value)
            st["outputs"]["p"][0][0] += 1e-3
            prop.value = json.dumps(st)
    bad = tmp_path / "bad.onnx"
    onnx.save(m, str(bad))
    with pytest.raises(ModelError, match="self-test"):
        load_estimator(bad)
    (tmp_path / "junk.json").write_text('{"format": "other"}')
    with pytest.raises(ModelError, match="not an edgecomp IMU estimator"):
        load_estimator(tmp_path / "junk.json")
