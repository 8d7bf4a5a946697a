"""Extreme learning machine residual model (elm paper) and its one-shot target correction.

API
---
::

    ELMResidual(n_hidden="auto", *, activation="sigmoid", alpha=1e-7,
                hidden_grid=(25, 50, 100, 200, 400, 800), validation_fraction=0.2,
                weight_scale=1.0, rbf_gamma=0.3, random_state=0)
        .fit(q (n, dof) rad, y (n, k) m) -> self        y = p_true(q) - p_model(q)
        .predict(q (n, dof) rad) -> (n, k) m
        .to_spec() -> dict                              {"kind": "elm", ...} (docs/interfaces)
        ELMResidual.from_spec(spec) -> ELMResidual      fitted, predicts like the original
        fitted: n_hidden_, validation_ (h -> validation RMSE of the scaled outputs), W_, b_ | centers_, gamma_, beta_
    predict_from_spec(spec, q (n, dof) rad) -> (n, k)   pure numpy, a second implementation
    one_shot_correction(model, q, residual, *, target_model=None, position_only=False, **ik_options)
        -> OneShotResult(q_cmd (n, dof), p_des (n, 3), p_target (n, 3), e (n, 3), converged (n,))

The model (paper, eqs. 1-15)
----------------------------
Inputs are scaled per joint to ``x_s = (q - x_offset) / x_scale`` (the
training range onto [-1, 1]), outputs standardised,
``y_s = (y - y_offset) / y_scale``. A hidden layer of ``h`` random nodes
that are never trained:

- ``activation="sigmoid"`` (eq. 6, additive nodes):
  ``H = 1 / (1 + exp(-(x_s @ W + b)))``, ``W ~ U(-s, s)^(dof x h)``,
  ``b ~ U(-s, s)^h``, ``s = weight_scale``;
- ``activation="rbf"`` (eq. 7, ``g(b_i ||x - a_i||)`` with a Gaussian ``g``):
  ``H = exp(-gamma * ||x_s - c||^2)``, centres ``c ~ U(-1, 1)^(h x dof)``,
  ``gamma ~ rbf_gamma * U(0.5, 1.5)^h``.

The output weights are the regularised pseudo-inverse solution (eq. 15 with
a ridge): ``beta = argmin ||H beta - Y_s||^2 + alpha * n * ||beta||^2``,
i.e. ``beta = (H^T H + alpha n I)^-1 H^T Y_s``; ``alpha = 0`` is the paper's
Moore-Penrose ``beta = H^+ Y_s`` (minimum-norm least squares).

Hidden size (the paper: "the proper k hidden nodes needs to be repeatedly
specified"): ``n_hidden="auto"`` holds out ``validation_fraction`` of the
data (a seeded random split), fits every size of ``hidden_grid`` (not above
the number of fitting rows) on the rest, keeps the size with the lowest
validation RMSE and refits on all data. The nodes of size ``h`` are the first
``h`` of one seeded draw of ``max(grid)`` nodes, so the chosen model is the
one that was validated, and ``random_state`` fixes everything.

Compensation (paper, eqs. 16-18)
--------------------------------
The paper corrects the Cartesian target: ``p' = p - e(q)`` with ``e`` the
predicted error at the target's joints, and lets the controller's nominal
inverse kinematics find the joints; :func:`one_shot_correction` does
exactly that with :func:`runtime.ik.ik` seeded at ``q`` (same branch). The
robot then reaches ``p - e(q) + e(q')``: exact only when the error does not
change between ``q`` and the command ``q'``. The iterative compensation
(:func:`trainer.compensation.hybrid_compensate`, ``residual=est.predict``)
removes that remainder.

Measured (simulated KR300, default SimConfig, model-free: residual to the
nominal model, 1000 measured points, 200 held-out targets, TRUE errors;
``tests/test_elm.py``): in a large cell (q1 +-60, q2 -110..-40, q3 30..130,
q4 +-90, q5 20..110, q6 +-90 deg) 3.27 -> 0.050 mm mean (-98.5 %, sigmoid;
rbf 0.047 mm), one-shot and iterative alike (the error changes little over the
millimetres the command moves). Over the whole joint range (q4, q6 +-350 deg)
1000 points are too few: 3.6 -> 1.3-1.6 mm (-56..-65 %). The paper (KR210,
a track in the workspace): 0.902 -> 0.151 mm (-83 %).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.special import expit

from runtime.errors import InputError
from runtime.ik import ik
from runtime.kinematics import check_q, fk_tool
from runtime.robot import RobotModel

from .residual import ResidualEstimator, check_inputs, scaling_from_data

__all__ = ["ELMResidual", "predict_from_spec", "one_shot_correction", "OneShotResult", "ACTIVATIONS"]

ACTIVATIONS = ("sigmoid", "rbf")
_MIN_AUTO_ROWS = 5


def _positive_int(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise InputError(f"{name} must be an integer >= 1, got {v!r}")
    return int(v)


def _nonneg_float(name: str, v, *, positive: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        x = float("nan")
    if isinstance(v, bool) or not np.isfinite(x) or x < 0 or (positive and x == 0):
        raise InputError(f"{name} must be a finite number {'>' if positive else '>='} 0, got {v!r}")
    return x


class ELMResidual(ResidualEstimator):
    """Extreme learning machine: joints [rad] -> position residual [m] (or any k outputs).

    Parameters
    ----------
    n_hidden : int or "auto"
        Number of hidden nodes, or chosen from ``hidden_grid`` by validation.
    activation : {"sigmoid", "rbf"}
    alpha : float
        Ridge regularisation (``>= 0``, per sample, on the standardised
        outputs); 0 is the plain Moore-Penrose pseudo-inverse.
    hidden_grid : sequence of int
        Candidate sizes for ``n_hidden="auto"``.
    validation_fraction : float
        Share of the rows held out to choose the size (0 < f < 1).
    weight_scale : float
        Sigmoid nodes: input weights and biases are ``U(-weight_scale, weight_scale)``.
    rbf_gamma : float
        RBF nodes: mean width parameter ``gamma`` (in scaled input units).
    random_state : int
        Seed of the hidden layer and of the validation split.
    """

    kind = "elm"

    def __init__(self, n_hidden="auto", *, activation: str = "sigmoid", alpha: float = 1e-7,
                 hidden_grid=(25, 50, 100, 200, 400, 800), validation_fraction: float = 0.2,
                 weight_scale: float = 1.0, rbf_gamma: float = 0.3, random_state: int = 0):
        self.n_hidden = n_hidden
        self.activation = activation
        self.alpha = alpha
        self.hidden_grid = hidden_grid
        self.validation_fraction = validation_fraction
        self.weight_scale = weight_scale
        self.rbf_gamma = rbf_gamma
        self.random_state = random_state

    # -- hyper-parameter checks ----------------------------------------------
    def _checked_params(self):
        if self.activation not in ACTIVATIONS:
            raise InputError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        alpha = _nonneg_float("alpha", self.alpha)
        if isinstance(self.n_hidden, str):
            if self.n_hidden != "auto":
                raise InputError(f"n_hidden must be an integer >= 1 or 'auto', got {self.n_hidden!r}")
            try:
                grid = sorted({_positive_int("hidden_grid entries", h) for h in self.hidden_grid})
            except TypeError:
                raise InputError(f"hidden_grid must be a sequence of integers >= 1, got {self.hidden_grid!r}") from None
            if not grid:
                raise InputError("hidden_grid must not be empty")
            f = _nonneg_float("validation_fraction", self.validation_fraction, positive=True)
            if not f < 1:
                raise InputError(f"validation_fraction must be in (0, 1), got {self.validation_fraction!r}")
        else:
            grid = [_positive_int("n_hidden", self.n_hidden)]
            f = None
        ws = _nonneg_float("weight_scale", self.weight_scale, positive=True)
        gamma = _nonneg_float("rbf_gamma", self.rbf_gamma, positive=True)
        seed = self.random_state
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InputError(f"random_state must be a non-negative integer, got {seed!r}")
        return alpha, grid, f, ws, gamma, int(seed)

    # -- hidden layer ---------------------------------------------------------
    def _draw_nodes(self, dof: int, h: int, ws: float, gamma: float, seed: int) -> dict:
        # one row of dof + 1 uniforms per node, so the first h' nodes of a draw of
        # h >= h' nodes are exactly a draw of h' nodes (auto == fixed size)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE1A]))
        A = rng.random((h, dof + 1))
        if self.activation == "sigmoid":
            return {"W": ws * (2.0 * A[:, :dof].T - 1.0), "b": ws * (2.0 * A[:, dof] - 1.0)}
        return {"centers": 2.0 * A[:, :dof] - 1.0, "gamma": gamma * (0.5 + A[:, dof])}

    @staticmethod
    def _hidden(activation: str, nodes: dict, xs: np.ndarray) -> np.ndarray:
        if activation == "sigmoid":
            return expit(xs @ nodes["W"] + nodes["b"])
        C, g = nodes["centers"], nodes["gamma"]
        # ||x - c||^2 = |x|^2 - 2 x.c + |c|^2, clipped at 0 against rounding
        d2 = np.einsum("ij,ij->i", xs, xs)[:, None] - 2.0 * xs @ C.T + np.einsum("ij,ij->i", C, C)[None, :]
        return np.exp(-g * np.maximum(d2, 0.0))

    @staticmethod
    def _solve(H: np.ndarray, Y: np.ndarray, alpha: float) -> np.ndarray:
        if alpha == 0.0:
            return np.linalg.lstsq(H, Y, rcond=None)[0]
        return _ridge(H.T @ H, H.T @ Y, alpha * H.shape[0])

    # -- fit / predict ----------------------------------------------------------
    def _fit(self, q: np.ndarray, y: np.ndarray) -> None:
        alpha, grid, frac, ws, gamma, seed = self._checked_params()
        n, dof = q.shape
        x_off, x_sc = scaling_from_data(q, to_unit_range=True)
        y_off, y_sc = scaling_from_data(y)
        xs = (q - x_off) / x_sc
        ys = (y - y_off) / y_sc
        validation = {}
        if frac is None:
            h = grid[0]
            nodes = self._draw_nodes(dof, h, ws, gamma, seed)
        else:
            if n < _MIN_AUTO_ROWS:
                raise InputError(f"n_hidden='auto' needs at least {_MIN_AUTO_ROWS} rows to validate, got {n}")
            split_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E1]))
            perm = split_rng.permutation(n)
            n_val = min(n - 1, max(1, int(round(frac * n))))
            val, fit = perm[:n_val], perm[n_val:]
            cand = [g for g in grid if g <= fit.size] or [grid[0]]
            nodes = self._draw_nodes(dof, max(cand), ws, gamma, seed)
            H_fit = self._hidden(self.activation, nodes, xs[fit])
            H_val = self._hidden(self.activation, nodes, xs[val])
            if alpha > 0:
                G, R = H_fit.T @ H_fit, H_fit.T @ ys[fit]
            for g in cand:
                if alpha > 0:
                    beta = _ridge(G[:g, :g], R[:g], alpha * fit.size)
                else:
                    beta = np.linalg.lstsq(H_fit[:, :g], ys[fit], rcond=None)[0]
                r = H_val[:, :g] @ beta - ys[val]
                validation[g] = float(np.sqrt(np.mean(r**2)))
            h = min(validation, key=lambda g: (validation[g], g))
            nodes = {k: (v[:, :h] if k == "W" else v[:h]) for k, v in nodes.items()}
        H = self._hidden(self.activation, nodes, xs)
        self.beta_ = self._solve(H, ys, alpha)
        self.n_hidden_ = int(h)
        self.validation_ = validation
        self.x_offset_, self.x_scale_ = x_off, x_sc
        self.y_offset_, self.y_scale_ = y_off, y_sc
        self.activation_ = self.activation
        for k in ("W_", "b_", "centers_", "gamma_"):
            self.__dict__.pop(k, None)
        for k, v in nodes.items():
            setattr(self, k + "_", np.array(v))

    def _nodes(self) -> dict:
        if self.activation_ == "sigmoid":
            return {"W": self.W_, "b": self.b_}
        return {"centers": self.centers_, "gamma": self.gamma_}

    def _predict(self, q: np.ndarray) -> np.ndarray:
        xs = (q - self.x_offset_) / self.x_scale_
        return self._hidden(self.activation_, self._nodes(), xs) @ self.beta_ * self.y_scale_ + self.y_offset_

    # -- spec -------------------------------------------------------------------------
    def to_spec(self) -> dict:
        """The numbers the ONNX exporter needs (``kind: "elm"``, interfaces note); float64 arrays."""
        self._check_fitted()
        spec = {
            "kind": "elm",
            "x_offset": np.array(self.x_offset_, dtype=np.float64),
            "x_scale": np.array(self.x_scale_, dtype=np.float64),
            "activation": str(self.activation_),
        }
        spec.update({k: np.array(v, dtype=np.float64) for k, v in self._nodes().items()})
        spec["beta"] = np.array(self.beta_, dtype=np.float64)
        spec["y_offset"] = np.array(self.y_offset_, dtype=np.float64)
        spec["y_scale"] = np.array(self.y_scale_, dtype=np.float64)
        return spec

    @classmethod
    def from_spec(cls, spec: dict) -> "ELMResidual":
        """A fitted estimator from :meth:`to_spec` output (validated: shapes, finiteness)."""
        x_off, x_sc, nodes, beta, y_off, y_sc = _check_spec(spec)
        est = cls(n_hidden=int(beta.shape[0]), activation=spec["activation"])
        est.x_offset_, est.x_scale_ = x_off, x_sc
        est.y_offset_, est.y_scale_ = y_off, y_sc
        est.beta_ = beta
        est.activation_ = spec["activation"]
        est.n_hidden_ = int(beta.shape[0])
        est.validation_ = {}
        for k, v in nodes.items():
            setattr(est, k + "_", v)
        est.n_inputs_ = int(x_off.shape[0])
        est.n_outputs_ = int(beta.shape[1])
        return est


def _ridge(G: np.ndarray, R: np.ndarray, lam: float) -> np.ndarray:
    """``(G + lam I)^-1 R`` for a symmetric positive semi-definite ``G`` (Cholesky)."""
    A = G + lam * np.eye(G.shape[0])
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:  # numerically indefinite: fall back to least squares
        return np.linalg.lstsq(A, R, rcond=None)[0]
    z = np.linalg.solve(L, R)
    return np.linalg.solve(L.T, z)


def _spec_array(spec: dict, key: str, shape: tuple) -> np.ndarray:
    if key not in spec:
        raise InputError(f"ELM spec: missing key '{key}'")
    a = np.asarray(spec[key], dtype=np.float64)
    if a.shape != shape:
        raise InputError(f"ELM spec: '{key}' must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"ELM spec: '{key}' is not finite")
    return a


def _check_spec(spec: dict):
    if not isinstance(spec, dict) or spec.get("kind") != "elm":
        raise InputError(f"not an ELM spec (kind {spec.get('kind') if isinstance(spec, dict) else None!r})")
    act = spec.get("activation")
    if act not in ACTIVATIONS:
        raise InputError(f"ELM spec: activation must be one of {ACTIVATIONS}, got {act!r}")
    x_off = np.asarray(spec.get("x_offset", np.zeros(0)), dtype=np.float64)
    if x_off.ndim != 1 or x_off.size == 0:
        raise InputError(f"ELM spec: 'x_offset' must have shape (dof,), got {x_off.shape}")
    dof = x_off.shape[0]
    beta = np.asarray(spec.get("beta", np.zeros((0, 0))), dtype=np.float64)
    if beta.ndim != 2 or beta.shape[0] == 0 or beta.shape[1] == 0:
        raise InputError(f"ELM spec: 'beta' must have shape (h, k), got {beta.shape}")
    h, k = beta.shape
    x_off = _spec_array(spec, "x_offset", (dof,))
    x_sc = _spec_array(spec, "x_scale", (dof,))
    if np.any(x_sc == 0):
        raise InputError("ELM spec: 'x_scale' has a zero entry")
    if act == "sigmoid":
        nodes = {"W": _spec_array(spec, "W", (dof, h)), "b": _spec_array(spec, "b", (h,))}
    else:
        nodes = {"centers": _spec_array(spec, "centers", (h, dof)), "gamma": _spec_array(spec, "gamma", (h,))}
    beta = _spec_array(spec, "beta", (h, k))
    y_off = _spec_array(spec, "y_offset", (k,))
    y_sc = _spec_array(spec, "y_scale", (k,))
    return x_off, x_sc, nodes, beta, y_off, y_sc


def predict_from_spec(spec: dict, q) -> np.ndarray:
    """Evaluate an ELM spec, pure numpy, written from the spec's formulas alone.

    An independent second implementation of :meth:`ELMResidual.predict`
    (the tests hold the two together, and it is what the ONNX graph computes).

    Parameters
    ----------
    spec : dict
        :meth:`ELMResidual.to_spec` output.
    q : array_like, shape (n, dof)
        Joints [rad].

    Returns
    -------
    y : ndarray, shape (n, k)
    """
    x_off, x_sc, nodes, beta, y_off, y_sc = _check_spec(spec)
    q = check_inputs(q, x_off.shape[0])
    xs = (q - x_off) / x_sc
    if spec["activation"] == "sigmoid":
        z = xs @ nodes["W"] + nodes["b"]
        with np.errstate(over="ignore"):  # exp overflow -> inf -> H = 0, the correct limit
            H = 1.0 / (1.0 + np.exp(-z))
    else:
        diff = xs[:, None, :] - nodes["centers"][None, :, :]
        H = np.exp(-nodes["gamma"] * np.sum(diff * diff, axis=2))
    return (H @ beta) * y_sc + y_off


# -- the paper's one-shot target correction --------------------------------------------


@dataclass(frozen=True)
class OneShotResult:
    """Result of :func:`one_shot_correction` for ``n`` targets.

    Attributes
    ----------
    q_cmd : ndarray, shape (n, dof)
        Joint command [rad]: nominal IK of the corrected target.
    p_des : ndarray, shape (n, 3)
        Desired tool positions [m] (``fk_tool(target_model, q)``).
    p_target : ndarray, shape (n, 3)
        Corrected target ``p' = p_des - e`` [m] (paper, eqs. 16-18).
    e : ndarray, shape (n, 3)
        Predicted position error at the target's joints ``q`` [m].
    converged : ndarray of bool, shape (n,)
        The IK reached the corrected target (same branch, within limits).
    """

    q_cmd: np.ndarray
    p_des: np.ndarray
    p_target: np.ndarray
    e: np.ndarray
    converged: np.ndarray


def one_shot_correction(model: RobotModel, q, residual, *, target_model: RobotModel | None = None,
                        position_only: bool = False, **ik_options) -> OneShotResult:
    """The paper's compensation: command the corrected target ``p' = p - e(q)``.

    Parameters
    ----------
    model : RobotModel
        The model whose inverse kinematics the controller uses, and relative
        to which ``residual`` was trained (nominal for model-free use, as in
        the paper; or an identified model).
    q : array_like, shape (n, dof) or (dof,)
        Joints of the desired poses [rad] (the offline program's targets).
    residual : ResidualEstimator or callable
        ``e(q) = p_true(q) - p_model(q)`` [m], ``(n, >=3)``; only the position
        columns are used.
    target_model : RobotModel, optional
        The model the program was written on; default ``model``. The desired
        pose is ``fk_tool(target_model, q)``.
    position_only : bool
        False (default): the IK target is the desired orientation with the
        corrected position (the tool keeps its orientation, as a controller
        given a corrected Cartesian pose). True: the corrected position only
        (redundant for 6 joints; the IK takes the solution nearest ``q``).
    **ik_options
        Passed to :func:`runtime.ik.ik` (``tol_pos_m``, ``max_iter``, ...).

    Returns
    -------
    OneShotResult
    """
    target_model = model if target_model is None else target_model
    if target_model.dof != model.dof:
        raise InputError(f"target model has {target_model.dof} joints, model has {model.dof}")
    q = check_q(model, q)
    if not np.isfinite(q).all():
        raise InputError("q: not finite")
    predict: Callable = residual.predict if hasattr(residual, "predict") else residual
    if not callable(predict):
        raise InputError(f"residual must be a fitted estimator or a callable, got {type(residual).__name__}")
    e = np.asarray(predict(q), dtype=np.float64)
    if e.ndim != 2 or e.shape[0] != q.shape[0] or e.shape[1] < 3:
        raise InputError(f"residual returned shape {e.shape}; expected ({q.shape[0]}, 3) or wider")
    e = e[:, :3].copy()
    T_des = fk_tool(target_model, q)
    p_des = T_des[:, :3, 3].copy()
    p_target = p_des - e
    if position_only:
        target = p_target
    else:
        target = T_des.copy()
        target[:, :3, 3] = p_target
    res = ik(model, target, q, position_only=position_only, **ik_options)
    return OneShotResult(q_cmd=res.q, p_des=p_des, p_target=p_target, e=e, converged=res.converged)

