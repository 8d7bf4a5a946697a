"""The HTML report: self-contained, every section drawn, opens in headless Chromium."""

import json
import re

import numpy as np
import pytest

from edgecomp.cli import main
from trainer.report import FIGURE_MARK, check_in_browser, find_chromium, render_report


def _run_record():
    rng = np.random.default_rng(0)
    n = 60
    e0 = rng.normal(0, 0.8, (n, 3))
    return {
        "title": "test report <&>",
        "robot": "kuka-kr300-r2500",
        "accuracy": {
            "order": ["nominal", "geometric", "compensated"],
            "stages": {
                "nominal": {"err_xyz_mm": e0.tolist(), "p_mm": rng.uniform(-2000, 2000, (n, 3)).tolist()},
                "geometric": {"err_xyz_mm": (e0 * 0.1).tolist()},
                "compensated": {"err_xyz_mm": (e0 * 0.03).tolist()},
            },
        },
        "calibration": {
            "parameters": [
                {"name": "a2", "unit": "mm", "status": "identified", "nominal": 350.0, "value": 350.4, "delta": 0.4, "std": 0.01},
                {"name": "d3", "unit": "mm", "status": "dropped", "reason": "duplicates d2"},
            ],
            "condition_number": 12.0,
            "fit": {"nominal": {"n": 50, "mean_mm": 1.2, "rms_mm": 1.3, "max_mm": 3.0}},
            "holdout": {"geometric": {"n": 200, "mean_mm": 0.1, "rms_mm": 0.12, "max_mm": 0.3}},
        },
        "plan": {
            "history": [{"n": k, "sigma_max_mm": 1 / k, "sigma_spread_mm": 0.3 / k, "true_mean_mm": 0.5 / k, "true_max_mm": 1.0 / k} for k in range(5, 20)],
            "stopped_at": 19,
            "map": {"x_deg": np.linspace(0, 10, 11).tolist(), "y_deg": np.linspace(0, 5, 6).tolist(),
                    "sigma_mm": rng.uniform(0, 1, (6, 11)).tolist(), "joints": [1, 2], "measured_deg": [[1, 1], [5, 3]]},
        },
        "learning_curves": {"bpnn": {"x": list(range(10)), "series": {"train": list(np.geomspace(1, 1e-3, 10)), "val": list(np.geomspace(1, 2e-3, 10))}, "log": True}},
        "imu": {"t_s": np.arange(100).tolist(), "est_mm": rng.normal(0, 1, (100, 3)).tolist(), "true_mm": np.zeros((100, 3)).tolist()},
        "daemon": {"forwarded": 100, "dropped_crc": 2},
    }


def test_render_is_self_contained_and_has_every_figure():
    html = render_report(_run_record())
    assert "<title>test report &lt;&amp;&gt;</title>" in html  # escaped
    # no external resources: nothing fetched over the network or from disk
    assert not re.search(r'(src|href)="(?!data:)', html)
    n = html.count(f'class="{FIGURE_MARK}"')
    assert n == 8, n  # histogram, per-axis, workspace, parameters, stopping curve, map, bpnn, imu
    assert "Not in this run" not in html
    # the numbers in the accuracy table are the statistics of the input
    e0 = np.asarray(_run_record()["accuracy"]["stages"]["nominal"]["err_xyz_mm"])
    assert f"{np.linalg.norm(e0, axis=1).mean():.4f}" in html


def test_missing_sections_are_listed_not_errors():
    html = render_report({"robot": "x"})
    assert "Not in this run" in html and FIGURE_MARK not in html.split("<body>")[1].split("<script")[0]


def test_cli_report_refuses_nothing_and_bad_json(tmp_path, capsys):
    assert main(["report", "--out", str(tmp_path / "r.html")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["report", "--run", str(bad), "--out", str(tmp_path / "r.html")]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert not (tmp_path / "r.html").exists()


@pytest.mark.skipif(find_chromium() is None, reason="needs Debian's chromium (make test installs it as root)")
def test_opens_in_headless_chromium_with_every_figure_drawn(tmp_path):
    run = tmp_path / "run.json"
    run.write_text(json.dumps(_run_record()))
    out = tmp_path / "report.html"
    assert main(["report", "--run", str(run), "--out", str(out)]) == 0
    chk = check_in_browser(out, screenshot=tmp_path / "shot.png")
    assert chk["figures"] == 8
    assert chk["drawn"] == 8
    assert chk["screenshot"] and (tmp_path / "shot.png").stat().st_size > 10_000
