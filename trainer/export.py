"""Export the compensator as ONE self-contained ONNX file (CONTRACT, "Compensator model").

Model kinds and what their graph computes (all float64, input ``q`` ``[N, dof]`` rad,
``N`` dynamic; opset :data:`~trainer.onnxgraph.builder.OPSET`, no external data):

============  =====================================================================
kind          graph
============  =====================================================================
geometric     ``q_cmd``: chord-Newton on the identified model, ``n_iter`` steps
              unrolled (:func:`trainer.compensation.hybrid_compensate`, same
              algorithm); ``p = fk_point(model, q)``; ``dp``.
gpr / elm     as geometric, the model being identified model + residual (the
              residual's position added to the model position inside every
              step); ``p = fk_point(model, q) + res(q)``; ``dp``; ``sigma`` (gpr).
bpnn          ``q_cmd = q + Δq(q)`` (the ``mlp`` spec); ``p = fk_point(nominal, q_m)``
              with ``q_m + Δq(q_m) = q`` solved by ``inverse_iter`` unrolled
              fixed-point steps ``q_m ← q − Δq(q_m)`` from ``q_m = q``; ``dp``.
              With a ``geometric_stage`` in the spec (BPNN trained on the
              identified geometry; needs ``calibration`` or ``model``):
              ``q_g`` = chord-Newton on the identified model (the stage's
              ``n_iter`` / ``position_only`` / ``damping``), ``q_cmd = q_g +
              Δq(q_g)``; ``p = fk_point(identified, q_m)``.
============  =====================================================================

Outputs: ``q_cmd`` ``[N, dof]`` rad; ``p`` ``[N, 3]`` m, the position the robot
reaches when commanded ``q`` (calibrated forward model), in the robot base
frame (the frame of ``calibration.robot``, i.e. of the nominal model's world);
``dp`` ``[N, 3]`` m, ``p(q) − fk_point(nominal, q)``: the predicted position error
of the *uncorrected* target (where the robot goes minus where the program
wanted it); ``sigma`` ``[N, 1]`` m (gpr): latent std of the position residual at
``q``, ``sqrt(max(signal_var − k K_inv k, 0) · Σ_{k<3} y_scale_k²)``.

Frames. The residual ``y = p_true − p_model`` is learned in the frame of
``Calibration.world_model()`` (the tracker frame for ``frame = tracker``
calibrations). The graph works in the robot base frame: it rotates the
residual by the constant rotation of ``T_base_tracker`` (folded into the
last linear map) and stores ``T_tracker_base`` in ``edgecomp.tracker`` so
that ``p_tracker = T_tracker_base @ [p; 1]`` (``edgecomp predict --frame tracker``).
Compensation uses the calibrated robot in that base frame against the
nominal model's desired pose ``fk_tool(nominal, q)``.

Metadata (``metadata_props``, all values strings) — the contract with
``runtime/compensator.py``:

=========================  ===========================================================
key                        value
=========================  ===========================================================
``edgecomp.format``        ``"1"`` (integer version of this layout)
``edgecomp.robot``         name of the nominal robot the user configures
``edgecomp.robot_sha256``  ``RobotModel.sha256()`` of that NOMINAL robot
``edgecomp.kind``          ``geometric`` | ``gpr`` | ``elm`` | ``bpnn``
``edgecomp.created``       ISO 8601 UTC, ``2026-12-12T15:30:00Z``
``edgecomp.dof``           joint count (the width of ``q``)
``edgecomp.outputs``       JSON list of the graph's output names, e.g. ``["q_cmd", "p", "dp", "sigma"]``
``edgecomp.n_iter``        chord-Newton steps unrolled for ``q_cmd`` (bpnn: those of the
                           geometric stage, ``0`` without one)
``edgecomp.inverse_iter``  bpnn only: fixed-point steps of the joint-map inverse in ``p``
``edgecomp.geometric_stage`` bpnn only: JSON ``{"n_iter", "position_only", "damping"}`` or ``null``
``edgecomp.position_only`` ``true`` | ``false``: rows of the compensation error (not bpnn)
``edgecomp.damping``       λ of ``J Jᵀ + λ I`` [m²/rad²] (not bpnn)
``edgecomp.max_correction_rad`` divergence guard: a row whose command moved further returns q (not bpnn)
``edgecomp.residual``      JSON ``{"kind", "n_outputs", "size"}`` of the residual spec, or ``null``
``edgecomp.tracker``       JSON 4×4 ``T_tracker_base`` (m) — only when the calibration has one
``edgecomp.metrics``       JSON object: ``holdout`` (as given to the exporter, CONTRACT form
                           ``{"nominal": {...}, "geometric": {...}, "hybrid": {...}}`` or
                           ``null``), ``convergence`` (of the unrolled iterations on the
                           region sample), ``parity`` (ONNX vs Python reference at export)
``edgecomp.selftest``      JSON ``{"q": [[rad...]...], "outputs": {"q_cmd": [...], "p": [...],
                           ...}, "atol": {name: tol}, "rtol": 0.0}``: inputs with the Python
                           reference's outputs, checked by the runtime at load
=========================  ===========================================================

The exporter refuses to write a file whose graph disagrees with the Python
reference (:func:`reference_outputs`) by more than :data:`PARITY_ATOL` on the
self-test vectors or on the converged part of the region sample.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from runtime.errors import InputError, ModelError
from runtime.fileio import atomic_write_bytes, check_output
from runtime.kinematics import check_q, fk_point
from runtime.robot import RobotModel
from runtime.transforms import invert_T

from .compensation import DEFAULT_DAMPING, DEFAULT_N_ITER, MAX_CORRECTION_RAD, hybrid_compensate
from .onnxgraph.builder import OPSET, GraphBuilder
from .onnxgraph.compensation import bpnn_graph, chord_newton_graph
from .onnxgraph.specs import check_spec

__all__ = [
    "KINDS",
    "FORMAT",
    "PARITY_ATOL",
    "ExportInfo",
    "build_compensator",
    "export_compensator",
    "reference_outputs",
    "choose_n_iter",
    "choose_inverse_iter",
    "OPSET",
]

KINDS = ("geometric", "gpr", "elm", "bpnn")
FORMAT = 1
#: Parity bound of the graph against the Python reference (rad for q_cmd, m for p, dp, sigma).
PARITY_ATOL = {"q_cmd": 1e-9, "p": 1e-9, "dp": 1e-9, "sigma": 1e-9}
_SPEC_KIND = {"gpr": "gpr", "elm": "elm", "bpnn": "mlp"}
_MAX_N_ITER = 8
_MAX_INVERSE_ITER = 10
#: choose_n_iter: converged fraction allowed below that of 8 steps.
_N_ITER_SLACK = 1e-3
_TOL_POS_M = 1e-6
#: Fixed-point residual |q_m + Δq(q_m) − q| [rad] at which the BPNN inverse counts as converged.
_TOL_INVERSE_RAD = 1e-10
#: Refuse a BPNN whose inverse joint map is off by more than this after the fixed-point steps [rad].
_MAX_INVERSE_RESIDUAL_RAD = 1e-6
_N_SELFTEST = 5


@dataclass(frozen=True)
class ExportInfo:
    """What :func:`export_compensator` wrote.

    Attributes
    ----------
    path : Path or None
    kind : str
    n_nodes : int
        Nodes of the graph (onnxruntime costs ~0.3 µs per node per call).
    size_bytes : int
    outputs : tuple of str
    n_iter, inverse_iter : int
    op_counts : dict of str to int
    metadata : dict of str to str
    """

    path: Path | None
    kind: str
    n_nodes: int
    size_bytes: int
    outputs: tuple
    n_iter: int
    inverse_iter: int
    op_counts: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)


# -- what the graph is built from --------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Setup:
    kind: str
    nominal: RobotModel
    model: RobotModel  # identified model, frame of p (nominal for bpnn)
    spec: dict | None
    R_res: np.ndarray | None  # rotation: spec frame -> frame of p
    T_tracker_base: np.ndarray | None
    position_only: bool
    damping: float
    geo: dict | None = None  # bpnn: the geometric stage {"n_iter", "position_only", "damping"} or None


def _setup(kind, *, nominal, calibration, model, residual_spec, position_only, damping) -> _Setup:
    if kind not in KINDS:
        raise InputError(f"model kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if not isinstance(nominal, RobotModel):
        raise InputError(f"nominal must be a RobotModel, got {type(nominal).__name__}")
    if calibration is not None and model is not None:
        raise InputError("give either calibration= or model=, not both")
    if not (isinstance(damping, (int, float)) and math.isfinite(damping) and damping >= 0):
        raise InputError(f"damping must be a finite number >= 0, got {damping!r}")
    T_tb = None
    R_res = None
    if calibration is not None:
        if calibration.nominal.sha256() != nominal.sha256():
            raise InputError(
                f"the calibration was identified for robot {calibration.nominal.name!r} "
                f"(sha256 {calibration.nominal.sha256()[:12]}...), not for the configured "
                f"{nominal.name!r} (sha256 {nominal.sha256()[:12]}...)"
            )
        base = calibration.robot
        if calibration.T_tracker_base is not None:
            # p is in the frame of calibration.robot (its T_world_base, the nominal's world);
            # the data (and the residual) are in the tracker frame.
            T_tb = np.asarray(calibration.T_tracker_base) @ invert_T(base.T_world_base)
            R_res = T_tb[:3, :3].T
    elif model is not None:
        if not isinstance(model, RobotModel):
            raise InputError(f"model must be a RobotModel, got {type(model).__name__}")
        base = model
    else:
        base = nominal
    if base.dof != nominal.dof:
        raise InputError(f"the model has {base.dof} joints, the nominal robot {nominal.name!r} has {nominal.dof}")
    spec = None
    if kind == "geometric":
        if residual_spec is not None:
            raise InputError("a geometric model takes no residual_spec (use kind 'gpr' or 'elm')")
    else:
        if residual_spec is None:
            raise InputError(f"kind {kind!r} needs residual_spec (the estimator's to_spec())")
        if not isinstance(residual_spec, dict) or residual_spec.get("kind") != _SPEC_KIND[kind]:
            got = residual_spec.get("kind") if isinstance(residual_spec, dict) else type(residual_spec).__name__
            raise InputError(f"kind {kind!r} needs a {_SPEC_KIND[kind]!r} residual_spec, got {got!r}")
        widths = (nominal.dof,) if kind == "bpnn" else (3, 6)
        spec = check_spec(residual_spec, dof=nominal.dof, n_outputs=widths)
    geo = None
    if kind == "bpnn":
        geo = spec.pop("geometric_stage", None)
        if geo is None:
            base = nominal
        elif calibration is None and model is None:
            raise InputError(
                "residual_spec (mlp): the BPNN was trained on the identified geometry (it has a 'geometric_stage', "
                "BPNNCompensator(target_model=...)); give calibration= or model= (the identified model it was "
                "trained on), or its command q_g + Δq(q_g) cannot be built"
            )
    return _Setup(kind, nominal, base, spec, R_res, T_tb, bool(position_only), float(damping), geo)


# -- the Python reference -------------------------------------------------------------------


def _predict_spec(spec: dict, q: np.ndarray, *, return_std: bool = False):
    """The estimators' own numpy evaluation of a spec (``predict_from_spec``)."""
    kind = spec["kind"]
    if kind == "gpr":
        from .gpr import predict_from_spec

        return predict_from_spec(spec, q, return_std=return_std)
    if kind == "elm":
        from .elm import predict_from_spec
    else:
        try:
            from .bpnn import predict_from_spec
        except ImportError:  # the same "mlp" spec, evaluated by the IMU runtime's numpy forward pass
            from runtime.imu import predict_mlp_spec as predict_from_spec
    return predict_from_spec(spec, q)


def _rotated(y: np.ndarray, R) -> np.ndarray:
    if R is None:
        return y
    return np.concatenate([y[:, i : i + 3] @ R.T for i in range(0, y.shape[1], 3)], axis=1)


def _residual_fn(s: _Setup):
    if s.spec is None:
        return None
    return lambda c: _rotated(np.asarray(_predict_spec(s.spec, c), dtype=np.float64), s.R_res)


def _reference(s: _Setup, q: np.ndarray, n_iter: int, inverse_iter: int) -> tuple[dict, dict]:
    """Reference outputs plus diagnostics (``pos_err_m`` / ``converged`` or ``inverse_residual_rad``)."""
    out = {}
    p_nom = fk_point(s.nominal, q)
    if s.kind == "bpnn":
        dq = np.asarray(_predict_spec(s.spec, q), dtype=np.float64)
        diag = {}
        if s.geo is None:
            out["q_cmd"] = q + dq
        else:  # BPNNCompensator.command with target_model: q_g + Δq(q_g)
            geo = hybrid_compensate(s.model, q, target_model=s.nominal, n_iter=s.geo["n_iter"],
                                    position_only=s.geo["position_only"], damping=s.geo["damping"],
                                    tol_pos_m=_TOL_POS_M)
            out["q_cmd"] = geo.q_cmd + np.asarray(_predict_spec(s.spec, geo.q_cmd), dtype=np.float64)
            diag.update(pos_err_m=geo.pos_err_m, converged=geo.converged)
        qm = q.copy()
        for k in range(inverse_iter):
            qm = q - (dq if k == 0 else _predict_spec(s.spec, qm))
        out["p"] = fk_point(s.model, qm)  # the nominal model for a model-free BPNN
        out["dp"] = out["p"] - p_nom
        diag["inverse_residual_rad"] = np.max(np.abs(qm + _predict_spec(s.spec, qm) - q), axis=1)
        return out, diag
    resid = _residual_fn(s)
    res = hybrid_compensate(
        s.model, q, target_model=s.nominal, residual=resid, n_iter=n_iter,
        position_only=s.position_only, damping=s.damping, tol_pos_m=_TOL_POS_M,
    )
    out["q_cmd"] = res.q_cmd
    p = fk_point(s.model, q)
    if resid is not None:
        p = p + resid(q)[:, :3]
    out["p"] = p
    out["dp"] = p - p_nom
    if s.kind == "gpr":
        out["sigma"] = np.asarray(_predict_spec(s.spec, q, return_std=True)[1], dtype=np.float64).reshape(-1, 1)
    return out, {"pos_err_m": res.pos_err_m, "rot_err_rad": res.rot_err_rad, "converged": res.converged}


def reference_outputs(
    kind: str,
    q,
    *,
    nominal: RobotModel,
    calibration=None,
    model: RobotModel | None = None,
    residual_spec: dict | None = None,
    n_iter: int = DEFAULT_N_ITER,
    inverse_iter: int = DEFAULT_N_ITER,
    position_only: bool = True,
    damping: float = DEFAULT_DAMPING,
) -> dict:
    """What the exported graph computes, in numpy (the parity reference).

    ``q_cmd`` from :func:`trainer.compensation.hybrid_compensate` (geometric /
    gpr / elm), the residuals from the estimators' ``predict_from_spec``.
    Arguments as :func:`export_compensator`.

    Parameters
    ----------
    q : array_like, shape (n, dof)
        Nominal joint targets [rad].

    Returns
    -------
    dict
        ``q_cmd (n, dof)`` rad, ``p (n, 3)`` m, ``dp (n, 3)`` m, ``sigma (n, 1)`` m (gpr).
    """
    s = _setup(kind, nominal=nominal, calibration=calibration, model=model, residual_spec=residual_spec,
               position_only=position_only, damping=damping)
    q = check_q(nominal, q)
    return _reference(s, q, _check_iter("n_iter", n_iter, 100), _check_iter("inverse_iter", inverse_iter, 100))[0]


def _check_iter(name, v, hi) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= hi:
        raise InputError(f"{name} must be an integer in 0..{hi}, got {v!r}")
    return int(v)


# -- iteration counts -----------------------------------------------------------------------


def _region(s: _Setup, region_q, n: int, seed: int) -> np.ndarray:
    if region_q is not None:
        q = check_q(s.nominal, region_q)
        if not np.all(np.isfinite(q)):
            raise InputError("region_q has non-finite values")
        return q
    lo, hi = s.nominal.limits[:, 0], s.nominal.limits[:, 1]
    return np.random.default_rng(seed).uniform(lo, hi, (n, s.nominal.dof))


def choose_n_iter(s: _Setup, q: np.ndarray) -> tuple[int, dict]:
    """Fewest chord-Newton steps that converge (< 1 µm) on the region about as often as 8 steps.

    "About": the converged fraction of ``q`` may fall short of 8 steps' by at
    most 0.1 % (one configuration in a thousand; the stragglers sit next to
    a singularity or the reach boundary, where the chord iteration contracts
    slowly or not at all, and would otherwise decide the graph's size).

    Returns ``(n_iter, fractions)``: the converged fraction for each step count
    tried (8, then 1, 2, ... up to the answer).
    """
    def fraction(n):
        return float(np.mean(_reference(s, q, n, 0)[1]["converged"]))

    fr = {_MAX_N_ITER: fraction(_MAX_N_ITER)}
    need = fr[_MAX_N_ITER] - _N_ITER_SLACK
    for n in range(1, _MAX_N_ITER):
        fr[n] = fraction(n)
        if fr[n] >= need:
            return n, dict(sorted(fr.items()))
    return _MAX_N_ITER, dict(sorted(fr.items()))


def choose_inverse_iter(s: _Setup, q: np.ndarray) -> int:
    """Fewest fixed-point steps with residual ≤ 1e-10 rad on all of ``q`` (at most 10)."""
    for k in range(1, _MAX_INVERSE_ITER + 1):
        _, d = _reference(s, q, 0, k)
        if np.max(d["inverse_residual_rad"]) <= _TOL_INVERSE_RAD:
            return k
    return _MAX_INVERSE_ITER


def _quantiles(x: np.ndarray, scale: float, unit: str) -> dict:
    x = np.asarray(x, dtype=np.float64) * scale
    return {f"p50_{unit}": float(np.percentile(x, 50)), f"p99_{unit}": float(np.percentile(x, 99)),
            f"max_{unit}": float(np.max(x))}


# -- building and writing -------------------------------------------------------------------


def _graph(s: _Setup, n_iter: int, inverse_iter: int):
    g = GraphBuilder(f"edgecomp_{s.kind}")
    if s.kind == "bpnn":
        outs = bpnn_graph(g, q="q", nominal=s.nominal, spec=s.spec, inverse_iter=inverse_iter, model=s.model,
                          geometric=s.geo)
    else:
        outs = chord_newton_graph(g, q="q", model=s.model, nominal=s.nominal, spec=s.spec, R_res=s.R_res,
                                  n_iter=n_iter, position_only=s.position_only, damping=s.damping)
    names = ["q_cmd", "p", "dp"] + (["sigma"] if "sigma" in outs else [])
    widths = {"q_cmd": s.nominal.dof, "p": 3, "dp": 3, "sigma": 1}
    for name in names:
        g.rename(outs[name], name)
    return g, [(n, ["N", widths[n]]) for n in names]


def _session(model_bytes: bytes):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=so, providers=["CPUExecutionProvider"])


def _metadata(s: _Setup, *, outputs, n_iter, inverse_iter, metrics, selftest, created) -> dict:
    m = {
        "edgecomp.format": str(FORMAT),
        "edgecomp.robot": s.nominal.name,
        "edgecomp.robot_sha256": s.nominal.sha256(),
        "edgecomp.kind": s.kind,
        "edgecomp.created": created,
        "edgecomp.dof": str(s.nominal.dof),
        "edgecomp.outputs": json.dumps(list(outputs)),
        "edgecomp.n_iter": str(n_iter),
    }
    if s.kind == "bpnn":
        m["edgecomp.inverse_iter"] = str(inverse_iter)
        m["edgecomp.geometric_stage"] = json.dumps(s.geo)
    else:
        m["edgecomp.position_only"] = "true" if s.position_only else "false"
        m["edgecomp.damping"] = repr(s.damping)
        m["edgecomp.max_correction_rad"] = repr(MAX_CORRECTION_RAD)
    m["edgecomp.residual"] = json.dumps(None if s.spec is None else _spec_summary(s.spec))
    if s.T_tracker_base is not None:
        m["edgecomp.tracker"] = json.dumps(np.asarray(s.T_tracker_base).tolist())
    m["edgecomp.metrics"] = json.dumps(metrics, allow_nan=False)
    m["edgecomp.selftest"] = json.dumps(selftest, allow_nan=False)
    return m


def _spec_summary(spec: dict) -> dict:
    k = int(spec["y_scale"].shape[0])
    if spec["kind"] == "gpr":
        size = {"n_points": int(spec["X"].shape[0])}
    elif spec["kind"] == "elm":
        size = {"n_hidden": int(spec["beta"].shape[0]), "activation": spec["activation"]}
    else:
        size = {"layers": [int(spec["layers"][0]["W"].shape[0])] + [int(L["W"].shape[1]) for L in spec["layers"]],
                "activations": [L["activation"] for L in spec["layers"]]}
    return {"kind": spec["kind"], "n_outputs": k, **size}


def _finite_json(x):
    """JSON-safe copy of a metrics structure (non-finite numbers become null)."""
    if isinstance(x, dict):
        return {str(k): _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _finite_json(x.tolist())
    return x


def build_compensator(
    kind: str,
    *,
    nominal: RobotModel,
    calibration=None,
    model: RobotModel | None = None,
    residual_spec: dict | None = None,
    metrics: dict | None = None,
    n_iter: int | None = None,
    inverse_iter: int | None = None,
    position_only: bool = True,
    damping: float = DEFAULT_DAMPING,
    region_q=None,
    n_region: int = 1000,
    seed: int = 0,
    created: str | None = None,
):
    """The checked ``onnx.ModelProto`` and its :class:`ExportInfo` (``path=None``); no I/O.

    Arguments as :func:`export_compensator`.
    """
    import onnx

    s = _setup(kind, nominal=nominal, calibration=calibration, model=model, residual_spec=residual_spec,
               position_only=position_only, damping=damping)
    qr = _region(s, region_q, n_region, seed)
    convergence = {"region_n": int(qr.shape[0]), "region": "given" if region_q is not None else "uniform in joint limits"}
    if kind == "bpnn":
        if n_iter is not None and n_iter != (0 if s.geo is None else s.geo["n_iter"]):
            raise InputError(f"n_iter: a bpnn export takes the chord-Newton steps of the spec's geometric stage "
                             f"({0 if s.geo is None else s.geo['n_iter']}), got {n_iter!r}")
        n_iter = 0 if s.geo is None else s.geo["n_iter"]
        inverse_iter = choose_inverse_iter(s, qr) if inverse_iter is None else _check_iter("inverse_iter", inverse_iter, 100)
    else:
        inverse_iter = 0
        if n_iter is None:
            n_iter, fr = choose_n_iter(s, qr)
            convergence["converged_fraction_by_n_iter"] = fr
        else:
            n_iter = _check_iter("n_iter", n_iter, 100)
    ref, diag = _reference(s, qr, n_iter, inverse_iter)
    if kind == "bpnn":
        worst = float(np.max(diag["inverse_residual_rad"]))
        if not worst <= _MAX_INVERSE_RESIDUAL_RAD:
            raise ModelError(
                f"export: the BPNN joint map q -> q + Δq(q) is not inverted by {inverse_iter} fixed-point steps "
                f"on the region (residual {worst:.3g} rad): Δq changes too fast with q for p to be predicted"
            )
        convergence.update({"inverse_iter": inverse_iter, **_quantiles(diag["inverse_residual_rad"], 1.0, "rad"),
                            "tolerance_rad": _TOL_INVERSE_RAD})
        ok = np.ones(qr.shape[0], dtype=bool)
        if s.geo is not None:
            ok = diag["converged"]
            convergence["geometric_stage"] = {
                **s.geo, "tolerance_um": _TOL_POS_M * 1e6, "converged_fraction": float(np.mean(ok)),
                **_quantiles(diag["pos_err_m"], 1e6, "um")}
    else:
        ok = diag["converged"]
        convergence.update({"n_iter": n_iter, "position_only": s.position_only, "tolerance_um": _TOL_POS_M * 1e6,
                            "converged_fraction": float(np.mean(ok)), **_quantiles(diag["pos_err_m"], 1e6, "um")})
    # self-test vectors: the first converged configurations of the region sample
    pick = np.flatnonzero(ok)[:_N_SELFTEST]
    if pick.size == 0:
        raise ModelError("export: the compensation converges on none of the region configurations; "
                         "check the calibration (or pass region_q)")
    g, outputs = _graph(s, n_iter, inverse_iter)
    names = [n for n, _ in outputs]
    selftest = {
        "q": qr[pick].tolist(),
        "outputs": {n: ref[n][pick].tolist() for n in names},
        "atol": {n: PARITY_ATOL[n] for n in names},
        "rtol": 0.0,
    }
    meta_common = dict(outputs=names, n_iter=n_iter, inverse_iter=inverse_iter, selftest=selftest,
                       created=created or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    # build once to measure parity, then again with the parity figures in the metrics
    probe = g.model(inputs=[("q", ["N", nominal.dof])], outputs=outputs, metadata={})
    got = dict(zip(names, _session(probe.SerializeToString()).run(names, {"q": qr})))
    parity = {"n": int(qr.shape[0]), "n_converged": int(ok.sum())}
    for n in names:
        dev = np.abs(got[n] - ref[n])
        parity[f"{n}_max"] = float(np.max(dev[ok])) if ok.any() else None
        parity[f"{n}_max_all"] = float(np.max(dev)) if np.all(np.isfinite(dev)) else None
        if not ok.any() or not np.max(dev[ok]) <= PARITY_ATOL[n]:
            raise ModelError(
                f"export: the ONNX graph's {n!r} differs from the Python reference by {np.max(dev[ok]):.3g} "
                f"(bound {PARITY_ATOL[n]:g}) on converged configurations; not writing it"
            )
    metrics_all = _finite_json({"holdout": metrics, "convergence": convergence, "parity": parity})
    meta = _metadata(s, metrics=metrics_all, **meta_common)
    onnx_model = g.model(inputs=[("q", ["N", nominal.dof])], outputs=outputs, metadata=meta,
                         doc=f"edgecomp compensator ({kind}) for {nominal.name}")
    onnx.checker.check_model(onnx_model, full_check=True)
    info = ExportInfo(
        path=None,
        kind=kind,
        n_nodes=len(onnx_model.graph.node),
        size_bytes=onnx_model.ByteSize(),
        outputs=tuple(names),
        n_iter=n_iter,
        inverse_iter=inverse_iter,
        op_counts=dict(sorted(g.op_counts().items())),
        metadata=meta,
    )
    return onnx_model, info


def export_compensator(
    kind: str,
    *,
    nominal: RobotModel,
    calibration=None,
    model: RobotModel | None = None,
    residual_spec: dict | None = None,
    out,
    force: bool = False,
    metrics: dict | None = None,
    n_iter: int | None = None,
    inverse_iter: int | None = None,
    position_only: bool = True,
    damping: float = DEFAULT_DAMPING,
    region_q=None,
    n_region: int = 1000,
    seed: int = 0,
) -> ExportInfo:
    """Write the compensator of ``kind`` as one self-contained ONNX file, atomically.

    Parameters
    ----------
    kind : {"geometric", "gpr", "elm", "bpnn"}
    nominal : RobotModel
        The robot as the user configures it (the offline programs' model); its
        :meth:`~runtime.robot.RobotModel.sha256` goes into the metadata.
    calibration : trainer.calibration.Calibration, optional
        Identified geometry (``calibration.robot``, base frame; its
        ``T_tracker_base`` goes into ``edgecomp.tracker``).
    model : RobotModel, optional
        Instead of ``calibration``: an identified model in the nominal's frame.
        Neither: the nominal model (model-free residual).
    residual_spec : dict, optional
        ``to_spec()`` of the residual estimator: ``gpr`` / ``elm`` (position
        residual, 3 or 6 outputs, frame of ``Calibration.world_model()``) or
        ``mlp`` (bpnn: ``Δq``, ``dof`` outputs).
    out : str or Path
        The ``.onnx`` file; not overwritten unless ``force``.
    metrics : dict, optional
        Held-out statistics (CONTRACT ``--holdout`` form), stored in ``edgecomp.metrics``.
    n_iter : int, optional
        Chord-Newton steps; default: chosen by :func:`choose_n_iter` on the region
        (fewest that reach < 1 µm about as often as 8 steps).
    inverse_iter : int, optional
        bpnn: fixed-point steps of the inverse joint map in ``p``; default:
        fewest with residual ≤ 1e-10 rad on the region.
    position_only : bool
        Match the position only (default, as :func:`hybrid_compensate`) or the full pose.
    damping : float
        λ of ``J Jᵀ + λ I`` [m²/rad²].
    region_q : array_like, shape (m, dof), optional
        Configurations of the test region [rad] (for the iteration counts, the
        convergence figures, the parity check and the self-test vectors);
        default ``n_region`` configurations uniform in the joint limits (``seed``).

    Returns
    -------
    ExportInfo

    Raises
    ------
    InputError
        Bad arguments or spec (naming the key).
    OutputExistsError
        ``out`` exists and not ``force``.
    ModelError
        The graph disagrees with the Python reference (nothing is written).
    """
    path = check_output(out, force=force)
    onnx_model, info = build_compensator(
        kind, nominal=nominal, calibration=calibration, model=model, residual_spec=residual_spec,
        metrics=metrics, n_iter=n_iter, inverse_iter=inverse_iter, position_only=position_only,
        damping=damping, region_q=region_q, n_region=n_region, seed=seed,
    )
    blob = onnx_model.SerializeToString()
    atomic_write_bytes(path, blob, force=force)
    return replace(info, path=Path(path), size_bytes=len(blob))
