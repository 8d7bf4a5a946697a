"""``edgecomp bench``: every benchmark of the project, one table, bench/RESULTS.md."""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Run the project's benchmarks (the scripts under bench/) and print one table:
measured value, target, pass/fail. Writes bench/RESULTS.md (atomically) with
a description of the machine, so figures in the README can be traced to a run.

Each bench script can also be run on its own (python bench/NAME.py --help)
for more detail. --quick runs fewer repetitions (a smoke test, not the figures
to quote); --only NAME runs a subset. Benchmarks need the trainer extras and
a source checkout (the bench/ folder).

Examples:
  edgecomp bench
  edgecomp bench --only kinematics --only compensator
  edgecomp bench --quick --out /tmp/RESULTS.md
"""

# name -> (script under bench/, what it measures). Each script defines
# results(quick: bool) -> list of {"name", "value", "unit", "target", "pass"[, "cmp", "note"]}.
BENCHMARKS = {
    "kinematics": ("kinematics.py", "FK, identification Jacobian, IK batch and latency"),
    "identify": ("identify.py", "geometric identification run time"),
    "gpr": ("gpr.py", "active-learning iteration, hybrid-gpr accuracy"),
    "elm": ("elm.py", "ELM accuracy"),
    "bpnn": ("bpnn.py", "BPNN training time and accuracy"),
    "decomposition": ("decomposition.py", "motion decomposition exactness"),
    "export": ("export.py", "ONNX graph sizes"),
    "compensator": ("compensator.py", "runtime compensator latency and throughput"),
    "replay": ("replay.py", "daemon pipeline over a replayed CAN log"),
    "imu": ("imu.py", "IMU estimator latency, training time, accuracy"),
}


def add_arguments(p) -> None:
    p.add_argument("--only", action="append", choices=sorted(BENCHMARKS), metavar="NAME",
                   help="run only this benchmark (repeatable): " + ", ".join(BENCHMARKS))
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    p.add_argument("--bench-dir", default=None, metavar="DIR", help="folder of the bench scripts (default: bench/ of this checkout)")
    p.add_argument("--out", default=None, metavar="FILE", help="results file (default: BENCH_DIR/RESULTS.md; '-' for none)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")


def _bench_dir(arg) -> Path:
    from runtime.errors import InputError

    d = Path(arg) if arg else Path(__file__).resolve().parents[2] / "bench"
    if not d.is_dir():
        raise InputError(f"{d}: no bench folder (benchmarks run from a source checkout; give --bench-dir)")
    return d


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"edgecomp_bench_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent.parent))
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.pop(0)
    return mod


def machine() -> dict:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        pass
    versions = {}
    for mod in ("numpy", "onnxruntime", "torch", "scipy", "sklearn", "can", "pymodbus"):
        try:
            versions[mod] = importlib.import_module(mod).__version__
        except Exception:  # noqa: BLE001 - a missing extra is reported, not fatal
            versions[mod] = "not installed"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gb": None if mem_gb is None else round(mem_gb, 1),
        "os": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, float)):
        a = abs(v)
        return f"{v:.3g}" if (a >= 1e4 or (a < 1e-2 and a != 0)) else f"{v:.3f}".rstrip("0").rstrip(".")
    return str(v)


def table(rows: list[dict]) -> str:
    lines = [f"{'benchmark':<14s} {'measurement':<40s} {'value':>10s} {'target':>12s} {'unit':<8s} result"]
    for r in rows:
        target = f"{r.get('cmp', '<=')} {_fmt(r['target'])}" if r.get("target") is not None else "-"
        res = "pass" if r.get("pass") else ("FAIL" if r.get("pass") is False else "-")
        lines.append(f"{r['bench']:<14s} {r['name']:<40s} {_fmt(r['value']):>10s} {target:>12s} {r.get('unit', ''):<8s} {res}")
    return "\n".join(lines)


def markdown(rows: list[dict], m: dict, command: str) -> str:
    out = ["# Benchmark results", "", f"Produced by `{command}` on {m['date']}.", "",
           f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gb']} GB RAM; {m['os']}; Python {m['python']}; "
           + ", ".join(f"{k} {v}" for k, v in m["versions"].items()) + ".", "",
           "| benchmark | measurement | value | target | unit | result |", "|---|---|---:|---:|---|---|"]
    for r in rows:
        target = f"{r.get('cmp', '<=')} {_fmt(r['target'])}" if r.get("target") is not None else "–"
        res = "pass" if r.get("pass") else ("**FAIL**" if r.get("pass") is False else "–")
        out.append(f"| {r['bench']} | {r['name']} | {_fmt(r['value'])} | {target} | {r.get('unit', '')} | {res} |")
    notes = [f"- {r['bench']} / {r['name']}: {r['note']}" for r in rows if r.get("note")]
    if notes:
        out += ["", "Notes:", ""] + notes
    return "\n".join(out) + "\n"


def run(args) -> int:
    from runtime.fileio import atomic_write_text

    from ._common import emit, progress

    d = _bench_dir(args.bench_dir)
    names = args.only or list(BENCHMARKS)
    rows, failed = [], []
    bar = progress(total=len(names), desc="bench")
    for name in names:
        script = d / BENCHMARKS[name][0]
        if hasattr(bar, "set_postfix_str"):
            bar.set_postfix_str(name)
        t0 = time.perf_counter()
        try:
            if not script.exists():
                raise FileNotFoundError(f"{script} does not exist")
            mod = _load(script)
            if not hasattr(mod, "results"):
                raise AttributeError(f"{script} has no results(quick) function")
            got = mod.results(quick=args.quick)
        except Exception as exc:  # noqa: BLE001 - one broken benchmark must not hide the others
            failed.append(name)
            rows.append({"bench": name, "name": f"did not run: {type(exc).__name__}: {exc}"[:200], "value": None,
                         "target": None, "pass": False})
        else:
            for r in got:
                rows.append({"bench": name, **r})
        if hasattr(bar, "update"):
            bar.update(1)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if hasattr(bar, "close"):
        bar.close()
    m = machine()
    cmd = "edgecomp bench" + (" --quick" if args.quick else "") + "".join(f" --only {n}" for n in (args.only or []))
    out = None if args.out == "-" else Path(args.out) if args.out else d / "RESULTS.md"
    if out is not None:
        atomic_write_text(out, markdown(rows, m, cmd), force=True)
    text = table(rows) + (f"\nwrote {out}" if out else "")
    emit(args, {"machine": m, "rows": rows, "out": None if out is None else str(out)}, text)
    return 0 if not any(r.get("pass") is False for r in rows) else 1
