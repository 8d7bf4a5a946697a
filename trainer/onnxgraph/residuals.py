"""The residual-model specs (gpr / elm / mlp) as ONNX graph pieces.

Specs must have passed :func:`.specs.check_spec`. The scaling of the spec is
folded into constants (exact algebra, different rounding at the 1e-16 level):

- input scaling ``x_s = (q - x_offset) / x_scale`` into the first linear map
  (or the distance coordinates, with the kernel's ``sqrt(3) / length_scale``
  or the RBF's ``sqrt(gamma)``);
- output unscaling ``y = y_s * y_scale + y_offset``, the choice of output
  columns and a fixed frame rotation ``R`` of each 3-vector block into the
  last linear map (when the last activation is linear, always for GPR / ELM).

Shapes: GPR / ELM take joints ``(N, 1, dof)`` and give rows ``(N, 1, len(columns))``;
the MLP takes ``(N, dof)`` and gives ``(N, k)`` (BPNN: ``Δq``, rad).
"""

from __future__ import annotations

import math

import numpy as np

from .builder import GraphBuilder

__all__ = ["residual_rows", "gpr_sigma", "mlp"]

_SQRT3 = math.sqrt(3.0)
_ACT = {"tanh": "Tanh", "relu": "Relu", "sigmoid": "Sigmoid"}


def _output_map(spec: dict, B: np.ndarray, columns, R) -> tuple[np.ndarray, np.ndarray]:
    """``y = H @ B * y_scale + y_offset``, columns picked, 3-blocks rotated -> ``(H @ B', c')``."""
    cols = list(columns)
    Bs = (B * spec["y_scale"])[:, cols]
    c = spec["y_offset"][cols]
    if R is not None:
        R = np.asarray(R, dtype=np.float64)
        if len(cols) % 3:
            raise ValueError("a rotated residual needs whole 3-vector blocks of columns")
        Bs = np.concatenate([Bs[:, i : i + 3] @ R.T for i in range(0, len(cols), 3)], axis=1)
        c = np.concatenate([c[i : i + 3] @ R.T for i in range(0, len(cols), 3)])
    return Bs, c


def _scaled_distance2(g: GraphBuilder, c3: str, a: np.ndarray, B: np.ndarray) -> str:
    """``sum_j (c_j a_j - B_ij)^2`` per centre ``i``: ``(N, 1, dof) -> (N, m)``.

    ``a`` is ``(dof,)`` (one scaling for all centres) or ``(m, dof)``.
    """
    d = g.op("Sub", g.op("Mul", c3, g.const(a)), g.const(B))  # (N, m, dof)
    return g.op("ReduceSumSquare", d, axes=[2], keepdims=0)


def gpr_kernel(g: GraphBuilder, spec: dict, c3: str) -> str:
    """``k(x_s, X) / signal_var = (1 + sqrt3 r) exp(-sqrt3 r)``, shape ``(N, m)``."""
    w = _SQRT3 / (spec["x_scale"] * spec["length_scale"])
    B = _SQRT3 * (spec["X"] / spec["length_scale"] + spec["x_offset"] / (spec["x_scale"] * spec["length_scale"]))
    t = g.op("Sqrt", _scaled_distance2(g, c3, w, B))  # sqrt(3) r
    return g.op("Mul", g.op("Add", t, g.const(1.0)), g.op("Exp", g.op("Neg", t)))


def _elm_hidden(g: GraphBuilder, spec: dict, c3: str) -> tuple[str, bool]:
    """Hidden layer; returns ``(H, is_rows)``: ``(N, 1, h)`` for sigmoid, ``(N, h)`` for rbf."""
    off, sc = spec["x_offset"], spec["x_scale"]
    if spec["activation"] == "sigmoid":
        W = spec["W"] / sc[:, None]
        b = spec["b"] - (off / sc) @ spec["W"]
        return g.op("Sigmoid", g.op("Add", g.matmul(c3, g.const(W)), g.const(b))), True
    rg = np.sqrt(spec["gamma"])[:, None]  # (h, 1)
    A = rg / sc  # (h, dof)
    B = rg * (spec["centers"] + off / sc)
    return g.op("Exp", g.op("Neg", _scaled_distance2(g, c3, A, B))), False


def residual_rows(g: GraphBuilder, spec: dict, c3: str, *, columns, R=None):
    """A GPR or ELM residual at joints ``c3`` ``(N, 1, dof)`` -> ``(N, 1, len(columns))``.

    Returns ``(rows, extra)``: ``extra`` is the GPR kernel row ``(N, m)`` (for
    :func:`gpr_sigma`), else ``None``.
    """
    if spec["kind"] == "gpr":
        K = gpr_kernel(g, spec, c3)
        Bs, c = _output_map(spec, spec["signal_var"] * spec["alpha"], columns, R)
        y = g.op("Add", g.matmul(K, g.const(Bs)), g.const(c))
        return g.reshape(y, [0, 1, len(Bs[0])]), K
    if spec["kind"] == "elm":
        H, is_rows = _elm_hidden(g, spec, c3)
        Bs, c = _output_map(spec, spec["beta"], columns, R)
        y = g.op("Add", g.matmul(H, g.const(Bs)), g.const(c))
        return (y if is_rows else g.reshape(y, [0, 1, len(Bs[0])])), None
    raise ValueError(f"not a residual spec: {spec['kind']!r}")


def gpr_sigma(g: GraphBuilder, spec: dict, K: str) -> str:
    """``sigma = sqrt(max(signal_var - k K_inv k, 0) * sum(y_scale[:3]^2))`` [m], ``(N, 1)``.

    ``K`` is the kernel row of :func:`gpr_kernel` (without ``signal_var``).
    """
    sv = spec["signal_var"]
    y2 = float(np.sum(spec["y_scale"][:3] ** 2))
    Q = (sv * sv * y2) * spec["K_inv"]
    quad = g.op("ReduceSum", g.op("Mul", g.matmul(K, g.const(Q)), K), g.ints([1]), keepdims=1)
    return g.op("Sqrt", g.op("Relu", g.op("Sub", g.const(sv * y2), quad)))


def mlp(g: GraphBuilder, spec: dict, x: str) -> str:
    """The MLP of an ``mlp`` spec: ``(N, dof) -> (N, k)``, unscaled outputs (Gemm per layer)."""
    layers = spec["layers"]
    off, sc = spec["x_offset"], spec["x_scale"]
    h = x
    for i, layer in enumerate(layers):
        W, b, act = layer["W"], layer["b"], layer["activation"]
        if i == 0:
            W, b = W / sc[:, None], b - (off / sc) @ W
        last = i == len(layers) - 1
        if last and act == "linear":
            W, b = W * spec["y_scale"], b * spec["y_scale"] + spec["y_offset"]
        h = g.op("Gemm", h, g.const(W), g.const(b))
        if act != "linear":
            h = g.op(_ACT[act], h)
        if last and act != "linear":
            h = g.op("Add", g.op("Mul", h, g.const(spec["y_scale"])), g.const(spec["y_offset"]))
    return h
