"""``edgecomp train``: tracker data -> one ONNX compensator file (``--model imu``: IMU data -> IMU estimator)."""

from __future__ import annotations

import sys

from ._common import add_data_options, add_output_options, add_robot_option, emit, fmt_stats, load_robot_arg, read_data_arg

DESCRIPTION = """\
Train the compensator and write it as ONE self-contained ONNX file, the only
file the edge box needs (see 'edgecomp compensate', 'edgecomp run').

  --model geometric  identified kinematics only (DH/MDH, base, tool)
  --model gpr        geometric + Gaussian-process residual (Matern 3/2 +
                     white noise; hybrid-gpr paper). Best with a few dozen
                     points in the region the robot works in (edgecomp plan).
  --model elm        geometric + extreme-learning-machine residual (elm paper);
                     needs many points (~1000) in the working region.
  --model bpnn       identified geometry + a joint-space network q -> dq
                     trained with the IK trick (bpnn paper) on the identified
                     model and measured 6D poses (pose or smr3; points:
                     orientation held at nominal). The command for a nominal
                     target q is q_g + dq(q_g), q_g the geometric command; the
                     network learns what the geometry leaves (compliance,
                     gears). Check the gain over geometric with --holdout
                     (see bench/bpnn-results.md).
  --model imu        the IMU TCP-position estimator (imu paper; docs/imu.md)
                     from an IMU recording ('edgecomp simulate --kind imu'):
                     an MLP on feature windows, grid search with time-series
                     cross-validation, the last part in time held out.
                     --out E.json (estimator file) or E.onnx (with E.json
                     beside it), used by the daemon's [imu] model. --robot
                     must match the robot the CSV header comment names.

The geometry is identified from the same data unless --calib CAL.json (from
'edgecomp identify') is given. For geometric/gpr/elm the command is found by
the hybrid iterative compensation (a fixed number of Jacobian steps on the
identified model, unrolled in the graph; position by default, --full-pose
for position and orientation).

With --holdout H.csv the held-out errors per stage (nominal, geometric,
hybrid) are printed and stored in the file's metadata.

Examples:
  edgecomp train --robot kuka-kr300-r2500 --data train.csv --model gpr --out comp.onnx
  edgecomp train --robot kuka-kr300-r2500 --data cell.csv --calib cal.json \\
      --model elm --holdout check.csv --out comp.onnx
  edgecomp train --robot kuka-kr300-r2500 --data poses.csv --model bpnn --out comp.onnx
  edgecomp train --robot kuka-kr300-r2500 --data imu.csv --model imu --out imu.onnx
"""


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--data", required=True, metavar="D.csv", help="measurements (tracker export)")
    p.add_argument("--model", required=True, choices=("geometric", "gpr", "elm", "bpnn", "imu"),
                   help="compensator kind, or imu (the IMU estimator)")
    add_output_options(p, out_help="compensator M.onnx")
    p.add_argument("--calib", metavar="CAL.json", help="use this identified geometry instead of identifying from --data")
    p.add_argument("--holdout", metavar="H.csv", help="held-out measurements to report errors on (not used for fitting)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the residual model (default 0)")
    p.add_argument("--full-pose", action="store_true", help="compensate position and orientation (default: position)")
    p.add_argument("--n-iter", type=int, default=None, metavar="K",
                   help="Jacobian steps unrolled in the graph (default: the fewest that converge to 1 um on the joint range)")
    g = p.add_argument_group("residual model options")
    g.add_argument("--max-points", type=int, default=None, metavar="M", help="gpr: keep at most M training points (default 300)")
    g.add_argument("--hidden", default=None, metavar="H",
                   help="elm: hidden nodes, an integer or 'auto' (chosen by validation, default); "
                        "bpnn: hidden layer sizes, comma separated (default 30,15)")
    g.add_argument("--activation", default=None, choices=("sigmoid", "rbf"), help="elm: hidden node type (default sigmoid)")
    g = p.add_argument_group("imu model options")
    g.add_argument("--window", type=int, default=4, metavar="W", help="imu: frames per input window (default 4)")
    g.add_argument("--stride", type=int, default=5, metavar="S", help="imu: frames between window frames (default 5)")
    g.add_argument("--epochs", type=int, default=30, metavar="N", help="imu: epochs of the final fit (default 30)")
    g.add_argument("--cv-epochs", type=int, default=8, metavar="N", help="imu: epochs per grid point and fold (default 8)")
    g.add_argument("--holdout-fraction", type=float, default=0.15, metavar="F",
                   help="imu: last fraction in time held out (default 0.15)")
    g.add_argument("--grid", default=None, metavar="JSON",
                   help='imu: the search grid, e.g. \'{"hidden_layers": [1], "width": [16, 32]}\' '
                        "(missing keys: the default values; {} : no search)")
    add_data_options(p)


def _options(args) -> dict:
    from runtime.errors import InputError

    o = {}
    if args.model == "gpr" and args.max_points is not None:
        o["max_points"] = args.max_points
    if args.model == "elm":
        if args.hidden is not None:
            o["n_hidden"] = "auto" if args.hidden == "auto" else _int(args.hidden, "--hidden")
        if args.activation:
            o["activation"] = args.activation
    if args.model == "bpnn" and args.hidden is not None:
        try:
            o["hidden"] = tuple(int(x) for x in args.hidden.split(","))
        except ValueError:
            raise InputError(f"--hidden: expected sizes like 30,15, got {args.hidden!r}") from None
    return o


def _int(s, name):
    from runtime.errors import InputError

    try:
        return int(s)
    except ValueError:
        raise InputError(f"{name}: expected an integer or 'auto', got {s!r}") from None


def _csv_robot(path) -> str | None:
    """The robot named in the leading comment of an IMU CSV ('... robot NAME, ...'), or None."""
    import re

    try:
        with open(path, encoding="utf-8-sig") as f:
            for line in f:
                if not line.startswith("#"):
                    return None
                m = re.search(r"\brobot ([A-Za-z0-9_.\-]+)", line)
                if m:
                    return m.group(1)
    except (OSError, UnicodeDecodeError):
        return None  # train_imu reports the unreadable file
    return None


def _run_imu(args) -> int:
    import json

    from runtime.errors import InputError
    from trainer.imu import train_imu

    robot = load_robot_arg(args)
    named = _csv_robot(args.data)
    if named is not None and named != robot.name:
        raise InputError(f"{args.data}: line 1: the recording is of robot {named!r}, --robot is {robot.name!r}")
    grid = None
    if args.grid is not None:
        try:
            grid = json.loads(args.grid)
        except json.JSONDecodeError as e:
            raise InputError(f"--grid: not JSON ({e})") from None
        if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
            raise InputError(f"--grid: expected an object of non-empty lists, got {args.grid!r}")
    for name in ("window", "stride", "epochs", "cv_epochs"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if not 0.0 < args.holdout_fraction < 1.0:
        raise InputError(f"--holdout-fraction: must be in (0, 1), got {args.holdout_fraction}")
    res = train_imu(args.data, args.out, force=args.force, holdout_fraction=args.holdout_fraction,
                    window=args.window, stride=args.stride, grid=grid, cv_epochs=args.cv_epochs,
                    epochs=args.epochs, random_state=args.seed, robot=robot.name,
                    log=lambda m: print(f"==> {m}", file=sys.stderr, flush=True))
    h = res["holdout"]
    lines = [f"{robot.name}: imu estimator from {res['n']} samples ({args.data}), best {res['best']}",
             f"  holdout  RMSE {h['rms_mm']:.3f} mm, max {h['max_mm']:.3f} mm over {h['n']} samples "
             f"(paper: 0.82 mm RMSE, 0.9 mm max)",
             f"wrote {res['out']}"]
    emit(args, {"kind": "imu", **res}, "\n".join(lines))
    return 0


def run(args) -> int:
    if args.model == "imu":
        return _run_imu(args)
    from runtime.fileio import check_output
    from trainer.train import train_compensator

    out = check_output(args.out, force=args.force)
    robot = load_robot_arg(args)
    data = read_data_arg(args, args.data, robot)
    hold = read_data_arg(args, args.holdout, robot) if args.holdout else None
    cal = None
    if args.calib:
        from trainer.calibration import load_calibration

        cal = load_calibration(args.calib)
    exp = {"position_only": not args.full_pose}
    if args.n_iter is not None:
        exp["n_iter"] = args.n_iter
    res = train_compensator(
        robot, data, args.model, out=out, force=args.force, calibration=cal, frame=args.frame, holdout=hold,
        seed=args.seed, options=_options(args), export_options=exp,
        log=lambda m: print(f"==> {m}", file=sys.stderr, flush=True),
    )
    info = res.export
    lines = [f"{robot.name}: {args.model} compensator from {len(data)} {data.kind} measurements ({data.source})"]
    lines += [f"  note: {n}" for n in res.notes]
    if res.holdout:
        for stage, s in res.holdout.items():
            lines.append(f"  holdout  {stage:<9s} {fmt_stats(s)}")
        h = res.holdout
        if "hybrid" in h and h["hybrid"]["mean_mm"] > h["geometric"]["mean_mm"]:
            msg = (f"the {args.model} model ({h['hybrid']['mean_mm']:.3f} mm mean) is LESS accurate on the held-out data "
                   f"than the geometric model alone ({h['geometric']['mean_mm']:.3f} mm); consider --model geometric or gpr")
            lines.append(f"  WARNING: {msg}")
            res.notes.append(msg)
    lines.append(f"  graph: {info.n_nodes} nodes, {info.size_bytes / 1024:.1f} kB, outputs {', '.join(info.outputs)}, "
                 f"{info.n_iter} compensation steps")
    lines.append(f"wrote {info.path}")
    summary = {"out": str(info.path), "kind": args.model, "n": len(data), "holdout": res.holdout, "n_nodes": info.n_nodes,
               "size_bytes": info.size_bytes, "outputs": list(info.outputs), "n_iter": info.n_iter,
               "timings_s": res.timings_s, "notes": res.notes}
    emit(args, summary, "\n".join(lines))
    return 0
