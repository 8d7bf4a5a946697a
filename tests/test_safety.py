"""runtime.safety: the envelope holds every command to the configured limits.

The TCP size of a correction is held to a finite difference of the forward
kinematics (outside the envelope's Jacobian), the lever-arm bound to the
exact Jacobian on random configurations (hypothesis), the ramps to their
slew limit step by step, and whatever a model returns (hypothesis: NaN,
Inf, huge, wrong shape) nothing outside the limits leaves the envelope.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.messages import FaultCode, State
from runtime.config import SafetyConfig
from runtime.kinematics import fk_point, jacobian
from runtime.robot import load_robot
from runtime.safety import SafetyEnvelope, SafetyLimits, lever_arms

KR300 = load_robot("kuka-kr300-r2500")
ROBOTS = [load_robot(n) for n in ("kuka-kr300-r2500", "kuka-lbr-iiwa14-r820", "ur10", "abb-irb120")]
Q0 = np.radians([10.0, -80.0, 90.0, 5.0, 40.0, 20.0])


def envelope(robot=KR300, **kw) -> SafetyEnvelope:
    cfg = SafetyConfig(**{"max_correction_deg": (0.5,) * robot.dof, "max_slew_deg": (0.01,) * robot.dof,
                          "ramp_in": False, **kw})
    return SafetyEnvelope(robot, SafetyLimits.from_config(cfg, robot))


def random_q(robot, rng, n):
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return lo + rng.random((n, robot.dof)) * (hi - lo)


# ------------------------------------------------------------- TCP size of a correction


@pytest.mark.parametrize("robot", ROBOTS, ids=lambda r: r.name)
def test_tcp_correction_matches_fk_difference(robot):
    rng = np.random.default_rng(1)
    env = envelope(robot)
    for q in random_q(robot, rng, 20):
        c = rng.normal(scale=1e-3, size=robot.dof)  # ~0.06 deg
        fd = np.linalg.norm(fk_point(robot, q + c)[0] - fk_point(robot, q)[0])
        # first order: the neglected term is ~ reach * |c|^2 (a few um at most here)
        assert env.tcp_correction_m(q, c) == pytest.approx(fd, abs=5e-6 * max(1.0, fd / 1e-3))


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), ri=st.integers(0, len(ROBOTS) - 1))
def test_lever_arm_bound_is_an_upper_bound(seed, ri):
    robot = ROBOTS[ri]
    rng = np.random.default_rng(seed)
    q = random_q(robot, rng, 1)
    c = rng.normal(size=robot.dof) * 10.0 ** rng.uniform(-6, -2, robot.dof)
    Jp = jacobian(robot, q)[0, :3]
    assert np.linalg.norm(Jp @ c) <= np.abs(c) @ lever_arms(robot) * (1 + 1e-12)
    # and per joint: each Jacobian column is no longer than its lever arm
    assert np.all(np.linalg.norm(Jp, axis=0) <= lever_arms(robot) * (1 + 1e-12))


# ------------------------------------------------------------- faults and reactions


def test_good_corrections_pass_unchanged():
    env = envelope()
    c = np.radians([0.02, -0.03, 0.01, 0.0, 0.04, -0.01])
    v = env.step(Q0, Q0 + c)
    assert v.state == State.COMPENSATING and v.fault == FaultCode.NONE
    np.testing.assert_array_equal(v.q_cmd, Q0 + c)
    assert not v.slew_limited and not v.clipped


@pytest.mark.parametrize("bad, code", [
    (np.full(6, np.nan), FaultCode.MODEL_NONFINITE),
    (np.array([0, 0, np.inf, 0, 0, 0.0]), FaultCode.MODEL_NONFINITE),
    (np.zeros(5), FaultCode.MODEL_NONFINITE),
    (None, FaultCode.MODEL_NONFINITE),
    ("garbage", FaultCode.MODEL_NONFINITE),
    (np.radians([0.6, 0, 0, 0, 0, 0]), FaultCode.CORRECTION_LIMIT),  # per joint, > 0.5 deg
])
def test_bad_model_outputs_raise_the_right_fault(bad, code):
    env = envelope()
    env.step(Q0, Q0 + 1e-4)
    q_model = bad if bad is None or isinstance(bad, str) or bad.shape != (6,) else Q0 + bad
    v = env.step(Q0, q_model)
    assert v.fault == code and v.state == State.PASSTHROUGH and v.active_fault == code
    assert np.isfinite(v.q_cmd).all()


def test_tcp_limit_uses_the_exact_size_near_the_limit():
    env = envelope(max_correction_mm=2.0)
    rng = np.random.default_rng(3)
    d = rng.normal(size=6)
    d /= np.linalg.norm(d)
    size_per_unit = env.tcp_correction_m(Q0, d)
    bound_per_unit = np.abs(d) @ lever_arms(KR300)
    assert bound_per_unit > 1.2 * size_per_unit  # the bound alone would refuse the first one
    under = d * (1.9e-3 / size_per_unit)  # 1.9 mm exactly, bound > 2 mm
    over = d * (2.1e-3 / size_per_unit)
    assert np.abs(under) @ lever_arms(KR300) > 2e-3
    assert env.step(Q0, Q0 + under).fault == FaultCode.NONE
    assert env.step(Q0, Q0 + over).fault == FaultCode.CORRECTION_LIMIT


def test_model_command_outside_joint_limits_is_a_fault_and_output_is_clipped():
    env = envelope()
    q = Q0.copy()
    q[1] = KR300.limits[1, 1] - 1e-4  # 0.006 deg below the upper limit of joint 2
    v = env.step(q, q + np.radians([0, 0.05, 0, 0, 0, 0]))
    assert v.fault == FaultCode.JOINT_LIMIT
    assert np.all(v.q_cmd <= KR300.limits[:, 1]) and np.all(v.q_cmd >= KR300.limits[:, 0])


def test_passthrough_ramps_to_zero_at_the_slew_limit_then_recovers():
    env = envelope(recover_after_cycles=5)
    slew = math.radians(0.01)
    c = np.radians([0.05, -0.035, 0.02, 0.0, 0.045, -0.01])
    v = env.step(Q0, Q0 + c)
    np.testing.assert_allclose(v.q_cmd - Q0, c, atol=1e-15)
    prev = c
    corrections = []
    for k in range(8):  # the model fails for 8 commands
        v = env.step(Q0, np.full(6, np.nan))
        cc = v.q_cmd - Q0
        corrections.append(cc)
        step = cc - prev
        # toward zero, at most the slew per joint, never overshooting zero
        assert np.all(np.abs(step) <= slew + 1e-15)
        assert np.all(np.abs(cc) <= np.abs(prev) + 1e-15)
        assert np.all(cc * prev >= 0)
        prev = cc
        assert v.state == State.PASSTHROUGH
    # 0.05 deg at 0.01 deg per command: zero after 5 commands, exactly the target
    np.testing.assert_allclose(corrections[4], 0.0, atol=1e-15)
    np.testing.assert_array_equal(v.q_cmd, Q0)
    # good outputs again: passthrough for 4 more, the 5th resumes and ramps in
    for k in range(4):
        v = env.step(Q0, Q0 + c)
        assert v.state == State.PASSTHROUGH
        np.testing.assert_array_equal(v.q_cmd, Q0)
    ramp = []
    for k in range(6):
        v = env.step(Q0, Q0 + c)
        assert v.state == State.COMPENSATING and v.active_fault == FaultCode.NONE
        ramp.append(v.q_cmd - Q0)
    np.testing.assert_allclose(ramp[0], np.clip(c, -slew, slew), atol=1e-15)
    np.testing.assert_allclose(ramp[-1], c, atol=1e-15)


def test_ramp_in_starts_from_zero_correction():
    env = envelope(ramp_in=True)
    c = np.radians([0.03, 0, 0, 0, 0, 0])
    out = [env.step(Q0, Q0 + c).q_cmd[0] - Q0[0] for _ in range(4)]
    np.testing.assert_allclose(out, np.radians([0.01, 0.02, 0.03, 0.03]), atol=1e-15)


def test_hold_latches_the_last_command():
    env = envelope(on_fault="hold")
    c = np.radians([0.02] * 6)
    last = env.step(Q0, Q0 + c).q_cmd
    for k in range(5):
        q_t = Q0 + 0.01 * (k + 1)  # the planner moves on
        model = np.full(6, np.nan) if k == 0 else q_t + c  # fails once, then fine again
        v = env.step(q_t, model)
        assert v.state == State.HOLD
        np.testing.assert_array_equal(v.q_cmd, last)


def test_stop_latches_and_sends_nothing():
    env = envelope(on_fault="stop")
    env.step(Q0, Q0 + 1e-4)
    v = env.step(Q0, Q0, FaultCode.DEADLINE_MISS)
    assert v.q_cmd is None and v.state == State.STOPPED and v.fault == FaultCode.DEADLINE_MISS
    assert env.step(Q0, Q0 + 1e-4).q_cmd is None


def test_caller_faults_are_taken():
    env = envelope()
    env.step(Q0, Q0 + 1e-4)
    v = env.step(Q0, Q0 + 1e-4, FaultCode.MODEL_EXCEPTION)
    assert v.fault == FaultCode.MODEL_EXCEPTION and v.state == State.PASSTHROUGH


# ------------------------------------------------------------- nothing unsafe ever leaves

model_outputs = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=6, max_size=6),
    st.lists(st.floats(-1e-2, 1e-2), min_size=6, max_size=6),  # offsets around the target
    st.lists(st.floats(-1e-2, 1e-2), min_size=0, max_size=8),
    st.none(),
)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), outputs=st.lists(model_outputs, min_size=1, max_size=25),
       on_fault=st.sampled_from(["passthrough", "hold", "stop"]), ramp_in=st.booleans())
def test_whatever_the_model_says_commands_stay_in_the_envelope(seed, outputs, on_fault, ramp_in):
    rng = np.random.default_rng(seed)
    env = envelope(on_fault=on_fault, ramp_in=ramp_in, max_correction_mm=5.0, recover_after_cycles=3)
    lim = env.limits
    q_t = random_q(KR300, rng, 1)[0]
    prev_c = None
    held = None
    for out in outputs:
        q_t = np.clip(q_t + rng.normal(scale=2e-3, size=6), lim.lower_rad, lim.upper_rad)
        if out is not None and len(out) == 6 and all(abs(x) <= 1e-2 for x in out):
            model = q_t + np.array(out)
        else:
            model = None if out is None else np.array(out)
        v = env.step(q_t, model)
        if v.q_cmd is None:
            assert v.state == State.STOPPED
            continue
        q = v.q_cmd
        assert q.shape == (6,) and np.isfinite(q).all()
        assert np.all(q >= lim.lower_rad) and np.all(q <= lim.upper_rad)
        if v.state == State.HOLD:  # the same command, again and again
            if held is not None:
                np.testing.assert_array_equal(q, held)
            held = q
            continue
        c = q - q_t
        assert np.all(np.abs(c) <= lim.max_correction_rad + 1e-15)
        assert env.tcp_correction_m(q_t, c) <= lim.max_correction_m * (1 + 1e-9)
        if prev_c is not None and not v.clipped:
            assert np.all(np.abs(c - prev_c) <= lim.max_slew_rad + 1e-15)
        prev_c = c


def test_limits_from_config_convert_units_and_narrow():
    narrow = tuple((math.degrees(lo) + 10, math.degrees(hi) - 10) for lo, hi in KR300.limits)
    lim = SafetyLimits.from_config(SafetyConfig(max_correction_deg=(1.0,) * 6, max_correction_mm=3.0,
                                                max_slew_deg=(0.02,) * 6, limit_margin_deg=1.0,
                                                limits_deg=narrow), KR300)
    np.testing.assert_allclose(lim.lower_rad, KR300.limits[:, 0] + np.radians(11.0))
    np.testing.assert_allclose(lim.upper_rad, KR300.limits[:, 1] - np.radians(11.0))
    default = SafetyLimits.from_config(SafetyConfig(), KR300)
    np.testing.assert_array_equal(default.lower_rad, KR300.limits[:, 0])
    np.testing.assert_allclose(lim.max_correction_rad, np.radians(1.0))
    assert lim.max_correction_m == pytest.approx(0.003)
    np.testing.assert_allclose(lim.max_slew_rad, np.radians(0.02))
    with pytest.raises(ValueError):
        SafetyEnvelope(load_robot("kuka-lbr-iiwa14-r820"), lim)
