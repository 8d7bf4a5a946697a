"""The compensator graphs: unrolled chord-Newton (geometric / GPR / ELM) and the BPNN.

Chord-Newton, exactly the iteration of :func:`trainer.compensation.hybrid_compensate`
(same start, same fixed step count, same damped step)::

    J  = jacobian(model, q)[:rows]        A = J Jᵀ + λ I        X = A⁻¹ J   (rows × dof)
    c₀ = q;   c_{k+1} = c_k + e(c_k)ᵀ X   (= c_k + Jᵀ A⁻¹ e, A symmetric)
    e(c) = [p_des − p(c) − res_p(c);  ½ vee(R_des R(c)ᵀ − ·ᵀ) − res_rot(c)]

How the graph evaluates ``e(c)ᵀ X`` with one MatMul per step: every entry of
``e`` is linear in the entries of ``T(c) D`` (``T`` the model's tool pose,
``D = blockdiag(R_desᵀ, 1)``, identity for position-only) and of the residual:
with ``f = [vec(T(c) D), res(c)]`` (16 + k entries), ``e = f G + [p_des; 0]``
for a constant matrix ``G``; so ``e X = f W + b`` with ``W = G X`` and
``b = p_des X_pos`` computed once per target. ``vec(T D)`` holds the model
position (entries 3, 7, 11; the last row of ``T`` is ``[0 0 0 1]``) and
``S' = R(c) R_desᵀ`` (entries ``4 i + j``), and ``½ vee(R_des Rᵀ − ·ᵀ) =
½ [S'₁₂ − S'₂₁, S'₂₀ − S'₀₂, S'₀₁ − S'₁₀]``.

The first step reuses the FK at ``q`` of the Jacobian and the residual at ``q``
of the forward output ``p``.

BPNN: ``q_cmd = q + Δq(q)``; the forward model inverts the joint map,
``q_m = q − Δq(q_m)`` by fixed-point steps from ``q_m = q`` (``inverse_iter``
of them), ``p = fk_point(nominal, q_m)``. With a geometric stage (a BPNN trained
on the identified geometry, ``BPNNCompensator(target_model=...)``): ``q_g`` = the
chord-Newton command of the identified model (:func:`chord_newton_q_cmd`),
``q_cmd = q_g + Δq(q_g)``, ``p = fk_point(identified, q_m)``.
"""

from __future__ import annotations

import numpy as np

from runtime.robot import RobotModel

from ..compensation import MAX_CORRECTION_RAD
from . import kinematics as kin
from .builder import GraphBuilder
from .residuals import gpr_sigma, mlp, residual_rows
from .solve import solve_spd

__all__ = ["chord_newton_graph", "chord_newton_q_cmd", "bpnn_graph", "error_map"]


def error_map(rows: int, k_res: int) -> np.ndarray:
    """``G`` of the module notes: ``e = [vec(T D), res] @ G + [p_des; 0]``, shape ``(16 + k_res, rows)``."""
    G = np.zeros((16 + k_res, rows))
    for i in range(3):
        G[4 * i + 3, i] = -1.0  # - p(c)
    if rows == 6:
        for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
            G[4 * i + j, 3 + k] = 0.5
            G[4 * j + i, 3 + k] = -0.5
    G[16:, :k_res] = -np.eye(k_res)  # - residual (position, then orientation)
    return G


def _chord_newton(g, *, q3, model, nominal, spec, R_res, n_iter, position_only, damping):
    """The chord-Newton command ``c (N, 1, dof)`` (divergence guard applied) and the pieces reused by the outputs."""
    dof = model.dof
    rows = 3 if position_only else 6
    k_res = 0 if spec is None else (6 if rows == 6 and spec["y_scale"].shape[0] == 6 else 3)

    T_des = kin.forward(g, nominal, q3)
    p_des = kin.position(g, T_des)  # (N, 1, 3)
    T0, frames = kin.forward(g, model, q3, frames=True)

    Jt = kin.jacobian_t(g, model, T0, frames, rows=rows)  # (N, dof, rows)
    J = g.op("Transpose", Jt, perm=[0, 2, 1])
    A = g.op("Add", g.matmul(J, Jt), g.const(damping * np.eye(rows)))
    X = solve_spd(g, A, J, n=rows, k=dof)  # (N, rows, dof) = A⁻¹ J
    W = g.matmul(g.const(error_map(rows, k_res)), X)  # (N, 16 + k_res, dof)
    X_pos = X if rows == 3 else g.slice(X, [1], [0], [3])
    b = g.matmul(p_des, X_pos)  # (N, 1, dof)
    D = None
    if not position_only:
        mask = np.zeros((4, 4))
        mask[:3, :3] = mask[3, 3] = 1.0
        D = g.op("Mul", g.op("Transpose", T_des, perm=[0, 1, 3, 2]), g.const(mask))

    def residual(c3):
        return residual_rows(g, spec, c3, columns=range(k_res), R=R_res)

    res0, K0 = (None, None) if spec is None else residual(q3)
    c, T, res = q3, T0, res0
    for k in range(n_iter):
        if k > 0:
            T = kin.forward(g, model, c)
            res = None if spec is None else residual(c)[0]
        f = g.reshape(T if D is None else g.matmul(T, D), [0, 1, 16])
        if res is not None:
            f = g.op("Concat", f, res, axis=2)
        c = g.op("Add", c, g.op("Add", g.matmul(f, W), b))
    # divergence guard (trainer.compensation.MAX_CORRECTION_RAD): a wild row gets q back;
    # Not(dev <= bound) so that a NaN counts as wild, as in the reference
    dev = g.op("ReduceMax", g.op("Abs", g.op("Sub", c, q3)), axes=[1, 2], keepdims=1)  # (N, 1, 1)
    wild = g.op("Not", g.op("LessOrEqual", dev, g.const(np.array(MAX_CORRECTION_RAD))))
    c = g.op("Where", wild, q3, c)
    return {"c": c, "p_des": p_des, "T0": T0, "res0": res0, "K0": K0, "k_res": k_res}


def chord_newton_q_cmd(
    g: GraphBuilder, *, q: str, model: RobotModel, nominal: RobotModel, n_iter: int, position_only: bool,
    damping: float,
) -> str:
    """The geometric command alone: ``q_cmd (N, dof)`` of the identified ``model`` towards ``fk_tool(nominal, q)``."""
    q3 = g.reshape(q, [0, 1, model.dof])
    parts = _chord_newton(g, q3=q3, model=model, nominal=nominal, spec=None, R_res=None, n_iter=n_iter,
                          position_only=position_only, damping=damping)
    return g.reshape(parts["c"], [0, model.dof])


def chord_newton_graph(
    g: GraphBuilder,
    *,
    q: str,
    model: RobotModel,
    nominal: RobotModel,
    spec: dict | None,
    R_res,
    n_iter: int,
    position_only: bool,
    damping: float,
) -> dict:
    """Outputs ``q_cmd (N, dof)``, ``p (N, 3)``, ``dp (N, 3)`` (and ``sigma (N, 1)`` for GPR).

    ``model`` is the identified model in the frame of ``p`` (the robot base
    frame), ``spec`` a checked GPR / ELM spec or ``None``, ``R_res`` the rotation
    from the spec's frame to that frame (``None``: the same frame).
    """
    dof = model.dof
    q3 = g.reshape(q, [0, 1, dof])
    parts = _chord_newton(g, q3=q3, model=model, nominal=nominal, spec=spec, R_res=R_res, n_iter=n_iter,
                          position_only=position_only, damping=damping)
    res0, k_res = parts["res0"], parts["k_res"]
    out = {"q_cmd": g.reshape(parts["c"], [0, dof])}

    p = kin.position(g, parts["T0"])
    if res0 is not None:
        p = g.op("Add", p, res0 if k_res == 3 else g.slice(res0, [2], [0], [3]))
    out["p"] = g.reshape(p, [0, 3])
    out["dp"] = g.reshape(g.op("Sub", p, parts["p_des"]), [0, 3])
    if spec is not None and spec["kind"] == "gpr":
        out["sigma"] = gpr_sigma(g, spec, parts["K0"])
    return out


def bpnn_graph(g: GraphBuilder, *, q: str, nominal: RobotModel, spec: dict, inverse_iter: int,
               model: RobotModel | None = None, geometric: dict | None = None) -> dict:
    """Outputs ``q_cmd``, ``p``, ``dp = p − fk_point(nominal, q)``.

    Model-free (``geometric=None``): ``q_cmd = q + Δq(q)``, ``p = fk_point(nominal, q_m)``.
    With a geometric stage (``geometric = {"n_iter", "position_only", "damping"}``,
    ``model`` the identified model): ``q_g`` = chord-Newton of ``model`` towards
    ``fk_tool(nominal, q)``, ``q_cmd = q_g + Δq(q_g)``, ``p = fk_point(model, q_m)``.
    In both ``q_m + Δq(q_m) = q`` by ``inverse_iter`` fixed-point steps from ``q_m = q``.
    """
    fk_model = nominal
    dq = mlp(g, spec, q)
    if geometric is None:
        out = {"q_cmd": g.op("Add", q, dq)}
    else:
        fk_model = model
        qg = chord_newton_q_cmd(g, q=q, model=model, nominal=nominal, n_iter=int(geometric["n_iter"]),
                                position_only=bool(geometric["position_only"]), damping=float(geometric["damping"]))
        out = {"q_cmd": g.op("Add", qg, mlp(g, spec, qg))}
    qm = q
    for k in range(inverse_iter):
        qm = g.op("Sub", q, dq if k == 0 else mlp(g, spec, qm))
    p = kin.position(g, kin.forward(g, fk_model, qm))
    p_nom = kin.position(g, kin.forward(g, nominal, q))
    out["p"] = g.reshape(p, [0, 3])
    out["dp"] = g.reshape(g.op("Sub", p, p_nom), [0, 3])
    return out
