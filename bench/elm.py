"""Must-show and benchmark: the ELM residual model on the simulated KR300 (elm paper, Table 1).

    python bench/elm.py                                 # markdown on stdout
    python bench/elm.py --out bench/elm-results.md --force
    python bench/elm.py --quick                         # robot seed 0 only
    edgecomp bench --only elm                           # the rows of the project table

Protocol (issue 3, "ELM with 1000 points: mean error reduced >= 80 %"; the
same as ``tests/test_elm.py``):

1. The simulated KUKA KR300 R2500, default ``SimConfig`` (``robot_seed`` 0):
   perturbed geometry, gravity compliance, gear errors; tracker points with
   the simulator's noise.
2. Model-free, as the paper: the residual is ``measured - fk_point(nominal)``,
   the error of the controller's own (nominal) model.
3. 1000 measured training points and 200 held-out targets drawn uniformly
   (admissible) in the working cell of the tests, ``CELL_DEG``; data seed 11.
4. ``ELMResidual(activation=..., random_state=0)``: hidden size chosen by
   validation (20 % hold-out) from the default grid 25..800; sigmoid (the
   paper's additive nodes) and RBF nodes.
5. Errors are TRUE: the simulator's noise-free point reached when the command
   is sent, against the nominal position of the target ``fk_point(nominal, q)``.
   Commands: ``q`` itself (before); the paper's one-shot target correction
   ``p' = p - e(q)`` (``trainer.elm.one_shot_correction``, nominal IK keeping
   the orientation); the iterative compensation
   (``trainer.compensation.hybrid_compensate``, chord-Newton, 4 steps,
   position rows; the 6-D variant in the markdown).
6. Learning curve: the validation RMSE of every hidden size of the grid
   (``validation_``, standardised outputs, 800 fitting / 200 validation rows)
   and, for the same sizes refitted on all 1000 points (the same nodes: the
   first h of one seeded draw), the held-out TRUE model error
   ``|p_true - fk_point(nominal) - e|``.
7. Robustness (full run only): the protocol for robot seeds 0-7. Beside it
   (every run): the same 1000 points over the whole joint range instead of
   the cell, where 1000 points are too few.

Target: mean TRUE position error reduced by >= 80 % (paper, KR210: 83 %,
0.902 -> 0.151 mm), one-shot and iterative.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.fileio import atomic_write_text, check_output  # noqa: E402
from runtime.kinematics import fk_point  # noqa: E402
from runtime.robot import load_robot  # noqa: E402
from trainer.calibration import error_stats  # noqa: E402
from trainer.compensation import hybrid_compensate  # noqa: E402
from trainer.elm import ELMResidual, one_shot_correction  # noqa: E402
from trainer.simulator import SimConfig, SimulatedRobot  # noqa: E402

ROBOT = "kuka-kr300-r2500"
#: the working cell of tests/test_elm.py (a large cell of the KR300 workspace), deg
CELL_DEG = [(-60, 60), (-110, -40), (30, 130), (-90, 90), (20, 110), (-90, 90)]
CELL = np.deg2rad(np.array(CELL_DEG, dtype=float))
N_TRAIN, N_HOLD, DATA_SEED = 1000, 200, 11
ACTIVATIONS = ("sigmoid", "rbf")
TARGET_REDUCTION_PCT = 80.0
PAPER = "paper (KR210, 1000 points, 150 targets): 0.902 -> 0.151 mm mean (-83.3 %), 1.687 -> 0.357 mm max"


def _stats(err_m) -> dict:
    s = error_stats(err_m)
    return {"mean": s["mean_mm"], "max": s["max_mm"]}


def case(robot, robot_seed: int = 0, region=CELL) -> dict:
    """Training data and held-out targets, drawn as in tests/test_elm.py."""
    sim = SimulatedRobot(robot, SimConfig(robot_seed=robot_seed))
    rng = np.random.default_rng(DATA_SEED)
    q = sim.sample_joints(N_TRAIN, rng=rng, region=region)
    y = sim.measure(q, "point", rng=rng).p - fk_point(robot, q)  # measured (noisy) - nominal
    q_t = sim.sample_joints(N_HOLD, rng=rng, region=region)
    return {"sim": sim, "q": q, "y": y, "q_t": q_t, "robot_seed": robot_seed}


def evaluate(robot, c: dict, activation: str, *, curve: bool = False) -> dict:
    """Fit one ELM on the case and compensate the held-out targets; every figure of the report."""
    sim, q, y, q_t = c["sim"], c["q"], c["y"], c["q_t"]
    t0 = time.perf_counter()
    est = ELMResidual(activation=activation, random_state=0).fit(q, y)
    fit_s = time.perf_counter() - t0
    p_des = fk_point(robot, q_t)
    p_true = sim.true_point(q_t)

    def reached(q_cmd):
        return _stats(np.linalg.norm(sim.true_point(q_cmd) - p_des, axis=1))

    before = reached(q_t)
    t0 = time.perf_counter()
    one = one_shot_correction(robot, q_t, est)
    one_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    it3 = hybrid_compensate(robot, q_t, target_model=robot, residual=est.predict)
    it_s = time.perf_counter() - t0
    it6 = hybrid_compensate(robot, q_t, target_model=robot, residual=est.predict, position_only=False)
    out = {
        "activation": activation,
        "robot_seed": c["robot_seed"],
        "n_hidden": est.n_hidden_,
        "fit_s": fit_s,
        "before": before,
        "model": _stats(np.linalg.norm(p_true - p_des - est.predict(q_t), axis=1)),
        "one_shot": {**reached(one.q_cmd), "converged": float(one.converged.mean()), "s": one_s},
        "iterative": {**reached(it3.q_cmd), "converged": float(it3.converged.mean()), "s": it_s},
        "iterative_6d": {**reached(it6.q_cmd), "converged": float(it6.converged.mean())},
    }
    for k in ("one_shot", "iterative", "iterative_6d"):
        out[k]["reduction_pct"] = 100.0 * (1.0 - out[k]["mean"] / before["mean"])
    if curve:
        rows = []
        for h in sorted(est.validation_):
            e_h = est if h == est.n_hidden_ else ELMResidual(n_hidden=h, activation=activation, random_state=0).fit(q, y)
            rows.append({"h": h, "validation_rmse": est.validation_[h],
                         "heldout": _stats(np.linalg.norm(p_true - p_des - e_h.predict(q_t), axis=1))})
        out["curve"] = rows
    return out


def run(*, quick: bool) -> dict:
    robot = load_robot(ROBOT)
    t0 = time.perf_counter()
    c0 = case(robot, 0)
    main_runs = {a: evaluate(robot, c0, a, curve=True) for a in ACTIVATIONS}
    whole = evaluate(robot, case(robot, 0, region=None), "sigmoid")
    sweep = []
    if not quick:
        for seed in range(8):
            if seed == 0:
                sweep.append(main_runs)
                continue
            c = case(robot, seed)
            sweep.append({a: evaluate(robot, c, a) for a in ACTIVATIONS})
    return {"main": main_runs, "whole": whole, "sweep": sweep, "elapsed_s": time.perf_counter() - t0,
            "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")}


def _pass(r: dict, key: str) -> bool:
    return r[key]["reduction_pct"] >= TARGET_REDUCTION_PCT


def rows_for(res: dict) -> list[dict]:
    """Rows in the format of ``edgecomp bench``."""
    rows = []
    first = next(iter(res["main"].values()))
    rows.append({"name": "TRUE mean error, no compensation", "value": first["before"]["mean"], "unit": "mm",
                 "target": None, "pass": None,
                 "note": f"simulated KR300, default SimConfig, robot_seed 0, {N_TRAIN} measured points / {N_HOLD} "
                         f"held-out targets in the cell of tests/test_elm.py, model-free (residual to the nominal "
                         f"model); max {first['before']['max']:.3f} mm; {PAPER}"})
    for a, r in res["main"].items():
        for key, label in (("one_shot", "one-shot"), ("iterative", "iterative")):
            v = r[key]["reduction_pct"]
            row = {"name": f"{a}, 1000 points: {label} mean reduction", "value": v, "unit": "%",
                   "target": TARGET_REDUCTION_PCT, "cmp": ">=", "pass": v >= TARGET_REDUCTION_PCT}
            if key == "one_shot":
                row["note"] = (f"{a}: h = {r['n_hidden']} by validation; TRUE mean {r['before']['mean']:.3f} -> "
                               f"{r['one_shot']['mean']:.3f} mm (one-shot), {r['iterative']['mean']:.3f} mm (iterative)")
            rows.append(row)
        rows.append({"name": f"{a}: TRUE mean after one-shot", "value": r["one_shot"]["mean"], "unit": "mm",
                     "target": None, "pass": None})
        rows.append({"name": f"{a}: TRUE max after one-shot", "value": r["one_shot"]["max"], "unit": "mm",
                     "target": None, "pass": None})
    w = res["whole"]
    rows.append({"name": "whole range, sigmoid: one-shot reduction", "value": w["one_shot"]["reduction_pct"],
                 "unit": "%", "target": None, "pass": None,
                 "note": f"the same 1000 points over the whole joint range (not the must-show's cell): TRUE mean "
                         f"{w['before']['mean']:.3f} -> {w['one_shot']['mean']:.3f} mm; 1000 points are too few there"})
    if res["sweep"]:
        for a in ACTIVATIONS:
            red = [min(s[a]["one_shot"]["reduction_pct"], s[a]["iterative"]["reduction_pct"]) for s in res["sweep"]]
            rows.append({"name": f"{a}, robot seeds 0-{len(red) - 1}: lowest reduction", "value": min(red), "unit": "%",
                         "target": TARGET_REDUCTION_PCT, "cmp": ">=", "pass": min(red) >= TARGET_REDUCTION_PCT,
                         "note": f"{a}: one-shot and iterative, {len(red)} simulated robots, "
                                 f"{sum(r >= TARGET_REDUCTION_PCT for r in red)} of {len(red)} reach the target"})
    return rows


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench`` (quick: robot seed 0 only, no robustness sweep)."""
    return rows_for(run(quick=quick))


def _mm(s: dict) -> str:
    return f"{s['mean']:.3f} | {s['max']:.3f}"


def markdown(res: dict, quick: bool) -> str:
    m = res["main"]
    L = ["# ELM residual on the simulated KR300 (elm paper, Table 1)", "",
         f"Produced by `python bench/elm.py{' --quick' if quick else ''}` in {res['elapsed_s']:.0f} s on "
         f"{platform.machine()}, python {platform.python_version()}, numpy {np.__version__}, {os.cpu_count()} cores "
         f"(load average {res['load_avg_1min']:.1f}).", "",
         "## Setting", "",
         f"- Robot: simulated `{ROBOT}`, default `SimConfig()` (robot_seed 0): perturbed geometry, gravity "
         "compliance, gear errors; tracker points with the simulator's noise.",
         "- Model-free, as the paper: the ELM learns `measured - fk_point(nominal)`.",
         f"- {N_TRAIN} measured training points and {N_HOLD} held-out targets, uniform (admissible) in the cell "
         "(deg) " + ", ".join(f"q{i + 1} [{lo}, {hi}]" for i, (lo, hi) in enumerate(CELL_DEG))
         + f" (tests/test_elm.py), data seed {DATA_SEED}.",
         "- `ELMResidual(activation=..., random_state=0)`: hidden size by validation (20 % hold-out) from 25, 50, "
         "100, 200, 400, 800; ridge alpha 1e-7.",
         "- Errors are TRUE: the noise-free point the simulated robot reaches when commanded, against the "
         "nominal position of the target.", "",
         "## Result (robot_seed 0)", "",
         "| ELM | hidden | commanded | mean [mm] | max [mm] | mean reduction | target |",
         "|---|---:|---|---:|---:|---:|---|"]
    for a, r in m.items():
        L.append(f"| {a} | {r['n_hidden']} | q itself (before) | {_mm(r['before'])} | – | |")
        for key, label, tgt in (("one_shot", "one-shot p' = p - e(q)", True), ("iterative", "iterative, position",
                                                                               True),
                                ("iterative_6d", "iterative, 6-D", False)):
            s = r[key]
            res_t = (("pass" if _pass(r, key) else "**FAIL**") + f" (≥ {TARGET_REDUCTION_PCT:g} %)") if tgt else "–"
            L.append(f"| {a} | {r['n_hidden']} | {label} | {_mm(s)} | {s['reduction_pct']:.1f} % | {res_t} |")
    L += ["", f"The {PAPER}.", "",
          "The ELM's own error on the held-out targets (`|p_true - fk_point(nominal) - e(q)|`): "
          + "; ".join(f"{a} {_mm(r['model']).replace(' | ', ' / ')} mm" for a, r in m.items()) + ".", "",
          "Time: " + "; ".join(f"{a} fit {r['fit_s']:.2f} s (validation of the 6 sizes and the refit), one-shot "
                                f"{1e3 * r['one_shot']['s']:.0f} ms and iterative {1e3 * r['iterative']['s']:.0f} ms for "
                                f"{N_HOLD} targets" for a, r in m.items()) + ".", "",
          "## Learning curve", "",
          "Validation RMSE of the standardised outputs (each axis of the residual scaled to unit std; "
          f"{int(0.8 * N_TRAIN)} fitting / {int(0.2 * N_TRAIN)} validation rows, `validation_`) and the held-out "
          f"TRUE model error of the same size refitted on all {N_TRAIN} points:", "",
          "| hidden | " + " | ".join(f"{a} validation RMSE | {a} held-out mean / max [mm]" for a in m) + " |",
          "|---:|" + "---:|---|" * len(m)]
    sizes = [row["h"] for row in next(iter(m.values()))["curve"]]
    for i, h in enumerate(sizes):
        cells = []
        for a, r in m.items():
            row = r["curve"][i]
            star = "**" if h == r["n_hidden"] else ""
            cells.append(f"{star}{row['validation_rmse']:.4f}{star} | {row['heldout']['mean']:.3f} / "
                         f"{row['heldout']['max']:.3f}")
        L.append(f"| {h} | " + " | ".join(cells) + " |")
    at_edge = [a for a, r in m.items() if r["n_hidden"] == max(sizes)]
    L += ["", "Bold: the size chosen (lowest validation RMSE)."
          + (f" For {' and '.join(at_edge)} that is the largest size of the grid: the curve has not turned up "
             f"yet, and the grid is capped by the {int(0.8 * N_TRAIN)} fitting rows (the ridge term keeps "
             "h = N_fit well-posed)." if at_edge else ""), ""]
    w = res["whole"]
    L += ["## The whole joint range", "",
          f"The same protocol with the {N_TRAIN} points and {N_HOLD} targets drawn over the whole joint range "
          f"(sigmoid, h = {w['n_hidden']}): TRUE mean {w['before']['mean']:.3f} -> {w['one_shot']['mean']:.3f} mm "
          f"one-shot ({w['one_shot']['reduction_pct']:.1f} %), {w['iterative']['mean']:.3f} mm iterative "
          f"({w['iterative']['reduction_pct']:.1f} %); max {w['before']['max']:.3f} -> {w['one_shot']['max']:.3f} mm"
          + (" (the max gets worse). " if w["one_shot"]["max"] > w["before"]["max"]
             else ". ") +
          "Not the must-show (the paper measured on a track in its workspace), shown so the cell is not mistaken "
          "for the whole robot: 1000 points do not cover 6 joints over their full range.", ""]
    if res["sweep"]:
        L += [f"## Robustness over simulated robots (robot_seed 0-{len(res['sweep']) - 1})", "",
              "| robot_seed | before mean [mm] | " + " | ".join(f"{a} one-shot / iterative reduction" for a in ACTIVATIONS)
              + " | pass |", "|---:|---:|" + "---|" * len(ACTIVATIONS) + "---|"]
        n_pass = 0
        for s in res["sweep"]:
            ok = all(_pass(s[a], k) for a in ACTIVATIONS for k in ("one_shot", "iterative"))
            n_pass += ok
            first = s[ACTIVATIONS[0]]
            L.append(f"| {first['robot_seed']} | {first['before']['mean']:.3f} | "
                     + " | ".join(f"{s[a]['one_shot']['reduction_pct']:.1f} % / {s[a]['iterative']['reduction_pct']:.1f} %"
                                  for a in ACTIVATIONS) + f" | {'pass' if ok else 'FAIL'} |")
        L += ["", f"{n_pass} of {len(res['sweep'])} pass (both activations, one-shot and iterative).", ""]
    gap = max(abs(r["one_shot"]["mean"] - r["iterative"]["mean"]) for r in m.values())
    L += ["## Notes", "",
          f"- One-shot and iterative means differ by at most {1e3 * gap:.1f} µm here: the one-shot remainder "
          "`e(q') - e(q)` is the change of the predicted error over the millimetres the command moves.",
          "- The iterative compensation converged (model residual < 1 µm) on "
          + "; ".join(f"{a} {100 * r['iterative']['converged']:.1f} %" for a, r in m.items())
          + " of the targets; the one-shot IK on "
          + "; ".join(f"{a} {100 * r['one_shot']['converged']:.1f} %" for a, r in m.items()) + ".", ""]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write the markdown here (atomically) instead of stdout")
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    ap.add_argument("--quick", action="store_true", help="robot seed 0 only (no robustness sweep)")
    args = ap.parse_args(argv)
    if args.out:
        try:
            check_output(args.out, force=args.force)  # before the work, not after it
        except OSError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    res = run(quick=args.quick)
    text = markdown(res, args.quick)
    if args.out:
        atomic_write_text(args.out, text, force=args.force)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0 if all(r["pass"] is not False for r in rows_for(res)) else 1


if __name__ == "__main__":
    raise SystemExit(main())
