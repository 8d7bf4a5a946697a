"""``edgecomp status``: the running daemon's counters."""

from __future__ import annotations

import json

DESCRIPTION = """\
Read the counters of a running 'edgecomp run' from its Prometheus text
endpoint (http://127.0.0.1:9750/metrics unless the config's [status] table
says otherwise) and print them: state, active fault, frames in / forwarded /
dropped by reason, faults by code, commands, latency, bus counters.

Exit status: 0 healthy, 3 running but unhealthy (the watchdog is not fed:
bus down, model missing), 1 not reachable.

Examples:
  edgecomp status --config /etc/edgecomp/edgecomp.toml
  edgecomp status --url http://127.0.0.1:9750/metrics --json
"""


def add_arguments(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--config", metavar="C.toml", help="the daemon's configuration (for the endpoint address)")
    g.add_argument("--url", metavar="URL", help="metrics URL (default http://127.0.0.1:9750/metrics)")
    p.add_argument("--timeout-s", type=float, default=2.0, help="HTTP timeout [s] (default 2)")
    p.add_argument("--json", action="store_true", help="print the samples as JSON")


def _one(samples, name, default=None):
    vals = samples.get(name)
    if not vals:
        return default
    return next(iter(vals.values()))


def _by(samples, name, label):
    return {dict(k).get(label, ""): v for k, v in samples.get(name, {}).items()}


def summarize(samples) -> dict:
    """The metrics page as a summary dict (what --json prints)."""
    state = [s for s, v in _by(samples, "edgecomp_state", "state").items() if v == 1]
    fault = _by(samples, "edgecomp_active_fault", "code")
    n = lambda k: int(_one(samples, k, 0))  # noqa: E731
    return {
        "healthy": bool(_one(samples, "edgecomp_healthy", 0)),
        "state": state[0] if state else None,
        "active_fault": next(iter(fault), None),
        "frames_in": n("edgecomp_frames_in_total"),
        "frames_forwarded": n("edgecomp_frames_forwarded_total"),
        "frames_pending": n("edgecomp_frames_pending"),
        "frames_dropped": {k: int(v) for k, v in _by(samples, "edgecomp_frames_dropped_total", "reason").items()},
        "frames_unsent": {k: int(v) for k, v in _by(samples, "edgecomp_frames_unsent_total", "reason").items()},
        "faults": {k: int(v) for k, v in _by(samples, "edgecomp_faults_total", "code").items()},
        "targets": n("edgecomp_targets_total"),
        "commands_out": n("edgecomp_commands_total"),
        "latency_us": _by(samples, "edgecomp_latency_microseconds", "quantile"),
        "model_reloads": {k: int(v) for k, v in _by(samples, "edgecomp_model_reloads_total", "result").items()},
        "model": dict(next(iter(samples.get("edgecomp_model_info", {})), ())),
    }


def run(args) -> int:
    import sys

    from runtime.metrics import fetch, parse_prometheus_text

    url = args.url
    if url is None:
        host, port = "127.0.0.1", 9750
        if args.config:
            from runtime.config import load_config

            st = load_config(args.config).status
            host, port = st.host, st.port
        url = f"http://{host}:{port}/metrics"
    from runtime.errors import InputError

    try:
        text = fetch(url, timeout_s=args.timeout_s)
    except ValueError as e:
        raise InputError(str(e)) from None
    except ConnectionError as e:
        print(f"edgecomp status: error: no daemon answers at {e}", file=sys.stderr)
        return 1
    try:
        samples = parse_prometheus_text(text)
    except ValueError as e:
        print(f"edgecomp status: error: {url}: {e}", file=sys.stderr)
        return 1
    s = summarize(samples)
    if args.json:
        print(json.dumps(s, indent=2, sort_keys=True))
    else:
        drops = ", ".join(f"{k} {v}" for k, v in s["frames_dropped"].items() if v) or "none"
        faults = ", ".join(f"{k} {v}" for k, v in s["faults"].items() if v) or "none"
        lat = s["latency_us"]
        print(f"edgecomp at {url}: {'healthy' if s['healthy'] else 'UNHEALTHY'}, state {s['state']}, "
              f"active fault {s['active_fault']}")
        print(f"  model: {s['model'].get('path', '?')} ({s['model'].get('kind', '?')}), reloads {s['model_reloads']}")
        print(f"  frames in {s['frames_in']}, forwarded {s['frames_forwarded']}, pending {s['frames_pending']}, "
              f"dropped: {drops}")
        print(f"  targets {s['targets']}, commands {s['commands_out']}, unsent {s['frames_unsent']}; faults: {faults}")
        print(f"  latency p50 {lat.get('0.5', float('nan')):.0f} us, p99 {lat.get('0.99', float('nan')):.0f} us, "
              f"max {lat.get('1', float('nan')):.0f} us")
    return 0 if s["healthy"] else 3
