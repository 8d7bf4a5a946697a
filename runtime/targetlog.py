"""Planner target streams as CAN logs: what ``edgecomp replay`` and the tests feed the daemon.

:func:`joint_trajectory` is a planner stand-in: smooth point-to-point motion
through given waypoints (minimum-jerk segments, rest at each waypoint),
sampled at the controller rate. :func:`target_messages` turns joint or
Cartesian targets into the protocol's frames (``drivers.can_protocol``), back
to back within each cycle like a real sender, and :func:`write_log` writes
any frames as an ASC, BLF or candump log (python-can's writers, chosen by the
file suffix), atomically.

The waypoints come from the simulated robot (``trainer.simulator``
``SimulatedRobot.sample_joints``: admissible configurations of the
workspace) in ``tests/data/make_logs.py`` and ``bench/replay.py``; this module
only needs numpy and python-can.
"""

from __future__ import annotations

import os
import tempfile
from datetime import datetime
from pathlib import Path

import can
import numpy as np

from drivers.can_protocol import FrameEncoder

from .fileio import check_output

__all__ = ["joint_trajectory", "target_messages", "write_log", "read_log", "AtomicLogWriter", "LOG_SUFFIXES"]

#: Log formats read and written (python-can readers / writers by suffix).
LOG_SUFFIXES = (".asc", ".blf", ".log")

#: One classic 8-byte frame at 1 Mbit/s (111 bits + stuffing), the spacing of frames in a set [s].
FRAME_SPACING_S = 130e-6


def joint_trajectory(waypoints, *, rate_hz: float, max_speed_rad_s: float = 1.0,
                     min_segment_s: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-point motion through ``waypoints``, sampled at ``rate_hz``.

    Each segment is a minimum-jerk blend ``s = 10 u^3 - 15 u^4 + 6 u^5``
    (rest to rest), lasting ``max(min_segment_s, 1.875 * max|dq| /
    max_speed_rad_s)`` so no joint exceeds ``max_speed_rad_s`` (the peak
    speed of the blend is 1.875 times the mean).

    Parameters
    ----------
    waypoints : array_like, shape (m, dof)
        Joint configurations [rad], m >= 2.
    rate_hz : float
        Sample rate [Hz] (250 for a 4 ms controller).
    max_speed_rad_s : float
    min_segment_s : float

    Returns
    -------
    t : ndarray, shape (n,)
        Sample times from 0 [s].
    q : ndarray, shape (n, dof)
        Joint targets [rad]; every waypoint is a sample.
    """
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[0] < 2:
        raise ValueError("waypoints: expected shape (m >= 2, dof)")
    if not (rate_hz > 0 and max_speed_rad_s > 0 and min_segment_s > 0):
        raise ValueError("rate_hz, max_speed_rad_s and min_segment_s must be positive")
    parts = [wp[:1]]
    for a, b in zip(wp[:-1], wp[1:]):
        dur = max(min_segment_s, 1.875 * float(np.abs(b - a).max()) / max_speed_rad_s)
        n = max(1, int(np.ceil(dur * rate_hz)))
        u = np.arange(1, n + 1) / n
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
        parts.append(a + s[:, None] * (b - a))
    q = np.concatenate(parts, axis=0)
    return np.arange(q.shape[0]) / float(rate_hz), q


def target_messages(t, *, q=None, xyz_m=None, rpy_rad=None, encoder: FrameEncoder | None = None,
                    spacing_s: float = FRAME_SPACING_S, channel=0) -> list[can.Message]:
    """The target frames of a stream, one set per sample.

    Parameters
    ----------
    t : array_like, shape (n,)
        Time of each target [s]; the frames of set ``i`` are at ``t[i]``,
        ``t[i] + spacing_s``, ...
    q : array_like, shape (n, dof), optional
        Joint targets [rad].
    xyz_m, rpy_rad : array_like, shape (n, 3), optional
        Cartesian targets (TCP in the robot base frame [m], intrinsic XYZ
        Euler [rad]) instead of ``q``.
    encoder : FrameEncoder, optional
        Sender state (counters, sequence numbers); a new one by default.

    Returns
    -------
    list of can.Message
    """
    enc = encoder or FrameEncoder()
    t = np.asarray(t, dtype=np.float64)
    out = []
    if q is not None:
        q = np.asarray(q, dtype=np.float64)
        sets = (enc.joint_target(qi) for qi in q)
    else:
        xyz = np.asarray(xyz_m, dtype=np.float64)
        rpy = np.asarray(rpy_rad, dtype=np.float64)
        sets = (enc.cartesian_target(p, r) for p, r in zip(xyz, rpy))
    for ti, frames in zip(t, sets):
        for k, (can_id, data) in enumerate(frames):
            out.append(can.Message(timestamp=float(ti) + k * spacing_s, arbitration_id=can_id,
                                   data=data, is_extended_id=False, channel=channel))
    return out


class _ASCWriter(can.ASCWriter):
    """python-can's ASC writer with the header date of the first frame instead
    of the wall clock, so the same frames give the same bytes."""

    def __init__(self, file, *, start_s: float):
        self._start_dt = datetime.fromtimestamp(start_s)
        super().__init__(file)

    def _format_header_datetime(self, dt):
        if self._start_dt is not None:
            dt, self._start_dt = self._start_dt, None
        return super()._format_header_datetime(dt)


def _writer_for(path: Path, fh_path: str, start_s: float):
    suffix = path.suffix.lower()
    if suffix == ".asc":
        return _ASCWriter(fh_path, start_s=start_s)
    if suffix == ".blf":
        return can.BLFWriter(fh_path)
    if suffix == ".log":
        return can.CanutilsLogWriter(fh_path, channel="can0")
    raise ValueError(f"{path}: unknown log format {suffix!r}; use one of {', '.join(LOG_SUFFIXES)}")


class AtomicLogWriter:
    """A python-can log writer (chosen by suffix) on a temporary file, renamed
    over ``path`` on :meth:`commit`; :meth:`abort` (or an exception in a
    ``with`` block) removes it. Refuses an existing ``path`` unless ``force``.
    The output is deterministic: the same frames give the same bytes."""

    def __init__(self, path, *, force: bool = False):
        self.path = check_output(path, force=force)
        suffix = self.path.suffix.lower()
        if suffix not in LOG_SUFFIXES:
            raise ValueError(f"{self.path}: unknown log format {suffix!r}; use one of {', '.join(LOG_SUFFIXES)}")
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=suffix,
                                         dir=self.path.parent or ".")
        os.close(fd)
        self.writer = None  # made at the first frame (the ASC header takes its time)
        self.frames = 0
        self._done = False

    def on_message_received(self, msg: can.Message) -> None:
        if self.writer is None:
            self.writer = _writer_for(self.path, self._tmp, msg.timestamp or 0.0)
        self.writer.on_message_received(msg)
        self.frames += 1

    def commit(self) -> Path:
        if self.writer is None:
            self.writer = _writer_for(self.path, self._tmp, 0.0)
        self.writer.stop()
        with open(self._tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)
        self._done = True
        return self.path

    def abort(self) -> None:
        if self._done:
            return
        try:
            if self.writer is not None:
                self.writer.stop()
        except Exception:
            pass
        try:
            os.unlink(self._tmp)
        except FileNotFoundError:
            pass
        self._done = True

    def __enter__(self) -> "AtomicLogWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._done:
            self.commit()


def write_log(path, messages, *, force: bool = False) -> Path:
    """Write ``messages`` to an ASC / BLF / candump (``.log``) file, atomically."""
    with AtomicLogWriter(path, force=force) as w:
        for m in messages:
            w.on_message_received(m)
    return w.path


def read_log(path) -> list[can.Message]:
    """All frames of an ASC / BLF / candump log (python-can's ``LogReader``)."""
    return list(can.LogReader(str(path)))
