"""``edgecomp predict``: predicted measured points for a list of joint configurations."""

from __future__ import annotations

import csv
import io

import numpy as np

from ._common import add_output_options, emit
from .compensate import add_model_options, load_model_arg, read_joints_arg, run_batched, warn_limits

DESCRIPTION = """\
The calibrated forward model of the compensator M.onnx: where the measured
point (the tool / SMR the model was trained on) is when the robot is given
the joints of J.csv, as the tracker would measure it.

J.csv: columns q1..qN [deg], as for 'edgecomp compensate' (other columns
are passed through). P.csv: q1..qN [deg], x,y,z [mm], sigma_mm (the model's
predicted std of the position error, when it has one, e.g. GPR), then the
passed-through columns: a point-kind tracker file that can be compared with
a measurement directly.

--frame base (default): positions in the robot base frame. --frame tracker:
in the tracker's frame, with the tracker-to-base transform identified when
the model was trained on tracker-frame data (stored in the model; a model
without one is refused).

Examples:
  edgecomp predict --model kr300.onnx --joints poses.csv --out predicted.csv
  edgecomp predict --model kr300.onnx --joints poses.csv --frame tracker --out predicted_tracker.csv
"""


def add_arguments(p) -> None:
    add_model_options(p)
    p.add_argument(
        "--frame",
        choices=("base", "tracker"),
        default="base",
        help="frame of the written points: the robot base (default) or the tracker (uses the "
        "identified tracker-to-base transform stored in the model)",
    )
    add_output_options(p, out_help="predicted points P.csv")


def points_csv(q, p_mm, sigma_mm, extra) -> str:
    """The text of P.csv: q1..qN [deg], x,y,z [mm], sigma_mm, extra columns."""
    n, dof = q.shape
    header = [f"q{i}" for i in range(1, dof + 1)] + ["x", "y", "z"]
    if sigma_mm is not None:
        header.append("sigma_mm")
    header += list(extra)
    q_deg = np.rad2deg(q)
    cols = list(extra.values())
    buf = io.StringIO()
    w = csv.writer(buf, delimiter=",", quotechar='"', lineterminator="\n", quoting=csv.QUOTE_MINIMAL)
    w.writerow(header)
    for r in range(n):
        row = [f"{v:.9f}" for v in q_deg[r]] + [f"{v:.6f}" for v in p_mm[r]]
        if sigma_mm is not None:
            row.append(f"{sigma_mm[r]:.9g}")
        row += [c[r] for c in cols]
        w.writerow(row)
    return buf.getvalue()


def run(args) -> int:
    from runtime.errors import InputError
    from runtime.fileio import atomic_write_text, check_output

    out = check_output(args.out, force=args.force)
    comp, robot = load_model_arg(args)
    if args.frame == "tracker" and comp.T_tracker_base is None:
        raise InputError(
            f"{args.model}: --frame tracker: the model has no tracker transform (metadata 'edgecomp.tracker'); "
            "it was trained on base-frame data, use --frame base"
        )
    q, extra = read_joints_arg(args, comp)
    for name in extra:
        if name in ("x", "y", "z", "sigma_mm"):
            raise InputError(f"{args.joints}: column {name!r} would clash with the predicted column of that name")
    n_outside = warn_limits(args, robot, q)
    parts = run_batched(comp.predict, q, desc="predict", source=args.joints)
    p = np.concatenate([d["p"] for d in parts], axis=0) if parts else np.zeros((0, 3))
    sigma = np.concatenate([d["sigma"] for d in parts], axis=0)[:, 0] if comp.has_sigma else None
    if args.frame == "tracker":
        T = comp.T_tracker_base
        p = p @ T[:3, :3].T + T[:3, 3]
    p_mm = p * 1000.0
    sigma_mm = None if sigma is None else sigma * 1000.0
    atomic_write_text(out, points_csv(q, p_mm, sigma_mm, extra), force=args.force)

    summary = {
        "model": str(args.model),
        "kind": comp.kind,
        "robot": comp.robot_name,
        "joints": str(args.joints),
        "out": str(out),
        "frame": args.frame,
        "n": int(q.shape[0]),
        "outside_limits": n_outside,
        "sigma": comp.has_sigma,
    }
    if sigma_mm is not None and sigma_mm.size:
        summary["sigma_mm"] = {"mean": float(sigma_mm.mean()), "max": float(sigma_mm.max())}
    text = f"{comp.robot_name} ({comp.kind} model {args.model}): {q.shape[0]} points ({args.frame} frame) -> {out}"
    if "sigma_mm" in summary:
        text += f"\n  predicted sigma: mean {summary['sigma_mm']['mean']:.4f} mm, max {summary['sigma_mm']['max']:.4f} mm"
    emit(args, summary, text)
    return 0
