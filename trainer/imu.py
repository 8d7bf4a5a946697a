"""TCP position from IMU feature windows: an MLP trained with torch (imu paper, II-C..II-F).

- **Input**: a window of ``window`` IMU frames ``stride`` frames apart, the
  newest last (default 4 frames, 5 apart: 150 ms of history at 100 Hz;
  a few samples, enough to average the sensor noise and see the motion
  without a recurrent network). 19 features each (``runtime.imu``).
- **Output**: the TCP position at the newest frame [m], robot base frame.
- **Feature scaling** to [-1, 1] (paper II-C): ``x_s = (x - x_offset) /
  x_scale`` with the min/max of the training frames, per feature (tiled
  over the window). Targets are standardised (``y = y_s * y_scale +
  y_offset``).
- **Time-series cross-validation** (paper II-D): the data are never
  shuffled across time. The last ``holdout_fraction`` (15 %) of the windows
  are the test set; the first 85 % are split by
  ``sklearn.model_selection.TimeSeriesSplit`` (train on the first k folds,
  validate on fold k+1, a gap of one window span between them so no frame
  is in both).
- **Grid search** (paper II-F) over hidden layers, width, learning rate
  and activation (:data:`DEFAULT_GRID`, smaller than the paper's 5 x 5 x 4
  x 3); the configuration with the lowest mean validation RMSE is refit on
  the whole 85 %.
- **Streaming**: features are kept once, as float32 ``(n, 19)`` (76 MB per
  million samples), scaled in place; minibatches of windows are gathered
  from it by index, never materialised. Training in torch float32, Adam,
  minibatches, cosine learning-rate decay, ``torch.set_num_threads`` 1 (or 2).
- :meth:`ImuMLP.to_spec` gives the ``"mlp"`` spec of the interfaces note,
  which ``runtime.imu`` evaluates in numpy (:func:`predict_from_spec`).
"""

from __future__ import annotations

import itertools
import json
import math
import time
from pathlib import Path

import numpy as np

from runtime.errors import InputError
from runtime.fileio import atomic_write_text, check_output
from runtime.imu import ESTIMATOR_FORMAT, FEATURE_NAMES, N_FEATURES, predict_mlp_spec, spec_to_json, window_matrix

from .residual import NotFittedError

__all__ = [
    "ImuMLP",
    "DEFAULT_GRID",
    "time_series_splits",
    "grid_search",
    "holdout_split",
    "train_imu",
    "predict_from_spec",
    "error_stats_mm",
    "estimator_document",
    "export_imu",
    "build_imu_onnx",
]

DEFAULT_GRID = {
    "hidden_layers": (2, 3),
    "width": (64, 128),
    "lr": (1e-3, 3e-3),
    "activation": ("tanh", "relu"),
}
"""The default search: 16 configurations (paper: layers 1-5, width 50-400, lr 1e-1..1e-4, 3 activations)."""

_ACT = ("tanh", "relu", "sigmoid")


def predict_from_spec(spec: dict, x) -> np.ndarray:
    """Pure-numpy forward pass of an ``"mlp"`` spec (``runtime.imu.predict_mlp_spec``)."""
    return predict_mlp_spec(spec, x)


def error_stats_mm(p_est, p_true) -> dict:
    """3D position error statistics in mm: ``n, mean_mm, rms_mm, max_mm`` and per-axis ``rms_xyz_mm``."""
    e = np.asarray(p_est, dtype=np.float64) - np.asarray(p_true, dtype=np.float64)
    d = np.linalg.norm(e, axis=1) * 1e3
    return {
        "n": int(d.shape[0]),
        "mean_mm": float(d.mean()),
        "rms_mm": float(np.sqrt(np.mean(d**2))),
        "max_mm": float(d.max()),
        "p95_mm": float(np.percentile(d, 95)),
        "rms_xyz_mm": (np.sqrt(np.mean(e**2, axis=0)) * 1e3).tolist(),
    }


def _lags(window: int, stride: int) -> np.ndarray:
    return (window - 1 - np.arange(window)) * stride  # oldest first


def _check_data(features, p):
    F = np.asarray(features)
    if F.ndim != 2 or F.shape[1] != N_FEATURES:
        raise InputError(f"features: expected shape (n, {N_FEATURES}), got {F.shape}")
    if not np.issubdtype(F.dtype, np.floating):
        F = F.astype(np.float64)
    if p is not None:
        P = np.asarray(p, dtype=np.float64)
        if P.shape != (F.shape[0], 3):
            raise InputError(f"p: expected shape ({F.shape[0]}, 3), got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise InputError(f"p: row {int(np.flatnonzero(~np.isfinite(P).all(1))[0])} is not finite")
    else:
        P = None
    if not np.all(np.isfinite(F)):
        raise InputError(f"features: row {int(np.flatnonzero(~np.isfinite(F).all(1))[0])} is not finite")
    return F, P


class ImuMLP:
    """MLP from IMU feature windows to the TCP position (scikit-learn style).

    Parameters
    ----------
    hidden : tuple of int
        Width of each hidden layer.
    activation : {"tanh", "relu", "sigmoid"}
        Hidden activation (the output layer is linear).
    lr : float
        Adam learning rate (decayed by a cosine to ``lr / 20``).
    epochs : int
        Passes over the training windows.
    batch_size : int
    window, stride : int
        Frames per window and frames between them.
    weight_decay : float
        Adam L2 penalty.
    random_state : int
        Seeds torch (initialisation, minibatch order).
    time_budget_s : float, optional
        Stop after this much training time (the last epoch finishes).
    drop_features : tuple of str
        Features the network may not use (their first-layer weights are 0).
    n_threads : int
        ``torch.set_num_threads`` (1 or 2). Default 1: for layers this small
        a second thread costs more than it gives when the CPUs are shared
        (measured here: 300k samples/s with 1 thread, 60k with 2).

    Attributes
    ----------
    x_min_, x_max_ : ndarray, shape (19,)
        Feature range of the training frames (scaled to [-1, 1]).
    y_offset_, y_scale_ : ndarray, shape (3,)
    history_ : list of dict
        Per epoch: ``epoch``, ``loss`` (scaled MSE), ``seconds``.
    """

    def __init__(self, *, hidden=(128, 128), activation: str = "tanh", lr: float = 1e-3, epochs: int = 30,
                 batch_size: int = 512, window: int = 4, stride: int = 5, weight_decay: float = 0.0,
                 random_state: int = 0, time_budget_s: float | None = None, drop_features=(), n_threads: int = 1):
        self.n_threads = int(n_threads)
        if not 1 <= self.n_threads <= 2:
            raise InputError(f"n_threads: 1 or 2 (the CPUs are shared), got {n_threads!r}")
        self.drop_features = tuple(drop_features)
        unknown = [f for f in self.drop_features if f not in FEATURE_NAMES]
        if unknown:
            raise InputError(f"drop_features: unknown feature(s) {unknown} (expected names of {list(FEATURE_NAMES)})")
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        self.lr = float(lr)
        self.epochs = int(epochs)
        self.batch_size = int(batch_size)
        self.window = int(window)
        self.stride = int(stride)
        self.weight_decay = float(weight_decay)
        self.random_state = int(random_state)
        self.time_budget_s = time_budget_s
        if activation not in _ACT:
            raise InputError(f"activation: expected one of {_ACT}, got {activation!r}")
        if not self.hidden or min(self.hidden) < 1:
            raise InputError(f"hidden: expected positive layer widths, got {hidden!r}")
        if self.window < 1 or self.stride < 1 or self.epochs < 1 or self.batch_size < 1:
            raise InputError("window, stride, epochs and batch_size must be >= 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise InputError(f"lr: must be > 0, got {lr!r}")

    @property
    def span(self) -> int:
        """Frames covered by one window."""
        return (self.window - 1) * self.stride + 1

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in ("hidden", "activation", "lr", "epochs", "batch_size", "window",
                                              "stride", "weight_decay", "random_state", "time_budget_s",
                                              "drop_features", "n_threads")}

    # -- fitting ------------------------------------------------------------------
    def valid_index(self, n: int) -> np.ndarray:
        """Frame indices where a full window ends, ``span - 1 .. n - 1``."""
        return np.arange(self.span - 1, n)

    def fit(self, features, p, *, index=None) -> "ImuMLP":
        """Fit on the windows ending at ``index`` (default: every full window).

        Parameters
        ----------
        features : array_like, shape (n, 19)
            Time-ordered frames, SI units (float32 is kept as it is).
        p : array_like, shape (n, 3)
            TRUE TCP position at each frame [m].
        index : array_like of int, optional
            Frames whose windows are trained on (e.g. a CV fold); each must
            be ``>= span - 1``. The feature range is taken from the frames
            these windows cover.
        """
        import torch

        F, P = _check_data(features, p)
        n = F.shape[0]
        idx = self.valid_index(n) if index is None else np.asarray(index, dtype=np.int64)
        if idx.size == 0:
            raise InputError(f"features: need more than {self.span - 1} frames for one window")
        if idx.min() < self.span - 1 or idx.max() >= n:
            raise InputError(f"index: window ends must lie in [{self.span - 1}, {n - 1}]")
        lo, hi = int(idx.min()) - self.span + 1, int(idx.max()) + 1
        self.x_min_ = F[lo:hi].min(axis=0).astype(np.float64)
        self.x_max_ = F[lo:hi].max(axis=0).astype(np.float64)
        self.y_offset_ = P[idx].mean(axis=0)
        self.y_scale_ = np.maximum(P[idx].std(axis=0), 1e-6)

        torch.set_num_threads(self.n_threads)
        g = torch.Generator().manual_seed(self.random_state)
        torch.manual_seed(self.random_state)
        Fs = torch.from_numpy(self._scale_features(F))
        Ys = torch.from_numpy(((P - self.y_offset_) / self.y_scale_).astype(np.float32))
        lags = torch.from_numpy(_lags(self.window, self.stride))
        net = self._build(torch)
        opt = torch.optim.Adam(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        steps_per_epoch = max(1, math.ceil(idx.size / self.batch_size))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=self.epochs * steps_per_epoch,
                                                           eta_min=self.lr / 20)
        tidx = torch.from_numpy(idx)
        self.history_ = []
        t_start = time.perf_counter()
        for epoch in range(self.epochs):
            perm = tidx[torch.randperm(tidx.numel(), generator=g)]
            total = 0.0
            for b in range(steps_per_epoch):
                bi = perm[b * self.batch_size : (b + 1) * self.batch_size]
                xb = Fs[bi[:, None] - lags[None, :]].reshape(bi.numel(), -1)
                loss = torch.nn.functional.mse_loss(net(xb), Ys[bi])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * bi.numel()
            self.history_.append({"epoch": epoch + 1, "loss": total / idx.size,
                                  "seconds": time.perf_counter() - t_start})
            if self.time_budget_s is not None and time.perf_counter() - t_start > self.time_budget_s:
                break
        self.net_ = net.eval()
        return self

    def _scale_features(self, F: np.ndarray) -> np.ndarray:
        off, sc = self._x_offset_scale()
        out = np.empty(F.shape, dtype=np.float32)
        np.subtract(F, off.astype(np.float32), out=out, casting="unsafe")
        out *= (1.0 / sc).astype(np.float32)
        out[:, self._dropped()] = 0.0
        return out

    def _dropped(self) -> np.ndarray:
        return np.array([FEATURE_NAMES.index(f) for f in self.drop_features], dtype=np.int64)

    def _x_offset_scale(self):
        off = 0.5 * (self.x_max_ + self.x_min_)
        half = 0.5 * (self.x_max_ - self.x_min_)
        sc = np.where(half > 0, half, 1.0)  # a constant feature stays where it is
        return off, sc

    def _build(self, torch):
        layers, n_in = [], self.window * N_FEATURES
        act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "sigmoid": torch.nn.Sigmoid}[self.activation]
        for h in self.hidden:
            layers += [torch.nn.Linear(n_in, h), act()]
            n_in = h
        layers.append(torch.nn.Linear(n_in, 3))
        return torch.nn.Sequential(*layers)

    # -- prediction -----------------------------------------------------------------
    def _check_fitted(self):
        if not hasattr(self, "net_"):
            raise NotFittedError("ImuMLP: call fit() first")

    def predict_windows(self, features, index, *, batch: int = 65536) -> np.ndarray:
        """TCP estimates [m] for the windows ending at ``index``, shape (len(index), 3)."""
        import torch

        self._check_fitted()
        F, _ = _check_data(features, None)
        idx = np.asarray(index, dtype=np.int64)
        if idx.size and (idx.min() < self.span - 1 or idx.max() >= F.shape[0]):
            raise InputError(f"index: window ends must lie in [{self.span - 1}, {F.shape[0] - 1}]")
        lags = _lags(self.window, self.stride)
        off, sc = self._x_offset_scale()
        out = np.empty((idx.size, 3))
        with torch.no_grad():
            for a in range(0, idx.size, batch):
                bi = idx[a : a + batch]
                xw = ((F[bi[:, None] - lags[None, :]] - off) / sc).astype(np.float32)
                xw[:, :, self._dropped()] = 0.0
                xb = xw.reshape(bi.size, -1)
                out[a : a + batch] = self.net_(torch.from_numpy(xb)).numpy().astype(np.float64)
        return out * self.y_scale_ + self.y_offset_

    def predict(self, features) -> np.ndarray:
        """Estimates for a time-ordered stream, shape (n, 3) [m]; NaN for the first ``span - 1`` frames."""
        F, _ = _check_data(features, None)
        out = np.full((F.shape[0], 3), np.nan)
        idx = self.valid_index(F.shape[0])
        if idx.size:
            out[idx] = self.predict_windows(F, idx)
        return out

    # -- export -----------------------------------------------------------------------
    def to_spec(self) -> dict:
        """The ``"mlp"`` spec (interfaces note): float64 arrays, ``x_s`` of the training frames in [-1, 1]."""
        self._check_fitted()
        off, sc = self._x_offset_scale()
        lin = [m for m in self.net_ if hasattr(m, "weight")]
        layers = []
        dropped = (np.arange(self.window)[:, None] * N_FEATURES + self._dropped()[None, :]).ravel()
        for k, m in enumerate(lin):
            W = m.weight.detach().numpy().astype(np.float64).T.copy()
            if k == 0:
                W[dropped] = 0.0  # a dropped feature has no influence (it was 0 in training)
            layers.append({
                "W": W,
                "b": m.bias.detach().numpy().astype(np.float64).copy(),
                "activation": self.activation if k < len(lin) - 1 else "linear",
            })
        return {
            "kind": "mlp",
            "x_offset": np.tile(off, self.window),
            "x_scale": np.tile(sc, self.window),
            "layers": layers,
            "y_offset": self.y_offset_.copy(),
            "y_scale": self.y_scale_.copy(),
        }

    def imu_meta(self) -> dict:
        """Window layout and hyper-parameters (the ``imu`` part of an estimator file)."""
        return {
            "features": list(FEATURE_NAMES),
            "window": self.window,
            "stride": self.stride,
            "output": "TCP position at the newest frame, robot base frame [m]",
            "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.get_params().items()},
        }


# ---------------------------------------------------------------------------
# splits and search
# ---------------------------------------------------------------------------


def holdout_split(n: int, span: int, holdout_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Window ends of the training part (first) and the held-out part (last, later in time).

    A gap of ``span`` frames separates them, so no frame is in both.
    """
    if not 0.0 < holdout_fraction < 1.0:
        raise InputError(f"holdout_fraction: must be in (0, 1), got {holdout_fraction!r}")
    idx = np.arange(span - 1, n)
    n_test = int(round(holdout_fraction * idx.size))
    if n_test < 1 or idx.size - n_test - span < 1:
        raise InputError(f"too few samples ({n}) for a hold-out of {holdout_fraction:.0%}")
    return idx[: idx.size - n_test - span], idx[idx.size - n_test :]


def time_series_splits(index, n_splits: int, gap: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``TimeSeriesSplit`` over the (time-ordered) window ends ``index``: [(train, validation), ...].

    Every validation index is later than every training index plus ``gap``.
    """
    from sklearn.model_selection import TimeSeriesSplit

    index = np.asarray(index)
    tss = TimeSeriesSplit(n_splits=n_splits, gap=gap)
    return [(index[a], index[b]) for a, b in tss.split(index)]


def _grid_points(grid: dict) -> list[dict]:
    keys = ("hidden_layers", "width", "lr", "activation")
    for k in grid:
        if k not in keys:
            raise InputError(f"grid: unknown key {k!r} (expected {', '.join(keys)})")
    vals = [tuple(grid.get(k, DEFAULT_GRID[k])) for k in keys]
    return [dict(zip(keys, v)) for v in itertools.product(*vals)]


def grid_search(features, p, index, *, grid=None, n_splits: int = 3, window: int = 4, stride: int = 5,
                epochs: int = 8, batch_size: int = 512, max_train: int = 60_000, random_state: int = 0,
                log=None) -> tuple[dict, list]:
    """Grid search with time-series cross-validation.

    Each configuration is trained on every split's training folds (at most
    ``max_train`` windows, taken evenly from the folds: subsampling, never
    reordering across time) for ``epochs`` and scored by the RMSE of the 3D
    error on the validation fold.

    Returns
    -------
    best : dict
        ``hidden_layers, width, lr, activation`` of the lowest mean validation RMSE.
    results : list of dict
        Every configuration with ``val_rms_mm`` per split and their mean.
    """
    F, P = _check_data(features, p)
    span = (window - 1) * stride + 1
    splits = time_series_splits(index, n_splits, span)
    results = []
    for k, cfg in enumerate(_grid_points(grid or DEFAULT_GRID)):
        scores = []
        t0 = time.perf_counter()
        for tr, va in splits:
            step_tr = max(1, tr.size // max_train)
            step_va = max(1, va.size // max_train)
            m = ImuMLP(hidden=(cfg["width"],) * cfg["hidden_layers"], activation=cfg["activation"], lr=cfg["lr"],
                       epochs=epochs, batch_size=batch_size, window=window, stride=stride,
                       random_state=random_state)
            m.fit(F, P, index=tr[::step_tr])
            v = va[::step_va]
            scores.append(error_stats_mm(m.predict_windows(F, v), P[v])["rms_mm"])
        row = {**cfg, "val_rms_mm": scores, "mean_val_rms_mm": float(np.mean(scores)),
               "seconds": time.perf_counter() - t0}
        results.append(row)
        if log is not None:
            log(f"grid {k + 1}: layers {cfg['hidden_layers']} x {cfg['width']} {cfg['activation']} "
                f"lr {cfg['lr']:g}: validation RMSE {row['mean_val_rms_mm']:.3f} mm ({row['seconds']:.0f} s)")
    best = min(results, key=lambda r: r["mean_val_rms_mm"])
    return {k: best[k] for k in ("hidden_layers", "width", "lr", "activation")}, results


# ---------------------------------------------------------------------------
# the command's work
# ---------------------------------------------------------------------------


def estimator_document(model: ImuMLP, *, metrics: dict, extra: dict | None = None) -> dict:
    """The estimator JSON file (``runtime.imu.load_estimator`` reads it)."""
    imu = model.imu_meta()
    imu["metrics"] = metrics
    imu.update(extra or {})
    return {"format": ESTIMATOR_FORMAT, "version": 1, "spec": spec_to_json(model.to_spec()), "imu": imu}


def train_imu(csv_path, out, *, force: bool = False, holdout_fraction: float = 0.15, window: int = 4,
              stride: int = 5, grid=None, n_splits: int = 3, cv_epochs: int = 8, epochs: int = 30,
              grid_max_train: int = 60_000, batch_size: int = 512, random_state: int = 0,
              time_budget_s: float | None = None, robot: str | None = None, log=None) -> dict:
    """Train an IMU TCP estimator from a CSV (``trainer.imu_sim.write_imu_csv`` format) and write it.

    Steps: read the CSV in chunks (float32 features); hold out the last
    ``holdout_fraction`` in time; grid search with ``n_splits``
    time-series CV on the rest (``grid=None``: :data:`DEFAULT_GRID`;
    ``grid={}`` or a single point: no search); refit the best on the whole
    training part for ``epochs``; score the held-out part.

    Parameters
    ----------
    csv_path : str or Path
    out : str or Path
        ``*.json``: the estimator file. ``*.onnx``: the ONNX export
        (:func:`export_imu`), with the JSON written beside it.
    force : bool
        Overwrite existing outputs.
    time_budget_s : float, optional
        Training-time limit of the final fit.
    robot : str, optional
        Robot name recorded in the metadata.
    log : callable(str), optional
        Progress messages.

    Returns
    -------
    dict
        Summary: ``out``, ``n``, ``best`` hyper-parameters, ``grid`` results,
        ``holdout`` error statistics (mm), ``train`` statistics, timings.
    """
    from .imu_sim import read_imu_csv

    out = Path(out)
    if out.suffix.lower() not in (".json", ".onnx"):
        raise InputError(f"{out}: output must end in .json (estimator file) or .onnx")
    json_out = out if out.suffix.lower() == ".json" else out.with_suffix(".json")
    check_output(json_out, force=force)
    if json_out != out:
        check_output(out, force=force)
    t0 = time.perf_counter()
    table = read_imu_csv(csv_path)
    t_read = time.perf_counter() - t0
    F, P = table.features, table.p
    span = (window - 1) * stride + 1
    train_idx, test_idx = holdout_split(len(table), span, holdout_fraction)

    t1 = time.perf_counter()
    if grid is None:
        grid = DEFAULT_GRID
    points = _grid_points(grid) if grid else [dict(hidden_layers=2, width=128, lr=1e-3, activation="tanh")]
    if len(points) > 1:
        best, results = grid_search(F, P, train_idx, grid=grid, n_splits=n_splits, window=window, stride=stride,
                                    epochs=cv_epochs, batch_size=batch_size, max_train=grid_max_train,
                                    random_state=random_state, log=log)
    else:
        best, results = points[0], []
    t_grid = time.perf_counter() - t1

    t2 = time.perf_counter()
    model = ImuMLP(hidden=(best["width"],) * best["hidden_layers"], activation=best["activation"], lr=best["lr"],
                   epochs=epochs, batch_size=batch_size, window=window, stride=stride, random_state=random_state,
                   time_budget_s=time_budget_s)
    model.fit(F, P, index=train_idx)
    t_fit = time.perf_counter() - t2
    hold = error_stats_mm(model.predict_windows(F, test_idx), P[test_idx])
    step = max(1, train_idx.size // 200_000)
    train_stats = error_stats_mm(model.predict_windows(F, train_idx[::step]), P[train_idx[::step]])
    metrics = {"holdout": hold, "train": train_stats, "holdout_fraction": holdout_fraction,
               "n_train_windows": int(train_idx.size), "n_holdout_windows": int(test_idx.size)}
    summary = {
        "out": str(out),
        "data": str(csv_path),
        "n": len(table),
        "best": best,
        "grid": results,
        "holdout": hold,
        "train": train_stats,
        "epochs_run": len(model.history_),
        "n_train_windows": int(train_idx.size),
        "seconds": {"read": t_read, "grid": t_grid, "fit": t_fit, "total": time.perf_counter() - t0},
    }
    doc = estimator_document(model, metrics=metrics, extra={"robot": robot, "source": str(csv_path),
                                                            "rate_hz": _rate_hz(table.t_s)})
    atomic_write_text(json_out, json.dumps(doc) + "\n", force=force)
    if json_out != out:
        X = window_matrix(np.asarray(F[test_idx[-1] - span - 6 : test_idx[-1] + 1], dtype=np.float64),
                          window=window, stride=stride)  # the last 8 held-out windows
        export_imu(model, out, metrics=metrics, robot=robot, force=force,
                   selftest_x=np.concatenate([X, model.to_spec()["x_offset"][None]], axis=0))
    if log is not None:
        log(f"held-out (last {holdout_fraction:.0%} in time): RMSE {hold['rms_mm']:.3f} mm, "
            f"max {hold['max_mm']:.3f} mm over {hold['n']} samples")
    return summary


def _rate_hz(t_s: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t_s))) if t_s.shape[0] > 1 else float("nan")


IMU_ONNX_INPUT = "x"
IMU_ONNX_OUTPUT = "p"
PARITY_ATOL_M = 1e-9


def build_imu_onnx(model: ImuMLP, *, metrics: dict | None = None, robot: str | None = None,
                   selftest_x=None, created: str | None = None):
    """The ONNX model of an IMU estimator: input ``x`` ``[N, W*19]`` float64 (the window,
    oldest frame first, SI units), output ``p`` ``[N, 3]`` float64 (TCP [m], robot base frame).

    The graph is the ``mlp`` spec through ``trainer.onnxgraph.residuals.mlp``
    (the exporter's MLP, Gemm per layer, scaling folded in). Metadata:
    ``edgecomp.format`` 1, ``edgecomp.kind`` ``imu``, ``edgecomp.robot``,
    ``edgecomp.created``, ``edgecomp.imu`` (the estimator document without
    its spec: window, stride, features, metrics), ``edgecomp.metrics``,
    ``edgecomp.selftest`` (inputs and the numpy reference's outputs, checked
    by ``runtime.imu.load_estimator``). Refuses a graph that disagrees with
    the numpy reference by more than :data:`PARITY_ATOL_M`.

    Returns
    -------
    onnx.ModelProto
    """
    from datetime import datetime, timezone

    import onnxruntime as ort

    from .export import FORMAT
    from .onnxgraph.builder import GraphBuilder
    from .onnxgraph.residuals import mlp
    from .onnxgraph.specs import check_spec

    spec = model.to_spec()
    n_in = spec["x_offset"].shape[0]
    checked = check_spec(spec, dof=n_in, n_outputs=(3,), where="imu spec")
    g = GraphBuilder("edgecomp_imu")
    g.rename(mlp(g, checked, IMU_ONNX_INPUT), IMU_ONNX_OUTPUT)
    doc = estimator_document(model, metrics=metrics or {}, extra={"robot": robot})
    doc.pop("spec")
    if selftest_x is None:
        rng = np.random.default_rng(0)
        selftest_x = spec["x_offset"] + spec["x_scale"] * rng.uniform(-1.0, 1.0, (8, n_in))
    X = np.asarray(selftest_x, dtype=np.float64)
    ref = predict_mlp_spec(spec, X)
    created = created or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    meta = {
        "edgecomp.format": str(FORMAT),
        "edgecomp.kind": "imu",
        "edgecomp.robot": robot or "",
        "edgecomp.created": created,
        "edgecomp.imu": json.dumps(_finite_json(doc), allow_nan=False),
        "edgecomp.metrics": json.dumps(_finite_json(metrics or {}), allow_nan=False),
        "edgecomp.selftest": json.dumps({"x": X.tolist(), "outputs": {IMU_ONNX_OUTPUT: ref.tolist()},
                                         "atol": {IMU_ONNX_OUTPUT: PARITY_ATOL_M}, "rtol": 0.0}),
    }
    onx = g.model(inputs=[(IMU_ONNX_INPUT, ["N", n_in])], outputs=[(IMU_ONNX_OUTPUT, ["N", 3])], metadata=meta,
                  doc="edgecomp IMU TCP estimator (imu-tcp-position-ann): IMU feature window -> TCP position [m]")
    import onnx

    onnx.checker.check_model(onx)
    so = ort.SessionOptions()
    so.log_severity_level = 3
    sess = ort.InferenceSession(onx.SerializeToString(), sess_options=so, providers=["CPUExecutionProvider"])
    got = sess.run([IMU_ONNX_OUTPUT], {IMU_ONNX_INPUT: X})[0]
    err = float(np.abs(got - ref).max())
    if not err <= PARITY_ATOL_M:
        raise InputError(f"ONNX export of the IMU estimator: graph and numpy reference differ by {err:.3g} m")
    return onx


def _finite_json(x):
    """JSON-safe copy (non-finite numbers become null, numpy scalars plain)."""
    if isinstance(x, dict):
        return {str(k): _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return _finite_json(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def export_imu(model: ImuMLP, out, *, metrics: dict | None = None, robot: str | None = None,
               force: bool = False, selftest_x=None) -> Path:
    """Write the IMU estimator as ONE ONNX file (:func:`build_imu_onnx`), atomically."""
    from runtime.fileio import atomic_write_bytes

    onx = build_imu_onnx(model, metrics=metrics, robot=robot, selftest_x=selftest_x)
    return atomic_write_bytes(out, onx.SerializeToString(), force=force)
