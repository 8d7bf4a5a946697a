"""Where commands go: a CAN bus, the Modbus output block, a log file, memory.

Every sink has ``send_command(q_cmd_rad, *, seq, timestamp, from_cartesian)
-> bool`` (the :class:`runtime.pipeline.Sink` protocol): it encodes and sends
one command and returns whether it went out. A sink never raises and never
blocks for long (the CAN sink's send timeout is the config's
``send_timeout_s``, 0 by default). Sinks that can carry status also have
``send_status(stats)``.
"""

from __future__ import annotations

from typing import Callable

import can
import numpy as np

from drivers.can_bus import CanBus
from drivers.can_protocol import DROP_PAGE_BASE, FAULT_PAGE_BASE, FrameEncoder
from drivers.errors import EncodeError
from drivers.messages import DropReason, FaultCode, State

__all__ = ["CanCommandSink", "ModbusCommandSink", "LogSink", "MemorySink", "status_frame", "StatusPager"]


def status_frame(encoder: FrameEncoder, page: int, stats) -> tuple[int, bytes]:
    """The status frame of ``page`` (0, a DropReason, 0x40 + FaultCode) from pipeline stats."""
    state = int(stats.state)
    if page == 0:
        return encoder.status(page=0, state=state, fault_code=int(stats.active_fault),
                              commands_out=stats.commands_out)
    if page >= FAULT_PAGE_BASE:
        count = stats.faults.get(FaultCode(page - FAULT_PAGE_BASE), 0)
    else:
        count = stats.drops.get(DropReason(page - DROP_PAGE_BASE), 0)
    return encoder.status(page=page, state=state, count=count)


class StatusPager:
    """Which status pages are due: the summary (page 0) every ``period_s``,
    the 19 counter pages spread evenly in between, so every page is sent once
    per period (20 frames per period: 200 frames/s at the default 100 ms).

    Parameters
    ----------
    period_s : float
    """

    PAGES = (0,) + tuple(DROP_PAGE_BASE + int(r) for r in DropReason) + tuple(
        FAULT_PAGE_BASE + int(c) for c in FaultCode if c != FaultCode.NONE)

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self.slot_s = self.period_s / len(self.PAGES)
        self._next_t: float | None = None
        self._i = 0

    def due(self, now: float) -> list[int]:
        """Pages due at ``now`` [s] since the last call (at most one period's worth:
        after a stall the schedule restarts instead of bursting)."""
        if self._next_t is None:
            self._next_t = now
        out = []
        if now - self._next_t > self.period_s:
            self._next_t = now
        while self._next_t <= now and len(out) < len(self.PAGES):
            out.append(self.PAGES[self._i])
            self._i = (self._i + 1) % len(self.PAGES)
            self._next_t += self.slot_s
        return out


class CanCommandSink:
    """Commands (and status frames) on a :class:`drivers.can_bus.CanBus`.

    Parameters
    ----------
    bus : CanBus
    encoder : FrameEncoder, optional
    timeout_s : float
        Send timeout per frame [s] (0: never wait).
    """

    def __init__(self, bus: CanBus, *, encoder: FrameEncoder | None = None, timeout_s: float = 0.0):
        self.bus = bus
        self.encoder = encoder or FrameEncoder()
        self.timeout_s = timeout_s

    def send_command(self, q_cmd_rad, *, seq: int, timestamp: float, from_cartesian: bool) -> bool:
        try:
            frames = self.encoder.joint_command(q_cmd_rad)
        except EncodeError:
            return False
        return self.bus.send_frames(frames, timeout_s=self.timeout_s) == len(frames)

    def send_status(self, page: int, stats) -> bool:
        can_id, data = status_frame(self.encoder, page, stats)
        return self.bus.send(can_id, data, timeout_s=self.timeout_s)


class ModbusCommandSink:
    """Commands and status in the output block of a
    :class:`drivers.modbus_server.ModbusTargetServer`.

    Parameters
    ----------
    server : ModbusTargetServer
    status : callable() -> (State, FaultCode, int), optional
        Current state, active fault and commands sent (bound by the daemon).
    """

    def __init__(self, server, *, status: Callable[[], tuple] | None = None):
        self.server = server
        self.status = status or (lambda: (State.STARTING, FaultCode.NONE, 0))
        self._q = np.zeros(server.config.dof)
        self._seq = 0
        self._cart = False
        self._valid = False
        self._drops: dict = {}
        self._faults: dict = {}

    def _publish(self) -> bool:
        state, fault, commands = self.status()
        try:
            self.server.publish(q_cmd_rad=self._q, seq_echo=self._seq, state=state, fault_code=fault,
                                output_valid=self._valid and state != State.STOPPED,
                                from_cartesian=self._cart, commands_out=commands,
                                drop_counts=self._drops, fault_counts=self._faults)
        except EncodeError:
            return False
        return True

    def send_command(self, q_cmd_rad, *, seq: int, timestamp: float, from_cartesian: bool) -> bool:
        q = np.asarray(q_cmd_rad, dtype=np.float64)
        if q.shape != self._q.shape or not np.isfinite(q).all():
            return False
        self._q, self._seq, self._cart, self._valid = q.copy(), int(seq), bool(from_cartesian), True
        state, fault, commands = self.status()
        # the command being sent now is counted in commands_out
        try:
            self.server.publish(q_cmd_rad=self._q, seq_echo=self._seq, state=state, fault_code=fault,
                                output_valid=True, from_cartesian=self._cart, commands_out=commands + 1,
                                drop_counts=self._drops, fault_counts=self._faults)
        except EncodeError:
            return False
        return True

    def send_status(self, stats) -> bool:
        """Refresh the state and the counters (the daemon calls it periodically)."""
        self._drops = dict(stats.drops)
        self._faults = dict(stats.faults)
        if stats.state == State.STOPPED:
            self._valid = False
        return self._publish()


class LogSink:
    """Commands and status frames into a python-can log writer (replay).

    Parameters
    ----------
    writer : can.io.generic.MessageWriter or can.Listener
        Anything with ``on_message_received(msg)``.
    encoder : FrameEncoder, optional
    channel : int or str, optional
        Channel written with every frame.
    """

    def __init__(self, writer, *, encoder: FrameEncoder | None = None, channel=None):
        self.writer = writer
        self.encoder = encoder or FrameEncoder()
        self.channel = channel
        self.frames_written = 0

    def _write(self, can_id: int, data: bytes, timestamp: float) -> None:
        self.writer.on_message_received(can.Message(
            timestamp=timestamp, arbitration_id=can_id, data=data, is_extended_id=False,
            is_rx=False, channel=self.channel))
        self.frames_written += 1

    def send_command(self, q_cmd_rad, *, seq: int, timestamp: float, from_cartesian: bool) -> bool:
        try:
            frames = self.encoder.joint_command(q_cmd_rad)
        except EncodeError:
            return False
        for can_id, data in frames:
            self._write(can_id, data, timestamp)
        return True

    def send_status(self, page: int, stats, timestamp: float) -> bool:
        can_id, data = status_frame(self.encoder, page, stats)
        self._write(can_id, data, timestamp)
        return True


class MemorySink:
    """Keeps every command in memory (tests, benchmarks).

    Attributes
    ----------
    commands : list of (q_cmd_rad, seq, timestamp, from_cartesian)
    fail : bool
        When true, ``send_command`` reports failure (a sink error).
    """

    def __init__(self):
        self.commands: list[tuple] = []
        self.fail = False

    def send_command(self, q_cmd_rad, *, seq: int, timestamp: float, from_cartesian: bool) -> bool:
        if self.fail:
            return False
        self.commands.append((np.array(q_cmd_rad, dtype=np.float64), seq, timestamp, from_cartesian))
        return True
