"""drivers.can_bus on python-can's in-process ``virtual`` interface.

Round trips go through a real python-can bus and Notifier; failures are
injected with VirtualBus subclasses (a receive that raises, a bus that reports
bus-off, a send that fails, opens that fail) and a fake clock drives the
reconnect back-off so the timing is exact.
"""

from __future__ import annotations

import errno
import itertools
import threading
import time
import uuid

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.can_bus import CAN_ERR_BUSOFF, CanBus, CanBusConfig
from drivers.can_protocol import FrameAssembler, FrameEncoder
from drivers.errors import DriverConfigError
from drivers.messages import JointTarget


def channel() -> str:
    return f"edgecomp-test-{uuid.uuid4().hex}"


def wait_for(pred, timeout_s=2.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


class FlakyBus(VirtualBus):
    """A virtual bus whose receive raises once ``fail`` is set."""

    def __init__(self, *a, **kw):
        kw.pop("interface", None)
        super().__init__(*a, **kw)
        self.fail = threading.Event()
        self.bus_state = can.BusState.ACTIVE
        self.send_error: Exception | None = None

    def _recv_internal(self, timeout):
        if self.fail.is_set():
            time.sleep(0.005)  # a real socket error would not spin either
            raise can.CanOperationError("injected: interface went down")
        return super()._recv_internal(timeout)

    def send(self, msg, timeout=None):
        if self.send_error is not None:
            raise self.send_error
        return super().send(msg, timeout)

    @property
    def state(self):
        return self.bus_state


class Factory:
    """Records every bus it opens; optionally fails the first ``fail_first`` opens."""

    def __init__(self, fail_first=0):
        self.fail_first = fail_first
        self.calls = 0
        self.buses: list[FlakyBus] = []

    def __call__(self, **kw):
        self.calls += 1
        if self.calls <= self.fail_first:
            raise can.CanInitializationError("injected: no such device")
        bus = FlakyBus(**kw)
        self.buses.append(bus)
        return bus


def make_cfg(ch, **kw):
    base = dict(interface="virtual", channel=ch, reconnect_initial_s=0.1, reconnect_max_s=1.0,
                notifier_timeout_s=0.01, health_period_s=0.01)
    base.update(kw)
    return CanBusConfig.from_mapping(base)


def round_trip(sender: CanBus, receiver: CanBus, k: int = 1):
    enc = FrameEncoder(seq_start=k)
    q = np.radians([10.0, -20.0, 30.0, -40.0, 50.0, 60.0]) + 1e-3 * k
    frames = enc.joint_target(q)
    assert sender.send_frames(frames) == 3
    asm = FrameAssembler(dof=6)
    out = None
    end = time.monotonic() + 2.0
    while out is None and time.monotonic() < end:
        msg = receiver.recv(timeout_s=0.05)
        if msg is not None:
            r = asm.feed_message(msg)
            if isinstance(r, JointTarget):
                out = r
    assert out is not None, "no target came through"
    np.testing.assert_allclose(out.q_rad, q, atol=1e-6)
    return out


# ---------------------------------------------------------------------- config


def test_config_from_mapping_and_errors():
    cfg = CanBusConfig.from_mapping({"interface": "slcan", "channel": "/dev/ttyACM0", "bitrate": 500000})
    assert cfg.bus_kwargs()["sleep_after_open"] == 0  # slcan would otherwise wait 2 s
    cfg = CanBusConfig.from_mapping({"interface": "slcan", "channel": "/dev/ttyACM0", "sleep_after_open": 1.5,
                                     "tty_baudrate": 115200})
    assert cfg.bus_kwargs()["sleep_after_open"] == 1.5 and cfg.bus_kwargs()["tty_baudrate"] == 115200
    cfg = CanBusConfig.from_mapping({"interface": "socketcan", "channel": "can0",
                                     "filters": [{"id": 0x110, "mask": 0x7F0}]})
    kw = cfg.bus_kwargs()
    assert kw["can_filters"] == [{"can_id": 0x110, "can_mask": 0x7F0, "extended": False}]
    assert "bitrate" not in kw and "sleep_after_open" not in kw
    for bad, key in [
        ({"interface": "nosuchbus", "channel": "x"}, "can.interface"),
        ({"channel": "can0"}, "can.interface"),
        ({"interface": "socketcan"}, "can.channel"),
        ({"interface": "socketcan", "channel": "can0", "bitrate": "fast"}, "can.bitrate"),
        ({"interface": "socketcan", "channel": "can0", "bitrate": -5}, "can.bitrate"),
        ({"interface": "socketcan", "channel": "can0", "bitrat": 5}, "can.bitrat"),
        ({"interface": "socketcan", "channel": "can0", "rx_queue_size": 0}, "can.rx_queue_size"),
        ({"interface": "socketcan", "channel": "can0", "reconnect_initial_s": 2.0,
          "reconnect_max_s": 1.0}, "can.reconnect_max_s"),
        ({"interface": "socketcan", "channel": "can0", "filters": [{"id": "x"}]}, "can.filters[0]"),
    ]:
        with pytest.raises(DriverConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            CanBusConfig.from_mapping(bad)
    with pytest.raises(DriverConfigError, match=r"^bus\.bitrate"):
        CanBusConfig.from_mapping({"interface": "socketcan", "channel": "can0", "bitrate": 0}, section="bus")


# ---------------------------------------------------------------------- traffic


def test_virtual_round_trip_through_real_python_can():
    ch = channel()
    with CanBus(make_cfg(ch)) as a, CanBus(make_cfg(ch)) as b:
        assert a.connected and b.connected
        round_trip(a, b)
        round_trip(b, a, k=2)
        # a plain python-can peer sees exactly the protocol bytes
        peer = can.Bus(interface="virtual", channel=ch)
        try:
            frames = FrameEncoder().joint_command(np.zeros(6))
            assert a.send_frames(frames) == 3
            got = [peer.recv(1.0) for _ in range(3)]
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == list(frames)
        finally:
            peer.shutdown()
        ca = a.counters()
        assert ca.tx_frames == 6 and ca.rx_frames == 3 and ca.bus_errors == 0


def test_receive_queue_is_bounded_and_keeps_newest():
    ch = channel()
    with CanBus(make_cfg(ch, rx_queue_size=4)) as rx:
        peer = can.Bus(interface="virtual", channel=ch)
        try:
            for i in range(10):
                peer.send(can.Message(arbitration_id=0x200 + i, data=bytes(8), is_extended_id=False))
            assert wait_for(lambda: rx.counters().rx_frames == 10)
        finally:
            peer.shutdown()
        ids = []
        while (m := rx.recv()) is not None:
            ids.append(m.arbitration_id)
        assert ids == [0x206, 0x207, 0x208, 0x209]
        assert rx.counters().rx_overflow == 6


# ---------------------------------------------------------------------- failures


def test_notifier_death_is_detected_and_bus_reconnected_with_backoff():
    ch, clock, factory = channel(), FakeClock(), Factory()
    bus = CanBus(make_cfg(ch), bus_factory=factory, clock=clock, supervise=False)
    assert bus.open()
    peer = CanBus(make_cfg(ch))
    peer.open()
    try:
        round_trip(peer, bus)
        first = factory.buses[0]
        first.fail.set()
        # the Notifier's receive thread hits the error; python-can records it
        assert wait_for(lambda: bus._notifier is not None and bus._notifier.exception is not None)
        assert bus.check_health() is False
        c = bus.counters()
        assert c.notifier_deaths == 1 and c.bus_errors == 1 and c.reconnects == 0
        assert "interface went down" in bus.last_error
        assert not bus.connected and factory.calls == 1
        # back-off: nothing before reconnect_initial_s
        clock.t += 0.099
        assert bus.check_health() is False and factory.calls == 1
        clock.t += 0.002
        assert bus.check_health() is True and factory.calls == 2
        assert bus.counters().reconnects == 1
        round_trip(peer, bus, k=3)
        # the old bus was shut down
        assert first._open is False
    finally:
        bus.close()
        peer.close()


def test_supervisor_reconnects_by_itself():
    ch, factory = channel(), Factory()
    bus = CanBus(make_cfg(ch, reconnect_initial_s=0.02, reconnect_max_s=0.1), bus_factory=factory)
    peer = CanBus(make_cfg(ch))
    with bus, peer:
        factory.buses[0].fail.set()
        assert wait_for(lambda: bus.counters().reconnects == 1 and bus.connected, 3.0)
        assert bus.counters().notifier_deaths == 1
        round_trip(peer, bus, k=4)


def test_open_failures_back_off_exponentially():
    ch, clock, factory = channel(), FakeClock(), Factory(fail_first=3)
    cfg = make_cfg(ch, reconnect_initial_s=0.1, reconnect_max_s=0.3)
    bus = CanBus(cfg, bus_factory=factory, clock=clock, supervise=False)
    t0 = clock.t
    assert bus.open() is False and factory.calls == 1
    attempts = [clock.t - t0]
    for ms in range(1, 1000):
        clock.t = t0 + ms / 1000
        before = factory.calls
        bus.check_health()
        if factory.calls != before:
            attempts.append(ms / 1000)
        if factory.calls == 4:
            break
    # 0, +0.1, +0.2, +0.3 (capped at reconnect_max_s), within the 1 ms step
    assert attempts == pytest.approx([0, 0.1, 0.3, 0.6], abs=0.0011)
    assert bus.connected and bus.counters().open_failures == 3 and bus.counters().reconnects == 1
    assert "no such device" in bus.last_error
    bus.close()


def test_bus_off_state_and_error_frame_trigger_reconnect():
    ch, clock, factory = channel(), FakeClock(), Factory()
    bus = CanBus(make_cfg(ch), bus_factory=factory, clock=clock, supervise=False)
    bus.open()
    try:
        factory.buses[0].bus_state = can.BusState.ERROR
        assert bus.check_health() is False
        assert bus.counters().bus_off == 1
        clock.t += 0.1
        assert bus.check_health() is True
        # a SocketCAN-style bus-off error frame from the wire
        peer = can.Bus(interface="virtual", channel=ch)
        try:
            peer.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
            assert wait_for(lambda: bus.counters().rx_error_frames == 1)
        finally:
            peer.shutdown()
        assert bus.recv() is None  # error frames are counted, not delivered
        assert bus.check_health() is False
        assert bus.counters().bus_off == 2
        clock.t += 0.2  # second consecutive failure: 0.2 s back-off
        assert bus.check_health() is True
    finally:
        bus.close()


def test_send_failures():
    ch, clock, factory = channel(), FakeClock(), Factory()
    bus = CanBus(make_cfg(ch), bus_factory=factory, clock=clock, supervise=False)
    bus.open()
    try:
        b = factory.buses[0]
        b.send_error = can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS)
        assert bus.send(0x100, bytes(8)) is False
        assert bus.counters().tx_dropped == 1 and bus.check_health() is True  # full buffer: no reconnect
        b.send_error = can.CanOperationError("Network is down", error_code=errno.ENETDOWN)
        assert bus.send_frames([(0x100, bytes(8)), (0x101, bytes(8))]) == 0
        assert bus.counters().tx_errors == 1
        assert bus.send(0x100, bytes(8)) is False  # failed bus: refused at once
        assert bus.check_health() is False and bus.counters().bus_errors == 1
        clock.t += 0.1
        assert bus.check_health() is True and factory.calls == 2
        assert bus.send(0x100, bytes(8)) is True
    finally:
        bus.close()


def test_close_is_idempotent_and_stops_threads():
    ch = channel()
    before = {t.name for t in threading.enumerate()}
    bus = CanBus(make_cfg(ch))
    bus.open()
    bus.close()
    bus.close()
    assert not bus.connected and bus.send(0x100, bytes(8)) is False
    assert wait_for(lambda: not ({t.name for t in threading.enumerate()} - before))


def test_counter_names_are_stable():
    # the daemon exports these names (status endpoint); renaming is a break
    names = list(itertools.chain(CanBus(make_cfg(channel()), supervise=False).counters().__dict__))
    assert names == ["rx_frames", "rx_overflow", "rx_error_frames", "tx_frames", "tx_dropped", "tx_errors",
                     "bus_errors", "notifier_deaths", "bus_off", "reconnects", "open_failures"]
