"""The daemon with ``[imu]``: config, IMU frames on the source bus, the drift trim as the pipeline's trim hook.

In-process on python-can's virtual bus (like tests/test_daemon.py). The test
plays the IMU node (drivers.imu_frames.ImuFrameEncoder), the planner (joint
targets) and the robot: in the closed-loop tests the estimator returns
the forward position (runtime.kinematics, computed here) of the last command
the daemon sent, plus a fixed drift, i.e. what a perfect IMU estimator on a
drifted robot would see. Held to: forward kinematics of the sent commands
(the trim moves the TCP against the drift, never beyond ``max_trim_mm``),
the frame protocol's counting rules (docs/can-protocol.md), a linear
estimator file whose output is computed by hand, and the config keys of
docs/daemon.md.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
import uuid

import can
import numpy as np
import pytest

from drivers.imu_frames import IMU_IDS, ImuFrameEncoder
from drivers.messages import DropReason
from runtime.config import ConfigError, load_config, parse_config
from runtime.daemon import Daemon
from runtime.errors import ModelError
from runtime.imu import ESTIMATOR_FORMAT, FEATURE_NAMES, N_FEATURES, ImuEstimator, TrimFault, TrimState
from runtime.jsonlog import JsonLog
from runtime.kinematics import fk_point
from runtime.metrics import fetch, parse_prometheus_text
from runtime.robot import load_robot
from runtime.sdnotify import SdNotify
from test_daemon import ROBOT, Running, config
from test_pipeline import quantised

Q0 = quantised(np.radians([0.0, -90.0, 100.0, 0.0, 60.0, 0.0]))
DRIFT_M = np.array([0.2e-3, -0.15e-3, 0.15e-3])  # 0.29 mm
BASE = {"robot": ROBOT, "model": "m.onnx", "source": {"kind": "can", "interface": "virtual", "channel": "c"}}


@pytest.fixture
def channel():
    return f"edgecomp-imu-{uuid.uuid4().hex}"


@pytest.fixture(scope="module")
def robot_base():
    r = load_robot(ROBOT)
    return dataclasses.replace(r, T_world_base=np.eye(4))


class Identity:
    """Compensator stand-in: the command is the target."""

    dof = 6

    def compensate_one(self, q):
        return np.array(q, dtype=np.float64)


class PlantEstimator:
    """Estimator stand-in returning ``p`` (the test sets it to the drifted robot's TCP)."""

    window = 1

    def __init__(self):
        self.p = None
        self.n = 0

    @property
    def ready(self):
        return self.n >= 1 and self.p is not None

    def push(self, features, t_s):
        assert np.shape(features) == (N_FEATURES,) and np.all(np.isfinite(features))
        self.n += 1

    def estimate(self, out=None):
        return self.p

    def reset(self):
        self.n = 0


def features(k, temp_c=25.0):
    """One valid IMU sample (SI) that changes every sample (a stuck sensor does not)."""
    f = np.zeros(N_FEATURES)
    f[0] = np.radians(10.0 + 0.1 * (k % 200))  # roll
    f[3] = np.radians(0.5 * ((k % 7) - 3))  # gyro x
    f[8] = 9.81  # acc z
    f[9:12] = (20e-6, 0.0, -40e-6)  # magnetic field
    f[17] = 9.81  # gravity z
    f[18] = temp_c
    return f


class ImuRun(Running):
    """Running (test_daemon) with an injected IMU estimator loader."""

    def __init__(self, cfg, loader, *, imu_loader=None):
        import threading

        from drivers.can_protocol import FrameAssembler, FrameEncoder, MsgKind

        self.log_stream = io.StringIO()
        self.daemon = Daemon(cfg, loader=loader, notify=SdNotify(address=""), imu_loader=imu_loader,
                             log=JsonLog(self.log_stream, level="debug", threaded=False))
        self.daemon.start()
        self.thread = threading.Thread(target=self.daemon.run, daemon=True)
        self.thread.start()
        self.bus = can.Bus(interface="virtual", channel=cfg.source.bus.channel)
        self.enc = FrameEncoder()
        self.asm = FrameAssembler(dof=6, accept=(MsgKind.COMMAND_JOINT, MsgKind.STATUS), timeout_s=0.5)
        self.statuses = []
        self.sent = 0
        self.imu = ImuFrameEncoder()
        self.k = 0

    def imu_sample(self, temp_c=25.0, corrupt_part=None):
        frames = list(self.imu.sample(features(self.k, temp_c)))
        self.k += 1
        if corrupt_part is not None:
            cid, data = frames[corrupt_part]
            frames[corrupt_part] = (cid, bytes([data[0] ^ 0x5A]) + data[1:])
        self.send_frames(frames)

    def target(self, q=Q0):
        self.send_frames(self.enc.joint_target(q))
        return self.command()


def imu_tables(**trim):
    t = {"enabled": True, "gain_per_s": 20.0, "filter_tau_s": 0.05, "max_trim_mm": 0.2, "max_rate_mm_s": 10.0,
         "timeout_s": 0.4, "recover_s": 0.1, "decay_tau_s": 0.5, **trim}
    return {"enabled": True, "model": "unused-imu.json", "trim": t, "monitor": {"threshold_mm": 0.25}}


def imu_config(channel, **trim):
    """test_daemon's config with [imu]; frame sets and deadlines loose enough for a loaded test machine."""
    return config(channel, imu=imu_tables(**trim), source={"assembly_timeout_s": 0.2},
                  cycle={"deadline_s": 0.2})


def finite_within_limits(robot, q):
    return bool(np.all(np.isfinite(q)) and robot.within_limits(np.asarray(q))[0])


# ------------------------------------------------------------------ config


def test_imu_section_parsing_and_errors(tmp_path):
    c = parse_config(BASE, path=tmp_path / "a.toml")
    assert not c.imu.enabled and c.imu.model_path is None and not c.imu.trim.enabled
    (tmp_path / "cell.toml").write_text(
        'robot = "kuka-kr300-r2500"\nmodel = "m.onnx"\n[source]\nkind = "can"\ninterface = "virtual"\n'
        'channel = "x"\n[imu]\nenabled = true\nmodel = "est/imu.onnx"\n[imu.trim]\nenabled = true\n'
        'max_trim_mm = 0.3\nhistory = 64\n[imu.monitor]\nthreshold_mm = 1.5\n')
    c = load_config(tmp_path / "cell.toml")
    assert c.imu.enabled and c.imu.model_path == tmp_path / "est" / "imu.onnx"  # relative to the config file
    assert c.imu.trim.enabled and c.imu.trim.max_trim_mm == 0.3 and c.imu.trim.history == 64
    assert c.imu.trim.monitor_threshold_mm == 1.5 and c.imu.trim.gain_per_s == pytest.approx(1 / 600)
    bad = [
        ({"enabled": True}, "imu.model"),
        ({"enabled": 1, "model": "e.json"}, "imu.enabled"),
        ({"modle": "e.json"}, "imu.modle"),
        ({"trim": {"max_trim_mm": -0.1}}, "imu.trim"),
        ({"trim": {"gian_per_s": 1.0}}, "gian_per_s"),
        ({"trim": 1}, "imu.trim"),
        ({"monitor": {"threshold_mm": "1"}}, "imu.monitor.threshold_mm"),
        ({"monitor": {"threshold": 1}}, "imu.monitor.threshold"),
        ({"monitor": {"threshold_mm": 1}, "trim": {"monitor_threshold_mm": 2}}, "imu.monitor.threshold_mm"),
    ]
    for imu, key in bad:
        with pytest.raises(ConfigError) as e:
            parse_config({**BASE, "imu": imu}, path="/etc/edgecomp/x.toml")
        assert str(e.value).startswith("/etc/edgecomp/x.toml: ") and key in str(e.value), (imu, str(e.value))
    with pytest.raises(ConfigError, match="imu.enabled: needs a CAN source"):
        parse_config({**BASE, "source": {"kind": "modbus", "port": 0}, "imu": {"enabled": True, "model": "e.json"}},
                     path="x.toml")


# ------------------------------------------------------------------ daemon


def test_disabled_imu_frames_are_unknown_ids(channel):
    run = ImuRun(config(channel, source={"assembly_timeout_s": 0.2}, cycle={"deadline_s": 0.2}),
                 lambda path, robot: Identity())
    try:
        got = []
        for _ in range(5):
            run.imu_sample()
            got.append(run.target())
        time.sleep(0.05)
    finally:
        run.stop()
    assert run.daemon.imu_trim is None
    np.testing.assert_allclose([c.q_rad for c in got], [Q0] * 5, rtol=0, atol=1e-15)
    s = run.daemon.pipeline.stats()
    assert s.drops[DropReason.UNKNOWN_ID] == 5 * len(IMU_IDS) and s.frames_in == run.sent and s.balanced
    assert s.commands_out == 5


def test_trim_is_applied_bounded_then_freezes_on_dropout_and_recovers(channel, robot_base):
    est = PlantEstimator()
    p0 = fk_point(robot_base, Q0)[0]
    cfg = imu_config(channel)
    run = ImuRun(cfg, lambda path, robot: Identity(), imu_loader=lambda path: est)
    tr = run.daemon.imu_trim
    assert tr is not None and run.daemon.pipeline.trim is tr and tr.monitor.threshold_m == pytest.approx(0.25e-3)
    n_targets = 0
    try:
        # the robot is 0.29 mm off; the trim moves it back, at most 0.2 mm
        est.p = p0 + DRIFT_M
        moves = []
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            run.imu_sample(corrupt_part=3 if n_targets == 20 else None)
            c = run.target()
            n_targets += 1
            assert c is not None and finite_within_limits(robot_base, c.q_rad), (
                n_targets, {r.name: v for r, v in run.daemon.pipeline.stats().drops.items() if v})
            p = fk_point(robot_base, c.q_rad)[0]
            est.p = p + DRIFT_M
            moves.append(p - p0)
        moves = np.array(moves)
        size = np.linalg.norm(moves, axis=1)
        assert size.max() <= 0.2e-3 + 5e-6  # never beyond the bound (+ the wire's quantisation)
        assert size[-1] > 0.19e-3, size[-20:]  # saturated at the bound ...
        cos = moves[-1] @ -DRIFT_M / (size[-1] * np.linalg.norm(DRIFT_M))
        assert cos > 0.99  # ... against the drift
        err = np.linalg.norm(moves[-1] + DRIFT_M)
        assert err < 0.6 * np.linalg.norm(DRIFT_M)
        assert tr.state == TrimState.ACTIVE and not tr.alarm
        assert tr.monitor.count_over >= 1 and not tr.monitor.over_threshold  # 0.29 mm before, 0.09 mm after
        # dropout: targets only, beyond timeout_s (0.4 s)
        t_drop = time.monotonic()
        dmoves = []
        while time.monotonic() < t_drop + 0.9:
            c = run.target()
            n_targets += 1
            assert c is not None and finite_within_limits(robot_base, c.q_rad)
            dmoves.append(fk_point(robot_base, c.q_rad)[0] - p0)
        assert tr.alarm and tr.state == TrimState.FROZEN and tr.faults[TrimFault.DROPOUT] == 1
        dsize = np.linalg.norm(dmoves, axis=1)
        assert dsize.max() <= 0.2e-3 + 5e-6 and dsize[-1] < 0.8 * size[-1]  # decays toward zero
        time.sleep(0.25)  # a metrics refresh
        samples = parse_prometheus_text(fetch(run.daemon.metrics.url))
        assert samples["edgecomp_imu_trim_alarm"][()] == 1
        assert samples["edgecomp_imu_trim_state"][()] == int(TrimState.FROZEN)
        assert 0 <= samples["edgecomp_imu_trim_mm"][()] <= 0.2 + 1e-9
        assert "imu trim frozen (alarm)" in run.daemon._status_text()
        # the IMU is back: the alarm clears after recover_s
        t_back = time.monotonic()
        while time.monotonic() < t_back + 0.5:
            run.imu_sample()
            c = run.target()
            n_targets += 1
            est.p = fk_point(robot_base, c.q_rad)[0] + DRIFT_M
        assert not tr.alarm and tr.state == TrimState.ACTIVE
        time.sleep(0.05)
    finally:
        run.stop()
    s = run.daemon.pipeline.stats()
    # good IMU frames never reach the target assembler; the bad set is counted by the IMU rules
    assert s.drops[DropReason.UNKNOWN_ID] == 0
    assert s.drops[DropReason.BAD_CRC] == 1 and s.drops[DropReason.INCOMPLETE] == len(IMU_IDS) - 1, (
        {r.name: v for r, v in s.drops.items() if v}, {r.name: v for r, v in run.daemon._imu_asm.drop_counts.items() if v},
        s.frames_in, s.frames_forwarded, run.sent)
    assert s.commands_out == n_targets and s.balanced
    summary = [r for r in run.log_records() if r["event"] == "stopping"][-1]
    assert summary["imu"]["faults"]["DROPOUT"] == 1 and summary["imu"]["samples"] == run.k - 1, (summary, s)


def _linear_estimator_file(path, p0, k_m_per_c):
    """Window 2, stride 1: z = p0_z + k * temperature (mean of the window), x, y = p0."""
    n_in = 2 * N_FEATURES
    W = np.zeros((n_in, 3))
    W[N_FEATURES - 1, 2] = W[2 * N_FEATURES - 1, 2] = 0.5 * k_m_per_c
    spec = {"kind": "mlp", "x_offset": [0.0] * n_in, "x_scale": [1.0] * n_in,
            "layers": [{"W": W.tolist(), "b": [0.0] * 3, "activation": "linear"}],
            "y_offset": p0.tolist(), "y_scale": [1.0] * 3}
    doc = {"format": ESTIMATOR_FORMAT, "version": 1, "spec": spec,
           "imu": {"features": list(FEATURE_NAMES), "window": 2, "stride": 1}}
    path.write_text(json.dumps(doc))


def test_estimator_file_is_loaded_and_sees_the_decoded_frames(channel, tmp_path, robot_base):
    p0 = fk_point(robot_base, Q0)[0]
    _linear_estimator_file(tmp_path / "imu.json", p0, 1e-5)  # 40 degC -> +0.4 mm in z
    cfg = imu_config(channel, enabled=False)  # monitor only: commands pass unchanged
    cfg = dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, model_path=tmp_path / "imu.json"))
    run = ImuRun(cfg, lambda path, robot: Identity())
    tr = run.daemon.imu_trim
    try:
        assert isinstance(tr.estimator, ImuEstimator) and tr.estimator.window == 2
        got = []
        for _ in range(30):
            run.imu_sample(temp_c=40.0)
            got.append(run.target())
        time.sleep(0.05)
    finally:
        run.stop()
    np.testing.assert_allclose([c.q_rad for c in got], [Q0] * 30, rtol=0, atol=1e-15)
    assert tr.state == TrimState.DISABLED and tr.monitor.count_checked >= 25
    assert tr.monitor.deviation_m == pytest.approx(0.4e-3, abs=1e-9)
    assert tr.monitor.over_threshold and tr.monitor.count_over == tr.monitor.count_checked  # 0.4 > 0.25 mm


def test_estimator_load_failure_is_a_startup_error(channel, tmp_path):
    (tmp_path / "imu.json").write_text('{"format": "something else"}')
    tables = imu_tables()
    tables["model"] = str(tmp_path / "imu.json")
    log = io.StringIO()
    d = Daemon(config(channel, imu=tables), loader=lambda path, robot: Identity(), notify=SdNotify(address=""),
               log=JsonLog(log, level="debug", threaded=False))
    with pytest.raises(ModelError, match=r"imu\.json: not an edgecomp IMU estimator"):
        d.start()
    assert d.src_bus is None and d.pipeline is None  # nothing was started
    assert any(json.loads(line)["event"] == "imu_load_failed" for line in log.getvalue().splitlines())
    d.log.close()


# ------------------------------------------------------------------ edgecomp train --model imu


def test_cli_train_imu_writes_an_estimator_the_daemon_loads(tmp_path, capsys):
    from edgecomp.cli import main
    from runtime.imu import load_estimator
    from trainer.imu_sim import read_imu_csv

    csv, out = tmp_path / "imu.csv", tmp_path / "imu.onnx"
    assert main(["simulate", "--robot", ROBOT, "--kind", "imu", "--n", "2500", "--seed", "1", "--out", str(csv)]) == 0
    capsys.readouterr()
    args = ["train", "--robot", ROBOT, "--data", str(csv), "--model", "imu", "--out", str(out), "--window", "2",
            "--stride", "3", "--epochs", "2", "--cv-epochs", "1",
            "--grid", '{"hidden_layers": [1], "width": [8, 16], "lr": [0.003], "activation": ["tanh"]}']
    assert main(args + ["--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["kind"] == "imu" and s["n"] == 2500 and len(s["grid"]) == 2 and s["best"]["width"] in (8, 16)
    assert s["holdout"]["n"] > 0 and np.isfinite(s["holdout"]["rms_mm"])
    # the ONNX file (self-tested on load) and the JSON beside it compute the same estimates
    onnx_est, json_est = load_estimator(out), load_estimator(out.with_suffix(".json"))
    assert onnx_est.window == json_est.window == 2 and onnx_est.stride == 3
    F = np.asarray(read_imu_csv(csv).features[:200], dtype=np.float64)
    a, b = onnx_est.estimate_batch(F), json_est.estimate_batch(F)
    assert np.isnan(a[: onnx_est.span - 1]).all()
    np.testing.assert_allclose(a[onnx_est.span - 1:], b[json_est.span - 1:], atol=1e-6)
    # no overwrite without --force; the robot must be the recording's
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["train", "--robot", "abb-irb120", "--data", str(csv), "--model", "imu",
                 "--out", str(tmp_path / "x.json")]) == 2
    assert "kuka-kr300-r2500" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
