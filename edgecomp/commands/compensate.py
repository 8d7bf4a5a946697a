"""``edgecomp compensate``: batch compensation of an offline program's joints."""

from __future__ import annotations

import sys

import numpy as np

from ._common import add_output_options, emit, progress

DESCRIPTION = """\
Batch (offline program) compensation: the joint targets of J.csv, written
for the nominal robot, are turned into the joint commands that put the real
robot where the nominal one would have been, with the compensator model
M.onnx (from 'edgecomp train'). Only onnxruntime is needed, as on the robot.

J.csv: columns q1..qN [deg] (N = the model's joints), one target per row,
'#' comments allowed, same reading rules (and --sep/--decimal/--columns) as
the tracker exports. Other columns (an 'id', a speed, ...) are passed
through to C.csv unchanged, after the joints.

C.csv: the same rows, q1..qN the corrected commands [deg, 9 decimals].

--robot R checks that the model was built for that robot file (name and
hash of its nominal description) and warns about targets and commands
outside its joint limits.

Safety: a correction is a fraction of a degree. Near a singular
configuration the fixed-step iteration in the model may not converge and
give a wild command; a target whose correction exceeds --max-correction-deg
on any joint (default 5) is an error: nothing is written and the rows are
listed (move those targets away from the singularity, or raise the limit;
0 turns the check off).

Examples:
  edgecomp compensate --model kr300.onnx --joints program.csv --out program_comp.csv
  edgecomp compensate --model kr300.onnx --joints prog.csv --sep ';' --decimal ',' \\
      --robot kuka-kr300-r2500 --out prog_comp.csv --json
"""

CHUNK = 10_000
"""Rows per onnxruntime call (and per progress step)."""


def add_model_options(p) -> None:
    """``--model``, ``--joints``, the optional ``--robot`` and the joint-file options."""
    p.add_argument("--model", required=True, metavar="M.onnx", help="compensator model (from 'edgecomp train')")
    p.add_argument("--joints", required=True, metavar="J.csv", help="joint targets q1..qN [deg]")
    p.add_argument(
        "--robot",
        metavar="R.toml",
        help="check that the model was built for this robot (file, or the name of a built-in robot)",
    )
    g = p.add_argument_group("joint file options")
    g.add_argument("--columns", metavar="MAP.toml", help="rename and rescale columns of another export")
    g.add_argument("--sep", default=",", help="field separator (default ','; ';' for European exports)")
    g.add_argument("--decimal", default=".", help="decimal mark (default '.'; ',' for European exports)")


def load_model_arg(args):
    """The checked :class:`~runtime.compensator.Compensator` of ``--model`` (and ``--robot``).

    A model that cannot be used is a bad input file: it is reported as an
    :class:`~runtime.errors.InputError` (exit status 2).
    """
    from runtime.compensator import Compensator
    from runtime.errors import InputError, ModelError

    robot = None
    if getattr(args, "robot", None):
        from runtime.robot import load_robot

        robot = load_robot(args.robot)
    try:
        return Compensator.load(args.model, robot=robot), robot
    except ModelError as e:
        raise InputError(str(e)) from None


def read_joints_arg(args, comp):
    """``(q [rad] (n, dof), extra columns)`` of ``--joints`` for the model's joints."""
    from runtime.measurements import read_joints

    return read_joints(
        args.joints,
        dof=comp.dof,
        columns=args.columns,
        sep=args.sep,
        decimal=args.decimal,
        warn=lambda msg: print(f"warning: {msg}", file=sys.stderr),
    )


def warn_limits(args, robot, q) -> int | None:
    """Warn about targets outside the robot's joint limits; returns their number (None: no --robot)."""
    if robot is None:
        return None
    if q.shape[0] == 0:
        return 0
    outside = np.flatnonzero(~robot.within_limits(q))
    if outside.size:
        first = ", ".join(str(i + 1) for i in outside[:5])
        more = f" and {outside.size - 5} more" if outside.size > 5 else ""
        print(
            f"warning: {args.joints}: {outside.size} target(s) outside the joint limits of {robot.name} "
            f"(data rows {first}{more})",
            file=sys.stderr,
        )
    return int(outside.size)


def run_batched(fn, q, *, desc: str, source: str = "input"):
    """``fn`` over ``q`` in chunks of :data:`CHUNK` rows, with a progress bar.

    A non-finite model output is reported with its data row of ``source``.
    """
    from runtime.errors import InputError, ModelError

    n = q.shape[0]
    bar = progress(total=n, desc=desc) if n > CHUNK else None
    parts = []
    try:
        for i in range(0, max(n, 1), CHUNK):
            try:
                parts.append(fn(q[i : i + CHUNK]))
            except ModelError as e:
                if getattr(e, "row", None) is None:
                    raise
                # the target is where the model does not work: bad input for this model
                raise InputError(f"{source}: data row {i + e.row + 1}: {e}") from None
            if hasattr(bar, "update"):
                bar.update(min(CHUNK, n - i))
    finally:
        if hasattr(bar, "close"):
            bar.close()
    return parts


def add_arguments(p) -> None:
    add_model_options(p)
    p.add_argument(
        "--max-correction-deg",
        type=float,
        default=5.0,
        metavar="DEG",
        help="refuse the program if any joint's correction exceeds DEG (default 5; 0: no check)",
    )
    add_output_options(p, out_help="corrected joint commands C.csv")


def _row_label(i: int, extra: dict) -> str:
    ids = extra.get("id")
    return f"{i + 1} (id {ids[i]})" if ids else str(i + 1)


def run(args) -> int:
    from runtime.errors import InputError
    from runtime.fileio import check_output
    from runtime.measurements import write_joints

    out = check_output(args.out, force=args.force)
    comp, robot = load_model_arg(args)
    q, extra = read_joints_arg(args, comp)
    n_outside = warn_limits(args, robot, q)
    if not (args.max_correction_deg >= 0):
        raise InputError(f"--max-correction-deg must be >= 0, got {args.max_correction_deg}")
    q_cmd = np.concatenate(run_batched(comp.compensate, q, desc="compensate", source=args.joints), axis=0)
    if args.max_correction_deg > 0 and q.shape[0]:
        big = np.flatnonzero(np.max(np.abs(np.rad2deg(q_cmd - q)), axis=1) > args.max_correction_deg)
        if big.size:
            rows = ", ".join(_row_label(i, extra) for i in big[:5]) + (f" and {big.size - 5} more" if big.size > 5 else "")
            worst = float(np.max(np.abs(np.rad2deg(q_cmd - q))))
            raise InputError(
                f"{args.joints}: {big.size} target(s) need a correction over {args.max_correction_deg:g} deg "
                f"(largest {worst:.3g} deg): data row(s) {rows}; the compensation does not converge there "
                "(near a singular configuration?); nothing written (--max-correction-deg to change the limit)"
            )
    if robot is not None and q.shape[0]:
        outside = np.flatnonzero(~robot.within_limits(q_cmd) & robot.within_limits(q))
        if outside.size:
            print(
                f"warning: {args.joints}: {outside.size} command(s) leave the joint limits of {robot.name} "
                f"although the target is inside (data rows {', '.join(str(i + 1) for i in outside[:5])})",
                file=sys.stderr,
            )
    try:
        write_joints(out, q_cmd, force=args.force, extra=extra)
    except ValueError as e:  # a pass-through column the joint format cannot hold
        raise InputError(f"{args.joints}: {e}") from None

    d_deg = np.rad2deg(q_cmd - q)
    corr = np.abs(d_deg)
    summary = {
        "model": str(args.model),
        "kind": comp.kind,
        "robot": comp.robot_name,
        "joints": str(args.joints),
        "out": str(out),
        "n": int(q.shape[0]),
        "outside_limits": n_outside,
        "max_correction_deg": float(corr.max()) if corr.size else 0.0,
        "max_correction_deg_per_joint": corr.max(axis=0).tolist() if corr.size else [0.0] * comp.dof,
        "rms_correction_deg": float(np.sqrt(np.mean(d_deg**2))) if corr.size else 0.0,
    }
    text = (
        f"{comp.robot_name} ({comp.kind} model {args.model}): {q.shape[0]} targets from {args.joints} -> {out}\n"
        f"  correction: max {summary['max_correction_deg']:.5f} deg, rms {summary['rms_correction_deg']:.5f} deg; "
        "per joint max " + " ".join(f"{v:.5f}" for v in summary["max_correction_deg_per_joint"]) + " deg"
    )
    emit(args, summary, text)
    return 0
