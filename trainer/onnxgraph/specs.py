"""Validation of the residual-model specs the exporter consumes (``to_spec()`` dictionaries).

The keys and formulas are those of the interfaces note (issue 3):

- ``gpr``: ``x_offset, x_scale (dof,)``, ``length_scale`` (dof,) or scalar,
  ``signal_var``, ``X (m, dof)`` scaled training inputs, ``alpha (m, k)``,
  ``K_inv (m, m)``, ``y_offset, y_scale (k,)``; Matérn 1.5 kernel.
- ``elm``: ``x_offset, x_scale``, ``activation`` ``sigmoid`` (``W (dof, h)``,
  ``b (h,)``) or ``rbf`` (``centers (h, dof)``, ``gamma (h,)``),
  ``beta (h, k)``, ``y_offset, y_scale``.
- ``mlp``: ``x_offset, x_scale``, ``layers`` ``[{"W" (in, out), "b" (out,),
  "activation": tanh|relu|sigmoid|linear}, ...]``, ``y_offset, y_scale``.

Inputs are scaled ``x_s = (q - x_offset) / x_scale``, outputs unscaled
``y = y_s * y_scale + y_offset``. Unknown keys are ignored. An ``mlp`` spec may
carry ``geometric_stage`` ``{"n_iter", "position_only"[, "damping"]}``
(``BPNNCompensator(target_model=...)``): checked and kept.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.errors import InputError

__all__ = ["check_spec", "SPEC_KINDS", "MLP_ACTIVATIONS", "ELM_ACTIVATIONS"]

SPEC_KINDS = ("gpr", "elm", "mlp")
MLP_ACTIVATIONS = ("tanh", "relu", "sigmoid", "linear")
ELM_ACTIVATIONS = ("sigmoid", "rbf")


def _array(spec: dict, key: str, shape: tuple, where: str, *, positive=False, nonneg=False) -> np.ndarray:
    if key not in spec:
        raise InputError(f"{where}: missing key '{key}'")
    try:
        a = np.array(spec[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: '{key}' must be an array of numbers") from None
    if a.shape != shape:
        raise InputError(f"{where}: '{key}' must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: '{key}' has non-finite values")
    if positive and np.any(a <= 0):
        raise InputError(f"{where}: '{key}' must be > 0")
    if nonneg and np.any(a < 0):
        raise InputError(f"{where}: '{key}' must be >= 0")
    return a


def _width(spec: dict, key: str, where: str, axis: int = 0) -> int:
    a = np.asarray(spec.get(key, np.zeros((0, 0))))
    if a.ndim < axis + 1 or a.shape[axis] == 0:
        raise InputError(f"{where}: '{key}' is missing or empty")
    return int(a.shape[axis])


def check_spec(spec, *, dof: int, n_outputs=None, where: str = "residual_spec") -> dict:
    """Validate a spec and return it with float64 arrays (a new dict).

    Parameters
    ----------
    spec : dict
        A ``to_spec()`` dictionary.
    dof : int
        The robot's joint count (the spec's input width).
    n_outputs : collection of int, optional
        Allowed output widths ``k`` (e.g. ``(3, 6)`` for a position residual).
    where : str
        Prefix of error messages.

    Raises
    ------
    InputError
        Naming the key and what is wrong.
    """
    if not isinstance(spec, dict):
        raise InputError(f"{where}: expected a dict from to_spec(), got {type(spec).__name__}")
    kind = spec.get("kind")
    if kind not in SPEC_KINDS:
        raise InputError(f"{where}: 'kind' must be one of {SPEC_KINDS}, got {kind!r}")
    where = f"{where} ({kind})"
    geo = None
    if "geometric_stage" in spec:
        # BPNNCompensator(target_model=...): the command is q_g + dq(q_g), q_g the
        # chord-Newton geometric compensation on the identified model
        geo = _geometric_stage(spec["geometric_stage"], kind, where)
    out = {"kind": kind}
    out["x_offset"] = _array(spec, "x_offset", (dof,), where)
    out["x_scale"] = _array(spec, "x_scale", (dof,), where, positive=True)
    if kind == "gpr":
        m = _width(spec, "X", where)
        k = _width(spec, "alpha", where, axis=1)
        out["X"] = _array(spec, "X", (m, dof), where)
        out["alpha"] = _array(spec, "alpha", (m, k), where)
        out["K_inv"] = _array(spec, "K_inv", (m, m), where)
        ls = np.asarray(spec.get("length_scale", np.nan), dtype=np.float64)
        out["length_scale"] = _array({"length_scale": np.broadcast_to(ls, (dof,)) if ls.ndim == 0 else ls},
                                     "length_scale", (dof,), where, positive=True)
        sv = spec.get("signal_var")
        if isinstance(sv, bool) or not isinstance(sv, (int, float, np.floating, np.integer)) or not math.isfinite(sv) or sv <= 0:
            raise InputError(f"{where}: 'signal_var' must be a number > 0, got {sv!r}")
        out["signal_var"] = float(sv)
    elif kind == "elm":
        act = spec.get("activation")
        if act not in ELM_ACTIVATIONS:
            raise InputError(f"{where}: 'activation' must be one of {ELM_ACTIVATIONS}, got {act!r}")
        out["activation"] = act
        h = _width(spec, "beta", where)
        k = _width(spec, "beta", where, axis=1)
        if act == "sigmoid":
            out["W"] = _array(spec, "W", (dof, h), where)
            out["b"] = _array(spec, "b", (h,), where)
        else:
            out["centers"] = _array(spec, "centers", (h, dof), where)
            out["gamma"] = _array(spec, "gamma", (h,), where, nonneg=True)
        out["beta"] = _array(spec, "beta", (h, k), where)
    else:
        layers = spec.get("layers")
        if not isinstance(layers, (list, tuple)) or not layers:
            raise InputError(f"{where}: 'layers' must be a non-empty list of {{W, b, activation}}")
        checked, width = [], dof
        for i, layer in enumerate(layers):
            lw = f"{where} layers[{i}]"
            if not isinstance(layer, dict):
                raise InputError(f"{lw}: expected a dict with W, b, activation")
            act = layer.get("activation")
            if act not in MLP_ACTIVATIONS:
                raise InputError(f"{lw}: 'activation' must be one of {MLP_ACTIVATIONS}, got {act!r}")
            n_out = _width(layer, "W", lw, axis=1)
            checked.append({"W": _array(layer, "W", (width, n_out), lw), "b": _array(layer, "b", (n_out,), lw),
                            "activation": act})
            width = n_out
        out["layers"] = checked
        k = width
    out["y_offset"] = _array(spec, "y_offset", (k,), where)
    out["y_scale"] = _array(spec, "y_scale", (k,), where)
    if n_outputs is not None and k not in n_outputs:
        raise InputError(f"{where}: has {k} outputs, expected {' or '.join(map(str, n_outputs))}")
    if geo is not None:
        out["geometric_stage"] = geo
    return out


def _geometric_stage(stage, kind: str, where: str) -> dict:
    """``{"n_iter": int 0..100, "position_only": bool, "damping": float >= 0}`` of a BPNN's geometric stage.

    ``damping`` is optional (default: that of :func:`trainer.compensation.hybrid_compensate`,
    which ``BPNNCompensator.geometric_stage`` calls with its default).
    """
    w = f"{where} 'geometric_stage'"
    if kind != "mlp":
        raise InputError(f"{w}: only an 'mlp' (BPNN) spec can have a geometric stage")
    if not isinstance(stage, dict):
        raise InputError(f"{w}: expected a dict with 'n_iter' and 'position_only', got {type(stage).__name__}")
    n = stage.get("n_iter")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= 100:
        raise InputError(f"{w}: 'n_iter' must be an integer in 0..100, got {n!r}")
    po = stage.get("position_only")
    if not isinstance(po, (bool, np.bool_)):
        raise InputError(f"{w}: 'position_only' must be true or false, got {po!r}")
    from ..compensation import DEFAULT_DAMPING

    d = stage.get("damping", DEFAULT_DAMPING)
    if isinstance(d, bool) or not isinstance(d, (int, float, np.floating, np.integer)) or not math.isfinite(d) or d < 0:
        raise InputError(f"{w}: 'damping' must be a finite number >= 0, got {d!r}")
    return {"n_iter": int(n), "position_only": bool(po), "damping": float(d)}

