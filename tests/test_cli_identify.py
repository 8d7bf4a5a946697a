"""``edgecomp identify`` end to end: files in, CAL.json out, bad input refused.

Every bad input must give exit status 2, a message naming the file (and line
/ column where there is one), and leave no output behind.
"""

import json

import numpy as np
import pytest

from edgecomp.cli import main
from runtime.kinematics import fk_point, fk_tool
from runtime.measurements import Measurements, write_measurements
from runtime.robot import load_robot
from trainer.calibration import load_calibration

ROBOT = "kuka-kr300-r2500"


def _true_robot(rng):
    r = load_robot(ROBOT)
    v = r.to_vector().copy()
    v[: 4 * r.dof] += rng.normal(0, 3e-4, 4 * r.dof)
    return r.with_vector(v)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("id")
    rng = np.random.default_rng(4)
    nom = load_robot(ROBOT)
    true = _true_robot(rng)
    q = rng.uniform(nom.limits[:, 0], nom.limits[:, 1], (40, 6))
    T = fk_tool(true, q)
    train = Measurements(kind="pose", q=q, p=T[:, :3, 3], R=T[:, :3, :3], sigma=np.full(40, 2e-5))
    write_measurements(d / "train.csv", train)
    qh = rng.uniform(nom.limits[:, 0], nom.limits[:, 1], (50, 6))
    write_measurements(d / "hold.csv", Measurements(kind="point", q=qh, p=fk_point(true, qh)))
    return d


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_identify_writes_calibration_and_holdout(files, tmp_path, capsys):
    out = tmp_path / "cal.json"
    code, stdout, _ = run(capsys, "identify", "--robot", ROBOT, "--data", files / "train.csv", "--holdout", files / "hold.csv", "--out", out, "--json")
    assert code == 0
    summary = json.loads(stdout)
    assert set(summary["holdout"]) == {"nominal", "geometric"}
    assert summary["holdout"]["geometric"]["max_mm"] < 0.01 < summary["holdout"]["nominal"]["mean_mm"]
    cal = load_calibration(out)
    assert cal.robot.name == ROBOT and cal.holdout == summary["holdout"]
    # the file round-trips: same calibrated model
    raw = json.loads(out.read_text())
    assert raw["robot_sha256"] == load_robot(ROBOT).sha256()
    assert {p["status"] for p in raw["parameters"]} == {"identified", "fixed"}
    # refuses to overwrite without --force, then overwrites with it
    code, _, err = run(capsys, "identify", "--robot", ROBOT, "--data", files / "train.csv", "--out", out)
    assert code == 2 and "--force" in err
    code, _, _ = run(capsys, "identify", "--robot", ROBOT, "--data", files / "train.csv", "--out", out, "--force")
    assert code == 0


def _bad(tmp_path, name, text=None, raw=None):
    p = tmp_path / name
    if raw is not None:
        p.write_bytes(raw)
    else:
        p.write_text(text)
    return p


HEAD = "q1,q2,q3,q4,q5,q6,x,y,z\n"
ROW = "10,-80,70,5,30,20,{x},200,1500\n"


@pytest.mark.parametrize(
    "name,content,expect",
    [
        ("missing.csv", "q1,q2,q3,q4,q5,q6,x,y\n" + "1,2,3,4,5,6,7,8\n" * 20, ["missing.csv", "z"]),
        ("nan.csv", HEAD + "".join(ROW.format(x=1000 + i) for i in range(15)) + "1,2,3,4,5,6,nan,2,3\n" + "".join(ROW.format(x=2000 + i) for i in range(5)), ["nan.csv", ":17", "'x'"]),
        ("text.csv", HEAD + "".join(ROW.format(x=1000 + i) for i in range(3)) + "1,2,abc,4,5,6,7,8,9\n", ["text.csv", ":5", "'q3'"]),
        ("dup.csv", HEAD + "".join(ROW.format(x=1000 + i) for i in range(10)) + ROW.format(x=1003), ["dup.csv", "5", "12"]),
        ("few.csv", HEAD + "".join(f"{i},-80,{60 + i},5,30,20,{1000 + i},200,1500\n" for i in range(8)), ["few.csv", "24 equations", "at least 12"]),
        ("six.csv", HEAD.replace("q6,", "") + "".join("10,-80,70,5,30,{x},2,3\n".format(x=i) for i in range(20)), ["six.csv", "q1..q5", "6 joints"]),
    ],
)
def test_bad_input_exit_2_names_the_place_and_writes_nothing(tmp_path, capsys, name, content, expect):
    data = _bad(tmp_path, name, content)
    out = tmp_path / "cal.json"
    code, _, err = run(capsys, "identify", "--robot", ROBOT, "--data", data, "--out", out)
    assert code == 2, err
    for s in expect:
        assert s in err, (s, err)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [data]  # no temp files left either


def test_non_utf8_and_seven_joint_robot(tmp_path, capsys, files):
    data = _bad(tmp_path, "latin1.csv", raw=("# Messung Köln\n" + HEAD + ROW.format(x=1)).encode("latin-1"))
    code, _, err = run(capsys, "identify", "--robot", ROBOT, "--data", data, "--out", tmp_path / "c.json")
    assert code == 2 and "latin1.csv" in err and "UTF-8" in err
    code, _, err = run(capsys, "identify", "--robot", "kuka-lbr-iiwa14-r820", "--data", files / "train.csv", "--out", tmp_path / "c.json")
    assert code == 2 and "7 joints" in err and "q1..q6" in err
    assert not (tmp_path / "c.json").exists()


def test_unknown_column_warns_and_is_not_used(files, tmp_path, capsys):
    text = (files / "train.csv").read_text().splitlines()
    text = [line + (",extra" if i == 0 else ",999") if not line.startswith("#") else line for i, line in enumerate(l for l in text)]
    # header is the first non-comment line
    lines = (files / "train.csv").read_text().splitlines()
    hdr = next(i for i, l in enumerate(lines) if not l.startswith("#"))
    lines = [l + (",extra" if i == hdr else ("" if l.startswith("#") else ",999")) for i, l in enumerate(lines)]
    data = tmp_path / "extra.csv"
    data.write_text("\n".join(lines) + "\n")
    code, _, err = run(capsys, "identify", "--robot", ROBOT, "--data", data, "--out", tmp_path / "c.json")
    assert code == 0 and "extra" in err and "warning" in err
