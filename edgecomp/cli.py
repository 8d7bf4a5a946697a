"""The ``edgecomp`` command line.

Each sub-command lives in its own module under :mod:`edgecomp.commands` and
is imported only when it runs, so ``edgecomp run`` on an edge box never
imports the trainer's heavy dependencies. A command module provides

- ``DESCRIPTION``: the text of its ``--help``,
- ``add_arguments(parser)`` and ``run(args) -> int``.

Exit status: 0 success, 1 internal error, 2 bad input or usage (nothing written).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__

# name -> (module, one-line help): a lazy registry, like python-can's interface
# table; a module is imported only when its command runs.
COMMANDS = {
    "robots": ("edgecomp.commands.robots", "list the built-in robot models, or show one"),
    "simulate": ("edgecomp.commands.simulate", "measurements from the built-in simulated robot"),
    "identify": ("edgecomp.commands.identify", "identify the robot's geometry (DH, base, tool) from tracker data"),
    "plan": ("edgecomp.commands.plan", "active-learning measurement session: init / next / add / status / auto"),
    "predict": ("edgecomp.commands.predict", "predicted measured points (x, y, z mm) of a compensator model for joints J.csv"),
    "compensate": ("edgecomp.commands.compensate", "batch compensation: corrected joints for an offline program's J.csv"),
    "train": ("edgecomp.commands.train", "train the compensator: tracker data -> one ONNX file"),
    "run": ("edgecomp.commands.run", "the edge daemon: targets in (CAN / Modbus TCP), safe compensated commands out"),
    "replay": ("edgecomp.commands.replay", "a CAN log (ASC, BLF, candump) through the daemon's pipeline into a log"),
    "status": ("edgecomp.commands.status", "counters and health of a running daemon (its Prometheus endpoint)"),
    "demo": ("edgecomp.commands.demo", "the whole story on the built-in simulated robot (no hardware)"),
    "report": ("edgecomp.commands.report", "one self-contained HTML report with the figures inline"),
    "bench": ("edgecomp.commands.bench", "run every benchmark, one table, bench/RESULTS.md"),
}

EPILOG = """\
Typical session:
  edgecomp simulate --robot kuka-kr300-r2500 --kind pose --n 50 --out train.csv
  edgecomp simulate --robot kuka-kr300-r2500 --kind point --n 200 --seed 2 --true --out hold.csv
  edgecomp identify --robot kuka-kr300-r2500 --data train.csv --holdout hold.csv --out cal.json

Units: files use mm and degrees (as their headers say); inside, m and rad.
Run 'edgecomp COMMAND --help' for a command's options.
"""


def _load(name: str):
    return importlib.import_module(COMMANDS[name][0])


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="edgecomp",
        description="Absolute-accuracy compensation for industrial robots: "
        "calibrate from laser-tracker data, deploy one ONNX compensator at the edge.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"edgecomp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        if name == command:
            mod = _load(name)
            p = sub.add_parser(
                name,
                help=help_,
                description=mod.DESCRIPTION,
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
        else:
            sub.add_parser(name, help=help_, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    from runtime.errors import EdgecompError, InputError, MissingExtraError
    from runtime.fileio import OutputExistsError

    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in COMMANDS:
        command = None
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0 if not argv else 2
    prog = f"edgecomp {args.command}"
    try:
        return int(args._run(args) or 0)
    except (InputError, OutputExistsError, FileNotFoundError, MissingExtraError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except EdgecompError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; nothing was written", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
