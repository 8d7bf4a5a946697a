"""``edgecomp simulate``: measurements from the built-in simulated robot."""

from __future__ import annotations

import json
import math
import sys

from ._common import add_output_options, add_robot_option, emit, load_robot_arg

_PRECISION = 6  # decimals of the written numbers (mm, deg, s)

DESCRIPTION = """\
Measure the built-in simulated robot: a robot of the given model whose true
geometry, gravity compliance, gear errors and (optionally) thermal drift
differ from the nominal model, measured by a laser tracker (point, 6D probe
pose, three SMRs) or a draw-wire sensor, with realistic noise (robot
repeatability 0.015 mm, tracker 15 um + 5 um/m per axis). The model and its
default magnitudes are documented in docs/simulator.md.

--robot-seed picks the simulated robot instance (the same for every --seed),
--seed the sampled configurations and the noise: training and hold-out files
from different --seed values come from the SAME robot. Same seeds, same bytes.

Examples:
  edgecomp simulate --robot kuka-kr300-r2500 --kind pose --n 50 --out train.csv
  edgecomp simulate --robot kuka-kr300-r2500 --n 200 --seed 2 --true --out hold.csv
  edgecomp simulate --robot kuka-kr300-r2500 --n 30 --region cell.toml --out local.csv
  edgecomp simulate --robot abb-irb120 --kind distance --n 300 --out wire.csv
  edgecomp simulate --robot kuka-kr300-r2500 --n 100 --frame tracker \\
      --truth-out truth.json --out tracker.csv
  edgecomp simulate --robot kuka-kr300-r2500 --n 180 --drift-mm 0.3 --out warmup.csv

REGION.toml limits the sampled joints (degrees; joints not named keep their
limits):
  q1 = [-30, 30]
  q2 = [-100, -60]

Output: a tracker CSV (CONTRACT) with q1..qN [deg], the kind's columns [mm,
deg], sigma_mm (per-axis std of the point; distance: of the length), t_s
(a measurement every --dt-s seconds from --t0-s) and, with a drift
scenario, temp_c. --true writes the noise-free TRUE values instead (the
hold-out truth; same configurations as the noisy file of the same --seed;
sigma_mm 0.001 stands for exact). --truth-out writes the truth (true
parameter vector, deltas to nominal, tracker transform, anchor, config) as
JSON, SI units.
"""


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--n", type=int, metavar="N", help="number of measured configurations (not with --joints)")
    p.add_argument(
        "--kind",
        choices=("point", "pose", "smr3", "distance", "imu"),
        default="point",
        help="point: one SMR at the tool point; pose: 6D probe; smr3: three SMRs on the tool; "
        "distance: draw-wire length to a fixed anchor (default point); "
        "imu: --n samples at 100 Hz of an IMU on the tool along the imu paper's trajectories, "
        "with the TRUE TCP path (docs/imu.md)",
    )
    p.add_argument("--imu-noise", type=float, default=1.0, metavar="K",
                   help="--kind imu: scale of the sensor errors (1: a calibrated BNO055, 0: none; default 1)")
    add_output_options(p, out_help="measurement file D.csv")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the configurations and the noise (default 0)")
    p.add_argument(
        "--robot-seed",
        type=int,
        default=0,
        metavar="RS",
        help="which simulated robot instance (its perturbations); default 0",
    )
    p.add_argument("--region", metavar="REGION.toml", help="sample joints in this joint-space box (degrees)")
    p.add_argument("--joints", metavar="J.csv", help="measure at these joint configurations instead of sampling")
    p.add_argument(
        "--frame",
        choices=("base", "tracker"),
        default="base",
        help="base: data registered to the robot base (default); "
        "tracker: data in the tracker's frame, ~3 m away and turned ~30 deg",
    )
    p.add_argument("--true", action="store_true", help="write the noise-free TRUE values (hold-out truth)")
    p.add_argument("--truth-out", metavar="TRUTH.json", help="also write the simulated truth as JSON")
    g = p.add_argument_group("thermal drift scenario (default: a warmed-up robot, no drift)")
    g.add_argument(
        "--drift-mm",
        type=float,
        metavar="MM",
        help="thermal drift amplitude: mean TCP displacement from cold (t=0) to fully warm",
    )
    g.add_argument("--tau-s", type=float, default=5400.0, metavar="S", help="thermal time constant (default 5400 s)")
    g.add_argument("--t0-s", type=float, default=0.0, metavar="S", help="time of the first measurement (default 0 s)")
    g.add_argument("--dt-s", type=float, default=20.0, metavar="S", help="time between measurements (default 20 s)")


def _check_args(args):
    from runtime.errors import InputError

    if args.joints is None:
        if args.n is None:
            raise InputError("--n: required (the number of configurations), unless --joints is given")
        if args.n < 1:
            raise InputError(f"--n: must be at least 1, got {args.n}")
    else:
        if args.n is not None or args.region is not None:
            raise InputError("--joints: not together with --n or --region")
    for name in ("seed", "robot_seed"):
        if getattr(args, name) < 0:
            raise InputError(f"--{name.replace('_', '-')}: must be >= 0, got {getattr(args, name)}")
    if args.drift_mm is not None and not (math.isfinite(args.drift_mm) and args.drift_mm >= 0):
        raise InputError(f"--drift-mm: must be a non-negative number, got {args.drift_mm}")
    for name in ("tau_s", "dt_s"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"--{name.replace('_', '-')}: must be a positive number, got {v}")
    if not math.isfinite(args.t0_s):
        raise InputError(f"--t0-s: must be a finite number, got {args.t0_s}")


def run(args) -> int:
    if args.kind == "imu":
        from ._simulate_imu import run_imu

        return run_imu(args)
    import numpy as np

    from runtime.errors import InputError
    from runtime.fileio import atomic_write_text, check_output
    from runtime.kinematics import fk_point
    from runtime.measurements import read_joints, write_measurements
    from trainer.calibration import error_stats
    from trainer.simulator import SimConfig, SimulatedRobot, load_region, tracker_pose

    _check_args(args)
    out = check_output(args.out, force=args.force)
    if args.truth_out is not None:
        from pathlib import Path

        if Path(args.truth_out).resolve() == Path(args.out).resolve():
            raise InputError("--truth-out: must differ from --out")
        check_output(args.truth_out, force=args.force)
    robot = load_robot_arg(args)
    region = load_region(args.region, robot) if args.region else None
    cfg = SimConfig(
        robot_seed=args.robot_seed,
        drift_mm=args.drift_mm,
        thermal_tau_s=args.tau_s,
        t0_s=args.t0_s,
        dt_s=args.dt_s,
    )
    T_wb = None
    if args.frame == "tracker":
        T_wb = tracker_pose(cfg.tracker_distance_m, cfg.tracker_yaw_deg, height_m=cfg.tracker_height_m)
    sim = SimulatedRobot(robot, cfg, T_world_base=T_wb)

    # configurations and noise come from separate streams of --seed, so the
    # noisy and the --true file of one seed share their configurations
    ss_q, ss_noise = np.random.SeedSequence(args.seed).spawn(2)
    if args.joints is not None:
        q, _ = read_joints(args.joints, dof=robot.dof, warn=lambda msg: print(f"warning: {msg}", file=sys.stderr))
        outside = ~robot.within_limits(q)
        if outside.any():
            print(
                f"warning: {args.joints}: {int(outside.sum())} configuration(s) outside the joint limits "
                f"of {robot.name} (first: row {int(np.flatnonzero(outside)[0]) + 1}); measured anyway",
                file=sys.stderr,
            )
    else:
        q = sim.sample_joints(args.n, rng=np.random.default_rng(ss_q), region=region)
    # the file holds joints to 1e-6 deg: measure at exactly the written joints
    q = np.deg2rad(np.round(np.rad2deg(q), _PRECISION))
    m = sim.measure(q, args.kind, rng=np.random.default_rng(ss_noise), noise=not args.true)

    what = "noise-free TRUE values" if args.true else "simulated measurements"
    comment = (
        f"edgecomp simulate: {what}, kind {args.kind}, robot {robot.name}, robot_seed {args.robot_seed}, "
        f"seed {args.seed}, frame {args.frame}"
        + (f", region {args.region}" if args.region else "")
        + (f", drift {args.drift_mm} mm (tau {args.tau_s} s)" if args.drift_mm else "")
    )
    write_measurements(out, m, force=args.force, precision=_PRECISION, comment=comment)
    truth = sim.truth_dict()
    if args.truth_out is not None:
        atomic_write_text(args.truth_out, json.dumps(truth, indent=2, sort_keys=True) + "\n", force=args.force)

    summary = {
        "out": str(out),
        "n": len(m),
        "kind": args.kind,
        "robot": robot.name,
        "robot_seed": args.robot_seed,
        "seed": args.seed,
        "frame": args.frame,
        "true": bool(args.true),
        "truth_out": args.truth_out,
        "region": args.region,
        "t_s": [float(m.t_s[0]), float(m.t_s[-1])],
        "dT_max_K": sim.dT_max_K,
        "nominal": None,
    }
    text = (
        f"wrote {len(m)} {args.kind} {what} of {robot.name} "
        f"(robot_seed {args.robot_seed}, seed {args.seed}, frame {args.frame}) to {out}"
    )
    if args.frame == "base" and args.kind != "distance":
        s = error_stats(np.linalg.norm(sim.true_point(q, m.t_s) - fk_point(sim.nominal, q), axis=1))
        summary["nominal"] = s
        text += f"\nnominal model error at these configurations: mean {s['mean_mm']:.3f} mm, max {s['max_mm']:.3f} mm"
    if args.truth_out is not None:
        text += f"\ntruth written to {args.truth_out}"
    emit(args, summary, text)
    return 0
