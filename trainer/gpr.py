"""Gaussian-process residual model (hybrid-gpr paper, eq. 5 and section III).

The hybrid model is ``X = FK(xi_identified, q) + GPR(q)``: the GPR learns the
residual the geometric model leaves, ``y(q) = p_true(q) - p_model(q)`` [m]
(and, with pose data, the orientation residual [rad] as three more outputs).

Kernel (the paper's choice, III-A/B): ``signal_var * Matern(nu=1.5) + White``,

    k(x, x') = signal_var * (1 + sqrt(3) r) exp(-sqrt(3) r),   r = |(x - x') / length_scale|

with one length scale per joint (ARD, default) or one shared, and an
*adaptive* white-noise level: every hyper-parameter (signal variance, length
scales, noise level) is fitted by maximising the log marginal likelihood
(scikit-learn's ``GaussianProcessRegressor``, L-BFGS-B with
``n_restarts_optimizer`` seeded restarts). All outputs share the kernel.

Scaling (the ``to_spec`` contract of ``notes/interfaces``):

- inputs ``x_s = (q - x_offset) / x_scale`` per joint (default: the training
  joints' mean and std; ``x_scaling`` fixes them, e.g. to the candidate grid
  of an active-learning session, so the length scales keep their meaning as
  points are added);
- outputs ``y = y_s * y_scale + y_offset`` per output (the training mean and
  std; a constant output gets scale 1).

Predicted uncertainty: the *latent* variance ``v = signal_var - k*^T K^-1 k*``
(the GP's uncertainty about the residual function itself, without the white
measurement noise; clipped at 0), and

    sigma [m] = sqrt(v * sum_{k < 3} y_scale_k^2),     shape (n, 1)

the norm of the per-axis position standard deviations. It is what the
active-learning planner maximises and spreads (``trainer/planner.py``).

Two implementations of the prediction, held together by the tests:
:meth:`GPRResidual.predict` uses the fitted scikit-learn regressor (its
Matérn kernel, Cholesky solves), :func:`predict_from_spec` evaluates the
exported spec with explicit numpy formulas (what the ONNX graph computes).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from runtime.errors import InputError

from .residual import ResidualEstimator, check_inputs, scaling_from_data

__all__ = ["GPRResidual", "predict_from_spec", "matern15"]

_SQRT3 = math.sqrt(3.0)


def _bounds(name: str, v) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in v)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a pair (low, high), got {v!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise InputError(f"{name} must satisfy 0 < low < high, got {v!r}")
    return lo, hi


def matern15(xa: np.ndarray, xb: np.ndarray, length_scale, signal_var: float) -> np.ndarray:
    """Matérn nu = 1.5 covariance between two sets of scaled inputs.

    Parameters
    ----------
    xa : ndarray, shape (n, dof)
    xb : ndarray, shape (m, dof)
        Scaled inputs.
    length_scale : float or ndarray, shape (dof,)
        In scaled input units.
    signal_var : float

    Returns
    -------
    K : ndarray, shape (n, m)
        ``signal_var * (1 + sqrt(3) r) exp(-sqrt(3) r)``.
    """
    ls = np.asarray(length_scale, dtype=np.float64)
    a = xa / ls
    b = xb / ls
    d2 = np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * (a @ b.T)
    r = np.sqrt(np.maximum(d2, 0.0))
    s = _SQRT3 * r
    return signal_var * (1.0 + s) * np.exp(-s)


class GPRResidual(ResidualEstimator):
    """GPR residual estimator: joints [rad] -> position residual [m] (+ orientation [rad]).

    Parameters
    ----------
    ard : bool
        One length scale per joint (default) or one shared.
    length_scale_bounds : (float, float)
        Bounds of the length scales, in scaled input units.
    signal_var_bounds : (float, float)
        Bounds of the signal variance (outputs are standardised, so ~1).
    noise_bounds : (float, float)
        Bounds of the white-noise variance, standardised output units.
    n_restarts_optimizer : int
        Extra L-BFGS-B starts from random hyper-parameters (seeded).
    x_scaling : (array_like, array_like), optional
        Fixed ``(x_offset, x_scale)`` (dof,) [rad]; default from the training joints.
    random_state : int
        Seed of the optimizer restarts.

    Attributes
    ----------
    gp_ : sklearn.gaussian_process.GaussianProcessRegressor
    x_offset_, x_scale_ : ndarray, shape (dof,)
    length_scale_ : ndarray, shape (dof,)
    signal_var_, noise_var_ : float
        Fitted hyper-parameters (standardised output units).
    log_marginal_likelihood_ : float
    """

    kind = "gpr"

    def __init__(self, *, ard: bool = True, length_scale_bounds=(0.1, 1e3), signal_var_bounds=(1e-3, 1e3),
                 noise_bounds=(1e-8, 1.0), n_restarts_optimizer: int = 2, x_scaling=None, random_state: int = 0):
        self.ard = ard
        self.length_scale_bounds = length_scale_bounds
        self.signal_var_bounds = signal_var_bounds
        self.noise_bounds = noise_bounds
        self.n_restarts_optimizer = n_restarts_optimizer
        self.x_scaling = x_scaling
        self.random_state = random_state

    # -- fitting ------------------------------------------------------------------
    def _kernel(self, dof: int):
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        ls_b = _bounds("length_scale_bounds", self.length_scale_bounds)
        sv_b = _bounds("signal_var_bounds", self.signal_var_bounds)
        nz_b = _bounds("noise_bounds", self.noise_bounds)
        ls0 = min(max(1.0, ls_b[0]), ls_b[1])
        sv0 = min(max(1.0, sv_b[0]), sv_b[1])
        nz0 = min(max(1e-2, nz_b[0]), nz_b[1])
        ls = np.full(dof, ls0) if self.ard else ls0
        return ConstantKernel(sv0, sv_b) * Matern(ls, ls_b, nu=1.5) + WhiteKernel(nz0, nz_b)

    def _fit(self, q: np.ndarray, y: np.ndarray) -> None:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor

        if not isinstance(self.random_state, (int, np.integer)) or isinstance(self.random_state, bool):
            raise InputError(f"random_state must be an integer, got {self.random_state!r}")
        nr = self.n_restarts_optimizer
        if not isinstance(nr, (int, np.integer)) or isinstance(nr, bool) or nr < 0:
            raise InputError(f"n_restarts_optimizer must be an integer >= 0, got {nr!r}")
        dof = q.shape[1]
        if self.x_scaling is None:
            off, sc = scaling_from_data(q)
        else:
            try:
                off, sc = (np.asarray(a, dtype=np.float64) for a in self.x_scaling)
            except (TypeError, ValueError):
                raise InputError("x_scaling must be (x_offset, x_scale), each of shape (dof,)") from None
            if off.shape != (dof,) or sc.shape != (dof,):
                raise InputError(f"x_scaling: expected two arrays of shape ({dof},), got {off.shape}, {sc.shape}")
            if not (np.isfinite(off).all() and np.isfinite(sc).all() and np.all(sc > 0)):
                raise InputError("x_scaling: offsets must be finite and scales finite and > 0")
        y_off, y_sc = scaling_from_data(y)
        gp = GaussianProcessRegressor(
            kernel=self._kernel(dof),
            normalize_y=False,  # standardised here, so the spec's y_offset / y_scale are ours
            n_restarts_optimizer=int(nr),
            random_state=int(self.random_state),
            alpha=1e-10,
        )
        xs = (q - off) / sc
        ys = (y - y_off) / y_sc
        from threadpoolctl import threadpool_limits

        # one BLAS thread: the matrices are tiny (tens of points) and SciPy's L-BFGS-B
        # calls BLAS every step; a multi-threaded OpenBLAS makes that 5-8x slower on a
        # busy machine (scipy issues #22438, #23191; botorch does the same, PR #2712)
        with warnings.catch_warnings(), threadpool_limits(1, user_api="blas"):
            # hyper-parameters at a bound (e.g. a joint the residual does not depend
            # on: length scale at its upper bound) are a valid answer, not a failure
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(xs, ys)
        k = gp.kernel_
        self.gp_ = gp
        self.x_offset_ = off.copy()
        self.x_scale_ = sc.copy()
        self.signal_var_ = float(k.k1.k1.constant_value)
        self.length_scale_ = np.broadcast_to(np.asarray(k.k1.k2.length_scale, dtype=np.float64), (dof,)).copy()
        self.noise_var_ = float(k.k2.noise_level)
        self.log_marginal_likelihood_ = float(gp.log_marginal_likelihood_value_)
        self.y_offset_ = y_off
        self.y_scale_ = y_sc

    # -- prediction ---------------------------------------------------------------
    def predict(self, q, return_std: bool = False):
        """Predicted residual, and optionally its standard deviation.

        Parameters
        ----------
        q : array_like, shape (n, dof)
            Joints [rad].
        return_std : bool

        Returns
        -------
        y : ndarray, shape (n, k)
            Residual [m] (columns 3:6, with pose data: [rad]).
        sigma : ndarray, shape (n, 1)
            Only with ``return_std``: latent position std [m] (module notes).
        """
        self._check_fitted()
        q = check_inputs(q, self.n_inputs_)
        xs = (q - self.x_offset_) / self.x_scale_
        if not return_std:
            return self._mean(xs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "predicted variances smaller than 0": clipped
            mean_s, std_s = self.gp_.predict(xs, return_std=True)
        mean = mean_s.reshape(q.shape[0], -1) * self.y_scale_ + self.y_offset_
        # scikit-learn's std (standardised units, the same for every output) includes
        # the white noise; the latent variance is without it
        v = std_s.reshape(q.shape[0], -1)[:, 0] ** 2 - self.noise_var_
        v = np.maximum(v, 0.0)
        sigma = np.sqrt(v * np.sum(self.y_scale_[:3] ** 2))[:, None]
        return mean, sigma

    def _mean(self, xs: np.ndarray) -> np.ndarray:
        return self.gp_.predict(xs).reshape(xs.shape[0], -1) * self.y_scale_ + self.y_offset_

    def _predict(self, q: np.ndarray) -> np.ndarray:  # used by the base class only
        return self._mean((q - self.x_offset_) / self.x_scale_)

    # -- export -------------------------------------------------------------------
    def to_spec(self) -> dict:
        """The numbers the ONNX exporter needs (``notes/interfaces``, GPR).

        Returns
        -------
        dict
            ``kind, x_offset (dof,), x_scale (dof,), length_scale (dof,),
            signal_var, X (m, dof), alpha (m, k), K_inv (m, m), y_offset (k,),
            y_scale (k,)``; float64 arrays.
        """
        self._check_fitted()
        gp = self.gp_
        X = np.array(gp.X_train_, dtype=np.float64)
        alpha = np.array(gp.alpha_, dtype=np.float64).reshape(X.shape[0], -1)
        # K = signal_var * Matern + (noise + jitter) I, inverted from scikit-learn's Cholesky factor
        L = np.asarray(gp.L_, dtype=np.float64)
        Linv = np.linalg.solve(L, np.eye(L.shape[0]))
        K_inv = Linv.T @ Linv
        K_inv = 0.5 * (K_inv + K_inv.T)
        return {
            "kind": "gpr",
            "x_offset": self.x_offset_.copy(),
            "x_scale": self.x_scale_.copy(),
            "length_scale": self.length_scale_.copy(),
            "signal_var": float(self.signal_var_),
            "X": X,
            "alpha": alpha,
            "K_inv": K_inv,
            "y_offset": self.y_offset_.copy(),
            "y_scale": self.y_scale_.copy(),
        }

    def describe(self) -> str:
        """One line: the fitted kernel (standardised units)."""
        self._check_fitted()
        ls = ", ".join(f"{v:.3g}" for v in self.length_scale_)
        return f"{self.signal_var_:.3g} * Matern15(ls=[{ls}]) + White({self.noise_var_:.3g})"


# -- the exported spec, evaluated from its formulas alone --------------------------------

def _arr(spec: dict, key: str, shape: tuple) -> np.ndarray:
    if key not in spec:
        raise InputError(f"GPR spec: missing key '{key}'")
    a = np.asarray(spec[key], dtype=np.float64)
    if a.shape != shape:
        raise InputError(f"GPR spec: '{key}' must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"GPR spec: '{key}' is not finite")
    return a


def _check_spec(spec):
    if not isinstance(spec, dict) or spec.get("kind") != "gpr":
        raise InputError(f"not a GPR spec (kind {spec.get('kind') if isinstance(spec, dict) else None!r})")
    X = np.asarray(spec.get("X", np.zeros((0, 0))), dtype=np.float64)
    alpha = np.asarray(spec.get("alpha", np.zeros((0, 0))), dtype=np.float64)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise InputError(f"GPR spec: 'X' must have shape (m, dof), got {X.shape}")
    if alpha.ndim != 2 or alpha.shape[0] != X.shape[0] or alpha.shape[1] == 0:
        raise InputError(f"GPR spec: 'alpha' must have shape ({X.shape[0]}, k), got {alpha.shape}")
    (m, dof), k = X.shape, alpha.shape[1]
    out = {
        "x_offset": _arr(spec, "x_offset", (dof,)),
        "x_scale": _arr(spec, "x_scale", (dof,)),
        "X": _arr(spec, "X", (m, dof)),
        "alpha": _arr(spec, "alpha", (m, k)),
        "K_inv": _arr(spec, "K_inv", (m, m)),
        "y_offset": _arr(spec, "y_offset", (k,)),
        "y_scale": _arr(spec, "y_scale", (k,)),
    }
    ls = np.asarray(spec.get("length_scale", np.nan), dtype=np.float64)
    if ls.ndim == 0:
        ls = np.full(dof, float(ls))
    if ls.shape != (dof,) or not np.all(np.isfinite(ls)) or np.any(ls <= 0):
        raise InputError(f"GPR spec: 'length_scale' must be positive, shape ({dof},) or scalar")
    out["length_scale"] = ls
    try:
        sv = float(spec["signal_var"])
    except (KeyError, TypeError, ValueError):
        raise InputError("GPR spec: 'signal_var' must be a number") from None
    if not (math.isfinite(sv) and sv > 0):
        raise InputError(f"GPR spec: 'signal_var' must be > 0, got {sv!r}")
    out["signal_var"] = sv
    if np.any(out["x_scale"] == 0):
        raise InputError("GPR spec: 'x_scale' has a zero entry")
    return out


def predict_from_spec(spec: dict, q, return_std: bool = False):
    """Evaluate a GPR spec in pure numpy (the second implementation; what ONNX computes).

    Parameters
    ----------
    spec : dict
        :meth:`GPRResidual.to_spec` output.
    q : array_like, shape (n, dof)
        Joints [rad].
    return_std : bool

    Returns
    -------
    y : ndarray, shape (n, k)
        ``y_s = k(x_s, X) @ alpha``, ``y = y_s * y_scale + y_offset``.
    sigma : ndarray, shape (n, 1)
        Only with ``return_std``: ``sqrt(max(signal_var - k K_inv k, 0) * sum(y_scale[:3]^2))`` [m].
    """
    s = _check_spec(spec)
    q = check_inputs(q, s["x_offset"].shape[0])
    xs = (q - s["x_offset"]) / s["x_scale"]
    Ks = matern15(xs, s["X"], s["length_scale"], s["signal_var"])  # (n, m)
    y = (Ks @ s["alpha"]) * s["y_scale"] + s["y_offset"]
    if not return_std:
        return y
    v = s["signal_var"] - np.einsum("nm,mj,nj->n", Ks, s["K_inv"], Ks)
    v = np.maximum(v, 0.0)
    sigma = np.sqrt(v * np.sum(s["y_scale"][:3] ** 2))[:, None]
    return y, sigma
