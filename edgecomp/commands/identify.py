"""``edgecomp identify``: geometric identification from tracker data."""

from __future__ import annotations

import math

from ._common import (
    add_data_options,
    add_output_options,
    add_robot_option,
    emit,
    fmt_stats,
    load_robot_arg,
    read_data_arg,
)

DESCRIPTION = """\
Identify the robot's geometry from laser-tracker measurements: the DH / MDH
table (link lengths, twists, joint offsets), the tool (measured point or
TCP frame), the base or the tracker-to-base transform (--frame tracker) and,
for draw-wire data, the anchor. Weighted Levenberg-Marquardt with an analytic
Jacobian; parameters the data cannot separate (e.g. d2/d3 of parallel axes)
are detected, fixed at nominal and reported with the reason.

Global solvers (--solver de|pso|sga|rlsga: differential evolution, particle
swarm, snow geese, snow geese guided by a policy network) search a box of
+-8 mm / +-8 deg around the starting model (--bounds-mm, --bounds-deg; the
tracker frame and the anchor around their closed-form registration) with
--budget cost evaluations (default 6000) and a --seed (recorded in CAL.json;
the same seed gives the same result). --refine polishes the best point with
LM (and keeps LM from the start instead if that reaches a lower cost);
without it a global solver is far less precise than LM on a well-posed
problem (see bench/identification.py).

The data kind (point, pose, smr3, distance) follows from the file's columns
(see CONTRACT / README). Weights come from the sigma_mm column when present.

Examples:
  edgecomp identify --robot kuka-kr300-r2500 --data poses.csv --out cal.json
  edgecomp identify --robot kuka-kr300-r2500 --data tracker.csv --frame tracker \\
      --holdout check.csv --out cal.json
  edgecomp identify --robot abb-irb120 --data wire.csv --robust --out cal.json
  edgecomp identify --robot abb-irb120 --data wire.csv --solver rlsga --seed 1 \\
      --budget 20000 --refine --out cal.json

Output: CAL.json (documented in docs/calibration-file.md). With --holdout,
held-out errors are printed per stage (nominal, geometric) and stored.
"""


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--data", required=True, metavar="D.csv", help="measurements (tracker export)")
    add_output_options(p, out_help="calibration file CAL.json")
    p.add_argument("--holdout", metavar="H.csv", help="held-out measurements to report errors on (not used for fitting)")
    p.add_argument(
        "--solver",
        default="lm",
        choices=("lm", "de", "pso", "sga", "rlsga"),
        help="solver (default lm: Levenberg-Marquardt; de, pso, sga, rlsga: global searches in the bounds)",
    )
    p.add_argument("--refine", action="store_true", help="polish the global solver's best point with LM")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="random seed of a global solver (default: fresh, recorded)")
    p.add_argument(
        "--budget",
        type=int,
        default=None,
        metavar="N",
        help="cost evaluations a global solver may spend (default 6000 = 100 individuals x 60 generations); "
        "for lm: maximum function evaluations",
    )
    p.add_argument("--bounds-mm", type=float, default=8.0, metavar="MM", help="search box half-width for lengths (default 8 mm)")
    p.add_argument("--bounds-deg", type=float, default=8.0, metavar="DEG", help="search box half-width for angles (default 8 deg)")
    p.add_argument(
        "--loss",
        default="linear",
        choices=("linear", "soft_l1", "huber", "cauchy"),
        help="residual loss; a robust loss down-weights outliers (default linear)",
    )
    p.add_argument("--robust", action="store_true", help="shorthand for --loss soft_l1")
    p.add_argument(
        "--outlier-z",
        type=float,
        default=4.0,
        metavar="Z",
        help="list rows whose error exceeds Z robust standard deviations (default 4)",
    )
    p.add_argument(
        "--fix",
        action="append",
        default=[],
        metavar="PATTERN",
        help="keep parameters matching this glob at nominal (repeatable), e.g. --fix 'tool_*' --fix d1",
    )
    p.add_argument(
        "--rot-sigma-deg",
        type=float,
        default=None,
        metavar="DEG",
        help="std of measured orientations for pose data (default 0.01 deg; smr3: from the SMR spacing)",
    )
    p.add_argument("--rank-tol", type=float, default=1e-6, help="relative tolerance of the identifiability test")
    add_data_options(p)


def run(args) -> int:
    from runtime.fileio import check_output
    from trainer.identify import holdout_stats, identify

    out = check_output(args.out, force=args.force)
    robot = load_robot_arg(args)
    data = read_data_arg(args, args.data, robot)
    hold = read_data_arg(args, args.holdout, robot) if args.holdout else None
    loss = "soft_l1" if args.robust else args.loss
    bar, report = _progress_bar(args)
    try:
        cal = identify(
            robot,
            data,
            frame=args.frame,
            loss=loss,
            outlier_z=args.outlier_z,
            fix=args.fix,
            rank_tol=args.rank_tol,
            rot_sigma_rad=None if args.rot_sigma_deg is None else math.radians(args.rot_sigma_deg),
            solver=args.solver,
            refine=args.refine,
            bounds_mm=args.bounds_mm,
            bounds_deg=args.bounds_deg,
            budget=args.budget,
            seed=args.seed,
            progress=report,
        )
    finally:
        if hasattr(bar, "close"):
            bar.close()
    if hold is not None:
        cal = cal.with_holdout(holdout_stats(cal, hold))
    cal.save(out, force=args.force)

    js = cal.to_json()
    lines = [f"{robot.name}: {len(data)} {data.kind} measurements from {data.source}, frame {args.frame}, loss {loss}"]
    lines.append(f"  {'parameter':<10s} {'nominal':>12s} {'identified':>12s} {'delta':>10s} {'std':>9s}")
    for p in js["parameters"]:
        if p["status"] == "identified":
            lines.append(
                f"  {p['name']:<10s} {p['nominal']:12.4f} {p['value']:12.4f} {p['delta']:+10.4f} {p['std']:9.4f} {p['unit']}"
            )
    if args.frame == "tracker":
        lines.append("  (base_* is the identified robot base in the tracker frame, T_tracker_base)")
    lines.append(f"  condition number of the scaled Jacobian: {cal.condition_number:.3g}")
    si = cal.fit["solver"]
    if si["name"] != "lm":
        g = si["global"]
        lines.append(
            f"  solver {si['name']} (seed {si['seed']}, budget {si['budget']}, box +-{si['bounds_mm']:g} mm / "
            f"+-{si['bounds_deg']:g} deg): {g['nfev']} evaluations in {g['wall_s']:.2f} s, "
            f"fit rms {g['geometric']['rms_mm']:.4f} mm" + (f"; refined with LM, kept: from the {_FROM[si['refined']['from']]}" if si["refine"] else "")
        )
    lines.append("  not identified:")
    for p in js["parameters"]:
        if p["status"] != "identified":
            lines.append(f"    {p['name']:<10s} {p['reason']}")
    lines.append(f"  fit      nominal   {fmt_stats(cal.fit['nominal'])}")
    lines.append(f"           geometric {fmt_stats(cal.fit['geometric'])}")
    if cal.holdout:
        for stage, s in cal.holdout.items():
            lines.append(f"  holdout  {stage:<9s} {fmt_stats(s)}")
    if cal.outliers:
        lines.append(f"  {len(cal.outliers)} outlier(s) (error > {args.outlier_z:g} robust std):")
        for o in cal.outliers:
            lines.append(f"    {data.source}:{o['line']}: error {o['error_mm']:.3f} mm (z = {o['z']:.1f})")
    if not cal.fit["converged"]:
        lines.append(f"  WARNING: the solver did not converge: {cal.fit['message']}")
    lines.append(f"wrote {out}")
    emit(args, {"out": str(out), **{k: js[k] for k in ("fit", "identifiability", "outliers", "holdout")}}, "\n".join(lines))
    return 0


_FROM = {
    "global": "global best (lower cost than LM from the start)",
    "start": "starting model (lower cost than from the global best)",
    "same": "global best (LM from the start reaches the same minimum)",
}


def _progress_bar(args):
    """A progress bar over the global solver's evaluation budget (none for LM)."""
    if args.solver == "lm":
        return None, None
    from trainer.solvers import make_solver

    from ._common import progress

    total = args.budget if args.budget is not None else make_solver(args.solver).default_budget
    bar = progress(total=total, desc=f"identify ({args.solver})")
    if not hasattr(bar, "update"):
        return bar, None

    def report(nfev: int, best_cost: float) -> None:
        bar.update(min(nfev, total) - bar.n)
        bar.set_postfix_str(f"cost {best_cost:.4g}", refresh=False)

    return bar, report
