"""``edgecomp demo``: the whole story on the built-in simulated robot."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Run the calibration story end to end on the built-in simulated robot (no
hardware, no network), the way a cell engineer does it with a real one:

  1. measure 100 tracker poses over the whole workspace and identify the
     geometry (DH/MDH table, base, tool);
  2. plan the measurements of the working cell by active learning (Gaussian
     process; 5 Halton points, then where the model is least sure, until
     the uncertainty stops changing);
  3. train the hybrid model (geometry + GPR residual) and export ONE ONNX
     compensator file;
  4. start the edge daemon on a virtual CAN bus and play a 250 Hz target
     program through it: planner -> daemon -> controller;
  5. command the simulated robot with what the controller received and
     compare the TRUE positions before/after; write an HTML report.

The simulated robot is a KUKA KR300 R2500 with a heavy payload: gravity
compliance and gear errors at 4x the simulator's defaults (--compliance-urad,
--gear-urad), which leaves about 0.3 mm after geometric calibration — what the
hybrid-gpr paper measured on its KR300.

Every file is written to --out-dir (training data, CAL.json, the planner
session, model.onnx, the daemon config, run.json, report.html) so each step
can be repeated by hand with the other commands.

Example:
  edgecomp demo --out-dir out/demo
"""

SUB_DEG = [(-30, 30), (-90, -50), (60, 110), (-30, 30), (30, 90), (-30, 30)]


def add_arguments(p) -> None:
    p.add_argument("--robot", default="kuka-kr300-r2500", help="built-in robot to simulate (default kuka-kr300-r2500)")
    p.add_argument("--out-dir", default="out/demo", metavar="DIR", help="where the demo writes its files (default out/demo)")
    p.add_argument("--n-identify", type=int, default=100, metavar="N", help="tracker poses for the geometry (default 100)")
    p.add_argument("--candidates", type=int, default=2000, metavar="M", help="candidate configurations of the planner (default 2000)")
    p.add_argument("--program-s", type=float, default=12.0, metavar="S", help="length of the 250 Hz target program (default 12 s)")
    p.add_argument("--compliance-urad", type=float, default=400.0, help="simulated gravity compliance (default 400; simulator default 100)")
    p.add_argument("--gear-urad", type=float, default=80.0, help="simulated gear error amplitude (default 80; simulator default 20)")
    p.add_argument("--seed", type=int, default=1, help="measurement seed (default 1)")
    p.add_argument("--force", action="store_true", help="overwrite files of an earlier demo run")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


class _Steps:
    def __init__(self, total: int):
        self.total, self.k, self.t_all = total, 0, time.perf_counter()
        self.times = {}

    def start(self, name: str, msg: str):
        self.k += 1
        self.name, self.t = name, time.perf_counter()
        print(f"==> [{self.k}/{self.total}] {msg}", file=sys.stderr, flush=True)

    def done(self, extra: str = ""):
        dt = time.perf_counter() - self.t
        self.times[self.name] = round(dt, 2)
        print(f"    {dt:.1f} s{('  ' + extra) if extra else ''}", file=sys.stderr, flush=True)


def _stats(e_m):
    from trainer.calibration import error_stats

    return error_stats(e_m)


def run(args) -> int:
    import numpy as np

    from runtime.errors import InputError
    from runtime.fileio import atomic_write_text
    from runtime.kinematics import fk_point
    from runtime.measurements import Measurements, write_measurements
    from runtime.robot import load_robot
    from trainer.identify import identify
    from trainer.planner import PlanSession, PlanSettings, candidate_grid, run_auto, truth_on_holdout
    from trainer.report import write_report
    from trainer.simulator import SimConfig, SimulatedRobot
    from trainer.train import train_compensator

    from ._common import progress

    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = {"train": "identify.csv", "check": "check.csv", "cal": "cal.json", "plan": "plan.json",
             "cell": "cell.csv", "model": "model.onnx", "geo": "geometric.onnx", "config": "daemon.toml",
             "program": "program.csv", "commands": "commands.csv", "run": "run.json", "report": "report.html"}
    files = {k: out / f for k, f in names.items()}
    if not args.force:
        existing = [str(f) for f in files.values() if f.exists()]
        if existing:
            raise InputError(f"{', '.join(existing)}: exist(s); pass --force to run the demo again into {out}")
    steps = _Steps(6)
    robot = load_robot(args.robot)
    if robot.dof != len(SUB_DEG):
        raise InputError(f"the demo's working cell is defined for 6-joint robots; {robot.name} has {robot.dof}")
    cfg = SimConfig(compliance_max_urad=args.compliance_urad, gear_amp_urad=args.gear_urad)
    sim = SimulatedRobot(robot, cfg)
    sub = np.radians(np.array(SUB_DEG, dtype=float))

    # 1 -- geometry --------------------------------------------------------------------------
    steps.start("identify", f"measuring {args.n_identify} tracker poses of {robot.name} over the whole workspace; identifying the geometry")
    rng = np.random.default_rng(args.seed)
    q_id = sim.sample_joints(args.n_identify, rng=rng)
    data_id = sim.measure(q_id, "pose", rng=rng)
    write_measurements(files["train"], data_id, force=True, comment=f"edgecomp demo: simulated {robot.name}, seed {args.seed}")
    cal = identify(robot, data_id)
    rng_h = np.random.default_rng(args.seed + 1000)
    q_hold = sim.sample_joints(200, rng=rng_h, region=sub)
    hold = Measurements(kind="point", q=q_hold, p=sim.true_point(q_hold), source=str(files["check"]))
    write_measurements(files["check"], hold, force=True, comment="edgecomp demo: TRUE positions (noise-free) in the working cell")
    cal.save(files["cal"], force=True)
    steps.done(f"{len(cal.identified())} parameters identified, {len(cal.dropped)} not identifiable")

    # 2 -- active learning ---------------------------------------------------------------------
    steps.start("plan", f"planning the cell's measurements by active learning ({args.candidates} candidates)")
    cand = candidate_grid(robot, sub, args.candidates, seed=args.seed, admissible=sim.admissible)
    session = PlanSession.create(robot, cand, settings=PlanSettings(seed=args.seed), calibration=cal,
                                 calibration_path=files["cal"], region={"source": "demo cell", "bounds_deg": SUB_DEG},
                                 simulator={"robot_seed": cfg.robot_seed, "compliance_max_urad": cfg.compliance_max_urad,
                                            "gear_amp_urad": cfg.gear_amp_urad})
    truth = truth_on_holdout(sim, cal.world_model(), q_hold)
    bar = progress(total=session.settings.max_points, desc="plan")

    def on_step(e):
        if hasattr(bar, "update"):
            bar.update(e["n"] - bar.n)
            bar.set_postfix_str(f"σmax {e['sigma_max_mm']:.3f} mm, true mean {e.get('true_mean_mm', float('nan')):.3f} mm")
        elif not sys.stderr.isatty():
            pass

    run_auto(session, sim, rng=np.random.default_rng(args.seed + 2000), kind="point", truth=truth, on_step=on_step)
    if hasattr(bar, "close"):
        bar.close()
    session.save(files["plan"], force=True)
    last = session.history[-1]
    steps.done(f"stopped by itself after {session.n_measured} measurements ({session.stop_reason}); "
               f"σ max {last['sigma_max_mm']:.3f} mm")

    # 3 -- train + export ----------------------------------------------------------------------
    steps.start("train", "training the hybrid model (geometry + GPR) and exporting the ONNX compensator")
    mq = session.measured_q()
    mp = np.array([m["p_mm"] for m in session.measured], dtype=float) * 1e-3
    cell = Measurements(kind="point", q=mq, p=mp, source=str(files["cell"]))
    write_measurements(files["cell"], cell, force=True, comment="edgecomp demo: the actively planned cell measurements")
    res = train_compensator(robot, cell, "gpr", calibration=cal, holdout=hold, out=files["model"], force=True,
                            export_options={"region_q": cand[:500]})
    geo = train_compensator(robot, cell, "geometric", calibration=cal, out=files["geo"], force=True,
                            export_options={"region_q": cand[:500]})
    info = res.export
    steps.done(f"{info.path.name}: {info.size_bytes / 1024:.0f} kB, {info.n_nodes} nodes, outputs {', '.join(info.outputs)}")

    # 4 -- daemon on a virtual CAN bus ---------------------------------------------------------
    steps.start("daemon", f"edge daemon on a virtual CAN bus: a {args.program_s:g} s target program at 250 Hz")
    from runtime.config import load_config
    from runtime.targetlog import joint_trajectory
    from runtime.virtual_cell import VirtualCell

    rng_p = np.random.default_rng(args.seed + 3000)
    wps = sim.sample_joints(2 + int(args.program_s), rng=rng_p, region=sub)
    t, q_prog = joint_trajectory(wps, rate_hz=250.0, max_speed_rad_s=0.5)
    keep = t <= args.program_s
    t, q_prog = t[keep], q_prog[keep]
    channel = f"edgecomp-demo-{id(args)}"
    atomic_write_text(files["config"], _DAEMON_TOML.format(robot=robot.name, model=files["model"].name, channel=channel), force=True)
    dcfg = load_config(files["config"])
    bar = progress(total=len(q_prog), desc="program")
    with VirtualCell(dcfg) as vc:
        prog = vc.run_program(q_prog, progress=(lambda k: bar.update(k - bar.n)) if hasattr(bar, "update") else None)
        stats = vc.stats
    if hasattr(bar, "close"):
        bar.close()
    _write_joints(files["program"], t, q_prog)
    _write_joints(files["commands"], t, prog.q_cmd)
    steps.done(f"{int(prog.received.sum())}/{len(q_prog)} commands received, {prog.frames_sent} frames sent, "
               f"{stats.commands_out} commands out, dropped {stats.frames_dropped}")

    # 5 -- accuracy ------------------------------------------------------------------------------
    steps.start("evaluate", "commanding the simulated robot; TRUE positions before/after")
    p_des = fk_point(robot, q_prog)
    from runtime.compensator import Compensator

    q_geo = Compensator.load(files["geo"], robot=robot).compensate(q_prog)
    ok = prog.received
    stages = {
        "uncompensated": sim.true_point(q_prog) - p_des,
        "geometric": sim.true_point(q_geo) - p_des,
        "hybrid (daemon)": sim.true_point(np.where(ok[:, None], prog.q_cmd, q_prog)) - p_des,
    }
    table = {k: _stats(np.linalg.norm(v[ok], axis=1)) for k, v in stages.items()}
    steps.done()

    # 6 -- report --------------------------------------------------------------------------------
    steps.start("report", "writing run.json and report.html")
    sigma = session.sigma_map(session.fit()) * 1e3
    run_rec = {
        "title": f"edgecomp demo — simulated {robot.name}",
        "robot": robot.name,
        "created": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "accuracy": {
            "order": list(stages),
            "stages": {k: {"err_xyz_mm": (v[ok] * 1e3).round(5).tolist(), **({"p_mm": (p_des[ok] * 1e3).round(2).tolist()} if i == 0 else {})}
                       for i, (k, v) in enumerate(stages.items())},
        },
        "calibration": json.loads(files["cal"].read_text()),
        "plan": {
            "history": session.history,
            "stopped_at": session.n_measured,
            "map": {"x_deg": np.degrees(cand[:, 1]).round(3).tolist(), "y_deg": np.degrees(cand[:, 2]).round(3).tolist(),
                    "sigma_mm": sigma.round(5).tolist(), "joints": [1, 2], "title": "final σ over the candidates [mm]",
                    "measured_deg": np.degrees(mq[:, [1, 2]]).round(3).tolist()},
        },
        "daemon": {"targets sent": len(q_prog), "commands received": int(ok.sum()), "frames in": stats.frames_in,
                   "frames forwarded": stats.frames_forwarded, "frames dropped": stats.frames_dropped,
                   "commands out": stats.commands_out, "state": stats.state.name,
                   "latency p50 [us]": stats.latency_p50_us, "latency p99 [us]": stats.latency_p99_us},
        "tables": {"Held-out targets in the cell (200, TRUE positions)": {
            "columns": ["stage", "n", "mean [mm]", "rms [mm]", "max [mm]"],
            "rows": [[k, v["n"], v["mean_mm"], v["rms_mm"], v["max_mm"]] for k, v in (res.holdout or {}).items()]}},
    }
    atomic_write_text(files["run"], json.dumps(run_rec) + "\n", force=True)
    write_report(run_rec, files["report"], force=True)
    steps.done()

    summary = {
        "robot": robot.name,
        "simulator": {"compliance_max_urad": cfg.compliance_max_urad, "gear_amp_urad": cfg.gear_amp_urad},
        "identify": {"n": args.n_identify, "dropped": [d["name"] for d in cal.dropped]},
        "plan": {"n_measured": session.n_measured, "stop_reason": session.stop_reason},
        "holdout": res.holdout,
        "program": {"targets": len(q_prog), "received": int(ok.sum()), "accuracy": table},
        "model": {"path": str(info.path), "size_bytes": info.size_bytes, "n_nodes": info.n_nodes},
        "timings_s": steps.times,
        "wall_s": round(time.perf_counter() - steps.t_all, 1),
        "files": {k: str(v) for k, v in files.items()},
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print()
    print(f"Accuracy of the simulated {robot.name} on a {args.program_s:g} s program, {int(ok.sum())} targets, TRUE positions [mm]:")
    print(f"  {'stage':<18s} {'mean':>8s} {'rms':>8s} {'max':>8s}")
    for k, s in table.items():
        print(f"  {k:<18s} {s['mean_mm']:8.3f} {s['rms_mm']:8.3f} {s['max_mm']:8.3f}")
    red = 100 * (1 - table["hybrid (daemon)"]["mean_mm"] / table["uncompensated"]["mean_mm"])
    print(f"  mean error {red:.0f} % lower; {session.n_measured} cell measurements chosen by active learning")
    print()
    print(f"Files in {out}/ — open {files['report']} in a browser. Repeat steps by hand with:")
    print(f"  edgecomp identify --robot {robot.name} --data {files['train']} --out {files['cal']} --force")
    print(f"  edgecomp train --robot {robot.name} --data {files['cell']} --calib {files['cal']} --model gpr "
          f"--holdout {files['check']} --out {files['model']} --force")
    print(f"  edgecomp compensate --model {files['model']} --joints {files['program']} --out compensated.csv")
    print(f"  edgecomp report --run {files['run']} --out {files['report']} --force --check")
    print(f"Done in {summary['wall_s']:.0f} s.")
    return 0


def _write_joints(path, t, q) -> None:
    import numpy as np

    from runtime.fileio import atomic_write_text

    lines = ["# edgecomp demo: joints in degrees", "t_s," + ",".join(f"q{i + 1}" for i in range(q.shape[1]))]
    for ti, qi in zip(t, np.degrees(q)):
        lines.append(f"{ti:.4f}," + ",".join(f"{v:.6f}" for v in qi))
    atomic_write_text(path, "\n".join(lines) + "\n", force=True)


_DAEMON_TOML = """\
# edgecomp demo: the daemon on python-can's in-process virtual bus (see deploy/edgecomp.toml)
robot = "{robot}"
model = "{model}"

[source]
kind = "can"
interface = "virtual"
channel = "{channel}"
# planner, daemon and controller share one process (one GIL) on the virtual bus:
# timing is relaxed here; bench/replay.py measures the real latencies
assembly_timeout_s = 0.1

[cycle]
deadline_s = 0.05

[safety]
ramp_in = false          # compare every command of the program, from the first on
max_correction_deg = 0.5
max_correction_mm = 10.0
max_slew_deg = 0.05

[status]
port = 0
"""
