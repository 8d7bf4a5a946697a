"""``edgecomp run``: the edge daemon."""

from __future__ import annotations

import json

DESCRIPTION = """\
Run the edge daemon: read targets (CAN or Modbus TCP), compensate them with
the ONNX model, pass them through the safety envelope and send the commands,
every cycle, until SIGTERM. The configuration (TOML) is described in
docs/daemon.md; deploy/edgecomp.toml is an annotated example.

Under systemd (deploy/edgecomp.service, Type=notify) it reports READY,
STATUS, WATCHDOG (only while healthy) and STOPPING on $NOTIFY_SOCKET. SIGHUP
(systemctl reload) loads the model again: self-test first, the old model
stays on failure. Logs: JSON lines on stdout. Counters: the status frame,
the Modbus registers, and http://127.0.0.1:9750/metrics ('edgecomp status').

--check validates the config and loads (and self-tests) the model, then
exits: 0 if both are fine.

Examples:
  edgecomp run --config /etc/edgecomp/edgecomp.toml
  edgecomp run --config edgecomp.toml --check
"""


def add_arguments(p) -> None:
    p.add_argument("--config", required=True, metavar="C.toml", help="daemon configuration")
    p.add_argument("--check", action="store_true", help="validate the config and the model, then exit")
    p.add_argument("--json", action="store_true", help="with --check: a machine-readable summary")


def run(args) -> int:
    from runtime.config import load_config
    from runtime.daemon import Daemon, load_compensator
    from runtime.errors import InputError, ModelError

    cfg = load_config(args.config)
    if args.check:
        try:
            comp = load_compensator(cfg.model_path, robot=cfg.robot)
        except ModelError as e:
            raise InputError(str(e)) from None
        summary = {"config": str(cfg.path), "robot": cfg.robot.name, "model": str(cfg.model_path),
                   "kind": getattr(comp, "kind", None), "source": cfg.source.kind, "sink": cfg.sink.kind,
                   "on_fault": cfg.safety.on_fault}
        if args.json:
            print(json.dumps(summary, indent=2))
        else:
            print(f"{cfg.path}: ok; robot {cfg.robot.name}, model {cfg.model_path} ({summary['kind']}), "
                  f"{cfg.source.kind} -> {cfg.sink.kind}, on_fault = {cfg.safety.on_fault}")
        return 0
    daemon = Daemon(cfg)
    daemon.install_signal_handlers()
    try:
        daemon.start()
    except ModelError as e:
        daemon.close()
        raise InputError(str(e)) from None
    except Exception:
        daemon.close()
        raise
    return daemon.run()
