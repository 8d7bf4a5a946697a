"""edgecomp replay: CAN logs through the daemon's pipeline, log time, deterministic.

The must-show on a short log of the simulator (tests/data, made by
tests/data/make_logs.py): every input frame is accounted for and the
replayed commands equal ``edgecomp compensate`` on the same targets, to the
wire's last bit. The logs are read and written by python-can; can-utils
(``asc2log``, ``log2asc``) convert them both ways and the results replay to
the same commands. A faulty log forwards only the original targets' commands.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.can_protocol import JOINT_SCALE_DEG, FrameAssembler, MsgKind
from drivers.messages import DropReason, JointCommand, JointTarget, StatusCount, StatusSummary
from edgecomp.cli import main as cli

DATA = Path(__file__).resolve().parent / "data"
ROBOT = "kuka-kr300-r2500"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    pytest.importorskip("onnx", reason="the test model is built with onnx.helper (train extra)")
    from test_compensator import build_model

    d = tmp_path_factory.mktemp("replay")
    (d / "m.onnx").write_bytes(build_model())
    (d / "c.toml").write_text(f"""
robot = "{ROBOT}"
model = "m.onnx"
[source]
kind = "can"
interface = "socketcan"
channel = "can0"
[safety]
ramp_in = false           # compare with the batch compensation from the first command on
max_correction_deg = 2.0  # the test model corrects by up to ~0.6 deg
max_correction_mm = 50.0
max_slew_deg = 1.0
""")
    return d


def replay(setup, log, out, *extra):
    return subprocess.run([sys.executable, "-m", "edgecomp", "replay", "--config", str(setup / "c.toml"),
                           "--log", str(log), "--out", str(out), "--json", *extra],
                          capture_output=True, text=True, timeout=120)


def decode(path, accept=(MsgKind.COMMAND_JOINT, MsgKind.STATUS)):
    asm = FrameAssembler(dof=6, accept=accept, timeout_s=0.05)
    out = []
    for m in can.LogReader(str(path)):
        r = asm.feed_message(m)
        if r is not None and not isinstance(r, DropReason):
            out.append(r)
    return out, asm.stats()


def raw(deg):
    return np.round(np.asarray(deg) / JOINT_SCALE_DEG).astype(np.int64)


def assert_equal_on_the_wire(cmd_deg, ref_deg):
    """Replayed commands (wire values) equal the reference rounded to the wire LSB.

    The reference is a CSV with 9 decimals: where it lies within 1e-9 deg of
    a rounding tie, either neighbour is right.
    """
    r = np.asarray(ref_deg) / JOINT_SCALE_DEG
    got = np.round(np.asarray(cmd_deg) / JOINT_SCALE_DEG)
    frac = np.abs(r - np.floor(r) - 0.5)
    tie = frac < 1e-9 / JOINT_SCALE_DEG + 1e-9
    exact = ~tie
    assert np.array_equal(got[exact], np.round(r[exact])), np.abs(got - np.round(r)).max()
    assert np.all(np.abs(got[tie] - r[tie]) <= 0.5 + 1e-6)


def test_must_show_short_log_accounted_and_equal_to_edgecomp_compensate(setup, tmp_path):
    log = DATA / "planner_joint.asc"
    frames_in = list(can.LogReader(str(log)))
    targets, _ = decode(log, accept=(MsgKind.TARGET_JOINT,))
    assert len(targets) == 500 and all(isinstance(t, JointTarget) for t in targets)

    r = replay(setup, log, tmp_path / "out.asc")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["accounted"] and s["frames_read"] == s["frames_in"] == len(frames_in) == 1500
    assert s["frames_forwarded"] == 1500 and s["commands_out"] == 500
    assert sum(s["frames_dropped"].values()) == 0 and s["frames_pending"] == 0

    msgs, st = decode(tmp_path / "out.asc")
    cmds = [m for m in msgs if isinstance(m, JointCommand)]
    assert len(cmds) == 500 and st.frames_dropped == 0
    # the output log carries the totals in its last status pages
    final = {m.page: m.count for m in msgs[-19:] if isinstance(m, StatusCount)}
    assert all(final[int(reason)] == 0 for reason in DropReason)
    assert [m for m in msgs if isinstance(m, StatusSummary)][-1].commands_out == 500

    # edgecomp compensate on the same targets (the wire values, in degrees)
    jc = tmp_path / "targets.csv"
    q_deg = np.array([np.degrees(t.q_rad) for t in targets])
    q_deg = np.round(q_deg / JOINT_SCALE_DEG) * JOINT_SCALE_DEG  # exactly the wire's decimals
    jc.write_text("q1,q2,q3,q4,q5,q6\n" + "\n".join(",".join(f"{v:.5f}" for v in row) for row in q_deg) + "\n")
    assert cli(["compensate", "--model", str(setup / "m.onnx"), "--joints", str(jc),
                "--out", str(tmp_path / "comp.csv")]) == 0
    ref = np.loadtxt(tmp_path / "comp.csv", delimiter=",", skiprows=1, comments="#")[:, :6]
    assert_equal_on_the_wire(np.array([np.degrees(c.q_rad) for c in cmds]), ref)
    assert np.abs(ref - q_deg).max() > 0.01  # the model does correct (a test that could fail)


def test_replay_is_deterministic_in_every_format(setup, tmp_path):
    for suffix in (".asc", ".blf", ".log"):
        a, b = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}"
        assert replay(setup, DATA / "planner_joint.asc", a).returncode == 0
        assert replay(setup, DATA / "planner_joint.asc", b).returncode == 0
        assert a.read_bytes() == b.read_bytes(), suffix
        assert len([m for m in decode(a)[0] if isinstance(m, JointCommand)]) == 500


def test_can_utils_convert_both_ways_and_replay_the_same(setup, tmp_path):
    for tool in ("asc2log", "log2asc"):
        assert shutil.which(tool), f"{tool} is required (apt-get install -y can-utils)"
    # the stored candump log was made from the ASC by asc2log: same frames, same spacing
    a, b = list(can.LogReader(str(DATA / "planner_joint.asc"))), list(can.LogReader(str(DATA / "planner_joint.log")))
    assert [(m.arbitration_id, bytes(m.data)) for m in a] == [(m.arbitration_id, bytes(m.data)) for m in b]
    np.testing.assert_allclose(np.diff([m.timestamp for m in a]), np.diff([m.timestamp for m in b]), atol=2e-6)
    ra, rb = tmp_path / "from_asc.log", tmp_path / "from_log.log"
    assert replay(setup, DATA / "planner_joint.asc", ra).returncode == 0
    assert replay(setup, DATA / "planner_joint.log", rb).returncode == 0
    ca = [(c.seq, raw(np.degrees(c.q_rad)).tolist()) for c in decode(ra)[0] if isinstance(c, JointCommand)]
    cb = [(c.seq, raw(np.degrees(c.q_rad)).tolist()) for c in decode(rb)[0] if isinstance(c, JointCommand)]
    assert ca == cb and len(ca) == 500
    # and our candump output converted to ASC by log2asc reads back the same
    subprocess.run(["log2asc", "-I", str(ra), "-O", str(tmp_path / "conv.asc"), "can0"], check=True,
                   capture_output=True)
    cc = [(c.seq, raw(np.degrees(c.q_rad)).tolist()) for c in decode(tmp_path / "conv.asc")[0]
          if isinstance(c, JointCommand)]
    assert cc == ca


def test_faulty_log_forwards_only_original_targets(setup, tmp_path):
    sys.path.insert(0, str(DATA))
    try:
        from make_logs import planner_stream
    finally:
        sys.path.remove(str(DATA))
    from runtime.compensator import Compensator
    from runtime.robot import load_robot

    comp = Compensator.load(setup / "m.onnx", robot=load_robot(ROBOT))
    _, q = planner_stream(2.4, seed=2)
    wire = np.radians(np.round(np.degrees(q) / JOINT_SCALE_DEG) * JOINT_SCALE_DEG)
    expected = np.degrees(comp.compensate(wire))

    log = DATA / "planner_faulty.blf"
    n_in = len(list(can.LogReader(str(log))))
    r = replay(setup, log, tmp_path / "out.blf")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["accounted"] and s["frames_in"] == n_in
    for reason in ("BAD_CRC", "COUNTER_REPEAT", "UNKNOWN_ID", "STALE", "WRONG_DLC"):
        assert s["frames_dropped"][reason] > 0, reason
    cmds = [c for c in decode(tmp_path / "out.blf")[0] if isinstance(c, JointCommand)]
    assert len(cmds) == s["commands_out"] and 0.75 * 600 < len(cmds) < 600
    j = 0
    for c in cmds:  # in order, each the command of one original target, never a mixture
        d = np.abs(expected[j:] - np.degrees(c.q_rad)).max(axis=1)
        k = int(np.argmin(d))
        tol = 2.6e-5 if j + k < 500 else 2e-3  # joint: the wire LSB; Cartesian: IK of a 1 um / 5e-5 deg pose
        assert d[k] <= tol, (j, k, d[k])
        j += k + 1


def test_bad_inputs_exit_2_and_write_nothing(setup, tmp_path):
    bad = tmp_path / "bad.asc"
    bad.write_text("date Mon Jan 1 00:00:00.000 2024\nbase hex  timestamps absolute\n"
                   " 0.000000 1  110 Rx d 8 zz zz zz\n 0.1 1 nonsense\n 0.2 1  110 Rx d 8 01 02\n")
    # python-can's ASC reader skips lines it cannot parse (they are not frames);
    # the one frame it reads (DLC 8, two bytes) is dropped with its reason
    r = replay(setup, bad, tmp_path / "from_bad.asc")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["frames_read"] == 1 and s["frames_dropped"]["WRONG_DLC"] == 1 and s["commands_out"] == 0
    out = tmp_path / "o.asc"
    r = replay(setup, tmp_path / "nope.asc", out)
    assert r.returncode == 2 and "no such log file" in r.stderr
    (tmp_path / "x.trc").write_text("")
    r = replay(setup, tmp_path / "x.trc", out)
    assert r.returncode == 2 and "unknown log format" in r.stderr
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(bytes(range(256)) * 4)  # not a BLF header
    r = replay(setup, garbage, tmp_path / "g.asc")
    assert r.returncode == 2 and str(garbage) in r.stderr and not (tmp_path / "g.asc").exists()
    existing = tmp_path / "exists.asc"
    existing.write_text("keep")
    r = replay(setup, DATA / "planner_joint.asc", existing)
    assert r.returncode == 2 and "--force" in r.stderr and existing.read_text() == "keep"
    assert not list(tmp_path.glob(".*.tmp")) and not list(tmp_path.glob(".o.asc*"))
