"""``edgecomp run``: the edge daemon around :class:`runtime.pipeline.Pipeline`.

One thread runs the control loop (:meth:`Daemon.step`): it waits for input
on the source (a blocking receive with a short timeout is the only wait),
feeds every frame or Modbus commit to the pipeline, which computes and sends
the command at once, and then does the housekeeping, all of it bounded and
non-blocking:

* expire incomplete frame sets; count receive-queue overflow (``OVERFLOW``),
  Modbus commits the server rejected, bus errors (``BUS_ERROR``) and input
  timeouts (``INPUT_TIMEOUT``) into the pipeline's totals;
* status frames on the CAN sink (``drivers.can_protocol`` status pages: the
  summary every ``status.can_period_s``, the counter pages in between) and
  the Modbus output block;
* ``WATCHDOG=1`` to systemd every half watchdog interval, **only while
  healthy** (:meth:`Daemon.healthy`: model loaded, every bus connected, every
  server running, the loop itself alive); ``STATUS=`` when it changes;
* a SIGHUP reload finished in the background: the new model (loaded and
  self-tested in a thread, never on the loop) is swapped in between two
  commands; on failure the old one stays and ``MODEL_RELOAD_FAILED`` is
  counted;
* the Prometheus page (``/metrics`` on localhost) refreshed for the HTTP thread.

With ``[imu] enabled = true`` the source-bus frames with IDs 0x130-0x13F go to
an :class:`drivers.imu_frames.ImuFrameAssembler` instead of the pipeline;
every complete sample is fed to the :class:`runtime.imu.DriftTrim`
(``update``), which is the pipeline's trim hook (``trim`` per command). IMU
frames the assembler drops are counted under their ``DropReason`` in the
pipeline's totals (like receive-queue overflow); the trim state and alarm are
in the status text and on the Prometheus page (``edgecomp_imu_trim_*``).
Disabled, IMU frames are ``UNKNOWN_ID`` like any other foreign frame.

Other threads: python-can's Notifier and the bus supervisor
(:class:`drivers.can_bus.CanBus`: bounded queue, reconnect with back-off),
the Modbus server's asyncio loop, the HTTP server, the JSON log writer and
the model reload. None of them touches the pipeline.

Signals: SIGTERM / SIGINT stop cleanly (``STOPPING=1``, transports closed,
exit 0); SIGHUP reloads the model. A latched ``HOLD`` or ``STOPPED`` state
still counts as healthy: it is a safe state the daemon chose, and a watchdog
restart would silently resume compensating; restart the service to clear it.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import queue
import signal
import sys
import threading
import time
from typing import Callable

from drivers.can_bus import CanBus
from drivers.errors import TransportError
from drivers.imu_frames import ImuFrameAssembler
from drivers.messages import DropReason, FaultCode, State
from drivers.modbus_server import ModbusTargetServer

from .config import CanEndpoint, DaemonConfig
from .jsonlog import JsonLog
from .metrics import MetricsServer, prometheus_text
from .pipeline import latency_percentiles, pipeline_from_config
from .sdnotify import SdNotify, watchdog_interval_s
from .sinks import CanCommandSink, ModbusCommandSink, StatusPager

__all__ = ["Daemon", "load_compensator", "load_imu_estimator"]

_IMU_ID_LO, _IMU_ID_HI = 0x130, 0x13F  # the IMU frames' ID range (drivers/imu_frames.py)

_WAIT_S = 0.002  # longest wait for input before housekeeping
_METRICS_PERIOD_S = 0.1
_MODBUS_STATUS_PERIOD_S = 0.05
_STATUS_TEXT_PERIOD_S = 1.0
_SUMMARY_PERIOD_S = 60.0
_LOOP_STALL_S = 1.0
_SWITCH_INTERVAL_S = 0.0005
_HOUSEKEEPING_PERIOD_S = 0.001


def load_compensator(path, *, robot):
    """Load and self-test a model (the default loader of :class:`Daemon`)."""
    from .compensator import Compensator

    return Compensator.load(path, robot=robot, selftest=True)


def load_imu_estimator(path):
    """Load (and, for ONNX, self-test) the IMU estimator (the default ``imu_loader``)."""
    from .imu import load_estimator

    return load_estimator(path)


class Daemon:
    """The edge daemon.

    Parameters
    ----------
    config : DaemonConfig
    loader : callable(path, *, robot) -> compensator, optional
        Loads and self-tests a model; default :func:`load_compensator`.
        Raises on failure.
    bus_factory : callable(**kwargs) -> can.BusABC, optional
        Opens CAN buses (tests inject failing buses); default ``can.Bus``.
    notify : SdNotify, optional
        Default: from ``$NOTIFY_SOCKET``.
    log : JsonLog, optional
        Default: JSON lines on stdout at the config's level.
    clock : callable() -> float
        The clock of frame timestamps (python-can's ``time.time``).
    imu_loader : callable(path) -> estimator, optional
        Loads the IMU estimator when ``imu.enabled``; default
        :func:`load_imu_estimator`. Raises on failure.
    """

    def __init__(self, config: DaemonConfig, *, loader: Callable | None = None, bus_factory=None,
                 notify: SdNotify | None = None, log: JsonLog | None = None,
                 clock: Callable[[], float] = time.time, imu_loader: Callable | None = None):
        self.config = config
        self._imu_loader = imu_loader or load_imu_estimator
        self.imu_trim = None  # runtime.imu.DriftTrim when imu.enabled
        self._imu_asm: ImuFrameAssembler | None = None
        self.imu_errors = 0
        self._loader = loader or load_compensator
        self._bus_factory = bus_factory
        self.notify = notify if notify is not None else SdNotify()
        self.log = log if log is not None else JsonLog(level=config.log.level)
        self._clock = clock
        self._mono = time.monotonic
        self.pipeline = None
        self.compensator = None
        self.src_bus: CanBus | None = None
        self.sink_bus: CanBus | None = None
        self.server: ModbusTargetServer | None = None  # source server
        self.out_server: ModbusTargetServer | None = None  # sink server (may be the same)
        self.metrics: MetricsServer | None = None
        self._buses: dict[str, CanBus] = {}
        self._servers: list[ModbusTargetServer] = []
        self._stop = threading.Event()
        self._reload_requested = threading.Event()
        self._reload_thread: threading.Thread | None = None
        self._reload_results: queue.Queue = queue.Queue(maxsize=4)
        self.reloads = {"ok": 0, "failed": 0}
        self._started = False
        self._closed = False
        self._snapshot = None

    # -- life cycle -------------------------------------------------------------

    def _new_bus(self, cfg) -> CanBus:
        bus = CanBus(cfg, bus_factory=self._bus_factory)
        if not bus.open():
            self.log.warning("bus_unavailable", interface=cfg.interface, channel=str(cfg.channel),
                             error=bus.last_error, retry_in_s=bus.next_attempt_in_s)
        return bus

    def _model_info(self) -> dict:
        c = self.compensator
        return {"path": str(getattr(c, "path", self.config.model_path)), "kind": str(getattr(c, "kind", "?")),
                "robot": str(getattr(c, "robot_name", self.config.robot.name))}

    def start(self) -> None:
        """Load the model, open the transports, start the endpoints, send READY.

        Raises
        ------
        runtime.errors.ModelError
            The model or (``imu.enabled``) the IMU estimator cannot be
            loaded (nothing else is started).
        drivers.errors.TransportError
            A Modbus server cannot listen. (A CAN bus that cannot be opened
            is not an error: it is retried with back-off, and the daemon is
            unhealthy until it is up.)
        """
        cfg = self.config
        self.log.info("starting", config=str(cfg.path), robot=cfg.robot.name, model=str(cfg.model_path),
                      pid=os.getpid(), on_fault=cfg.safety.on_fault)
        try:
            self.compensator = self._loader(cfg.model_path, robot=cfg.robot)
        except Exception as exc:
            self.log.error("model_load_failed", model=str(cfg.model_path), error=str(exc))
            raise
        if cfg.imu.enabled:
            self._start_imu()
        try:
            self._open_transports()
        except Exception:
            self._close_transports()
            raise
        self.pipeline = pipeline_from_config(cfg, self.compensator, self.sink, live=True, clock=self._clock,
                                             on_event=self._on_event, trim=self.imu_trim)
        if isinstance(self.sink, ModbusCommandSink):
            p = self.pipeline
            self.sink.status = lambda: (p.envelope.state, self._active_fault(p.envelope.active_fault),
                                        p.commands_out)
        self._status_bus = self.sink_bus or self.src_bus
        self._pager = StatusPager(cfg.status.can_period_s)
        if isinstance(self.sink, CanCommandSink):
            self._status_sink = self.sink  # status frames on the command bus
        else:
            self._status_sink = CanCommandSink(self.src_bus) if self.src_bus is not None else None
        now = self._mono()
        self._wd_interval = watchdog_interval_s()
        self._next_wd = now
        self._next_hk = now
        self._next_metrics = now
        self._next_modbus = now
        self._next_status_text = now + _STATUS_TEXT_PERIOD_S
        self._next_summary = now + _SUMMARY_PERIOD_S
        self._loop_t = now
        self._seen = {"overflow": {}, "bus_errors": {}, "rejected": {}, "qoverflow": {}, "imu": {}}
        self._targets_seen = 0
        self._last_target_t = None
        self._input_timed_out = False
        self._last_status_text = ""
        self._refresh_metrics()
        if cfg.status.enabled:
            self.metrics = MetricsServer(cfg.status.host, cfg.status.port, text=self.metrics_text,
                                         healthy=self.healthy)
            try:
                self.metrics.start()
            except OSError as exc:
                self._close_transports()
                raise TransportError(f"status: cannot listen on {cfg.status.host}:{cfg.status.port}: {exc}") from None
        # Latency: a thread waiting for the GIL (the loop, when a frame arrives
        # while the HTTP or log thread runs Python code) waits up to the switch
        # interval, 5 ms by default: make it 0.5 ms. Objects made at start-up
        # are moved out of the collector's way.
        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        gc.collect()
        gc.freeze()
        self._started = True
        status = self._status_text()
        self.notify.ready(status)
        self._last_status_text = status
        self.log.info("ready", status=status, metrics=self.metrics.url if self.metrics else None,
                      watchdog_s=self._wd_interval, model=self._model_info(),
                      modbus_port=self.server.port if self.server else None)

    def _start_imu(self) -> None:
        import numpy as np

        from .imu import DriftTrim

        cfg = self.config
        try:
            est = self._imu_loader(cfg.imu.model_path)
        except Exception as exc:
            self.log.error("imu_load_failed", model=str(cfg.imu.model_path), error=str(exc))
            raise
        # the estimator's frame is the robot base (docs/imu.md), like the Cartesian targets
        robot = dataclasses.replace(cfg.robot, T_world_base=np.eye(4))
        self.imu_trim = DriftTrim(robot, est, cfg.imu.trim)
        src = cfg.source
        self._imu_asm = ImuFrameAssembler(timeout_s=src.assembly_timeout_s, max_counter_delta=src.max_counter_delta,
                                          resync_after_s=src.resync_after_s)  # the source's frame rules
        self.log.info("imu_loaded", model=str(cfg.imu.model_path), window=getattr(est, "window", None),
                      trim_enabled=cfg.imu.trim.enabled, max_trim_mm=cfg.imu.trim.max_trim_mm)

    def _feed_imu(self, msg) -> None:
        r = self._imu_asm.feed(msg.arbitration_id, msg.data, msg.timestamp)
        if r is None or r.__class__ is DropReason:
            return  # drops are counted in the housekeeping
        try:
            self.imu_trim.update(r.features, r.timestamp)
        except Exception as exc:  # noqa: BLE001 - the trim must never stop the loop
            self.imu_errors += 1
            if self.imu_errors == 1:
                self.log.error("imu_update_failed", error=repr(exc))

    def _open_transports(self) -> None:
        cfg = self.config
        src, snk = cfg.source, cfg.sink
        if isinstance(src, CanEndpoint):
            self.src_bus = self._new_bus(src.bus)
            self._buses["source"] = self.src_bus
        else:
            self.server = ModbusTargetServer(src.server)
            self.server.start()
            self._servers.append(self.server)
        if isinstance(snk, CanEndpoint):
            if snk.shared:
                self.sink_bus = self.src_bus
            else:
                self.sink_bus = self._new_bus(snk.bus)
                self._buses["sink"] = self.sink_bus
            self.sink = CanCommandSink(self.sink_bus, timeout_s=snk.send_timeout_s)
        else:
            if snk.shared:
                self.out_server = self.server
            else:
                self.out_server = ModbusTargetServer(snk.server)
                self.out_server.start()
                self._servers.append(self.out_server)
            self.sink = ModbusCommandSink(self.out_server)

    def _close_transports(self) -> None:
        for bus in self._buses.values():
            try:
                bus.close()
            except Exception:
                pass
        for s in self._servers:
            try:
                s.stop()
            except Exception:
                pass

    def request_stop(self) -> None:
        """Stop the loop (signal-safe)."""
        self._stop.set()

    def request_reload(self) -> None:
        """Reload the model in the background (signal-safe)."""
        self._reload_requested.set()

    def install_signal_handlers(self) -> None:
        """SIGTERM / SIGINT: stop; SIGHUP: reload. Main thread only."""
        signal.signal(signal.SIGTERM, lambda *_: self.request_stop())
        signal.signal(signal.SIGINT, lambda *_: self.request_stop())
        signal.signal(signal.SIGHUP, lambda *_: self.request_reload())

    def run(self) -> int:
        """Run until :meth:`request_stop`; returns the exit status (0)."""
        if not self._started:
            self.start()
        try:
            while not self._stop.is_set():
                self.step()
        finally:
            self.close()
        return 0

    def close(self) -> None:
        """STOPPING, then close everything. Idempotent."""
        if self._closed:
            return
        self._closed = True
        stats = self.pipeline.stats() if self.pipeline is not None else None
        self.notify.stopping("stopping")
        if stats is not None:
            self.log.info("stopping", **self._summary(stats))
        if self.metrics is not None:
            self.metrics.stop()
        self._close_transports()
        t = self._reload_thread
        if t is not None:
            t.join(timeout=5.0)
        self.log.info("stopped")
        self.log.close()
        self.notify.close()
        if self._started:
            sys.setswitchinterval(self._old_switch)
            gc.unfreeze()

    # -- the loop ---------------------------------------------------------------

    def step(self, timeout_s: float = _WAIT_S) -> int:
        """One loop iteration: wait up to ``timeout_s`` for input, process
        what came, housekeeping. Returns the number of inputs processed."""
        p = self.pipeline
        n = 0
        if self.src_bus is not None:
            imu = self._imu_asm
            msg = self.src_bus.recv(timeout_s)
            while msg is not None:
                if (imu is not None and _IMU_ID_LO <= msg.arbitration_id <= _IMU_ID_HI and not msg.is_extended_id
                        and not msg.is_error_frame and not msg.is_remote_frame):
                    self._feed_imu(msg)
                else:
                    p.feed_frame(msg)
                n += 1
                if n >= 256:
                    break
                msg = self.src_bus.recv(0.0)
        else:
            tgt = self.server.get_target(timeout_s)
            while tgt is not None:
                p.feed_target(tgt)
                n += 1
                if n >= 64:
                    break
                tgt = self.server.get_target(0.0)
        self._housekeeping()
        return n

    def _delta(self, kind: str, key, value: int) -> int:
        last = self._seen[kind].get(key, 0)
        self._seen[kind][key] = value
        return value - last

    def _housekeeping(self) -> None:
        now_mono = self._mono()
        self._loop_t = now_mono
        if now_mono < self._next_hk:  # at most once a millisecond: the loop wakes per frame
            return
        self._next_hk = now_mono + _HOUSEKEEPING_PERIOD_S
        p = self.pipeline
        now = self._clock()
        p.poll(now)
        if self._imu_asm is not None:  # IMU frames dropped: in the totals under their reason
            self._imu_asm.poll(now)
            for reason, v in self._imu_asm.drop_counts.items():
                d = self._delta("imu", reason, v)
                if d:
                    p.count_external(reason, d)
        # inputs lost or refused before the pipeline saw them; bus errors
        for name, bus in self._buses.items():
            c = bus.counters()
            d = self._delta("overflow", name, c.rx_overflow)
            if d:
                p.count_external(DropReason.OVERFLOW, d)
            d = self._delta("bus_errors", name, c.bus_errors)
            if d:
                p.count_fault(FaultCode.BUS_ERROR, d)
                self.log.warning("bus_error", bus=name, error=bus.last_error, bus_errors=c.bus_errors,
                                 reconnects=c.reconnects)
        if self.server is not None:
            c = self.server.counters()
            for reason, v in c.commits_rejected.items():
                d = self._delta("rejected", reason, v)
                if d:
                    p.count_external(reason, d)
            d = self._delta("qoverflow", "q", c.target_queue_overflow)
            if d:
                p.count_external(DropReason.OVERFLOW, d)
        # input timeout (reported, not a reason to change the commands)
        if p.targets_in != self._targets_seen:
            self._targets_seen = p.targets_in
            self._last_target_t = now_mono
            if self._input_timed_out:
                self._input_timed_out = False
                self.log.info("input_resumed")
        elif (self._last_target_t is not None and not self._input_timed_out
              and now_mono - self._last_target_t > self.config.cycle.input_timeout_s):
            self._input_timed_out = True
            p.count_fault(FaultCode.INPUT_TIMEOUT)
            self.log.warning("input_timeout", after_s=self.config.cycle.input_timeout_s)
        # model reload
        if self._reload_requested.is_set():
            self._reload_requested.clear()
            self._start_reload()
        self._finish_reload()
        # status outputs
        if self._status_sink is not None:
            pages = self._pager.due(now_mono)
            if pages:
                st = self._reported(p.stats(latency=False))
                for page in pages:
                    self._status_sink.send_status(page, st)
        if isinstance(self.sink, ModbusCommandSink) and now_mono >= self._next_modbus:
            self._next_modbus = now_mono + _MODBUS_STATUS_PERIOD_S
            self.sink.send_status(self._reported(p.stats(latency=False)))
        if now_mono >= self._next_metrics:
            self._next_metrics = now_mono + _METRICS_PERIOD_S
            self._refresh_metrics()
        if self._wd_interval and now_mono >= self._next_wd:
            if self.healthy():
                self.notify.watchdog()
                self._next_wd = now_mono + self._wd_interval / 2.0
        if now_mono >= self._next_status_text:
            self._next_status_text = now_mono + _STATUS_TEXT_PERIOD_S
            text = self._status_text()
            if text != self._last_status_text:
                self._last_status_text = text
                self.notify.status(text)
        if now_mono >= self._next_summary:
            self._next_summary = now_mono + _SUMMARY_PERIOD_S
            self.log.info("summary", **self._summary(p.stats()))

    # -- reload -----------------------------------------------------------------

    def _start_reload(self) -> None:
        if self._reload_thread is not None and self._reload_thread.is_alive():
            self._reload_requested.set()  # once the running one is done
            return
        path, robot = self.config.model_path, self.config.robot
        self.log.info("reload_started", model=str(path))

        def work():
            try:
                comp = self._loader(path, robot=robot)
            except Exception as exc:  # noqa: BLE001 - reported, the old model stays
                self._reload_results.put(("failed", exc))
            else:
                self._reload_results.put(("ok", comp))

        self._reload_thread = threading.Thread(target=work, name="model-reload", daemon=True)
        self._reload_thread.start()

    def _finish_reload(self) -> None:
        if self._reload_thread is None:
            return
        try:
            result, value = self._reload_results.get_nowait()
        except queue.Empty:
            return
        if result == "ok":
            try:
                self.pipeline.set_compensator(value)
            except (TypeError, ValueError) as exc:
                result, value = "failed", exc
            else:
                self.compensator = value
                self.reloads["ok"] += 1
                self.log.info("reload_done", model=self._model_info())
                return
        self.reloads["failed"] += 1
        self.pipeline.count_fault(FaultCode.MODEL_RELOAD_FAILED)
        self.log.error("reload_failed", model=str(self.config.model_path), error=str(value),
                       kept=self._model_info())

    def wait_reload(self, timeout_s: float = 10.0) -> None:
        """Block until a running reload finished (tests)."""
        t = self._reload_thread
        if t is not None:
            t.join(timeout_s)

    # -- health and reporting -----------------------------------------------------

    def healthy(self) -> bool:
        """Model loaded, every bus connected, every server running, loop alive."""
        if not self._started or self._closed or self.compensator is None:
            return False
        if any(not b.connected for b in self._buses.values()):
            return False
        if any(s._thread is None or not s._thread.is_alive() for s in self._servers):
            return False
        return self._mono() - self._loop_t < _LOOP_STALL_S

    def _active_fault(self, envelope_fault: FaultCode) -> FaultCode:
        if envelope_fault != FaultCode.NONE:
            return envelope_fault
        if any(not b.connected for b in self._buses.values()):
            return FaultCode.BUS_ERROR
        if self._input_timed_out:
            return FaultCode.INPUT_TIMEOUT
        return FaultCode.NONE

    def _reported(self, stats):
        fault = self._active_fault(stats.active_fault)
        return stats if fault == stats.active_fault else dataclasses.replace(stats, active_fault=fault)

    def _summary(self, s) -> dict:
        return {"state": s.state.name, "active_fault": self._active_fault(s.active_fault).name,
                "frames_in": s.frames_in, "frames_forwarded": s.frames_forwarded,
                "frames_pending": s.frames_pending,
                "dropped": {r.name: v for r, v in s.drops.items() if v},
                "unsent": {k: v for k, v in s.unsent.items() if v},
                "faults": {c.name: v for c, v in s.faults.items() if v},
                "commands_out": s.commands_out, "latency_p50_us": s.latency_p50_us,
                "latency_p99_us": s.latency_p99_us, **self._imu_summary()}

    def _imu_summary(self) -> dict:
        tr = self.imu_trim
        if tr is None:
            return {}
        u = tr.trim_m
        return {"imu": {"trim_state": tr.state.name, "alarm": tr.alarm, "trim_mm": float((u @ u) ** 0.5) * 1e3,
                        "alarms": tr.alarm_count, "faults": {f.name: v for f, v in tr.faults.items() if v},
                        "samples": self._imu_asm.samples_out, "monitor_over": tr.monitor.count_over}}

    def _status_text(self) -> str:
        p = self.pipeline
        s = p.stats(latency=False)
        fault = self._active_fault(s.active_fault)
        text = f"{s.state.name.lower()}: {s.commands_out} commands, {s.frames_dropped} frames dropped"
        if fault != FaultCode.NONE:
            text += f", fault {fault.name}"
        if self.imu_trim is not None:
            text += f", imu trim {self.imu_trim.state.name.lower()}" + (" (alarm)" if self.imu_trim.alarm else "")
        if not self.healthy() and self._started:
            text += " (unhealthy)"
        return text

    def _refresh_metrics(self) -> None:
        # cheap on the loop (a few us): a snapshot; the HTTP thread renders it
        p = self.pipeline
        modbus = None
        if self.server is not None:
            c = self.server.counters()
            modbus = {"requests": c.requests, "commits_accepted": c.commits_accepted,
                      "commits_rejected": sum(c.commits_rejected.values()),
                      "target_queue_overflow": c.target_queue_overflow, "illegal_function": c.illegal_function}
        self._snapshot = (self._reported(p.stats(latency=False)), p.latency_samples(),
                          {name: b.counters() for name, b in self._buses.items()}, modbus,
                          dict(self.reloads), self._model_info(), self.healthy() if self._started else False,
                          {"log_dropped": self.log.dropped, "notify_errors": self.notify.errors,
                           **self._imu_gauges()})

    def _imu_gauges(self) -> dict:
        tr = self.imu_trim
        if tr is None:
            return {}
        u = tr.trim_m
        return {"imu_trim_state": int(tr.state), "imu_trim_alarm": int(tr.alarm),
                "imu_trim_mm": float((u @ u) ** 0.5) * 1e3}

    def metrics_text(self) -> str:
        """The Prometheus page of the last snapshot (rendered by the caller's thread)."""
        stats, lat, buses, modbus, reloads, model, healthy, extra = self._snapshot
        p50, p99, mx = latency_percentiles(lat)
        stats = dataclasses.replace(stats, latency_p50_us=p50, latency_p99_us=p99, latency_max_us=mx)
        return prometheus_text(stats, healthy=healthy, reloads=reloads, model=model,
                               can={k: dataclasses.asdict(v) for k, v in buses.items()}, modbus=modbus,
                               extra=extra)

    def _on_event(self, event: str, fields: dict) -> None:
        level = "warning" if event == "fault" else "info"
        if fields.get("state") == State.STOPPED.name:
            level = "error"
        self.log.log(level, event, **fields)
