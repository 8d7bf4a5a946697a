"""Common base of the residual estimators (GPR, ELM) and their input checks.

A residual estimator learns what the geometric model leaves:

    y(q) = p_true(q) - p_model(q)            [m]    (k = 3)
    y(q) = [dp; drot]                        [m, rad] (k = 6, pose data)

where ``p_model`` is the identified geometric model (``Calibration.world_model()``)
or the nominal model for model-free use. The hybrid model position is
``p_model(q) + predict(q)[:, :3]``.

Estimators are scikit-learn style: hyper-parameters in ``__init__``, learned
state in attributes ending in ``_`` set by :meth:`fit`, ``random_state`` for
reproducibility. :meth:`to_spec` returns the plain numbers the ONNX exporter
needs (``docs`` in ``/trainer/export.py``).
"""

from __future__ import annotations

import numpy as np

from runtime.errors import InputError

__all__ = ["NotFittedError", "ResidualEstimator", "check_inputs", "check_targets", "scaling_from_data"]


class NotFittedError(InputError):
    """``predict`` / ``to_spec`` called on an estimator that was never fitted."""


def check_inputs(q, n_inputs: int | None = None, name: str = "q") -> np.ndarray:
    """Validate a joint array: float64 ``(n, dof)``, finite, width ``n_inputs`` when given.

    A single configuration ``(dof,)`` is promoted to ``(1, dof)``.

    Raises
    ------
    InputError
        Wrong rank, wrong width, empty, or non-finite values (naming the first bad row).
    """
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a numeric array ({exc})") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise InputError(f"{name}: expected shape (n, dof), got {a.shape}")
    if a.shape[0] == 0:
        raise InputError(f"{name}: no rows")
    if n_inputs is not None and a.shape[1] != n_inputs:
        raise InputError(f"{name}: expected {n_inputs} columns (one per joint), got {a.shape[1]}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: row {int(np.flatnonzero(bad)[0])} is not finite")
    return a


def check_targets(y, n_rows: int, name: str = "y") -> np.ndarray:
    """Validate residual targets: float64 ``(n_rows, k)`` with k in (3, 6), finite."""
    try:
        a = np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a numeric array ({exc})") from None
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != n_rows:
        raise InputError(f"{name}: expected {n_rows} rows, got shape {a.shape}")
    if a.shape[1] not in (1, 3, 6):
        raise InputError(f"{name}: expected 3 (position) or 6 (position + orientation) columns, got {a.shape[1]}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: row {int(np.flatnonzero(bad)[0])} is not finite")
    return a


class ResidualEstimator:
    """Base class: input checks, fitted-state checks, the spec contract.

    Subclasses implement ``_fit(q, y)``, ``_predict(q)`` and ``to_spec()``;
    ``n_inputs_`` / ``n_outputs_`` are set here.
    """

    kind = "residual"

    # -- public API ---------------------------------------------------------
    def fit(self, q, y):
        """Fit on joints ``q`` (n, dof) [rad] and residuals ``y`` (n, k) [m, rad]."""
        qa = check_inputs(q)
        ya = check_targets(y, qa.shape[0])
        self._fit(qa, ya)
        self.n_inputs_ = qa.shape[1]
        self.n_outputs_ = ya.shape[1]
        return self

    def predict(self, q) -> np.ndarray:
        """Predicted residual ``(n, k)`` at joints ``q`` (n, dof) [rad]."""
        self._check_fitted()
        return self._predict(check_inputs(q, self.n_inputs_))

    @property
    def n_inputs(self) -> int | None:
        return getattr(self, "n_inputs_", None)

    @property
    def n_outputs(self) -> int | None:
        return getattr(self, "n_outputs_", None)

    def is_fitted(self) -> bool:
        return hasattr(self, "n_inputs_")

    def to_spec(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- for subclasses -----------------------------------------------------
    def _check_fitted(self) -> None:
        if not self.is_fitted():
            raise NotFittedError(f"{type(self).__name__} is not fitted yet: call fit() first")

    def _fit(self, q: np.ndarray, y: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _predict(self, q: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


def scaling_from_data(x: np.ndarray, *, to_unit_range: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per-column ``(offset, scale)`` so that ``(x - offset) / scale`` is standardised.

    ``to_unit_range=True`` maps the data range to [-1, 1] instead (centre / half range).
    A constant column gets scale 1 (never a division by zero).
    """
    x = np.asarray(x, dtype=float)
    if to_unit_range:
        lo, hi = x.min(axis=0), x.max(axis=0)
        off, sc = 0.5 * (lo + hi), 0.5 * (hi - lo)
    else:
        off, sc = x.mean(axis=0), x.std(axis=0)
    sc = np.where(sc > 1e-12 * np.maximum(1.0, np.abs(off)), sc, 1.0)
    return off, sc
