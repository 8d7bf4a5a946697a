"""Benchmark: geometric identification speed (issue 2 targets).

    python bench/identify.py            # prints a table: measured, target, pass/fail

- identify on 500 pose measurements      <= 5 s
- identify on 10,000 point measurements  <= 60 s
(simulated KR300, whole workspace; wall time of trainer.identify.identify,
including the identifiability analysis and the covariance.)
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from runtime.robot import load_robot
from trainer.identify import identify
from trainer.simulator import SimConfig, SimulatedRobot


def bench(kind: str, n: int, repeat: int) -> dict:
    robot = load_robot("kuka-kr300-r2500")
    sim = SimulatedRobot(robot, SimConfig())
    rng = np.random.default_rng(0)
    q = sim.sample_joints(n, rng=rng)
    data = sim.measure(q, kind, rng=rng)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        cal = identify(robot, data)
        times.append(time.perf_counter() - t)
    return {"kind": kind, "n": n, "best_s": min(times), "median_s": float(np.median(times)), "nfev": cal.fit["nfev"], "fit": cal.fit["geometric"]}


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench``: name, value, unit, target, pass."""
    repeat = 1 if quick else 3
    rows = []
    for name, kind, n, target in (("identify, 500 poses", "pose", 500, 5.0), ("identify, 10,000 points", "point", 10_000, 60.0)):
        r = bench(kind, n, repeat)
        rows.append({"name": name, "value": r["median_s"], "unit": "s", "target": target, "pass": r["median_s"] <= target})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = [
        ("identify, 500 poses", bench("pose", 500, args.repeat), 5.0),
        ("identify, 10,000 points", bench("point", 10_000, args.repeat), 60.0),
    ]
    if args.json:
        print(json.dumps([{"name": n, "target_s": t, **r} for n, r, t in rows], indent=2))
        return 0
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print(f"{'benchmark':<28s} {'median [s]':>10s} {'best [s]':>9s} {'target [s]':>10s}  result")
    for name, r, target in rows:
        ok = "pass" if r["median_s"] <= target else "FAIL"
        print(f"{name:<28s} {r['median_s']:10.3f} {r['best_s']:9.3f} {target:10.1f}  {ok}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
