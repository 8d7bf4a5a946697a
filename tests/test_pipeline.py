"""runtime.pipeline: frames in, safe commands out, every input accounted for.

Expected commands are computed outside the pipeline: the targets' wire
values are quantised here with numpy (round half to even at 5e-5 deg, as
the protocol and cantools do) and run through the test compensator; the
pipeline must produce exactly those, or drop with a reason. Fault injection
mutates a clean frame stream (drop, duplicate, reorder, bit-flip, delay,
random bytes with hypothesis); a command may then be missing, but every
command sent is one of the original targets' (never a mixture of two sets,
never a corrupted value), and ``frames_in`` = forwarded + dropped + pending
+ unsent.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can_protocol import JOINT_SCALE_DEG, FrameEncoder
from drivers.messages import DropReason, FaultCode, JointTarget, State
from runtime.config import IkConfig, SafetyConfig
from runtime.kinematics import fk_tool
from runtime.pipeline import Pipeline
from runtime.robot import load_robot
from runtime.safety import SafetyEnvelope, SafetyLimits
from runtime.sinks import MemorySink
from runtime.targetlog import joint_trajectory, target_messages
from runtime.transforms import T_to_xyz_rpy

ROBOT = load_robot("kuka-kr300-r2500")
WAYPOINTS = np.radians([[10, -80, 90, 5, 40, 20], [35, -60, 70, -20, 60, 90], [-5, -95, 100, 10, 30, -10],
                        [20, -70, 80, 0, 50, 45]])
T, Q = joint_trajectory(WAYPOINTS, rate_hz=250, max_speed_rad_s=1.5)
AMP = 1e-3  # test correction amplitude [rad] (0.057 deg)


class FakeComp:
    """q_cmd = q + AMP sin(q + phase): smooth, within the default limits."""

    dof = 6
    phase = np.arange(6) * 0.7

    def __init__(self, amp=AMP):
        self.amp = amp

    def compensate_one(self, q):
        return q + self.amp * np.sin(q + self.phase)

    def compensate(self, q):
        return q + self.amp * np.sin(q + self.phase)


def quantised(q_rad):
    """Wire value of joint angles, computed independently of drivers.can_protocol."""
    raw = np.round(np.degrees(q_rad) / JOINT_SCALE_DEG)
    return np.radians(raw * JOINT_SCALE_DEG)


def make(comp=None, *, sink=None, deadline_s=None, clock=None, ik=IkConfig(), trim=None, **safety):
    kw = {"ramp_in": False, **safety}
    env = SafetyEnvelope(ROBOT, SafetyLimits.from_config(SafetyConfig(**kw), ROBOT))
    sink = sink or MemorySink()
    extra = {"clock": clock} if clock is not None else {}
    p = Pipeline(robot=ROBOT, compensator=comp or FakeComp(), envelope=env, sink=sink,
                 deadline_s=deadline_s, ik_config=ik, trim=trim, **extra)
    return p, sink


def frames_of(q, t=None, start=100.0):
    t = T[: len(q)] if t is None else t
    return target_messages(np.asarray(t) + start, q=q, encoder=FrameEncoder())


def expected_commands(q):
    return FakeComp().compensate(quantised(q))


def assert_balanced(p, n_in):
    s = p.stats()
    assert s.frames_in == n_in
    assert s.balanced, s
    return s


def test_clean_stream_gives_the_compensated_decoded_targets():
    q = Q[:600]
    msgs = frames_of(q)
    p, sink = make()
    for m in msgs:
        p.feed_frame(m)
    s = assert_balanced(p, len(msgs))
    assert s.commands_out == len(q) and s.frames_forwarded == len(msgs) and s.frames_dropped == 0
    got = np.array([c[0] for c in sink.commands])
    np.testing.assert_allclose(got, expected_commands(q), rtol=0, atol=1e-15)
    assert [c[1] for c in sink.commands] == [i % 16 for i in range(len(q))]
    assert s.state == State.COMPENSATING and sum(s.faults.values()) == 0


def mutate(msgs, rng, *, p_drop=0.03, p_dup=0.03, p_flip=0.03, p_late=0.02, p_swap=0.05, p_junk=0.03):
    """A faulty copy of a frame stream: what a bad bus and a bad sender do."""
    out = []
    shift = 0.0
    for m in msgs:
        r = rng.random(6)
        if r[0] < p_junk:
            n = int(rng.integers(0, 9))
            out.append(can.Message(timestamp=m.timestamp + shift, arbitration_id=int(rng.integers(0, 0x800)),
                                   data=bytes(rng.integers(0, 256, n).astype(np.uint8)), is_extended_id=False))
        if r[1] < p_drop:
            continue
        if r[2] < p_late:
            shift += 0.02  # the sender stalls: the rest of this set is late
        data = bytearray(m.data)
        if r[3] < p_flip:
            data[int(rng.integers(0, 8))] ^= 1 << int(rng.integers(0, 8))
        mm = can.Message(timestamp=m.timestamp + shift, arbitration_id=m.arbitration_id, data=bytes(data),
                         is_extended_id=False)
        out.append(mm)
        if r[4] < p_dup:
            out.append(can.Message(timestamp=mm.timestamp, arbitration_id=mm.arbitration_id, data=mm.data,
                                   is_extended_id=False))
        if r[5] < p_swap and len(out) >= 2:
            out[-1], out[-2] = out[-2], out[-1]
    return out


def assert_only_original_targets(sink, expected):
    """Every command equals an original target's expected command, in order, none twice."""
    j = 0
    for q_cmd, *_ in sink.commands:
        d = np.abs(expected[j:] - q_cmd).max(axis=1)
        k = int(np.argmin(d))
        assert d[k] <= 1e-15, f"command not from any original target (closest {d[k]:.3g} rad)"
        j += k + 1


@pytest.mark.parametrize("seed", range(4))
def test_faulty_stream_forwards_only_original_targets(seed):
    rng = np.random.default_rng(seed)
    q = Q[:800]
    bad = mutate(frames_of(q), rng)
    p, sink = make()
    for m in bad:
        p.feed_frame(m)
    p.finish()
    s = assert_balanced(p, len(bad))
    assert s.frames_pending == 0
    assert_only_original_targets(sink, expected_commands(q))
    assert 0.6 * len(q) < s.commands_out < len(q)
    for reason in (DropReason.BAD_CRC, DropReason.COUNTER_REPEAT, DropReason.UNKNOWN_ID):
        assert s.drops[reason] > 0, reason


frame_st = st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=9), st.booleans(), st.booleans())


@settings(max_examples=60, deadline=None)
@given(junk=st.lists(frame_st, max_size=40), where=st.lists(st.integers(0, 180), max_size=40))
def test_random_frames_never_raise_and_never_leak(junk, where):
    q = Q[:60]
    msgs = frames_of(q)
    stream = list(msgs)
    for (cid, data, ext, err), w in zip(junk, where + [0] * len(junk)):
        ts = msgs[min(w, len(msgs) - 1)].timestamp
        stream.insert(min(w, len(stream)), can.Message(timestamp=ts, arbitration_id=cid, data=data[:8],
                                                       is_extended_id=ext, is_error_frame=err))
    p, sink = make()
    for m in stream:
        p.feed_frame(m)
    p.finish()
    assert_balanced(p, len(stream))
    assert_only_original_targets(sink, expected_commands(q))


class NanComp(FakeComp):
    """Returns NaN for a band of joint 1 (a model that breaks in part of the workspace)."""

    def compensate_one(self, q):
        out = super().compensate_one(q)
        if 0.3 < q[0] < 0.45:
            out[2] = np.nan
        return out


class RaisingComp(FakeComp):
    def compensate_one(self, q):
        if 0.3 < q[0] < 0.45:
            raise RuntimeError("model fell over")
        return super().compensate_one(q)


class NanRaisingComp(FakeComp):
    """What runtime.compensator does with a NaN command: a ModelError."""

    def compensate_one(self, q):
        if 0.3 < q[0] < 0.45:
            from runtime.errors import ModelError

            raise ModelError("m.onnx: the model produced a non-finite command [nan, ...]")
        return super().compensate_one(q)


@pytest.mark.parametrize("comp, code", [(NanComp(), FaultCode.MODEL_NONFINITE),
                                        (NanRaisingComp(), FaultCode.MODEL_NONFINITE),
                                        (RaisingComp(), FaultCode.MODEL_EXCEPTION)])
def test_model_faults_ramp_the_correction_out_and_back(comp, code):
    q = Q[:700]
    assert np.any((q[:, 0] > 0.3) & (q[:, 0] < 0.45))
    msgs = frames_of(q)
    p, sink = make(comp, recover_after_cycles=10)
    states = []
    for m in msgs:
        p.feed_frame(m)
        states.append(p.envelope.state)
    s = assert_balanced(p, len(msgs))
    assert s.commands_out == len(q)  # passthrough still sends every command
    assert s.faults[code] == np.sum((q[:, 0] > 0.3) & (q[:, 0] < 0.45))
    got = np.array([c[0] for c in sink.commands])
    assert np.isfinite(got).all()
    target = quantised(q)
    corr = got - target
    slew = math.radians(0.01)
    assert np.abs(np.diff(corr, axis=0)).max() <= slew + 1e-12  # never a step
    assert State.PASSTHROUGH in states and states[-1] == State.COMPENSATING
    # outside the fault band (and the ramps) the commands are the model's again
    np.testing.assert_allclose(got[-1], FakeComp().compensate_one(target[-1]), atol=1e-15)


def test_trim_hook_is_applied_and_its_faults_are_model_faults():
    class Trim:
        def __init__(self):
            self.calls = []

        def trim(self, q_cmd, t_s):
            self.calls.append(t_s)
            return q_cmd + 1e-4

    trim = Trim()
    q = Q[:20]
    msgs = frames_of(q)
    p, sink = make(trim=trim)
    for m in msgs:
        p.feed_frame(m)
    np.testing.assert_allclose(np.array([c[0] for c in sink.commands]), expected_commands(q) + 1e-4, atol=1e-15)
    assert len(trim.calls) == 20 and trim.calls[0] == pytest.approx(msgs[2].timestamp)

    class BadTrim:
        def trim(self, q_cmd, t_s):
            raise ValueError("imu gone")

    p, sink = make(trim=BadTrim())
    for m in msgs:
        p.feed_frame(m)
    assert p.stats().faults[FaultCode.MODEL_EXCEPTION] == 20


def test_cartesian_targets_go_through_nominal_ik_on_the_same_branch():
    q = Q[::10][:40]
    xyz, rpy = T_to_xyz_rpy(fk_tool(ROBOT, q))
    msgs = target_messages(np.arange(len(q)) * 0.004 + 5.0, xyz_m=xyz, rpy_rad=rpy)
    p, sink = make(ik=IkConfig(seed_deg=tuple(np.degrees(q[0]))))
    for m in msgs:
        p.feed_frame(m)
    s = assert_balanced(p, len(msgs))
    assert s.commands_out == len(q)
    got = np.array([c[0] for c in sink.commands])
    # wire resolution 1 um / 5e-5 deg moves the IK solution by ~1e-6 rad at most
    np.testing.assert_allclose(got, FakeComp().compensate(q), atol=2e-5)
    assert all(c[3] for c in sink.commands)  # from_cartesian


def test_unreachable_and_out_of_limit_targets_are_dropped():
    enc = FrameEncoder()
    far = target_messages([1.0], xyz_m=[[7.5, 0, 0]], rpy_rad=[[0, 0, 0]], encoder=enc)
    q_bad = Q[0].copy()
    q_bad[1] = math.radians(10.0)  # joint 2 of the KR300 stops at -5 deg
    over = target_messages([1.1], q=[q_bad], encoder=enc)
    p, sink = make()
    for m in far + over:
        p.feed_frame(m)
    s = assert_balanced(p, 6)
    assert s.drops[DropReason.OUT_OF_RANGE] == 6 and not sink.commands


class Clock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def test_live_deadlines_stale_targets_and_slow_models():
    clock = Clock()
    q = Q[:30]
    msgs = frames_of(q, start=0.0)

    class SlowComp(FakeComp):
        slow = False

        def compensate_one(self, q):
            if self.slow:
                clock.t += 0.003  # 3 ms inside the model: past the 2 ms deadline
            return super().compensate_one(q)

    comp = SlowComp()
    p, sink = make(comp, deadline_s=0.002, clock=clock)
    for i, m in enumerate(msgs):
        clock.t = m.timestamp + (0.0025 if 30 <= i < 36 else 0.0)  # targets 10, 11 wait too long
        comp.slow = 60 <= i < 63  # target 20 takes too long
        p.feed_frame(m)
    s = assert_balanced(p, len(msgs))
    assert s.drops[DropReason.STALE] == 6  # the two late targets' frames
    assert s.faults[FaultCode.DEADLINE_MISS] == 1
    assert s.commands_out == len(q) - 2
    assert s.state == State.PASSTHROUGH


class SwitchComp(FakeComp):
    broken = False

    def compensate_one(self, q):
        if self.broken:
            raise RuntimeError("broken")
        return super().compensate_one(q)


@pytest.mark.parametrize("on_fault", ["stop", "passthrough"])
def test_unsent_commands_are_accounted(on_fault):
    q = Q[:10]
    msgs = frames_of(q)
    comp = SwitchComp()
    p, sink = make(comp, on_fault=on_fault)
    for m in msgs[:12]:  # targets 0-3 sent
        p.feed_frame(m)
    sink.fail = True
    for m in msgs[12:18]:  # targets 4-5: the sink fails
        p.feed_frame(m)
    sink.fail = False
    comp.broken = True  # target 6: a model fault (stop latches, passthrough ramps)
    for m in msgs[18:21]:
        p.feed_frame(m)
    comp.broken = False
    for m in msgs[21:]:  # targets 7-9
        p.feed_frame(m)
    s = assert_balanced(p, len(msgs))
    assert s.unsent["sink"] == 6 and s.faults[FaultCode.MODEL_EXCEPTION] == 1
    if on_fault == "stop":
        assert s.unsent["stopped"] == 12 and s.commands_out == 4 and s.state == State.STOPPED
    else:
        assert s.unsent["stopped"] == 0 and s.commands_out == 8 and s.state == State.PASSTHROUGH


def test_direct_targets_and_external_drops_are_accounted():
    p, sink = make()
    for i in range(5):
        p.feed_target(JointTarget(Q[i], i + 1, 1.0 + i))
    p.feed_target("not a target")
    p.count_external(DropReason.OVERFLOW, 3)
    p.count_external(DropReason.GARBAGE, 2)
    s = assert_balanced(p, 11)
    assert s.commands_out == 5 and s.drops[DropReason.OVERFLOW] == 3 and s.drops[DropReason.GARBAGE] == 3
    np.testing.assert_allclose(sink.commands[4][0], FakeComp().compensate_one(Q[4]), atol=1e-15)


def test_swapping_the_compensator():
    p, sink = make(max_slew_deg=(1.0,) * 6)  # the new correction at once
    p.feed_target(JointTarget(Q[0], 1, 1.0))

    class Seven(FakeComp):
        dof = 7

    with pytest.raises(ValueError, match="7 joints"):
        p.set_compensator(Seven())
    with pytest.raises(TypeError):
        p.set_compensator(object())
    p.set_compensator(FakeComp(amp=2e-3))
    p.feed_target(JointTarget(Q[1], 2, 1.004))
    np.testing.assert_allclose(sink.commands[0][0], FakeComp().compensate_one(Q[0]), atol=1e-15)
    np.testing.assert_allclose(sink.commands[1][0], FakeComp(2e-3).compensate_one(Q[1]), atol=1e-15)


def test_with_the_runtime_compensator_on_an_onnx_model(tmp_path):
    pytest.importorskip("onnx", reason="the test model is built with onnx.helper (train extra)")
    from test_compensator import build_model

    from runtime.compensator import Compensator

    path = tmp_path / "m.onnx"
    path.write_bytes(build_model())
    comp = Compensator.load(path, robot=ROBOT)
    q = Q[:300]
    msgs = frames_of(q)
    # the test model corrects by up to ~0.6 deg: limits wide enough, no ramps
    p, sink = make(comp, max_correction_deg=(2.0,) * 6, max_correction_mm=50.0, max_slew_deg=(1.0,) * 6)
    for m in msgs:
        p.feed_frame(m)
    s = assert_balanced(p, len(msgs))
    assert s.commands_out == len(q) and sum(s.faults.values()) == 0
    got = np.array([c[0] for c in sink.commands])
    np.testing.assert_allclose(got, comp.compensate(quantised(q)), rtol=0, atol=1e-12)
    assert np.abs(got - quantised(q)).max() > 1e-5  # the model does correct
