"""The daemon's TOML configuration (``edgecomp run --config C.toml``), parsed once.

:func:`load_config` reads the file with :mod:`tomllib` and returns a frozen
:class:`DaemonConfig`; every wrong or missing value raises
:class:`ConfigError` (an :class:`~runtime.errors.InputError`, so the command
line exits with status 2) whose message names the file and the key, e.g.
``/etc/edgecomp/edgecomp.toml: safety.max_correction_mm: expected a positive
number [mm], got -1``. Unknown keys are errors too (a misspelt limit must not
be silently ignored). The reference of every key is ``docs/daemon.md``; an
annotated example is ``deploy/edgecomp.toml``.

Units: the file uses degrees, millimetres and seconds (the names say which);
the dataclasses here keep the file's numbers, and
:meth:`runtime.safety.SafetyLimits.from_config` converts them to radians
and metres.

Layout::

    robot = "kuka-kr300-r2500"      # built-in robot name or robot file
    model = "model.onnx"            # compensator (relative paths: to this file)
    [source]  kind = "can" | "modbus", then that transport's keys
    [sink]    kind = "can" | "modbus"; without transport keys it shares the source's
    [cycle]   period_s, deadline_s, input_timeout_s
    [safety]  on_fault, max_correction_deg, max_correction_mm, max_slew_deg, ...
    [ik]      seed_deg, max_iter, tol_mm, tol_deg   (Cartesian targets)
    [imu]     enabled, model (IMU estimator), [imu.trim] (DriftTrimConfig), [imu.monitor] threshold_mm
    [status]  host, port (Prometheus text endpoint), can_period_s
    [log]     level
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from drivers.can_bus import CanBusConfig
from drivers.can_protocol import MsgKind
from drivers.errors import DriverConfigError
from drivers.modbus_server import ModbusServerConfig

from .errors import InputError
from .imu import DriftTrimConfig
from .robot import RobotModel, load_robot

__all__ = [
    "ConfigError",
    "OnFault",
    "CanEndpoint",
    "ModbusEndpoint",
    "CycleConfig",
    "SafetyConfig",
    "IkConfig",
    "ImuConfig",
    "StatusConfig",
    "LogConfig",
    "DaemonConfig",
    "load_config",
    "parse_config",
    "ON_FAULT_DEFAULT",
]


class ConfigError(InputError):
    """A daemon configuration that cannot be used; the message names file and key."""


class OnFault:
    """Values of ``safety.on_fault`` (see :mod:`runtime.safety`)."""

    PASSTHROUGH = "passthrough"
    HOLD = "hold"
    STOP = "stop"
    ALL = ("passthrough", "hold", "stop")


#: The default reaction to a model fault; the reason is in runtime.safety and docs/daemon.md.
ON_FAULT_DEFAULT = OnFault.PASSTHROUGH

_TARGET_KINDS = {"joint": MsgKind.TARGET_JOINT, "cartesian": MsgKind.TARGET_CARTESIAN}
_LOG_LEVELS = ("debug", "info", "warning", "error")


# ------------------------------------------------------------------ sections


@dataclass(frozen=True)
class CanEndpoint:
    """A CAN bus endpoint (source of targets or sink of commands).

    Attributes
    ----------
    bus : CanBusConfig or None
        How to open the bus; ``None`` for a sink that shares the source's bus.
    targets : tuple of MsgKind
        Target messages accepted (source only): joint and/or Cartesian.
    assembly_timeout_s : float
        Multi-frame set timeout of the receiver [s].
    max_counter_delta : int
        Largest rolling-counter step taken (1 lost frame per ID with 2).
    resync_after_s : float
        Silence per ID after which any counter is taken (sender restart) [s].
    send_timeout_s : float
        Send timeout of a command frame [s]; 0 never waits (a full transmit
        queue drops the frame, counted).
    """

    bus: CanBusConfig | None
    targets: tuple = (MsgKind.TARGET_JOINT, MsgKind.TARGET_CARTESIAN)
    assembly_timeout_s: float = 0.010
    max_counter_delta: int = 2
    resync_after_s: float = 0.5
    send_timeout_s: float = 0.0
    kind: str = "can"

    @property
    def shared(self) -> bool:
        return self.bus is None


@dataclass(frozen=True)
class ModbusEndpoint:
    """A Modbus TCP server endpoint; ``server`` is ``None`` when the sink
    shares the source's server."""

    server: ModbusServerConfig | None
    kind: str = "modbus"

    @property
    def shared(self) -> bool:
        return self.server is None


@dataclass(frozen=True)
class CycleConfig:
    """Timing of the control cycle.

    Attributes
    ----------
    period_s : float
        Expected target period of the planner [s] (4 ms for ABB EGM / KUKA
        RSI, 2 ms for UR RTDE); the slew limit is per target, i.e. per period.
    deadline_s : float
        A command must leave within this time of its target's arrival [s].
        A target older than this when its turn comes is dropped (``STALE``);
        a command whose computation ends past it is a ``DEADLINE_MISS`` fault.
    input_timeout_s : float
        No target for this long after the last one raises ``INPUT_TIMEOUT``
        (status only: the planner may simply have stopped) [s].
    """

    period_s: float = 0.004
    deadline_s: float = 0.002
    input_timeout_s: float = 0.5


@dataclass(frozen=True)
class SafetyConfig:
    """The safety envelope, in the file's units (deg, mm).

    Attributes
    ----------
    on_fault : str
        ``passthrough`` (default), ``hold`` or ``stop``.
    max_correction_deg : tuple of float, shape (dof,)
        Largest correction ``|q_cmd - q_target|`` per joint [deg].
    max_correction_mm : float
        Largest TCP displacement of the correction [mm].
    max_slew_deg : tuple of float, shape (dof,)
        Largest change of the correction from one command to the next [deg].
    limit_margin_deg : float
        Commands keep this far inside the joint limits [deg].
    limits_deg : tuple of (lo, hi) or None
        Joint limits [deg]; default the robot file's. Must lie within them.
    recover_after_cycles : int
        Passthrough only: good model outputs in a row after which the
        correction ramps back in (0: never, passthrough latches).
    ramp_in : bool
        Start from zero correction and ramp it in at the slew limit (true), or
        apply the first correction at once (false; replay comparisons).
    """

    on_fault: str = ON_FAULT_DEFAULT
    max_correction_deg: tuple = ()
    max_correction_mm: float = 10.0
    max_slew_deg: tuple = ()
    limit_margin_deg: float = 0.0
    limits_deg: tuple | None = None
    recover_after_cycles: int = 50
    ramp_in: bool = True


@dataclass(frozen=True)
class IkConfig:
    """Nominal inverse kinematics for Cartesian targets.

    Attributes
    ----------
    seed_deg : tuple of float or None
        Seed of the first Cartesian target (it fixes the branch); later ones
        are seeded with the last command. Default: zeros clipped to the limits.
    max_iter : int
    tol_mm, tol_deg : float
        Convergence tolerances; a target not reached within them on the
        seed's branch is dropped (``OUT_OF_RANGE``).
    """

    seed_deg: tuple | None = None
    max_iter: int = 50
    tol_mm: float = 1e-5
    tol_deg: float = 1e-6


@dataclass(frozen=True)
class ImuConfig:
    """The IMU monitor and drift trim (docs/imu.md, docs/daemon.md).

    Attributes
    ----------
    enabled : bool
        Route the IMU frames (IDs 0x130-0x13F on the source bus) to the
        estimator, run the monitor and the drift trim. False (default): the
        IMU frames are ``UNKNOWN_ID`` like any other foreign frame.
    model_path : Path or None
        The IMU estimator file (``.json`` or ``.onnx``); required when enabled.
    trim : DriftTrimConfig
        ``[imu.trim]``; the trim is applied only with ``imu.trim.enabled``
        (the monitor runs whenever ``imu.enabled``). ``[imu.monitor]
        threshold_mm`` is stored as ``trim.monitor_threshold_mm``.
    """

    enabled: bool = False
    model_path: Path | None = None
    trim: DriftTrimConfig = field(default_factory=DriftTrimConfig)


@dataclass(frozen=True)
class StatusConfig:
    """Where counters are published.

    Attributes
    ----------
    host, port : str, int
        Prometheus text endpoint ``http://host:port/metrics`` (``edgecomp
        status`` reads it). Port 0 picks a free port; ``enabled = false``
        switches it off.
    can_period_s : float
        Period of the status summary frame on the CAN sink (the counter
        pages are spread in between) [s].
    """

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 9750
    can_period_s: float = 0.1


@dataclass(frozen=True)
class LogConfig:
    level: str = "info"


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``edgecomp run`` / ``edgecomp replay`` need, validated.

    Attributes
    ----------
    path : Path
        The config file (``<dict>`` for :func:`parse_config` without a file).
    robot : RobotModel
    robot_spec : str
        The ``robot`` value as written.
    model_path : Path
    source, sink : CanEndpoint or ModbusEndpoint
    cycle, safety, ik, imu, status, log : the sections.
    """

    path: Path
    robot: RobotModel
    robot_spec: str
    model_path: Path
    source: Any
    sink: Any
    cycle: CycleConfig = field(default_factory=CycleConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    ik: IkConfig = field(default_factory=IkConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    log: LogConfig = field(default_factory=LogConfig)

    @property
    def dof(self) -> int:
        return self.robot.dof


# ------------------------------------------------------------------ parsing helpers


class _Ctx:
    def __init__(self, where: str):
        self.where = where

    def fail(self, key: str, msg: str):
        raise ConfigError(f"{self.where}: {key}: {msg}")

    def table(self, data: Mapping, key: str, known: set[str], *, required: bool = False) -> dict:
        if key not in data:
            if required:
                self.fail(key, "required table missing")
            return {}
        t = data[key]
        if not isinstance(t, Mapping):
            self.fail(key, f"expected a table, got {t!r}")
        self.known(t, known, key)
        return dict(t)

    def known(self, t: Mapping, known: set[str], prefix: str) -> None:
        unknown = sorted(set(t) - known)
        if unknown:
            self.fail(f"{prefix}.{unknown[0]}" if prefix else unknown[0],
                      "unknown key; known keys: " + ", ".join(sorted(known)))

    def number(self, t: Mapping, key: str, prefix: str, default, *, positive=False,
               nonnegative=False, what="a number"):
        if key not in t:
            return default
        v = t[key]
        full = f"{prefix}.{key}"
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(full, f"expected {what}, got {v!r}")
        if positive and v <= 0:
            self.fail(full, f"expected a positive number ({what}), got {v!r}")
        if nonnegative and v < 0:
            self.fail(full, f"expected a number >= 0 ({what}), got {v!r}")
        return float(v)

    def integer(self, t: Mapping, key: str, prefix: str, default, lo: int, hi: int):
        if key not in t:
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            self.fail(f"{prefix}.{key}", f"expected an integer {lo}..{hi}, got {v!r}")
        return int(v)

    def boolean(self, t: Mapping, key: str, prefix: str, default: bool) -> bool:
        if key not in t:
            return default
        v = t[key]
        if not isinstance(v, bool):
            self.fail(f"{prefix}.{key}", f"expected true or false, got {v!r}")
        return v

    def string(self, t: Mapping, key: str, prefix: str, default, choices=None):
        if key not in t:
            return default
        v = t[key]
        full = f"{prefix}.{key}" if prefix else key
        if not isinstance(v, str) or not v:
            self.fail(full, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(full, f"expected one of {', '.join(repr(c) for c in choices)}, got {v!r}")
        return v

    def per_joint(self, t: Mapping, key: str, prefix: str, default: float, dof: int, what: str,
                  *, positive=True) -> tuple:
        """A scalar (same for every joint) or a list of ``dof`` numbers."""
        full = f"{prefix}.{key}"
        v = t.get(key, default)
        vals = v if isinstance(v, list) else [v] * dof
        if len(vals) != dof:
            self.fail(full, f"expected one number or a list of {dof} ({what}), got {len(vals)} values")
        out = []
        for i, x in enumerate(vals):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) \
                    or (x <= 0 if positive else x < 0):
                sub = f"{full}[{i}]" if isinstance(v, list) else full
                self.fail(sub, f"expected a positive number ({what}), got {x!r}")
            out.append(float(x))
        return tuple(out)


# ------------------------------------------------------------------ sections


_CAN_PROTOCOL_KEYS = {"kind", "targets", "assembly_timeout_s", "max_counter_delta", "resync_after_s",
                      "send_timeout_s"}
_CAN_BUS_KEYS = {"interface", "channel", "bitrate", "receive_own_messages", "filters", "rx_queue_size",
                 "reconnect_initial_s", "reconnect_max_s", "health_period_s", "notifier_timeout_s",
                 "options", "sleep_after_open", "tty_baudrate", "fd", "data_bitrate"}
_MODBUS_KEYS = {"host", "port", "device_id", "target_queue_size"}


def _can_endpoint(ctx: _Ctx, t: dict, name: str, *, is_source: bool, share_ok: bool) -> CanEndpoint:
    ctx.known(t, _CAN_PROTOCOL_KEYS | _CAN_BUS_KEYS, name)
    bus_map = {k: v for k, v in t.items() if k in _CAN_BUS_KEYS}
    if not bus_map:
        if not share_ok:
            ctx.fail(f"{name}.interface", "required (e.g. \"socketcan\")")
        bus = None
    else:
        try:
            bus = CanBusConfig.from_mapping(bus_map, section=name)
        except DriverConfigError as exc:
            raise ConfigError(f"{ctx.where}: {exc}") from None
    targets = (MsgKind.TARGET_JOINT, MsgKind.TARGET_CARTESIAN)
    if "targets" in t:
        if not is_source:
            ctx.fail(f"{name}.targets", "only the source takes targets")
        v = t["targets"]
        if not isinstance(v, list) or not v or any(x not in _TARGET_KINDS for x in v):
            ctx.fail(f"{name}.targets", f"expected a non-empty list of \"joint\", \"cartesian\", got {v!r}")
        targets = tuple(_TARGET_KINDS[x] for x in dict.fromkeys(v))
    return CanEndpoint(
        bus=bus,
        targets=targets,
        assembly_timeout_s=ctx.number(t, "assembly_timeout_s", name, 0.010, positive=True, what="seconds"),
        max_counter_delta=ctx.integer(t, "max_counter_delta", name, 2, 1, 14),
        resync_after_s=ctx.number(t, "resync_after_s", name, 0.5, positive=True, what="seconds"),
        send_timeout_s=ctx.number(t, "send_timeout_s", name, 0.0, nonnegative=True, what="seconds"),
    )


def _modbus_endpoint(ctx: _Ctx, t: dict, name: str, dof: int, *, share_ok: bool) -> ModbusEndpoint:
    ctx.known(t, _MODBUS_KEYS | {"kind"}, name)
    m = {k: v for k, v in t.items() if k in _MODBUS_KEYS}
    if not m and share_ok:
        return ModbusEndpoint(server=None)
    m["dof"] = dof
    try:
        return ModbusEndpoint(server=ModbusServerConfig.from_mapping(m, section=name))
    except DriverConfigError as exc:
        raise ConfigError(f"{ctx.where}: {exc}") from None


def _endpoint(ctx: _Ctx, data: Mapping, name: str, dof: int, source=None):
    if name not in data:
        if source is None:
            ctx.fail(name, "required table missing (kind = \"can\" or \"modbus\")")
        # the sink defaults to the source's transport
        return CanEndpoint(bus=None) if source.kind == "can" else ModbusEndpoint(server=None)
    t = data[name]
    if not isinstance(t, Mapping):
        ctx.fail(name, f"expected a table, got {t!r}")
    t = dict(t)
    if "kind" not in t:
        ctx.fail(f"{name}.kind", "required: \"can\" or \"modbus\"")
    kind = ctx.string(t, "kind", name, None, choices=("can", "modbus"))
    share_ok = source is not None and source.kind == kind
    if kind == "can":
        return _can_endpoint(ctx, t, name, is_source=source is None, share_ok=share_ok)
    return _modbus_endpoint(ctx, t, name, dof, share_ok=share_ok)


def _safety(ctx: _Ctx, data: Mapping, robot: RobotModel) -> SafetyConfig:
    known = {"on_fault", "max_correction_deg", "max_correction_mm", "max_slew_deg", "limit_margin_deg",
             "limits_deg", "recover_after_cycles", "ramp_in"}
    t = ctx.table(data, "safety", known)
    dof = robot.dof
    limits = None
    if "limits_deg" in t:
        v = t["limits_deg"]
        if not isinstance(v, list) or len(v) != dof:
            ctx.fail("safety.limits_deg", f"expected a list of {dof} [lo, hi] pairs [deg], got {v!r}")
        rob = [(math.degrees(lo), math.degrees(hi)) for lo, hi in robot.limits]
        pairs = []
        for i, pair in enumerate(v):
            if (not isinstance(pair, list) or len(pair) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                           for x in pair) or not pair[0] < pair[1]):
                ctx.fail(f"safety.limits_deg[{i}]", f"expected [lo, hi] with lo < hi [deg], got {pair!r}")
            lo, hi = float(pair[0]), float(pair[1])
            if lo < rob[i][0] - 1e-9 or hi > rob[i][1] + 1e-9:
                ctx.fail(f"safety.limits_deg[{i}]",
                         f"[{lo:g}, {hi:g}] deg reaches outside the robot's limits "
                         f"[{rob[i][0]:g}, {rob[i][1]:g}] deg; it may only narrow them")
            pairs.append((lo, hi))
        limits = tuple(pairs)
    margin = ctx.number(t, "limit_margin_deg", "safety", 0.0, nonnegative=True, what="degrees")
    lim_deg = limits or tuple((math.degrees(lo), math.degrees(hi)) for lo, hi in robot.limits)
    for i, (lo, hi) in enumerate(lim_deg):
        if hi - lo <= 2 * margin:
            ctx.fail("safety.limit_margin_deg", f"{margin:g} deg leaves no range for joint {i + 1}")
    return SafetyConfig(
        on_fault=ctx.string(t, "on_fault", "safety", ON_FAULT_DEFAULT, choices=OnFault.ALL),
        max_correction_deg=ctx.per_joint(t, "max_correction_deg", "safety", 0.5, dof, "degrees"),
        max_correction_mm=ctx.number(t, "max_correction_mm", "safety", 10.0, positive=True, what="[mm]"),
        max_slew_deg=ctx.per_joint(t, "max_slew_deg", "safety", 0.01, dof, "degrees per command"),
        limit_margin_deg=margin,
        limits_deg=limits,
        recover_after_cycles=ctx.integer(t, "recover_after_cycles", "safety", 50, 0, 10_000_000),
        ramp_in=ctx.boolean(t, "ramp_in", "safety", True),
    )


def _ik(ctx: _Ctx, data: Mapping, robot: RobotModel) -> IkConfig:
    t = ctx.table(data, "ik", {"seed_deg", "max_iter", "tol_mm", "tol_deg"})
    seed = None
    if "seed_deg" in t:
        v = t["seed_deg"]
        if (not isinstance(v, list) or len(v) != robot.dof
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)):
            ctx.fail("ik.seed_deg", f"expected a list of {robot.dof} numbers [deg], got {v!r}")
        seed = tuple(float(x) for x in v)
        for i, (x, (lo, hi)) in enumerate(zip(seed, robot.limits)):
            r = math.radians(x)
            if r < lo - 1e-12 or r > hi + 1e-12:
                ctx.fail(f"ik.seed_deg[{i}]", f"{x:g} deg is outside the joint limits "
                         f"[{math.degrees(lo):g}, {math.degrees(hi):g}] deg")
    return IkConfig(
        seed_deg=seed,
        max_iter=ctx.integer(t, "max_iter", "ik", 50, 1, 10_000),
        tol_mm=ctx.number(t, "tol_mm", "ik", 1e-5, positive=True, what="[mm]"),
        tol_deg=ctx.number(t, "tol_deg", "ik", 1e-6, positive=True, what="[deg]"),
    )


def _imu(ctx: _Ctx, data: Mapping, base: Path, source) -> ImuConfig:
    t = ctx.table(data, "imu", {"enabled", "model", "trim", "monitor"})
    enabled = ctx.boolean(t, "enabled", "imu", False)
    if enabled and not isinstance(source, CanEndpoint):
        ctx.fail("imu.enabled", "needs a CAN source (the IMU frames come on the source bus)")
    model = ctx.string(t, "model", "imu", None)
    if enabled and model is None:
        ctx.fail("imu.model", "required when imu.enabled = true: path of the IMU estimator (.json or .onnx)")
    trim_t = t.get("trim", {})
    if not isinstance(trim_t, Mapping):
        ctx.fail("imu.trim", f"expected a table, got {trim_t!r}")
    trim_t = dict(trim_t)
    mon = t.get("monitor", {})
    if not isinstance(mon, Mapping):
        ctx.fail("imu.monitor", f"expected a table, got {mon!r}")
    ctx.known(mon, {"threshold_mm"}, "imu.monitor")
    try:
        trim = DriftTrimConfig.from_mapping(trim_t, where="imu.trim")
    except InputError as exc:
        raise ConfigError(f"{ctx.where}: {exc}") from None
    if "threshold_mm" in mon:
        if "monitor_threshold_mm" in trim_t:
            ctx.fail("imu.monitor.threshold_mm", "also given as imu.trim.monitor_threshold_mm; give one")
        thr = ctx.number(mon, "threshold_mm", "imu.monitor", None, nonnegative=True, what="[mm]")
        trim = dataclasses.replace(trim, monitor_threshold_mm=thr)
    return ImuConfig(enabled=enabled, model_path=_resolve(base, model) if model is not None else None, trim=trim)


def _status(ctx: _Ctx, data: Mapping) -> StatusConfig:
    t = ctx.table(data, "status", {"enabled", "host", "port", "can_period_s"})
    host = ctx.string(t, "host", "status", "127.0.0.1")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if host != "localhost":
            ctx.fail("status.host", f"expected an IP address (e.g. \"127.0.0.1\"), got {host!r}")
    return StatusConfig(
        enabled=ctx.boolean(t, "enabled", "status", True),
        host=host,
        port=ctx.integer(t, "port", "status", 9750, 0, 65535),
        can_period_s=ctx.number(t, "can_period_s", "status", 0.1, positive=True, what="seconds"),
    )


def _cycle(ctx: _Ctx, data: Mapping) -> CycleConfig:
    t = ctx.table(data, "cycle", {"period_s", "deadline_s", "input_timeout_s"})
    c = CycleConfig(
        period_s=ctx.number(t, "period_s", "cycle", 0.004, positive=True, what="seconds"),
        deadline_s=ctx.number(t, "deadline_s", "cycle", 0.002, positive=True, what="seconds"),
        input_timeout_s=ctx.number(t, "input_timeout_s", "cycle", 0.5, positive=True, what="seconds"),
    )
    if c.input_timeout_s < c.period_s:
        ctx.fail("cycle.input_timeout_s", f"must be at least cycle.period_s ({c.period_s:g} s)")
    return c


def _resolve(base_dir: Path, p: str) -> Path:
    path = Path(p).expanduser()
    return path if path.is_absolute() else (base_dir / path)


def parse_config(data: Mapping, *, path: str | Path = "<config>", base_dir: str | Path | None = None
                 ) -> DaemonConfig:
    """Validate a parsed TOML document.

    Parameters
    ----------
    data : mapping
        The document (``tomllib.load`` result).
    path : str or Path
        Named in error messages.
    base_dir : str or Path, optional
        Relative ``robot`` / ``model`` paths are taken from here (default:
        the directory of ``path``, or the working directory).

    Raises
    ------
    ConfigError
    """
    ctx = _Ctx(str(path))
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a TOML document")
    top = {"robot", "model", "source", "sink", "cycle", "safety", "ik", "imu", "status", "log"}
    ctx.known(data, top, "")
    base = Path(base_dir) if base_dir is not None else (
        Path(path).parent if str(path) != "<config>" else Path.cwd())

    robot_spec = ctx.string(data, "robot", "", None)
    if robot_spec is None:
        ctx.fail("robot", "required: a built-in robot name (see 'edgecomp robots') or a robot file")
    cand = _resolve(base, robot_spec)
    try:
        robot = load_robot(cand if cand.exists() else robot_spec)
    except InputError as exc:
        raise ConfigError(f"{path}: robot: {exc}") from None

    model = ctx.string(data, "model", "", None)
    if model is None:
        ctx.fail("model", "required: path of the compensator model (.onnx)")
    model_path = _resolve(base, model)

    source = _endpoint(ctx, data, "source", robot.dof)
    sink = _endpoint(ctx, data, "sink", robot.dof, source=source)
    if isinstance(source, CanEndpoint) and isinstance(sink, CanEndpoint) and sink.bus is not None \
            and source.bus is not None and sink.bus.interface == source.bus.interface \
            and sink.bus.channel == source.bus.channel and source.bus.interface != "virtual":
        ctx.fail("sink.channel", "is the source's bus: leave out the sink's bus keys to share it")

    log = ctx.table(data, "log", {"level"})
    return DaemonConfig(
        path=Path(path),
        robot=robot,
        robot_spec=robot_spec,
        model_path=model_path,
        source=source,
        sink=sink,
        cycle=_cycle(ctx, data),
        safety=_safety(ctx, data, robot),
        ik=_ik(ctx, data, robot),
        imu=_imu(ctx, data, base, source),
        status=_status(ctx, data),
        log=LogConfig(level=ctx.string(log, "level", "log", "info", choices=_LOG_LEVELS)),
    )


def load_config(path: str | Path, *, overrides: Mapping | None = None) -> DaemonConfig:
    """Read and validate a daemon config file.

    Parameters
    ----------
    path : str or Path
    overrides : mapping, optional
        Tables merged over the file's (one level deep), e.g.
        ``{"safety": {"ramp_in": False}}``; for tests and tools.

    Raises
    ------
    ConfigError
        Unreadable file, invalid TOML (with line and column), or a bad key.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ConfigError(f"{path}: line {line}: not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    if overrides:
        for k, v in overrides.items():
            if isinstance(v, Mapping) and isinstance(data.get(k), Mapping):
                data[k] = {**data[k], **v}
            else:
                data[k] = v
    return parse_config(data, path=path)
