"""``edgecomp plan``: the active-learning measurement session (init / next / add / status / auto)."""

from __future__ import annotations

import argparse
import math
import sys
import time

from ._common import add_robot_option, emit, load_robot_arg, read_data_arg

DESCRIPTION = """\
Plan the tracker measurements of a sub-workspace by active learning
(hybrid-gpr paper, Algorithm 1): a Gaussian process (Matern 3/2 + fitted
white noise) learns the residual the geometric model leaves; the next
configuration to measure is the candidate where its uncertainty sigma is
largest; the session stops by itself when the spread of sigma over the
candidates (its standard deviation) no longer changes over --window steps
(relative change <= --tol; not tested before --min-points measurements, as
the spread can pause early while the model still improves). The session lives in one JSON file, so the person
at the tracker can stop and resume at any time:

  edgecomp plan init --robot kuka-kr300-r2500 --calib cal.json \\
      --region cell.toml --session s.json --out first.csv
  (measure the configurations in first.csv with the tracker -> m1.csv)
  edgecomp plan add --session s.json --data m1.csv
  edgecomp plan next --session s.json --out next.csv
  (measure next.csv -> m2.csv)
  edgecomp plan add --session s.json --data m2.csv
  ... until 'add' or 'next' says the session has stopped
  edgecomp plan status --session s.json

  edgecomp plan auto --robot kuka-kr300-r2500 --region cell.toml

'auto' runs the whole loop against the built-in simulated robot and prints
each step with the TRUE error of the hybrid model on held-out targets.

REGION.toml: joint ranges in degrees (joints not named keep their limits):
  q1 = [-30, 30]
  q2 = [-90, -50]
  q3 = [60, 110]
  q4 = [-30, 30]
  q5 = [30, 90]
  q6 = [-30, 30]

Run 'edgecomp plan ACTION --help' for the options of each action.
"""

_INIT = """\
Create a session: the candidate set S (a low-discrepancy grid of
--n-candidates admissible configurations over --region, or the joint list
--candidates J.csv in degrees), the --n-init initial points (a Halton
sequence snapped to S) and the settings. The residuals are taken against
the identified geometry of --calib CAL.json (measurements must then be in
the calibration's frame) or, without it, the nominal model (model-free;
measurements registered to the robot base). Prints (and with --out writes,
q1..qN in degrees) the initial configurations to measure.
"""

_NEXT = """\
Print the next configuration(s) to measure, in degrees: the initial points
not measured yet, then the candidate of largest sigma (--count K: K of
them, each chosen as if the previous ones were measured). --out writes them
as a joint file (q1..qN, id = candidate index) for the robot program.
Does not change the session.
"""

_ADD = """\
Add tracker measurements (a tracker CSV: q1..qN deg and x,y,z mm, or a pose
/ smr3 export) to the session, refit the GPR, record the step (n, sigma max,
sigma spread) and check the stopping rule. The session file is updated in
place (atomically). Rows whose joints match a candidate (within 1e-4 deg)
mark it measured; other rows are used as training data too.
"""

_STATUS = """\
Print the session's settings, the measured count and the history table
(n, sigma max, sigma spread; TRUE errors for a simulated session).
"""

_AUTO = """\
Run the whole loop against the built-in simulated robot: optionally
identify the geometry first from --identify N simulated poses over the whole
workspace (the paper's protocol; 0 = model-free on the nominal model; or
give --calib), then the initial points, then one measurement per step until
the session stops. Each step prints n, sigma max, sigma spread and the TRUE
mean / max position error of the hybrid model on --holdout targets sampled
in the same region. --session writes the final session file.

The simulated robot is 'edgecomp simulate's (--robot-seed picks the
instance). --compliance-urad and --gear-urad raise its non-geometric errors
(defaults 100 and 20 urad: the identified geometry alone already reaches
~0.1 mm on the KR300; the paper's KR300 kept 0.46 mm mean after geometric
calibration, which --compliance-urad 500 --gear-urad 100 resembles).
"""


def _positive_int(s: str) -> int:
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {s}")
    return v


def _nonneg_int(s: str) -> int:
    v = int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {s}")
    return v


def _positive_float(s: str) -> float:
    v = float(s)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {s}")
    return v


def _nonneg_float(s: str) -> float:
    v = float(s)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {s}")
    return v


def _session_arg(p, *, required=True, help_="session file S.json"):
    p.add_argument("--session", required=required, metavar="S.json", help=help_)


def _json_arg(p):
    p.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")


def _space_args(p):
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--region", metavar="REGION.toml", help="joint-space box to calibrate (degrees; see 'plan --help')")
    g.add_argument("--candidates", metavar="J.csv", help="candidate configurations (q1..qN in degrees) instead of a grid")
    p.add_argument("--n-candidates", type=_positive_int, default=2000, metavar="M",
                   help="size of the candidate grid over --region (default 2000)")


def _settings_args(p):
    g = p.add_argument_group("active-learning settings")
    g.add_argument("--n-init", type=_positive_int, default=5, metavar="N", help="initial Halton points (default 5, the paper's)")
    g.add_argument("--window", type=_positive_int, default=3, metavar="W",
                   help="steps over which sigma spread must settle before stopping (default 3; the paper warns 1 is too short)")
    g.add_argument("--tol", type=_positive_float, default=0.1, metavar="T",
                   help="allowed relative change of the sigma spread over the window (default 0.1)")
    g.add_argument("--min-points", type=_nonneg_int, default=20, metavar="N",
                   help="do not test the stopping rule before N measurements (default 20; "
                   "a guard against early plateaus of the spread)")
    g.add_argument("--max-points", type=_positive_int, default=60, metavar="M", help="hard cap on measurements (default 60)")
    g.add_argument("--seed", type=_nonneg_int, default=0, metavar="S", help="seed of the grid, Halton points and GPR restarts (default 0)")
    g.add_argument("--isotropic", action="store_true", help="one GPR length scale for all joints (default: one per joint)")
    g.add_argument("--position-only", action="store_true", help="ignore measured orientations (pose / smr3 data)")


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    fmt = argparse.RawDescriptionHelpFormatter

    a = sub.add_parser("init", help="create a session and print the initial points", description=_INIT, formatter_class=fmt)
    add_robot_option(a)
    _space_args(a)
    a.add_argument("--calib", metavar="CAL.json", help="identified geometry (default: the nominal model)")
    _session_arg(a, help_="session file to create (S.json)")
    a.add_argument("--out", metavar="J.csv", help="also write the initial configurations as a joint file")
    a.add_argument("--force", action="store_true", help="overwrite an existing session / --out file")
    _settings_args(a)
    _json_arg(a)
    a.add_argument("--cand-columns", dest="columns", metavar="MAP.toml", help="columns map of the --candidates file")
    a.add_argument("--sep", default=",", help="field separator of --candidates (default ',')")
    a.add_argument("--decimal", default=".", help="decimal mark of --candidates (default '.')")

    a = sub.add_parser("next", help="print the next configuration(s) to measure", description=_NEXT, formatter_class=fmt)
    _session_arg(a)
    a.add_argument("--count", type=_positive_int, default=None, metavar="K",
                   help="how many (default: all pending initial points, then 1)")
    a.add_argument("--out", metavar="J.csv", help="write them as a joint file (q1..qN deg, id)")
    a.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    _json_arg(a)

    a = sub.add_parser("add", help="add tracker measurements, refit, check the stop", description=_ADD, formatter_class=fmt)
    _session_arg(a)
    a.add_argument("--data", required=True, metavar="D.csv", help="measurements (tracker export)")
    a.add_argument("--allow-repeat", action="store_true", help="accept rows whose joints were measured before")
    g = a.add_argument_group("measurement file options (the frame is the calibration's, or the robot base)")
    g.add_argument("--columns", metavar="MAP.toml", help="rename and rescale columns of another export")
    g.add_argument("--sep", default=",", help="field separator (default ','; ';' for European exports)")
    g.add_argument("--decimal", default=".", help="decimal mark (default '.'; ',' for European exports)")
    _json_arg(a)

    a = sub.add_parser("status", help="print the session's history", description=_STATUS, formatter_class=fmt)
    _session_arg(a)
    _json_arg(a)

    a = sub.add_parser("auto", help="run the whole loop against the simulated robot", description=_AUTO, formatter_class=fmt)
    add_robot_option(a)
    _space_args(a)
    a.add_argument("--calib", metavar="CAL.json", help="identified geometry (instead of --identify)")
    a.add_argument("--identify", type=_nonneg_int, default=50, metavar="N",
                   help="identify the geometry from N simulated poses over the whole workspace first "
                   "(default 50; 0: nominal model)")
    a.add_argument("--kind", choices=("point", "pose", "smr3"), default="point", help="what the tracker measures (default point)")
    a.add_argument("--holdout", type=_positive_int, default=200, metavar="N", help="held-out TRUE targets in the region (default 200)")
    a.add_argument("--robot-seed", type=_nonneg_int, default=0, metavar="RS", help="simulated robot instance (default 0)")
    a.add_argument("--compliance-urad", type=_nonneg_float, default=None, metavar="U",
                   help="simulator: joint deflection under the worst gravity load (default 100)")
    a.add_argument("--gear-urad", type=_nonneg_float, default=None, metavar="U", help="simulator: gear error amplitude (default 20)")
    _session_arg(a, required=False, help_="write the final session here")
    a.add_argument("--force", action="store_true", help="overwrite an existing --session file")
    _settings_args(a)
    _json_arg(a)


# ---------------------------------------------------------------------------


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def _settings(args):
    from trainer.planner import PlanSettings

    return PlanSettings(n_init=args.n_init, window=args.window, tol=args.tol, min_points=args.min_points,
                        max_points=args.max_points,
                        seed=args.seed, ard=not args.isotropic, position_only=args.position_only)


def _candidates(args, robot):
    """``(S, region_info, candidates_file, bounds)`` from --region / --candidates."""
    import numpy as np

    from runtime.measurements import read_joints
    from trainer.planner import candidate_grid
    from trainer.simulator import load_region

    if args.region is not None:
        region = load_region(args.region, robot)
        b = region.bounds(robot)
        S = candidate_grid(robot, b, args.n_candidates, seed=args.seed)
        info = {"source": str(args.region), "bounds_deg": np.rad2deg(b).tolist(), "n": int(args.n_candidates)}
        return S, info, None, b
    q, _ = read_joints(args.candidates, dof=robot.dof, columns=getattr(args, "columns", None),
                       sep=getattr(args, "sep", ","), decimal=getattr(args, "decimal", "."), warn=_warn)
    b = np.stack([q.min(axis=0), q.max(axis=0)], axis=1)
    return q, None, args.candidates, b


def _fmt_q(q_rad) -> str:
    import numpy as np

    return "  ".join(f"{v:9.4f}" for v in np.rad2deg(q_rad))


def _points_text(session, idx, title: str) -> str:
    lines = [title]
    dof = session.nominal.dof
    lines.append("  cand  " + "  ".join(f"{'q' + str(i + 1):>9}" for i in range(dof)) + "   [deg]")
    for i in idx:
        lines.append(f"  {int(i):>4}  " + _fmt_q(session.candidates[i]))
    return "\n".join(lines)


def _write_points(args, session, idx) -> None:
    from runtime.measurements import write_joints

    write_joints(args.out, session.candidates[idx], force=args.force, extra={"id": [f"cand{int(i)}" for i in idx]})


def _step_line(e: dict) -> str:
    s = f"n={e['n']:<3d} sigma max {e['sigma_max_mm']:.4f} mm  spread {e['sigma_spread_mm']:.5f} mm"
    if "true_mean_mm" in e:
        s += f"  | TRUE hybrid error mean {e['true_mean_mm']:.4f} mm  max {e['true_max_mm']:.4f} mm"
    return s


def _points_json(session, idx) -> list:
    import numpy as np

    return [{"candidate": int(i), "q_deg": np.rad2deg(session.candidates[i]).tolist()} for i in idx]


# ---------------------------------------------------------------------------


def _run_init(args) -> int:
    from runtime.fileio import check_output
    from trainer.calibration import load_calibration
    from trainer.planner import PlanSession

    check_output(args.session, force=args.force)
    if args.out is not None:
        check_output(args.out, force=args.force)
    robot = load_robot_arg(args)
    settings = _settings(args)
    cal = load_calibration(args.calib) if args.calib else None
    S, region, cfile, _ = _candidates(args, robot)
    session = PlanSession.create(robot, S, settings=settings, calibration=cal, calibration_path=args.calib,
                                 region=region, candidates_file=cfile)
    idx = session.propose(settings.n_init)
    if args.out is not None:
        _write_points(args, session, idx)
    session.save(args.session, force=args.force)
    model = f"calibration {args.calib}" if cal is not None else "the nominal model (model-free)"
    text = (
        f"created session {args.session}: {robot.name}, {S.shape[0]} candidates, residuals against {model}\n"
        + _points_text(session, idx, f"measure these {len(idx)} initial configurations, then 'edgecomp plan add':")
        + (f"\nwritten to {args.out}" if args.out else "")
    )
    emit(args, {"session": args.session, "robot": robot.name, "n_candidates": int(S.shape[0]),
                "model": session.model_info, "next": _points_json(session, idx), "out": args.out}, text)
    return 0


def _run_next(args) -> int:
    from runtime.fileio import check_output
    from trainer.planner import PlanSession

    if args.out is not None:
        check_output(args.out, force=args.force)
    session = PlanSession.load(args.session)
    init = session.in_init_phase()
    count = args.count if args.count is not None else (len(session.pending_init()) if init else 1)
    idx = session.propose(count)
    summary = {"session": args.session, "n_measured": session.n_measured, "stopped": session.stopped,
               "stop_reason": session.stop_reason, "initial_phase": init, "next": _points_json(session, idx),
               "out": args.out}
    if idx.size == 0:
        why = session.stop_reason or "no unmeasured candidate left"
        text = f"nothing more to measure: the session has stopped after {session.n_measured} measurements ({why})"
        emit(args, summary, text)
        return 0
    if args.out is not None:
        _write_points(args, session, idx)
    title = ("initial configuration(s) still to measure:" if init
             else f"next configuration(s) to measure (largest sigma; {session.n_measured} measured so far):")
    text = _points_text(session, idx, title) + (f"\nwritten to {args.out}" if args.out else "")
    emit(args, summary, text)
    return 0


def _run_add(args) -> int:
    from trainer.planner import PlanSession

    session = PlanSession.load(args.session)
    data = read_data_arg(args, args.data, session.nominal)
    was_stopped = session.stopped
    info = session.add(data, allow_repeat=args.allow_repeat)
    session.save(args.session, force=True)
    e = info["entry"]
    lines = [f"added {info['added']} measurement(s) from {args.data} ({info['matched']} on the candidate grid, "
             f"{info['off_grid']} off it); {session.n_measured} in the session"]
    if e is None:
        lines.append(f"initial phase: {len(session.pending_init())} initial point(s) still to measure ('edgecomp plan next')")
    else:
        lines.append(_step_line(e))
        if session.stopped and not was_stopped:
            lines.append(f"STOP: {session.stop_reason}. The training set is complete ({session.n_measured} measurements).")
        elif session.stopped:
            lines.append(f"(the session had already stopped: {session.stop_reason})")
        else:
            lines.append("continue: 'edgecomp plan next' gives the next configuration")
    emit(args, {"session": args.session, **{k: v for k, v in info.items()}, "n_measured": session.n_measured,
                "stopped": session.stopped, "stop_reason": session.stop_reason}, "\n".join(lines))
    return 0


def _run_status(args) -> int:
    from trainer.planner import PlanSession

    session = PlanSession.load(args.session)
    st = session.status()
    s = session.settings
    cal = session.model_info.get("calibration")
    lines = [
        f"session {args.session}: {session.nominal.name} (sha256 {st['robot_sha256'][:12]}…), "
        f"{st['n_candidates']} candidates, residuals against "
        + (f"calibration {cal.get('path')}" if cal else "the nominal model"),
        f"settings: n_init {s.n_init}, window {s.window}, tol {s.tol:g}, min_points {s.min_points}, "
        f"max_points {s.max_points}, seed {s.seed}",
        f"measured: {session.n_measured}"
        + (f" (initial phase: {len(st['pending_init'])} initial point(s) pending)" if st["pending_init"] else ""),
    ]
    if session.history:
        lines.append(session.history_table())
    lines.append(f"stopped: {session.stop_reason}" if session.stopped else "running: 'edgecomp plan next' for the next point")
    emit(args, {"session": args.session, **st}, "\n".join(lines))
    return 0


def _run_auto(args) -> int:
    import numpy as np

    from runtime.fileio import check_output
    from runtime.kinematics import fk_point
    from trainer.calibration import error_stats, load_calibration
    from trainer.identify import identify
    from trainer.planner import PlanSession, run_auto, truth_on_holdout
    from trainer.simulator import SimConfig, SimulatedRobot

    if args.session is not None:
        check_output(args.session, force=args.force)
    t_start = time.perf_counter()
    robot = load_robot_arg(args)
    over = {}
    if args.compliance_urad is not None:
        over["compliance_max_urad"] = args.compliance_urad
    if args.gear_urad is not None:
        over["gear_amp_urad"] = args.gear_urad
    cfg = SimConfig(robot_seed=args.robot_seed, **over)
    sim = SimulatedRobot(robot, cfg)
    ss_ident, ss_hold, ss_meas = np.random.SeedSequence([args.seed, 0x9A7]).spawn(3)
    notes = []
    if args.calib:
        cal = load_calibration(args.calib)
        notes.append(f"geometry: calibration {args.calib}")
    elif args.identify > 0:
        rng = np.random.default_rng(ss_ident)
        qi = sim.sample_joints(args.identify, rng=rng)
        cal = identify(robot, sim.measure(qi, "pose", rng=rng))
        notes.append(f"geometry: identified from {args.identify} simulated poses over the whole workspace")
    else:
        cal = None
        notes.append("geometry: nominal model (model-free)")
    S, region, cfile, bounds = _candidates(args, robot)
    simulator = {"robot_seed": args.robot_seed, "overrides": over, "identify": 0 if args.calib else args.identify,
                 "kind": args.kind, "holdout": args.holdout}
    session = PlanSession.create(robot, S, settings=_settings(args), calibration=cal,
                                 calibration_path=args.calib, region=region, candidates_file=cfile, simulator=simulator)
    q_hold = sim.sample_joints(args.holdout, rng=np.random.default_rng(ss_hold), region=bounds)
    p_true = sim.true_point(q_hold)
    stages = {
        "nominal": error_stats(np.linalg.norm(p_true - fk_point(robot, q_hold), axis=1)),
        "geometric": error_stats(np.linalg.norm(p_true - fk_point(session.model, q_hold), axis=1)),
    }
    truth = truth_on_holdout(sim, session.model, q_hold)
    quiet = args.json

    if not quiet:
        print(f"plan auto: simulated {robot.name} (robot_seed {args.robot_seed}"
              + "".join(f", {k} {v:g}" for k, v in over.items()) + f"), {S.shape[0]} candidates")
        for n_ in notes:
            print(n_)
        print(f"TRUE error on {args.holdout} held-out targets: nominal mean {stages['nominal']['mean_mm']:.4f} / max "
              f"{stages['nominal']['max_mm']:.4f} mm; geometric mean {stages['geometric']['mean_mm']:.4f} / max "
              f"{stages['geometric']['max_mm']:.4f} mm")
        sys.stdout.flush()

    def on_step(e):
        if not quiet:
            print(_step_line(e), flush=True)

    run_auto(session, sim, rng=np.random.default_rng(ss_meas), kind=args.kind, truth=truth, on_step=on_step)
    last = session.history[-1] if session.history else None
    stages["hybrid"] = None if last is None else {"mean_mm": last["true_mean_mm"], "max_mm": last["true_max_mm"]}
    if args.session is not None:
        session.save(args.session, force=args.force)
    elapsed = time.perf_counter() - t_start
    text = (f"stopped after {session.n_measured} measurements: {session.stop_reason}\n"
            f"TRUE hybrid error: mean {last['true_mean_mm']:.4f} mm, max {last['true_max_mm']:.4f} mm "
            f"(geometric alone {stages['geometric']['mean_mm']:.4f} / {stages['geometric']['max_mm']:.4f} mm); "
            f"{elapsed:.1f} s" + (f"\nsession written to {args.session}" if args.session else ""))
    emit(args, {"robot": robot.name, "n_measured": session.n_measured, "stopped": session.stopped,
                "stop_reason": session.stop_reason, "stages": stages, "history": session.history,
                "simulator": simulator, "session": args.session, "elapsed_s": elapsed}, text)
    return 0


_ACTIONS = {"init": _run_init, "next": _run_next, "add": _run_add, "status": _run_status, "auto": _run_auto}


def run(args) -> int:
    return _ACTIONS[args.action](args)
