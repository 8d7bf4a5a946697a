"""Geometric identification: Levenberg–Marquardt on the identification problem.

``identify`` picks the candidate parameters for the data kind, registers the
measurement frame (``frame="tracker"``) or the anchor (distance data) in
closed form, drops what the data cannot identify (see
:mod:`trainer.identifiability`), solves the weighted least-squares problem
with scipy's ``least_squares`` (MINPACK LM, or TRF with a robust loss),
flags outliers, and returns a :class:`~trainer.calibration.Calibration`.

With ``solver="de" | "pso" | "sga" | "rlsga"`` a global search over a box
around the starting model (:mod:`trainer.solvers`) replaces the first
LM solve; ``refine=True`` polishes its best point with LM.
"""

from __future__ import annotations

import fnmatch
from dataclasses import replace

import numpy as np
from scipy.optimize import least_squares

from runtime.errors import InputError
from runtime.kinematics import fk_point, fk_tool
from runtime.measurements import Measurements
from runtime.robot import RobotModel
from runtime.transforms import rotvec_from_matrix

from .calibration import Calibration, ParameterEstimate, error_stats
from .identifiability import analyse_rank
from .problem import ANCHOR_PARAMS, IdentificationProblem, candidate_parameters
from .registration import fit_anchor, fit_rigid_transform
from .solvers import SOLVERS, default_bounds, make_solver

__all__ = ["identify", "prepare_problem", "baseline_problem", "holdout_stats", "LOSSES"]

LOSSES = ("linear", "soft_l1", "huber", "cauchy")


def _initial_frame(robot: RobotModel, data: Measurements, frame: str):
    """Starting robot (with registered base) and anchor for the data."""
    anchor = None
    if data.kind == "distance":
        P = fk_point(robot, data.q)
        anchor = fit_anchor(P, data.L, 1.0 / data.sigma**2)
    elif frame == "tracker":
        P = fk_point(robot, data.q)
        T = fit_rigid_transform(P, data.p, 1.0 / data.sigma**2)
        robot = replace(robot, T_world_base=T @ robot.T_world_base)
    return robot, anchor


def _order(names: list[str], frame: str) -> list[int]:
    """Priority for the rank analysis.

    ``frame="tracker"``: the base (tracker transform) first, so kinematic
    parameters that duplicate it stay at their nominal values;
    ``frame="base"``: the kinematic table first, then tool, then base, so
    only the part of a base error that the table cannot express is given
    to the base.
    """
    groups = {"joint": [], "tool": [], "base": [], "anchor": []}
    for i, n in enumerate(names):
        g = n.split("_")[0] if n.split("_")[0] in ("tool", "base", "anchor") else "joint"
        groups[g].append(i)
    seq = ("base", "joint", "tool", "anchor") if frame == "tracker" else ("anchor", "joint", "tool", "base")
    return [i for g in seq for i in groups[g]]


def prepare_problem(
    robot: RobotModel,
    data: Measurements,
    *,
    frame: str = "base",
    fix=(),
    rank_tol: float = 1e-6,
    rot_sigma_rad: float | None = None,
):
    """Build the identification problem with identifiable free parameters.

    Returns
    -------
    problem : IdentificationProblem
    rank : RankAnalysis
    fixed : dict
        name -> reason for every parameter not free.
    """
    if frame not in ("base", "tracker"):
        raise InputError(f"frame must be 'base' or 'tracker', got {frame!r}")
    start, anchor = _initial_frame(robot, data, frame)
    cand, fixed = candidate_parameters(robot, data.kind)
    for pat in fix:
        hits = [n for n in cand if fnmatch.fnmatch(n, pat)]
        if not hits:
            raise InputError(f"--fix {pat!r} matches no free parameter (names: {', '.join(cand)})")
        for n in hits:
            fixed[n] = "fixed by the user (--fix)"
    cand = [n for n in cand if n not in fixed]
    prob = IdentificationProblem(start, data, cand, anchor=anchor, rot_sigma_rad=rot_sigma_rad)
    m = len(data) * prob.residuals_per_row
    if m <= len(cand):
        need = len(cand) // prob.residuals_per_row + 1
        raise InputError(
            f"{data.source}: {len(data)} {data.kind} measurements give {m} equations for {len(cand)} "
            f"candidate parameters; measure at least {need} configurations (several times more is better)"
        )
    J = prob.jacobian(prob.x0)
    rank = analyse_rank(J, cand, _order(cand, frame), tol=rank_tol)
    for dr in rank.dropped:
        fixed[dr.name] = f"{dr.reason}: {dr.detail}"
    free = [cand[i] for i in rank.kept]
    prob = IdentificationProblem(start, data, free, anchor=anchor, rot_sigma_rad=prob.rot_sigma_rad)
    return prob, rank, fixed


def baseline_problem(robot: RobotModel, data: Measurements, *, frame: str = "base"):
    """The nominal baseline: only the frame (tracker transform) or the anchor is fitted.

    This is what a user gets without calibration: nominal kinematics,
    registered to the tracker. Returns ``(model, anchor)``.
    """
    start, anchor = _initial_frame(robot, data, frame)
    if frame == "base" and data.kind != "distance":
        return start, None
    names = [f"base_{p}" for p in ("x", "y", "z", "rx", "ry", "rz")] if data.kind != "distance" else list(ANCHOR_PARAMS)
    prob = IdentificationProblem(start, data, names, anchor=anchor)
    res = least_squares(prob.residuals, prob.x0, jac=prob.jacobian, method="lm")
    return prob.model(res.x), prob.anchor_at(res.x)


def _resolve_seed(seed) -> int:
    """The seed to use and record: the given one, or a fresh one from the OS."""
    if seed is None:
        return int(np.random.SeedSequence().generate_state(1)[0])
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _run_solver(prob, solver, *, refine, bounds_mm, bounds_deg, budget, seed, max_nfev, progress, options):
    """The first (linear-loss) solve: LM, or a global search (then LM with ``refine``).

    Returns ``(result, info)``: the final stage's :class:`~trainer.solvers.SolverResult`
    and the record of what ran, for ``fit["solver"]``.
    """
    if solver not in SOLVERS:
        raise InputError(f"unknown solver {solver!r} (choose from {', '.join(SOLVERS)})")
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1):
        raise InputError(f"budget must be a positive integer (cost evaluations), got {budget!r}")
    lm = make_solver("lm")
    if solver == "lm":
        if refine:
            raise InputError("refine polishes a global solver's result with LM; with solver 'lm' there is nothing to refine")
        budget = max_nfev if budget is None else int(budget)
        res = lm.solve(prob, None, budget=budget, progress=progress)
        return res, {"name": "lm", "refine": False, "seed": None, "budget": budget, "nfev": res.nfev, "wall_s": res.wall_s}
    seed = _resolve_seed(seed)
    bounds = default_bounds(prob, bounds_mm=bounds_mm, bounds_deg=bounds_deg)
    g = make_solver(solver, **(options or {}))
    budget = g.default_budget if budget is None else int(budget)
    res = g.solve(prob, bounds, rng=np.random.default_rng(seed), budget=budget, progress=progress)
    info = {
        "name": solver,
        "refine": bool(refine),
        "seed": seed,
        "budget": budget,
        "bounds_mm": float(bounds_mm),
        "bounds_deg": float(bounds_deg),
        "options": {k: v for k, v in vars(g).items()},
        "global": {
            "cost": res.cost,
            "nfev": res.nfev,
            "wall_s": res.wall_s,
            "within_bounds": bool(bounds.contains(res.x)),
            "geometric": error_stats(prob.row_errors_m(res.x)),
        },
    }
    nfev, wall = res.nfev, res.wall_s
    if refine:
        # LM from the global best, and LM from the starting model (cheap next to the
        # search): the lower cost is kept, so refining is never worse than plain LM.
        r = lm.solve(prob, None, x0=res.x, budget=max_nfev)
        r0 = lm.solve(prob, None, budget=max_nfev)
        same = abs(r.cost - r0.cost) <= 1e-7 * max(r0.cost, 1e-300)  # LM tolerance, not a second minimum
        best = r if (same or r.cost < r0.cost) else r0
        info["refined"] = {
            "from": "same" if same else ("global" if best is r else "start"),
            "cost": best.cost,
            "cost_from_global": r.cost,
            "cost_from_start": r0.cost,
            "nfev": r.nfev + r0.nfev,
            "wall_s": r.wall_s + r0.wall_s,
            "within_bounds": bool(bounds.contains(best.x)),
        }
        nfev, wall = nfev + r.nfev + r0.nfev, wall + r.wall_s + r0.wall_s
        res = best
    info.update(nfev=nfev, wall_s=wall)
    return res, info


def identify(
    robot: RobotModel,
    data: Measurements,
    *,
    frame: str = "base",
    loss: str = "linear",
    outlier_z: float = 4.0,
    fix=(),
    rank_tol: float = 1e-6,
    rot_sigma_rad: float | None = None,
    max_nfev: int | None = None,
    solver: str = "lm",
    refine: bool = False,
    bounds_mm: float = 8.0,
    bounds_deg: float = 8.0,
    budget: int | None = None,
    seed: int | None = None,
    progress=None,
    solver_options: dict | None = None,
) -> Calibration:
    """Identify the geometry of ``robot`` from ``data``.

    Parameters
    ----------
    robot : RobotModel
        Nominal model (its base is where the measurement frame is assumed to be).
    data : Measurements
    frame : {"base", "tracker"}
        ``tracker``: the data are in the tracker frame; the tracker-to-base
        transform is registered in closed form and identified with the rest.
    loss : {"linear", "soft_l1", "huber", "cauchy"}
        ``linear`` is plain weighted least squares (MINPACK LM). A robust loss
        (TRF) bounds the influence of outliers; its scale is set from a robust
        estimate of the residual spread of a first linear fit.
    outlier_z : float
        Rows whose error exceeds this many robust standard deviations are
        listed as outliers (and, with a robust loss, down-weighted).
    fix : sequence of str
        Glob patterns of parameters to keep at their nominal values.
    solver : {"lm", "de", "pso", "sga", "rlsga"}
        ``lm``: Levenberg–Marquardt from the starting model. The others
        search the box ``bounds_mm`` / ``bounds_deg`` around it
        (:func:`trainer.solvers.default_bounds`) with ``budget`` cost
        evaluations (default: the solver's, 6000) and the random ``seed``
        (default: a fresh one, recorded in ``fit["solver"]``).
    refine : bool
        Polish the global solver's best point with (unbounded) LM; LM from
        the starting model runs too and the lower cost is kept, so the
        result is never worse (in cost) than ``solver="lm"``.
    progress : callable, optional
        ``progress(nfev, best_cost)`` after every solver iteration.
    solver_options : dict, optional
        Options of the global solver (e.g. ``{"population": 50}``).
    """
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {LOSSES}, got {loss!r}")
    prob, rank, fixed = prepare_problem(robot, data, frame=frame, fix=fix, rank_tol=rank_tol, rot_sigma_rad=rot_sigma_rad)
    res, solver_info = _run_solver(
        prob,
        solver,
        refine=refine,
        bounds_mm=bounds_mm,
        bounds_deg=bounds_deg,
        budget=budget,
        seed=seed,
        max_nfev=max_nfev,
        progress=progress,
        options=solver_options,
    )
    excluded: list[int] = []
    if loss != "linear":
        robust_sigma = 1.4826 * float(np.median(np.abs(prob.residuals(res.x)))) or 1.0
        res = least_squares(
            prob.residuals,
            res.x,
            jac=prob.jacobian,
            method="trf",
            loss=loss,
            f_scale=2.5 * robust_sigma,
            x_scale="jac",
            max_nfev=max_nfev,
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
        )
    x = res.x
    zrow = _row_z(prob, x)
    out_idx = np.flatnonzero(zrow > outlier_z)
    errs_m = prob.row_errors_m(x)
    outliers = [
        {
            "line": int(data.lines[i]),
            "id": None if data.ids is None else data.ids[i],
            "error_mm": float(errs_m[i] * 1e3),
            "z": float(zrow[i]),
            "excluded": loss != "linear",
        }
        for i in out_idx
    ]
    fit_prob = prob
    if loss != "linear" and out_idx.size:
        # The robust loss found them; the final estimate is plain weighted least
        # squares on the inliers (a robust loss still lets gross errors pull).
        keep = np.setdiff1d(np.arange(len(data)), out_idx)
        fit_prob = IdentificationProblem(prob.robot, data.subset(keep), prob.free, anchor=prob.anchor, rot_sigma_rad=prob.rot_sigma_rad)
        res = least_squares(fit_prob.residuals, x, jac=fit_prob.jacobian, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        x = res.x
        excluded = [int(data.lines[i]) for i in out_idx]
    std, s2 = _covariance_std(fit_prob, x)

    model = prob.model(x)
    anchor = prob.anchor_at(x)
    v_nom = np.concatenate([robot.to_vector(), np.zeros(3)])
    v_start = prob.v0
    v_fin = prob.full_vector(x)
    std_full = dict(zip(prob.free, std))
    names_all = robot.param_names() + (list(ANCHOR_PARAMS) if data.kind == "distance" else [])
    params = []
    for i, n in enumerate(names_all):
        status = "identified" if n in std_full else "fixed"
        params.append(
            ParameterEstimate(
                name=n,
                nominal=float(v_nom[i] if not n.startswith("anchor") else v_start[i]),
                value=float(v_fin[i]),
                std=float(std_full[n]) if n in std_full else 0.0,
                status=status,
                reason="" if status == "identified" else fixed.get(n, "not free"),
            )
        )
    fit_err = fit_prob.row_errors_m(x)
    nominal_model, nominal_anchor = baseline_problem(robot, data, frame=frame)
    base_prob = IdentificationProblem(nominal_model, data, [], anchor=nominal_anchor, rot_sigma_rad=prob.rot_sigma_rad)
    start_err = base_prob.row_errors_m(np.zeros(0))
    rot = None
    if data.kind in ("pose", "smr3"):
        R = fk_tool(model, data.q)[:, :3, :3]
        rot = np.linalg.norm(rotvec_from_matrix(R @ np.swapaxes(data.R, -1, -2)), axis=1)
    return Calibration(
        nominal=robot,
        robot=_calibrated_robot(model, robot, frame),
        frame=frame,
        T_tracker_base=model.T_world_base.copy() if frame == "tracker" else None,
        anchor=anchor,
        parameters=params,
        condition_number=rank.condition_number,
        dropped=[{"name": d.name, "reason": d.reason, "detail": d.detail} for d in rank.dropped],
        fit={
            "n": len(data),
            "kind": data.kind,
            "source": data.source,
            "loss": loss,
            "sigma_scale": float(np.sqrt(s2)),
            "nfev": int(res.nfev),
            "converged": bool(res.success),
            "solver": solver_info,
            "excluded_lines": excluded,
            "message": str(res.message),
            "nominal": error_stats(start_err),
            "geometric": error_stats(fit_err),
            **({"rotation_deg": {"mean": float(np.rad2deg(rot.mean())), "max": float(np.rad2deg(rot.max()))}} if rot is not None else {}),
        },
        outliers=outliers,
        rot_sigma_rad=prob.rot_sigma_rad,
        baseline_T_world_base=nominal_model.T_world_base.copy(),
        baseline_anchor=nominal_anchor,
    )


def _row_z(prob: IdentificationProblem, x) -> np.ndarray:
    """Per-row error in robust standard deviations (MAD of all residual components)."""
    per_row = prob.residuals_per_row
    rr = prob.residuals(x).reshape(len(prob.data), per_row)
    row_norm = np.linalg.norm(rr, axis=1) / np.sqrt(per_row)
    rs = 1.4826 * float(np.median(np.abs(rr))) or 1.0
    return row_norm / rs


def _covariance_std(prob: IdentificationProblem, x):
    """Standard deviations of the free parameters.

    The larger, per parameter, of two estimates:

    - classical ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance in units
      of the stated measurement std (unmodelled errors widen it);
    - the sandwich ``A (sum_k g_k g_k^T) A`` with ``A = (J^T J)^-1`` and ``g_k``
      the gradient contribution of measured configuration ``k`` (its position
      and orientation residuals together), scaled by ``n / (n - p / rows)``:
      right when the residuals are not homogeneous (unmodelled, configuration
      dependent errors on the positions, noise-level ones on orientations).

    Returns ``(std, s2)``.
    """
    r = prob.residuals(x)
    J = prob.jacobian(x)
    m, k = J.shape
    s2 = float(r @ r) / max(m - k, 1)
    _, S, Vt = np.linalg.svd(J, full_matrices=False)
    A = (Vt.T / S**2) @ Vt
    std_classical = np.sqrt(np.diag(A) * s2)
    n = len(prob.data)
    G = (J * r[:, None]).reshape(n, prob.residuals_per_row, k).sum(axis=1)
    corr = n / max(n - k / prob.residuals_per_row, 1.0)
    std_sandwich = np.sqrt(np.maximum(np.einsum("ij,jk,ki->i", A, G.T @ G, A), 0.0) * corr)
    return np.maximum(std_classical, std_sandwich), s2


def _calibrated_robot(model: RobotModel, nominal: RobotModel, frame: str) -> RobotModel:
    """The calibrated robot in its own base frame.

    With ``frame="tracker"`` the identified base is the tracker transform,
    kept apart; the robot keeps its nominal base.
    """
    if frame == "tracker":
        return replace(model, T_world_base=nominal.T_world_base)
    return model


def holdout_stats(cal: Calibration, holdout: Measurements, *, hybrid=None) -> dict:
    """Held-out errors per stage, CONTRACT form ``{"nominal": {...}, "geometric": {...}}``.

    ``nominal`` uses nominal kinematics with only the frame (tracker
    transform) or the anchor fitted on the *training* data; ``geometric``
    uses the identified model. ``hybrid``, when given, is a callable
    ``q -> p_world`` (m) added as a third stage.
    """
    if holdout.dof != cal.robot.dof:
        raise InputError(
            f"{holdout.source}: has joint columns q1..q{holdout.dof} but robot {cal.robot.name} has {cal.robot.dof} joints"
        )
    world = cal.world_model()
    base = cal.baseline_model()
    out = {}
    for stage, model, anchor in (("nominal", base, cal.baseline_anchor), ("geometric", world, cal.anchor)):
        out[stage] = error_stats(_errors(model, anchor, holdout))
    if hybrid is not None:
        p = hybrid(holdout.q)
        out["hybrid"] = error_stats(_point_errors(p, anchor=cal.anchor, data=holdout))
    return out


def _errors(model: RobotModel, anchor, data: Measurements) -> np.ndarray:
    return _point_errors(fk_point(model, data.q), anchor=anchor, data=data)


def _point_errors(p, *, anchor, data: Measurements) -> np.ndarray:
    if data.kind == "distance":
        if anchor is None:
            raise InputError(f"{data.source}: distance hold-out data need a calibration from distance data (an anchor)")
        return np.abs(np.linalg.norm(p - anchor, axis=1) - data.L)
    return np.linalg.norm(p - data.p, axis=1)
