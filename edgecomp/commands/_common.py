"""Options and helpers shared by the command modules.

Every command that reads measurements takes the same data options
(:func:`add_data_options`); every command that writes takes ``--out``,
``--force`` and ``--json`` (:func:`add_output_options`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = [
    "add_robot_option",
    "add_data_options",
    "add_output_options",
    "load_robot_arg",
    "read_data_arg",
    "emit",
    "progress",
    "fmt_stats",
]


def add_robot_option(p: argparse.ArgumentParser, *, required: bool = True) -> None:
    p.add_argument(
        "--robot",
        required=required,
        metavar="R.toml",
        help="robot model file, or the name of a built-in robot (see 'edgecomp robots')",
    )


def add_data_options(p: argparse.ArgumentParser) -> None:
    """The measurement-file options of the CONTRACT, identical on every command."""
    g = p.add_argument_group("measurement file options")
    g.add_argument("--columns", metavar="MAP.toml", help="rename and rescale columns of another export")
    g.add_argument("--sep", default=",", help="field separator (default ','; ';' for European exports)")
    g.add_argument("--decimal", default=".", help="decimal mark (default '.'; ',' for European exports)")
    g.add_argument(
        "--frame",
        choices=("base", "tracker"),
        default="base",
        help="'base': measurements are registered to the robot base; "
        "'tracker': they are in the tracker's frame and the tracker-to-base transform is identified too",
    )


def add_output_options(p: argparse.ArgumentParser, *, out_help: str, required: bool = True) -> None:
    p.add_argument("--out", required=required, metavar="FILE", help=out_help + " (written atomically)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")


def load_robot_arg(args):
    from runtime.robot import load_robot

    return load_robot(args.robot)


def read_data_arg(args, path, robot):
    """Read a measurement file with the command's data options."""
    from runtime.measurements import read_measurements

    return read_measurements(
        path,
        dof=robot.dof,
        columns=args.columns,
        sep=args.sep,
        decimal=args.decimal,
        warn=lambda msg: print(f"warning: {msg}", file=sys.stderr),
    )


def emit(args, summary: dict, text: str) -> None:
    """Print the human summary, or the JSON summary with ``--json``."""
    if getattr(args, "json", False):
        print(json.dumps(summary, indent=2, sort_keys=True, default=_json_default))
    else:
        print(text)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def progress(iterable=None, *, total=None, desc="", disable=None):
    """A progress bar on stderr (tqdm when installed, silent otherwise)."""
    if disable is None:
        disable = not sys.stderr.isatty()
    try:
        from tqdm import tqdm
    except ImportError:  # runtime-only install
        return iterable if iterable is not None else range(total or 0)
    return tqdm(iterable, total=total, desc=desc, disable=disable, leave=False, file=sys.stderr)


def fmt_stats(s: dict) -> str:
    """One line of error statistics (``{"n", "mean_mm", "rms_mm", "max_mm"}``)."""
    return f"n={s['n']:<5d} mean {s['mean_mm']:8.4f}  rms {s['rms_mm']:8.4f}  max {s['max_mm']:8.4f} mm"
