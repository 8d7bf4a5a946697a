"""``edgecomp replay``: a CAN log through the daemon's pipeline, into a CAN log.

The input is an ASC (Vector), BLF (Vector binary) or candump (``.log``,
can-utils) file, read with python-can's readers; the output is written in
the format of its own suffix with python-can's writers, atomically (nothing
is left behind on failure, an existing output needs ``force``).

It is the same :class:`runtime.pipeline.Pipeline` as ``edgecomp run``, with
**log time instead of wall time**: every frame is processed at its
timestamp, incomplete sets expire by the log's clock, and the per-command
deadlines (which measure the computer, not the log) are off. The result is
deterministic: the same log, config and model give the same output bytes.

The output holds what the daemon would have sent: the command frames of
every target (timestamped like the frame that completed the target), the
status pages on the log clock (``status.can_period_s``), and at the end one
full set of status pages with the final counters, so the output itself
accounts for every input frame. Frames of other IDs in the input (the
controller's, a previous daemon's commands) are counted as ``UNKNOWN_ID``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import can

from .config import DaemonConfig
from .errors import InputError
from .fileio import check_output
from .pipeline import PipelineStats, pipeline_from_config
from .sinks import LogSink, StatusPager
from .targetlog import LOG_SUFFIXES, AtomicLogWriter

__all__ = ["ReplayResult", "replay_log", "open_log_reader"]


@dataclass(frozen=True)
class ReplayResult:
    """What a replay did.

    Attributes
    ----------
    stats : PipelineStats
        Final counters (latency: this computer's processing time).
    frames_read : int
    frames_written : int
        Command and status frames in the output.
    log_duration_s : float
        Time span of the input log [s].
    wall_s : float
        Wall-clock time of the replay [s].
    out : Path
    """

    stats: PipelineStats
    frames_read: int
    frames_written: int
    log_duration_s: float
    wall_s: float
    out: Path

    def summary(self) -> dict:
        s = self.stats
        return {
            "out": str(self.out),
            "frames_read": self.frames_read,
            "frames_in": s.frames_in,
            "frames_forwarded": s.frames_forwarded,
            "frames_pending": s.frames_pending,
            "frames_dropped": {r.name: v for r, v in s.drops.items()},
            "frames_unsent": dict(s.unsent),
            "faults": {c.name: v for c, v in s.faults.items()},
            "targets": s.targets_in,
            "commands_out": s.commands_out,
            "accounted": s.balanced and s.frames_in == self.frames_read,
            "frames_written": self.frames_written,
            "state": s.state.name,
            "log_duration_s": self.log_duration_s,
            "wall_s": self.wall_s,
            "latency_p50_us": s.latency_p50_us,
            "latency_p99_us": s.latency_p99_us,
        }


def open_log_reader(path):
    """python-can's reader for an ASC / BLF / candump log (by suffix).

    Raises
    ------
    InputError
        Unknown suffix or a file that cannot be opened.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LOG_SUFFIXES:
        raise InputError(f"{path}: unknown log format {suffix!r}; edgecomp reads {', '.join(LOG_SUFFIXES)} "
                         "(ASC, BLF, candump)")
    if not path.is_file():
        raise InputError(f"{path}: no such log file")
    try:
        if suffix == ".asc":
            return can.ASCReader(str(path))
        if suffix == ".blf":
            return can.BLFReader(str(path))
        return can.CanutilsLogReader(str(path))
    except Exception as exc:  # noqa: BLE001 - a reader's error means a bad file
        raise InputError(f"{path}: cannot read as a {suffix[1:]} log: {exc}") from None


def replay_log(config: DaemonConfig, log_path, out_path, *, force: bool = False, compensator=None,
               loader=None) -> ReplayResult:
    """Replay ``log_path`` through the pipeline of ``config`` into ``out_path``.

    Parameters
    ----------
    config : DaemonConfig
    log_path, out_path : str or Path
        ``.asc``, ``.blf`` or ``.log`` (candump) each.
    force : bool
        Overwrite ``out_path``.
    compensator : optional
        Use this instead of loading ``config.model_path``.
    loader : callable(path, *, robot), optional
        Loads the model (default: :func:`runtime.daemon.load_compensator`).

    Raises
    ------
    InputError
        Unreadable or malformed log (the message names the file and frame).
    runtime.errors.ModelError
        The model cannot be loaded.
    """
    t_wall = time.perf_counter()
    out_path = check_output(out_path, force=force)
    reader = open_log_reader(log_path)
    if compensator is None:
        if loader is None:
            from .daemon import load_compensator as loader
        compensator = loader(config.model_path, robot=config.robot)
    writer = AtomicLogWriter(out_path, force=force)
    sink = LogSink(writer, channel=0)
    pipe = pipeline_from_config(config, compensator, sink, live=False)
    pager = StatusPager(config.status.can_period_s)
    poll_every = pipe.assembler.timeout_s / 2.0
    n = 0
    t_first = t_last = None
    next_poll = None
    try:
        try:
            for msg in reader:
                t = msg.timestamp
                if t_first is None:
                    t_first = next_poll = t
                if t >= next_poll:
                    pipe.poll(t)
                    next_poll = t + poll_every
                pipe.feed_frame(msg)
                n += 1
                t_last = t
                pages = pager.due(t)
                if pages:
                    st = pipe.stats(latency=False)
                    for page in pages:
                        sink.send_status(page, st, t)
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - the readers raise anything on a malformed file
            raise InputError(f"{log_path}: frame {n + 1}: cannot read: {exc!r}") from None
        pipe.finish()
        final = pipe.stats()
        t_end = t_last if t_last is not None else 0.0
        for page in StatusPager.PAGES:
            sink.send_status(page, final, t_end)
        writer.commit()
    except BaseException:
        writer.abort()
        raise
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            try:
                stop()
            except Exception:
                pass
    return ReplayResult(stats=final, frames_read=n, frames_written=writer.frames,
                        log_duration_s=0.0 if t_first is None else float(t_last - t_first),
                        wall_s=time.perf_counter() - t_wall, out=out_path)
