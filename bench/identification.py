"""Benchmark: global identification solvers beside Levenberg–Marquardt (rlsga paper, Table 4).

    python bench/identification.py                   # markdown on stdout
    python bench/identification.py --out bench.md    # ... or into a file
    python bench/identification.py --cases 3 --budgets 6000   # quick look

Protocol (the paper's, section 4.1.1, on the simulated robot instead of the
real one): per data case, 200 configurations sampled over the workspace of
one simulated robot instance (``SimConfig(robot_seed=0)``: geometric errors,
gravity compliance, gear errors, measurement noise), split 160 for fitting
and 40 held out; ``--cases`` cases (paper: 10). Every solver identifies the
geometry from the 160 and is scored on the 40 it never saw:
RMSE, Std and Max of the error (draw-wire data: of the signed length error;
point data: of the 3D position error), and the wall time of the whole
identification. Case ``c`` uses solver seed ``c``. The table gives the mean
over cases, RMSE also with its spread (std over cases); the paired
comparison below it answers whether RLSGA beats SGA and LM.

Scenarios:

- ``irb120-wire``: ABB IRB 120 (paper's nominal table, Table 1), draw-wire
  lengths to an unknown anchor, start = nominal.
- ``irb120-wire-noisy``: the same with a 0.5 mm (1 sigma) draw-wire error,
  which puts the floor near the paper's (LM 0.511 mm on the real robot,
  whose unmodelled errors our simulator's default IRB 120 does not have).
- ``kr300-point``: KUKA KR300 R2500, tracker points registered to the base,
  start = nominal.
- ``irb120-poor-start``: as ``irb120-wire`` but the starting model is wrong
  by up to 6 mm / 6 deg on every DH parameter (uniform, per case): the
  situation a global search is meant for (the box, +-8 mm / +-8 deg around
  the start, still holds the truth).

Budgets are cost evaluations: 6000 is the paper's 100 individuals x 60
iterations. Rows ``+ refine`` polish the global best with LM
(``identify(..., refine=True)``).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time

import numpy as np

from runtime.fileio import atomic_write_text
from runtime.kinematics import fk_point
from runtime.robot import load_robot
from trainer.identify import identify
from trainer.simulator import SimConfig, SimulatedRobot

SCENARIOS = {  # name -> (robot, kind, poor start, simulator overrides)
    "irb120-wire": ("abb-irb120", "distance", False, {}),
    "irb120-wire-noisy": ("abb-irb120", "distance", False, {"wire_sigma_mm": 0.5}),
    "kr300-point": ("kuka-kr300-r2500", "point", False, {}),
    "irb120-poor-start": ("abb-irb120", "distance", True, {}),
}
# name -> (solver, solver options); "rlsga-sgamoves" is the ablation that keeps SGA's
# own position update and replaces only its velocity by the policy.
SOLVERS = {
    "lm": ("lm", None),
    "de": ("de", None),
    "pso": ("pso", None),
    "sga": ("sga", None),
    "rlsga": ("rlsga", None),
    "rlsga-sgamoves": ("rlsga", {"migration": "sga"}),
}
LABEL = {
    "lm": "LM",
    "de": "DE",
    "pso": "PSO",
    "sga": "SGA",
    "rlsga": "RLSGA",
    "rlsga-sgamoves": "RLSGA, SGA moves (ablation)",
}
PAPER = {  # rlsga paper, Table 4 (real IRB 120, draw wire): RMSE, Std, Max [mm], time [s]
    "Before": (2.263, 2.131, 3.876, None),
    "LM": (0.511, 0.446, 1.235, 70.348),
    "PSO": (0.625, 0.52, 1.467, 135.982),
    "DE": (0.667, 0.592, 1.721, 95.351),
    "SGA": (0.544, 0.467, 1.328, 100.648),
    "RLSGA": (0.481, 0.408, 1.002, 150.327),
}


def _poor_start(robot, rng, mm=6.0, deg=6.0):
    v = robot.to_vector().copy()
    n = robot.dof
    for k, (lo, scale) in enumerate(((deg, np.pi / 180), (mm, 1e-3), (deg, np.pi / 180), (mm, 1e-3))):
        v[k : 4 * n : 4] += rng.uniform(-lo, lo, n) * scale
    return robot.with_vector(v)


def _errors(model, anchor, data) -> np.ndarray:
    """Signed length errors (distance data) or 3D position errors (point data) [m]."""
    p = fk_point(model, data.q)
    if data.kind == "distance":
        return np.linalg.norm(p - anchor, axis=1) - data.L
    return np.linalg.norm(p - data.p, axis=1)


def _metrics(e_m) -> dict:
    e = np.asarray(e_m) * 1e3
    return {"rmse": float(np.sqrt(np.mean(e**2))), "std": float(np.std(e)), "max": float(np.max(np.abs(e)))}


def make_case(scenario: str, case: int):
    name, kind, poor, sim_opts = SCENARIOS[scenario]
    nominal = load_robot(name)
    sim = SimulatedRobot(nominal, SimConfig(robot_seed=0, **sim_opts))
    rng = np.random.default_rng(1000 + case)
    q = sim.sample_joints(200, rng=rng)
    data = sim.measure(q, kind, rng=rng)
    order = rng.permutation(200)
    start = _poor_start(nominal, rng) if poor else nominal
    return start, data.subset(np.sort(order[:160])), data.subset(np.sort(order[160:]))


def run_case(scenario: str, case: int, budgets, solvers, refine: bool) -> list[dict]:
    start, train, test = make_case(scenario, case)
    rows = []
    first = True
    runs = [(s, None, False) for s in solvers if s == "lm"]
    runs += [(s, b, False) for b in budgets for s in solvers if s != "lm"]
    if refine:
        runs += [(s, budgets[0], True) for s in solvers if s != "lm"]
    for key, budget, ref in runs:
        solver, opts = SOLVERS[key]
        kw = {} if solver == "lm" else {"solver": solver, "seed": case, "budget": budget, "refine": ref, "solver_options": opts}
        t0 = time.perf_counter()
        cal = identify(start, train, **kw)
        wall = time.perf_counter() - t0
        if first:  # the nominal stage: start kinematics, anchor / frame fitted on the training data
            rows.append({"row": "before", "budget": None, "refine": False, "case": case, "wall_s": None,
                         **_metrics(_errors(cal.baseline_model(), cal.baseline_anchor, test))})
            first = False
        si = cal.fit["solver"]
        rows.append({
            "row": key,
            "budget": budget,
            "refine": ref,
            "case": case,
            "wall_s": wall,
            "fit_rmse": cal.fit["geometric"]["rms_mm"],
            "kept_from": si.get("refined", {}).get("from"),
            **_metrics(_errors(cal.world_model(), cal.anchor, test)),
        })
    return rows


def _group(rows):
    out = {}
    for r in rows:
        out.setdefault((r["row"], r["budget"], r["refine"]), []).append(r)
    return out


def _label(row, budget, refine):
    if row == "before":
        return "Before (starting model)"
    s = LABEL[row]
    if budget is not None:
        s += f", {budget}"
    if refine:
        s += " + refine"
    return s


def table(rows) -> str:
    lines = [
        "| method, budget | RMSE [mm] mean ± sd over cases | Std [mm] | Max [mm] | fit RMSE [mm] | time [s] |",
        "|---|---|---|---|---|---|",
    ]
    for (row, budget, ref), rs in _group(rows).items():
        rm = np.array([r["rmse"] for r in rs])
        sd = np.mean([r["std"] for r in rs])
        mx = np.mean([r["max"] for r in rs])
        fit = "" if row == "before" else f"{np.mean([r['fit_rmse'] for r in rs]):.4f}"
        wall = "" if row == "before" else f"{np.mean([r['wall_s'] for r in rs]):.2f}"
        extra = ""
        if ref:
            kept = [r["kept_from"] for r in rs]
            extra = (
                f" (LM from the global best: same minimum as from the start {kept.count('same')}x, "
                f"lower {kept.count('global')}x, higher {kept.count('start')}x)"
            )
        lines.append(f"| {_label(row, budget, ref)}{extra} | {rm.mean():.4f} ± {rm.std():.4f} | {sd:.4f} | {mx:.4f} | {fit} | {wall} |")
    return "\n".join(lines)


def paired(rows, a, b, budget_a, budget_b, refine_a=False) -> str | None:
    """Paired comparison of held-out RMSE, ``a`` minus ``b``, over the cases."""
    g = _group(rows)
    ra, rb = g.get((a, budget_a, refine_a)), g.get((b, budget_b, False))
    if not ra or not rb:
        return None
    da = {r["case"]: r["rmse"] for r in ra}
    db = {r["case"]: r["rmse"] for r in rb}
    cases = sorted(set(da) & set(db))
    d = np.array([da[c] - db[c] for c in cases])
    tie = 1e-6  # mm: differences below this are the solvers' tolerance, not a result
    wins, losses = int(np.sum(d < -tie)), int(np.sum(d > tie))
    la = _label(a, budget_a, refine_a)
    return (
        f"{la} − {_label(b, budget_b, False)}: held-out RMSE difference "
        f"{d.mean():+.4f} ± {d.std():.4f} mm (mean ± sd over {len(d)} cases); "
        f"{la} lower in {wins}/{len(d)}, higher in {losses}/{len(d)} cases (two-sided sign test p = {_sign_test(wins, losses):.3g})"
    )


def _sign_test(k: int, m: int) -> float:
    """Two-sided sign-test p-value of ``k`` wins against ``m`` losses."""
    n = k + m
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(0, min(k, m) + 1)) / 2**n
    return min(1.0, 2 * tail)


def report(results: dict, args) -> str:
    out = [
        "# Identification solvers on the simulated robot (rlsga paper, Table 4 protocol)",
        "",
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}; "
        f"{args.cases} data cases per scenario (200 configurations: 160 fit / 40 held out), solver seed = case; "
        f"budgets {', '.join(map(str, args.budgets))} cost evaluations; held-out errors throughout.",
        "",
    ]
    for scen, rows in results.items():
        name, kind, poor, sim_opts = SCENARIOS[scen]
        extra = "".join(f", {k} = {v}" for k, v in sim_opts.items()) + (", poor start (±6 mm / ±6 deg)" if poor else "")
        out += [f"## {scen}: {name}, {kind} data{extra}", "", table(rows), ""]
        lines = []
        for b in args.budgets:
            for a, c in (("rlsga", "sga"), ("rlsga-sgamoves", "sga")):
                s = paired(rows, a, c, b, b)
                if s:
                    lines.append(s)
        big = args.budgets[-1]
        for s in (paired(rows, "rlsga", "lm", big, None), paired(rows, "sga", "lm", big, None), paired(rows, "pso", "lm", big, None)):
            if s:
                lines.append(s)
        for k in ("de", "pso", "sga", "rlsga"):
            s = paired(rows, k, "lm", args.budgets[0], None, refine_a=True)
            if s:
                lines.append(s)
        out += [f"- {s}" for s in lines] + [""]
    out += [
        "## The paper's Table 4 (real IRB 120, draw wire, 10 cases), for reference",
        "",
        "| method | RMSE [mm] | Std [mm] | Max [mm] | time [s] |",
        "|---|---|---|---|---|",
    ]
    for k, (rm, sd, mx, t) in PAPER.items():
        out.append(f"| {k} | {rm} | {sd} | {mx} | {'' if t is None else t} |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=10, help="data cases (and solver seeds) per scenario (default 10, as the paper)")
    ap.add_argument("--budgets", default="6000,30000", help="comma-separated evaluation budgets (default 6000,30000)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated, of {', '.join(SCENARIOS)}")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma-separated, of {', '.join(SOLVERS)}")
    ap.add_argument("--no-refine", action="store_true", help="skip the '+ refine' rows")
    ap.add_argument("--out", help="write the markdown here (atomically) instead of stdout")
    ap.add_argument("--json", metavar="FILE", help="also write every per-case row as JSON")
    ap.add_argument("--force", action="store_true", help="overwrite --out / --json")
    args = ap.parse_args()
    args.budgets = [int(b) for b in args.budgets.split(",") if b]
    scenarios = [s for s in args.scenarios.split(",") if s]
    solvers = [s for s in args.solvers.split(",") if s]
    for s in scenarios:
        if s not in SCENARIOS:
            ap.error(f"unknown scenario {s!r}")
    for s in solvers:
        if s not in SOLVERS:
            ap.error(f"unknown solver {s!r}")
    results = {}
    for scen in scenarios:
        rows = []
        for c in range(args.cases):
            t0 = time.perf_counter()
            rows += run_case(scen, c, args.budgets, solvers, not args.no_refine)
            print(f"{scen}: case {c + 1}/{args.cases} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        results[scen] = rows
    text = report(results, args)
    if args.json:
        atomic_write_text(args.json, json.dumps(results, indent=1) + "\n", force=args.force)
    if args.out:
        atomic_write_text(args.out, text, force=args.force)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
