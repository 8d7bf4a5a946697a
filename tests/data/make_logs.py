"""Make the CAN target logs in tests/data (run from the repository root).

    .venv/bin/python tests/data/make_logs.py

The targets are the planner stand-in of ``runtime.targetlog``: minimum-jerk
motion at 250 Hz through waypoints that the simulated KR300
(``trainer.simulator.SimulatedRobot``, robot seed 0) samples in a cell
around a home pose (admissible: within limits, tool above the floor, away
from the wrist singularity). Files:

``planner_joint.asc``
    2 s of joint targets, clean (python-can's ASC writer).
``planner_joint.log``
    The same file converted by can-utils' ``asc2log`` (candump format): the
    standard tools read what edgecomp writes, and edgecomp reads theirs.
    asc2log takes the absolute time from the ASC date header when it can
    parse it (it needs the de_DE locale), else from the clock: only time
    differences matter to the replay.
``planner_faulty.blf``
    2 s of joint targets and 0.4 s of Cartesian targets (the same motion
    as TCP poses of the nominal model) with faults injected: lost,
    duplicated, reordered, bit-flipped, truncated and late frames, and
    foreign frames (seed 5).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import can
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from drivers.can_protocol import FrameEncoder  # noqa: E402
from runtime.kinematics import fk_tool  # noqa: E402
from runtime.robot import load_robot  # noqa: E402
from runtime.targetlog import joint_trajectory, target_messages, write_log  # noqa: E402
from runtime.transforms import T_to_xyz_rpy  # noqa: E402
from trainer.simulator import SimulatedRobot  # noqa: E402

ROBOT = "kuka-kr300-r2500"
HOME_DEG = np.array([0.0, -80.0, 90.0, 0.0, 40.0, 0.0])
CELL_DEG = 20.0


def planner_stream(seconds: float, seed: int):
    """(t, q) of a planner stream lasting ``seconds`` at 250 Hz."""
    robot = load_robot(ROBOT)
    sim = SimulatedRobot(robot)
    home = np.radians(HOME_DEG)
    cell = np.stack([home - np.radians(CELL_DEG), home + np.radians(CELL_DEG)], axis=1)
    wp = sim.sample_joints(12, rng=np.random.default_rng(seed), region=cell)
    t, q = joint_trajectory(np.vstack([home, wp]), rate_hz=250.0, max_speed_rad_s=1.0)
    n = int(round(seconds * 250))
    return t[:n], q[:n]


def mutate(msgs, rng):
    """The faults of a bad bus and a bad sender, a few percent of each."""
    out, shift = [], 0.0
    for m in msgs:
        r = rng.random(6)
        if r[0] < 0.02:  # a foreign frame: unknown ID, random payload and length
            n = int(rng.integers(0, 9))
            out.append(can.Message(timestamp=m.timestamp + shift, arbitration_id=int(rng.integers(0x200, 0x800)),
                                   data=bytes(rng.integers(0, 256, n).astype(np.uint8)), is_extended_id=False))
        if r[1] < 0.02:  # lost
            continue
        if r[2] < 0.01:  # the sender stalls: this and later frames are 20 ms late
            shift += 0.02
        data = bytearray(m.data)
        if r[3] < 0.02:  # one bit flipped on the wire
            data[int(rng.integers(0, 8))] ^= 1 << int(rng.integers(0, 8))
        elif r[3] > 0.99:  # a sender bug: the frame cut short
            data = data[: int(rng.integers(0, 8))]
        mm = can.Message(timestamp=m.timestamp + shift, arbitration_id=m.arbitration_id, data=bytes(data),
                         is_extended_id=False)
        out.append(mm)
        if r[4] < 0.02:  # duplicated
            out.append(can.Message(timestamp=mm.timestamp + 1e-5, arbitration_id=mm.arbitration_id,
                                   data=mm.data, is_extended_id=False))
        if r[5] < 0.03 and len(out) >= 2:  # two frames swapped (multiple transmit buffers)
            a, b = out[-2], out[-1]
            out[-2] = can.Message(timestamp=a.timestamp, arbitration_id=b.arbitration_id, data=b.data,
                                  is_extended_id=False)
            out[-1] = can.Message(timestamp=b.timestamp, arbitration_id=a.arbitration_id, data=a.data,
                                  is_extended_id=False)
    return out


def main() -> None:
    robot = load_robot(ROBOT)
    t, q = planner_stream(2.0, seed=1)
    write_log(HERE / "planner_joint.asc", target_messages(t, q=q), force=True)
    asc2log = shutil.which("asc2log")
    if asc2log is None:
        raise SystemExit("asc2log not found: apt-get install can-utils")
    subprocess.run([asc2log, "-I", str(HERE / "planner_joint.asc"), "-O", str(HERE / "planner_joint.log")],
                   check=True)

    t2, q2 = planner_stream(2.4, seed=2)
    enc = FrameEncoder()
    joint = target_messages(t2[:500], q=q2[:500], encoder=enc)
    xyz, rpy = T_to_xyz_rpy(fk_tool(robot, q2[500:]))
    cart = target_messages(t2[500:], xyz_m=xyz, rpy_rad=rpy, encoder=enc)
    write_log(HERE / "planner_faulty.blf", mutate(joint + cart, np.random.default_rng(5)), force=True)


if __name__ == "__main__":
    main()
