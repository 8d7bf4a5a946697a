"""``edgecomp replay``: a CAN log through the daemon's pipeline."""

from __future__ import annotations

import json

DESCRIPTION = """\
Replay a CAN log (ASC, BLF or candump .log) through exactly the pipeline of
'edgecomp run' with the given config: decode and validate, nominal IK for
Cartesian targets, the compensator, the safety envelope. The commands (and
status frames) the daemon would have sent go to OUT (ASC, BLF or candump,
by its suffix), written atomically.

Log time replaces wall time (frame sets expire by the log's clock, the
per-command deadlines are off), so a replay is deterministic: the same log,
config and model give the same bytes. Every input frame is accounted for:
forwarded (its target's command is in OUT), or dropped with a reason.

Examples:
  edgecomp replay --config edgecomp.toml --log planner.asc --out commands.asc
  edgecomp replay --config edgecomp.toml --model new.onnx --log run.blf --out run_cmd.blf --json
"""


def add_arguments(p) -> None:
    p.add_argument("--config", required=True, metavar="C.toml", help="daemon configuration")
    p.add_argument("--log", required=True, metavar="IN.asc", help="input CAN log (.asc, .blf, .log)")
    p.add_argument("--out", required=True, metavar="OUT.asc", help="output CAN log (.asc, .blf, .log)")
    p.add_argument("--model", metavar="M.onnx", help="use this model instead of the config's")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")


def run(args) -> int:
    from pathlib import Path

    from runtime.config import load_config
    from runtime.daemon import load_compensator
    from runtime.errors import InputError, ModelError
    from runtime.fileio import check_output
    from runtime.replay import replay_log

    check_output(args.out, force=args.force)
    cfg = load_config(args.config)
    model = Path(args.model) if args.model else cfg.model_path
    try:
        comp = load_compensator(model, robot=cfg.robot)
    except ModelError as e:
        raise InputError(str(e)) from None
    res = replay_log(cfg, args.log, args.out, force=args.force, compensator=comp)
    summary = res.summary()
    summary["log"] = str(args.log)
    summary["model"] = str(model)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        s = res.stats
        drops = ", ".join(f"{r.name} {v}" for r, v in s.drops.items() if v) or "none"
        faults = ", ".join(f"{c.name} {v}" for c, v in s.faults.items() if v) or "none"
        print(f"{args.log}: {res.frames_read} frames over {res.log_duration_s:.3f} s -> {s.commands_out} commands "
              f"in {args.out} ({res.wall_s:.1f} s)")
        print(f"  forwarded {s.frames_forwarded}, dropped {s.frames_dropped} ({drops}), pending {s.frames_pending}, "
              f"unsent {s.frames_unsent}; faults: {faults}; final state {s.state.name}")
        if not summary["accounted"]:
            print("  warning: the frame accounting does not balance (a bug: please report)")
    return 0 if summary["accounted"] else 1
