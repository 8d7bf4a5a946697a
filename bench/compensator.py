"""Benchmark: the runtime compensator (runtime/compensator.py).

    python bench/compensator.py                          # the onnx.helper test model
    python bench/compensator.py bpnn.onnx gpr.onnx       # plus any model files
    python bench/compensator.py --export                 # plus KR300 models from trainer/export.py
    python bench/compensator.py --calls 20000 --json m.onnx
    edgecomp bench --only compensator                    # the rows of the project table (with --export's models)

For every model (loaded with its self-test, like the daemon does):

- single-command latency through ``Compensator.compensate_one`` -- p50, p99
  and max of ``--calls`` calls (default 20,000) after ``--warmup`` calls,
  each call a different target, one thread, wall clock (perf_counter_ns);
- the same through ``session.run`` of the full graph with a pre-allocated
  input (the alternative to the compensator's I/O binding on its q_cmd-only
  subgraph; shown so the choice stays measured);
- the same calls timed in the thread's CPU time (``thread_time_ns``): the
  compensator's own cost without the time spent waiting for a core, which
  on a loaded machine dominates the wall-clock p99;
- batch throughput of ``Compensator.compensate`` on 10,000 commands
  (median of ``--repeat`` runs).

Targets (issue 4): BPNN p50 <= 50 us, p99 <= 150 us; GPR (30 points,
unrolled solve) p50 <= 150 us, p99 <= 400 us; batch >= 50,000 commands/s
(BPNN). Other kinds are reported without a target. The test model is
BPNN-shaped (6-30-15-6 tanh joint map, plus p, sigma and dp outputs) and is
held to the BPNN targets.

The test model comes from tests/test_compensator.py (needs onnx and
pytest, i.e. the dev extras); model files need only onnxruntime.
Figures depend on the machine and on other load: run on an idle machine
for figures to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.compensator import Compensator

TARGETS = {
    # kind: (p50 us, p99 us, batch commands/s)
    "bpnn": (50.0, 150.0, 50_000.0),
    "gpr": (150.0, 400.0, None),
}


def _test_model(tmp: Path) -> Path:
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "tests"))
    try:
        from test_compensator import build_model, model_params
    finally:
        sys.path.pop(0)
    path = tmp / "test-model-bpnn-6-30-15-6.onnx"
    path.write_bytes(build_model(model_params(dof=6, hidden=(30, 15), seed=0)))
    return path


def _spec_scaling(robot):
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return 0.5 * (lo + hi), (hi - lo) / np.sqrt(12.0)


def _gpr_spec(robot, rng, m: int = 30) -> dict:
    """A 30-point Matern-1.5 GPR spec (interfaces note), random but well-posed."""
    off, sc = _spec_scaling(robot)
    X = rng.uniform(-1.7, 1.7, (m, robot.dof))
    ls = rng.uniform(1.0, 2.5, robot.dof)
    r = np.sqrt((((X[:, None] - X[None]) / ls) ** 2).sum(axis=2))
    K = 1.3 * (1 + np.sqrt(3) * r) * np.exp(-np.sqrt(3) * r) + 1e-2 * np.eye(m)
    K_inv = np.linalg.inv(K)
    amp = 2e-4
    return {"kind": "gpr", "x_offset": off, "x_scale": sc, "length_scale": ls, "signal_var": 1.3, "X": X,
            "alpha": K_inv @ rng.normal(0, 1, (m, 3)), "K_inv": 0.5 * (K_inv + K_inv.T),
            "y_offset": rng.normal(0, amp, 3), "y_scale": np.full(3, amp)}


def _mlp_spec(robot, rng, hidden=(30, 15)) -> dict:
    """A BPNN spec dof-30-15-dof (tanh), output about a milliradian."""
    off, sc = _spec_scaling(robot)
    sizes = [robot.dof, *hidden, robot.dof]
    layers = [{"W": rng.normal(0, 1 / np.sqrt(a), (a, b)), "b": rng.normal(0, 0.1, b),
               "activation": "tanh" if i < len(sizes) - 2 else "linear"}
              for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))]
    return {"kind": "mlp", "x_offset": off, "x_scale": sc, "layers": layers,
            "y_offset": np.zeros(robot.dof), "y_scale": np.full(robot.dof, 1e-3)}


def _exported_models(tmp: Path) -> tuple[list, list]:
    """Models written by trainer/export.py for the KR300: geometric, GPR (30 points), BPNN (6-30-15-6).

    Random but well-posed specs of the right sizes: the latency depends on
    the graph, not on the values. Returns (paths, notes on kinds that could
    not be exported).
    """
    try:
        from runtime.robot import load_robot
        from trainer.export import export_compensator
    except ImportError as e:
        return [], [f"no exported models ({e})"]
    nom = load_robot("kuka-kr300-r2500")
    rng = np.random.default_rng(1)
    v = nom.to_vector().copy()
    v[: 4 * nom.dof] += rng.normal(0, 4e-4, 4 * nom.dof)
    identified = nom.with_vector(v)
    paths, notes = [], []
    for kind, spec in (("geometric", None), ("gpr", _gpr_spec(nom, rng)), ("bpnn", _mlp_spec(nom, rng))):
        out = tmp / f"kr300-{kind}.onnx"
        try:
            export_compensator(kind, nominal=nom, model=None if kind == "bpnn" else identified,
                               residual_spec=spec, out=out, n_region=300, seed=0)
        except Exception as e:  # noqa: BLE001 - e.g. an estimator module not there yet
            notes.append(f"{kind}: not exported ({type(e).__name__}: {e})")
            continue
        paths.append(out)
    return paths, notes


def _latency_us(f, qs: np.ndarray, calls: int, warmup: int, clock=time.perf_counter_ns) -> np.ndarray:
    m = qs.shape[0]
    for i in range(warmup):
        f(qs[i % m])
    t = np.empty(calls)
    for i in range(calls):
        q = qs[i % m]
        t0 = clock()
        f(q)
        t[i] = clock() - t0
    return t / 1000.0


def measure(path: Path, *, calls: int = 20_000, warmup: int = 2_000, batch: int = 10_000, repeat: int = 5) -> dict:
    """Latency and throughput figures of one model file."""
    comp = Compensator.load(path)
    rng = np.random.default_rng(0)
    # targets near the middle of a typical joint range; the models do not care
    qs = rng.uniform(-1.5, 1.5, (1000, comp.dof))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lat = _latency_us(comp.compensate_one, qs, calls, warmup)
    # the same calls in CPU time of this thread: what the compensator costs without
    # the time spent waiting for a core (separates the model from the machine's load)
    lat_cpu = _latency_us(comp.compensate_one, qs, max(calls // 2, 1000), 0, clock=time.thread_time_ns)

    sess = comp._sess  # the alternative path, for comparison only
    buf = np.zeros((1, comp.dof))

    def plain(q):
        buf[0] = q
        return sess.run(["q_cmd"], {"q": buf})[0][0].copy()

    lat_plain = _latency_us(plain, qs, max(calls // 4, 1000), warmup)

    qb = rng.uniform(-1.5, 1.5, (batch, comp.dof))
    comp.compensate(qb)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        comp.compensate(qb)
        times.append(time.perf_counter() - t0)
    return {
        "file": str(path),
        "kind": comp.kind,
        "dof": comp.dof,
        "size_bytes": path.stat().st_size,
        "outputs": list(comp.outputs),
        "hot_path": comp.hot_path,
        "single_p50_us": float(np.percentile(lat, 50)),
        "single_p99_us": float(np.percentile(lat, 99)),
        "single_max_us": float(lat.max()),
        "single_cpu_p50_us": float(np.percentile(lat_cpu, 50)),
        "single_cpu_p99_us": float(np.percentile(lat_cpu, 99)),
        "load_average_1min": load,
        "session_run_p50_us": float(np.percentile(lat_plain, 50)),
        "session_run_p99_us": float(np.percentile(lat_plain, 99)),
        "batch_n": batch,
        "batch_s": float(np.median(times)),
        "batch_per_s": float(batch / np.median(times)),
    }


def rows_for(m: dict, label: str) -> list[dict]:
    """Rows in the format of ``edgecomp bench``."""
    p50_t, p99_t, batch_t = TARGETS.get(m["kind"], (None, None, None))
    note = (
        f"{Path(m['file']).name}, {m['size_bytes']} bytes, single path: {m['hot_path']}; thread CPU time p50 {m['single_cpu_p50_us']:.1f} us, "
        f"p99 {m['single_cpu_p99_us']:.1f} us (load average {m['load_average_1min']:.1f}); session.run instead of "
        f"I/O binding: p50 {m['session_run_p50_us']:.1f} us"
    )

    def row(name, value, unit, target, cmp="<="):
        ok = None if target is None else (value <= target if cmp == "<=" else value >= target)
        return {"name": f"{label} {name}", "value": value, "unit": unit, "target": target, "cmp": cmp, "pass": ok}

    out = [
        row("single p50", m["single_p50_us"], "us", p50_t),
        row("single p99", m["single_p99_us"], "us", p99_t),
        row("single p99, CPU time", m["single_cpu_p99_us"], "us", None),
        row(f"batch {m['batch_n']}", m["batch_per_s"], "cmd/s", batch_t, ">="),
    ]
    out[2]["note"] = (f"{label}: the same calls in this thread's CPU time (without waiting for a core), informational; "
                      f"max wall-clock call {m['single_max_us']:.0f} us")
    out[0]["note"] = note
    return out


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench``: the onnx.helper test model and the exporter's models."""
    kw = dict(calls=3000 if quick else 20_000, warmup=500 if quick else 2000, repeat=3 if quick else 7)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        rows += rows_for(measure(_test_model(Path(d)), **kw), "test-bpnn")
        paths, notes = _exported_models(Path(d))
        for p in paths:
            m = measure(p, **kw)
            rows += rows_for(m, {"gpr": "gpr 30 pts", "bpnn": "bpnn 6-30-15-6"}.get(m["kind"], m["kind"]))
    for n in notes:
        rows.append({"name": n[:120], "value": None, "unit": "", "target": None, "pass": None})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", metavar="M.onnx", help="model files to measure (besides the test model)")
    ap.add_argument("--calls", type=int, default=20_000, help="timed single commands per model (default 20000)")
    ap.add_argument("--warmup", type=int, default=2_000, help="untimed single commands first (default 2000)")
    ap.add_argument("--batch", type=int, default=10_000, help="commands in the batch (default 10000)")
    ap.add_argument("--repeat", type=int, default=7, help="batch repetitions, median reported (default 7)")
    ap.add_argument("--no-test-model", action="store_true", help="measure only the given files")
    ap.add_argument("--export", action="store_true",
                    help="also export and measure KR300 geometric, GPR (30 points) and BPNN (6-30-15-6) models")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as d:
        paths = [] if args.no_test_model else [_test_model(Path(d))]
        paths += [Path(p) for p in args.models]
        notes = []
        if args.export:
            exported, notes = _exported_models(Path(d))
            paths += exported
        figures = [measure(p, calls=args.calls, warmup=args.warmup, batch=args.batch, repeat=args.repeat) for p in paths]
    rows = []
    for m in figures:
        rows += rows_for(m, Path(m["file"]).stem)
    ok = all(r["pass"] is not False for r in rows)
    if args.json:
        print(json.dumps({"models": figures, "rows": rows, "notes": notes}, indent=2))
        return 0 if ok else 1

    import onnxruntime

    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, "
        f"numpy {np.__version__}, onnxruntime {onnxruntime.__version__}; {args.calls} timed calls after {args.warmup}"
    )
    print(
        f"{'model':<36s} {'kind':<9s} {'bytes':>8s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>8s} "
        f"{'cpu p50':>8s} {'cpu p99':>8s} {'run() p50':>9s} {'batch cmd/s':>12s}  result"
    )
    for m in figures:
        p50_t, p99_t, batch_t = TARGETS.get(m["kind"], (None, None, None))
        checks = []
        if p50_t is not None:
            checks.append(m["single_p50_us"] <= p50_t and m["single_p99_us"] <= p99_t)
        if batch_t is not None:
            checks.append(m["batch_per_s"] >= batch_t)
        res = "-" if not checks else ("pass" if all(checks) else "FAIL")
        print(
            f"{Path(m['file']).name[:36]:<36s} {m['kind']:<9s} {m['size_bytes']:>8d} {m['single_p50_us']:8.1f} "
            f"{m['single_p99_us']:8.1f} {m['single_max_us']:8.0f} {m['single_cpu_p50_us']:8.1f} "
            f"{m['single_cpu_p99_us']:8.1f} {m['session_run_p50_us']:9.1f} "
            f"{m['batch_per_s']:12.0f}  {res}"
        )
    for m in figures:
        print(f"  {Path(m['file']).name}: single-command path runs the {m['hot_path']}")
    for n in notes:
        print(f"  ({n})")
    print(
        "p50/p99/max: wall clock per call; cpu: thread CPU time per call (without waiting for a core); "
        f"load average now {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print("targets: bpnn p50 <= 50 us, p99 <= 150 us, batch >= 50000 cmd/s; gpr p50 <= 150 us, p99 <= 400 us")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
