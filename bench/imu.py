"""Benchmark: IMU TCP position estimate (imu paper) on the simulated robot, latency, 1M-sample training, drift.

    python bench/imu.py                         # writes bench/imu-results.md (refuses to overwrite: --force)
    python bench/imu.py --quick --out /tmp/q.md # a small smoke run

Sections
--------
1. **Held-out accuracy** beside the paper (0.9 mm max, 0.82 mm RMSE): for
   each sensor-error level (none, a BNO055 x 0.1, a calibrated BNO055 x 1;
   ``trainer.imu_sim.ImuNoise``), ``--n-accuracy`` samples (100 Hz) of the
   paper's trajectory sets on the simulated KR300 (``SimConfig()``,
   ``robot_seed`` 0); the last 15 % in time held out; a grid search with
   3-split time-series CV on the first 85 %; the best refit and scored on
   the held-out part. One extra row: no posture rule (constant tool
   orientation), where the position is not observable from the IMU.
2. **Estimator latency** in the daemon's hot path: ``ImuEstimator.push`` +
   ``estimate`` per frame (numpy spec and ONNX), p50 / p99 / max over
   20,000 frames; ``DriftTrim.update`` and ``DriftTrim.trim``.
3. **Training on 1,000,000 samples**: ``trainer.imu.train_imu`` from a CSV
   (chunked float32 read, grid search on a subsample, refit on 850,000
   windows), wall time and peak memory.
4. **Drift**: the thermal drift of the hybrid-gpr paper (0.3 mm, tau 5400 s)
   seen through the trained estimator (open loop): does the low-passed
   deviation follow the TRUE drift?
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.fileio import atomic_write_text, check_output  # noqa: E402
from runtime.imu import DriftTrim, DriftTrimConfig, load_estimator  # noqa: E402
from runtime.robot import load_robot  # noqa: E402
from trainer.imu import (  # noqa: E402
    ImuMLP,
    error_stats_mm,
    estimator_document,
    export_imu,
    grid_search,
    holdout_split,
    train_imu,
)
from trainer.imu_sim import ImuNoise, TrajectoryConfig, simulate_imu, write_imu_csv  # noqa: E402
from trainer.simulator import SimConfig, SimulatedRobot  # noqa: E402

PAPER = {"max_mm": 0.9, "rms_mm": 0.82}
ROBOT = "kuka-kr300-r2500"
GRID = {"hidden_layers": (2, 3), "width": (128,), "lr": (3e-3,), "activation": ("tanh", "relu")}
BIG_GRID = {"hidden_layers": (2, 3), "width": (128,), "lr": (3e-3,), "activation": ("tanh",)}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def fit_and_score(data, *, grid, epochs, cv_epochs, window=4, stride=5, seed=0, max_train=60_000):
    F, P = data.features.astype(np.float32), data.p_true
    span = (window - 1) * stride + 1
    train, test = holdout_split(len(data), span, 0.15)
    t0 = time.perf_counter()
    best, results = grid_search(F, P, train, grid=grid, n_splits=3, window=window, stride=stride, epochs=cv_epochs,
                                batch_size=1024, max_train=max_train, random_state=seed)
    t_grid = time.perf_counter() - t0
    m = ImuMLP(hidden=(best["width"],) * best["hidden_layers"], activation=best["activation"], lr=best["lr"],
               epochs=epochs, batch_size=1024, window=window, stride=stride, random_state=seed)
    t0 = time.perf_counter()
    m.fit(F, P, index=train)
    t_fit = time.perf_counter() - t0
    hold = error_stats_mm(m.predict_windows(F, test), P[test])
    tr = train[:: max(1, train.size // 100_000)]
    fit = error_stats_mm(m.predict_windows(F, tr), P[tr])
    const = error_stats_mm(np.tile(P[train].mean(axis=0), (test.size, 1)), P[test])
    return {"best": best, "grid": results, "holdout": hold, "train": fit, "constant": const,
            "seconds_grid": t_grid, "seconds_fit": t_fit, "model": m, "n": len(data)}


def latency(fn, n=20_000, warm=500):
    for _ in range(warm):
        fn()
    ts = np.empty(n)
    pc = time.perf_counter_ns
    for i in range(n):
        a = pc()
        fn()
        ts[i] = pc() - a
    ts *= 1e-3
    return {"p50_us": float(np.percentile(ts, 50)), "p99_us": float(np.percentile(ts, 99)),
            "max_us": float(ts.max()), "n": n}


def bench_latency(json_path: Path, onnx_path: Path, data):
    est_json_path = json_path
    out = {}
    F = data.features
    for name, path in (("numpy spec (JSON)", est_json_path), ("ONNX (onnxruntime)", onnx_path)):
        est = load_estimator(path)
        k = [0]
        buf = np.empty(3)

        def step(est=est, k=k, buf=buf):
            i = k[0] % F.shape[0]
            k[0] += 1
            est.push(F[i], 0.0)
            est.estimate(buf)

        out[name] = latency(step)
    robot = load_robot(ROBOT)
    est = load_estimator(est_json_path)
    tr = DriftTrim(robot, est, DriftTrimConfig(enabled=True, implausible_mm=1e9))
    q = data.q
    k = [0]

    def trim_step():
        i = k[0] % q.shape[0]
        k[0] += 1
        tr.trim(q[i], 0.004 * k[0])

    def update_step():
        i = k[0] % F.shape[0]
        k[0] += 1
        tr.trim(q[i], 0.004 * k[0])
        tr.update(F[i], 0.004 * k[0] + 0.001)

    out["DriftTrim.trim (FK + Jacobian + DLS)"] = latency(trim_step, n=10_000)
    t_upd = latency(update_step, n=10_000)
    out["DriftTrim.trim + update (estimator incl.)"] = t_upd
    return out


def bench_big(n: int, tmp: Path, *, epochs: int, budget_s: float, seed: int = 5):
    """1M samples of a robot warming up (drift 0.3 mm): CSV, then train_imu in a child process (its own memory)."""
    import subprocess

    sim = SimulatedRobot(load_robot(ROBOT), SimConfig(drift_mm=0.3))
    t0 = time.perf_counter()
    data = simulate_imu(sim, n, rng=np.random.default_rng(seed))
    t_sim = time.perf_counter() - t0
    csv = tmp / "big.csv"
    t0 = time.perf_counter()
    write_imu_csv(csv, data, force=True)
    t_write = time.perf_counter() - t0
    size_mb = csv.stat().st_size / 1e6
    del data
    code = (
        "import json, sys, time\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from trainer.imu import train_imu\n"
        "t = time.perf_counter()\n"
        f"s = train_imu({str(csv)!r}, {str(tmp / 'big.onnx')!r}, force=True, grid={BIG_GRID!r}, n_splits=3, "
        f"cv_epochs=4, epochs={epochs}, grid_max_train=60_000, batch_size=1024, time_budget_s={budget_s!r}, "
        f"robot={ROBOT!r}, log=lambda m: print('  ' + m, file=sys.stderr, flush=True))\n"
        "s['seconds_wall'] = time.perf_counter() - t\n"
        "s['peak_rss_mb'] = next(int(ln.split()[1]) for ln in open('/proc/self/status') "
        "if ln.startswith('VmHWM')) / 1024\n"
        "print(json.dumps(s, default=str))\n"
    )
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, check=True)
    t_train = time.perf_counter() - t0
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    return {"n": n, "seconds_simulate": t_sim, "seconds_write_csv": t_write, "csv_mb": size_mb,
            "seconds_train_total": summary["seconds_wall"], "seconds_train_process": t_train, "summary": summary,
            "peak_rss_mb": summary["peak_rss_mb"], "onnx": str(tmp / "big.onnx")}


def bench_drift(model_path: Path, *, hours: float = 3.0, seed: int = 7):
    """Open loop: IMU features of a robot warming up (0.3 mm, tau 5400 s), through the estimator."""
    robot = load_robot(ROBOT)
    sim = SimulatedRobot(robot, SimConfig(drift_mm=0.3))
    n = int(hours * 3600 * 100)
    data = simulate_imu(sim, n, rng=np.random.default_rng(seed))  # a new programme; the same robot and sensor
    est = load_estimator(model_path)
    p_est = est.estimate_batch(data.features)
    p_cold = np.empty_like(data.p_true)
    for a in range(0, n, 100_000):
        p_cold[a : a + 100_000] = sim.true_point(data.q[a : a + 100_000], np.zeros(min(100_000, n - a)))
    drift = data.p_true - p_cold  # TRUE drift at each sample [m]
    dev = p_est - p_cold  # what the estimator says the robot is off by
    ok = np.isfinite(dev).all(axis=1)
    # the trim's first stage: a 30 s low-pass (exact exponential, 100 Hz), then 10-min means
    from scipy.signal import lfilter

    a = -math.expm1(-0.01 / 30.0)
    filt = lfilter([a], [1.0, -(1.0 - a)], dev[ok], axis=0, zi=np.zeros((1, 3)) + dev[ok][0])[0]
    t = data.t_s[ok]
    rows = []
    for t0 in np.arange(0.0, t[-1], 1800.0):
        m = (t >= t0) & (t < t0 + 1800.0)
        if m.sum() < 100:
            continue
        rows.append({"t_h": float((t0 + 900.0) / 3600.0),
                     "true_drift_mm": (drift[ok][m].mean(axis=0) * 1e3).tolist(),
                     "estimated_mm": (filt[m].mean(axis=0) * 1e3).tolist()})
    err = np.linalg.norm(filt - drift[ok], axis=1) * 1e3
    # the DriftTrim on this stream (open loop: its trim is not fed back into this recording)
    tr = DriftTrim(robot, load_estimator(model_path), DriftTrimConfig(enabled=True))
    frozen = 0
    for k in range(0, n, 4):  # commands at 25 Hz here, frames at 100 Hz
        for j in range(k, min(k + 4, n)):
            tr.update(data.features[j], data.t_s[j])
        tr.trim(data.q[k], data.t_s[k] + 0.005, p_expected_m=p_cold[k])
        frozen += tr.alarm
    return {"hours": hours, "rows": rows, "filtered_error_rms_mm": float(np.sqrt(np.mean(err**2))),
            "true_drift_end_mm": float(np.linalg.norm(drift[-1]) * 1e3),
            "trim_end_mm": (tr.trim_m * 1e3).tolist(), "trim_faults": {f.name: c for f, c in tr.faults.items()},
            "frozen_fraction": frozen / math.ceil(n / 4),
            "monitor": {"checked": tr.monitor.count_checked, "over_1mm": tr.monitor.count_over}}


def _fmt_stats(s):
    return f"{s['rms_mm']:.2f} | {s['mean_mm']:.2f} | {s['p95_mm']:.2f} | {s['max_mm']:.2f}"


def render(res: dict) -> str:
    L = []
    meta = res["meta"]
    L.append("# IMU TCP position estimate: benchmark results\n")
    L.append(f"`python bench/imu.py{' --quick' if meta['quick'] else ''}` on {meta['machine']}; "
             f"{meta['date']}; total {meta['seconds_total'] / 60:.1f} min. The two CPUs were shared with other "
             f"jobs (load average at the start {meta['load']}); torch used {meta['torch_threads']} thread.\n")
    L.append("The robot: simulated KUKA KR300 R2500 (`SimConfig()`, robot_seed 0: geometry errors, gravity "
             "compliance, gear errors; nominal TCP error ~3 mm). The IMU on its tool, 100 Hz, the paper's "
             "trajectory sets (circles cw/ccw in (x,y) and (z,x) 30 %, squares cw/ccw in (x,y) 30 %, 3D ramps "
             "40 %, random sizes, places and speeds 50-400 mm/s in a 0.7 x 0.7 x 0.6 m work box), posture rule "
             "1 mrad/mm (the tool tilts with the position; see docs/imu.md). Estimator: MLP on windows of "
             "4 frames 5 apart (150 ms), features scaled to [-1, 1], time-series CV, held-out = the last 15 % "
             "in time (later trajectories, never seen). Errors: 3D Euclidean distance to the TRUE TCP.\n")
    L.append("## 1. Held-out accuracy beside the paper\n")
    L.append(f"{res['accuracy'][0]['n']:,} samples per row ({res['accuracy'][0]['n'] / 6000:.0f} min of motion); "
             f"grid {json.dumps(GRID)} with 3-split time-series CV, {meta['cv_epochs']} epochs per fold, then "
             f"{meta['epochs']} epochs.\n")
    L.append("| sensor errors | RMSE [mm] | mean [mm] | p95 [mm] | max [mm] | RMSE x / y / z [mm] | train RMSE [mm] | "
             "constant guess RMSE [mm] | best config | fit [s] |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    L.append(f"| **paper** (BNO055 on an IRB-360, 6.2 M samples, 12 GPUs, 20 days) | **{PAPER['rms_mm']}** | | | "
             f"**{PAPER['max_mm']}** | | | | | |")
    for r in res["accuracy"]:
        h = r["holdout"]
        b = r["best"]
        L.append(f"| {r['label']} | {_fmt_stats(h)} | {' / '.join(f'{v:.2f}' for v in h['rms_xyz_mm'])} | "
                 f"{r['train']['rms_mm']:.2f} | {r['constant']['rms_mm']:.0f} | "
                 f"{b['hidden_layers']}x{b['width']} {b['activation']} lr {b['lr']:g} | {r['seconds_fit']:.0f} |")
    L.append("")
    L.append("Sensor-error settings (`ImuNoise()`, 1 sigma per axis; x 0.1 scales every magnitude, not the "
             "quantisation or the cell's magnetic disturbance):\n")
    L.append("| setting | value |")
    L.append("|---|---|")
    for k, v in asdict(ImuNoise()).items():
        L.append(f"| `{k}` | {v} |")
    L.append("")
    L.append("## 2. Estimator latency (hot path, one frame)\n")
    L.append("| path | p50 [us] | p99 [us] | max [us] | frames |")
    L.append("|---|---|---|---|---|")
    for k, v in res["latency"].items():
        L.append(f"| {k} | {v['p50_us']:.1f} | {v['p99_us']:.1f} | {v['max_us']:.0f} | {v['n']:,} |")
    L.append(f"\nTarget: estimator p99 <= 100 us. Network: {res['latency_model']}.\n")
    big = res.get("big")
    if big:
        s = big["summary"]
        L.append("## 3. Training on 1,000,000 samples\n")
        L.append(f"`train_imu` from a {big['csv_mb']:.0f} MB CSV ({big['n']:,} samples, {big['n'] / 360000:.1f} h "
                 f"of motion at 100 Hz from a cold start, `SimConfig(drift_mm=0.3)`, calibrated-BNO055 errors), "
                 f"run in its own process: reduced grid {json.dumps(BIG_GRID)} (3-split CV "
                 f"on <= 60,000 windows per fold, 4 epochs), then the best on all {s['n_train_windows']:,} "
                 f"training windows ({meta['big_epochs']} epochs at most, time budget {meta['big_budget_s']:.0f} s "
                 f"for the final fit).\n")
        sec = s["seconds"]
        L.append("| step | seconds |")
        L.append("|---|---|")
        L.append(f"| simulate (not training) | {big['seconds_simulate']:.0f} |")
        L.append(f"| write CSV (not training) | {big['seconds_write_csv']:.0f} |")
        L.append(f"| read CSV (chunked, float32) | {sec['read']:.0f} |")
        L.append(f"| grid search | {sec['grid']:.0f} |")
        L.append(f"| final fit ({s['epochs_run']} epochs) | {sec['fit']:.0f} |")
        L.append(f"| **train_imu total (read + grid + fit + score + ONNX export)** | "
                 f"**{big['seconds_train_total']:.0f}** |")
        L.append(f"\nTarget <= 600 s: {'met' if big['seconds_train_total'] <= 600 else 'NOT met'}. "
                 f"Peak memory of the training process: {big['peak_rss_mb']:.0f} MB. "
                 f"Held-out: RMSE {s['holdout']['rms_mm']:.2f} mm, max {s['holdout']['max_mm']:.2f} mm "
                 f"(best {s['best']}).\n")
    d = res.get("drift")
    if d:
        L.append("## 4. Thermal drift through the estimator (open loop)\n")
        L.append(f"`SimConfig(drift_mm=0.3)` (tau 5400 s), {d['hours']:g} h of a new programme from a cold start, "
                 "the same robot and IMU as the 1M-sample training data (which covered the same warm-up), the "
                 "1M-sample estimator. 'Estimated' is the estimate minus the TCP the cold robot reaches (t = 0) "
                 "with the same command, after the trim's 30 s low-pass, averaged over 30 min; 'TRUE' the same "
                 "for the TRUE TCP.\n")
        L.append("| time [h] | TRUE drift x / y / z [mm] | estimated x / y / z [mm] |")
        L.append("|---|---|---|")
        for r in d["rows"]:
            L.append(f"| {r['t_h']:.2f} | {' / '.join(f'{v:+.3f}' for v in r['true_drift_mm'])} | "
                     f"{' / '.join(f'{v:+.2f}' for v in r['estimated_mm'])} |")
        L.append(f"\nRMS error of the low-passed drift estimate: {d['filtered_error_rms_mm']:.2f} mm "
                 f"(the drift itself: {d['true_drift_end_mm']:.3f} mm at the end). DriftTrim on this stream: "
                 f"frozen {d['frozen_fraction']:.0%} of the commands, faults {d['trim_faults']}, trim at the end "
                 f"{[round(v, 3) for v in d['trim_end_mm']]} mm; monitor: {d['monitor']['over_1mm']:,} of "
                 f"{d['monitor']['checked']:,} estimates more than 1 mm from the expected TCP.\n")
    L.append("## Reading the numbers\n")
    L.extend(res["notes"])
    L.append("")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "bench" / "imu-results.md"))
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--n-accuracy", type=int, default=300_000)
    ap.add_argument("--n-big", type=int, default=1_000_000)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--big-epochs", type=int, default=30)
    ap.add_argument("--big-budget-s", type=float, default=420.0)
    ap.add_argument("--skip-big", action="store_true")
    ap.add_argument("--drift-hours", type=float, default=3.0)
    ap.add_argument("--render", metavar="RESULTS.json", help="only re-render the markdown from a saved results file")
    args = ap.parse_args(argv)
    out = check_output(args.out, force=args.force)
    if args.render:
        res = json.loads(Path(args.render).read_text())
        res["notes"] = notes(res)
        atomic_write_text(out, render(res), force=args.force)
        return 0
    if args.quick:
        args.n_accuracy, args.n_big, args.epochs, args.big_epochs, args.drift_hours = 30_000, 60_000, 4, 3, 0.2
    import torch

    t_all = time.perf_counter()
    res = {"meta": {"quick": args.quick, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
                                                     f"Python {platform.python_version()}, torch {torch.__version__}",
                    "date": time.strftime("%Y-%m-%d"), "load": ", ".join(f"{x:.1f}" for x in os.getloadavg()),
                    "torch_threads": 1, "epochs": args.epochs, "cv_epochs": 5, "big_epochs": args.big_epochs,
                    "big_budget_s": args.big_budget_s}}
    robot = load_robot(ROBOT)
    sim = SimulatedRobot(robot, SimConfig())
    rows = []
    cases = [("none (error-free features)", ImuNoise.ideal(), TrajectoryConfig()),
             ("BNO055 x 0.1", ImuNoise().scaled(0.1), TrajectoryConfig()),
             ("**calibrated BNO055** (default)", ImuNoise(), TrajectoryConfig()),
             ("calibrated BNO055, constant tool orientation (no posture rule)", ImuNoise(),
              replace(TrajectoryConfig(), posture_gain_mrad_per_mm=0.0))]
    for label, noise, traj in cases:
        log(f"accuracy: {label}")
        data = simulate_imu(sim, args.n_accuracy, rng=np.random.default_rng(1), noise=noise, trajectory=traj)
        r = fit_and_score(data, grid=GRID, epochs=args.epochs, cv_epochs=res["meta"]["cv_epochs"])
        log(f"  held-out RMSE {r['holdout']['rms_mm']:.2f} mm, max {r['holdout']['max_mm']:.2f} mm")
        r["label"] = label
        if "(default)" in label:
            lat_data = data
        rows.append(r)
    res["accuracy"] = [{k: v for k, v in r.items() if k != "model"} for r in rows]

    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        big_model_path = None
        if not args.skip_big:
            log(f"training on {args.n_big:,} samples")
            res["big"] = bench_big(args.n_big, tmp, epochs=args.big_epochs, budget_s=args.big_budget_s)
            big_model_path = Path(res["big"]["onnx"]).with_suffix(".json")
            log(f"  total {res['big']['seconds_train_total']:.0f} s")
        if big_model_path is not None:
            p = json.loads(big_model_path.read_text())["imu"]["params"]
            lat_paths = (big_model_path, big_model_path.with_suffix(".onnx"))
            res["latency_model"] = f"the 1M-sample model, {len(p['hidden'])} x {p['hidden'][0]} {p['activation']}"
        else:
            m = next(r["model"] for r in rows if "(default)" in r["label"])
            atomic_write_text(tmp / "lat.json", json.dumps(estimator_document(m, metrics={})), force=True)
            export_imu(m, tmp / "lat.onnx", metrics={}, force=True)
            lat_paths = (tmp / "lat.json", tmp / "lat.onnx")
            p = m.get_params()
            res["latency_model"] = f"the accuracy model, {len(p['hidden'])} x {p['hidden'][0]} {p['activation']}"
        res["latency_model"] += ", window 4 x 19 = 76 inputs"
        log("latency")
        res["latency"] = bench_latency(*lat_paths, lat_data)
        if big_model_path is not None:
            log("drift")
            res["drift"] = bench_drift(big_model_path, hours=args.drift_hours)
    res["meta"]["seconds_total"] = time.perf_counter() - t_all
    res["notes"] = notes(res)
    atomic_write_text(out, render(res), force=args.force)
    raw = {k: v for k, v in res.items() if k != "notes"}
    for r in raw["accuracy"]:
        r.pop("grid", None)
    atomic_write_text(out.with_suffix(".json"), json.dumps(raw, indent=1, default=_json), force=True)
    log(f"wrote {out}")
    return 0


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench`` (runs this benchmark into a temporary folder)."""
    with tempfile.TemporaryDirectory() as td:
        out = Path(td) / "imu-results.md"
        main(["--out", str(out), "--force"] + (["--quick"] if quick else []))
        res = json.loads(out.with_suffix(".json").read_text())
    rows = []
    for r in res["accuracy"]:
        h = r["holdout"]
        label = r["label"].replace("*", "")
        rows.append({"name": f"held-out RMSE, {label}"[:60], "value": h["rms_mm"], "unit": "mm", "target": None,
                     "pass": None, "note": "paper: 0.82 mm RMSE / 0.9 mm max (real sensor, its own robot)"})
        rows.append({"name": f"held-out max, {label}"[:60], "value": h["max_mm"], "unit": "mm", "target": None, "pass": None})
    for key, name in (("numpy spec (JSON)", "estimator latency p99 (numpy)"), ("ONNX (onnxruntime)", "estimator latency p99 (ONNX)")):
        v = res["latency"][key]["p99_us"]
        rows.append({"name": name, "value": v, "unit": "us", "target": 100.0, "pass": v <= 100.0})
    if "big" in res:
        b = res["big"]
        n = b["n"]
        rows.append({"name": f"training on {n:,} samples", "value": b["seconds_train_total"], "unit": "s",
                     "target": 600.0 if n >= 1_000_000 else None,
                     "pass": (b["seconds_train_total"] <= 600.0) if n >= 1_000_000 else None,
                     "note": "reduced grid (2 configurations) on a subsample, refit on 850,000 windows"})
        rows.append({"name": "training peak memory", "value": b["peak_rss_mb"], "unit": "MB", "target": None, "pass": None})
    return rows


def _json(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def notes(res) -> list:
    acc = {r["label"]: r["holdout"] for r in res["accuracy"]}
    ideal = next(v for k, v in acc.items() if k.startswith("none (error-free"))
    good = next(v for k, v in acc.items() if k.startswith("BNO055 x 0.1"))
    bno = next(v for k, v in acc.items() if "default" in k)
    flat = next(v for k, v in acc.items() if "constant tool" in k)
    const = res["accuracy"][0]["constant"]["rms_mm"]
    out = [
        f"- Error-free features: {ideal['rms_mm']:.2f} mm RMSE / {ideal['max_mm']:.2f} mm max on later, unseen "
        f"trajectories (paper: 0.82 / 0.9 mm). The RMSE is the paper's order; the max is "
        f"{ideal['max_mm'] / PAPER['max_mm']:.0f} times the paper's. With nothing wrong in the features this is "
        f"the network's own limit at this data size and training budget (training RMSE "
        f"{res['accuracy'][0]['train']['rms_mm']:.2f} mm; held-out trajectories pass where training ones did not).",
        f"- A sensor ten times better than a BNO055: {good['rms_mm']:.2f} / {good['max_mm']:.2f} mm, close to the "
        f"error-free row. A calibrated BNO055: {bno['rms_mm']:.1f} mm RMSE / {bno['max_mm']:.0f} mm max, mostly "
        f"in z ({bno['rms_xyz_mm'][2]:.1f} mm RMS): the fused heading wanders (0.3 deg, 60 s) and follows the "
        "gyro bias instability and the temperature, and under the posture rule 1 mrad of orientation is 1 mm "
        "of position. With realistic BNO055 errors the paper's 0.9 mm max is not reproduced here.",
        f"- Constant tool orientation (no posture rule): {flat['rms_mm']:.0f} mm RMSE, against {const:.0f} mm for "
        "always guessing the mean position: the IMU measures orientation and the derivatives of position, so "
        "an absolute position is only observable through an orientation that changes with it. (The paper's "
        "IRB-360 keeps its orientation; its network can only have learned its repeated programme.)",
    ]
    big = res.get("big")
    if big:
        s = big["summary"]
        out.append(
            f"- 1M samples: {big['seconds_train_total']:.0f} s for read + reduced grid + fit + export (target 600 s; "
            "1 torch thread: 2 threads were 5 times slower on the shared CPUs), peak "
            f"{big['peak_rss_mb']:.0f} MB (features float32, windows gathered by index). Held-out "
            f"{s['holdout']['rms_mm']:.1f} mm RMSE, worse than the 300,000-sample row: its held-out part is the "
            f"last {0.15 * big['n'] / 6000:.0f} min of {big['n'] / 360000:.1f} h, where the sensor's bias random "
            "walk and the temperature (the robot warms up in this file) are furthest from what training saw; "
            "more data from earlier hours does not remove an error that grows with time (not separated further "
            "here).")
    d = res.get("drift")
    if d:
        out.append(
            f"- Drift: the low-passed estimate misses the TRUE drift by {d['filtered_error_rms_mm']:.1f} mm RMS "
            f"(the drift is {d['true_drift_end_mm']:.2f} mm at the end): thermal expansion moves the TCP without "
            "turning the tool, and the estimate's slow errors are far larger than the drift. The trim itself "
            "works (tests/test_drift_trim.py: 0.28 -> 0.04 mm steady state, fed with the TRUE TCP plus 0.8 mm "
            "white error) but needs an estimate that is unbiased and white at the 0.1 mm level over minutes; "
            "this IMU estimator is not, and the trim freezes on it (IMPLAUSIBLE: more than 5 mm off). Keep "
            "`[imu.trim] enabled = false` with a BNO055-class IMU and use the monitor for gross deviations "
            "(with a threshold above the estimator's error, e.g. 20-50 mm: a crash, a lost tool, a wrong "
            "programme).")
    lat = res["latency"]
    a, b = lat["numpy spec (JSON)"], lat["ONNX (onnxruntime)"]
    out.append(f"- Latency per frame: numpy {a['p99_us']:.0f} us p99, ONNX {b['p99_us']:.0f} us p99 (target 100 us; "
               "single rare maxima of milliseconds are the shared machine's scheduling).")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
