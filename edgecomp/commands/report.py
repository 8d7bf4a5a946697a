"""``edgecomp report``: one self-contained HTML report, figures inline."""

from __future__ import annotations

import json
from pathlib import Path

from ._common import add_output_options, emit

DESCRIPTION = """\
Write the calibration report: one HTML file with every figure inline (send it
by mail, open it anywhere, no network). It shows the accuracy before/after
(histograms, per-axis errors, error over the workspace), the identified
parameters with their standard deviations and the identifiability verdict,
the active-learning uncertainty maps and stopping curve, learning curves of
the BPNN / ELM, and the IMU estimate against the truth — each when the run
has it.

Input: a run record (run.json, written by 'edgecomp demo'), or the files of
a real calibration: --calib CAL.json and/or --plan SESSION.json.
--check opens the written report in headless Chromium and verifies that
every figure was drawn (needs Debian's chromium).

Examples:
  edgecomp report --run out/demo/run.json --out report.html
  edgecomp report --calib cal.json --plan session.json --out report.html --check
"""


def add_arguments(p) -> None:
    p.add_argument("--run", metavar="RUN.json", help="run record (edgecomp demo writes out/demo/run.json)")
    p.add_argument("--calib", metavar="CAL.json", help="a calibration file (edgecomp identify)")
    p.add_argument("--plan", metavar="SESSION.json", help="an active-learning session (edgecomp plan)")
    p.add_argument("--title", default=None, help="report title")
    add_output_options(p, out_help="report HTML file")
    p.add_argument("--check", action="store_true", help="open the report in headless Chromium and check every figure drew")
    p.add_argument("--screenshot", metavar="PNG", help="with --check: also save a screenshot")


def _read_json(path: str, what: str) -> dict:
    from runtime.errors import InputError

    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable {what} ({exc})") from None


def run(args) -> int:
    from runtime.errors import InputError
    from runtime.fileio import check_output
    from trainer.report import check_in_browser, load_run, write_report

    out = check_output(args.out, force=args.force)
    if not (args.run or args.calib or args.plan):
        raise InputError("nothing to report: give --run RUN.json, or --calib CAL.json and/or --plan SESSION.json")
    run_rec = load_run(args.run) if args.run else {}
    if args.calib:
        cal = _read_json(args.calib, "calibration file")
        run_rec["calibration"] = cal
        run_rec.setdefault("robot", cal.get("robot"))
    if args.plan:
        run_rec["plan"] = _read_json(args.plan, "planner session")
    if args.title:
        run_rec["title"] = args.title
    path = write_report(run_rec, out, force=args.force)
    summary = {"out": str(path), "bytes": path.stat().st_size}
    text = f"wrote {path} ({path.stat().st_size / 1024:.0f} kB)"
    if args.check:
        chk = check_in_browser(path, screenshot=args.screenshot)
        summary["check"] = chk
        text += f"\nheadless Chromium: {chk['drawn']} of {chk['figures']} figures drawn"
        if chk["screenshot"]:
            text += f"; screenshot {chk['screenshot']}"
        if chk["drawn"] != chk["figures"]:
            emit(args, summary, text)
            return 1
    emit(args, summary, text)
    return 0
