"""``edgecomp simulate --kind imu``: an IMU recording of the simulated robot (trainer/imu_sim.py)."""

from __future__ import annotations

import json
import math

from ._common import emit, load_robot_arg


def _check(args):
    from runtime.errors import InputError

    if args.n is None:
        raise InputError("--n: required with --kind imu (the number of samples, 100 per second)")
    if args.n < 8:
        raise InputError(f"--n: at least 8 samples with --kind imu, got {args.n}")
    for opt, bad in (("--region", args.region is not None), ("--joints", args.joints is not None),
                     ("--frame tracker", args.frame != "base")):
        if bad:
            raise InputError(f"{opt}: not with --kind imu (the IMU program runs in its own work box, base frame)")
    for name in ("seed", "robot_seed"):
        if getattr(args, name) < 0:
            raise InputError(f"--{name.replace('_', '-')}: must be >= 0, got {getattr(args, name)}")
    if args.drift_mm is not None and not (math.isfinite(args.drift_mm) and args.drift_mm >= 0):
        raise InputError(f"--drift-mm: must be a non-negative number, got {args.drift_mm}")
    if not (math.isfinite(args.tau_s) and args.tau_s > 0):
        raise InputError(f"--tau-s: must be a positive number, got {args.tau_s}")
    if not math.isfinite(args.t0_s):
        raise InputError(f"--t0-s: must be a finite number, got {args.t0_s}")
    if not (math.isfinite(args.imu_noise) and args.imu_noise >= 0):
        raise InputError(f"--imu-noise: must be a number >= 0, got {args.imu_noise}")


def run_imu(args) -> int:
    import numpy as np

    from runtime.fileio import atomic_write_text, check_output
    from trainer.imu_sim import ImuNoise, simulate_imu, write_imu_csv
    from trainer.simulator import SimConfig, SimulatedRobot

    _check(args)
    out = check_output(args.out, force=args.force)
    if args.truth_out is not None:
        from pathlib import Path

        from runtime.errors import InputError

        if Path(args.truth_out).resolve() == Path(args.out).resolve():
            raise InputError("--truth-out: must differ from --out")
        check_output(args.truth_out, force=args.force)
    robot = load_robot_arg(args)
    cfg = SimConfig(robot_seed=args.robot_seed, drift_mm=args.drift_mm, thermal_tau_s=args.tau_s, t0_s=args.t0_s)
    sim = SimulatedRobot(robot, cfg)
    noise = ImuNoise.ideal() if args.true else ImuNoise().scaled(args.imu_noise)
    data = simulate_imu(sim, args.n, rng=np.random.default_rng(args.seed), noise=noise, t0_s=args.t0_s)
    what = "error-free IMU features (--true)" if args.true else f"simulated IMU, sensor errors x{args.imu_noise:g}"
    comment = (
        f"edgecomp simulate --kind imu: {what}, robot {robot.name}, robot_seed {args.robot_seed}, seed {args.seed}, "
        f"{data.setup.rate_hz:g} Hz\n"
        "features: orientation (intrinsic ZYX Euler roll, pitch, heading; Earth frame x north, y west, z up), "
        "angular velocity, accelerometer, magnetic field, linear acceleration, gravity (IMU frame), temperature; "
        "x_mm, y_mm, z_mm: TRUE TCP, robot base frame"
        + (f"\ndrift {args.drift_mm} mm (tau {args.tau_s} s)" if args.drift_mm else "")
    )
    write_imu_csv(out, data, force=args.force, comment=comment)
    if args.truth_out is not None:
        atomic_write_text(args.truth_out, json.dumps(sim.truth_dict(), indent=2, sort_keys=True) + "\n",
                          force=args.force)
    shares = data.shares()
    summary = {
        "out": str(out),
        "n": len(data),
        "kind": "imu",
        "robot": robot.name,
        "robot_seed": args.robot_seed,
        "seed": args.seed,
        "rate_hz": data.setup.rate_hz,
        "t_s": [float(data.t_s[0]), float(data.t_s[-1])],
        "imu_noise": 0.0 if args.true else args.imu_noise,
        "shares": shares,
        "segments": len(data.segments),
        "dT_max_K": sim.dT_max_K,
        "truth_out": args.truth_out,
    }
    text = (
        f"wrote {len(data)} IMU samples ({len(data) / data.setup.rate_hz:.1f} s at {data.setup.rate_hz:g} Hz) "
        f"of {robot.name} (robot_seed {args.robot_seed}, seed {args.seed}) to {out}\n"
        f"trajectories: circles {shares['circle']:.0%}, squares {shares['square']:.0%}, ramps {shares['ramp']:.0%} "
        f"of the samples, {len(data.segments)} segments"
    )
    emit(args, summary, text)
    return 0
