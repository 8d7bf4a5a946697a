"""runtime.imu DriftTrim and ImuMonitor on the simulated robot.

* The thermal drift of the hybrid-gpr paper (IV-C): SimulatedRobot with
  ``SimConfig(drift_mm=0.3)`` (tau 5400 s), the robot cycling over four
  stations of the IMU work box for 8 h; the trim, fed with the TRUE TCP plus
  an estimator error of 0.8 mm RMS per sample (the imu paper's RMSE),
  reduces the steady-state error by >= 50 % and never exceeds its bound.
* A step (0.3 mm): the TCP error falls monotonically and never changes sign
  (no overshoot, no oscillation), also with a Jacobian wrong by a factor 2;
  with noise it stays in a band around the noise-free response.
* Rate limit and bound hold at every step; the trimmed command moves the
  TCP (forward kinematics, computed independently) by minus the trim and
  keeps the orientation.
* Dropout, stuck sensor, NaN features, implausible estimates, bad frames:
  the trim freezes and decays, the alarm is raised, every command stays
  finite and within the joint limits; the trim resumes after recovery.

The TRUE position of a trimmed command uses the simulator's TRUE position
of the untrimmed station plus the finite-difference Jacobian of the TRUE
robot times the joint change (the change is < 0.001 rad; a test checks this
against ``SimulatedRobot.true_point`` to 1 um).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.imu import (
    N_FEATURES,
    DriftTrim,
    DriftTrimConfig,
    ImuEstimator,
    ImuMonitor,
    TrimFault,
    TrimState,
)
from runtime.ik import ik
from runtime.kinematics import fk_point, fk_tool
from runtime.robot import load_robot
from runtime.transforms import rotvec_from_matrix
from trainer.simulator import SimConfig, SimulatedRobot


class TruthEstimator:
    """Stand-in estimator: returns what the test sets (the TRUE TCP plus an estimator error)."""

    def __init__(self, window: int = 1):
        self.window, self.n, self.p = window, 0, None

    @property
    def ready(self):
        return self.n >= self.window

    def push(self, features, t_s):
        self.n += 1

    def estimate(self, out=None):
        return self.p

    def reset(self):
        self.n = 0


@pytest.fixture(scope="module")
def robot():
    return load_robot("kuka-kr300-r2500")


@pytest.fixture(scope="module")
def stations(robot):
    """Four poses in the IMU work box (TCP within +-250 mm of (1.6, 0, 1.2) m), tool pointing down-forward."""
    T0 = fk_tool(robot, np.deg2rad([0.0, -90.0, 100.0, 0.0, 60.0, 0.0]))[0]
    offs = np.array([[0.0, 0.0, 0.0], [0.25, 0.2, -0.15], [-0.2, -0.25, 0.1], [0.1, -0.2, 0.25]])
    T = np.repeat(T0[None], 4, axis=0)
    T[:, :3, 3] = np.array([1.6, 0.0, 1.2]) + offs
    res = ik(robot, T, np.deg2rad([0.0, -90.0, 100.0, 0.0, 60.0, 0.0]))
    assert res.converged.all()
    return res.q


def true_jacobian(sim, q, t, h=1e-6):
    J = np.empty((3, q.shape[0]))
    for j in range(q.shape[0]):
        dq = np.zeros_like(q)
        dq[j] = h
        J[:, j] = (sim.true_point(q + dq, t)[0] - sim.true_point(q - dq, t)[0]) / (2 * h)
    return J


def features(rng):
    return rng.standard_normal(N_FEATURES)  # the trim only checks them (finite, not stuck)


def run(tr, plant, *, T_s, dt_s, noise_mm=0.0, seed=0, station_every_s=60.0, n_st=4, step_fn=None):
    """Closed loop: command -> trim -> plant (TRUE TCP) -> estimate -> update. Returns a record."""
    rng = np.random.default_rng(seed)
    n = int(T_s / dt_s)
    rec = {"t": np.empty(n), "err": np.empty((n, 3)), "u": np.empty((n, 3)), "valid": np.ones(n, bool)}
    for k in range(n):
        t = k * dt_s
        i = int(t // station_every_s) % n_st
        qc = tr.trim(plant.q[i], t, p_expected_m=plant.p_des[i])
        rec["valid"][k] = np.all(np.isfinite(qc)) and plant.robot.within_limits(qc)[0]
        p = plant.true(i, qc, k, t)
        tr.estimator.p = p + rng.normal(0.0, noise_mm * 1e-3, 3)
        tr.update(features(rng), t + 0.5 * dt_s)
        rec["t"][k] = t
        rec["err"][k] = p - plant.p_des[i]
        rec["u"][k] = tr.trim_m
    return rec


class LinearPlant:
    """TRUE TCP of the stations over a time grid, plus the TRUE Jacobian times the joint change."""

    def __init__(self, sim, q, t_grid, *, gain=1.0, step_m=None, step_at_s=None):
        self.sim, self.robot, self.q, self.gain = sim, sim.nominal, q, gain
        self.p_des = sim.true_point(q, np.zeros(len(q)))  # what the compensation reached at calibration (t = 0)
        self.base = np.stack([sim.true_point(np.repeat(q[i][None], len(t_grid), 0), t_grid) for i in range(len(q))])
        self.J = [true_jacobian(sim, q[i], 0.0) for i in range(len(q))]
        self.step_m = np.zeros(3) if step_m is None else np.asarray(step_m)
        self.step_at_s = step_at_s

    def true(self, i, qc, k, t):
        p = self.base[i, k] + self.gain * self.J[i] @ (qc - self.q[i])
        if self.step_at_s is not None and t >= self.step_at_s:
            p = p + self.step_m
        return p


def test_linear_plant_is_the_simulator(robot, stations):
    sim = SimulatedRobot(robot, SimConfig(drift_mm=0.3))
    t = np.array([0.0, 3000.0, 20000.0])
    plant = LinearPlant(sim, stations, t)
    rng = np.random.default_rng(0)
    for i in range(4):
        for k in range(3):
            qc = stations[i] + rng.normal(0.0, 3e-4, 6)  # the size of a 0.5 mm trim at ~2 m
            np.testing.assert_allclose(plant.true(i, qc, k, t[k]), sim.true_point(qc, t[k])[0], atol=1e-6)


def test_thermal_drift_is_halved_and_bounded(robot, stations):
    sim = SimulatedRobot(robot, SimConfig(drift_mm=0.3))  # hybrid-gpr IV-C: 0.3 mm, tau 5400 s
    cfg = DriftTrimConfig(enabled=True, timeout_s=5.0, max_age_s=2.0)  # (frames and commands every 2 s here)
    dt, T = 2.0, 8 * 3600.0
    plant = LinearPlant(sim, stations, np.arange(0.0, T, dt))
    tr = DriftTrim(robot, TruthEstimator(), cfg)
    rec = run(tr, plant, T_s=T, dt_s=dt, noise_mm=0.8 / math.sqrt(3), seed=1)  # 0.8 mm RMS in 3D
    late = rec["t"] >= 6 * 3600.0  # > 4 tau: steady state
    k = np.arange(len(rec["t"]))
    st = (rec["t"] // 60.0).astype(int) % 4
    off = plant.base[st, k] - plant.p_des[st]  # the error without the trim
    e_off = np.linalg.norm(off[late], axis=1).mean()
    e_on = np.linalg.norm(rec["err"][late], axis=1).mean()
    assert 0.2e-3 < e_off < 0.4e-3  # the drift the robot shows at these stations
    print(f"steady-state error: {e_off * 1e3:.3f} mm without trim, {e_on * 1e3:.3f} mm with")
    assert e_on <= 0.5 * e_off, (e_on * 1e3, e_off * 1e3)
    u_norm = np.linalg.norm(rec["u"], axis=1)
    assert u_norm.max() <= cfg.max_trim_mm * 1e-3 + 1e-15
    du = np.linalg.norm(np.diff(rec["u"], axis=0), axis=1)
    assert du.max() <= cfg.max_rate_mm_s * 1e-3 * dt + 1e-15
    assert rec["valid"].all() and tr.alarm_count == 0 and tr.state == TrimState.ACTIVE


def _step_case(robot, stations, *, noise_mm, gain=1.0, step=(0.2e-3, -0.15e-3, 0.15e-3), T=4000.0, seed=2,
               cfg=None):
    sim = SimulatedRobot(robot, SimConfig())
    dt = 1.0
    plant = LinearPlant(sim, stations[:1], np.arange(0.0, T, dt), gain=gain, step_m=step, step_at_s=100.0)
    cfg = cfg or DriftTrimConfig(enabled=True, timeout_s=5.0)
    tr = DriftTrim(robot, TruthEstimator(), cfg)
    rec = run(tr, plant, T_s=T, dt_s=dt, noise_mm=noise_mm, seed=seed, n_st=1)
    offset = plant.base[0, 0] - plant.p_des[0]  # the robot's own (static) error at t = 0: zero by construction
    rec["err"] = rec["err"] - offset
    return rec, np.asarray(step), cfg


@pytest.mark.parametrize("gain", [1.0, 2.0, 0.5])
def test_step_response_is_monotone_without_overshoot(robot, stations, gain):
    # (a plant gain of 0.5 needs twice the trim: keep it within the 0.5 mm bound)
    rec, step, cfg = _step_case(robot, stations, noise_mm=0.0, gain=gain, step=(0.1e-3, -0.075e-3, 0.075e-3))
    s_hat = step / np.linalg.norm(step)
    after = rec["t"] >= 101.0
    e = rec["err"][after] @ s_hat  # error along the step
    assert e[0] == pytest.approx(np.linalg.norm(step), rel=1e-3)
    assert np.all(np.diff(e) <= 1e-12)  # never increases
    assert e.min() >= -1e-9  # never changes sign: no overshoot
    assert e[-1] < 0.1 * np.linalg.norm(step)  # and it gets there
    perp = rec["err"][after] - np.outer(rec["err"][after] @ s_hat, s_hat)
    assert np.abs(perp).max() < 1e-6 * gain  # straight along the step
    assert np.linalg.norm(rec["u"], axis=1).max() <= cfg.max_trim_mm * 1e-3 + 1e-15


def test_step_with_noise_stays_near_the_noise_free_response(robot, stations):
    clean, step, _ = _step_case(robot, stations, noise_mm=0.0)
    noisy, _, _ = _step_case(robot, stations, noise_mm=0.5)
    dev = np.linalg.norm(noisy["u"] - clean["u"], axis=1)
    # first-order low-passes of white noise: sigma_u ~ 0.5 mm * sqrt(dt / (2 * 600 s)) ~ 15 um per axis
    assert dev.max() < 0.08e-3
    s_hat = step / np.linalg.norm(step)
    e = noisy["err"][noisy["t"] >= 101.0] @ s_hat
    assert e.min() > -0.08e-3  # no overshoot beyond the noise band
    # no oscillation: the deviation from the clean response is slow noise, not a cycle
    x = (noisy["u"] - clean["u"])[:, 0]
    x = x - x.mean()
    spec = np.abs(np.fft.rfft(x)) ** 2
    assert spec[1:20].sum() > spec[20:].sum()  # the power sits below 1/200 Hz


def test_bound_and_rate_limit_on_a_large_step(robot, stations):
    cfg = DriftTrimConfig(enabled=True, timeout_s=5.0, max_trim_mm=0.5, max_rate_mm_s=0.002, gain_per_s=0.01,
                          filter_tau_s=5.0, implausible_mm=10.0)
    rec, step, _ = _step_case(robot, stations, noise_mm=0.0, step=(2e-3, 0.0, 0.0), T=1500.0, cfg=cfg)
    un = np.linalg.norm(rec["u"], axis=1)
    assert un.max() <= 0.5e-3 + 1e-15 and un[-1] == pytest.approx(0.5e-3, rel=1e-9)
    rate = np.linalg.norm(np.diff(rec["u"], axis=0), axis=1)
    assert rate.max() <= 0.002e-3 + 1e-15
    assert rate.max() == pytest.approx(0.002e-3, rel=1e-6)  # the limit is what bounds it here


def test_trimmed_command_moves_the_tcp_by_minus_the_trim(robot, stations):
    est = TruthEstimator()
    tr = DriftTrim(robot, est, DriftTrimConfig(enabled=True, timeout_s=5.0, gain_per_s=1.0, filter_tau_s=0.5,
                                              max_rate_mm_s=1.0))
    q = stations[1]
    p0 = fk_point(robot, q)[0]
    d = np.array([0.3e-3, -0.2e-3, 0.1e-3])
    rng = np.random.default_rng(0)
    for k in range(200):
        qc = tr.trim(q, 0.05 * k)
        est.p = fk_point(robot, qc)[0] + d  # a robot off by d
        tr.update(features(rng), 0.05 * k + 0.01)
    u = tr.trim_m
    np.testing.assert_allclose(u, d, atol=1e-6)
    qc = tr.trim(q, 10.0)
    u = tr.trim_m
    # first order in dq (< 1e-3 rad): 0.1 um of 0.3 mm; the feedback absorbs the rest
    np.testing.assert_allclose(fk_point(robot, qc)[0] - p0, -u, atol=1e-7)
    R0, R1 = fk_tool(robot, q)[0, :3, :3], fk_tool(robot, qc)[0, :3, :3]
    assert np.linalg.norm(rotvec_from_matrix(R1 @ R0.T)) < 1e-7  # first order: 1e-8 rad


# ---------------------------------------------------------------------- faults

def _converged_trim(robot, q, cfg, *, d=(0.25e-3, 0.0, -0.1e-3), steps=1500, dt=0.04):
    est = TruthEstimator()
    tr = DriftTrim(robot, est, cfg)
    rng = np.random.default_rng(5)
    p_des = fk_point(robot, q)[0]
    d = np.asarray(d)
    for k in range(steps):
        qc = tr.trim(q, k * dt)
        est.p = fk_point(robot, qc)[0] + d
        tr.update(features(rng), k * dt + 0.01)
    assert tr.state == TrimState.ACTIVE and np.linalg.norm(tr.trim_m) > 0.15e-3
    return tr, est, rng, p_des, d, steps * dt


FAST = dict(enabled=True, gain_per_s=0.02, filter_tau_s=2.0, decay_tau_s=5.0, recover_s=1.0, timeout_s=0.1,
            max_rate_mm_s=0.05)


def _commands_valid(robot, tr, q, t_from, t_to, dt=0.004):
    """Send commands at 250 Hz; returns the trim norms and checks every command."""
    norms = []
    for t in np.arange(t_from, t_to, dt):
        qc = tr.trim(q, t)
        assert np.all(np.isfinite(qc)) and robot.within_limits(qc)[0]
        np.testing.assert_allclose(fk_point(robot, qc)[0] - fk_point(robot, q)[0], -tr.trim_m, atol=1e-7)
        norms.append(np.linalg.norm(tr.trim_m))
    return np.array(norms)


def test_dropout_freezes_decays_alarms_and_recovers(robot, stations):
    q = stations[0]
    cfg = DriftTrimConfig(**FAST)
    tr, est, rng, p_des, d, t = _converged_trim(robot, q, cfg)
    assert not tr.alarm
    _commands_valid(robot, tr, q, t, t + 0.05)  # within timeout_s of the last frame: still active
    assert not tr.alarm
    u0 = np.linalg.norm(tr.trim_m)
    norms = _commands_valid(robot, tr, q, t + 0.12, t + 30.0)  # no IMU frame for 30 s
    assert tr.alarm and tr.state == TrimState.FROZEN and tr.faults[TrimFault.DROPOUT] == 1
    assert tr.last_fault == TrimFault.DROPOUT
    assert np.all(np.diff(norms) <= 1e-15) and norms[0] <= u0  # decays monotonically
    assert norms[-1] < 0.01 * u0  # 6 decay time constants
    # frames again: WAITING, then ACTIVE after recover_s, the alarm clears
    t += 30.0
    for k in range(400):
        tk = t + 0.01 * k
        qc = tr.trim(q, tk)
        est.p = fk_point(robot, qc)[0] + d
        tr.update(features(rng), tk + 0.005)
    assert not tr.alarm and tr.state == TrimState.ACTIVE
    assert tr.alarm_count == 1


def test_stuck_nan_bad_and_implausible_frames_freeze_the_trim(robot, stations):
    q = stations[2]
    cfg = DriftTrimConfig(**FAST, stuck_frames=20)
    for fault in (TrimFault.STUCK, TrimFault.NONFINITE, TrimFault.BAD_FRAME, TrimFault.IMPLAUSIBLE):
        tr, est, rng, p_des, d, t = _converged_trim(robot, q, cfg, steps=2500)
        u0 = np.linalg.norm(tr.trim_m)
        frozen_f = features(rng)
        for k in range(200):  # 2 s of faulty frames at 100 Hz, commands at 100 Hz
            tk = t + 0.01 * k
            qc = tr.trim(q, tk)
            assert np.all(np.isfinite(qc)) and robot.within_limits(qc)[0]
            est.p = fk_point(robot, qc)[0] + d
            f = features(rng)
            if fault == TrimFault.STUCK:
                f = frozen_f
            elif fault == TrimFault.NONFINITE:
                f[k % N_FEATURES] = np.nan if k % 2 else np.inf
            elif fault == TrimFault.BAD_FRAME:
                f = f[:18]
            else:
                est.p = est.p + np.array([0.0, 0.0, 8e-3])  # 8 mm: not a drift
            tr.update(f, tk + 0.005)
        assert tr.alarm and tr.state == TrimState.FROZEN, fault
        assert tr.faults[fault] >= 1 and tr.last_fault == fault
        assert np.linalg.norm(tr.trim_m) < u0  # decaying, not following the bad data
        assert np.linalg.norm(tr.drift_estimate_m - d) < 0.1e-3  # d_hat held
        # (frames of the wrong shape are no frames: after timeout_s that is a dropout too)
        others = [f for f in TrimFault if f != fault and not (fault == TrimFault.BAD_FRAME and f == TrimFault.DROPOUT)]
        assert all(tr.faults[f] == 0 for f in others), fault


def test_implausible_estimate_does_not_move_the_trim_toward_it(robot, stations):
    q = stations[0]
    tr, est, rng, p_des, d, t = _converged_trim(robot, q, DriftTrimConfig(**FAST))
    before = tr.drift_estimate_m
    for k in range(100):
        qc = tr.trim(q, t + 0.01 * k)
        est.p = np.full(3, np.nan) if k % 2 else fk_point(robot, qc)[0] + np.array([6e-3, 0, 0])
        tr.update(features(rng), t + 0.01 * k + 0.005)
    np.testing.assert_array_equal(tr.drift_estimate_m, before)
    assert tr.faults[TrimFault.IMPLAUSIBLE] == 100


def test_a_trim_that_would_leave_the_joint_limits_is_not_sent(robot, stations):
    q = stations[0].copy()
    q[1] = robot.limits[1, 1]  # joint 2 exactly at its upper limit
    invalid = 0
    for sign in (1.0, -1.0):
        tr, est, rng, p_des, d, t = _converged_trim(robot, q, DriftTrimConfig(**FAST), d=(0.0, 0.0, sign * 0.3e-3))
        for k in range(50):
            qc = tr.trim(q, t + 0.01 * k)
            assert robot.within_limits(qc)[0] and np.all(np.isfinite(qc))
        invalid += tr.faults[TrimFault.INVALID_COMMAND]
        if tr.faults[TrimFault.INVALID_COMMAND]:
            np.testing.assert_array_equal(qc, q)  # the untrimmed command
            # an unsent trim is recorded as none: the drift estimate does not run away
            assert np.linalg.norm(tr.drift_estimate_m) <= 0.3e-3 * 1.05
    assert invalid > 0  # one of the two directions pushes joint 2 outward


def test_disabled_trim_passes_commands_and_still_monitors(robot, stations):
    est = TruthEstimator()
    tr = DriftTrim(robot, est, DriftTrimConfig(enabled=False, monitor_threshold_mm=0.5))
    q = stations[3]
    rng = np.random.default_rng(0)
    for k in range(500):
        qc = tr.trim(q, 0.01 * k)
        assert np.array_equal(qc, q)
        est.p = fk_point(robot, q)[0] + np.array([0.0, 0.7e-3 if k >= 250 else 0.2e-3, 0.0])
        tr.update(features(rng), 0.01 * k + 0.005)
    assert tr.state == TrimState.DISABLED and not tr.trim_m.any()
    m = tr.monitor
    assert m.count_checked == 500 and m.count_over == 250 and m.over_threshold
    assert m.deviation_m == pytest.approx(0.7e-3) and m.max_deviation_m == pytest.approx(0.7e-3)


def test_monitor_aligns_estimates_with_commands_by_latency():
    v = np.array([0.5, 0.0, 0.0])  # a TCP moving at 0.5 m/s
    lat = 0.012
    good, bad = ImuMonitor(threshold_mm=0.5, latency_s=lat), ImuMonitor(threshold_mm=0.5, latency_s=0.0)
    for k in range(1000):
        t = 0.004 * k  # commands at 250 Hz
        for m in (good, bad):
            m.command(t, v * t)
        if k % 3 == 0:  # estimates at 83 Hz, between commands, of where the robot was lat seconds before
            te = t + 0.0017
            for m in (good, bad):
                m.check(te, v * (te - lat))
    assert (good.count_checked, bad.count_checked) == (333, 334)  # the first estimate predates every command
    assert good.count_over == 0 and good.max_deviation_m < 1e-12  # interpolated between commands
    assert bad.count_over == bad.count_checked
    assert bad.max_deviation_m == pytest.approx(0.5 * (lat - 0.0017), rel=1e-9)  # newest command, 1.7 ms old
    assert ImuMonitor().check(1.0, np.zeros(3)) is None  # nothing to compare with
    m = ImuMonitor(max_age_s=0.1)
    m.command(0.0, np.zeros(3))
    assert m.check(0.05, np.zeros(3)) == 0.0 and m.check(0.2, np.zeros(3)) is None  # too old
    assert m.check(-1.0, np.zeros(3)) is None  # before the first command
    with pytest.raises(InputError):
        ImuMonitor(threshold_mm=-1.0)


def test_with_a_real_estimator_commands_stay_valid(robot, stations):
    """ImuEstimator (a random MLP spec) on simulated IMU frames with injected faults."""
    from trainer.imu_sim import simulate_imu

    rng = np.random.default_rng(3)
    W, S = 4, 2
    p_fixed = fk_point(robot, stations[0])[0]
    spec = {"kind": "mlp", "x_offset": np.zeros(W * N_FEATURES), "x_scale": np.ones(W * N_FEATURES) * 10.0,
            "layers": [{"W": rng.normal(0, 0.1, (W * N_FEATURES, 16)), "b": np.zeros(16), "activation": "tanh"},
                       {"W": rng.normal(0, 1e-6, (16, 3)), "b": np.zeros(3), "activation": "linear"}],
            "y_offset": p_fixed, "y_scale": np.ones(3)}  # estimates within ~10 um of p_fixed
    est = ImuEstimator(spec, window=W, stride=S)
    tr = DriftTrim(robot, est, DriftTrimConfig(enabled=True, recover_s=0.2))
    data = simulate_imu(SimulatedRobot(robot, SimConfig()), 1500, rng=np.random.default_rng(4))
    F = data.features.copy()
    F[300:310, 4] = np.nan  # NaN features
    F[600:680] = F[600]  # stuck
    skip = set(range(900, 950))  # dropout of 0.5 s
    for k in range(len(data)):
        t = data.t_s[k]
        qc = tr.trim(data.q[k], t, p_expected_m=p_fixed + 0.2e-3)  # a robot 0.2 mm off
        assert np.all(np.isfinite(qc)) and robot.within_limits(qc)[0]
        if k not in skip:
            tr.update(F[k], t + 0.002)
        if k in (305, 670, 940):
            assert tr.alarm, k
    assert tr.faults[TrimFault.NONFINITE] == 10
    assert tr.faults[TrimFault.STUCK] >= 1 and tr.faults[TrimFault.DROPOUT] == 1
    assert not tr.alarm and tr.state == TrimState.ACTIVE
    # the estimator saw the same windows a batch evaluation sees
    p_batch = est.estimate_batch(F[1400:1500])
    assert np.isnan(p_batch[: est.span - 1]).all()
    np.testing.assert_allclose(est.estimate(), p_batch[-1], atol=1e-12)


def test_config_is_validated():
    with pytest.raises(InputError, match="unknown key 'gain'"):
        DriftTrimConfig.from_mapping({"gain": 1.0})
    with pytest.raises(InputError, match=r"\[imu.trim\]: DriftTrimConfig.max_trim_mm"):
        DriftTrimConfig.from_mapping({"max_trim_mm": -1.0})
    with pytest.raises(InputError, match="enabled"):
        DriftTrimConfig(enabled=1)
    with pytest.raises(InputError, match="stuck_frames"):
        DriftTrimConfig(stuck_frames=1.5)
    assert DriftTrimConfig.from_mapping({"enabled": True, "max_trim_mm": 0.3}).max_trim_mm == 0.3


def test_edge_side_imports_no_trainer_dependencies(tmp_path, robot):
    """runtime.imu and drivers.imu_frames at work import only numpy, onnxruntime and the stdlib."""
    import json
    import subprocess
    import sys

    from runtime.imu import ESTIMATOR_FORMAT, FEATURE_NAMES, spec_to_json

    n_in = 2 * N_FEATURES
    spec = {"kind": "mlp", "x_offset": np.zeros(n_in), "x_scale": np.ones(n_in),
            "layers": [{"W": np.zeros((n_in, 3)), "b": np.zeros(3), "activation": "linear"}],
            "y_offset": np.zeros(3), "y_scale": np.ones(3)}
    path = tmp_path / "est.json"
    path.write_text(json.dumps({"format": ESTIMATOR_FORMAT, "version": 1, "spec": spec_to_json(spec),
                                "imu": {"features": list(FEATURE_NAMES), "window": 2, "stride": 1}}))
    code = (
        "import sys, numpy as np\n"
        "from runtime.imu import load_estimator, DriftTrim, DriftTrimConfig\n"
        "from runtime.robot import load_robot\n"
        "from drivers.imu_frames import ImuFrameAssembler, ImuFrameEncoder\n"
        f"est = load_estimator({str(path)!r})\n"
        "tr = DriftTrim(load_robot('kuka-kr300-r2500'), est, DriftTrimConfig(enabled=True))\n"
        "asm, enc = ImuFrameAssembler(), ImuFrameEncoder()\n"
        "for k in range(5):\n"
        "    f = np.full(19, 1e-5 * (k + 1)); f[18] = 20.0\n"
        "    for fr in enc.sample(f): s = asm.feed(*fr, 0.01 * k)\n"
        "    tr.update(s.features, 0.01 * k); tr.trim(np.deg2rad([0, -90, 100, 0, 60, 0]), 0.01 * k)\n"
        "bad = [m for m in ('torch', 'sklearn', 'scipy', 'onnx', 'trainer') if m in sys.modules]\n"
        "print('ok', ','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"
