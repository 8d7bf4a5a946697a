"""A robot cell on python-can's ``virtual`` bus: planner → daemon → controller, in one process.

``edgecomp demo`` uses it to run the real daemon (:class:`runtime.daemon.Daemon`,
in a thread, wall clock, deadlines on) between a planner that sends a target
program and a controller that receives the commands, with no hardware:

    with VirtualCell(config_path) as cell:
        result = cell.run_program(q_targets)      # lock-step: each set waits for its command
    result.q_cmd, result.missing, cell.stats

The virtual bus is in-process (one GIL): it shows the data path, not the
timing of a real deployment (``bench/replay.py`` measures that).
"""

from __future__ import annotations

import io
import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from drivers.can_protocol import FrameAssembler, FrameEncoder, MsgKind
from drivers.messages import JointCommand

__all__ = ["VirtualCell", "ProgramResult"]


@dataclass(frozen=True)
class ProgramResult:
    """Commands received by the controller for a target program.

    Attributes
    ----------
    q_cmd : ndarray, shape (n, dof)
        Command per target [rad] (NaN rows where none arrived).
    received : ndarray of bool, shape (n,)
    frames_sent : int
    wall_s : float
    """

    q_cmd: np.ndarray
    received: np.ndarray
    frames_sent: int
    wall_s: float

    @property
    def missing(self) -> int:
        return int((~self.received).sum())


class VirtualCell:
    """The daemon of ``config`` in a thread, with a planner and a controller on its virtual channel.

    Parameters
    ----------
    config : runtime.config.DaemonConfig
        Its source must be a CAN bus on the ``virtual`` interface.
    """

    def __init__(self, config):
        from .daemon import Daemon
        from .jsonlog import JsonLog
        from .sdnotify import SdNotify

        if config.source.kind != "can" or config.source.bus.interface != "virtual":
            raise ValueError("VirtualCell needs a [source] on python-can's virtual interface")
        self.config = config
        self.log_text = io.StringIO()
        self.daemon = Daemon(config, notify=SdNotify(address=""), log=JsonLog(self.log_text, threaded=True))
        self._thread: threading.Thread | None = None
        self.bus: can.BusABC | None = None
        self.dof = config.robot.dof

    def __enter__(self) -> "VirtualCell":
        self.daemon.start()
        self._thread = threading.Thread(target=self.daemon.run, name="edgecomp-daemon", daemon=True)
        self._thread.start()
        # one bus for planner and controller: python-can's virtual bus delivers to every other bus
        self.bus = can.Bus(interface="virtual", channel=self.config.source.bus.channel, receive_own_messages=False)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._thread is not None:
            self.daemon.request_stop()
            self._thread.join(10)
            self._thread = None
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    @property
    def stats(self):
        return self.daemon.pipeline.stats()

    def run_program(self, q_targets, *, timeout_s: float = 0.2, progress=None) -> ProgramResult:
        """Send joint targets [rad] ``(n, dof)`` one set at a time; collect each command.

        ``progress(k)`` is called every 100 targets.
        """
        q = np.asarray(q_targets, dtype=np.float64)
        enc = FrameEncoder()
        asm = FrameAssembler(dof=self.dof, accept=(MsgKind.COMMAND_JOINT,), timeout_s=0.05)
        out = np.full(q.shape, np.nan)
        got = np.zeros(q.shape[0], dtype=bool)
        sent = 0
        t0 = time.perf_counter()
        for i, qi in enumerate(q):
            for can_id, data in enc.joint_target(qi):
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
                sent += 1
            end = time.perf_counter() + timeout_s
            while True:
                left = end - time.perf_counter()
                if left <= 0:
                    break
                r = self.bus.recv(left)
                if r is None:
                    break
                res = asm.feed_message(r)
                if isinstance(res, JointCommand):
                    out[i] = res.q_rad
                    got[i] = True
                    break
            if progress is not None and (i + 1) % 100 == 0:
                progress(i + 1)
        return ProgramResult(q_cmd=out, received=got, frames_sent=sent, wall_s=time.perf_counter() - t0)
