"""Simulated IMU on the tool of the simulated robot (imu paper, II-A/II-B).

A BNO055-class IMU rides on the tool of a :class:`trainer.simulator.SimulatedRobot`
while the robot runs the paper's trajectory sets: circles clockwise and
counter-clockwise in the (x, y) and (z, x) planes (30 % of the samples),
squares both ways in the (x, y) plane (30 %) and ramps in 3D (40 %). The 19
features (orientation 3, angular velocity 3, acceleration 3, magnetic field
3, linear acceleration 3, gravity 3, temperature 1; order and units in
:data:`runtime.imu.FEATURE_NAMES`) are computed from the TRUE tool motion
(finite differences of the true pose) and then corrupted like a real sensor;
the TRUE TCP path is returned beside them. Pure numpy (+ scipy for the
spline and the IIR filters), vectorised: 100,000 samples in about 2 s.

Pipeline
--------
1. **Program** (nominal model, as a controller would run it): Cartesian
   segments with minimum-jerk time scaling (start and stop at rest, then a
   dwell), circles and squares preceded by a linear move to their start
   (counted as ramps). The kind of the next segment is the one furthest
   below its target share, its size, place, plane, direction and speed are
   random. The tool orientation follows a *posture rule*
   ``R(p) = Exp(g (p - c)) R_home`` with ``g = posture_gain_mrad_per_mm``:
   the tool tilts 1 mrad per mm away from the centre ``c`` of the work box
   (by default), like a multi-axis process program whose tool follows a
   curved part. Why: an IMU measures orientation and the derivatives of
   position, never position; the absolute TCP position is observable from
   its features only when the orientation varies with the position. With
   ``g = 0`` (constant orientation) an estimator can only learn the
   trajectory patterns (see docs/imu.md).
2. **Joints**: full-pose IK (``runtime.ik``, nominal model, seeded at
   ``q_home``) at ``knot_hz`` knots, a cubic spline through them sampled at
   ``rate_hz`` (default 100 Hz, the BNO055 fusion rate).
3. **TRUE motion**: ``SimulatedRobot.true_tool_pose(q, t_s)`` (geometry
   errors, compliance, gear errors, thermal drift), the IMU mounted at
   ``imu_xyz_mm`` in the tool frame, levelled at ``q_home``.
4. **Ideal features** from the true IMU pose: angular velocity (body frame)
   from ``rotvec(R_k^T R_k+1)`` and ``rotvec(R_k-1^T R_k)`` (central),
   acceleration by the central second difference of the IMU position,
   specific force ``R^T (a - g)``, gravity ``g = 9.80665 m/s^2`` along ``-z``
   of the base; the Earth frame (x magnetic north, y west, z up) is the base
   turned by ``base_heading_deg`` about the vertical; magnetic field: the
   Earth field (``earth_field_ut``, ``inclination_deg``) plus a dipole at
   the robot base (motors, steel).
5. **Sensor errors** (:class:`ImuNoise`, defaults after the BNO055 data
   sheet and typical calibrated behaviour), per axis:

   - gyro: white noise 0.1 dps, residual bias 0.1 dps, bias instability
     (random walk) 0.002 dps/sqrt(s), temperature coefficient 0.015 dps/K;
   - accelerometer: white 0.012 m/s^2 (150 ug/sqrt(Hz)), bias 0.03 m/s^2,
     random walk 1e-4 m/s^2/sqrt(s), 0.005 m/s^2/K;
   - magnetometer: white 0.4 uT, hard iron 1 uT, soft iron 1 %, 0.03 uT/K;
   - fused orientation: the tilt error of the accelerometer bias, the
     leak of linear acceleration into the tilt (2 % of a/g through a 1 s
     low-pass), the gyro bias times the fusion time constant (1 s), the
     heading error of the magnetic disturbance and magnetometer bias, a
     slow heading wander (Ornstein-Uhlenbeck, 0.3 deg, 60 s) and white
     noise (0.02 deg tilt, 0.05 deg heading); gravity = fused orientation
     applied to ``+g z`` (+ 0.005 m/s^2); linear acceleration = acc - gravity;
   - temperature (deg C): ambient 22 + slow wander (0.3 K, 1800 s) + self
     heating 4 K (tau 900 s) + 0.5 x the robot's thermal rise, noise 0.1 K;
     biases follow the TRUE temperature minus 25 deg C (calibration);
   - quantised to the BNO055 output LSBs: 1/16 deg, 1/16 dps, 0.01 m/s^2,
     1/16 uT, 1 deg C (the same LSBs as the CAN frames of
     ``drivers/imu_frames.py``, so a CAN round trip is lossless).

The programme and the noise come from the ``rng`` of the call, in a fixed
order (same seed, same data); the sensor instance (its residual biases and
coefficients) from ``ImuSetup.sensor_seed``, so two recordings of one
sensor share them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from runtime.errors import InputError
from runtime.fileio import atomic_writer, check_output
from runtime.ik import ik
from runtime.imu import FEATURE_NAMES, N_FEATURES
from runtime.kinematics import fk_point, fk_tool
from runtime.transforms import matrix_from_rotvec, rot_z, rotvec_from_matrix

from .simulator import G_MPS2, SimulatedRobot

__all__ = [
    "ImuNoise",
    "ImuSetup",
    "TrajectoryConfig",
    "ImuData",
    "simulate_imu",
    "plan_program",
    "ideal_features",
    "euler_zyx_from_matrix",
    "write_imu_csv",
    "read_imu_csv",
    "ImuTable",
    "CSV_COLUMNS",
    "FILE_UNITS",
    "KIND_CODES",
]

KIND_CODES = {"circle": 1, "square": 2, "ramp": 3}
_MU0_4PI = 1e-7  # mu_0 / (4 pi) [T m / A]
_UT = 1e-6
_DEG = math.pi / 180.0

# per-feature-group file unit, factor SI -> file, LSB in file units (BNO055)
FILE_UNITS = {
    "ori": ("deg", 1.0 / _DEG, 1.0 / 16.0),
    "gyr": ("dps", 1.0 / _DEG, 1.0 / 16.0),
    "acc": ("mps2", 1.0, 0.01),
    "mag": ("ut", 1.0 / _UT, 1.0 / 16.0),
    "lin": ("mps2", 1.0, 0.01),
    "grv": ("mps2", 1.0, 0.01),
    "temp": ("c", 1.0, 1.0),
}
CSV_COLUMNS: tuple[str, ...] = (
    ("t_s",)
    + tuple(f"{n}_{FILE_UNITS[n.split('_')[0]][0]}" for n in FEATURE_NAMES[:-1])
    + ("temp_c", "x_mm", "y_mm", "z_mm")
)


def _check_fields(obj, *, nonneg=(), positive=(), where: str) -> None:
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool):
            continue
        vals = v if isinstance(v, tuple) else (v,)
        for x in vals:
            if x is None:
                continue
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise InputError(f"{where}.{f.name}: expected finite numbers, got {v!r}")
            if f.name in nonneg and x < 0:
                raise InputError(f"{where}.{f.name}: must be >= 0, got {v!r}")
            if f.name in positive and x <= 0:
                raise InputError(f"{where}.{f.name}: must be > 0, got {v!r}")


@dataclass(frozen=True)
class ImuNoise:
    """Sensor errors of the simulated IMU (units in the names; per axis, 1 sigma).

    ``ImuNoise()`` is a calibrated BNO055; :meth:`scaled` multiplies every
    sensor error (``scaled(0.1)``: a sensor ten times better; time
    constants, quantisation and the cell's magnetic disturbance stay);
    :meth:`ideal` switches everything off (no quantisation either).
    ``fusion_mag_disturbance`` is the fraction of the heading error that the
    cell's magnetic disturbance (the dipole of :class:`ImuSetup`) causes in
    the fused orientation (1: all of it, as a real fusion would).
    """

    gyro_noise_dps: float = 0.10
    gyro_bias_dps: float = 0.10
    gyro_bias_rw_dps_rt_s: float = 0.002
    gyro_tc_dps_per_K: float = 0.015
    accel_noise_mps2: float = 0.012
    accel_bias_mps2: float = 0.03
    accel_bias_rw_mps2_rt_s: float = 1e-4
    accel_tc_mps2_per_K: float = 0.005
    mag_noise_ut: float = 0.4
    mag_bias_ut: float = 1.0
    mag_soft_iron: float = 0.01
    mag_tc_ut_per_K: float = 0.03
    tilt_noise_deg: float = 0.02
    heading_noise_deg: float = 0.05
    heading_wander_deg: float = 0.3
    heading_wander_tau_s: float = 60.0
    fusion_tau_s: float = 1.0
    fusion_dyn_leak: float = 0.02
    gravity_noise_mps2: float = 0.005
    temp_noise_K: float = 0.1
    fusion_mag_disturbance: float = 1.0
    quantize: bool = True

    def __post_init__(self):
        _check_fields(self, nonneg=tuple(f.name for f in fields(self)),
                      positive=("heading_wander_tau_s", "fusion_tau_s"), where="ImuNoise")

    def scaled(self, k: float) -> "ImuNoise":
        """Every error magnitude times ``k`` (time constants and quantisation unchanged)."""
        if not (math.isfinite(k) and k >= 0):
            raise InputError(f"ImuNoise.scaled: k must be >= 0, got {k!r}")
        keep = ("heading_wander_tau_s", "fusion_tau_s", "fusion_mag_disturbance", "quantize")
        return replace(self, **{f.name: getattr(self, f.name) * k for f in fields(self) if f.name not in keep})

    @classmethod
    def ideal(cls) -> "ImuNoise":
        """No error at all: the features of the TRUE motion (for tests)."""
        return replace(cls().scaled(0.0), quantize=False, fusion_mag_disturbance=0.0)


@dataclass(frozen=True)
class ImuSetup:
    """Where the IMU sits, the cell's magnetic field, the thermal environment, which sensor.

    ``sensor_seed`` fixes the sensor instance (its residual biases,
    temperature coefficients, soft iron), like ``SimConfig.robot_seed``
    fixes the robot: recordings with different ``rng`` but the same
    ``sensor_seed`` come from the SAME IMU (an estimator is trained for one
    sensor: its constant biases are learned with it).
    """

    rate_hz: float = 100.0
    imu_xyz_mm: tuple = (0.0, 40.0, -60.0)
    base_heading_deg: float = 150.0
    earth_field_ut: float = 48.0
    inclination_deg: float = 64.0
    dipole_xyz_mm: tuple = (0.0, 0.0, 400.0)
    dipole_moment_Am2: tuple = (10.0, -20.0, 60.0)
    ambient_c: float = 22.0
    ambient_wander_K: float = 0.3
    ambient_wander_tau_s: float = 1800.0
    self_heat_K: float = 4.0
    self_heat_tau_s: float = 900.0
    robot_coupling: float = 0.5
    temp_ref_c: float = 25.0
    sensor_seed: int = 0

    def __post_init__(self):
        if isinstance(self.sensor_seed, bool) or not isinstance(self.sensor_seed, int) or self.sensor_seed < 0:
            raise InputError(f"ImuSetup.sensor_seed: must be a non-negative integer, got {self.sensor_seed!r}")
        _check_fields(self, nonneg=("ambient_wander_K", "self_heat_K", "robot_coupling", "earth_field_ut"),
                      positive=("rate_hz", "ambient_wander_tau_s", "self_heat_tau_s"), where="ImuSetup")
        for name in ("imu_xyz_mm", "dipole_xyz_mm", "dipole_moment_Am2"):
            if len(getattr(self, name)) != 3:
                raise InputError(f"ImuSetup.{name}: expected 3 numbers")


@dataclass(frozen=True)
class TrajectoryConfig:
    """The trajectory program (paper II-B), in the robot base frame.

    Defaults fit the KUKA KR300 R2500 (a 0.7 x 0.7 x 0.6 m work box in
    front of the robot, every pose reachable with the posture rule).
    """

    q_home_deg: tuple = (0.0, -90.0, 100.0, 0.0, 60.0, 0.0)
    center_mm: tuple = (1600.0, 0.0, 1200.0)
    half_extent_mm: tuple = (350.0, 350.0, 300.0)
    posture_gain_mrad_per_mm: float = 1.0
    circle_share: float = 0.3
    square_share: float = 0.3
    ramp_share: float = 0.4
    radius_mm: tuple = (50.0, 250.0)
    side_mm: tuple = (100.0, 500.0)
    speed_mm_s: tuple = (50.0, 400.0)
    max_accel_mps2: float = 2.0
    dwell_s: tuple = (0.2, 1.0)
    knot_hz: float = 10.0

    def __post_init__(self):
        _check_fields(self, nonneg=("posture_gain_mrad_per_mm", "circle_share", "square_share", "ramp_share",
                                    "dwell_s"),
                      positive=("half_extent_mm", "radius_mm", "side_mm", "speed_mm_s", "max_accel_mps2", "knot_hz"),
                      where="TrajectoryConfig")
        if abs(self.circle_share + self.square_share + self.ramp_share - 1.0) > 1e-9:
            raise InputError("TrajectoryConfig: circle_share + square_share + ramp_share must be 1")
        for name in ("radius_mm", "side_mm", "speed_mm_s", "dwell_s"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise InputError(f"TrajectoryConfig.{name}: low {lo} above high {hi}")
        h = np.asarray(self.half_extent_mm)
        if self.radius_mm[1] > h.min() or self.side_mm[1] / 2 > h[:2].min():
            raise InputError("TrajectoryConfig: circles and squares must fit in the work box")


@dataclass(frozen=True, eq=False)
class ImuData:
    """One simulated IMU recording (SI units).

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Sample times [s] (``rate_hz``).
    features : ndarray, shape (n, 19)
        The IMU output, order and units of :data:`runtime.imu.FEATURE_NAMES`.
    p_true : ndarray, shape (n, 3)
        TRUE TCP (tool point) position, robot base frame [m].
    q : ndarray, shape (n, dof)
        Commanded joints [rad] (the program on the nominal model).
    p_nominal : ndarray, shape (n, 3)
        TCP of ``q`` on the nominal model [m] (what the controller believes).
    kind : ndarray, shape (n,), int8
        Trajectory kind of each sample (:data:`KIND_CODES`).
    segments : tuple of dict
        The program: kind, plane, direction, start/end time, geometry.
    temp_true_c : ndarray, shape (n,)
        TRUE sensor temperature (before noise and quantisation) [deg C].
    noise, setup, trajectory
        The configuration used.
    """

    t_s: np.ndarray
    features: np.ndarray
    p_true: np.ndarray
    q: np.ndarray
    p_nominal: np.ndarray
    kind: np.ndarray
    segments: tuple
    temp_true_c: np.ndarray
    noise: ImuNoise
    setup: ImuSetup
    trajectory: TrajectoryConfig

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def shares(self) -> dict:
        """Fraction of the samples of each trajectory kind."""
        return {k: float(np.mean(self.kind == c)) for k, c in KIND_CODES.items()}


# ---------------------------------------------------------------------------
# the program
# ---------------------------------------------------------------------------


def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 + u * (-15.0 + 6.0 * u))


_PEAK = 1.875  # peak / mean speed of a minimum-jerk move


class _Segment:
    __slots__ = ("kind", "t0", "t1", "move_s", "info", "_eval")

    def __init__(self, kind, t0, move_s, dwell_s, fn, info):
        self.kind, self.t0, self.move_s, self._eval, self.info = kind, t0, move_s, fn, info
        self.t1 = t0 + move_s + dwell_s

    def eval(self, tau: np.ndarray) -> np.ndarray:
        return self._eval(np.minimum(tau, self.move_s) / self.move_s)


def _line(a, b):
    a, b = np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)
    return lambda u: a + _min_jerk(u)[:, None] * (b - a)


_PLANES = {"xy": (0, 1), "zx": (2, 0)}  # (e1, e2): ccw = positive rotation e1 -> e2


def plan_program(duration_s: float, *, rng: np.random.Generator, traj: TrajectoryConfig = TrajectoryConfig(),
                 t0_s: float = 0.0) -> list:
    """Plan segments covering ``[t0_s, t0_s + duration_s]``; see the module docstring.

    Returns
    -------
    list of _Segment
        In time order; each has ``kind``, ``t0``, ``t1``, ``info`` and
        ``eval(tau)`` (positions [m] at local times ``tau``).
    """
    c = np.asarray(traj.center_mm) * 1e-3
    h = np.asarray(traj.half_extent_mm) * 1e-3
    lo_v, hi_v = np.asarray(traj.speed_mm_s) * 1e-3
    share = {"circle": traj.circle_share, "square": traj.square_share, "ramp": traj.ramp_share}
    spent = {k: 0.0 for k in share}
    segs: list[_Segment] = []
    t = float(t0_s)
    p = c.copy()
    end = t0_s + duration_s

    def dwell():
        return float(rng.uniform(*traj.dwell_s))

    def add(kind, move_s, fn, info):
        nonlocal t
        d = dwell()
        s = _Segment(kind, t, move_s, d, fn, info)
        segs.append(s)
        spent[kind] += s.t1 - s.t0
        t = s.t1

    def ramp_to(target, info=None):
        nonlocal p
        L = float(np.linalg.norm(target - p))
        if L < 1e-6:
            return
        v = float(rng.uniform(lo_v, hi_v))
        move = max(_PEAK * L / v, 0.5, math.sqrt(5.77 * L / traj.max_accel_mps2))
        add("ramp", move, _line(p, target), {"from_m": p.tolist(), "to_m": target.tolist(), **(info or {})})
        p = target.copy()

    # start at rest in the centre
    add("ramp", 1.0, lambda u, c=c.copy(): np.broadcast_to(c, (u.shape[0], 3)).copy(), {"from_m": c.tolist(),
                                                                                         "to_m": c.tolist()})
    while t < end:
        total = max(sum(spent.values()), 1e-9)
        kind = max(share, key=lambda k: share[k] - spent[k] / total)
        if kind == "ramp":
            ramp_to(c + rng.uniform(-1.0, 1.0, 3) * h)
            continue
        direction = 1.0 if rng.random() < 0.5 else -1.0
        v = float(rng.uniform(lo_v, hi_v))
        if kind == "circle":
            plane = "xy" if rng.random() < 0.5 else "zx"
            e1, e2 = _PLANES[plane]
            r = float(rng.uniform(*traj.radius_mm)) * 1e-3
            center = c + rng.uniform(-1.0, 1.0, 3) * h
            for e in (e1, e2):
                center[e] = c[e] + rng.uniform(-1.0, 1.0) * (h[e] - r)
            turns = int(rng.integers(1, 3))
            v = min(v, math.sqrt(traj.max_accel_mps2 * r / 1.5))
            th0 = float(rng.uniform(0.0, 2 * math.pi))
            start = center.copy()
            start[e1] += r * math.cos(th0)
            start[e2] += r * math.sin(th0)
            ramp_to(start)
            move = _PEAK * 2 * math.pi * r * turns / v

            def fn(u, center=center, r=r, th0=th0, d=direction, turns=turns, e1=e1, e2=e2):
                th = th0 + d * 2 * math.pi * turns * _min_jerk(u)
                out = np.broadcast_to(center, (u.shape[0], 3)).copy()
                out[:, e1] += r * np.cos(th)
                out[:, e2] += r * np.sin(th)
                return out

            add("circle", move, fn, {"plane": plane, "direction": "ccw" if direction > 0 else "cw",
                                     "center_m": center.tolist(), "radius_m": r, "turns": turns})
            p = fn(np.ones(1))[0]
        else:  # square in the (x, y) plane
            side = float(rng.uniform(*traj.side_mm)) * 1e-3
            hs = side / 2
            center = c + rng.uniform(-1.0, 1.0, 3) * h
            center[:2] = c[:2] + rng.uniform(-1.0, 1.0, 2) * (h[:2] - hs)
            corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
            if direction < 0:
                corners = corners[::-1]
            k0 = int(rng.integers(0, 4))
            corners = np.roll(corners, -k0, axis=0)
            pts = np.tile(center, (5, 1))
            pts[:4, :2] += hs * corners
            pts[4] = pts[0]
            ramp_to(pts[0])
            edge = max(_PEAK * side / v, math.sqrt(5.77 * side / traj.max_accel_mps2))

            def fn(u, pts=pts):
                x = u * 4.0
                k = np.minimum(x.astype(np.int64), 3)
                s = _min_jerk(x - k)[:, None]
                return pts[k] + s * (pts[k + 1] - pts[k])

            add("square", 4 * edge, fn, {"plane": "xy", "direction": "ccw" if direction > 0 else "cw",
                                         "center_m": center.tolist(), "side_m": side})
            p = pts[0].copy()
    return segs


def _eval_program(segs, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions [m] and kind codes of the program at times ``t`` (sorted)."""
    starts = np.array([s.t0 for s in segs])
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(segs) - 1)
    P = np.empty((t.shape[0], 3))
    kind = np.empty(t.shape[0], dtype=np.int8)
    bounds = np.flatnonzero(np.diff(idx)) + 1
    for a, b in zip(np.r_[0, bounds], np.r_[bounds, t.shape[0]]):
        s = segs[idx[a]]
        P[a:b] = s.eval(t[a:b] - s.t0)
        kind[a:b] = KIND_CODES[s.kind]
    return P, kind


# ---------------------------------------------------------------------------
# features of a motion
# ---------------------------------------------------------------------------


def euler_zyx_from_matrix(R) -> np.ndarray:
    """Intrinsic ZYX Euler angles ``(roll, pitch, heading)`` of ``R = Rz(h) Ry(p) Rx(r)``.

    Parameters
    ----------
    R : ndarray, shape (..., 3, 3)

    Returns
    -------
    ndarray, shape (..., 3)
        roll in (-pi, pi], pitch in [-pi/2, pi/2], heading in [0, 2 pi) [rad].
    """
    R = np.asarray(R, dtype=np.float64)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    heading = np.mod(np.arctan2(R[..., 1, 0], R[..., 0, 0]), 2 * math.pi)
    return np.stack([roll, pitch, heading], axis=-1)


def _angular_velocity_body(R: np.ndarray, dt: float) -> np.ndarray:
    """Body-frame angular velocity from a rotation sequence (n, 3, 3) [rad/s], central differences."""
    inc = rotvec_from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / dt  # (n-1, 3): increment k -> k+1
    w = np.empty((R.shape[0], 3))
    w[1:-1] = 0.5 * (inc[:-1] + inc[1:])
    w[0], w[-1] = inc[0], inc[-1]
    return w


def _second_difference(p: np.ndarray, dt: float) -> np.ndarray:
    a = np.empty_like(p)
    a[1:-1] = (p[2:] - 2.0 * p[1:-1] + p[:-2]) / dt**2
    a[0], a[-1] = a[1], a[-2]
    return a


def _dipole_field(p: np.ndarray, where: np.ndarray, moment: np.ndarray) -> np.ndarray:
    r = p - where
    d = np.linalg.norm(r, axis=1, keepdims=True)
    rh = r / d
    return _MU0_4PI * (3.0 * (rh @ moment)[:, None] * rh - moment) / d**3


def ideal_features(R_world_imu, p_world_imu, *, dt: float, setup: ImuSetup = ImuSetup(), temp_c=None) -> np.ndarray:
    """The 19 features of an error-free IMU moving with the given poses.

    Parameters
    ----------
    R_world_imu : ndarray, shape (n, 3, 3)
        IMU orientation in the world (robot base) frame, gravity along -z.
    p_world_imu : ndarray, shape (n, 3)
        IMU position [m].
    dt : float
        Sample period [s].
    temp_c : ndarray, shape (n,), optional
        Temperature column (default: ``setup.ambient_c``).

    Returns
    -------
    ndarray, shape (n, 19)
        Order and units of :data:`runtime.imu.FEATURE_NAMES`.
    """
    R = np.asarray(R_world_imu, dtype=np.float64)
    p = np.asarray(p_world_imu, dtype=np.float64)
    n = R.shape[0]
    Rt = np.swapaxes(R, 1, 2)
    g_w = np.array([0.0, 0.0, -G_MPS2])
    f_w = _second_difference(p, dt) - g_w
    B_w = _earth_field_world(setup) + _dipole_field(p, np.asarray(setup.dipole_xyz_mm) * 1e-3,
                                                    np.asarray(setup.dipole_moment_Am2, dtype=np.float64))
    out = np.empty((n, N_FEATURES))
    R_ei = _R_earth_world(setup) @ R
    out[:, 0:3] = euler_zyx_from_matrix(R_ei)
    out[:, 3:6] = _angular_velocity_body(R, dt)
    out[:, 6:9] = np.einsum("nij,nj->ni", Rt, f_w)
    out[:, 9:12] = np.einsum("nij,nj->ni", Rt, B_w)
    out[:, 15:18] = np.einsum("nij,j->ni", Rt, -g_w)
    out[:, 12:15] = out[:, 6:9] - out[:, 15:18]
    out[:, 18] = setup.ambient_c if temp_c is None else temp_c
    return out


def _R_earth_world(setup: ImuSetup) -> np.ndarray:
    return rot_z(setup.base_heading_deg * _DEG)


def _earth_field_world(setup: ImuSetup) -> np.ndarray:
    inc = setup.inclination_deg * _DEG
    B_e = setup.earth_field_ut * _UT * np.array([math.cos(inc), 0.0, -math.sin(inc)])
    return _R_earth_world(setup).T @ B_e


def _ou(n: int, sigma: float, tau_s: float, dt: float, rng: np.random.Generator, shape=()) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples, shape (n,) + shape."""
    from scipy.signal import lfilter

    z = rng.standard_normal((n,) + shape)
    if sigma == 0.0:
        return np.zeros_like(z)
    phi = math.exp(-dt / tau_s)
    x0 = z[0] * sigma
    z[0] = 0.0
    y = lfilter([sigma * math.sqrt(1.0 - phi * phi)], [1.0, -phi], z, axis=0)
    return y + x0 * phi ** np.arange(n).reshape((n,) + (1,) * len(shape))


def _lowpass(x: np.ndarray, tau_s: float, dt: float) -> np.ndarray:
    from scipy.signal import lfilter

    a = 1.0 - math.exp(-dt / tau_s)
    zi = ((1.0 - a) * x[0])[None, ...]
    return lfilter([a], [1.0, -(1.0 - a)], x, axis=0, zi=zi)[0]


def _quantize(x: np.ndarray, lsb: float) -> np.ndarray:
    return np.round(x / lsb) * lsb


# ---------------------------------------------------------------------------
# the simulation
# ---------------------------------------------------------------------------


def simulate_imu(sim: SimulatedRobot, n: int, *, rng: np.random.Generator, noise: ImuNoise = ImuNoise(),
                 setup: ImuSetup = ImuSetup(), trajectory: TrajectoryConfig = TrajectoryConfig(),
                 t0_s: float = 0.0, chunk: int = 100_000) -> ImuData:
    """Simulate ``n`` IMU samples along the trajectory program (module docstring).

    Parameters
    ----------
    sim : SimulatedRobot
        The robot (its TRUE behaviour and thermal drift; ``t_s`` of the
        samples is its clock).
    n : int
        Number of samples (``n / rate_hz`` seconds of motion).
    rng : numpy.random.Generator
        Programme and noise (drawn in that order); the sensor instance comes
        from ``setup.sensor_seed``.
    noise, setup, trajectory
        Sensor errors, mounting/environment, program.
    t0_s : float
        Time of the first sample [s] (IMU power-on).
    chunk : int
        Samples per batch of the true-pose computation (memory bound).

    Returns
    -------
    ImuData

    Raises
    ------
    InputError
        ``n`` below 8, or a program pose the robot cannot reach.
    """
    n = int(n)
    if n < 8:
        raise InputError(f"n: at least 8 samples are needed, got {n}")
    if not math.isfinite(t0_s):
        raise InputError(f"t0_s: must be finite, got {t0_s!r}")
    robot = sim.nominal
    if len(trajectory.q_home_deg) != robot.dof:
        raise InputError(f"TrajectoryConfig.q_home_deg: {robot.name} has {robot.dof} joints, "
                         f"got {len(trajectory.q_home_deg)} values")
    dt = 1.0 / setup.rate_hz
    t = t0_s + dt * np.arange(n, dtype=np.float64)
    duration = n * dt

    # 1. program and joints
    segs = plan_program(duration + 1.0, rng=rng, traj=trajectory, t0_s=t0_s)
    q_home = np.deg2rad(np.asarray(trajectory.q_home_deg, dtype=np.float64))
    T_home = fk_tool(robot, q_home)[0]
    c = np.asarray(trajectory.center_mm) * 1e-3
    g = trajectory.posture_gain_mrad_per_mm  # mrad/mm == rad/m
    kdt = 1.0 / trajectory.knot_hz
    t_knot = t0_s - kdt + kdt * np.arange(int(math.ceil((duration + 2 * kdt) / kdt)) + 2)
    P_knot, _ = _eval_program(segs, t_knot)
    T_knot = np.tile(np.eye(4), (t_knot.shape[0], 1, 1))
    T_knot[:, :3, :3] = matrix_from_rotvec(g * (P_knot - c)) @ T_home[:3, :3]
    T_knot[:, :3, 3] = P_knot
    res = ik(robot, T_knot, q_home, max_iter=200)
    if not np.all(res.converged):
        k = int(np.flatnonzero(~res.converged)[0])
        raise InputError(
            f"trajectory: pose {np.round(P_knot[k] * 1e3, 1).tolist()} mm (knot {k}) is not reachable by "
            f"{robot.name} with the posture rule; choose a smaller work box or another q_home_deg"
        )
    from scipy.interpolate import CubicSpline

    q = CubicSpline(t_knot, res.q, axis=0)(t)
    _, kind = _eval_program(segs, t)

    # 2. TRUE motion
    R_tool_imu = T_home[:3, :3].T  # levelled at q_home
    p_tool_imu = np.asarray(setup.imu_xyz_mm, dtype=np.float64) * 1e-3
    R = np.empty((n, 3, 3))
    p_tool = np.empty((n, 3))
    for a in range(0, n, chunk):
        T = sim.true_tool_pose(q[a : a + chunk], t[a : a + chunk])
        R[a : a + chunk] = T[:, :3, :3]
        p_tool[a : a + chunk] = T[:, :3, 3]
    p_imu = p_tool + R @ p_tool_imu
    R = R @ R_tool_imu

    # 3. temperature
    dT_robot = sim.delta_T(t)
    ambient = setup.ambient_c + _ou(n, setup.ambient_wander_K, setup.ambient_wander_tau_s, dt, rng)
    heat = setup.self_heat_K * -np.expm1(-(t - t0_s) / setup.self_heat_tau_s)
    temp = ambient + heat + setup.robot_coupling * dT_robot

    # 4. ideal features, then the sensor
    F = ideal_features(R, p_imu, dt=dt, setup=setup, temp_c=temp)
    F = _corrupt(F, R, p_imu, temp, dt=dt, noise=noise, setup=setup, rng=rng)
    return ImuData(
        t_s=t,
        features=F,
        p_true=p_tool,
        q=q,
        p_nominal=fk_point(robot, q),
        kind=kind,
        segments=tuple({"kind": s.kind, "t0_s": s.t0, "t1_s": s.t1, **s.info} for s in segs if s.t0 < t[-1]),
        temp_true_c=temp,
        noise=noise,
        setup=setup,
        trajectory=trajectory,
    )


def _corrupt(F, R_wi, p_imu, temp, *, dt, noise: ImuNoise, setup: ImuSetup, rng) -> np.ndarray:
    """Sensor errors on ideal features (module docstring, 5.)."""
    n = F.shape[0]
    nz = noise
    dT = (temp - setup.temp_ref_c)[:, None]
    rt = math.sqrt(dt)
    # sensor instance: its own stream, fixed by setup.sensor_seed (every draw made whatever its size)
    srng = np.random.default_rng(np.random.SeedSequence([int(setup.sensor_seed), 0x1A0]))
    z = srng.standard_normal((7, 3))
    S = srng.standard_normal((3, 3)) * nz.mag_soft_iron
    bg0, tcg = z[0] * nz.gyro_bias_dps * _DEG, z[1] * nz.gyro_tc_dps_per_K * _DEG
    ba0, tca = z[2] * nz.accel_bias_mps2, z[3] * nz.accel_tc_mps2_per_K
    bm0, tcm = z[4] * nz.mag_bias_ut * _UT, z[5] * nz.mag_tc_ut_per_K * _UT
    soft = np.eye(3) + 0.5 * (S + S.T)
    # processes
    bg = bg0 + np.cumsum(rng.normal(0.0, nz.gyro_bias_rw_dps_rt_s * _DEG * rt, (n, 3)), axis=0) + tcg * dT
    ba = ba0 + np.cumsum(rng.normal(0.0, nz.accel_bias_rw_mps2_rt_s * rt, (n, 3)), axis=0) + tca * dT
    bm = bm0 + tcm * dT
    gyr = F[:, 3:6] + bg + rng.normal(0.0, nz.gyro_noise_dps * _DEG, (n, 3))
    acc = F[:, 6:9] + ba + rng.normal(0.0, nz.accel_noise_mps2, (n, 3))
    mag_clean = F[:, 9:12] @ soft.T + bm
    mag = mag_clean + rng.normal(0.0, nz.mag_noise_ut * _UT, (n, 3))

    # fused orientation: error rotation delta (Earth frame) applied to the TRUE orientation
    R_ew = _R_earth_world(setup)
    R_ei = R_ew @ R_wi
    up = np.array([0.0, 0.0, 1.0])
    e_acc = np.einsum("nij,nj->ni", R_ei, ba) / G_MPS2  # apparent tilt of the gravity direction
    lin_e = np.einsum("nij,nj->ni", R_ei, F[:, 12:15])
    e_acc = e_acc + nz.fusion_dyn_leak * _lowpass(lin_e, nz.fusion_tau_s, dt) / G_MPS2
    # the fusion's 'up' is off by the horizontal part of e_acc: Exp(-delta) z = z + e  =>  z x delta = e
    delta = np.zeros((n, 3))
    delta[:, 0] = e_acc[:, 1]
    delta[:, 1] = -e_acc[:, 0]
    # the complementary filter leaves the gyro bias times its time constant
    delta += np.einsum("nij,nj->ni", R_ei, bg) * nz.fusion_tau_s
    # heading error: the fusion takes north from the measured horizontal field
    B_meas_e = np.einsum("nij,nj->ni", R_ei, mag_clean)
    B_earth_e = R_ew @ _earth_field_world(setup)
    ang = np.arctan2(B_meas_e[:, 1], B_meas_e[:, 0]) - math.atan2(B_earth_e[1], B_earth_e[0])
    delta[:, 2] += -nz.fusion_mag_disturbance * np.angle(np.exp(1j * ang))
    delta[:, 2] += _ou(n, nz.heading_wander_deg * _DEG, nz.heading_wander_tau_s, dt, rng)
    delta[:, :2] += rng.normal(0.0, nz.tilt_noise_deg * _DEG, (n, 2))
    delta[:, 2] += rng.normal(0.0, nz.heading_noise_deg * _DEG, n)
    R_fused = matrix_from_rotvec(delta) @ R_ei
    ori = euler_zyx_from_matrix(R_fused)
    grv = np.einsum("nji,j->ni", R_fused, up * G_MPS2) + rng.normal(0.0, nz.gravity_noise_mps2, (n, 3))
    tmp = temp + rng.normal(0.0, nz.temp_noise_K, n)

    out = np.empty_like(F)
    if nz.quantize:
        lsb = {k: v[2] / v[1] for k, v in FILE_UNITS.items()}  # LSB in SI
        ori = _quantize(ori, lsb["ori"])
        ori[:, 2] = np.mod(ori[:, 2], 2 * math.pi)
        gyr, acc, mag, grv = (_quantize(gyr, lsb["gyr"]), _quantize(acc, lsb["acc"]),
                              _quantize(mag, lsb["mag"]), _quantize(grv, lsb["grv"]))
        lin = _quantize(acc - grv, lsb["lin"])
        tmp = _quantize(tmp, lsb["temp"])
    else:
        lin = acc - grv
    out[:, 0:3], out[:, 3:6], out[:, 6:9], out[:, 9:12] = ori, gyr, acc, mag
    out[:, 12:15], out[:, 15:18], out[:, 18] = lin, grv, tmp
    return out


# ---------------------------------------------------------------------------
# CSV
# ---------------------------------------------------------------------------

_FACTORS = np.array([1.0] + [FILE_UNITS[n.split("_")[0]][1] for n in FEATURE_NAMES] + [1e3, 1e3, 1e3])


def _formats(quantized: bool) -> list[str]:
    if quantized:  # exact decimal forms of the LSBs
        per = {"ori": "%.4f", "gyr": "%.4f", "acc": "%.2f", "mag": "%.4f", "lin": "%.2f", "grv": "%.2f", "temp": "%.0f"}
    else:
        per = {"ori": "%.6f", "gyr": "%.6f", "acc": "%.6f", "mag": "%.5f", "lin": "%.6f", "grv": "%.6f", "temp": "%.3f"}
    return ["%.4f"] + [per[n.split("_")[0]] for n in FEATURE_NAMES] + ["%.4f"] * 3


def write_imu_csv(path, data: ImuData, *, force: bool = False, comment: str | None = None,
                  chunk_rows: int = 50_000) -> Path:
    """Write a recording as CSV (file units), atomically and chunk by chunk.

    Columns (:data:`CSV_COLUMNS`): ``t_s``, the 19 features in file units
    (``*_deg``, ``*_dps``, ``*_mps2``, ``*_ut``, ``temp_c``) and the TRUE TCP
    ``x_mm, y_mm, z_mm`` (robot base frame). ``comment`` lines start with ``#``.

    Raises
    ------
    OutputExistsError
        ``path`` exists and not ``force``.
    """
    path = check_output(path, force=force)
    fmt = ",".join(_formats(data.noise.quantize))
    with atomic_writer(path, force=force, text=True) as f:
        for line in (comment or "").splitlines():
            f.write(f"# {line}\n")
        f.write(",".join(CSV_COLUMNS) + "\n")
        for a in range(0, len(data), chunk_rows):
            b = min(a + chunk_rows, len(data))
            block = np.concatenate([data.t_s[a:b, None], data.features[a:b], data.p_true[a:b]], axis=1) * _FACTORS
            np.savetxt(f, block, fmt=fmt, delimiter=",")
    return path


@dataclass(frozen=True, eq=False)
class ImuTable:
    """An IMU recording read from CSV (SI units).

    ``features`` is float32 (n, 19) to keep a million samples small
    (76 MB); ``t_s`` and ``p`` (TRUE TCP [m], (n, 3)) are float64.
    """

    t_s: np.ndarray
    features: np.ndarray
    p: np.ndarray
    source: str

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def read_imu_csv(path, *, chunk_rows: int = 100_000, dtype=np.float32, warn=None) -> ImuTable:
    """Read an IMU CSV (:func:`write_imu_csv`) in chunks, converting to SI.

    Columns are found by name (any order; other columns are ignored with a
    warning). Times must increase.

    Raises
    ------
    InputError
        Unreadable file, missing column, a value that is not a number (the
        message names the file, line and column), or times not increasing.
    """
    path = Path(path)
    try:
        f = open(path, "r", encoding="utf-8-sig", newline="")
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None
    with f:
        line_no = 0
        header = None
        try:
            for line in f:
                line_no += 1
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                header = [c.strip() for c in s.split(",")]
                break
        except UnicodeDecodeError as e:
            raise InputError(f"{path}:{line_no + 1}: not UTF-8 text ({e.reason})") from None
        if header is None:
            raise InputError(f"{path}: no header row (expected {', '.join(CSV_COLUMNS)})")
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{path}:{line_no}: missing column(s) {', '.join(missing)}")
        dup = sorted({c for c in header if header.count(c) > 1})
        if dup:
            raise InputError(f"{path}:{line_no}: duplicated column(s) {', '.join(dup)}")
        extra = [c for c in header if c not in CSV_COLUMNS]
        if extra and warn is not None:
            warn(f"{path}: column(s) {', '.join(extra)} ignored")
        cols = [header.index(c) for c in CSV_COLUMNS]
        ncol = len(header)
        t_parts, f_parts, p_parts = [], [], []
        while True:
            lines = []
            first = line_no + 1
            for line in f:
                line_no += 1
                lines.append(line)
                if len(lines) >= chunk_rows:
                    break
            if not lines:
                break
            block = _parse_block(lines, ncol, path, first)
            block = block[:, cols] / _FACTORS
            t_parts.append(block[:, 0].copy())
            f_parts.append(block[:, 1 : 1 + N_FEATURES].astype(dtype))
            p_parts.append(block[:, 1 + N_FEATURES :].copy())
            if len(lines) < chunk_rows:
                break
    if not t_parts:
        raise InputError(f"{path}: no data rows")
    t = np.concatenate(t_parts)
    feats = np.concatenate(f_parts)
    p = np.concatenate(p_parts)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise InputError(f"{path}: column 't_s': times must increase (data row {int(bad[0]) + 2})")
    return ImuTable(t_s=t, features=feats, p=p, source=str(path))


def _parse_block(lines: list, ncol: int, path: Path, first_line: int) -> np.ndarray:
    """Parse data lines (comments and blanks skipped) into (m, ncol) float64, or raise with the line."""
    keep = [(i, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    try:
        arr = np.loadtxt([ln for _, ln in keep], delimiter=",", dtype=np.float64, ndmin=2)
        if arr.shape[1] == ncol and np.all(np.isfinite(arr)):
            return arr
    except ValueError:
        pass
    # locate the first bad field for the message
    for i, ln in keep:
        parts = ln.rstrip("\r\n").split(",")
        if len(parts) != ncol:
            raise InputError(f"{path}:{first_line + i}: expected {ncol} fields, got {len(parts)}")
        for j, s in enumerate(parts):
            try:
                v = float(s)
            except ValueError:
                raise InputError(f"{path}:{first_line + i}: column {j + 1}: {s.strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise InputError(f"{path}:{first_line + i}: column {j + 1}: {s.strip()!r} is not finite")
    raise InputError(f"{path}:{first_line}: cannot parse this block")  # pragma: no cover
