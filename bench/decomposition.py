"""Benchmark: how far motion-decomposition poses are from direct poses (bpnn paper, section 3).

    python bench/decomposition.py                  # markdown table on stdout
    python bench/decomposition.py --out table.md   # ... or into a file (atomically)
    edgecomp bench --only decomposition            # position mean / max per scenario, informational rows

Protocol: the simulated KUKA KR300 R2500 (``SimulatedRobot``, robot seed
``--robot-seed``), split joints 1-3 / 4-6, reference configuration
``q_ref`` (``--q-ref-deg``, default 0, -90, 90, 0, 45, 0 deg), ``m`` = 125 and
``n`` = 175 group configurations drawn uniformly over the joint limits (the
paper's numbers: 300 measurements, 21,875 composed poses), each measured
configuration admissible (tool above the floor, wrist away from its
singularity). For each error scenario the 1 + m + n planned configurations
are "measured" (TRUE poses, or noisy pose measurements where stated), composed
by ``T = T1 T0^-1 T2``, and compared with the direct TRUE pose at the composed
configuration: position [mm] and orientation [deg] distance, mean and max
over the m x n poses. Scenarios switch the simulator's error sources on one
at a time (``SimConfig.ideal`` plus the named terms at their default
magnitudes).

The column "effect" is the size of the non-geometric part itself at the
composed configurations (direct TRUE pose vs the true geometry), to read the
composition error against.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from dataclasses import fields

import numpy as np

from runtime.fileio import atomic_write_text
from runtime.kinematics import fk_tool
from runtime.robot import load_robot
from trainer.decomposition import compose, plan_decomposition, pose_errors, poses_from_measurements, sample_groups
from trainer.simulator import SimConfig, SimulatedRobot

ROBOT = "kuka-kr300-r2500"
Q_REF_DEG = (0.0, -90.0, 90.0, 0.0, 45.0, 0.0)


def geometry_terms() -> dict:
    """The geometric error magnitudes of the default SimConfig (every ``sigma_*`` field)."""
    d = SimConfig()
    return {f.name: getattr(d, f.name) for f in fields(SimConfig) if f.name.startswith("sigma_")}


def scenarios(robot, robot_seed: int) -> list[tuple[str, SimConfig, str]]:
    """(label, config, how it is measured): "true" poses or "pose" / "smr3" measurements with noise."""
    g = geometry_terms()
    payload3 = 3.0 * SimulatedRobot(robot, SimConfig(robot_seed=robot_seed)).payload_kg
    gear = dict(gear_amp_urad=SimConfig().gear_amp_urad, motor_amp_urad=SimConfig().motor_amp_urad)
    comp = dict(compliance_max_urad=SimConfig().compliance_max_urad)
    s = robot_seed
    return [
        ("geometry only", SimConfig.ideal(robot_seed=s, **g), "true"),
        ("gear errors only", SimConfig.ideal(robot_seed=s, **gear), "true"),
        ("geometry + gear errors", SimConfig.ideal(robot_seed=s, **g, **gear), "true"),
        ("geometry + constant thermal state (dT 10 K)", SimConfig.ideal(robot_seed=s, **g, thermal_dT_max_K=10.0,
                                                                        thermal_offset_urad_per_K=2.0), "warm"),
        ("gravity compliance only", SimConfig.ideal(robot_seed=s, **comp), "true"),
        ("geometry + gravity compliance", SimConfig.ideal(robot_seed=s, **g, **comp), "true"),
        ("geometry + compliance, payload x3", SimConfig.ideal(robot_seed=s, **g, **comp, payload_kg=payload3), "true"),
        ("default SimConfig (geometry + compliance + gear), TRUE poses", SimConfig(robot_seed=s), "true"),
        ("geometry + thermal drift during the session (0.3 mm, cold start, 20 s/point)",
         SimConfig.ideal(robot_seed=s, **g, drift_mm=0.3, thermal_offset_urad_per_K=2.0), "drift"),
        ("default SimConfig, measured 6-D probe poses (noise)", SimConfig(robot_seed=s), "pose"),
        ("default SimConfig, measured smr3 poses (noise)", SimConfig(robot_seed=s), "smr3"),
    ]


def run(robot_seed: int = 0, m: int = 125, n: int = 175, seed: int = 1, q_ref_deg=Q_REF_DEG) -> list[dict]:
    robot = load_robot(ROBOT)
    q_ref = np.deg2rad(np.asarray(q_ref_deg, dtype=float))
    rows = []
    for label, cfg, how in scenarios(robot, robot_seed):
        sim = SimulatedRobot(robot, cfg)
        rng = np.random.default_rng(seed)
        q1, q2 = sample_groups(robot, m, n, rng=rng, q_ref=q_ref, admissible=sim.admissible)
        plan = plan_decomposition(robot, q_ref, q1, q2)
        Q = plan.configurations
        t0 = time.perf_counter()
        if how == "true":
            T_meas, t_direct = sim.true_tool_pose(Q), None
        elif how == "warm":
            T_meas, t_direct = sim.true_tool_pose(Q, t_s=np.inf), np.inf
        elif how == "drift":
            T_meas = sim.true_tool_pose(Q)  # the default timeline: 20 s per point from cold
            t_direct = None
        else:
            T_meas, t_direct = poses_from_measurements(sim.measure(Q, how, rng=rng)), None
        q, T = compose(plan, T_meas)
        t_comp = time.perf_counter() - t0
        if how == "drift":
            # against the direct pose a measurement would have shown at the time of T1_i
            t1 = sim.timeline(plan.n_measurements)[1 : 1 + m]
            T_dir = sim.true_tool_pose(q, t_s=np.repeat(t1, n))
        else:
            T_dir = sim.true_tool_pose(q, t_s=t_direct)
        dp, dr = pose_errors(T, T_dir)
        ep, er = pose_errors(T_dir, fk_tool(sim.true_model, q))
        row = {
            "scenario": label,
            "measured": how,
            "n_measurements": plan.n_measurements,
            "n_composed": int(q.shape[0]),
            "pos_mean_mm": 1e3 * float(dp.mean()),
            "pos_max_mm": 1e3 * float(dp.max()),
            "rot_mean_deg": math.degrees(float(dr.mean())),
            "rot_max_deg": math.degrees(float(dr.max())),
            "effect_pos_mean_mm": 1e3 * float(ep.mean()),
            "effect_pos_max_mm": 1e3 * float(ep.max()),
            "time_s": t_comp,
        }
        if how in ("pose", "smr3"):  # a direct measurement's own noise, for comparison
            dm = poses_from_measurements(sim.measure(q[:2000], how, rng=rng, t_s=np.zeros(2000)))
            sp, sr = pose_errors(dm, sim.true_tool_pose(q[:2000], t_s=np.zeros(2000)))
            row["direct_noise_pos_mean_mm"] = 1e3 * float(sp.mean())
            row["direct_noise_rot_mean_deg"] = math.degrees(float(sr.mean()))
        rows.append(row)
    return rows


REFERENCES_DEG = [
    (0.0, -90.0, 90.0, 0.0, 45.0, 0.0),
    (0.0, -90.0, 90.0, 0.0, 90.0, 0.0),
    (0.0, -60.0, 30.0, 0.0, 60.0, 0.0),
    (30.0, -110.0, 120.0, 45.0, -45.0, 90.0),
    (0.0, -45.0, 10.0, 0.0, 30.0, 0.0),
]


def reference_sweep(robot_seed: int = 0, m: int = 125, n: int = 175, seed: int = 1) -> list[dict]:
    """The compliance composition error (default SimConfig, TRUE poses) for several references."""
    robot = load_robot(ROBOT)
    sim = SimulatedRobot(robot, SimConfig(robot_seed=robot_seed))
    rows = []
    for ref in REFERENCES_DEG:
        q_ref = np.deg2rad(ref)
        if not sim.admissible(q_ref)[0]:
            continue
        rng = np.random.default_rng(seed)
        q1, q2 = sample_groups(robot, m, n, rng=rng, q_ref=q_ref, admissible=sim.admissible)
        plan = plan_decomposition(robot, q_ref, q1, q2)
        q, T = compose(plan, sim.true_tool_pose(plan.configurations))
        dp, dr = pose_errors(T, sim.true_tool_pose(q))
        rows.append({"q_ref_deg": ref, "pos_mean_mm": 1e3 * float(dp.mean()), "pos_max_mm": 1e3 * float(dp.max()),
                     "rot_mean_deg": math.degrees(float(dr.mean())), "rot_max_deg": math.degrees(float(dr.max()))})
    return rows


def sweep_table(rows: list[dict]) -> str:
    out = ["| q_ref [deg] | position mean / max [mm] | orientation mean / max [deg] |", "|---|---|---|"]
    for r in rows:
        ref = ", ".join(f"{v:g}" for v in r["q_ref_deg"])
        out.append(f"| ({ref}) | {_fmt(r['pos_mean_mm'])} / {_fmt(r['pos_max_mm'])} "
                   f"| {_fmt(r['rot_mean_deg'])} / {_fmt(r['rot_max_deg'])} |")
    return "\n".join(out)


def _fmt(x: float) -> str:
    if x == 0 or abs(x) >= 1e-3:
        return f"{x:.4f}"
    return f"{x:.1e}"


def table(rows: list[dict]) -> str:
    out = [
        "| scenario | position mean / max [mm] | orientation mean / max [deg] | effect itself: position mean / max [mm] |",
        "|---|---|---|---|",
    ]
    for r in rows:
        extra = ""
        if "direct_noise_pos_mean_mm" in r:
            extra = (f" (a direct measurement's own noise: {_fmt(r['direct_noise_pos_mean_mm'])} mm, "
                     f"{_fmt(r['direct_noise_rot_mean_deg'])} deg mean)")
        out.append(
            f"| {r['scenario']}{extra} | {_fmt(r['pos_mean_mm'])} / {_fmt(r['pos_max_mm'])} "
            f"| {_fmt(r['rot_mean_deg'])} / {_fmt(r['rot_max_deg'])} "
            f"| {_fmt(r['effect_pos_mean_mm'])} / {_fmt(r['effect_pos_max_mm'])} |"
        )
    return "\n".join(out)


#: short names of the scenarios for the rows of ``edgecomp bench``
SHORT = {
    "geometry only": "geometry",
    "gear errors only": "gears",
    "geometry + gear errors": "geometry + gears",
    "geometry + constant thermal state (dT 10 K)": "geometry + thermal state",
    "gravity compliance only": "compliance",
    "geometry + gravity compliance": "geometry + compliance",
    "geometry + compliance, payload x3": "geometry + compliance, payload x3",
    "default SimConfig (geometry + compliance + gear), TRUE poses": "default SimConfig, TRUE",
    "geometry + thermal drift during the session (0.3 mm, cold start, 20 s/point)": "geometry + thermal drift",
    "default SimConfig, measured 6-D probe poses (noise)": "default SimConfig, 6-D probe",
    "default SimConfig, measured smr3 poses (noise)": "default SimConfig, smr3",
}


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench``: composed vs direct TRUE pose per scenario (informational, no targets).

    The protocol is cheap (about 2 s), so ``quick`` runs it unchanged: the
    paper's m = 125, n = 175 (21,875 composed poses) on the KR300, robot seed 0.
    Exact compositions (geometry, gears, a constant thermal state) show ~1e-12 mm.
    """
    rows = []
    for r in run():
        label = SHORT.get(r["scenario"], r["scenario"])
        note = (f"{r['scenario']}: {r['n_measurements']} measurements -> {r['n_composed']} composed poses; "
                f"orientation mean / max {r['rot_mean_deg']:.3g} / {r['rot_max_deg']:.3g} deg; the effect itself "
                f"{r['effect_pos_mean_mm']:.3g} / {r['effect_pos_max_mm']:.3g} mm (mean / max)")
        if "direct_noise_pos_mean_mm" in r:
            note += f"; a direct measurement's own noise {r['direct_noise_pos_mean_mm']:.3g} mm mean"
        rows.append({"name": f"{label}: position mean", "value": r["pos_mean_mm"], "unit": "mm", "target": None,
                     "pass": None, "note": note})
        rows.append({"name": f"{label}: position max", "value": r["pos_max_mm"], "unit": "mm", "target": None,
                     "pass": None})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot-seed", type=int, default=0)
    ap.add_argument("--seed", type=int, default=1, help="seed of the group configurations and the noise")
    ap.add_argument("--m", type=int, default=125, help="group-1 (joints 1-3) configurations")
    ap.add_argument("--n", type=int, default=175, help="group-2 (joints 4-6) configurations")
    ap.add_argument("--q-ref-deg", default=",".join(f"{v:g}" for v in Q_REF_DEG),
                    help="reference configuration, comma-separated degrees")
    ap.add_argument("--out", help="write the markdown here (atomically) instead of stdout")
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    args = ap.parse_args(argv)
    q_ref = [float(v) for v in args.q_ref_deg.split(",")]
    t0 = time.perf_counter()
    rows = run(args.robot_seed, args.m, args.n, args.seed, q_ref)
    head = (
        f"{ROBOT}, robot seed {args.robot_seed}, split joints 1-3 / 4-6, q_ref = ({args.q_ref_deg}) deg, "
        f"m = {args.m}, n = {args.n}: {rows[0]['n_measurements']} measurements -> {rows[0]['n_composed']} "
        f"composed poses, compared with the direct TRUE pose at each composed configuration. "
        f"python {platform.python_version()}, {time.perf_counter() - t0:.1f} s in all."
    )
    sweep = reference_sweep(args.robot_seed, args.m, args.n, args.seed)
    text = (head + "\n\n" + table(rows) + "\n\nDefault SimConfig, TRUE poses, other reference configurations:\n\n"
            + sweep_table(sweep) + "\n")
    if args.out:
        atomic_write_text(args.out, text, force=args.force)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
