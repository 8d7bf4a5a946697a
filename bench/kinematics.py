"""Benchmark: forward kinematics, identification Jacobian and inverse kinematics.

    python bench/kinematics.py                      # the KR300, a table with target and pass/fail
    python bench/kinematics.py --robot kuka-lbr-iiwa14-r820 --json

- FK (tool pose) of 100,000 configurations           <= 0.5 s
- identification Jacobian of 10,000 configurations   <= 0.5 s
- IK of 1,000 full-pose targets, seeds 0.05 rad off  <= 0.5 s
- single-target IK latency, p50 / p99                <= 1.5 ms / 5 ms
  (a Cartesian path as the daemon sees it: each target a millimetre or two
  from the last, seeded with the previous solution)

Times are medians of ``--repeat`` runs (wall clock, one process).
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from runtime.ik import ik
from runtime.kinematics import fk_tool, identification_jacobian, jacobian
from runtime.robot import load_robot


def _timed(f, repeat: int) -> tuple[float, float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(min(times)), out


def _inner(robot, n, rng, margin=0.1):
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return rng.uniform(lo + margin * (hi - lo), hi - margin * (hi - lo), (n, robot.dof))


def run(robot_name: str, repeat: int) -> list[dict]:
    robot = load_robot(robot_name)
    rng = np.random.default_rng(0)
    rows = []

    q = _inner(robot, 100_000, rng, margin=0.0)
    med, best, _ = _timed(lambda: fk_tool(robot, q), repeat)
    rows.append({"name": "FK, 100,000 configs", "value": med, "best": best, "unit": "s", "target": 0.5})

    q = q[:10_000]
    med, best, _ = _timed(lambda: identification_jacobian(robot, q), repeat)
    rows.append({"name": "ident. Jacobian, 10,000", "value": med, "best": best, "unit": "s", "target": 0.5})

    q = _inner(robot, 1000, rng)
    target = fk_tool(robot, q)
    seed = np.clip(q + rng.normal(0.0, 0.05, q.shape), robot.limits[:, 0], robot.limits[:, 1])
    med, best, res = _timed(lambda: ik(robot, target, seed), repeat)
    rows.append(
        {
            "name": "IK, 1,000 targets",
            "value": med,
            "best": best,
            "unit": "s",
            "target": 0.5,
            "converged": float(res.converged.mean()),
            "iterations_p50": float(np.median(res.iterations)),
            "iterations_max": int(res.iterations.max()),
        }
    )

    # a smooth joint path, 1,000 commands (~1-2 mm apart), solved target by target
    # (a path that crosses a singularity would be refused by the branch lock: draw another)
    n = 1000
    s = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, n))
    while True:
        q0, q1 = _inner(robot, 2, rng, margin=0.1)
        path = q0 + s[:, None] * (q1 - q0)
        sv = np.linalg.svd(jacobian(robot, path), compute_uv=False)
        if np.all(sv[:, -1] > 1e-2 * sv[:, 0]):
            break
    targets = fk_tool(robot, path)
    ik(robot, targets[0], path[0])  # warm-up
    lat, conv, its = [], 0, []
    qc = path[0]
    for k in range(1, n):
        t = time.perf_counter()
        r = ik(robot, targets[k], qc)
        lat.append(time.perf_counter() - t)
        conv += int(r.converged[0])
        its.append(int(r.iterations[0]))
        qc = r.q[0]
    lat_ms = np.array(lat) * 1e3
    step_mm = float(np.median(np.linalg.norm(np.diff(targets[:, :3, 3], axis=0), axis=1)) * 1e3)
    extra = {"converged": conv / (n - 1), "iterations_p50": float(np.median(its)), "step_mm": step_mm}
    rows.append({"name": "single IK latency p50", "value": float(np.percentile(lat_ms, 50)), "unit": "ms", "target": 1.5, **extra})
    rows.append({"name": "single IK latency p99", "value": float(np.percentile(lat_ms, 99)), "unit": "ms", "target": 5.0, **extra})
    for r in rows:
        r["pass"] = r["value"] <= r["target"]
    return rows


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench``: name, value, unit, target, pass."""
    return run("kuka-kr300-r2500", 1 if quick else 3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="kuka-kr300-r2500", help="robot file or built-in name (default: %(default)s)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = run(args.robot, args.repeat)
    if args.json:
        print(json.dumps({"robot": args.robot, "results": rows}, indent=2))
        return 0 if all(r["pass"] for r in rows) else 1
    print(f"robot: {args.robot}; machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, numpy {np.__version__}")
    print(f"{'benchmark':<26s} {'measured':>10s} {'target':>10s}  result  notes")
    for r in rows:
        notes = ""
        if "converged" in r:
            notes = f"converged {100 * r['converged']:.1f} %, iterations p50 {r['iterations_p50']:.0f}"
        if "step_mm" in r:
            notes += f", path step {r['step_mm']:.1f} mm"
        ok = "pass" if r["pass"] else "FAIL"
        print(f"{r['name']:<26s} {r['value']:8.3f} {r['unit']:<2s}{r['target']:8.3f} {r['unit']:<2s} {ok:<6s}  {notes}")
    return 0 if all(r["pass"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
