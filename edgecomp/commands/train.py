"""``edgecomp train``: tracker data -> one ONNX compensator file."""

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
  --model bpnn       joint-space network q -> dq trained with the IK trick on
                     measured 6D poses (pose or smr3; points: orientation held
                     at nominal) on the nominal model, as in the bpnn paper.
                     The command for a nominal target q is q + dq(q). It needs
                     thousands of poses (motion decomposition) and suits robots
                     whose nominal error is already small; with mm-level
                     geometric errors the geometric model is usually better
                     (see bench/bpnn-results.md) — check with --holdout.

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
"""


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--data", required=True, metavar="D.csv", help="measurements (tracker export)")
    p.add_argument("--model", required=True, choices=("geometric", "gpr", "elm", "bpnn"), help="compensator kind")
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


def run(args) -> int:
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
