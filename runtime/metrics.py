"""The daemon's counters as Prometheus text, served on localhost.

:func:`prometheus_text` renders a :class:`runtime.pipeline.PipelineStats`
(plus transport counters) in the Prometheus text exposition format 0.0.4;
:class:`MetricsServer` serves it at ``http://host:port/metrics`` (and
``/health``: 200 while healthy, 503 otherwise) from a thread of
:mod:`http.server`. The HTTP thread only reads a string the daemon's loop
refreshes, so it never touches the pipeline. :func:`parse_prometheus_text`
and :func:`fetch` are what ``edgecomp status`` uses.

Metric names (all prefixed ``edgecomp_``): ``up``, ``healthy``,
``state{state}``, ``active_fault{code}``, ``frames_in_total``,
``frames_forwarded_total``, ``frames_pending``,
``frames_dropped_total{reason}``, ``frames_unsent_total{reason}``,
``faults_total{code}``, ``targets_total``, ``commands_total``,
``counter_gaps_total``, ``slew_limited_total``, ``clipped_total``,
``latency_microseconds{quantile}``, ``model_reloads_total{result}``,
``model_info{path,kind,robot}``, and per transport ``can_<counter>_total{bus}``
and ``modbus_<counter>_total``.
"""

from __future__ import annotations

import http.client
import math
import re
import threading
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable, Mapping

from drivers.messages import DropReason, FaultCode, State

__all__ = ["prometheus_text", "parse_prometheus_text", "MetricsServer", "fetch", "CONTENT_TYPE"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _esc(v) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _num(v) -> str:
    v = float(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(int(v)) if v.is_integer() and abs(v) < 2**53 else repr(v)


class _Out:
    def __init__(self):
        self.lines: list[str] = []

    def metric(self, name: str, kind: str, help_: str, samples) -> None:
        self.lines.append(f"# HELP edgecomp_{name} {help_}")
        self.lines.append(f"# TYPE edgecomp_{name} {kind}")
        for labels, value in samples:
            lab = ",".join(f'{k}="{_esc(v)}"' for k, v in labels.items())
            self.lines.append(f"edgecomp_{name}{{{lab}}} {_num(value)}" if lab else f"edgecomp_{name} {_num(value)}")


def prometheus_text(stats, *, healthy: bool, reloads: Mapping[str, int] | None = None,
                    model: Mapping[str, str] | None = None, can: Mapping[str, Mapping[str, int]] | None = None,
                    modbus: Mapping[str, int] | None = None, extra: Mapping[str, float] | None = None) -> str:
    """Render the counters.

    Parameters
    ----------
    stats : PipelineStats
    healthy : bool
    reloads : mapping, optional
        ``{"ok": n, "failed": n}``.
    model : mapping, optional
        ``path``, ``kind``, ``robot`` of the loaded model.
    can : mapping bus name -> counters, optional
        :class:`drivers.can_bus.CanBusCounters` fields per bus.
    modbus : mapping, optional
        Modbus server counters.
    extra : mapping name -> value, optional
        Further gauges (``edgecomp_<name>``).
    """
    o = _Out()
    o.metric("up", "gauge", "1 while the daemon runs.", [({}, 1)])
    o.metric("healthy", "gauge", "1 while the pipeline is healthy (the watchdog is fed).", [({}, int(healthy))])
    o.metric("state", "gauge", "Operating state (1 for the current one).",
             [({"state": s.name}, int(stats.state == s)) for s in State])
    o.metric("active_fault", "gauge", "Active fault code (0 = none).",
             [({"code": stats.active_fault.name}, int(stats.active_fault))])
    o.metric("frames_in_total", "counter", "Input frames (CAN frames, Modbus commits) seen.", [({}, stats.frames_in)])
    o.metric("frames_forwarded_total", "counter", "Input frames of targets whose command was sent.",
             [({}, stats.frames_forwarded)])
    o.metric("frames_pending", "gauge", "Input frames held in a set not complete yet.", [({}, stats.frames_pending)])
    o.metric("frames_dropped_total", "counter", "Input frames dropped, by reason.",
             [({"reason": r.name}, stats.drops.get(r, 0)) for r in DropReason])
    o.metric("frames_unsent_total", "counter", "Input frames taken whose command did not go out.",
             [({"reason": k}, v) for k, v in stats.unsent.items()])
    o.metric("faults_total", "counter", "Faults, by code.",
             [({"code": c.name}, stats.faults.get(c, 0)) for c in FaultCode if c != FaultCode.NONE])
    o.metric("targets_total", "counter", "Complete targets processed.", [({}, stats.targets_in)])
    o.metric("commands_total", "counter", "Commands sent.", [({}, stats.commands_out)])
    o.metric("counter_gaps_total", "counter", "Frames inferred lost from counter steps that were taken.",
             [({}, stats.counter_gaps)])
    o.metric("slew_limited_total", "counter", "Commands whose correction was rate-limited.", [({}, stats.slew_limited)])
    o.metric("clipped_total", "counter", "Commands clipped into the joint limits.", [({}, stats.clipped)])
    o.metric("latency_microseconds", "gauge", "Processing time per command over the last 4096 commands.",
             [({"quantile": "0.5"}, stats.latency_p50_us), ({"quantile": "0.99"}, stats.latency_p99_us),
              ({"quantile": "1"}, stats.latency_max_us)])
    if reloads is not None:
        o.metric("model_reloads_total", "counter", "Model reloads (SIGHUP), by result.",
                 [({"result": k}, v) for k, v in reloads.items()])
    if model is not None:
        o.metric("model_info", "gauge", "The loaded model.", [(dict(model), 1)])
    for bus, counters in (can or {}).items():
        for k, v in counters.items():
            o.metric(f"can_{k}_total", "counter", f"CAN bus counter {k}.", [({"bus": bus}, v)])
    for k, v in (modbus or {}).items():
        o.metric(f"modbus_{k}_total", "counter", f"Modbus server counter {k}.", [({}, v)])
    for k, v in (extra or {}).items():
        o.metric(k, "gauge", k.replace("_", " ") + ".", [({}, v)])
    return "\n".join(o.lines) + "\n"


_LINE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(.*)\})?\s+(\S+)(?:\s+\S+)?$')
_LABEL = re.compile(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\]|\\.)*)"')


def parse_prometheus_text(text: str) -> dict[str, dict[tuple, float]]:
    """Samples of a Prometheus text page: ``{name: {((label, value), ...): value}}``.

    Raises
    ------
    ValueError
        A sample line that is not in the exposition format.
    """
    out: dict[str, dict[tuple, float]] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = _LINE.match(line)
        if not m:
            raise ValueError(f"line {n}: not a Prometheus sample: {line[:80]!r}")
        name, labels, value = m.groups()
        lab = tuple(sorted((k, v.replace('\\"', '"').replace("\\n", "\n").replace("\\\\", "\\"))
                           for k, v in _LABEL.findall(labels or "")))
        try:
            out.setdefault(name, {})[lab] = float(value)
        except ValueError:
            raise ValueError(f"line {n}: bad value {value!r}") from None
    return out


def fetch(url: str, *, timeout_s: float = 2.0) -> str:
    """GET a metrics page.

    Raises
    ------
    ConnectionError
        Nobody answers.
    ValueError
        Not a usable http URL.
    """
    if not url.startswith(("http://", "https://")):
        raise ValueError(f"{url}: not an http:// URL")
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:  # noqa: S310 - a localhost URL from config
            return r.read().decode("utf-8")
    except (http.client.InvalidURL, ValueError) as e:
        raise ValueError(f"{url}: {e}") from None
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise ConnectionError(f"{url}: {reason}") from None


class MetricsServer:
    """``/metrics`` and ``/health`` over HTTP in a background thread.

    Parameters
    ----------
    host, port : str, int
        Bind address (localhost by default in the config); port 0 picks one.
    text : callable() -> str
        The current metrics page (must be cheap: a cached string).
    healthy : callable() -> bool
    """

    def __init__(self, host: str, port: int, *, text: Callable[[], str], healthy: Callable[[], bool]):
        self.host, self.requested_port = host, port
        self._text, self._healthy = text, healthy
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self.requests = 0

    @property
    def port(self) -> int | None:
        return None if self._server is None else self._server.server_address[1]

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def start(self) -> None:
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server API
                owner.requests += 1
                path = self.path.split("?", 1)[0]
                if path == "/metrics":
                    body, code, ctype = owner._text().encode("utf-8"), 200, CONTENT_TYPE
                elif path == "/health":
                    ok = owner._healthy()
                    body, code, ctype = (b"ok\n" if ok else b"unhealthy\n"), (200 if ok else 503), "text/plain"
                else:
                    body, code, ctype = b"not found\n", 404, "text/plain"
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *a):  # the daemon logs JSON, not http.server lines
                pass

        self._server = ThreadingHTTPServer((self.host, self.requested_port), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="metrics-http", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._server = None
        self._thread = None
