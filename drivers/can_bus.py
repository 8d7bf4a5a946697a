"""A thin, self-healing wrapper around a python-can bus.

:class:`CanBus` opens a bus from a :class:`CanBusConfig` (built from the
``[can]`` table of the daemon's TOML), feeds a **bounded** receive queue from
a ``can.Notifier`` and reconnects with exponential back-off when the bus
fails. It knows nothing about the edgecomp protocol: frames in and out are
``(arbitration_id, data)``; :mod:`drivers.can_protocol` does the rest.

Failures it detects (each counted, each followed by a reconnect):

* the Notifier's receive thread hit an exception (``notifier.exception`` is
  set: python-can's Notifier otherwise just stops delivering, silently);
* the bus reports bus-off (``bus.state == can.BusState.ERROR``) or an error
  frame carries the SocketCAN ``CAN_ERR_BUSOFF`` flag;
* ``send`` failed with anything but a full transmit buffer (ENOBUFS or a
  send timeout only count as ``tx_dropped``).

On SocketCAN a controller in bus-off is restarted by the kernel only when the
link was brought up with ``restart-ms`` (``ip link set can0 type can bitrate
1000000 restart-ms 100``); closing and reopening the socket does not do it.

A supervisor thread calls :meth:`CanBus.check_health` every
``health_period_s`` (and at once when the receive thread reports an error);
tests pass ``supervise=False`` and a fake clock and call it themselves.
"""

from __future__ import annotations

import errno
import math
import queue
import threading
import time
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Mapping

import can

from .errors import DriverConfigError

__all__ = ["CanBusConfig", "CanBus", "CanBusCounters", "CAN_ERR_BUSOFF"]

#: SocketCAN error-frame class bit for bus-off (linux/can/error.h).
CAN_ERR_BUSOFF = 0x00000040

_TOP_LEVEL_OPTIONS = ("sleep_after_open", "tty_baudrate", "fd", "data_bitrate")


@dataclass(frozen=True)
class CanBusConfig:
    """How to open the bus and how to recover it.

    Attributes
    ----------
    interface : str
        python-can interface name (``socketcan``, ``pcan``, ``slcan``,
        ``virtual``, ...).
    channel : str or int or None
        Channel of that interface (``can0``, ``PCAN_USBBUS1``, ``/dev/ttyACM0``,
        any name for ``virtual``).
    bitrate : int or None
        Bit rate [bit/s]; ``None`` leaves the interface as configured (socketcan).
    receive_own_messages : bool
        Deliver frames this bus sent back to its own receive queue.
    can_filters : tuple of (int, int) or None
        ``(can_id, can_mask)`` acceptance filters (11-bit).
    rx_queue_size : int
        Bound of the receive queue; when full the oldest frame is dropped and
        counted (``rx_overflow``).
    reconnect_initial_s, reconnect_max_s : float
        Back-off of reconnect attempts: ``initial * 2**(n-1)`` after the n-th
        consecutive failure, at most ``max`` [s].
    health_period_s : float
        Period of the supervisor's health check [s].
    notifier_timeout_s : float
        Receive timeout of the Notifier thread; bounds how long closing takes [s].
    options : mapping
        Further keyword arguments for ``can.Bus`` (interface specific).
        ``slcan`` gets ``sleep_after_open=0`` unless set here: python-can's
        default waits 2 s after opening the port.
    """

    interface: str
    channel: Any = None
    bitrate: int | None = None
    receive_own_messages: bool = False
    can_filters: tuple | None = None
    rx_queue_size: int = 4096
    reconnect_initial_s: float = 0.1
    reconnect_max_s: float = 5.0
    health_period_s: float = 0.05
    notifier_timeout_s: float = 0.1
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self._validate("can")

    def _validate(self, section: str) -> None:
        def bad(key, what, value):
            raise DriverConfigError(f"{section}.{key}: expected {what}, got {value!r}")

        if not isinstance(self.interface, str) or self.interface not in can.interfaces.VALID_INTERFACES:
            raise DriverConfigError(
                f"{section}.interface: unknown interface {self.interface!r}; python-can knows "
                + ", ".join(sorted(can.interfaces.VALID_INTERFACES))
            )
        if self.channel is not None and (isinstance(self.channel, bool)
                                         or not isinstance(self.channel, (str, int))):
            bad("channel", "a string or integer", self.channel)
        if self.channel is None and self.interface not in ("virtual",):
            raise DriverConfigError(f"{section}.channel: required for interface {self.interface!r}")
        if self.bitrate is not None and (isinstance(self.bitrate, bool)
                                         or not isinstance(self.bitrate, int) or self.bitrate <= 0):
            bad("bitrate", "a positive integer [bit/s]", self.bitrate)
        if not isinstance(self.receive_own_messages, bool):
            bad("receive_own_messages", "true or false", self.receive_own_messages)
        if self.can_filters is not None:
            for i, flt in enumerate(self.can_filters):
                if (not isinstance(flt, tuple) or len(flt) != 2
                        or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 0x1FFFFFFF
                                   for v in flt)):
                    bad(f"filters[{i}]", "{id = INT, mask = INT}", flt)
        if isinstance(self.rx_queue_size, bool) or not isinstance(self.rx_queue_size, int) \
                or not 1 <= self.rx_queue_size <= 1_000_000:
            bad("rx_queue_size", "an integer 1..1000000", self.rx_queue_size)
        for key in ("reconnect_initial_s", "reconnect_max_s", "health_period_s", "notifier_timeout_s"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                bad(key, "a positive number of seconds", v)
        if self.reconnect_max_s < self.reconnect_initial_s:
            bad("reconnect_max_s", f"at least reconnect_initial_s ({self.reconnect_initial_s})",
                self.reconnect_max_s)
        if not isinstance(self.options, Mapping) or not all(isinstance(k, str) for k in self.options):
            bad("options", "a table of interface options", self.options)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any], *, section: str = "can") -> "CanBusConfig":
        """Build from a TOML table.

        Keys: ``interface`` (required), ``channel``, ``bitrate``,
        ``receive_own_messages``, ``filters`` (list of ``{id, mask}``),
        ``rx_queue_size``, ``reconnect_initial_s``, ``reconnect_max_s``,
        ``health_period_s``, ``notifier_timeout_s``, ``options`` (table) and,
        as shortcuts into ``options``, ``sleep_after_open``, ``tty_baudrate``,
        ``fd``, ``data_bitrate``.

        Raises
        ------
        DriverConfigError
            Naming ``section.key`` and what was wrong.
        """
        if not isinstance(mapping, Mapping):
            raise DriverConfigError(f"{section}: expected a table, got {type(mapping).__name__}")
        known = {f.name for f in fields(cls)} - {"can_filters", "options"}
        known |= {"filters", "options", *_TOP_LEVEL_OPTIONS}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise DriverConfigError(
                f"{section}.{unknown[0]}: unknown key; known keys: {', '.join(sorted(known))}"
            )
        if "interface" not in mapping:
            raise DriverConfigError(f"{section}.interface: required (e.g. \"socketcan\")")
        kw = {k: mapping[k] for k in mapping if k in {f.name for f in fields(cls)}}
        options = mapping.get("options", {})
        if not isinstance(options, Mapping):
            raise DriverConfigError(f"{section}.options: expected a table, got {options!r}")
        options = dict(options)
        for key in _TOP_LEVEL_OPTIONS:
            if key in mapping:
                options[key] = mapping[key]
        kw["options"] = options
        if "filters" in mapping:
            flts = mapping["filters"]
            if not isinstance(flts, (list, tuple)):
                raise DriverConfigError(f"{section}.filters: expected a list of {{id, mask}} tables")
            parsed = []
            for i, f in enumerate(flts):
                if not isinstance(f, Mapping) or set(f) - {"id", "mask"} or "id" not in f:
                    raise DriverConfigError(f"{section}.filters[{i}]: expected {{id = INT, mask = INT}}, got {f!r}")
                parsed.append((f["id"], f.get("mask", 0x7FF)))
            kw["can_filters"] = tuple(parsed)
        try:
            return cls(**kw)
        except DriverConfigError as exc:
            msg = str(exc)
            if section != "can" and msg.startswith("can."):
                msg = section + msg[3:]
            raise DriverConfigError(msg) from None

    def bus_kwargs(self) -> dict:
        """Keyword arguments for ``can.Bus``."""
        kw: dict[str, Any] = {"interface": self.interface}
        if self.channel is not None:
            kw["channel"] = self.channel
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        if self.receive_own_messages:
            kw["receive_own_messages"] = True
        if self.can_filters:
            kw["can_filters"] = [{"can_id": i, "can_mask": m, "extended": False}
                                 for i, m in self.can_filters]
        opts = dict(self.options)
        if self.interface == "slcan":
            opts.setdefault("sleep_after_open", 0)
        kw.update(opts)
        return kw


@dataclass(frozen=True)
class CanBusCounters:
    """A snapshot of the bus counters (monotonic since the CanBus was made)."""

    rx_frames: int
    rx_overflow: int
    rx_error_frames: int
    tx_frames: int
    tx_dropped: int
    tx_errors: int
    bus_errors: int
    notifier_deaths: int
    bus_off: int
    reconnects: int
    open_failures: int


class _Listener(can.Listener):
    """Notifier callback: never raises, never blocks, never takes the owner's lock."""

    def __init__(self, owner: "CanBus", generation: int):
        self.owner = owner
        self.generation = generation

    def on_message_received(self, msg: can.Message) -> None:
        owner = self.owner
        try:
            if msg.is_error_frame:
                owner._n["rx_error_frames"] += 1
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    owner._report(self.generation, "bus_off", "error frame: bus-off")
                return
            q = owner._rxq
            try:
                q.put_nowait(msg)
            except queue.Full:
                try:
                    q.get_nowait()
                except queue.Empty:
                    pass
                owner._n["rx_overflow"] += 1
                try:
                    q.put_nowait(msg)
                except queue.Full:
                    owner._n["rx_overflow"] += 1
                    return
            owner._n["rx_frames"] += 1
        except Exception:  # pragma: no cover - a listener must never kill the Notifier
            pass

    def on_error(self, exc: Exception) -> None:
        # Handled here (so the Notifier does not print a traceback), and the
        # supervisor woken at once; it sees notifier.exception and reconnects.
        self.owner._report(self.generation, "notifier_deaths", f"receive thread: {exc!r}")

    def stop(self) -> None:
        pass


class CanBus:
    """A python-can bus with a bounded receive queue and reconnect.

    Parameters
    ----------
    config : CanBusConfig
        How to open and recover the bus.
    bus_factory : callable(**kwargs) -> can.BusABC, optional
        Opens a bus; defaults to ``can.Bus``. Tests inject failing buses here.
    clock : callable() -> float
        Monotonic clock for the back-off [s].
    supervise : bool
        Run the supervisor thread (``check_health`` every ``health_period_s``).
    """

    def __init__(self, config: CanBusConfig, *, bus_factory: Callable[..., can.BusABC] | None = None,
                 clock: Callable[[], float] = time.monotonic, supervise: bool = True):
        self.config = config
        self._factory = bus_factory or can.Bus
        self._clock = clock
        self._supervise = supervise
        self._rxq: queue.Queue = queue.Queue(maxsize=config.rx_queue_size)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._generation = 0
        self._fault: tuple[int, str, str] | None = None  # (generation, counter, message)
        self._failures = 0
        self._next_attempt = 0.0
        self._connected_at = 0.0
        self._closed = True
        self._supervisor: threading.Thread | None = None
        self.last_error: str | None = None
        self._n = dict.fromkeys(f.name for f in fields(CanBusCounters))
        for k in self._n:
            self._n[k] = 0

    # -- life cycle -----------------------------------------------------------

    def open(self) -> bool:
        """Open the bus (and start the supervisor).

        A bus that cannot be opened is not an exception: it is counted
        (``open_failures``), ``last_error`` says why, and the supervisor keeps
        trying with back-off. Returns whether the bus is connected now.
        """
        with self._lock:
            self._closed = False
            if self._bus is None:
                self._try_open(self._clock())
        if self._supervise and self._supervisor is None:
            self._supervisor = threading.Thread(target=self._supervise_loop, name="can-supervisor",
                                                daemon=True)
            self._supervisor.start()
        return self.connected

    def close(self) -> None:
        """Stop the supervisor, the Notifier and shut the bus down. Idempotent."""
        with self._lock:
            self._closed = True
        self._wake.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=5.0)
            self._supervisor = None
        with self._lock:
            self._teardown()

    def __enter__(self) -> "CanBus":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while a bus is open and no failure is pending."""
        return self._bus is not None and self._fault is None

    # -- traffic --------------------------------------------------------------

    def recv(self, timeout_s: float = 0.0) -> can.Message | None:
        """Next received frame (oldest first), or None after ``timeout_s``.

        Error frames are not delivered (they are counted); everything else
        is, including frames the protocol layer will reject.
        """
        try:
            if timeout_s and timeout_s > 0:
                return self._rxq.get(timeout=timeout_s)
            return self._rxq.get_nowait()
        except queue.Empty:
            return None

    def send(self, arbitration_id: int, data, *, timeout_s: float | None = None) -> bool:
        """Send one classic 11-bit frame; False if it was not sent.

        Never raises for bus problems: a full transmit buffer or a send
        timeout counts ``tx_dropped``; any other CAN/OS error counts
        ``tx_errors`` and makes the supervisor reconnect.
        """
        bus, gen = self._bus, self._generation
        if bus is None or self._fault is not None:
            self._n["tx_dropped"] += 1
            return False
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            bus.send(msg, timeout=timeout_s)
        except can.CanTimeoutError:
            self._n["tx_dropped"] += 1
            return False
        except (can.CanError, OSError) as exc:
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            if code == errno.ENOBUFS:
                self._n["tx_dropped"] += 1
                return False
            self._n["tx_errors"] += 1
            self._report(gen, "bus_errors", f"send: {exc!r}")
            return False
        except Exception as exc:  # a driver raising something odd is still a bus failure
            self._n["tx_errors"] += 1
            self._report(gen, "bus_errors", f"send: {exc!r}")
            return False
        self._n["tx_frames"] += 1
        return True

    def send_frames(self, frames, *, timeout_s: float | None = None) -> int:
        """Send ``(arbitration_id, data)`` frames in order; returns how many were sent.

        Stops at the first frame that could not be sent (the receiver would
        drop the rest of the set anyway).
        """
        n = 0
        for can_id, data in frames:
            if not self.send(can_id, data, timeout_s=timeout_s):
                break
            n += 1
        return n

    # -- health ---------------------------------------------------------------

    def counters(self) -> CanBusCounters:
        """A snapshot of the counters."""
        return CanBusCounters(**self._n)

    def _report(self, generation: int, counter: str, message: str) -> None:
        # Called from the Notifier thread or a sender: record, wake supervisor.
        if generation == self._generation and self._fault is None:
            self._fault = (generation, counter, message)
        self._wake.set()

    def _backoff_s(self) -> float:
        cfg = self.config
        return min(cfg.reconnect_max_s, cfg.reconnect_initial_s * 2.0 ** max(self._failures - 1, 0))

    def _try_open(self, now: float) -> bool:
        self._generation += 1
        gen = self._generation
        bus = None
        try:
            bus = self._factory(**self.config.bus_kwargs())
            notifier = can.Notifier(bus, [_Listener(self, gen)], timeout=self.config.notifier_timeout_s)
        except Exception as exc:  # noqa: BLE001 - any driver error means "not now"
            if bus is not None:
                try:
                    bus.shutdown()
                except Exception:
                    pass
            self._n["open_failures"] += 1
            self._failures += 1
            self.last_error = f"open {self.config.interface}:{self.config.channel}: {exc!r}"
            self._next_attempt = now + self._backoff_s()
            return False
        self._bus, self._notifier = bus, notifier
        self._fault = None
        self._connected_at = now
        return True

    def _teardown(self) -> None:
        notifier, bus = self._notifier, self._bus
        self._notifier = self._bus = None
        self._generation += 1  # late reports of the old bus are ignored
        if notifier is not None:
            try:
                notifier.stop(timeout=self.config.notifier_timeout_s * 5 + 0.5)
            except Exception:
                pass
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:
                pass

    def _detect(self) -> tuple[str, str] | None:
        fault = self._fault
        if fault is not None:
            return fault[1], fault[2]
        notifier = self._notifier
        if notifier is not None and notifier.exception is not None:
            return "notifier_deaths", f"receive thread: {notifier.exception!r}"
        try:
            if self._bus.state == can.BusState.ERROR:
                return "bus_off", "bus state ERROR (bus-off)"
        except Exception:  # state not readable: not a failure by itself
            pass
        return None

    def check_health(self) -> bool:
        """Detect a failed bus and reconnect when the back-off allows.

        Returns whether the bus is connected after the check.
        """
        with self._lock:
            if self._closed:
                return False
            now = self._clock()
            if self._bus is not None:
                found = self._detect()
                if found is None:
                    if self._failures and now - self._connected_at >= self.config.reconnect_max_s:
                        self._failures = 0
                    return True
                counter, message = found
                if counter != "bus_errors":
                    self._n[counter] += 1
                self._n["bus_errors"] += 1
                self.last_error = message
                self._teardown()
                self._fault = None
                self._failures += 1
                self._next_attempt = now + self._backoff_s()
            if now >= self._next_attempt:
                if self._try_open(now):
                    self._n["reconnects"] += 1
                    return True
            return False

    @property
    def next_attempt_in_s(self) -> float | None:
        """Seconds until the next reconnect attempt, None while connected."""
        if self.connected:
            return None
        return max(0.0, self._next_attempt - self._clock())

    def _supervise_loop(self) -> None:
        period = self.config.health_period_s
        while True:
            self._wake.wait(period)
            self._wake.clear()
            if self._closed:
                return
            try:
                self.check_health()
            except Exception as exc:  # pragma: no cover - keep supervising whatever happens
                self.last_error = f"health check: {exc!r}"
