"""From tracker data to the ONNX compensator: identification + residual + export.

``edgecomp train`` and ``edgecomp demo`` both call :func:`train_compensator`.

Stages:

1. **Geometry.** A given calibration (``--calib CAL.json``), or identification
   on the same data (``trainer.identify``).
2. **Residual** (``gpr``, ``elm``): ``y = p_measured − fk_point(cal.world_model(), q)``
   in the data's frame, the estimator fitted on it. ``bpnn``: the joint map of
   the IK trick on the identified model (``BPNNCompensator(cal.robot,
   target_model=nominal)``) and the measured poses registered to its frame
   (the nominal model's world); the command is ``q_g + Δq(q_g)``, ``q_g`` the
   geometric compensation.
   ``geometric``: none.
3. **Held-out statistics** (``holdout``): CONTRACT form per stage — nominal,
   geometric, hybrid (``p`` of the compensator, in the data's frame).
4. **Export** (``trainer.export.export_compensator``) with the statistics in
   ``edgecomp.metrics``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from runtime.errors import InputError
from runtime.kinematics import fk_point
from runtime.measurements import Measurements
from runtime.robot import RobotModel

__all__ = ["MODEL_KINDS", "TrainResult", "train_compensator", "fit_residual", "hybrid_point_fn", "farthest_point_subset"]

MODEL_KINDS = ("geometric", "gpr", "elm", "bpnn")
#: GPR training points kept at most (farthest-point subset): the graph's cost and
#: the file grow with m (mean O(m), sigma O(m²) per command).
GPR_MAX_POINTS = 300


@dataclass
class TrainResult:
    """What :func:`train_compensator` made."""

    kind: str
    calibration: object
    estimator: object | None
    holdout: dict | None
    export: object | None
    timings_s: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def farthest_point_subset(x: np.ndarray, m: int, *, seed: int = 0) -> np.ndarray:
    """Indices of ``m`` rows of ``x`` spread out by greedy farthest-point sampling."""
    n = x.shape[0]
    if m >= n:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    xs = (x - x.mean(0)) / np.where(x.std(0) > 0, x.std(0), 1.0)
    idx = [int(rng.integers(n))]
    d = np.linalg.norm(xs - xs[idx[0]], axis=1)
    for _ in range(m - 1):
        k = int(np.argmax(d))
        idx.append(k)
        d = np.minimum(d, np.linalg.norm(xs - xs[k], axis=1))
    return np.sort(np.array(idx))


def _check_kind(kind: str) -> None:
    if kind not in MODEL_KINDS:
        raise InputError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")


def _positions(data: Measurements) -> np.ndarray:
    if data.kind == "distance":
        raise InputError(
            f"{data.source}: draw-wire (distance) data identify the geometry only; a residual model needs "
            "measured positions (point, pose or smr3 data). Use --model geometric, or measure points."
        )
    return data.p


def fit_residual(kind: str, cal, data: Measurements, *, seed: int = 0, options: dict | None = None, progress=None):
    """Fit a ``gpr`` / ``elm`` residual on the data; returns ``(estimator, notes)``."""
    opts = dict(options or {})
    q = data.q
    y = _positions(data) - fk_point(cal.world_model(), q)
    notes = []
    if kind == "gpr":
        from .gpr import GPRResidual

        m = int(opts.pop("max_points", GPR_MAX_POINTS))
        if q.shape[0] > m:
            keep = farthest_point_subset(q, m, seed=seed)
            notes.append(f"GPR: {q.shape[0]} points, kept {m} spread over joint space (--max-points)")
            q, y = q[keep], y[keep]
        est = GPRResidual(random_state=seed, **opts)
    elif kind == "elm":
        from .elm import ELMResidual

        est = ELMResidual(random_state=seed, **opts)
    else:  # pragma: no cover - guarded by the caller
        raise InputError(f"{kind}: not a residual model")
    est.fit(q, y)
    return est, notes


def hybrid_point_fn(cal, estimator):
    """``q -> p`` in the data's frame: identified model + residual."""
    world = cal.world_model()

    def f(q):
        return fk_point(world, q) + estimator.predict(q)[:, :3]

    return f


def T_data_world(cal) -> np.ndarray:
    """Transform from the compensator's frame (the nominal model's world) to the data's frame."""
    if cal.T_tracker_base is None:
        return np.eye(4)
    from runtime.transforms import invert_T

    return cal.T_tracker_base @ invert_T(cal.robot.T_world_base)


def _bpnn_targets(cal, data: Measurements) -> np.ndarray:
    """Measured tool poses ``(n, 4, 4)`` (or points ``(n, 3)``) in the nominal model's world frame.

    That is also the world frame of ``cal.robot`` (the identified model the BPNN's
    IK trick runs on): ``T_data_world`` maps it to the data's frame.
    """
    from runtime.transforms import invert_T

    _positions(data)
    T_wd = invert_T(T_data_world(cal))
    if data.kind in ("pose", "smr3"):
        T = np.zeros((len(data), 4, 4))
        T[:, :3, :3] = data.R
        T[:, :3, 3] = data.p
        T[:, 3, 3] = 1.0
        return T_wd @ T
    return data.p @ T_wd[:3, :3].T + T_wd[:3, 3]


def train_compensator(
    nominal: RobotModel,
    data: Measurements,
    kind: str,
    *,
    out=None,
    force: bool = False,
    calibration=None,
    frame: str = "base",
    holdout: Measurements | None = None,
    seed: int = 0,
    options: dict | None = None,
    export_options: dict | None = None,
    identify_options: dict | None = None,
    log=None,
) -> TrainResult:
    """Identify (unless ``calibration``), fit the residual, evaluate, export to ``out``.

    ``out=None`` skips the export (the estimator and statistics are still returned).
    ``log`` is called with one-line progress messages.
    """
    _check_kind(kind)
    say = log or (lambda msg: None)
    timings = {}
    notes: list = []
    if data.dof != nominal.dof:
        raise InputError(f"{data.source}: has q1..q{data.dof} but robot {nominal.name} has {nominal.dof} joints")

    t = time.perf_counter()
    if calibration is None:
        from .identify import identify

        say(f"identifying the geometry from {len(data)} {data.kind} measurements")
        calibration = identify(nominal, data, frame=frame, **(identify_options or {}))
    else:
        if calibration.nominal.sha256() != nominal.sha256():
            raise InputError(
                f"calibration is for robot {calibration.nominal.name} (sha256 {calibration.nominal.sha256()[:12]}), "
                f"not for {nominal.name} (sha256 {nominal.sha256()[:12]})"
            )
        if (calibration.T_tracker_base is not None) != (frame == "tracker"):
            raise InputError(
                f"the calibration was identified with frame {calibration.frame!r} but --frame {frame} was given; "
                "the data must be in the calibration's frame"
            )
    timings["geometry_s"] = time.perf_counter() - t

    t = time.perf_counter()
    est = None
    residual_spec = None
    if kind in ("gpr", "elm"):
        say(f"fitting the {kind.upper()} residual")
        est, n2 = fit_residual(kind, calibration, data, seed=seed, options=options)
        notes += n2
        residual_spec = est.to_spec()
    elif kind == "bpnn":
        from .bpnn import BPNNCompensator

        targets = _bpnn_targets(calibration, data)
        say("training the BPNN joint map (IK trick) on the identified geometry")
        # robot = the identified model (the IK trick runs on it; the targets are in its
        # world frame, the nominal's), target_model = the nominal model (the desired pose):
        # the command is q_g + Δq(q_g), q_g the geometric compensation
        est = BPNNCompensator(calibration.robot, target_model=nominal, random_state=seed, **(options or {}))
        est.fit(data.q, targets)
        residual_spec = est.to_spec()
    timings["residual_s"] = time.perf_counter() - t

    stats = None
    if holdout is not None:
        from .export import reference_outputs
        from .identify import holdout_stats

        def hybrid(q):
            p = reference_outputs(kind, q, nominal=nominal, calibration=calibration, residual_spec=residual_spec)["p"]
            T = T_data_world(calibration)
            return p @ T[:3, :3].T + T[:3, 3]

        stats = holdout_stats(calibration, holdout, hybrid=None if kind == "geometric" else hybrid)

    info = None
    if out is not None:
        from .export import export_compensator

        t = time.perf_counter()
        say("exporting the ONNX compensator")
        info = export_compensator(
            kind,
            nominal=nominal,
            calibration=calibration,
            residual_spec=residual_spec,
            out=out,
            force=force,
            metrics=stats,
            seed=seed,
            **(export_options or {}),
        )
        timings["export_s"] = time.perf_counter() - t
    return TrainResult(kind=kind, calibration=calibration, estimator=est, holdout=stats, export=info, timings_s=timings, notes=notes)
