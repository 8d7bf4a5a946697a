"""deploy/: the systemd unit passes systemd's own checks; the edge runtime stays light.

``systemd-analyze security --offline=yes`` rates the unit's exposure (must
stay <= 2.5) and ``systemd-analyze verify`` checks it like systemd would
load it; verify also checks that ExecStart's program exists, so it runs on
a copy whose ExecStart points at this environment's ``edgecomp`` (the only
difference). The daemon's modules must not import torch, scikit-learn,
scipy or the trainer (an edge box installs ``edgecomp[runtime]`` only).
"""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
UNIT = DEPLOY / "edgecomp.service"


@pytest.fixture(scope="module")
def analyze():
    path = shutil.which("systemd-analyze")
    if path is None:
        pytest.fail("systemd-analyze is required (Debian package 'systemd'); it checks deploy/edgecomp.service")
    return path


def unit():
    cp = configparser.ConfigParser(strict=False, interpolation=None, allow_no_value=True)
    cp.optionxform = str
    cp.read(UNIT)
    return cp


def test_unit_is_notify_with_watchdog_restart_and_reload():
    u = unit()
    s = u["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert s["Restart"] == "on-failure"
    assert re.fullmatch(r"\d+s", s["WatchdogSec"]) and int(s["WatchdogSec"][:-1]) >= 1
    assert s["ExecReload"] == "/bin/kill -HUP $MAINPID"
    assert s["ExecStart"].split()[1:] == ["run", "--config", "/etc/edgecomp/edgecomp.toml"]
    assert "AF_CAN" in s["RestrictAddressFamilies"]
    assert u["Install"]["WantedBy"] == "multi-user.target"


def test_security_exposure_at_most_2_5(analyze):
    r = subprocess.run([analyze, "security", "--offline=yes", str(UNIT)], capture_output=True, text=True,
                       timeout=60)
    m = re.search(r"Overall exposure level for edgecomp\.service:\s+([0-9.]+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.5, r.stdout


def test_systemd_analyze_verify_passes(analyze, tmp_path):
    exe = Path(sys.executable).parent / "edgecomp"
    assert exe.exists(), "the edgecomp entry point of this environment"
    text = UNIT.read_text()
    assert "/opt/edgecomp/venv/bin/edgecomp" in text
    copy = tmp_path / "edgecomp.service"
    local = text.replace("/opt/edgecomp/venv/bin/edgecomp", str(exe))
    copy.write_text(local)
    r = subprocess.run([analyze, "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stdout + r.stderr
    # and verify does catch a broken unit (the check can fail)
    copy.write_text(local.replace("Type=notify", "Type=notifyy"))
    r = subprocess.run([analyze, "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert "Failed to parse service type" in r.stderr, r.stderr


def test_daemon_imports_no_trainer_dependencies():
    code = (
        "import sys\n"
        "import runtime.daemon, runtime.replay, runtime.config, runtime.safety, runtime.pipeline\n"
        "import runtime.metrics, runtime.sdnotify, runtime.jsonlog, runtime.sinks, runtime.targetlog\n"
        "import runtime.compensator, drivers.can_bus, drivers.can_protocol, drivers.modbus_server\n"
        "import edgecomp.commands.run, edgecomp.commands.replay, edgecomp.commands.status\n"
        "from runtime.config import load_config\n"
        f"load_config({str(DEPLOY / 'edgecomp.toml')!r})\n"
        "bad = [m for m in ('torch', 'sklearn', 'scipy', 'onnx', 'trainer') if m in sys.modules]\n"
        "print('ok', ','.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_run_check_validates_config_and_model(tmp_path):
    pytest.importorskip("onnx", reason="the test model is built with onnx.helper (train extra)")
    from test_compensator import build_model

    cfg = (DEPLOY / "edgecomp.toml").read_text()
    (tmp_path / "edgecomp.toml").write_text(cfg)
    (tmp_path / "model.onnx").write_bytes(build_model())
    r = subprocess.run([sys.executable, "-m", "edgecomp", "run", "--config", str(tmp_path / "edgecomp.toml"),
                        "--check", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout and '"robot": "kuka-kr300-r2500"' in r.stdout
    (tmp_path / "model.onnx").write_bytes(b"not a model")
    r = subprocess.run([sys.executable, "-m", "edgecomp", "run", "--config", str(tmp_path / "edgecomp.toml"),
                        "--check"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "model.onnx" in r.stderr
    (tmp_path / "edgecomp.toml").write_text(cfg.replace("max_correction_mm = 10.0", "max_correction_mm = -1"))
    r = subprocess.run([sys.executable, "-m", "edgecomp", "run", "--config", str(tmp_path / "edgecomp.toml"),
                        "--check"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "safety.max_correction_mm" in r.stderr
