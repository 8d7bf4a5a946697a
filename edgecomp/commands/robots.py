"""``edgecomp robots``: the built-in robot library."""

from __future__ import annotations

import json

DESCRIPTION = """\
List the robot models shipped with edgecomp (models/robots/*.toml), or show
one: its DH table in file units and the flange position at q = 0.

Examples:
  edgecomp robots
  edgecomp robots kuka-kr300-r2500
  edgecomp robots ./my-robot.toml --json
"""


def add_arguments(p) -> None:
    p.add_argument("robot", nargs="?", help="a built-in robot name or a robot file to show")
    p.add_argument("--json", action="store_true", help="machine-readable output")


def run(args) -> int:
    from runtime.kinematics import fk_flange
    from runtime.robot import builtin_robot_dir, load_robot, robot_to_dict

    if args.robot is None:
        rows = []
        for path in sorted(builtin_robot_dir().glob("*.toml")):
            r = load_robot(path)
            rows.append({"name": r.name, "dof": r.dof, "convention": r.convention, "file": str(path)})
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            for row in rows:
                print(f"{row['name']:<24s} {row['dof']} joints  {row['convention']:<4s} {row['file']}")
        return 0
    r = load_robot(args.robot)
    d = robot_to_dict(r)
    flange = fk_flange(r, [0.0] * r.dof)[0, :3, 3] * 1e3
    d["flange_at_zero_mm"] = flange.tolist()
    d["sha256"] = r.sha256()
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    print(f"{r.name} ({r.convention}, {r.dof} joints)  sha256 {d['sha256'][:16]}…")
    print(f"  {'joint':<5s} {'alpha':>9s} {'a':>9s} {'d':>9s} {'offset':>9s} {'sign':>4s}   limits [deg]")
    for i, j in enumerate(d["joints"], 1):
        print(
            f"  {i:<5d} {j['alpha_deg']:9.3f} {j['a_mm']:9.3f} {j['d_mm']:9.3f} {j['theta_offset_deg']:9.3f} "
            f"{j['sign']:4d}   {j['limits_deg'][0]:.1f} .. {j['limits_deg'][1]:.1f}"
        )
    print(f"  tool xyz {d['tool']['xyz_mm']} mm, rpy {d['tool']['rpy_deg']} deg")
    print(f"  flange at q = 0: {', '.join(f'{v:.3f}' for v in flange)} mm")
    return 0
