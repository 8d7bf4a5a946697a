"""The simulated robot: a KR300-class arm measured by a laser tracker.

Everything later stages measure (identification, GPR active learning, the
demo, the daemon) is measured on this simulator, so it behaves like a real
robot: its TRUE behaviour is a deterministic, noise-free function of the
commanded joints ``q`` and the time ``t_s``; noise is added only when it is
*measured*. The robot instance (every perturbation below) is fixed by
``SimConfig.robot_seed``; the measurement noise and the sampled
configurations come from the ``rng`` of each call. Pure numpy, vectorised:
10,000 measurements take ~0.1 s (0.2 s with the workspace sampling).

Model of the TRUE behaviour (defaults of :class:`SimConfig`)
------------------------------------------------------------
For a commanded ``q`` [rad] the robot really reaches

    ``T_world_tool = T_world_base* . S(t) [ FK*(q + dq_gear(q) + dq_comp(q) + dq_therm(t)) ]``

1. **Perturbed geometry** ``FK*`` (``true_model``, the best any kinematic
   model can do): the nominal table plus one Gaussian draw per parameter --
   link lengths ``a``, ``d``: sigma ``sigma_length_mm`` = 0.4 mm; twists
   ``alpha``: ``sigma_alpha_deg`` = 0.03 deg; joint offsets ``theta``:
   ``sigma_joint_offset_deg`` = 0.05 deg (the largest real source); tool:
   ``sigma_tool_mm`` = 0.5 mm and ``sigma_tool_deg`` = 0.1 deg per axis;
   base ``T_world_base*`` (the registration error of the base frame):
   ``sigma_base_mm`` = 0.3 mm, ``sigma_base_deg`` = 0.02 deg. This gives the
   nominal model a whole-workspace error of 2-5 mm mean on the KR300
   (3.6 mm for ``robot_seed=0``, 3.25 mm averaged over seeds 0-9; the
   hybrid-GPR paper measured 3.06 mm).
2. **Gravity-dependent joint compliance** ``dq_comp = c * tau(q)``: ``tau``
   is the gravity torque of a point-mass model (the moving mass
   ``moving_mass_kg``, default ``40 kg/m^3 * L^3`` with ``L`` the sum of link
   lengths, split over the links in proportion to ``length + 0.05 L`` and
   put at each link's midpoint; a payload ``payload_kg``, default 10 % of the
   moving mass, at the tool point; gravity ``9.80665 m/s^2`` along ``-z`` of
   the robot base). The compliances ``c_i`` [rad/(N m)] are set so that each
   joint deflects ``compliance_max_urad`` = 100 urad under the worst gravity
   load it sees with the default masses (times a per-robot factor
   U(0.8, 1.2); joints with less than 5 % of the largest load are as stiff
   as one with 5 %): a stiffness scaled to the robot's size and payload
   class, so a KR300 and an IRB 120 both get realistic values (TCP
   deflection at worst: KR300 0.48 mm, IRB 120 0.14 mm). A heavier
   ``payload_kg`` deflects more.
3. **Cyclic gear (transmission) errors** per joint,
   ``dq_gear,i = A_i1 sin(q_i + phi_i1) + A_i2 sin(2 q_i + phi_i2) + A_im sin(N_i q_i + phi_im)``:
   ``A_i1 ~ U(0.5, 1) gear_amp_urad`` (20 urad), ``A_i2 ~ U(0.5, 1) gear_amp_urad / 2``,
   and a motor-side high-frequency term with the integer ratio
   ``N_i ~ U{80..160}`` and ``A_im ~ U(0.5, 1) motor_amp_urad`` (1 urad).
4. **Thermal drift**: ``dT(t) = dT_max (1 - exp(-t / thermal_tau_s))``
   (exponential approach, hybrid-GPR paper IV-C; tau 5400 s). It expands the
   arm uniformly, ``S(t)`` scales every translation of the base-to-tool
   chain by ``1 + thermal_expansion_per_K * dT`` (steel, 11.5e-6 /K), and
   drifts each joint offset by ``kappa_i dT`` with
   ``kappa_i ~ N(0, thermal_offset_urad_per_K)`` (2 urad/K). Default: a
   warmed-up robot in a constant thermal state (``dT_max = 0``; the constant
   part is in the geometry). ``thermal_dT_max_K`` sets the amplitude in
   kelvin, or ``drift_mm`` sets it so that the mean TCP displacement over
   the workspace between ``t = 0`` (cold) and ``t = inf`` is that many mm.

Measurement noise (fresh on every measurement, never on TRUE values)
---------------------------------------------------------------------
- Repeatability of the robot: a rigid perturbation of the tool frame,
  ``repeatability_mm`` = 0.015 mm per axis (a +-0.05 mm class robot) and
  ``repeatability_deg`` = 0.0005 deg per axis.
- Laser tracker (points, SMRs, 6D probe position): per axis
  ``tracker_sigma_um + tracker_sigma_um_per_m * distance`` = 15 um + 5 um/m
  (API III, hybrid-GPR paper) with the distance from the tracker head.
- 6D probe orientation: ``probe_sigma_deg`` = 0.003 deg per axis.
- Draw-wire length: ``wire_sigma_mm`` = 0.01 mm.

The unmodelled floor (compliance the geometry cannot absorb, gear errors)
is 0.09 mm mean over the KR300 workspace against the TRUE points, 0.11 mm
against measured points (noise included); see :func:`estimate_floor` and
``docs/simulator.md`` for the table of every built-in robot.

Setup
-----
- The tracker stands ``tracker_distance_m`` = 3 m from the base axis at
  1 m height, its frame turned ``tracker_yaw_deg`` = 30 deg about the
  vertical (:func:`tracker_pose`). With ``T_world_base=None`` data are
  registered to the base (world = base) and the tracker only sets the
  noise; with ``T_world_base`` given, the world *is* the tracker frame.
- smr3: three SMRs on the tool at the corners of an equilateral triangle of
  side ``smr_side_mm`` = 120 mm in the tool's x-y plane, centred on the tool
  point, ordered so that the frame of eq. 6 (``pose_from_smr3``) *is* the
  tool frame.
- distance: a draw-wire anchor on the floor at ``(0.6 L, 0.2 L, 0)`` of the
  base (``anchor_world``).
- Timeline: measurement ``k`` of a call is taken at ``t0_s + k dt_s``
  (20 s per point) unless ``t_s`` is given.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from runtime.errors import InputError
from runtime.kinematics import check_q, fk_point, fk_tool, frames, identification_jacobian
from runtime.measurements import KINDS, Measurements, pose_from_smr3
from runtime.robot import RobotModel
from runtime.transforms import (
    T_to_xyz_rpy,
    invert_T,
    make_T,
    matrix_from_rotvec,
    rot_x,
    rot_z,
    rotvec_from_matrix,
    xyz_rpy_to_T,
)

from .calibration import error_stats

__all__ = [
    "SimConfig",
    "SimulatedRobot",
    "Region",
    "load_region",
    "tracker_pose",
    "estimate_floor",
    "fit_geometry",
    "G_MPS2",
]

G_MPS2 = 9.80665
"""Standard gravity [m/s^2]."""

_MASS_DENSITY_KG_M3 = 40.0  # moving mass = this * (sum of link lengths)^3
_PAYLOAD_FRACTION = 0.10
_MASS_FLOOR_FRACTION = 0.05  # every link gets mass for length + this * total length
_TRUE_SIGMA_M = 1e-6  # sigma written for noise-free (--true) data: the format needs > 0
_MIN_LOAD_FRACTION = 0.05
_REF_SEED = 20240611  # fixed sample for the stiffness and drift normalisation
_REF_N = 1024


@dataclass(frozen=True)
class SimConfig:
    """Every magnitude of the simulated robot and its measurement (units in the names).

    See the module docstring for the model each field belongs to. The
    robot instance is fixed by ``robot_seed``; switching a term off (its
    magnitude 0) leaves every other term of the instance unchanged.
    """

    robot_seed: int = 0
    # 1. geometry (Gaussian sigma of the perturbation of each parameter)
    sigma_length_mm: float = 0.4
    sigma_alpha_deg: float = 0.03
    sigma_joint_offset_deg: float = 0.05
    sigma_tool_mm: float = 0.5
    sigma_tool_deg: float = 0.1
    sigma_base_mm: float = 0.3
    sigma_base_deg: float = 0.02
    # 2. gravity-dependent joint compliance
    compliance_max_urad: float = 100.0
    moving_mass_kg: float | None = None
    payload_kg: float | None = None
    # 3. cyclic gear errors
    gear_amp_urad: float = 20.0
    motor_amp_urad: float = 1.0
    # 4. thermal drift
    thermal_dT_max_K: float = 0.0
    drift_mm: float | None = None
    thermal_tau_s: float = 5400.0
    thermal_expansion_per_K: float = 11.5e-6
    thermal_offset_urad_per_K: float = 2.0
    ambient_temp_c: float = 20.0
    # measurement noise
    repeatability_mm: float = 0.015
    repeatability_deg: float = 0.0005
    tracker_sigma_um: float = 15.0
    tracker_sigma_um_per_m: float = 5.0
    probe_sigma_deg: float = 0.003
    wire_sigma_mm: float = 0.01
    # setup and timeline
    tracker_distance_m: float = 3.0
    tracker_yaw_deg: float = 30.0
    tracker_height_m: float = 1.0
    smr_side_mm: float = 120.0
    t0_s: float = 0.0
    dt_s: float = 20.0
    # sampling of the workspace
    min_tool_z_mm: float = 0.0
    wrist_margin_deg: float = 5.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "robot_seed":
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise InputError(f"SimConfig.robot_seed: must be a non-negative integer, got {v!r}")
                continue
            if v is None and f.name in ("moving_mass_kg", "payload_kg", "drift_mm"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"SimConfig.{f.name}: expected a finite number, got {v!r}")
            if f.name in ("t0_s", "min_tool_z_mm", "ambient_temp_c"):
                continue
            if v < 0:
                raise InputError(f"SimConfig.{f.name}: must be >= 0, got {v!r}")
        for name in ("thermal_tau_s", "dt_s", "smr_side_mm", "tracker_distance_m"):
            if getattr(self, name) <= 0:
                raise InputError(f"SimConfig.{name}: must be > 0, got {getattr(self, name)!r}")
        if self.drift_mm is not None and self.thermal_dT_max_K != 0:
            raise InputError("SimConfig: give either drift_mm or thermal_dT_max_K, not both")
        if self.wrist_margin_deg >= 90:
            raise InputError(f"SimConfig.wrist_margin_deg: must be below 90, got {self.wrist_margin_deg!r}")

    @classmethod
    def ideal(cls, **overrides) -> "SimConfig":
        """A config with every error source and every noise switched off, then ``overrides``.

        ``SimConfig.ideal(gear_amp_urad=20)`` is the gear error alone.
        """
        zero = {
            f.name: 0.0
            for f in fields(cls)
            if f.name.startswith(("sigma_", "repeatability_", "tracker_sigma_", "probe_", "wire_"))
            or f.name in ("compliance_max_urad", "gear_amp_urad", "motor_amp_urad", "thermal_offset_urad_per_K")
        }
        zero.update(overrides)
        return cls(**zero)


# ---------------------------------------------------------------------------
# regions of joint space
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Region:
    """A box in joint space: per-joint ranges [rad] for some joints.

    Attributes
    ----------
    ranges : tuple of (int, float, float)
        ``(joint index from 0, low, high)`` [rad] for each named joint.
    source : str
        The file it came from (for messages).
    """

    ranges: tuple
    source: str = "<region>"

    def bounds(self, robot: RobotModel) -> np.ndarray:
        """Per-joint bounds, shape (dof, 2) [rad]: the region's ranges, the limits elsewhere.

        Raises
        ------
        InputError
            A named joint the robot does not have, or a range outside the joint limits.
        """
        b = np.array(robot.limits, dtype=np.float64)
        tol = 1e-9
        for i, lo, hi in self.ranges:
            key = f"q{i + 1}"
            if i >= robot.dof:
                raise InputError(f"{self.source}: key '{key}': {robot.name} has only {robot.dof} joints")
            llo, lhi = robot.limits[i]
            if lo < llo - tol or hi > lhi + tol:
                raise InputError(
                    f"{self.source}: key '{key}': range [{math.degrees(lo):g}, {math.degrees(hi):g}] deg "
                    f"is not within the joint limits [{math.degrees(llo):g}, {math.degrees(lhi):g}] deg "
                    f"of {robot.name}"
                )
            b[i] = (max(lo, llo), min(hi, lhi))
        return b


def load_region(path, robot: RobotModel | None = None) -> Region:
    """Read a REGION.toml: per-joint ranges in degrees.

    Format::

        # the sub-workspace to calibrate
        q1 = [-30, 30]
        q2 = [-100, -60]
        description = "pick station"     # optional

    Joints not named keep their limits.

    Parameters
    ----------
    path : str or Path
    robot : RobotModel, optional
        When given, the ranges are checked against its joint limits now
        (otherwise when the region is used).

    Raises
    ------
    InputError
        Unreadable file, invalid TOML, an unknown key, a range that is not
        two numbers ``low < high`` or (with ``robot``) lies outside the
        joint limits. The message names the file and the key.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: region file not found") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: invalid TOML: {e}") from None
    ranges = []
    for key, v in data.items():
        if key in ("description", "name"):
            if not isinstance(v, str):
                raise InputError(f"{path}: key '{key}': expected a string, got {v!r}")
            continue
        if not (key.startswith("q") and key[1:].isdigit() and int(key[1:]) >= 1):
            raise InputError(
                f"{path}: unknown key '{key}' (expected joint ranges q1 = [low, high] in degrees, "
                "or description)"
            )
        ok = (
            isinstance(v, list)
            and len(v) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        )
        if not ok:
            raise InputError(f"{path}: key '{key}': expected [low, high] in degrees, got {v!r}")
        lo, hi = float(v[0]), float(v[1])
        if not lo < hi:
            raise InputError(f"{path}: key '{key}': low {lo:g} must be below high {hi:g}")
        ranges.append((int(key[1:]) - 1, math.radians(lo), math.radians(hi)))
    if not ranges:
        raise InputError(f"{path}: no joint range given (expected e.g. q1 = [-30, 30])")
    region = Region(ranges=tuple(sorted(ranges)), source=str(path))
    if robot is not None:
        region.bounds(robot)
    return region


# ---------------------------------------------------------------------------
# setup
# ---------------------------------------------------------------------------


def tracker_pose(distance_m: float = 3.0, yaw_deg: float = 30.0, *, height_m: float = 1.0,
                 bearing_deg: float = 0.0, tilt_deg: float = 0.0) -> np.ndarray:
    """A plausible pose of the robot base in a laser tracker's frame.

    The tracker head stands ``distance_m`` from the base's z axis in the
    direction ``bearing_deg`` (0: in front, along base +x), ``height_m``
    above the base's floor; its frame is turned by ``yaw_deg`` about the
    vertical (and ``tilt_deg`` about its x axis: a tracker that is not
    levelled).

    Returns
    -------
    T_tracker_base : ndarray, shape (4, 4)
        Maps base coordinates [m] to tracker coordinates.
    """
    b = math.radians(bearing_deg)
    c = np.array([distance_m * math.cos(b), distance_m * math.sin(b), height_m])
    T_base_tracker = make_T(rot_z(math.radians(yaw_deg)) @ rot_x(math.radians(tilt_deg)), c)
    return invert_T(T_base_tracker)


def _body_points(robot: RobotModel, F: np.ndarray):
    """Link mass points, joint axes and their origins from the frames ``F`` (n, dof+1, 4, 4).

    Body ``j`` (moved by joints ``1..j``) has its mass at the midpoint of the
    two frame origins it carries (for ``mdh``: frames ``j`` and ``j+1``, the
    last body at the flange; for ``dh``: frames ``j-1`` and ``j``).

    Returns
    -------
    com : (n, dof, 3), z : (n, dof, 3), o : (n, dof, 3)
    """
    P = F[:, :, :3, 3]
    if robot.convention == "mdh":
        com = np.concatenate([0.5 * (P[:, 1:-1] + P[:, 2:]), P[:, -1:]], axis=1)
        z, o = F[:, 1:, :3, 2], P[:, 1:]
    else:
        com = 0.5 * (P[:, :-1] + P[:, 1:])
        z, o = F[:, :-1, :3, 2], P[:, :-1]
    return com, z, o


def _link_lengths(robot: RobotModel) -> np.ndarray:
    """Length of each moving body (distance of its two frame origins) [m], shape (dof,)."""
    F = frames(replace(robot, T_world_base=np.eye(4)), np.zeros(robot.dof))
    P = F[0, :, :3, 3]
    if robot.convention == "mdh":
        L = np.linalg.norm(P[2:] - P[1:-1], axis=1)
        return np.concatenate([L, [0.0]])
    return np.linalg.norm(P[1:] - P[:-1], axis=1)


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


# ---------------------------------------------------------------------------
# the simulated robot
# ---------------------------------------------------------------------------


class SimulatedRobot:
    """One simulated robot instance, fixed by ``config.robot_seed``.

    Parameters
    ----------
    nominal : RobotModel
        The nominal model (robot file); its table is perturbed into the truth.
    config : SimConfig
    T_world_base : ndarray, shape (4, 4), optional
        The measurement frame: ``None`` (default) means data registered to
        the robot base (world = base, up to the base registration error) with
        the tracker at :func:`tracker_pose` of the config; a transform (e.g.
        ``tracker_pose()``) makes the world the tracker's frame, the tracker
        head at its origin.

    Attributes
    ----------
    nominal : RobotModel
    true_model : RobotModel
        The perturbed geometry incl. tool and base in the world frame (the
        best a kinematic model can do; compliance, gear errors and drift are
        on top of it).
    T_world_base : ndarray, shape (4, 4)
        The measurement frame given (identity for registered data).
    tracker_world : ndarray, shape (3,)
        Position of the tracker head in the world frame [m].
    anchor_world : ndarray, shape (3,)
        Position of the draw-wire anchor in the world frame [m].
    smr_tool : ndarray, shape (3, 3)
        ``smr_tool[j]``: SMR ``j+1`` in the tool frame [m].
    compliance : ndarray, shape (dof,)
        Joint compliance [rad/(N m)] in joint space (``dq = c * tau``).
    link_masses_kg, payload_kg
        The point-mass model.
    dT_max_K : float
        Amplitude of the thermal drift [K] (0: constant thermal state).
    """

    def __init__(self, nominal: RobotModel, config: SimConfig = SimConfig(), *, T_world_base=None):
        if not isinstance(config, SimConfig):
            raise TypeError("config must be a SimConfig")
        self.nominal = nominal
        self.config = cfg = config
        dof = nominal.dof
        self.registered = T_world_base is None
        T_wb = np.eye(4) if T_world_base is None else np.array(T_world_base, dtype=np.float64)
        if T_wb.shape != (4, 4) or not np.allclose(T_wb[:3, :3] @ T_wb[:3, :3].T, np.eye(3), atol=1e-9):
            raise ValueError("T_world_base must be a rigid 4x4 transform")
        self.T_world_base = _ro(T_wb)

        # One stream per robot instance; every draw is made whatever its
        # magnitude, so switching one term off leaves the others unchanged.
        rng = np.random.default_rng(np.random.SeedSequence([int(cfg.robot_seed), 0x51A7]))
        z_joint = rng.standard_normal((4, dof))  # alpha, a, theta, d
        z_tool = rng.standard_normal(6)
        z_base = rng.standard_normal(6)
        u_gear = rng.uniform(0.5, 1.0, (dof, 2))
        ph_gear = rng.uniform(0.0, 2 * np.pi, (dof, 2))
        ratio = rng.integers(80, 161, dof)
        u_motor = rng.uniform(0.5, 1.0, dof)
        ph_motor = rng.uniform(0.0, 2 * np.pi, dof)
        u_stiff = rng.uniform(0.8, 1.2, dof)
        z_kappa = rng.standard_normal(dof)

        mm, deg = 1e-3, math.pi / 180.0
        T_tool_err = xyz_rpy_to_T(cfg.sigma_tool_mm * mm * z_tool[:3], cfg.sigma_tool_deg * deg * z_tool[3:])
        T_base_err = xyz_rpy_to_T(cfg.sigma_base_mm * mm * z_base[:3], cfg.sigma_base_deg * deg * z_base[3:])
        T_reg_robot = nominal.T_world_base @ T_base_err  # true robot base in the registered frame
        self.true_model = replace(
            nominal,
            alpha=nominal.alpha + cfg.sigma_alpha_deg * deg * z_joint[0],
            a=nominal.a + cfg.sigma_length_mm * mm * z_joint[1],
            theta_offset=nominal.theta_offset + cfg.sigma_joint_offset_deg * deg * z_joint[2],
            d=nominal.d + cfg.sigma_length_mm * mm * z_joint[3],
            T_flange_tool=nominal.T_flange_tool @ T_tool_err,
            T_world_base=T_wb @ T_reg_robot,
            source=f"simulated truth of {nominal.name} (robot_seed={cfg.robot_seed})",
        )
        # the arm in its own base frame (gravity along -z of the registered frame)
        self._arm = replace(self.true_model, T_world_base=np.eye(4))
        self._g_robot = T_reg_robot[:3, :3].T @ np.array([0.0, 0.0, -G_MPS2])

        # gear errors
        self.gear_amp = _ro(u_gear * np.array([cfg.gear_amp_urad, cfg.gear_amp_urad / 2]) * 1e-6)
        self.gear_phase = _ro(ph_gear)
        self.motor_ratio = _ro(ratio)
        self.motor_amp = _ro(u_motor * cfg.motor_amp_urad * 1e-6)
        self.motor_phase = _ro(ph_motor)

        # point-mass model and stiffness
        lengths = _link_lengths(nominal)
        tool_len = float(np.linalg.norm(nominal.T_flange_tool[:3, 3]))
        self.size_m = float(lengths.sum() + tool_len)
        M = cfg.moving_mass_kg if cfg.moving_mass_kg is not None else _MASS_DENSITY_KG_M3 * self.size_m**3
        w = lengths + _MASS_FLOOR_FRACTION * self.size_m
        self.link_masses_kg = _ro(M * w / w.sum())
        ref_payload = _PAYLOAD_FRACTION * M
        self.payload_kg = float(cfg.payload_kg) if cfg.payload_kg is not None else ref_payload
        q_ref = self._reference_joints()
        ref_masses = (
            _MASS_DENSITY_KG_M3 * self.size_m**3 * w / w.sum() if cfg.moving_mass_kg is None else self.link_masses_kg
        )
        tau_ref = np.abs(self._gravity_torque_from(q_ref, ref_masses, ref_payload)).max(axis=0)
        # joints that carry (almost) no gravity load (a vertical first axis, a
        # tool on the last axis) get the stiffness of a joint with 5 % of the
        # largest load, not an unbounded compliance
        tau_ref = np.maximum(tau_ref, _MIN_LOAD_FRACTION * tau_ref.max())
        c = cfg.compliance_max_urad * 1e-6 * u_stiff / np.maximum(tau_ref, 1e-300)
        self.compliance = _ro(c)

        # thermal drift
        self.kappa_rad_per_K = _ro(z_kappa * cfg.thermal_offset_urad_per_K * 1e-6)
        self.dT_max_K = float(cfg.thermal_dT_max_K)
        if cfg.drift_mm is not None:
            per_K = self._drift_per_kelvin_m(q_ref)
            if per_K <= 0 and cfg.drift_mm > 0:
                raise InputError("drift_mm: this config has no thermal effect to scale (expansion and offsets are 0)")
            self.dT_max_K = float(cfg.drift_mm * 1e-3 / per_K) if cfg.drift_mm > 0 else 0.0

        # setup: tracker, anchor, SMRs
        if self.registered:
            T_tb = tracker_pose(cfg.tracker_distance_m, cfg.tracker_yaw_deg, height_m=cfg.tracker_height_m)
            self.tracker_world = _ro(invert_T(T_tb)[:3, 3])
        else:
            self.tracker_world = _ro(np.zeros(3))
        anchor_base = np.array([0.6 * self.size_m, 0.2 * self.size_m, 0.0])
        self.anchor_world = _ro(T_wb[:3, :3] @ (nominal.T_world_base[:3, :3] @ anchor_base
                                               + nominal.T_world_base[:3, 3]) + T_wb[:3, 3])
        r = cfg.smr_side_mm * mm / math.sqrt(3.0)
        s60 = math.sin(math.radians(60.0))
        self.smr_tool = _ro([[0.0, r, 0.0], [r * s60, -r / 2, 0.0], [-r * s60, -r / 2, 0.0]])

    # -- error terms ------------------------------------------------------------
    def _reference_joints(self) -> np.ndarray:
        rng = np.random.default_rng(_REF_SEED)
        return self.sample_joints(_REF_N, rng=rng)

    def _gravity_torque_from(self, q, masses, payload) -> np.ndarray:
        F = frames(self._arm, q)
        com, z, o = _body_points(self._arm, F)
        p_tool = F[:, -1, :3, :3] @ self._arm.T_flange_tool[:3, 3] + F[:, -1, :3, 3]
        f = np.asarray(masses)[:, None] * self._g_robot  # (dof, 3)
        fp = payload * self._g_robot
        # sum over the bodies joint i moves (j >= i) of (com_j - o_i) x f_j, plus the payload
        M_sum = np.cumsum(np.cross(com, f)[:, ::-1], axis=1)[:, ::-1]
        F_sum = np.cumsum(f[::-1], axis=0)[::-1]
        moment = M_sum - np.cross(o, F_sum) + np.cross(p_tool[:, None, :] - o, fp)
        return self._arm.sign * np.einsum("nij,nij->ni", z, moment)

    def gravity_torque(self, q) -> np.ndarray:
        """Gravity torques on the joints, joint space, shape (n, dof) [N m]."""
        q = check_q(self.nominal, q)
        return self._gravity_torque_from(q, self.link_masses_kg, self.payload_kg)

    def compliance_deflection(self, q) -> np.ndarray:
        """Joint deflection under gravity ``c * tau(q)``, shape (n, dof) [rad]."""
        return self.compliance * self.gravity_torque(q)

    def gear_error(self, q) -> np.ndarray:
        """Cyclic transmission error of each joint, shape (n, dof) [rad]."""
        q = check_q(self.nominal, q)
        A, ph = self.gear_amp, self.gear_phase
        return (
            A[:, 0] * np.sin(q + ph[:, 0])
            + A[:, 1] * np.sin(2.0 * q + ph[:, 1])
            + self.motor_amp * np.sin(self.motor_ratio * q + self.motor_phase)
        )

    def delta_T(self, t_s) -> np.ndarray:
        """Temperature rise above the cold state at time ``t_s`` [K] (0 without a drift scenario)."""
        t = np.asarray(t_s, dtype=np.float64)
        if self.dT_max_K == 0.0:
            return np.zeros_like(t)
        return self.dT_max_K * -np.expm1(-np.maximum(t, 0.0) / self.config.thermal_tau_s)

    def timeline(self, n: int) -> np.ndarray:
        """Default measurement times of ``n`` consecutive measurements [s]."""
        return self.config.t0_s + self.config.dt_s * np.arange(n, dtype=np.float64)

    def _times(self, n, t_s):
        if t_s is None:
            return self.timeline(n)
        t = np.broadcast_to(np.asarray(t_s, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(t) | (t == np.inf)):
            raise ValueError("t_s must be finite (or +inf for the fully warmed state)")
        return t

    def _base_tool(self, q, dT) -> np.ndarray:
        """TRUE tool poses in the robot's own base frame, (n, 4, 4)."""
        dq = self.gear_error(q) + self.compliance * self._gravity_torque_from(q, self.link_masses_kg, self.payload_kg)
        dq = dq + np.outer(dT, self.kappa_rad_per_K)
        T = fk_tool(self._arm, q + dq)
        if np.any(dT != 0.0):
            T[:, :3, 3] *= (1.0 + self.config.thermal_expansion_per_K * dT)[:, None]
        return T

    def _drift_per_kelvin_m(self, q) -> float:
        dT = np.ones(q.shape[0])
        p1 = self._base_tool(q, dT)[:, :3, 3]
        p0 = self._base_tool(q, np.zeros_like(dT))[:, :3, 3]
        return float(np.mean(np.linalg.norm(p1 - p0, axis=1)))

    # -- TRUE behaviour ---------------------------------------------------------
    def true_tool_pose(self, q, t_s=None) -> np.ndarray:
        """TRUE tool pose reached when ``q`` is commanded, world frame, noise-free.

        Parameters
        ----------
        q : array_like, shape (n, dof)
            Commanded joints [rad].
        t_s : array_like, shape (n,) or scalar, optional
            Time of each pose [s] (thermal state); default :meth:`timeline`.
            ``np.inf`` is the fully warmed state.

        Returns
        -------
        T_world_tool : ndarray, shape (n, 4, 4)
        """
        q = check_q(self.nominal, q)
        dT = self.delta_T(self._times(q.shape[0], t_s))
        return self.true_model.T_world_base @ self._base_tool(q, dT)

    def true_point(self, q, t_s=None) -> np.ndarray:
        """TRUE tool point reached, world frame, shape (n, 3) [m]."""
        return self.true_tool_pose(q, t_s)[:, :3, 3]

    def true_smr(self, q, t_s=None) -> np.ndarray:
        """TRUE SMR positions, shape (n, 3, 3) [m]; ``[k, j]`` is SMR ``j+1``."""
        T = self.true_tool_pose(q, t_s)
        return np.einsum("nab,jb->nja", T[:, :3, :3], self.smr_tool) + T[:, None, :3, 3]

    # -- measurements -------------------------------------------------------------
    def tracker_sigma(self, p_world) -> np.ndarray:
        """Per-axis tracker std at points ``p_world`` (..., 3) [m]: 15 um + 5 um/m * distance."""
        d = np.linalg.norm(np.asarray(p_world) - self.tracker_world, axis=-1)
        return (self.config.tracker_sigma_um + self.config.tracker_sigma_um_per_m * d) * 1e-6

    def measure(self, q, kind: str, *, rng: np.random.Generator, t_s=None, noise: bool = True) -> Measurements:
        """Measure the robot commanded to ``q``: TRUE behaviour plus fresh noise.

        Parameters
        ----------
        q : array_like, shape (n, dof)
            Commanded joints [rad]; recorded as the measurement's ``q``.
        kind : {"point", "pose", "smr3", "distance"}
        rng : numpy.random.Generator
            Source of the measurement noise.
        t_s : array_like, shape (n,), optional
            Measurement times [s]; default :meth:`timeline`.
        noise : bool
            False: the noise-free TRUE values (``sigma`` is then 1 um, the
            file format needs a positive value).

        Returns
        -------
        Measurements
            SI units, world frame; ``sigma`` is the per-axis std of a point
            (distance: of the length); ``t_s`` always, ``temp_c`` with a drift
            scenario.
        """
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        q = check_q(self.nominal, q).copy()
        n = q.shape[0]
        t = self._times(n, t_s)
        dT = self.delta_T(t)
        T = self.true_model.T_world_base @ self._base_tool(q, dT)
        cfg = self.config
        if noise:
            dp = rng.normal(0.0, cfg.repeatability_mm * 1e-3, (n, 3))
            dw = rng.normal(0.0, math.radians(cfg.repeatability_deg), (n, 3))
            R = matrix_from_rotvec(dw) @ T[:, :3, :3]
            p = T[:, :3, 3] + dp
        else:
            R, p = T[:, :3, :3], T[:, :3, 3]
        rep = cfg.repeatability_mm * 1e-3
        extra = dict(t_s=t, temp_c=(cfg.ambient_temp_c + dT) if self.dT_max_K else None)
        if kind == "distance":
            L = np.linalg.norm(p - self.anchor_world, axis=1)
            sig = math.hypot(cfg.wire_sigma_mm * 1e-3, rep)
            if noise:
                L = L + rng.normal(0.0, cfg.wire_sigma_mm * 1e-3, n)
            sigma = np.full(n, sig if noise else _TRUE_SIGMA_M)
            return Measurements(kind="distance", q=q, L=L, sigma=sigma, **extra)
        if kind == "smr3":
            smr = np.einsum("nab,jb->nja", R, self.smr_tool) + p[:, None, :]
            s_trk = self.tracker_sigma(smr)  # (n, 3)
            if noise:
                smr = smr + rng.standard_normal((n, 3, 3)) * s_trk[:, :, None]
            Tc = pose_from_smr3(smr[:, 0], smr[:, 1], smr[:, 2])
            sigma = np.sqrt(rep**2 + s_trk.mean(axis=1) ** 2) if noise else np.full(n, _TRUE_SIGMA_M)
            return Measurements(kind="smr3", q=q, p=Tc[:, :3, 3], R=Tc[:, :3, :3], smr=smr, sigma=sigma, **extra)
        s_trk = self.tracker_sigma(p)
        sigma = np.sqrt(rep**2 + s_trk**2) if noise else np.full(n, _TRUE_SIGMA_M)
        if noise:
            p = p + rng.standard_normal((n, 3)) * s_trk[:, None]
        if kind == "point":
            return Measurements(kind="point", q=q, p=p, sigma=sigma, **extra)
        if noise:
            R = matrix_from_rotvec(rng.normal(0.0, math.radians(cfg.probe_sigma_deg), (n, 3))) @ R
        return Measurements(kind="pose", q=q, p=p, R=R, sigma=sigma, **extra)

    # -- workspace sampling ---------------------------------------------------------
    def admissible(self, q) -> np.ndarray:
        """Which configurations are usable, shape (n,) bool.

        Within the joint limits, the tool point above ``min_tool_z_mm`` of the
        base (the floor), and the first and last of the three wrist axes at
        least ``wrist_margin_deg`` from parallel (away from the wrist
        singularity). Uses the nominal geometry.
        """
        q = check_q(self.nominal, q)
        arm = replace(self.nominal, T_world_base=np.eye(4))
        F = frames(arm, q)
        p = F[:, -1, :3, :3] @ arm.T_flange_tool[:3, 3] + F[:, -1, :3, 3]
        ok = self.nominal.within_limits(q) & (p[:, 2] > self.config.min_tool_z_mm * 1e-3)
        dof = self.nominal.dof
        if dof >= 3:
            _, z, _ = _body_points(arm, F)
            c = np.abs(np.einsum("ni,ni->n", z[:, dof - 3], z[:, dof - 1]))
            ok &= c < math.cos(math.radians(self.config.wrist_margin_deg))
        return ok

    def sample_joints(self, n: int, *, rng: np.random.Generator, region=None) -> np.ndarray:
        """Uniform random configurations over the workspace or a joint-space region.

        Parameters
        ----------
        n : int
        rng : numpy.random.Generator
        region : Region or array_like of shape (dof, 2) [rad], optional
            Default: the joint limits (the whole workspace).

        Returns
        -------
        q : ndarray, shape (n, dof) [rad]
            Each admissible (see :meth:`admissible`).

        Raises
        ------
        InputError
            The region has (almost) no admissible configurations.
        """
        n = int(n)
        if n < 0:
            raise ValueError("n must be >= 0")
        dof = self.nominal.dof
        if region is None:
            b = np.array(self.nominal.limits)
            where = "the joint limits"
        elif isinstance(region, Region):
            b = region.bounds(self.nominal)
            where = region.source
        else:
            b = np.asarray(region, dtype=np.float64)
            if b.shape != (dof, 2) or not np.all(b[:, 0] <= b[:, 1]):
                raise ValueError(f"region must be a Region or bounds of shape ({dof}, 2)")
            where = "the region"
        out, got, tried = [], 0, 0
        while got < n:
            m = max(64, 2 * (n - got))
            cand = b[:, 0] + rng.random((m, dof)) * (b[:, 1] - b[:, 0])
            tried += m
            keep = cand[self.admissible(cand)][: n - got]
            out.append(keep)
            got += keep.shape[0]
            if got < n and tried > 200 * max(n, 50) and got < 0.005 * tried:
                raise InputError(
                    f"{where}: fewer than 0.5 % of its configurations keep the tool above the floor "
                    "and away from the wrist singularity; choose a larger region"
                )
        return np.concatenate(out, axis=0) if out else np.zeros((0, dof))

    # -- truth ----------------------------------------------------------------------
    def truth_dict(self) -> dict:
        """The simulated truth, JSON-serialisable (SI units: m, rad, s, kg).

        ``true_vector`` / ``nominal_vector`` / ``delta`` follow ``param_names``
        (the base is ``true_model.T_world_base``, the robot base in the
        measurement frame incl. its registration error).
        """
        nom_v = self.nominal.to_vector()
        true_v = self.true_model.to_vector()
        tb_x, tb_r = T_to_xyz_rpy(self.true_model.T_world_base)
        return {
            "robot": self.nominal.name,
            "robot_sha256": self.nominal.sha256(),
            "robot_seed": int(self.config.robot_seed),
            "units": "SI: m, rad, s, kg, N m",
            "param_names": self.nominal.param_names(),
            "true_vector": true_v.tolist(),
            "nominal_vector": nom_v.tolist(),
            "delta": (true_v - nom_v).tolist(),
            "frame": "base" if self.registered else "tracker",
            "T_world_base_frame": self.T_world_base.tolist(),
            "T_world_base_true": self.true_model.T_world_base.tolist(),
            "T_world_base_true_xyz_rpy": tb_x.tolist() + tb_r.tolist(),
            "tracker_world_m": self.tracker_world.tolist(),
            "anchor_world_m": self.anchor_world.tolist(),
            "smr_tool_m": self.smr_tool.tolist(),
            "compliance": {
                "c_rad_per_Nm": self.compliance.tolist(),
                "link_masses_kg": self.link_masses_kg.tolist(),
                "payload_kg": self.payload_kg,
                "gravity_robot_mps2": self._g_robot.tolist(),
            },
            "gear": {
                "amp_rad": self.gear_amp.tolist(),
                "phase_rad": self.gear_phase.tolist(),
                "motor_ratio": [int(x) for x in self.motor_ratio],
                "motor_amp_rad": self.motor_amp.tolist(),
                "motor_phase_rad": self.motor_phase.tolist(),
            },
            "thermal": {
                "dT_max_K": self.dT_max_K,
                "tau_s": self.config.thermal_tau_s,
                "expansion_per_K": self.config.thermal_expansion_per_K,
                "kappa_rad_per_K": self.kappa_rad_per_K.tolist(),
            },
            "config": asdict(self.config),
        }


# ---------------------------------------------------------------------------
# the unmodelled floor
# ---------------------------------------------------------------------------


def _pose_residual(T_meas, T_model, w_rot_m):
    dp = T_meas[:, :3, 3] - T_model[:, :3, 3]
    dw = rotvec_from_matrix(T_meas[:, :3, :3] @ np.swapaxes(T_model[:, :3, :3], 1, 2))
    return np.concatenate([dp, w_rot_m * dw], axis=1)


def fit_geometry(robot: RobotModel, q, T_world_tool, *, iterations: int = 8, rcond: float = 1e-9,
                 w_rot_m: float = 1.0) -> tuple[RobotModel, dict]:
    """Gauss-Newton fit of every geometric parameter to tool poses (for the floor estimate only).

    ``lstsq`` with ``rcond`` truncation drops the parameter combinations
    the data cannot identify. Rotation residuals are weighted by
    ``w_rot_m`` [m/rad].

    Returns
    -------
    model : RobotModel
    info : dict
        ``rank``, ``iterations``, ``rms_m`` of the final position residual.
    """
    q = check_q(robot, q)
    model = robot
    v = model.to_vector()
    rank = 0
    it = 0
    cost_prev = np.inf
    for it in range(1, iterations + 1):
        F = frames(model, q)
        T = F[:, -1] @ model.T_flange_tool
        r = _pose_residual(T_world_tool, T, w_rot_m)
        cost = float(np.sum(r**2))
        if cost_prev - cost <= 1e-9 * cost:  # converged: the last step gained nothing
            break
        cost_prev = cost
        J = identification_jacobian(model, q, F=F).copy()
        J[:, 3:] *= w_rot_m
        dv, _, rank, _ = np.linalg.lstsq(J.reshape(-1, J.shape[2]), r.ravel(), rcond=rcond)
        v = v + dv
        model = model.with_vector(v)
    res = T_world_tool[:, :3, 3] - fk_point(model, q)
    return model, {"rank": int(rank), "iterations": it, "rms_m": float(np.sqrt(np.mean(np.sum(res**2, 1))))}


def estimate_floor(robot, config: SimConfig = SimConfig(), *, n_fit: int = 300, n_test: int = 1000,
                   rng: np.random.Generator, region=None) -> dict:
    """Estimate the unmodelled floor: what no kinematic model removes.

    Fits every geometric parameter (DH table, base, tool) by Gauss-Newton
    to ``n_fit`` noise-free TRUE tool poses over the workspace (or
    ``region``), then evaluates the fitted model on ``n_test`` other
    configurations.

    Parameters
    ----------
    robot : RobotModel or SimulatedRobot
        The nominal robot (a :class:`SimulatedRobot` is used as it is).
    config : SimConfig
        Used when ``robot`` is a RobotModel.
    n_fit, n_test : int
    rng : numpy.random.Generator

    Returns
    -------
    dict
        ``nominal``: error of the nominal model; ``floor``: held-out error
        of the fitted geometry against the TRUE points (the systematic
        floor); ``floor_measured``: against measured points (floor plus
        measurement noise, what a tracker would show); ``noise``: the
        measurement noise alone; ``nongeometric``: TRUE vs the true
        geometry (compliance + gear errors before any absorption); each
        ``{"n", "mean_mm", "rms_mm", "max_mm"}``; plus ``fit`` (rank,
        iterations, rms).
    """
    sim = robot if isinstance(robot, SimulatedRobot) else SimulatedRobot(robot, config)
    q_fit = sim.sample_joints(n_fit, rng=rng, region=region)
    q_test = sim.sample_joints(n_test, rng=rng, region=region)
    model, info = fit_geometry(sim.nominal, q_fit, sim.true_tool_pose(q_fit))
    p_true = sim.true_point(q_test)
    p_meas = sim.measure(q_test, "point", rng=rng).p

    def dist(a, b):
        return np.linalg.norm(a - b, axis=1)

    return {
        "robot": sim.nominal.name,
        "robot_seed": int(sim.config.robot_seed),
        "n_fit": int(n_fit),
        "n_test": int(n_test),
        "nominal": error_stats(dist(p_true, fk_point(sim.nominal, q_test))),
        "nongeometric": error_stats(dist(p_true, fk_point(sim.true_model, q_test))),
        "floor": error_stats(dist(p_true, fk_point(model, q_test))),
        "floor_measured": error_stats(dist(p_meas, fk_point(model, q_test))),
        "noise": error_stats(dist(p_meas, p_true)),
        "fit": info,
    }
