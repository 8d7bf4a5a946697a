"""systemd's notify protocol, written to ``$NOTIFY_SOCKET`` directly (no libsystemd).

A datagram of ``KEY=VALUE`` lines to the ``AF_UNIX`` socket named in
``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace, sent as
a leading NUL byte). The daemon sends ``READY=1`` once it runs,
``STATUS=...`` when its state changes, ``WATCHDOG=1`` every half watchdog
interval *only while it is healthy*, and ``STOPPING=1`` when it shuts down.
Outside systemd (no ``NOTIFY_SOCKET``) every call is a no-op. Sending never
blocks and never raises: a full or vanished socket is counted in
:attr:`SdNotify.errors`.
"""

from __future__ import annotations

import os
import socket
from typing import Mapping

__all__ = ["SdNotify", "watchdog_interval_s"]


def watchdog_interval_s(env: Mapping[str, str] | None = None, *, pid: int | None = None) -> float | None:
    """The watchdog interval systemd expects pings within [s], or None.

    From ``WATCHDOG_USEC``; ignored when ``WATCHDOG_PID`` names another process.
    """
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid and wpid.strip() != str(os.getpid() if pid is None else pid):
        return None
    try:
        v = int(usec)
    except ValueError:
        return None
    return v / 1e6 if v > 0 else None


class SdNotify:
    """Sender of systemd notifications.

    Parameters
    ----------
    address : str, optional
        Socket address; default ``$NOTIFY_SOCKET``. ``@name`` is abstract.
    """

    def __init__(self, address: str | None = None):
        addr = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address = addr or None
        self.errors = 0
        self.sent = 0
        self._sock = None
        if self.address:
            target = self.address
            if target.startswith("@"):
                target = "\0" + target[1:]
            self._target = target
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self._sock = None
                self.errors += 1

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, **fields) -> bool:
        """Send ``KEY=VALUE`` lines (keys upper-cased); False if not sent."""
        if self._sock is None:
            return False
        lines = []
        for k, v in fields.items():
            text = str(v).replace("\n", " ")
            lines.append(f"{k.upper()}={text}")
        try:
            self._sock.sendto(("\n".join(lines) + "\n").encode("utf-8"), self._target)
        except OSError:  # full (EAGAIN), gone (ENOENT, ECONNREFUSED): never block, never raise
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send(READY=1, **({"STATUS": status} if status else {}))

    def status(self, status: str) -> bool:
        return self.send(STATUS=status)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        return self.send(STOPPING=1, **({"STATUS": status} if status else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
