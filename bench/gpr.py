"""Benchmark: hybrid-GPR active learning on the simulated KR300 (hybrid-gpr paper, Tables I and VII).

    python bench/gpr.py                                   # markdown on stdout
    python bench/gpr.py --out bench/gpr-results.md --force
    python bench/gpr.py --quick                           # one robot seed, fewer repetitions
    edgecomp bench --only gpr [--quick]                   # the rows of the project table

Protocol (the paper's, sections II-C, III and V-A, on the simulated robot):

1. One simulated KR300 R2500 (``robot_seed`` 0). Its non-geometric error is
   raised above the simulator's default, see ``CONFIGS`` and the notes in the
   output: the default leaves ~0.09 mm after geometric calibration, about the
   target already.
2. Geometric identification first, from 100 simulated 6D poses over the whole
   workspace (``trainer.identify``, LM), as the paper does.
3. Active learning in a sub-workspace (``SUB``): 2000 candidates (scrambled
   Halton, admissible), 5 Halton initial points, next = max sigma, stop when
   the sigma spread settles (``PlanSettings()`` defaults: window 3, tol 0.1,
   min_points 20), tracker points with the simulator's noise.
4. Errors are TRUE errors (noise-free ``SimulatedRobot.true_point``) on 200
   held-out targets sampled uniformly in the same sub-workspace:
   - model error of the hybrid model ``|p_true(q) - (p_model(q) + gpr(q))|``;
   - after compensation: the robot commanded ``hybrid_compensate``'s ``q_cmd``
     (``trainer/compensation.py``) for the nominal target ``q``, TRUE point
     against the nominal pose ``fk(nominal, q)`` the program was written on.
5. Beside it, in the same run (paper, Table I): a GPR trained on the same
   number of random points of the sub-workspace (5 draws), an MLP
   (scikit-learn ``MLPRegressor``, tanh, L-BFGS; size and weight decay chosen
   on a validation split) trained on the same points as the active learner,
   and one on 400 random points.
6. Timing: one active-learning iteration (GPR fit with its restarts + sigma
   over a 10,000-point candidate grid + argmax) at 5 and at 30 measurements,
   BLAS threads as configured (the target) and limited to one. The accuracy
   runs (1-5, 7) use one BLAS thread: same figures, less wall time.
7. Robustness: the protocol for robot seeds 0-7 and two simulator settings.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.fileio import atomic_write_text, check_output  # noqa: E402
from runtime.kinematics import fk_point  # noqa: E402
from runtime.robot import load_robot  # noqa: E402
from trainer.calibration import error_stats  # noqa: E402
from trainer.gpr import GPRResidual  # noqa: E402
from trainer.identify import identify  # noqa: E402
from trainer.planner import PlanSession, PlanSettings, candidate_grid, run_auto, truth_on_holdout  # noqa: E402
from trainer.simulator import Region, SimConfig, SimulatedRobot  # noqa: E402

ROBOT = "kuka-kr300-r2500"
SUB_DEG = [(-30, 30), (-90, -50), (60, 110), (-30, 30), (30, 90), (-30, 30)]
SUB = Region(ranges=tuple((i, math.radians(lo), math.radians(hi)) for i, (lo, hi) in enumerate(SUB_DEG)),
             source="sub-workspace")
CONFIGS = {
    # name -> (SimConfig overrides, why)
    "4x": ({"compliance_max_urad": 400.0, "gear_amp_urad": 80.0},
           "4x the default gravity compliance and gear errors (the tests' setting)"),
    "paper-like": ({"compliance_max_urad": 600.0},
                   "6x the default compliance: geometric-only error ~ the paper's KR300 (0.46 / 0.80 mm)"),
}
MAIN = "4x"
N_ID = 100
N_HOLD = 200
N_CAND = 2000
N_MLP = 400
TARGET_MEAN_MM, TARGET_MAX_MM, TARGET_N, TARGET_ITER_S = 0.08, 0.20, 30, 0.5


def _stats(err_m) -> dict:
    s = error_stats(err_m)
    return {"mean": s["mean_mm"], "max": s["max_mm"]}


def _mlp(q_train, y_train, x_off, x_sc, *, choose: bool, params=None):
    """An MLP residual (tanh, L-BFGS); with ``choose`` the size / weight decay by a 20 % validation split."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor

    xs = (q_train - x_off) / x_sc
    y_off, y_sc = y_train.mean(axis=0), y_train.std(axis=0)
    ys = (y_train - y_off) / y_sc
    grid = [((20,), 1e-3), ((50,), 1e-3), ((30, 30), 1e-3), ((64, 64), 1e-3), ((30, 30), 1e-1), ((64, 64), 1e-1)]

    def fit(x, y, h, a):
        m = MLPRegressor(hidden_layer_sizes=h, activation="tanh", solver="lbfgs", alpha=a, max_iter=3000,
                         random_state=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            return m.fit(x, y)

    if choose:
        rng = np.random.default_rng(0)
        idx = rng.permutation(len(xs))
        nv = len(xs) // 5
        va, tr = idx[:nv], idx[nv:]
        scores = []
        for h, a in grid:
            m = fit(xs[tr], ys[tr], h, a)
            scores.append(float(np.mean((m.predict(xs[va]) - ys[va]) ** 2)))
        params = grid[int(np.argmin(scores))]
    m = fit(xs, ys, *params)

    def predict(q):
        return m.predict((q - x_off) / x_sc) * y_sc + y_off

    return predict, params


def protocol(robot, robot_seed: int, overrides: dict, *, baselines: bool, n_cand: int = N_CAND) -> dict:
    """One run of the protocol; returns every figure of the report."""
    from trainer.compensation import hybrid_compensate

    t0 = time.perf_counter()
    sim = SimulatedRobot(robot, SimConfig(robot_seed=robot_seed, **overrides))
    rng = np.random.default_rng(1)
    q_id = sim.sample_joints(N_ID, rng=rng)
    cal = identify(robot, sim.measure(q_id, "pose", rng=rng))
    model = cal.world_model()
    S = candidate_grid(robot, SUB.bounds(robot), n_cand, seed=0)
    session = PlanSession.create(robot, S, settings=PlanSettings(), calibration=cal)
    q_hold = sim.sample_joints(N_HOLD, rng=np.random.default_rng(2), region=SUB)
    p_true = sim.true_point(q_hold)
    truth = truth_on_holdout(sim, model, q_hold)
    run_auto(session, sim, rng=np.random.default_rng(5), truth=truth)
    gpr = session.fit()
    n = session.n_measured
    q_al, y_al = session.residuals()
    out = {
        "robot_seed": robot_seed,
        "n": n,
        "stopped": session.stop_reason,
        "history": session.history,
        "nominal": _stats(np.linalg.norm(p_true - fk_point(robot, q_hold), axis=1)),
        "geometric": _stats(np.linalg.norm(p_true - fk_point(model, q_hold), axis=1)),
        # the paper's Table VII row: geometric model vs MEASURED positions of the training set
        "geometric_training_measured": _stats(np.linalg.norm(y_al[:, :3], axis=1)),
        "hybrid": _stats(np.linalg.norm(p_true - fk_point(model, q_hold) - gpr.predict(q_hold)[:, :3], axis=1)),
        "kernel": gpr.describe(),
    }
    # after compensation: command q_cmd on the simulated robot, TRUE point vs the nominal target
    p_des = fk_point(robot, q_hold)
    comp = {"none": _stats(np.linalg.norm(sim.true_point(q_hold) - p_des, axis=1))}
    for name, res in (("geometric", None), ("hybrid", gpr.predict)):
        r = hybrid_compensate(model, q_hold, target_model=robot, residual=res)
        comp[name] = _stats(np.linalg.norm(sim.true_point(r.q_cmd) - p_des, axis=1))
        comp[name]["model_residual_um_max"] = float(r.pos_err_m.max() * 1e6)
    out["compensated"] = comp
    if baselines:
        x_off, x_sc = session._x_scaling
        rand = []
        for k in range(5):
            rr = np.random.default_rng(100 + k)
            q_r = sim.sample_joints(n, rng=rr, region=SUB)
            m = sim.measure(q_r, "point", rng=rr)
            g = GPRResidual(x_scaling=(x_off, x_sc), random_state=0).fit(q_r, m.p - fk_point(model, q_r))
            rand.append(_stats(np.linalg.norm(p_true - fk_point(model, q_hold) - g.predict(q_hold), axis=1)))
        out["gpr_random"] = rand
        rr = np.random.default_rng(200)
        q_r = sim.sample_joints(N_MLP, rng=rr, region=SUB)
        m = sim.measure(q_r, "point", rng=rr)
        pred400, params = _mlp(q_r, m.p - fk_point(model, q_r), x_off, x_sc, choose=True)
        out["mlp_400"] = _stats(np.linalg.norm(p_true - fk_point(model, q_hold) - pred400(q_hold), axis=1))
        out["mlp_params"] = {"hidden": list(params[0]), "alpha": params[1]}
        pred_same, _ = _mlp(q_al, y_al[:, :3], x_off, x_sc, choose=False, params=params)
        out["mlp_same"] = _stats(np.linalg.norm(p_true - fk_point(model, q_hold) - pred_same(q_hold), axis=1))
    out["seconds"] = time.perf_counter() - t0
    return out


def one_blas_thread():
    """Context: OpenBLAS on one thread (``threadpoolctl``), for the accuracy runs.

    Not a change of the figures (the protocol of robot_seed 0 gives the same numbers to the last digit
    with and without it), only of the wall time: SciPy >= 1.15's L-BFGS-B calls BLAS at every step and
    a multi-threaded OpenBLAS makes those calls slow on a busy machine (scipy issues 22438, 23191).
    The timing rows measure the iteration both ways.
    """
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def time_iteration(robot, *, reps: int, blas_threads: int | None = None) -> dict:
    """One active-learning iteration on a 10,000-point grid, at 5 and at 30 measurements.

    ``blas_threads``: run the iteration under ``threadpoolctl.threadpool_limits(blas_threads, "blas")``
    (None: as configured, what ``edgecomp plan`` does). SciPy >= 1.15's L-BFGS-B calls BLAS, and a
    multi-threaded OpenBLAS makes each of its steps slow on a busy machine (scipy issues 22438, 23191).
    """
    import contextlib

    sim = SimulatedRobot(robot, SimConfig(**CONFIGS[MAIN][0]))
    S = candidate_grid(robot, SUB.bounds(robot), 10_000, seed=0)
    out = {"n_candidates": int(S.shape[0]), "load_avg_1min": os.getloadavg()[0], "blas_threads": blas_threads}
    if blas_threads is None:
        limit = contextlib.nullcontext
    else:
        from threadpoolctl import threadpool_limits

        def limit():
            return threadpool_limits(limits=blas_threads, user_api="blas")
    for n in (5, 30):
        session = PlanSession.create(robot, S, settings=PlanSettings())
        idx = np.random.default_rng(n).choice(len(S), n, replace=False)
        session.add_measurements(sim.measure(S[idx], "point", rng=np.random.default_rng(0)))
        times = []
        for _ in range(reps):
            with limit():
                t = time.perf_counter()
                gpr = session.fit()
                sig = session.sigma_map(gpr)
                int(np.argmax(np.where(session._free(), sig, -np.inf)))
                times.append(time.perf_counter() - t)
        out[n] = {"median_s": statistics.median(times), "max_s": max(times), "min_s": min(times), "reps": reps}
    return out


def time_cli_auto() -> float:
    """Wall time of ``edgecomp plan auto`` on its defaults (simulator defaults, 2000 candidates)."""
    import contextlib
    import io

    from edgecomp.cli import main

    with tempfile.TemporaryDirectory() as d:
        region = Path(d) / "cell.toml"
        region.write_text("".join(f"q{i + 1} = [{lo}, {hi}]\n" for i, (lo, hi) in enumerate(SUB_DEG)))
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            rc = main(["plan", "auto", "--robot", ROBOT, "--region", str(region)])
        dt = time.perf_counter() - t
    if rc != 0:
        raise RuntimeError(f"plan auto exited with {rc}")
    return dt


def passes(r: dict) -> bool:
    return (r["stopped"] or "").startswith("sigma spread") and r["n"] <= TARGET_N and \
        r["hybrid"]["mean"] <= TARGET_MEAN_MM and r["hybrid"]["max"] <= TARGET_MAX_MM


def _mm(s: dict) -> str:
    return f"{s['mean']:.3f} | {s['max']:.3f}"


def markdown(main: dict, timing: dict, sweep: dict, auto_s: float | None, elapsed: float, quick: bool,
             timing_1: dict | None = None) -> str:
    over, why = CONFIGS[MAIN]
    L = ["# Hybrid GPR with active learning on the simulated KR300 (hybrid-gpr paper, Tables I and VII)", "",
         f"Produced by `python bench/gpr.py{' --quick' if quick else ''}` in {elapsed:.0f} s on {platform.machine()}, "
         f"python {platform.python_version()}, {os.cpu_count()} cores.", "",
         "## Setting", "",
         f"- Robot: simulated `{ROBOT}`, robot_seed 0, `SimConfig({', '.join(f'{k}={v:g}' for k, v in over.items())})`: "
         f"{why}.",
         "- Why not the simulator's default: with `SimConfig()` the identified geometry alone already leaves only "
         "~0.09 mm mean / 0.14 mm max TRUE error in this sub-workspace (docs/simulator.md: floor 0.094 mm over the "
         "workspace), i.e. below the 0.20 mm max target and about the 0.08 mm mean target, so the protocol would show "
         "nothing. The paper's KR300 kept 0.46 mm mean / 0.80 mm max after geometric calibration (Table VII, "
         "measured on its training set); the row *geometric model vs measured training points* below is the "
         "like-for-like figure. `SimConfig` defaults are unchanged (other tests depend on them).",
         f"- Geometry identified first from {N_ID} simulated 6D poses over the whole workspace (LM).",
         "- Sub-workspace (deg): " + ", ".join(f"q{i + 1} [{lo}, {hi}]" for i, (lo, hi) in enumerate(SUB_DEG)) + ".",
         f"- Active learning: {N_CAND} candidates, 5 Halton initial points, `PlanSettings()` defaults "
         f"(window {PlanSettings().window}, tol {PlanSettings().tol:g}, min_points {PlanSettings().min_points}); "
         "GPR: Matérn 1.5 with one length scale per joint + fitted white noise; tracker points with the simulator's "
         "noise (0.015 mm repeatability, 15 µm + 5 µm/m).",
         f"- Errors: TRUE (noise-free) 3D position errors on {N_HOLD} held-out targets sampled uniformly in the "
         "sub-workspace.", "",
         "## Result (robot_seed 0)", "",
         f"Active learning stopped by itself after **{main['n']} measurements** ({main['stopped']}).", "",
         "| method | training points | mean [mm] | max [mm] |", "|---|---:|---:|---:|",
         f"| nominal model | – | {_mm(main['nominal'])} |",
         f"| identified geometric model | {N_ID} poses (whole workspace) | {_mm(main['geometric'])} |",
         f"| geometric model vs *measured* training points (paper Table VII: 0.4607 / 0.8012) | {main['n']} | "
         f"{_mm(main['geometric_training_measured'])} |",
         f"| **hybrid: geometric + GPR, active learning** (paper: 0.0803 / 0.1819 with 24) | {main['n']} | "
         f"**{main['hybrid']['mean']:.3f}** | **{main['hybrid']['max']:.3f}** |"]
    if "gpr_random" in main:
        gr = main["gpr_random"]
        means, maxs = [g["mean"] for g in gr], [g["max"] for g in gr]
        L += [f"| hybrid, GPR on random points (5 draws: mean of the draws; range) | {main['n']} | "
              f"{np.mean(means):.3f} ({min(means):.3f}–{max(means):.3f}) | {np.mean(maxs):.3f} "
              f"({min(maxs):.3f}–{max(maxs):.3f}) |",
              f"| hybrid, MLP on the active learner's points | {main['n']} | {_mm(main['mlp_same'])} |",
              f"| hybrid, MLP on random points (paper's 'ANN, 400 data') | {N_MLP} | {_mm(main['mlp_400'])} |"]
    c = main["compensated"]
    L += ["", f"Final kernel (standardised units): `{main['kernel']}`.", ""]
    if "mlp_params" in main:
        L += [f"MLP: tanh, L-BFGS, hidden {tuple(main['mlp_params']['hidden'])}, weight decay "
              f"{main['mlp_params']['alpha']:g}, chosen on a 20 % validation split of the 400 points (the same for "
              "the MLP on the active learner's points).", ""]
    L += ["Paper, Table I (iiwa data set): proposed 0.1003 / 0.2079 mm (26 points), ANN same data 0.2267 / 0.5098, "
          "ANN 400 random 0.1091 / 0.2242, GPR 26 random 0.1767 / 0.3818.", "",
          "### After compensation (the robot commanded `hybrid_compensate`'s q_cmd)", "",
          "TRUE point reached vs the nominal pose the program was written on, same 200 targets "
          "(`trainer/compensation.py`, position-only chord-Newton, 4 steps):", "",
          "| commanded | mean [mm] | max [mm] |", "|---|---:|---:|",
          f"| q itself (no compensation) | {_mm(c['none'])} |",
          f"| geometric compensation | {_mm(c['geometric'])} |",
          f"| hybrid compensation (geometric + GPR) | {_mm(c['hybrid'])} |", "",
          f"The iteration's own residual (model space) is at most {c['hybrid']['model_residual_um_max']:.2g} µm; the "
          "reached error is the model error at the command.", "",
          "## One active-learning iteration, 10,000-point grid", "",
          "GPR fit (L-BFGS-B, 2 restarts) + sigma over the grid + argmax; "
          f"{timing[5]['reps']} repetitions each:", "",
          "| measurements | median [s] | min [s] | max [s] | target |", "|---:|---:|---:|---:|---|"]
    for n in (5, 30):
        t = timing[n]
        L.append(f"| {n} | {t['median_s']:.3f} | {t['min_s']:.3f} | {t['max_s']:.3f} | ≤ {TARGET_ITER_S} s |")
    L.append("")
    if timing_1 is not None:
        L += [f"The same with OpenBLAS limited to {timing_1['blas_threads']} thread (`threadpoolctl`): median "
              + ", ".join(f"{timing_1[n]['median_s']:.3f} s at {n}" for n in (5, 30))
              + " measurements. SciPy >= 1.15's L-BFGS-B calls BLAS at every step, and with a multi-threaded "
              "OpenBLAS on a busy machine those tiny calls cost more than the fit itself (scipy issues 22438, "
              "23191; botorch wraps its fits in `threadpool_limits(1, 'blas')` for the same reason).", ""]
    if auto_s is not None:
        L += [f"`edgecomp plan auto --robot {ROBOT} --region cell.toml` (its defaults: simulator defaults, "
              f"50 identification poses, {N_CAND} candidates): {auto_s:.1f} s wall.", ""]
    if sweep:
        L += ["## Robustness over simulated robots (robot_seed 0-7)", "",
              "The same protocol (no baselines) for eight robot instances and two simulator settings. "
              "'pass' = stopped by the spread rule with ≤ 30 measurements and TRUE mean ≤ 0.08 mm, max ≤ 0.20 mm.", ""]
        for cname, runs in sweep.items():
            over_c, why_c = CONFIGS[cname]
            L += [f"### {cname}: {why_c}", "",
                  "| robot_seed | geometric mean / max [mm] | measurements at stop | hybrid mean [mm] | hybrid max [mm] | pass |",
                  "|---:|---|---:|---:|---:|---|"]
            for r in runs:
                L.append(f"| {r['robot_seed']} | {r['geometric']['mean']:.3f} / {r['geometric']['max']:.3f} | {r['n']} | "
                         f"{r['hybrid']['mean']:.3f} | {r['hybrid']['max']:.3f} | {'pass' if passes(r) else 'FAIL'} |")
            L += ["", f"{sum(passes(r) for r in runs)} of {len(runs)} pass.", ""]
    L += ["## Notes", "",
          "- The stopping rule: the spread (std over the candidates) of the GPR's latent position sigma must have "
          "moved by at most `tol` (relative) over the last `window` steps; it is not tested before `min_points` "
          "measurements. Without that guard the spread shows false plateaus at 13-17 measurements on several of "
          "these robots (the hyper-parameters, refitted every step, still jump), the early stop the paper warns of "
          "(V-A); with window 5 or tol 0.05 and no guard the sessions run to 33-45 measurements instead (an offline "
          "analysis of 24 sessions run to 40-45 points while tuning, not repeated by this script). The spread here "
          "decays slowly (2-3 % per step around 25 points) rather than stopping, so where the rule fires is "
          "sensitive: see the robustness tables.",
          ] + _observations(main, sweep) + [
          "- The max over 200 held-out targets is a stricter figure than the paper's max over 30 validation points.",
          f"- Load average (1 min) when the timings were taken: {timing['load_avg_1min']:.1f} on "
          f"{os.cpu_count()} cores (other jobs shared the machine).",
          "- History of the main run (n: sigma max / sigma spread / TRUE mean / TRUE max, mm):", ""]
    hist = main["history"]
    L.append("  " + "; ".join(f"{h['n']}: {h['sigma_max_mm']:.3f} / {h['sigma_spread_mm']:.4f} / "
                              f"{h['true_mean_mm']:.3f} / {h['true_max_mm']:.3f}" for h in hist))
    return "\n".join(L) + "\n"


def _observations(main: dict, sweep: dict) -> list[str]:
    """Notes that depend on the run's figures."""
    out = []
    n, al = main["n"], main["hybrid"]
    if "gpr_random" in main:
        gr = main["gpr_random"]
        rmean, rmax = np.mean([g["mean"] for g in gr]), np.mean([g["max"] for g in gr])
        out.append(f"- Active learning vs {n} random points (GPR, mean of 5 draws): mean {al['mean']:.3f} vs "
                   f"{rmean:.3f} mm, max {al['max']:.3f} vs {rmax:.3f} mm"
                   + ("; the gain of choosing max-sigma points is on the max error, not on the mean."
                      if al["max"] < rmax and abs(al["mean"] - rmean) < 0.1 * rmean else "."))
        m400, msame = main["mlp_400"], main["mlp_same"]
        s = (f"- MLP on {N_MLP} random points: {m400['mean']:.3f} / {m400['max']:.3f} mm; on the active learner's "
             f"{n} points: {msame['mean']:.3f} / {msame['max']:.3f} mm (hybrid GPR {al['mean']:.3f} / {al['max']:.3f}).")
        if m400["mean"] < al["mean"]:
            s += (f" Unlike the paper (Table I) the {N_MLP}-point MLP beats the {n}-point GPR here: the simulated "
                  "residual is smooth and its noise small (~0.03 mm per axis), so many more data pay; why the "
                  "paper's ANN did worse the paper does not let us tell.")
        out.append(s)
    pl = sweep.get("paper-like")
    if pl:
        r = pl[0]
        out.append(f"- The paper-like setting, robot_seed 0: {r['n']} measurements, {r['hybrid']['mean']:.3f} / "
                   f"{r['hybrid']['max']:.3f} mm ({'pass' if passes(r) else 'FAIL'}); the tests use the 4x "
                   "setting, whose geometric-only error is about 75 % of the paper's robot, for margin.")
    return out


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench`` (quick: fewer timing repetitions, no sweep over robot seeds).

    The pass/fail rows are the protocol on robot_seed 0 (the must-show). The full run adds the
    same protocol for robot seeds 0-7 as an informational row.
    """
    robot = load_robot(ROBOT)
    with one_blas_thread():
        main = protocol(robot, 0, CONFIGS[MAIN][0], baselines=False)
    reps = 3 if quick else 7
    timing = time_iteration(robot, reps=reps)
    timing_1 = time_iteration(robot, reps=reps, blas_threads=1)
    note = f"simulated KR300, SimConfig({', '.join(f'{k}={v:g}' for k, v in CONFIGS[MAIN][0].items())}), robot_seed 0"
    rows = []
    for n in (5, 30):
        v = timing[n]["median_s"]
        row = {"name": f"AL iteration, 10,000-point grid, {n} points", "value": v, "unit": "s",
               "target": TARGET_ITER_S, "pass": v <= TARGET_ITER_S}
        if n == 5:
            row["note"] = (f"median of {reps}: GPR fit (L-BFGS-B, 2 restarts) + sigma over 10,000 candidates + argmax, "
                           f"BLAS threads as configured; load average {timing['load_avg_1min']:.1f} on "
                           f"{os.cpu_count()} cores")
        rows.append(row)
    rows.append({"name": "AL iteration, 30 points, 1 BLAS thread", "value": timing_1[30]["median_s"], "unit": "s",
                 "target": None, "pass": None,
                 "note": f"the same under threadpool_limits(1, 'blas'): {timing_1[5]['median_s']:.3f} s at 5 points; "
                         "SciPy >= 1.15's L-BFGS-B calls BLAS every step, slow with multi-threaded OpenBLAS on a "
                         "busy machine (scipy issues 22438, 23191)"})
    rows += [
        {"name": "AL measurements at the stop", "value": main["n"], "unit": "", "target": TARGET_N,
         "pass": main["n"] <= TARGET_N and (main["stopped"] or "").startswith("sigma spread"),
         "note": f"{note}; stopped: {main['stopped']}"},
        {"name": "hybrid TRUE mean error", "value": main["hybrid"]["mean"], "unit": "mm", "target": TARGET_MEAN_MM,
         "pass": main["hybrid"]["mean"] <= TARGET_MEAN_MM,
         "note": f"200 held-out targets in the sub-workspace; geometric model alone {main['geometric']['mean']:.3f} / "
                 f"{main['geometric']['max']:.3f} mm, nominal {main['nominal']['mean']:.3f} / "
                 f"{main['nominal']['max']:.3f} mm (mean / max)"},
        {"name": "hybrid TRUE max error", "value": main["hybrid"]["max"], "unit": "mm", "target": TARGET_MAX_MM,
         "pass": main["hybrid"]["max"] <= TARGET_MAX_MM},
        {"name": "hybrid compensation: TRUE mean reached", "value": main["compensated"]["hybrid"]["mean"],
         "unit": "mm", "target": None, "pass": None,
         "note": f"the simulated robot commanded hybrid_compensate's q_cmd, vs the nominal pose: max "
                 f"{main['compensated']['hybrid']['max']:.3f} mm; no compensation "
                 f"{main['compensated']['none']['mean']:.3f} mm mean"},
    ]
    if not quick:
        with one_blas_thread():
            runs = [main] + [protocol(robot, seed, CONFIGS[MAIN][0], baselines=False) for seed in range(1, 8)]
        ok = [passes(r) for r in runs]
        rows.append({"name": f"robot seeds 0-{len(runs) - 1} passing the protocol", "value": sum(ok),
                     "unit": f"of {len(runs)}", "target": None, "pass": None,
                     "note": f"{MAIN} setting, robot seed: measurements, TRUE mean / max; " + ", ".join(
                         f"{r['robot_seed']}: {r['n']} pts {r['hybrid']['mean']:.3f} / {r['hybrid']['max']:.3f} mm "
                         f"{'pass' if p else 'FAIL'}" for r, p in zip(runs, ok))})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write the markdown here (atomically) instead of stdout")
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    ap.add_argument("--quick", action="store_true", help="robot seed 0 only, fewer timing repetitions")
    args = ap.parse_args(argv)
    if args.out:
        try:
            check_output(args.out, force=args.force)  # before the minutes of work, not after them
        except OSError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    robot = load_robot(ROBOT)
    print("protocol, robot_seed 0 ...", file=sys.stderr, flush=True)
    with one_blas_thread():
        main_run = protocol(robot, 0, CONFIGS[MAIN][0], baselines=True)
    print(f"  {main_run['n']} measurements, hybrid {main_run['hybrid']}, {main_run['seconds']:.0f} s", file=sys.stderr)
    print("timing ...", file=sys.stderr, flush=True)
    timing = time_iteration(robot, reps=3 if args.quick else 7)
    timing_1 = time_iteration(robot, reps=3 if args.quick else 7, blas_threads=1)
    auto_s = None if args.quick else time_cli_auto()
    sweep = {}
    if not args.quick:
        for cname, (over, _) in CONFIGS.items():
            sweep[cname] = []
            for seed in range(8):
                with one_blas_thread():
                    r = main_run if (cname == MAIN and seed == 0) else protocol(robot, seed, over, baselines=False)
                sweep[cname].append(r)
                print(f"  {cname} seed {seed}: n {r['n']}, hybrid {r['hybrid']}", file=sys.stderr, flush=True)
    text = markdown(main_run, timing, sweep, auto_s, time.perf_counter() - t0, args.quick, timing_1)
    if args.out:
        atomic_write_text(args.out, text, force=args.force)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
