"""``edgecomp demo``: the whole story on the built-in simulated robot."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Run the calibration story end to end on the built-in simulated robot (no
hardware, no network): simulate a laser-tracker measurement campaign,
identify the geometry, and compare the accuracy before and after on 200
held-out configurations using the simulator's TRUE positions.

Every intermediate file is written to --out-dir so you can repeat any step by
hand with the other commands (the printed commands show how).

Stages still to come in later releases of the demo: active-learning residual
model, ONNX export and the daemon on a virtual CAN bus.

Example:
  edgecomp demo --out-dir out/demo
"""


def add_arguments(p) -> None:
    p.add_argument("--robot", default="kuka-kr300-r2500", help="built-in robot to simulate (default kuka-kr300-r2500)")
    p.add_argument("--out-dir", default="out/demo", metavar="DIR", help="where the demo writes its files (default out/demo)")
    p.add_argument("--n", type=int, default=50, help="number of measured poses (default 50)")
    p.add_argument("--seed", type=int, default=1, help="measurement seed (default 1)")
    p.add_argument("--force", action="store_true", help="overwrite files of an earlier demo run")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


def _step(msg: str) -> float:
    print(f"==> {msg}", file=sys.stderr, flush=True)
    return time.perf_counter()


def run(args) -> int:
    import numpy as np

    from runtime.errors import InputError
    from runtime.measurements import Measurements, write_measurements
    from runtime.robot import load_robot
    from trainer.identify import holdout_stats, identify
    from trainer.simulator import SimConfig, SimulatedRobot

    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {k: out / f for k, f in {"train": "train.csv", "check": "check.csv", "cal": "cal.json", "summary": "summary.json"}.items()}
    if not args.force:
        existing = [str(f) for f in files.values() if f.exists()]
        if existing:
            raise InputError(f"{', '.join(existing)}: exist(s); pass --force to run the demo again into {out}")
    t_all = time.perf_counter()
    robot = load_robot(args.robot)
    sim = SimulatedRobot(robot, SimConfig())

    t = _step(f"simulating {args.n} tracker pose measurements of {robot.name} over the whole workspace")
    rng = np.random.default_rng(args.seed)
    q_train = sim.sample_joints(args.n, rng=rng)
    train = sim.measure(q_train, "pose", rng=rng)
    write_measurements(files["train"], train, force=True, comment=f"edgecomp demo: simulated {robot.name}, seed {args.seed}")
    rng_h = np.random.default_rng(args.seed + 1000)
    q_check = sim.sample_joints(200, rng=rng_h)
    check = Measurements(kind="point", q=q_check, p=sim.true_point(q_check), source=str(files["check"]))
    write_measurements(files["check"], check, force=True, comment="edgecomp demo: TRUE positions (noise-free) for evaluation")
    print(f"    {time.perf_counter() - t:.2f} s", file=sys.stderr)

    t = _step("identifying the geometry (Levenberg-Marquardt, analytic Jacobian)")
    cal = identify(robot, train)
    cal = cal.with_holdout(holdout_stats(cal, check))
    cal.save(files["cal"], force=True)
    print(f"    {time.perf_counter() - t:.2f} s", file=sys.stderr)

    h = cal.holdout
    summary = {
        "robot": robot.name,
        "n_train": args.n,
        "holdout": h,
        "dropped": [d["name"] for d in cal.dropped],
        "wall_s": time.perf_counter() - t_all,
        "files": {k: str(v) for k, v in files.items()},
    }
    from runtime.fileio import atomic_write_text

    atomic_write_text(files["summary"], json.dumps(summary, indent=2) + "\n", force=True)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print()
    print(f"Accuracy of {robot.name} on 200 held-out targets (TRUE positions, mm):")
    print(f"  {'stage':<12s} {'mean':>8s} {'rms':>8s} {'max':>8s}")
    for stage, s in h.items():
        print(f"  {stage:<12s} {s['mean_mm']:8.3f} {s['rms_mm']:8.3f} {s['max_mm']:8.3f}")
    print()
    print(f"Not identifiable from these data (fixed at nominal): {', '.join(summary['dropped'])}")
    print(f"Files in {out}/; repeat by hand with:")
    print(f"  edgecomp identify --robot {robot.name} --data {files['train']} --holdout {files['check']} --out {files['cal']} --force")
    print(f"Done in {summary['wall_s']:.1f} s.")
    return 0
