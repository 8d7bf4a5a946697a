"""``edgecomp train``: data -> ONNX; the file agrees with the Python reference and improves held-out accuracy."""

import numpy as np
import pytest

from edgecomp.cli import main
from runtime.compensator import Compensator
from runtime.measurements import Measurements, write_measurements
from runtime.robot import load_robot
from trainer.export import reference_outputs
from trainer.simulator import SimConfig, SimulatedRobot
from trainer.train import farthest_point_subset, train_compensator

ROBOT = "kuka-kr300-r2500"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("train")
    robot = load_robot(ROBOT)
    sim = SimulatedRobot(robot, SimConfig())
    rng = np.random.default_rng(11)
    # over the whole workspace: the geometric model leaves the compliance / gear error the GPR learns
    q = sim.sample_joints(150, rng=rng)
    write_measurements(d / "train.csv", sim.measure(q, "point", rng=rng), force=True)
    qh = sim.sample_joints(100, rng=rng)
    write_measurements(d / "hold.csv", Measurements(kind="point", q=qh, p=sim.true_point(qh), source="hold"), force=True)
    write_measurements(d / "wire.csv", sim.measure(q, "distance", rng=rng), force=True)
    return d


def test_train_gpr_end_to_end(files):
    robot = load_robot(ROBOT)
    out = files / "g.onnx"
    res = train_compensator(robot, _read(files / "train.csv", robot), "gpr", out=out,
                            holdout=_read(files / "hold.csv", robot), options={"n_restarts_optimizer": 0})
    h = res.holdout
    assert set(h) == {"nominal", "geometric", "hybrid"}
    assert h["hybrid"]["mean_mm"] < h["geometric"]["mean_mm"] < h["nominal"]["mean_mm"]
    comp = Compensator.load(out, robot=robot)
    assert comp.kind == "gpr" and comp.has_sigma
    import json

    assert json.loads(comp.metadata["edgecomp.metrics"])["holdout"]["hybrid"]["mean_mm"] == pytest.approx(h["hybrid"]["mean_mm"])
    # the file computes what the Python reference computes (an independent numpy path)
    q = np.radians(np.array([[10.0, -80, 90, 20, 60, -10], [-20, -70, 70, -30, 45, 30]]))
    ref = reference_outputs("gpr", q, nominal=robot, calibration=res.calibration, residual_spec=res.estimator.to_spec(),
                            n_iter=res.export.n_iter)
    np.testing.assert_allclose(comp.compensate(q), ref["q_cmd"], atol=1e-9)


def test_cli_train_json_and_no_overwrite(files, capsys):
    import json

    out = files / "e.onnx"
    args = ["train", "--robot", ROBOT, "--data", str(files / "train.csv"), "--model", "elm", "--hidden", "40",
            "--holdout", str(files / "hold.csv"), "--out", str(out)]
    assert main(args + ["--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert set(s["holdout"]) == {"nominal", "geometric", "hybrid"} and s["n_nodes"] > 0
    assert Compensator.load(out, robot=load_robot(ROBOT)).kind == "elm"
    assert main(args) == 2  # refuses to overwrite
    assert "exists" in capsys.readouterr().err


def test_cli_train_bpnn_on_identified_geometry(tmp_path, capsys):
    """``train --model bpnn``: identified geometry + BPNN; the held-out hybrid is not worse than geometric."""
    import json

    from trainer.bpnn import BPNNCompensator

    robot = load_robot(ROBOT)
    sim = SimulatedRobot(robot, SimConfig())
    rng = np.random.default_rng(23)
    q = sim.sample_joints(150, rng=rng)
    write_measurements(tmp_path / "poses.csv", sim.measure(q, "pose", rng=rng), force=True)
    qh = sim.sample_joints(100, rng=rng)
    write_measurements(tmp_path / "hold.csv", Measurements(kind="point", q=qh, p=sim.true_point(qh), source="hold"),
                       force=True)
    out = tmp_path / "b.onnx"
    assert main(["train", "--robot", ROBOT, "--data", str(tmp_path / "poses.csv"), "--model", "bpnn",
                 "--holdout", str(tmp_path / "hold.csv"), "--out", str(out), "--json"]) == 0
    h = json.loads(capsys.readouterr().out)["holdout"]
    assert h["geometric"]["mean_mm"] < 0.5 * h["nominal"]["mean_mm"]
    assert h["hybrid"]["mean_mm"] <= 1.10 * h["geometric"]["mean_mm"]
    comp = Compensator.load(out, robot=robot)
    assert comp.kind == "bpnn"
    assert json.loads(comp.metadata["edgecomp.geometric_stage"])["n_iter"] == comp.n_iter > 0
    # the file's command is BPNNCompensator.command on the identified model (same training, same seed)
    res = train_compensator(robot, _read(tmp_path / "poses.csv", robot), "bpnn")
    est = res.estimator
    assert isinstance(est, BPNNCompensator) and est.target_model is robot and est.robot is res.calibration.robot
    qt = sim.sample_joints(50, rng=np.random.default_rng(2))
    np.testing.assert_allclose(comp.compensate(qt), est.command(qt), atol=1e-9)


def _read(path, robot):
    from runtime.measurements import read_measurements

    return read_measurements(path, dof=robot.dof)


def test_train_geometric_from_a_calibration_file(files):
    cal = files / "cal.json"
    assert main(["identify", "--robot", ROBOT, "--data", str(files / "train.csv"), "--out", str(cal)]) == 0
    out = files / "geo.onnx"
    assert main(["train", "--robot", ROBOT, "--data", str(files / "train.csv"), "--calib", str(cal), "--model", "geometric",
                 "--out", str(out)]) == 0
    assert Compensator.load(out, robot=load_robot(ROBOT)).kind == "geometric"
    # a calibration of another robot is refused
    assert main(["train", "--robot", "abb-irb120", "--data", str(files / "train.csv"), "--calib", str(cal),
                 "--model", "geometric", "--out", str(files / "y.onnx")]) == 2


def test_clear_refusals(files, capsys):
    # draw-wire data cannot train a residual; point data cannot train the BPNN
    assert main(["train", "--robot", ROBOT, "--data", str(files / "wire.csv"), "--model", "gpr", "--out", str(files / "x.onnx")]) == 2
    assert "distance" in capsys.readouterr().err
    assert main(["train", "--robot", ROBOT, "--data", str(files / "wire.csv"), "--model", "bpnn", "--out", str(files / "x.onnx")]) == 2
    assert "distance" in capsys.readouterr().err
    assert not (files / "x.onnx").exists()
    # wrong robot for the data
    assert main(["train", "--robot", "kuka-lbr-iiwa14-r820", "--data", str(files / "train.csv"), "--model", "geometric",
                 "--out", str(files / "x.onnx")]) == 2


def test_farthest_point_subset_spreads():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.01, (500, 2)), [[5.0, 5.0], [-5.0, 5.0]]])
    idx = farthest_point_subset(x, 3, seed=0)
    assert {500, 501} <= set(idx.tolist())  # the two outliers are always picked
    assert len(idx) == 3 and len(set(idx.tolist())) == 3
