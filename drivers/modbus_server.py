"""Modbus TCP server: atomic targets in, corrected command and status out.

A PLC (or ``mbpoll``) writes a target into the writable block and then
changes the commit register; only then is the target taken, as one value
(a target is never half old, half new). The application gets committed
targets from :meth:`ModbusTargetServer.get_target` (a bounded queue, oldest
dropped when full) or an ``on_target`` callback, and publishes its outputs
with :meth:`ModbusTargetServer.publish`. The register map is in
``docs/modbus-map.md``; its constants are below.

All addresses are PDU addresses (0-based, what goes on the wire); mbpoll
takes them with ``-0``, or +1 without it. Holding registers (FC 3, 6, 16,
22, 23) and input registers (FC 4) are one address space. 32-bit values are
big-endian words, big-endian bytes ("ABCD", ``mbpoll -B``): the register at
the lower address holds the high half.

The server runs pymodbus 3.16's ``ModbusTcpServer`` on a ``SimDevice`` in
its own thread with its own asyncio loop. Any access outside the two blocks,
a write into the output block, and coil / discrete-input function codes get a
Modbus exception response (ILLEGAL_DATA_ADDRESS, ILLEGAL_FUNCTION).
"""

from __future__ import annotations

import asyncio
import ipaddress
import math
import queue
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from .errors import DriverConfigError, EncodeError, TransportError
from .messages import CartesianTarget, DropReason, FaultCode, JointTarget, State

__all__ = [
    "ModbusServerConfig",
    "ModbusTargetServer",
    "ModbusServerCounters",
    "TargetKind",
    "HR_TARGET_KIND",
    "HR_TARGET_VALUES",
    "HR_COMMIT",
    "WRITABLE_START",
    "WRITABLE_COUNT",
    "OUT_START",
    "OUT_SEQ_ECHO",
    "OUT_STATUS",
    "OUT_DOF",
    "OUT_LAST_COMMIT_RESULT",
    "OUT_LAST_COMMIT_SEEN",
    "OUT_Q_CMD",
    "OUT_COMMANDS_OUT",
    "OUT_COMMITS_ACCEPTED",
    "OUT_COMMITS_REJECTED",
    "OUT_DROP_COUNTS",
    "OUT_FAULT_COUNTS",
    "OUT_COUNT",
    "STATUS_OUTPUT_VALID",
    "STATUS_FAULT_ACTIVE",
    "STATUS_COMMIT_REJECTED",
    "STATUS_FROM_CARTESIAN",
    "MAX_VALUES",
    "floats_to_registers",
    "registers_to_floats",
]

# ---------------------------------------------------------------- register map

MAX_VALUES = 7

#: Writable block: target kind, reserved, 7 x float32 values, commit.
HR_TARGET_KIND = 0
HR_RESERVED = 1
HR_TARGET_VALUES = 2
HR_COMMIT = 16
WRITABLE_START = 0
WRITABLE_COUNT = 17

#: Read-only output block.
OUT_START = 100
OUT_SEQ_ECHO = 100
OUT_STATUS = 101
OUT_DOF = 102
OUT_LAST_COMMIT_RESULT = 103
OUT_LAST_COMMIT_SEEN = 104
OUT_RESERVED = 105
OUT_Q_CMD = 106  # 7 x float32, deg
OUT_COMMANDS_OUT = 120  # uint32
OUT_COMMITS_ACCEPTED = 122  # uint32
OUT_COMMITS_REJECTED = 124  # uint32
OUT_DROP_COUNTS = 126  # uint32 per DropReason 1..11, at 126 + 2 * (reason - 1)
OUT_FAULT_COUNTS = OUT_DROP_COUNTS + 2 * len(DropReason)  # uint32 per FaultCode 1..8
OUT_COUNT = OUT_FAULT_COUNTS + 2 * (len(FaultCode) - 1) - OUT_START

#: Status word bits (bits 0-3: State, bits 8-15: FaultCode).
STATUS_OUTPUT_VALID = 1 << 4
STATUS_FAULT_ACTIVE = 1 << 5
STATUS_COMMIT_REJECTED = 1 << 6
STATUS_FROM_CARTESIAN = 1 << 7

_JOINT_LIMIT_DEG = 400.0
_POSITION_LIMIT_MM = 8000.0
_ALLOWED_FC = frozenset((3, 4, 6, 16, 22, 23))

_F32 = struct.Struct(">f")


class TargetKind:
    """Values of the target-kind register."""

    JOINT = 1  # values 1..dof: joint targets [deg]
    CARTESIAN = 2  # values 1..6: x, y, z [mm], rx, ry, rz intrinsic XYZ Euler [deg]


def floats_to_registers(values) -> list[int]:
    """float32 values -> registers, high word first (ABCD)."""
    regs: list[int] = []
    for v in values:
        hi, lo = struct.unpack(">HH", _F32.pack(float(v)))
        regs += (hi, lo)
    return regs


def registers_to_floats(regs) -> list[float]:
    """Registers (high word first) -> float32 values as Python floats."""
    n = len(regs) // 2
    raw = struct.pack(f">{2 * n}H", *regs[: 2 * n])
    return list(struct.unpack(f">{n}f", raw))


def _u32(value: int) -> tuple[int, int]:
    v = int(value) & 0xFFFFFFFF
    return v >> 16, v & 0xFFFF


# ---------------------------------------------------------------- config


@dataclass(frozen=True)
class ModbusServerConfig:
    """Where the server listens and what it expects.

    Attributes
    ----------
    host : str
        Bind address; default 127.0.0.1 (only local clients). Use the PLC
        network's interface address, not 0.0.0.0, to expose it.
    port : int
        TCP port; 0 picks a free one (tests). Default 5020: 502 needs
        privileges the hardened service does not have.
    dof : int
        Joints of the robot (1..7): how many joint values a target holds.
    device_id : int
        Modbus unit id answered; 0 answers every unit id.
    target_queue_size : int
        Bound of the committed-target queue (oldest dropped when full).
    """

    host: str = "127.0.0.1"
    port: int = 5020
    dof: int = 6
    device_id: int = 0
    target_queue_size: int = 16

    def __post_init__(self):
        def bad(key, what, value):
            raise DriverConfigError(f"modbus.{key}: expected {what}, got {value!r}")

        if not isinstance(self.host, str):
            bad("host", "an IP address string", self.host)
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if self.host != "localhost":
                bad("host", "an IP address (e.g. \"127.0.0.1\")", self.host)
        for key, lo, hi in (("port", 0, 65535), ("dof", 1, MAX_VALUES), ("device_id", 0, 255),
                            ("target_queue_size", 1, 100_000)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                bad(key, f"an integer {lo}..{hi}", v)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any], *, section: str = "modbus") -> "ModbusServerConfig":
        """Build from a TOML table with keys ``host``, ``port``, ``dof``,
        ``device_id``, ``target_queue_size``; errors name ``section.key``."""
        if not isinstance(mapping, Mapping):
            raise DriverConfigError(f"{section}: expected a table, got {type(mapping).__name__}")
        known = {"host", "port", "dof", "device_id", "target_queue_size"}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise DriverConfigError(f"{section}.{unknown[0]}: unknown key; known keys: {', '.join(sorted(known))}")
        try:
            return cls(**dict(mapping))
        except DriverConfigError as exc:
            msg = str(exc)
            if section != "modbus" and msg.startswith("modbus."):
                msg = section + msg[6:]
            raise DriverConfigError(msg) from None


@dataclass(frozen=True)
class ModbusServerCounters:
    """Counters of the server itself (monotonic)."""

    requests: int
    commits_accepted: int
    commits_rejected: dict
    target_queue_overflow: int
    illegal_function: int


# ---------------------------------------------------------------- server


class ModbusTargetServer:
    """Modbus TCP server of the edge daemon.

    Parameters
    ----------
    config : ModbusServerConfig
    on_target : callable(JointTarget | CartesianTarget), optional
        Called in the server thread for every accepted commit, after it was
        queued. Must be quick and must not raise (exceptions are swallowed).
    clock : callable() -> float
        Timestamp of a commit [s]; default ``time.time`` (python-can's clock).
    """

    def __init__(self, config: ModbusServerConfig | None = None, *,
                 on_target: Callable[[Any], None] | None = None,
                 clock: Callable[[], float] = time.time):
        self.config = config or ModbusServerConfig()
        self.on_target = on_target
        self._clock = clock
        self._targets: queue.Queue = queue.Queue(maxsize=self.config.target_queue_size)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._port: int | None = None
        # output image: the application's part (swapped atomically by publish)
        self._app_image: tuple[int, ...] = self._build_app_image(
            q_cmd_deg=(0.0,) * MAX_VALUES, seq_echo=0, status=int(State.STARTING), commands_out=0,
            drop_counts={}, fault_counts={})
        self._last_commit = 0
        self._last_result = 0
        self._n_requests = 0
        self._n_accepted = 0
        self._rejected = {r: 0 for r in DropReason}
        self._n_overflow = 0
        self._n_illegal_fc = 0

    # -- life cycle -----------------------------------------------------------

    @property
    def port(self) -> int | None:
        """The bound TCP port (useful with ``port=0``), None before start."""
        return self._port

    @property
    def address(self) -> tuple[str, int | None]:
        return self.config.host, self._port

    def start(self, timeout_s: float = 5.0) -> None:
        """Start listening in a background thread.

        Raises
        ------
        TransportError
            The address cannot be bound (in use, not local).
        """
        if self._thread is not None:
            return
        self._started.clear()
        self._start_error = None
        self._thread = threading.Thread(target=self._run, name="modbus-server", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise TransportError(f"modbus: server did not start within {timeout_s} s")
        if self._start_error is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None
            raise TransportError(
                f"modbus: cannot listen on {self.config.host}:{self.config.port}: {self._start_error}"
            )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the server and its thread. Idempotent."""
        thread, loop, ev = self._thread, self._loop, self._stop_event
        if thread is None:
            return
        if loop is not None and ev is not None:
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:  # loop already closed
                pass
        thread.join(timeout=timeout_s)
        self._thread = None

    def __enter__(self) -> "ModbusTargetServer":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # noqa: BLE001 - reported through start()
            if not self._started.is_set():
                self._start_error = exc
                self._started.set()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()
                self._loop = None

    def _device(self) -> SimDevice:
        target = SimData(WRITABLE_START, count=WRITABLE_COUNT, values=0, datatype=DataType.REGISTERS)
        out = SimData(OUT_START, values=list(self._app_image_full()), datatype=DataType.REGISTERS,
                      readonly=True)
        return SimDevice(self.config.device_id, simdata=[target, out], action=self._action)

    async def _serve(self) -> None:
        self._stop_event = asyncio.Event()
        server = ModbusTcpServer(self._device(), address=(self.config.host, self.config.port))
        try:
            await server.serve_forever(background=True)
        except RuntimeError as exc:
            self._start_error = exc
            self._started.set()
            return
        sockets = getattr(server.transport, "sockets", None) or ()
        self._port = sockets[0].getsockname()[1] if sockets else self.config.port
        self._started.set()
        try:
            await self._stop_event.wait()
        finally:
            await server.shutdown()

    # -- targets --------------------------------------------------------------

    def get_target(self, timeout_s: float = 0.0):
        """The oldest committed target not taken yet, or None.

        Returns
        -------
        JointTarget or CartesianTarget or None
            ``seq`` is the commit register value, ``timestamp`` the commit time.
        """
        try:
            if timeout_s and timeout_s > 0:
                return self._targets.get(timeout=timeout_s)
            return self._targets.get_nowait()
        except queue.Empty:
            return None

    def _decode_target(self, image: list[int], commit: int, now: float):
        """Validate the writable block at commit time: target or DropReason."""
        kind = image[HR_TARGET_KIND]
        vals = registers_to_floats(image[HR_TARGET_VALUES:HR_TARGET_VALUES + 2 * MAX_VALUES])
        if kind == TargetKind.JOINT:
            q_deg = vals[: self.config.dof]
            for v in q_deg:
                if not (math.isfinite(v) and abs(v) <= _JOINT_LIMIT_DEG):
                    return DropReason.OUT_OF_RANGE
            return JointTarget(np.radians(np.array(q_deg, dtype=np.float64)), commit, now)
        if kind == TargetKind.CARTESIAN:
            xyz_mm, rpy_deg = vals[0:3], vals[3:6]
            for v in xyz_mm:
                if not (math.isfinite(v) and abs(v) <= _POSITION_LIMIT_MM):
                    return DropReason.OUT_OF_RANGE
            for v in rpy_deg:
                if not (math.isfinite(v) and abs(v) <= _JOINT_LIMIT_DEG):
                    return DropReason.OUT_OF_RANGE
            return CartesianTarget(np.array(xyz_mm, dtype=np.float64) / 1000.0,
                                   np.radians(np.array(rpy_deg, dtype=np.float64)), commit, now)
        return DropReason.GARBAGE

    def _commit(self, image: list[int], commit: int) -> None:
        result = self._decode_target(image, commit, self._clock())
        if isinstance(result, DropReason):
            self._rejected[result] += 1
            self._last_result = int(result)
            return
        self._last_result = 0
        self._n_accepted += 1
        q = self._targets
        try:
            q.put_nowait(result)
        except queue.Full:
            try:
                q.get_nowait()
            except queue.Empty:
                pass
            self._n_overflow += 1
            try:
                q.put_nowait(result)
            except queue.Full:
                self._n_overflow += 1
        if self.on_target is not None:
            try:
                self.on_target(result)
            except Exception:
                pass

    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      registers: list[int], set_values) -> ExcCodes | None:
        """pymodbus hook, called in the server loop before every access is served."""
        self._n_requests += 1
        if function_code not in _ALLOWED_FC:
            self._n_illegal_fc += 1
            return ExcCodes.ILLEGAL_FUNCTION
        if set_values is not None and address <= HR_COMMIT < address + count:
            # The write is applied after this hook returns: build the block as
            # it will be, and take it if the commit register changes.
            image = registers[WRITABLE_START - start_address:WRITABLE_START - start_address + WRITABLE_COUNT]
            for i, v in enumerate(set_values):
                a = address + i - WRITABLE_START
                if 0 <= a < WRITABLE_COUNT:
                    image[a] = int(v)
            commit = image[HR_COMMIT - WRITABLE_START]
            if commit != self._last_commit:
                self._last_commit = commit
                self._commit(image, commit)
        self._refresh_outputs(registers, start_address)
        return None

    # -- outputs --------------------------------------------------------------

    @staticmethod
    def _build_app_image(*, q_cmd_deg, seq_echo, status, commands_out, drop_counts, fault_counts):
        img = [0] * OUT_COUNT
        img[OUT_SEQ_ECHO - OUT_START] = int(seq_echo) & 0xFFFF
        img[OUT_STATUS - OUT_START] = int(status) & 0xFFFF
        qregs = floats_to_registers(list(q_cmd_deg) + [0.0] * (MAX_VALUES - len(q_cmd_deg)))
        img[OUT_Q_CMD - OUT_START:OUT_Q_CMD - OUT_START + 2 * MAX_VALUES] = qregs
        o = OUT_COMMANDS_OUT - OUT_START
        img[o:o + 2] = _u32(commands_out)
        for r in DropReason:
            o = OUT_DROP_COUNTS - OUT_START + 2 * (int(r) - 1)
            img[o:o + 2] = _u32(drop_counts.get(r, 0))
        for c in FaultCode:
            if c != FaultCode.NONE:
                o = OUT_FAULT_COUNTS - OUT_START + 2 * (int(c) - 1)
                img[o:o + 2] = _u32(fault_counts.get(c, 0))
        return tuple(img)

    def _app_image_full(self) -> list[int]:
        img = list(self._app_image)
        img[OUT_DOF - OUT_START] = self.config.dof
        img[OUT_LAST_COMMIT_RESULT - OUT_START] = self._last_result
        img[OUT_LAST_COMMIT_SEEN - OUT_START] = self._last_commit
        if self._last_result:
            img[OUT_STATUS - OUT_START] |= STATUS_COMMIT_REJECTED
        o = OUT_COMMITS_ACCEPTED - OUT_START
        img[o:o + 2] = _u32(self._n_accepted)
        o = OUT_COMMITS_REJECTED - OUT_START
        img[o:o + 2] = _u32(sum(self._rejected.values()))
        return img

    def _refresh_outputs(self, registers: list[int], start_address: int) -> None:
        o = OUT_START - start_address
        registers[o:o + OUT_COUNT] = self._app_image_full()

    def publish(self, *, q_cmd_rad, seq_echo: int, state: int = State.COMPENSATING,
                fault_code: int = FaultCode.NONE, output_valid: bool = True,
                from_cartesian: bool = False, commands_out: int = 0,
                drop_counts: Mapping | None = None, fault_counts: Mapping | None = None) -> None:
        """Publish the outputs clients read (thread-safe, never blocks).

        Parameters
        ----------
        q_cmd_rad : array_like, shape (dof,)
            Corrected joint command [rad]; written as float32 degrees.
        seq_echo : int
            Commit value of the target this command answers.
        state : State
            Daemon state (status word bits 0-3).
        fault_code : FaultCode
            Active fault (status word bits 8-15; bit 5 set when not NONE).
        output_valid : bool
            Status word bit 4: the command may be used.
        from_cartesian : bool
            Status word bit 7: the target was Cartesian.
        commands_out : int
            Commands sent so far (uint32, wraps).
        drop_counts : mapping DropReason -> int, optional
            Dropped inputs by reason, totals of the daemon (uint32 each).
        fault_counts : mapping FaultCode -> int, optional
            Faults by code (uint32 each).

        Raises
        ------
        EncodeError
            Wrong shape or a non-finite command.
        """
        q = np.asarray(q_cmd_rad, dtype=np.float64)
        if q.shape != (self.config.dof,):
            raise EncodeError(f"q_cmd_rad: expected shape ({self.config.dof},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise EncodeError("q_cmd_rad: non-finite command")
        status = (int(state) & 0x0F) | ((int(fault_code) & 0xFF) << 8)
        if output_valid:
            status |= STATUS_OUTPUT_VALID
        if int(fault_code) != FaultCode.NONE:
            status |= STATUS_FAULT_ACTIVE
        if from_cartesian:
            status |= STATUS_FROM_CARTESIAN
        self._app_image = self._build_app_image(
            q_cmd_deg=np.degrees(q).tolist(), seq_echo=seq_echo, status=status,
            commands_out=commands_out, drop_counts=dict(drop_counts or {}),
            fault_counts=dict(fault_counts or {}))

    def counters(self) -> ModbusServerCounters:
        """A snapshot of the server's own counters."""
        return ModbusServerCounters(
            requests=self._n_requests,
            commits_accepted=self._n_accepted,
            commits_rejected=dict(self._rejected),
            target_queue_overflow=self._n_overflow,
            illegal_function=self._n_illegal_fc,
        )
