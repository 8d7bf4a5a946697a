"""Structured logs: one JSON object per line on stdout (journald keeps them).

``{"ts": "2026-01-01T12:00:00.123456Z", "level": "info", "event": "started", ...}``

The hot path must never wait for a slow reader of stdout, so records go
through a **bounded** queue to a writer thread; when the queue is full the
record is dropped and counted (:attr:`JsonLog.dropped`, exported as a
metric). ``threaded=False`` writes at once (tools, tests).
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from datetime import datetime, timezone

__all__ = ["JsonLog", "LEVELS"]

LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}


def _default(o):
    try:
        import numpy as np

        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


class JsonLog:
    """A JSON-lines logger.

    Parameters
    ----------
    stream : text stream
        Default ``sys.stdout``.
    level : str
        Lowest level written: debug, info, warning, error.
    queue_size : int
        Bound of the queue to the writer thread.
    threaded : bool
        Write from a background thread (the daemon) or at once.
    """

    def __init__(self, stream=None, level: str = "info", *, queue_size: int = 1024, threaded: bool = True):
        self.stream = stream if stream is not None else sys.stdout
        self.level = LEVELS[level]
        self.dropped = 0
        self.written = 0
        self._q: queue.Queue | None = queue.Queue(maxsize=queue_size) if threaded else None
        self._thread = None
        self._lock = threading.Lock()
        if threaded:
            self._thread = threading.Thread(target=self._run, name="jsonlog", daemon=True)
            self._thread.start()

    def log(self, level: str, event: str, **fields) -> None:
        """Log one record (never blocks, never raises)."""
        if LEVELS.get(level, 40) < self.level:
            return
        rec = {"ts": datetime.fromtimestamp(time.time(), timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
               "level": level, "event": event}
        rec.update(fields)
        if self._q is None:
            self._write(rec)
            return
        try:
            self._q.put_nowait(rec)
        except queue.Full:
            self.dropped += 1

    def debug(self, event: str, **f) -> None:
        self.log("debug", event, **f)

    def info(self, event: str, **f) -> None:
        self.log("info", event, **f)

    def warning(self, event: str, **f) -> None:
        self.log("warning", event, **f)

    def error(self, event: str, **f) -> None:
        self.log("error", event, **f)

    def _write(self, rec) -> None:
        try:
            line = json.dumps(rec, default=_default, allow_nan=True)
        except (TypeError, ValueError):
            line = json.dumps({k: str(v) for k, v in rec.items()})
        with self._lock:
            try:
                self.stream.write(line + "\n")
                self.stream.flush()
                self.written += 1
            except (OSError, ValueError):  # closed / broken stdout: keep running
                self.dropped += 1

    def _run(self) -> None:
        q = self._q
        while True:
            rec = q.get()
            if rec is None:
                return
            self._write(rec)

    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is queued and stop the writer thread."""
        if self._thread is None:
            return
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)
        self._thread = None
