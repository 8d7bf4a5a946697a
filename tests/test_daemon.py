"""runtime.daemon: the whole daemon, in-process on python-can's virtual bus.

A planner/controller stand-in on the same virtual channel sends targets and
decodes the commands with the protocol's own assembler; expected commands
are the runtime compensator's outputs (or the test double's) on the
quantised targets, quantised again (computed here with numpy). Faults:
a faulty frame stream, a model that returns NaN, a garbage model file on
SIGHUP, a bus whose receive thread dies mid-run, a bus that stays down
(no WATCHDOG while unhealthy). Modbus: mbpoll writes a target and reads the
corrected command back. Every input frame is accounted for.
"""

from __future__ import annotations

import io
import json
import math
import socket
import subprocess
import sys
import threading
import time
import uuid

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.can_protocol import FrameAssembler, FrameEncoder, MsgKind
from drivers.messages import DropReason, FaultCode, JointCommand, State, StatusCount, StatusSummary
from runtime.config import parse_config
from runtime.daemon import Daemon, load_compensator
from runtime.jsonlog import JsonLog
from runtime.metrics import fetch, parse_prometheus_text
from runtime.sdnotify import SdNotify
from test_pipeline import Q, FakeComp, NanComp, mutate, quantised

ROBOT = "kuka-kr300-r2500"


def config(channel, **tables):
    data = {"robot": ROBOT, "model": "unused.onnx",
            "source": {"kind": "can", "interface": "virtual", "channel": channel, "reconnect_initial_s": 0.05,
                       "reconnect_max_s": 0.2, "health_period_s": 0.01},
            "safety": {"ramp_in": False, "max_correction_deg": 2.0, "max_correction_mm": 50.0,
                       "max_slew_deg": 1.0},
            "cycle": {"deadline_s": 0.05, "input_timeout_s": 5.0},  # a loaded test machine is not a controller
            "status": {"port": 0, "can_period_s": 0.05}}
    for k, v in tables.items():
        data[k] = {**data.get(k, {}), **v}
    return parse_config(data, path="test.toml")


class Notifications:
    """The receiving end of NOTIFY_SOCKET (an abstract-namespace datagram
    socket), read continuously like systemd does (the kernel queues only ~10
    datagrams)."""

    def __init__(self):
        self.name = f"@edgecomp-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def drain(self):
        time.sleep(0.06)
        return list(self.messages)

    def keys(self):
        return [line for _, m in self.drain() for line in m.strip().splitlines()]

    def close(self):
        self._stop.set()
        self._thread.join(1)
        self.sock.close()


class Running:
    """A daemon in a thread, plus the planner / controller on the same bus."""

    def __init__(self, cfg, loader, *, bus_factory=None, notify=None):
        self.log_stream = io.StringIO()
        self.daemon = Daemon(cfg, loader=loader, bus_factory=bus_factory, notify=notify or SdNotify(address=""),
                             log=JsonLog(self.log_stream, level="debug", threaded=False))
        self.daemon.start()
        self.thread = threading.Thread(target=self.daemon.run, daemon=True)
        self.thread.start()
        self.bus = can.Bus(interface="virtual", channel=cfg.source.bus.channel)
        self.enc = FrameEncoder()
        self.asm = FrameAssembler(dof=6, accept=(MsgKind.COMMAND_JOINT, MsgKind.STATUS), timeout_s=0.5)
        self.statuses = []
        self.sent = 0

    def send_frames(self, frames):
        for can_id, data in frames:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.sent += 1

    def send_msgs(self, msgs):
        for m in msgs:
            self.bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False,
                                      is_error_frame=m.is_error_frame, is_remote_frame=m.is_remote_frame,
                                      dlc=len(m.data)))
            self.sent += 1

    def command(self, timeout_s=1.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            r = self.bus.recv(0.05)
            if r is None:
                continue
            res = self.asm.feed_message(r)
            if isinstance(res, JointCommand):
                return res
            if isinstance(res, (StatusSummary, StatusCount)):
                self.statuses.append(res)
        return None

    def commands_until_quiet(self, quiet_s=0.3):
        out = []
        while True:
            c = self.command(quiet_s)
            if c is None:
                return out
            out.append(c)

    def stop(self):
        self.daemon.request_stop()
        self.thread.join(10)
        self.bus.shutdown()
        assert not self.thread.is_alive()

    def log_records(self):
        return [json.loads(line) for line in self.log_stream.getvalue().splitlines()]


def lockstep(run, q):
    """Send each target and wait for its command; the commands (or None)."""
    out = []
    for qi in q:
        run.send_frames(run.enc.joint_target(qi))
        out.append(run.command())
    return out


@pytest.fixture
def channel():
    return f"edgecomp-daemon-{uuid.uuid4().hex}"


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    pytest.importorskip("onnx", reason="the test models are built with onnx.helper (train extra)")
    from test_compensator import build_model, model_params

    d = tmp_path_factory.mktemp("models")
    a, b = d / "a.onnx", d / "b.onnx"
    a.write_bytes(build_model(model_params(seed=0)))
    b.write_bytes(build_model(model_params(seed=1)))
    return a, b


def test_round_trip_status_metrics_and_notify(channel, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    notes = Notifications()
    run = Running(config(channel), lambda path, robot: FakeComp(), notify=SdNotify(address=notes.name))
    try:
        q = Q[:150]
        got = lockstep(run, q)
        assert all(c is not None for c in got), run.daemon.pipeline.stats()
        np.testing.assert_allclose([c.q_rad for c in got], quantised(FakeComp().compensate(quantised(q))),
                                   rtol=0, atol=1e-15)
        time.sleep(0.3)
        p = run.daemon.pipeline.stats()
        assert p.frames_in == run.sent and p.balanced and p.commands_out == len(q)
        # status frames: the summary with state and commands, every counter page
        run.command(0.2)
        summ = [s for s in run.statuses if isinstance(s, StatusSummary)]
        assert summ[-1].state == State.COMPENSATING and summ[-1].commands_out == len(q)
        pages = {s.page for s in run.statuses if isinstance(s, StatusCount)}
        assert pages == {int(r) for r in DropReason} | {0x40 + int(c) for c in FaultCode if c}
        # Prometheus endpoint, and edgecomp status on it
        url = run.daemon.metrics.url
        samples = parse_prometheus_text(fetch(url))
        assert samples["edgecomp_commands_total"][()] == len(q)
        assert samples["edgecomp_frames_in_total"][()] == run.sent
        assert samples["edgecomp_healthy"][()] == 1
        r = subprocess.run([sys.executable, "-m", "edgecomp", "status", "--url", url, "--json"],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)
        assert st["state"] == "COMPENSATING" and st["commands_out"] == len(q) and st["healthy"]
    finally:
        run.stop()
    keys = notes.keys()
    notes.close()
    assert keys[0] == "READY=1" and keys[1].startswith("STATUS=")
    assert keys.count("WATCHDOG=1") >= 3
    assert "STOPPING=1" in keys and keys.index("STOPPING=1") > keys.index("WATCHDOG=1"), (len(keys), keys[-5:])
    events = [r["event"] for r in run.log_records()]
    assert events[:2] == ["starting", "ready"] and events[-1] == "stopped"


def test_faulty_stream_and_nan_model_forward_nothing_invalid(channel):
    run = Running(config(channel, safety={"max_slew_deg": 0.01, "recover_after_cycles": 5}),
                  lambda path, robot: NanComp())
    try:
        q = Q[:500]
        enc = FrameEncoder()
        msgs = mutate([m for qi in q for m in _msgs(enc, qi)], np.random.default_rng(7))
        # send at the planner's pace (the bus is not a queue of unlimited depth);
        # now and then the sender stalls 15 ms in the middle of a set: late frames
        for i in range(0, len(msgs), 3):
            if i % 150 == 0:
                run.send_msgs(msgs[i:i + 1])
                time.sleep(0.015)
                run.send_msgs(msgs[i + 1:i + 3])
            else:
                run.send_msgs(msgs[i:i + 3])
            time.sleep(0.0005)
        got = run.commands_until_quiet()
        p = run.daemon.pipeline.stats()
    finally:
        run.stop()
    assert p.frames_in == run.sent and p.balanced
    assert p.commands_out == len(got) > 300
    assert p.faults[FaultCode.MODEL_NONFINITE] > 0 and p.drops[DropReason.STALE] >= 3
    cmd = np.array([c.q_rad for c in got])
    assert np.isfinite(cmd).all()
    # every command is within the envelope around some original target
    tq = quantised(q)
    for c in cmd:
        d = np.abs(tq - c).max(axis=1)
        assert d.min() <= math.radians(2.0) + 1e-9


def _msgs(enc, qi):
    return [can.Message(arbitration_id=i, data=d, is_extended_id=False, timestamp=0.0)
            for i, d in enc.joint_target(qi)]


def test_sighup_garbage_model_keeps_the_old_one_then_a_good_one_is_swapped_in(channel, models, tmp_path):
    a, b = models
    live = tmp_path / "model.onnx"
    live.write_bytes(a.read_bytes())
    cfg = config(channel)
    cfg = type(cfg)(**{**cfg.__dict__, "model_path": live})
    run = Running(cfg, load_compensator)
    comp_a, comp_b = load_compensator(a, robot=cfg.robot), load_compensator(b, robot=cfg.robot)
    try:
        q = Q[:40]
        first = lockstep(run, q[:10])
        live.write_bytes(b"\x08\x07garbage, not a model" * 50)
        run.daemon.request_reload()
        time.sleep(0.05)
        run.daemon.wait_reload()
        second = lockstep(run, q[10:20])
        live.write_bytes(b.read_bytes())
        run.daemon.request_reload()
        time.sleep(0.05)
        run.daemon.wait_reload()
        time.sleep(0.05)
        third = lockstep(run, q[20:40])
        p = run.daemon.pipeline.stats()
        healthy = run.daemon.healthy()
    finally:
        run.stop()
    assert healthy and all(c is not None for c in first + second + third)
    assert run.daemon.reloads == {"ok": 1, "failed": 1}
    assert p.faults[FaultCode.MODEL_RELOAD_FAILED] == 1
    exp_a = quantised(comp_a.compensate(quantised(q)))
    exp_b = quantised(comp_b.compensate(quantised(q)))
    got = np.array([c.q_rad for c in first + second + third])
    np.testing.assert_allclose(got[:20], exp_a[:20], atol=1e-12)  # the old model stayed
    np.testing.assert_allclose(got[21:], exp_b[21:], atol=1e-12)  # the new one is in use
    recs = run.log_records()
    failed = [r for r in recs if r["event"] == "reload_failed"]
    assert len(failed) == 1 and str(live) in failed[0]["error"]
    assert any(r["event"] == "reload_done" for r in recs)


class FlakyBus(VirtualBus):
    """A virtual bus whose receive raises once ``FAIL`` is set (an adapter unplugged)."""

    FAIL = threading.Event()
    opened: list = []

    def __init__(self, *a, **kw):
        kw.pop("interface", None)
        if FlakyBus.FAIL.is_set() and FlakyBus.refuse_open:
            raise can.CanInitializationError("injected: no such device")
        super().__init__(*a, **kw)
        FlakyBus.opened.append(self)
        self.generation = len(FlakyBus.opened)

    refuse_open = False

    def _recv_internal(self, timeout):
        if FlakyBus.FAIL.is_set() and self.generation == 1:
            time.sleep(0.005)
            raise can.CanOperationError("injected: interface went down")
        return super()._recv_internal(timeout)


def test_bus_error_mid_run_the_daemon_reconnects_and_carries_on(channel):
    FlakyBus.FAIL.clear()
    FlakyBus.opened = []
    FlakyBus.refuse_open = False
    run = Running(config(channel), lambda path, robot: FakeComp(), bus_factory=FlakyBus)
    try:
        q = Q[:60]
        before = lockstep(run, q[:20])
        FlakyBus.FAIL.set()  # the first bus fails; the reconnected one works
        deadline = time.monotonic() + 5
        while run.daemon.src_bus.counters().reconnects < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        after = lockstep(run, q[20:])
        p = run.daemon.pipeline.stats()
        c = run.daemon.src_bus.counters()
    finally:
        run.stop()
    assert all(x is not None for x in before + after)
    assert c.notifier_deaths >= 1 and c.reconnects >= 1
    assert p.faults[FaultCode.BUS_ERROR] >= 1 and p.balanced
    np.testing.assert_allclose([x.q_rad for x in after], quantised(FakeComp().compensate(quantised(q[20:]))),
                               atol=1e-15)
    assert any(r["event"] == "bus_error" for r in run.log_records())


def test_no_watchdog_while_the_bus_is_down(channel, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # a ping every 50 ms while healthy
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    FlakyBus.FAIL.clear()
    FlakyBus.opened = []
    FlakyBus.refuse_open = True  # once failed, the bus cannot be reopened
    notes = Notifications()
    run = Running(config(channel), lambda path, robot: FakeComp(), bus_factory=FlakyBus,
                  notify=SdNotify(address=notes.name))
    try:
        time.sleep(0.3)
        healthy_pings = notes.keys().count("WATCHDOG=1")
        FlakyBus.FAIL.set()
        time.sleep(0.2)
        assert not run.daemon.healthy()
        t_cut = time.monotonic()
        time.sleep(0.5)
        down = [m for t, m in notes.drain() if t > t_cut and "WATCHDOG=1" in m]
        samples = parse_prometheus_text(fetch(run.daemon.metrics.url))
        FlakyBus.FAIL.clear()  # the device is back
        FlakyBus.refuse_open = False
        deadline = time.monotonic() + 5
        while not run.daemon.healthy() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        back = notes.keys().count("WATCHDOG=1")
    finally:
        run.stop()
        notes.close()
    assert healthy_pings >= 3
    assert down == []  # unhealthy: systemd's watchdog would restart it
    assert samples["edgecomp_healthy"][()] == 0
    assert samples["edgecomp_active_fault"] == {(("code", "BUS_ERROR"),): int(FaultCode.BUS_ERROR)}
    assert back >= 2


def test_modbus_source_mbpoll_writes_a_target_and_reads_the_command(tmp_path):
    from test_modbus import f32, mbpoll_read, run_mbpoll

    import shutil

    from drivers import modbus_server as ms

    mbpoll = shutil.which("mbpoll")
    assert mbpoll, "mbpoll is required (apt-get install -y mbpoll)"
    cfg = parse_config({"robot": ROBOT, "model": "m.onnx", "source": {"kind": "modbus", "port": 0},
                        "safety": {"ramp_in": False}, "status": {"port": 0},
                        "cycle": {"deadline_s": 0.05}}, path="modbus.toml")
    d = Daemon(cfg, loader=lambda path, robot: FakeComp(), notify=SdNotify(address=""),
               log=JsonLog(io.StringIO(), threaded=False))
    d.start()
    th = threading.Thread(target=d.run, daemon=True)
    th.start()
    try:
        port = d.server.port
        q_deg = [12.5, -45.125, 90.0001, -17.99, 30.333, 80.5]
        assert run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ms.HR_TARGET_KIND), "127.0.0.1", "1")[0] == 0
        code, out = run_mbpoll(mbpoll, port, "-t", "4:float", "-B", "-r", str(ms.HR_TARGET_VALUES), "127.0.0.1",
                               "--", *map(str, q_deg))
        assert code == 0, out
        assert run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ms.HR_COMMIT), "127.0.0.1", "7")[0] == 0
        deadline = time.monotonic() + 5
        head = []
        while time.monotonic() < deadline:
            head = [int(v) for v in mbpoll_read(mbpoll, port, ms.OUT_SEQ_ECHO, 2, "4")]
            if head[0] == 7:
                break
            time.sleep(0.05)
        got = mbpoll_read(mbpoll, port, ms.OUT_Q_CMD, 6, "4:float")
        # a commit with a NaN value is rejected and counted as a drop
        run_mbpoll(mbpoll, port, "-t", "4:float", "-B", "-r", str(ms.HR_TARGET_VALUES), "127.0.0.1", "--", "nan")
        run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ms.HR_COMMIT), "127.0.0.1", "8")
        time.sleep(0.2)
        drops = mbpoll_read(mbpoll, port, ms.OUT_DROP_COUNTS + 2 * (int(DropReason.OUT_OF_RANGE) - 1), 1, "4:int")
        p = d.pipeline.stats()
    finally:
        d.request_stop()
        th.join(10)
    assert head[0] == 7 and head[1] & 0x0F == State.COMPENSATING and head[1] & ms.STATUS_OUTPUT_VALID, p
    q = np.radians([f32(v) for v in q_deg])
    expected = np.degrees(FakeComp().compensate_one(q))
    np.testing.assert_allclose(got, expected, rtol=2e-6)  # float32 on the wire, 6 digits from mbpoll
    assert drops == [1] and p.frames_in == 2 and p.balanced and p.commands_out == 1


# ---------------------------------------------------------------------------
# two processes: planner/controller <- slcan over a socat pty pair -> edgecomp run
# ---------------------------------------------------------------------------


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_over_slcan_on_a_socat_pty_pair(tmp_path, models):
    import os
    import shutil
    import signal

    pytest.importorskip("serial", reason="python-can's slcan interface needs pyserial (runtime extra)")
    socat = shutil.which("socat")
    assert socat, "socat is required (apt-get install -y socat)"
    a_model, _ = models
    live = tmp_path / "model.onnx"
    live.write_bytes(a_model.read_bytes())
    pa, pb = tmp_path / "planner.pty", tmp_path / "daemon.pty"
    relay = subprocess.Popen([socat, f"pty,raw,echo=0,link={pa}", f"pty,raw,echo=0,link={pb}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    notes = Notifications()
    proc = None
    bus = None
    try:
        deadline = time.monotonic() + 5
        while not (pa.exists() and pb.exists()) and time.monotonic() < deadline:
            time.sleep(0.02)
        port = _free_port()
        (tmp_path / "c.toml").write_text(f"""
robot = "{ROBOT}"
model = "model.onnx"
[source]
kind = "can"
interface = "slcan"
channel = "{pb}"
send_timeout_s = 0.05          # a serial port: never write half a line
reconnect_initial_s = 0.05
[cycle]
deadline_s = 0.05
[safety]
ramp_in = false
max_correction_deg = 2.0
max_correction_mm = 50.0
max_slew_deg = 1.0
[status]
port = {port}
""")
        env = {**os.environ, "NOTIFY_SOCKET": notes.name, "WATCHDOG_USEC": "500000", "PYTHONUNBUFFERED": "1"}
        env.pop("WATCHDOG_PID", None)
        proc = subprocess.Popen([sys.executable, "-m", "edgecomp", "run", "--config", str(tmp_path / "c.toml")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
        reader.start()
        deadline = time.monotonic() + 20
        while "READY=1" not in notes.keys() and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        assert "READY=1" in notes.keys()

        bus = can.Bus(interface="slcan", channel=str(pa), sleep_after_open=0)
        enc = FrameEncoder()
        asm = FrameAssembler(dof=6, accept=(MsgKind.COMMAND_JOINT, MsgKind.STATUS), timeout_s=0.5)

        def lockstep_slcan(qs):
            out = []
            for qi in qs:
                for can_id, data in enc.joint_target(qi):
                    bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), timeout=1.0)
                got, end = None, time.monotonic() + 2.0
                while got is None and time.monotonic() < end:
                    r = bus.recv(0.1)
                    res = asm.feed_message(r) if r is not None else None
                    if isinstance(res, JointCommand):
                        got = res
                out.append(got)
            return out

        q = Q[:60]
        first = lockstep_slcan(q[:20])
        # a bus error mid-run: a line the slcan parser chokes on kills the daemon's receive thread
        bus.serialPortOrig.write(b"t1ZZ8\r")
        # wait for the daemon to see the error and reconnect (back-off is longer on a loaded machine)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            s = parse_prometheus_text(fetch(f"http://127.0.0.1:{port}/metrics"))
            if s.get("edgecomp_can_reconnects_total", {}).get((("bus", "source"),), 0) >= 1:
                break
            time.sleep(0.1)
        time.sleep(0.2)
        second = lockstep_slcan(q[20:40])
        # SIGHUP with a garbage model file: the old model stays
        live.write_bytes(os.urandom(3000))
        proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 10
        while not any('"reload_failed"' in ln for ln in lines) and time.monotonic() < deadline:
            time.sleep(0.05)
        third = lockstep_slcan(q[40:60])
        time.sleep(0.3)  # the metrics page is a snapshot, refreshed every 100 ms
        samples = parse_prometheus_text(fetch(f"http://127.0.0.1:{port}/metrics"))
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(15)
        reader.join(5)
    finally:
        if bus is not None:
            bus.shutdown()
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5)
        relay.terminate()
        relay.wait(5)
        keys = notes.keys()
        notes.close()
    assert rc == 0
    comp = load_compensator(a_model, robot=parse_config(
        {"robot": ROBOT, "model": "x", "source": {"kind": "modbus"}}, path="x").robot)
    got = first + second + third
    assert all(g is not None for g in got), [i for i, g in enumerate(got) if g is None]
    np.testing.assert_allclose([g.q_rad for g in got], quantised(comp.compensate(quantised(q))), atol=1e-12)
    assert samples["edgecomp_can_notifier_deaths_total"][(("bus", "source"),)] >= 1
    assert samples["edgecomp_can_reconnects_total"][(("bus", "source"),)] >= 1
    assert samples["edgecomp_faults_total"][(("code", "MODEL_RELOAD_FAILED"),)] == 1
    assert samples["edgecomp_commands_total"][()] == 60
    recs = [json.loads(ln) for ln in lines]  # every stdout line is a JSON record
    events = [r["event"] for r in recs]
    assert "reload_failed" in events and "bus_error" in events and events[-1] == "stopped"
    assert "WATCHDOG=1" in keys and "STOPPING=1" in keys


def test_status_command_exit_codes(capsys):
    from edgecomp.cli import main

    port = _free_port()  # nobody listens there
    assert main(["status", "--url", f"http://127.0.0.1:{port}/metrics"]) == 1
    assert "no daemon answers" in capsys.readouterr().err
    assert main(["status", "--url", "ftp://127.0.0.1/metrics"]) == 2
