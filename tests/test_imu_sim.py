"""trainer.imu_sim against things outside itself.

* Error-free features against the simulator's TRUE pose computed here
  independently (orientation, gravity, magnetic field), against integration
  (the gyro integrated with the exact exponential map recovers the TRUE
  orientation), against a spline's analytic second derivative (the
  accelerometer) and against physics at rest.
* Each sensor error alone against its configured statistics (white noise
  std, random-walk increments, linear temperature dependence, LSBs).
* The program: the paper's shares (30 % circles, 30 % squares, 40 % ramps),
  both directions, both circle planes, all inside the work box.
* The TRUE TCP column against ``SimulatedRobot.true_point``.
* CSV round trip, bad files, the ``edgecomp simulate --kind imu`` command.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from edgecomp.cli import main
from runtime.errors import InputError
from runtime.imu import FEATURE_NAMES
from runtime.kinematics import fk_point, fk_tool
from runtime.robot import load_robot
from runtime.transforms import matrix_from_rotvec, rot_x, rot_y, rot_z, rotvec_from_matrix
from trainer.imu_sim import (
    CSV_COLUMNS,
    FILE_UNITS,
    ImuNoise,
    ImuSetup,
    TrajectoryConfig,
    read_imu_csv,
    simulate_imu,
    write_imu_csv,
)
from trainer.simulator import G_MPS2, SimConfig, SimulatedRobot

DEG = math.pi / 180


@pytest.fixture(scope="module")
def robot():
    return load_robot("kuka-kr300-r2500")


@pytest.fixture(scope="module")
def sim(robot):
    return SimulatedRobot(robot, SimConfig())


@pytest.fixture(scope="module")
def ideal(sim):
    return simulate_imu(sim, 6000, rng=np.random.default_rng(1), noise=ImuNoise.ideal())


def _R_world_imu(sim, data):
    """The IMU orientation computed here: TRUE tool pose times the levelled mount."""
    T = sim.true_tool_pose(data.q, data.t_s)
    T_home = fk_tool(sim.nominal, np.deg2rad(data.trajectory.q_home_deg))[0]
    return T[:, :3, :3] @ T_home[:3, :3].T, T


def test_error_free_orientation_gravity_and_field(sim, ideal):
    F = ideal.features
    R_wi, T = _R_world_imu(sim, ideal)
    R_ei = rot_z(ideal.setup.base_heading_deg * DEG) @ R_wi
    # orientation: R = Rz(heading) Ry(pitch) Rx(roll), heading in [0, 2 pi)
    R_feat = rot_z(F[:, 2]) @ rot_y(F[:, 1]) @ rot_x(F[:, 0])
    np.testing.assert_allclose(R_feat, R_ei, atol=1e-12)
    assert np.all((F[:, 2] >= 0) & (F[:, 2] < 2 * math.pi))
    # gravity: +g along the vertical, in the IMU frame
    up = np.einsum("nji,j->ni", R_wi, [0.0, 0.0, G_MPS2])
    np.testing.assert_allclose(F[:, 15:18], up, atol=1e-12)
    np.testing.assert_allclose(F[:, 6:9] - F[:, 15:18], F[:, 12:15], atol=1e-12)
    # magnetic field: Earth field + the base dipole, rotated into the IMU frame
    s = ideal.setup
    inc = s.inclination_deg * DEG
    B_e = s.earth_field_ut * 1e-6 * np.array([math.cos(inc), 0.0, -math.sin(inc)])
    p_imu = T[:, :3, 3] + T[:, :3, :3] @ (np.array(s.imu_xyz_mm) * 1e-3)
    r = p_imu - np.array(s.dipole_xyz_mm) * 1e-3
    m = np.array(s.dipole_moment_Am2, dtype=float)
    d = np.linalg.norm(r, axis=1, keepdims=True)
    B_dip = 1e-7 * (3 * (r @ m)[:, None] * r / d**2 - m) / d**3
    B_w = rot_z(s.base_heading_deg * DEG).T @ B_e + B_dip
    np.testing.assert_allclose(F[:, 9:12], np.einsum("nji,nj->ni", R_wi, B_w), rtol=0, atol=1e-15)
    assert 40e-6 < np.linalg.norm(F[:, 9:12], axis=1).min() < np.linalg.norm(F[:, 9:12], axis=1).max() < 56e-6
    # temperature: 22 deg C ambient (+ a slow wander of 0.3 K), then self-heating
    np.testing.assert_array_equal(F[:, 18], ideal.temp_true_c)
    heat = 4.0 * -np.expm1(-(ideal.t_s - ideal.t_s[0]) / 900.0)
    assert np.abs(F[:, 18] - heat - 22.0).max() < 1.5


def test_gyro_integrates_to_the_true_orientation(sim, ideal):
    F = ideal.features
    R_wi, _ = _R_world_imu(sim, ideal)
    dt = 1.0 / ideal.setup.rate_hz
    worst = 0.0
    for a in range(100, 5500, 600):
        R = R_wi[a].copy()
        for k in range(a, a + 500):
            R = R @ matrix_from_rotvec(0.5 * (F[k, 3:6] + F[k + 1, 3:6]) * dt)
        worst = max(worst, float(np.linalg.norm(rotvec_from_matrix(R.T @ R_wi[a + 500]))))
    rate = np.linalg.norm(F[:, 3:6], axis=1).max()
    assert rate > 0.05  # the tool does turn (posture rule)
    assert worst < 1e-4  # 5 s of integration: 1e-4 rad, vs a motion of ~rate * 5 s


def test_accelerometer_is_the_second_derivative_of_the_true_path(sim, ideal):
    from scipy.interpolate import CubicSpline

    F = ideal.features
    R_wi, T = _R_world_imu(sim, ideal)
    p_imu = T[:, :3, 3] + T[:, :3, :3] @ (np.array(ideal.setup.imu_xyz_mm) * 1e-3)
    a_spline = CubicSpline(ideal.t_s, p_imu).derivative(2)(ideal.t_s)
    a_feat = np.einsum("nij,nj->ni", R_wi, F[:, 6:9]) + np.array([0.0, 0.0, -G_MPS2])
    inner = slice(5, -5)
    assert np.linalg.norm(a_feat, axis=1).max() > 0.2
    diff = np.abs(a_feat[inner] - a_spline[inner])
    assert np.quantile(diff, 0.999) < 2e-3 and diff.max() < 1e-2  # two discretisations of one path
    # at rest (the first second: the robot waits in the centre) the accelerometer reads gravity only
    rest = slice(5, 60)
    np.testing.assert_allclose(F[rest, 12:15], 0.0, atol=1e-6)
    np.testing.assert_allclose(F[rest, 3:6], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(F[rest, 6:9], axis=1), G_MPS2, atol=1e-6)


def test_true_tcp_column_is_the_simulators_truth(sim, ideal, robot):
    np.testing.assert_array_equal(ideal.p_true, sim.true_point(ideal.q, ideal.t_s))
    np.testing.assert_allclose(ideal.p_nominal, fk_point(robot, ideal.q), atol=1e-15)
    err = np.linalg.norm(ideal.p_true - ideal.p_nominal, axis=1)
    assert 0.5e-3 < err.mean() < 10e-3  # the simulated robot is not its nominal model
    assert np.all(robot.within_limits(ideal.q))


def test_program_follows_the_paper(sim):
    data = simulate_imu(sim, 60_000, rng=np.random.default_rng(2), noise=ImuNoise.ideal())
    sh = data.shares()
    assert sh["circle"] == pytest.approx(0.30, abs=0.04)
    assert sh["square"] == pytest.approx(0.30, abs=0.04)
    assert sh["ramp"] == pytest.approx(0.40, abs=0.04)
    kinds = {(s["kind"], s.get("plane"), s.get("direction")) for s in data.segments}
    for want in [("circle", "xy", "cw"), ("circle", "xy", "ccw"), ("circle", "zx", "cw"), ("circle", "zx", "ccw"),
                 ("square", "xy", "cw"), ("square", "xy", "ccw")]:
        assert want in kinds
    ramps = [s for s in data.segments if s["kind"] == "ramp" and s["from_m"] != s["to_m"]]
    dz = [abs(s["to_m"][2] - s["from_m"][2]) for s in ramps]
    assert max(dz) > 0.1  # ramps climb (3D)
    tc = data.trajectory
    lo = (np.array(tc.center_mm) - np.array(tc.half_extent_mm)) * 1e-3 - 0.01
    hi = (np.array(tc.center_mm) + np.array(tc.half_extent_mm)) * 1e-3 + 0.01
    assert np.all((data.p_nominal >= lo) & (data.p_nominal <= hi))
    # a circle in the programme really is one: radius of the nominal TCP about its centre
    c = next(s for s in data.segments if s["kind"] == "circle" and s["plane"] == "zx")
    m = (data.t_s > c["t0_s"]) & (data.t_s < c["t1_s"])
    rel = data.p_nominal[m] - np.array(c["center_m"])
    assert np.abs(rel[:, 1]).max() < 1e-4
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 2]), c["radius_m"], atol=1e-4)
    # the posture rule: the tool orientation follows the position (1 mrad per mm)
    assert tc.posture_gain_mrad_per_mm == 1.0


def _only(**kw):
    return replace(ImuNoise.ideal(), **kw)


def test_each_sensor_error_has_its_configured_size(sim, ideal):
    rng = lambda: np.random.default_rng(1)  # same programme: noise is drawn after it  # noqa: E731
    F0 = ideal.features
    n = F0.shape[0]
    # white gyro noise
    F = simulate_imu(sim, n, rng=rng(), noise=_only(gyro_noise_dps=0.1)).features
    e = (F - F0)[:, 3:6] / DEG
    assert e.std() == pytest.approx(0.1, rel=0.05) and abs(e.mean()) < 0.01
    # accelerometer bias instability: increments of a random walk, variance sigma^2 * lag
    sig = 1e-3
    F = simulate_imu(sim, n, rng=rng(), noise=_only(accel_bias_rw_mps2_rt_s=sig)).features
    b = (F - F0)[:, 6:9]
    lag = 100  # 1 s
    inc = b[lag:] - b[:-lag]
    assert inc.std() == pytest.approx(sig * math.sqrt(lag / 100.0), rel=0.15)
    # temperature-dependent bias: exactly linear in the TRUE temperature, slope ~ the coefficient
    F = simulate_imu(sim, n, rng=rng(), noise=_only(mag_tc_ut_per_K=0.5)).features
    e = (F - F0)[:, 9:12]
    dT = ideal.temp_true_c - ideal.setup.temp_ref_c
    slope, *_ = np.linalg.lstsq(dT[:, None], e, rcond=None)
    np.testing.assert_allclose(e, dT[:, None] * slope, atol=1e-15)
    assert 0.01 < np.abs(slope).max() * 1e6 < 2.0
    # the default sensor is quantised to the BNO055 LSBs
    F = simulate_imu(sim, 2000, rng=np.random.default_rng(5)).features
    for k, name in enumerate(FEATURE_NAMES):
        unit, factor, lsb = FILE_UNITS[name.split("_")[0]]
        v = F[:, k] * factor / lsb
        np.testing.assert_allclose(v, np.round(v), atol=1e-6)
    # a better sensor (scaled 0.1) is closer to the truth than the default
    Fa = simulate_imu(sim, n, rng=rng()).features
    Fb = simulate_imu(sim, n, rng=rng(), noise=ImuNoise().scaled(0.1)).features
    for g in (slice(3, 6), slice(6, 9), slice(9, 12)):
        assert np.abs(Fb[:, g] - F0[:, g]).mean() < np.abs(Fa[:, g] - F0[:, g]).mean()


def test_one_sensor_keeps_its_biases_across_recordings(sim):
    bias_only = _only(accel_bias_mps2=0.03, mag_bias_ut=1.0)

    def bias(rng_seed, sensor_seed):
        setup = ImuSetup(sensor_seed=sensor_seed)
        a = simulate_imu(sim, 300, rng=np.random.default_rng(rng_seed), noise=bias_only, setup=setup)
        b = simulate_imu(sim, 300, rng=np.random.default_rng(rng_seed), noise=ImuNoise.ideal(), setup=setup)
        e = a.features - b.features
        np.testing.assert_allclose(e[:, 6:9], np.broadcast_to(e[0, 6:9], (300, 3)), atol=1e-15)  # constant
        return e[0, 6:9]

    same = bias(1, 0), bias(2, 0)  # two programmes, one sensor
    np.testing.assert_allclose(same[0], same[1], rtol=0, atol=1e-15)
    assert np.abs(bias(1, 1) - same[0]).max() > 1e-3  # another sensor
    assert 0.001 < np.abs(same[0]).max() < 0.15


def test_drift_scenario_moves_the_true_tcp_and_warms_the_sensor(robot):
    sim = SimulatedRobot(robot, SimConfig(drift_mm=0.3, thermal_tau_s=600.0))
    data = simulate_imu(sim, 3000, rng=np.random.default_rng(4), noise=ImuNoise.ideal(), t0_s=1800.0,
                        setup=ImuSetup(ambient_wander_K=0.0))
    cold = sim.true_point(data.q, np.zeros(len(data)))
    shift = np.linalg.norm(data.p_true - cold, axis=1)
    assert 0.1e-3 < shift.mean() < 0.5e-3
    expect = 22.0 + 4.0 * -np.expm1(-(data.t_s - 1800.0) / 900.0) + 0.5 * sim.delta_T(data.t_s)
    np.testing.assert_allclose(data.features[:, 18], expect, atol=1e-9)


def test_same_seed_same_data(sim):
    a = simulate_imu(sim, 500, rng=np.random.default_rng(9))
    b = simulate_imu(sim, 500, rng=np.random.default_rng(9))
    c = simulate_imu(sim, 500, rng=np.random.default_rng(10))
    np.testing.assert_array_equal(a.features, b.features)
    assert not np.array_equal(a.features, c.features)


def test_bad_configuration_is_an_input_error(sim):
    with pytest.raises(InputError, match="n"):
        simulate_imu(sim, 3, rng=np.random.default_rng(0))
    with pytest.raises(InputError, match="share"):
        TrajectoryConfig(circle_share=0.5)
    with pytest.raises(InputError, match="rate_hz"):
        ImuSetup(rate_hz=0)
    with pytest.raises(InputError, match="reachable"):
        simulate_imu(sim, 100, rng=np.random.default_rng(0),
                     trajectory=TrajectoryConfig(center_mm=(3500.0, 0.0, 1200.0)))


# ---------------------------------------------------------------------- CSV and command line

def test_csv_round_trip_and_errors(sim, tmp_path):
    data = simulate_imu(sim, 1200, rng=np.random.default_rng(6))
    path = write_imu_csv(tmp_path / "imu.csv", data, comment="two\nlines")
    text = path.read_text()
    assert text.startswith("# two\n# lines\n" + ",".join(CSV_COLUMNS) + "\n")
    tab = read_imu_csv(path, chunk_rows=500)
    assert tab.features.dtype == np.float32 and len(tab) == 1200
    np.testing.assert_allclose(tab.features, data.features, rtol=2e-7, atol=1e-12)
    np.testing.assert_allclose(tab.p, data.p_true, atol=1e-7)  # 0.1 um in the file
    np.testing.assert_allclose(tab.t_s, data.t_s, atol=1e-9)
    with pytest.raises(FileExistsError):
        write_imu_csv(path, data)
    write_imu_csv(path, data, force=True)
    lines = text.splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines[:10] + [lines[10].replace(",", ",abc,", 1).replace(",abc,", ",x", 1)]
                             + lines[11:20]) + "\n")
    with pytest.raises(InputError, match=r"bad\.csv:11: column 2: .* is not a number"):
        read_imu_csv(bad)
    missing = tmp_path / "missing.csv"
    missing.write_text(lines[2].replace("temp_c,", "") + "\n")
    with pytest.raises(InputError, match="missing column.*temp_c"):
        read_imu_csv(missing)
    back = tmp_path / "back.csv"
    back.write_text("\n".join(lines[2:5] + [lines[4]]) + "\n")
    with pytest.raises(InputError, match="times must increase"):
        read_imu_csv(back)
    with pytest.raises(InputError, match="not found"):
        read_imu_csv(tmp_path / "none.csv")


def test_cli_simulate_imu(tmp_path, capsys):
    out = tmp_path / "imu.csv"
    args = ["simulate", "--robot", "kuka-kr300-r2500", "--kind", "imu", "--n", "800", "--seed", "3"]
    assert main(args + ["--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n"] == 800 and summary["kind"] == "imu" and summary["rate_hz"] == 100.0
    tab = read_imu_csv(out)
    assert len(tab) == 800
    # same seeds, same bytes; refuses to overwrite
    again = tmp_path / "again.csv"
    assert main(args + ["--out", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()
    assert main(args + ["--out", str(out)]) == 2
    # --true writes the error-free features; --imu-noise 0 the quantised ones
    t = tmp_path / "true.csv"
    assert main(args + ["--out", str(t), "--true"]) == 0
    assert not np.array_equal(read_imu_csv(t).features, tab.features)
    # options that do not apply
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "r.csv"), "--region", "x.toml"]) == 2
    assert "--region" in capsys.readouterr().err
    assert main(["simulate", "--robot", "kuka-kr300-r2500", "--kind", "imu", "--out", str(tmp_path / "n.csv")]) == 2
    assert main(args + ["--out", str(tmp_path / "k.csv"), "--imu-noise", "-1"]) == 2
