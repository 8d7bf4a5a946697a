"""Benchmark: size of the exported compensator graphs (trainer/export.py).

    python bench/export.py            # table: kind, nodes, file size, n_iter, single-call p50
    python bench/export.py --json
    edgecomp bench --only export      # nodes and file sizes, informational rows

Per model kind, on the KR300 (6 joints) and the LBR iiwa (7 joints): graph
nodes (onnxruntime costs roughly 0.3-0.5 µs per node per call on small
tensors, so nodes are the latency budget), serialized file size, unrolled
iterations, and the median time of one single-command call through a bare
onnxruntime session (one thread, I/O binding; the runtime compensator's own
latency is bench/compensator.py).

The residual specs have the sizes the issue names (GPR with 30 points, BPNN
6-30-15-6, ELM with 50 hidden nodes) filled with seeded random numbers:
sizes and node counts depend only on the shapes. The identified model is
the nominal one with small seeded parameter errors.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from runtime.robot import load_robot
from trainer.export import build_compensator


def _scaling(robot):
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return 0.5 * (lo + hi), (hi - lo) / math.sqrt(12.0)


def _gpr(robot, rng, m=30, k=3):
    off, sc = _scaling(robot)
    K_inv = np.linalg.inv(np.eye(m) + 0.1 * np.ones((m, m)))
    return {"kind": "gpr", "x_offset": off, "x_scale": sc, "length_scale": np.full(robot.dof, 1.5), "signal_var": 1.0,
            "X": rng.uniform(-1.7, 1.7, (m, robot.dof)), "alpha": rng.normal(0, 1, (m, k)), "K_inv": K_inv,
            "y_offset": np.zeros(k), "y_scale": np.full(k, 1e-4)}


def _elm(robot, rng, h=50, k=3):
    off, sc = _scaling(robot)
    return {"kind": "elm", "x_offset": off, "x_scale": sc, "activation": "sigmoid", "W": rng.normal(0, 1, (robot.dof, h)),
            "b": rng.normal(0, 1, h), "beta": rng.normal(0, 0.1, (h, k)), "y_offset": np.zeros(k), "y_scale": np.full(k, 1e-4)}


def _mlp(robot, rng, hidden=(30, 15)):
    off, sc = _scaling(robot)
    sizes = [robot.dof, *hidden, robot.dof]
    layers = [{"W": rng.normal(0, 1 / math.sqrt(a), (a, b)), "b": rng.normal(0, 0.1, b),
               "activation": "tanh" if i < len(sizes) - 2 else "linear"} for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))]
    return {"kind": "mlp", "x_offset": off, "x_scale": sc, "layers": layers, "y_offset": np.zeros(robot.dof),
            "y_scale": np.full(robot.dof, 1e-3)}


def _perturbed(robot, rng):
    v = robot.to_vector() + rng.normal(0, 3e-4, robot.n_params)
    return robot.with_vector(v)


def _p50_us(model_bytes: bytes, dof: int, repeat: int) -> float:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    s = ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])
    q, out = np.full((1, dof), 0.3), np.zeros((1, dof))
    io = s.io_binding()
    vals = ort.OrtValue.ortvalue_from_numpy(q), ort.OrtValue.ortvalue_from_numpy(out)
    io.bind_ortvalue_input("q", vals[0])
    io.bind_ortvalue_output("q_cmd", vals[1])
    for _ in range(100):
        s.run_with_iobinding(io)
    t = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        s.run_with_iobinding(io)
        t[i] = time.perf_counter() - t0
    return float(np.median(t) * 1e6)


CASES = (
    ("kuka-kr300-r2500", "geometric", None, {}),
    ("kuka-kr300-r2500", "gpr", _gpr, {}),
    ("kuka-kr300-r2500", "gpr", _gpr, {"position_only": False, "n_iter": 4}),
    ("kuka-kr300-r2500", "elm", _elm, {}),
    ("kuka-kr300-r2500", "bpnn", _mlp, {}),
    ("kuka-lbr-iiwa14-r820", "geometric", None, {}),
    ("kuka-lbr-iiwa14-r820", "gpr", _gpr, {}),
    ("kuka-lbr-iiwa14-r820", "bpnn", _mlp, {}),
)


def bench(repeat: int = 3000) -> list[dict]:
    out = []
    for robot_name, kind, make_spec, kw in CASES:
        robot = load_robot(robot_name)
        rng = np.random.default_rng(0)
        spec = make_spec(robot, rng) if make_spec else None
        model = None if kind == "bpnn" else _perturbed(robot, rng)
        m, info = build_compensator(kind, nominal=robot, model=model, residual_spec=spec, **kw)
        blob = m.SerializeToString()
        summary = json.loads(info.metadata["edgecomp.residual"]) or {}
        size = {"gpr": f"{summary.get('n_points')} points", "elm": f"{summary.get('n_hidden')} hidden",
                "mlp": "-".join(map(str, summary.get("layers", [])))}.get(summary.get("kind"), "")
        out.append({
            "robot": robot_name, "kind": kind, "residual": size,
            "rows": 3 if kw.get("position_only", True) else 6,
            "nodes": info.n_nodes, "size_bytes": len(blob), "n_iter": info.n_iter, "inverse_iter": info.inverse_iter,
            "p50_us": _p50_us(blob, robot.dof, repeat), "op_counts": info.op_counts,
        })
    return out


def _label(r: dict) -> str:
    extra = f" {r['residual']}" if r["residual"] else ""
    pose = ", 6D" if r["rows"] == 6 else ""
    return f"{r['robot'].split('-')[1]} {r['kind']}{extra}{pose}"


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench`` (informational: no targets; latency targets are bench/compensator.py)."""
    rows = []
    for r in bench(repeat=300 if quick else 3000):
        rows.append({"name": f"{_label(r)}: nodes", "value": r["nodes"], "unit": "nodes", "target": None, "pass": None,
                     "note": f"{r['robot']} {r['kind']}: {r['size_bytes']} bytes, n_iter {r['n_iter']}, inverse_iter "
                             f"{r['inverse_iter']}; one call through a bare onnxruntime session p50 "
                             f"{r['p50_us']:.1f} us (the compensator's latency: bench/compensator.py)"})
        rows.append({"name": f"{_label(r)}: file", "value": round(r["size_bytes"] / 1024, 1), "unit": "KiB",
                     "target": None, "pass": None})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3000, help="single calls timed per graph")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = bench(args.repeat)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'graph':<42s} {'nodes':>5s} {'file [KiB]':>10s} {'n_iter':>6s} {'inv':>4s} {'p50 [µs]':>9s}")
    for r in rows:
        print(f"{_label(r):<42s} {r['nodes']:5d} {r['size_bytes'] / 1024:10.1f} {r['n_iter']:6d} {r['inverse_iter']:4d} "
              f"{r['p50_us']:9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
