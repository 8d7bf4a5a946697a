"""``edgecomp compensate`` and ``edgecomp predict`` end to end.

Degrees in, degrees out: the written numbers are held to the numpy
reference of the test model (tests/test_compensator.py) evaluated on the
file's exact degree values. Bad input gives exit status 2, a message naming
the file (and line), and no output.
"""

from __future__ import annotations

import csv
import re
import json

import numpy as np
import pytest

pytest.importorskip("onnx", reason="the test models are built with onnx.helper (train extra)")

from test_compensator import ROBOT, build_model, exported_geometric, model_params, nan_model, reference, rigid  # noqa: E402, F401

from edgecomp.cli import main  # noqa: E402
from runtime.measurements import read_joints, read_measurements  # noqa: E402
from runtime.robot import load_robot  # noqa: E402

DEG = [
    [0.0, -90.0, 90.0, 0.0, 45.0, 0.0],
    [10.5, -33.25, 100.125, -170.0, 12.0, 359.5],
    [-120.0, -45.0, 20.0, 33.3, -99.9, 0.001],
    [10.5, -33.25, 100.125, -170.0, 12.0, 359.5],  # a program may visit a point twice
    [1e-9, 2.0, -3.0, 4.0, -5.0, 6.0],
]


@pytest.fixture(scope="module")
def params():
    return model_params(seed=21)


@pytest.fixture(scope="module")
def files(tmp_path_factory, params):
    d = tmp_path_factory.mktemp("cli")
    (d / "m.onnx").write_bytes(build_model(params))
    T = rigid(np.random.default_rng(22))
    (d / "mt.onnx").write_bytes(build_model(params, outputs=("q_cmd", "p"), meta={"edgecomp.tracker": json.dumps(T.tolist())}))
    lines = ["# offline program, degrees", "q1,q2,q3,q4,q5,q6,id"]
    lines += [",".join(repr(v) for v in row) + f",P{i}" for i, row in enumerate(DEG)]
    (d / "j.csv").write_text("\n".join(lines) + "\n")
    eu = ["q1;q2;q3;q4;q5;q6"] + [";".join(repr(v).replace(".", ",") for v in row) for row in DEG]
    (d / "j_eu.csv").write_text("\n".join(eu) + "\n")
    return d, T


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _rows(path):
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    return rows[0], rows[1:]


def test_compensate_degrees_round_trip(files, params, tmp_path, capsys):
    d, _ = files
    out = tmp_path / "c.csv"
    code, stdout, err = run(capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j.csv", "--out", out, "--json")
    assert code == 0, err
    header, rows = _rows(out)
    assert header == ["q1", "q2", "q3", "q4", "q5", "q6", "id"]
    assert [r[-1] for r in rows] == [f"P{i}" for i in range(len(DEG))]
    got_deg = np.array([[float(v) for v in r[:6]] for r in rows])
    want_deg = np.rad2deg(reference(params, np.deg2rad(np.array(DEG)))["q_cmd"])
    np.testing.assert_allclose(got_deg, want_deg, rtol=0, atol=1e-9)
    assert np.abs(got_deg - np.array(DEG)).max() > 1e-3  # it did correct something
    summary = json.loads(stdout)
    assert summary["n"] == len(DEG) and summary["kind"] == "bpnn" and summary["robot"] == ROBOT
    assert summary["max_correction_deg"] == pytest.approx(np.abs(want_deg - np.array(DEG)).max(), abs=1e-9)
    # the output is a joint file again
    q_back, extra = read_joints(out, dof=6)
    np.testing.assert_allclose(q_back, np.deg2rad(want_deg), rtol=0, atol=1e-10)
    assert extra == {"id": [f"P{i}" for i in range(len(DEG))]}


def test_compensate_european_file_and_robot_check(files, params, tmp_path, capsys):
    d, _ = files
    out = tmp_path / "c.csv"
    code, _, err = run(
        capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j_eu.csv", "--sep", ";", "--decimal", ",",
        "--robot", ROBOT, "--out", out,
    )
    assert code == 0, err
    assert "outside the joint limits" in err  # 359.5 deg on joint 6 of the KR300 (limit 350)
    header, rows = _rows(out)
    assert header == [f"q{i}" for i in range(1, 7)]
    got_deg = np.array([[float(v) for v in r] for r in rows])
    want_deg = np.rad2deg(reference(params, np.deg2rad(np.array(DEG)))["q_cmd"])
    np.testing.assert_allclose(got_deg, want_deg, rtol=0, atol=1e-9)


def test_compensate_never_overwrites_without_force(files, tmp_path, capsys):
    d, _ = files
    out = tmp_path / "c.csv"
    out.write_text("keep me\n")
    code, _, err = run(capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j.csv", "--out", out)
    assert code == 2 and "--force" in err and out.read_text() == "keep me\n"
    code, _, _ = run(capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j.csv", "--out", out, "--force")
    assert code == 0 and out.read_text().startswith("q1,")


def test_compensate_refuses_model_for_another_robot(files, tmp_path, capsys):
    d, _ = files
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j.csv", "--robot", "abb-irb120", "--out", out)
    assert code == 2 and "m.onnx" in err and ROBOT in err and "abb-irb120" in err
    assert not out.exists()


def test_bad_model_files(files, tmp_path, capsys):
    d, _ = files
    blob = (d / "m.onnx").read_bytes()
    cases = {"trunc.onnx": blob[: len(blob) // 2], "text.onnx": b"q1,q2\n", "empty.onnx": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        for cmd in ("compensate", "predict"):
            out = tmp_path / f"{cmd}.csv"
            code, stdout, err = run(capsys, cmd, "--model", tmp_path / name, "--joints", d / "j.csv", "--out", out)
            assert code == 2, (name, cmd, err)
            assert name in err and "Traceback" not in err and not out.exists()
    code, _, err = run(capsys, "compensate", "--model", tmp_path / "none.onnx", "--joints", d / "j.csv", "--out", tmp_path / "x.csv")
    assert code == 2 and "none.onnx" in err


@pytest.mark.parametrize(
    "text, match",
    [
        ("q1,q2,q3,q4,q5,q6\n0,0,0,0,0,0\n0,0,abc,0,0,0\n", r"j\.csv:3.*'q3'"),
        ("q1,q2,q3,q4,q5\n0,0,0,0,0\n", r"j\.csv:1.*5 .*6 joint"),
        ("# c\nq1,q2,q3,q4,q5,q6\n0,0,0,0,0,0\n0,0,0,nan,0,0\n", r"j\.csv:4.*'q4'"),
        ("q1,q2,q3,q4,q5,q6\n0,0,0,0,0\n", r"j\.csv:2"),
    ],
)
def test_bad_joint_files(files, tmp_path, capsys, text, match):
    d, _ = files
    j = tmp_path / "j.csv"
    j.write_text(text)
    for cmd in ("compensate", "predict"):
        out = tmp_path / f"{cmd}.csv"
        code, _, err = run(capsys, cmd, "--model", d / "m.onnx", "--joints", j, "--out", out)
        assert code == 2, err
        assert re.search(match, err), err
        assert not out.exists()


def test_predict_base_frame(files, params, tmp_path, capsys):
    d, _ = files
    out = tmp_path / "p.csv"
    code, stdout, err = run(capsys, "predict", "--model", d / "m.onnx", "--joints", d / "j.csv", "--out", out, "--json")
    assert code == 0, err
    header, rows = _rows(out)
    assert header == [f"q{i}" for i in range(1, 7)] + ["x", "y", "z", "sigma_mm", "id"]
    ref = reference(params, np.deg2rad(np.array(DEG)))
    got = np.array([[float(v) for v in r[6:10]] for r in rows])
    np.testing.assert_allclose(got[:, :3], ref["p"] * 1000.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(got[:, 3], ref["sigma"][:, 0] * 1000.0, rtol=1e-8, atol=0)
    np.testing.assert_allclose(np.array([[float(v) for v in r[:6]] for r in rows]), DEG, rtol=0, atol=1e-9)
    summary = json.loads(stdout)
    assert summary["n"] == len(DEG) and summary["frame"] == "base" and summary["sigma"] is True


def test_predict_tracker_frame_is_a_point_file(files, params, tmp_path, capsys):
    d, T = files
    out = tmp_path / "p.csv"
    deg = np.array(DEG)[[0, 1, 2, 4]]  # no repeated row: the measurement reader refuses duplicates
    j = tmp_path / "j.csv"
    j.write_text("q1,q2,q3,q4,q5,q6\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in deg) + "\n")
    code, _, err = run(capsys, "predict", "--model", d / "mt.onnx", "--joints", j, "--frame", "tracker", "--out", out)
    assert code == 0, err
    m = read_measurements(out, dof=6)
    assert m.kind == "point"
    p_base = reference(params, np.deg2rad(deg))["p"]
    p_tracker = (T[:3, :3] @ p_base.T).T + T[:3, 3]
    np.testing.assert_allclose(m.p, p_tracker, rtol=0, atol=1e-9)  # m
    np.testing.assert_allclose(m.q, np.deg2rad(deg), rtol=0, atol=1e-12)
    # base frame of the same model differs by the transform
    out_b = tmp_path / "pb.csv"
    assert run(capsys, "predict", "--model", d / "mt.onnx", "--joints", j, "--out", out_b)[0] == 0
    np.testing.assert_allclose(read_measurements(out_b, dof=6).p, p_base, rtol=0, atol=1e-9)


def test_predict_tracker_frame_needs_a_tracker_transform(files, tmp_path, capsys):
    d, _ = files
    out = tmp_path / "p.csv"
    code, _, err = run(capsys, "predict", "--model", d / "m.onnx", "--joints", d / "j.csv", "--frame", "tracker", "--out", out)
    assert code == 2 and "no tracker transform" in err and "m.onnx" in err and not out.exists()


def test_predict_refuses_clashing_column(files, tmp_path, capsys):
    d, _ = files
    j = tmp_path / "j.csv"
    j.write_text("q1,q2,q3,q4,q5,q6,x\n0,0,0,0,0,0,1\n")
    out = tmp_path / "p.csv"
    code, _, err = run(capsys, "predict", "--model", d / "m.onnx", "--joints", j, "--out", out)
    assert code == 2 and "'x'" in err and not out.exists()


def test_seven_joint_model(tmp_path, capsys):
    iiwa = load_robot("kuka-lbr-iiwa14-r820")
    p7 = model_params(dof=7, hidden=(10,), seed=23)
    (tmp_path / "m7.onnx").write_bytes(build_model(p7, robot=iiwa, outputs=("q_cmd", "p")))
    deg = np.random.default_rng(24).uniform(-90, 90, (20, 7)).round(4)
    j = tmp_path / "j.csv"
    j.write_text(",".join(f"q{i}" for i in range(1, 8)) + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in deg) + "\n")
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "compensate", "--model", tmp_path / "m7.onnx", "--joints", j, "--robot", iiwa.name, "--out", out)
    assert code == 0, err
    got = np.array([[float(v) for v in r] for r in _rows(out)[1]])
    np.testing.assert_allclose(got, np.rad2deg(reference(p7, np.deg2rad(deg))["q_cmd"]), rtol=0, atol=1e-9)
    # a 6-joint file for the 7-joint model
    j6 = tmp_path / "j6.csv"
    j6.write_text("q1,q2,q3,q4,q5,q6\n0,0,0,0,0,0\n")
    code, _, err = run(capsys, "compensate", "--model", tmp_path / "m7.onnx", "--joints", j6, "--out", tmp_path / "c6.csv")
    assert code == 2 and "j6.csv:1" in err


def test_help(capsys):
    for cmd in ("compensate", "predict"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        assert "--model" in capsys.readouterr().out


def test_correction_limit(files, params, tmp_path, capsys):
    """Targets whose correction exceeds --max-correction-deg: exit 2, the rows named, nothing written."""
    d, _ = files
    corr = np.abs(np.rad2deg(reference(params, np.deg2rad(np.array(DEG)))["q_cmd"]) - np.array(DEG)).max(axis=1)
    limit = float(np.sort(corr)[1] + np.sort(corr)[2]) / 2  # between the 2nd and 3rd smallest
    over = np.flatnonzero(corr > limit)
    assert 0 < over.size < len(DEG)
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j.csv", "--out", out,
                       "--max-correction-deg", f"{limit:.9f}")
    assert code == 2 and not out.exists(), err
    listed = ", ".join(f"{i + 1} (id P{i})" for i in over)
    assert f"{over.size} target(s) need a correction over" in err and f"data row(s) {listed};" in err, err
    code, _, err = run(capsys, "compensate", "--model", d / "m.onnx", "--joints", d / "j.csv", "--out", out,
                       "--max-correction-deg", "0")
    assert code == 0 and out.exists(), err


def test_exported_geometric_model_cli(exported_geometric, tmp_path, capsys):
    """A model from the exporter: the identified robot, given the written commands,
    reaches the nominal positions of the program."""
    from runtime.kinematics import fk_point

    path, nom, model, _ = exported_geometric
    lo, hi = nom.limits[:, 0], nom.limits[:, 1]
    deg = np.rad2deg(np.random.default_rng(41).uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo), (30, 6))).round(3)
    j = tmp_path / "j.csv"
    j.write_text("q1,q2,q3,q4,q5,q6,id\n" + "\n".join(",".join(repr(float(v)) for v in r) + f",T{i}" for i, r in enumerate(deg)) + "\n")
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "compensate", "--model", path, "--joints", j, "--robot", ROBOT, "--out", out)
    assert code == 0, err
    q_cmd, extra = read_joints(out, dof=6)
    assert extra["id"] == [f"T{i}" for i in range(30)]
    q = np.deg2rad(deg)
    err_m = np.linalg.norm(fk_point(model, q_cmd) - fk_point(nom, q), axis=1)
    before = np.linalg.norm(fk_point(model, q) - fk_point(nom, q), axis=1)
    assert np.max(err_m) < 1e-6 < 1e-3 < np.min(before), (np.max(err_m), np.min(before))


def test_model_failing_on_a_target_names_the_row(tmp_path, capsys, monkeypatch):
    """A target where the model gives a non-finite command: exit 2 with the data row, even past
    the first chunk, nothing written."""
    import edgecomp.commands.compensate as cc

    monkeypatch.setattr(cc, "CHUNK", 4)
    (tmp_path / "nan.onnx").write_bytes(nan_model(model_params(seed=11)))
    deg = np.full((9, 6), 10.0)
    deg[6, 0] = -10.0  # q1 < 0: NaN; data row 7, in the second chunk
    j = tmp_path / "j.csv"
    j.write_text("q1,q2,q3,q4,q5,q6\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in deg) + "\n")
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "compensate", "--model", tmp_path / "nan.onnx", "--joints", j, "--out", out)
    assert code == 2 and "j.csv: data row 7:" in err and "non-finite" in err and not out.exists(), err
