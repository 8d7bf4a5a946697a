"""``edgecomp plan``: the tracker-side session init -> add -> next -> add -> status, and auto.

Measurements come from ``edgecomp simulate --joints`` (the simulated robot
measured at exactly the configurations the planner asked for), so the test
is the workflow a person at the tracker follows.
"""

import json

import numpy as np
import pytest

from edgecomp.cli import main
from runtime.measurements import read_joints
from trainer.planner import PlanSession

REGION = """\
description = "pick station"
q1 = [-30, 30]
q2 = [-90, -50]
q3 = [60, 110]
q4 = [-30, 30]
q5 = [30, 90]
q6 = [-30, 30]
"""


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys, *argv):
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


@pytest.fixture()
def region(tmp_path):
    p = tmp_path / "cell.toml"
    p.write_text(REGION)
    return p


def test_help_of_every_action(capsys):
    for action in ("init", "next", "add", "status", "auto"):
        with pytest.raises(SystemExit) as e:
            main(["plan", action, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "--session" in out or action == "auto"
    with pytest.raises(SystemExit) as e:
        main(["plan", "--help"])
    assert e.value.code == 0
    assert "init" in capsys.readouterr().out


def test_tracker_session_round_trip(capsys, tmp_path, region):
    s = tmp_path / "s.json"
    first = tmp_path / "first.csv"
    j = run_json(capsys, "plan", "init", "--robot", "kuka-kr300-r2500", "--region", region, "--session", s,
                 "--n-candidates", 400, "--out", first)
    assert j["n_candidates"] == 400 and len(j["next"]) == 5
    q_first, extra = read_joints(first, dof=6)
    np.testing.assert_allclose(np.rad2deg(q_first), [p["q_deg"] for p in j["next"]], atol=1e-8)
    assert extra["id"] == [f"cand{p['candidate']}" for p in j["next"]]
    # the initial points lie in the region (degrees)
    lo = np.array([-30, -90, 60, -30, 30, -30])
    hi = np.array([30, -50, 110, 30, 90, 30])
    assert np.all((np.rad2deg(q_first) >= lo) & (np.rad2deg(q_first) <= hi))

    # 'next' during the initial phase repeats the initial points and changes nothing
    before = s.read_bytes()
    j = run_json(capsys, "plan", "next", "--session", s)
    assert j["initial_phase"] and len(j["next"]) == 5
    assert s.read_bytes() == before

    # measure them (simulated tracker), add
    m1 = tmp_path / "m1.csv"
    rc, _, err = run(capsys, "simulate", "--robot", "kuka-kr300-r2500", "--joints", first, "--out", m1, "--seed", 3)
    assert rc == 0, err
    j = run_json(capsys, "plan", "add", "--session", s, "--data", m1)
    assert j["added"] == 5 and j["matched"] == 5 and j["n_measured"] == 5
    assert j["entry"]["n"] == 5 and j["entry"]["sigma_max_mm"] > 0

    # adding the same file again is refused with the file and line, and nothing changes
    before = s.read_bytes()
    rc, _, err = run(capsys, "plan", "add", "--session", s, "--data", m1)
    assert rc == 2 and "m1.csv:3" in err and "already measured" in err
    assert s.read_bytes() == before

    # next: the candidate of largest sigma (not one of the measured), written as a joint file
    nxt = tmp_path / "next.csv"
    j = run_json(capsys, "plan", "next", "--session", s, "--count", 2, "--out", nxt)
    assert not j["initial_phase"] and len(j["next"]) == 2
    picked = [p["candidate"] for p in j["next"]]
    session = PlanSession.load(s)
    sig = session.sigma_map(session.fit())
    assert picked[0] == int(np.argmax(np.where(np.isin(np.arange(400), session.measured_candidates()), -1, sig)))
    assert len(set(picked)) == 2 and not set(picked) & set(session.measured_candidates().tolist())
    # --out exists now: refused without --force
    rc, _, err = run(capsys, "plan", "next", "--session", s, "--out", nxt)
    assert rc == 2 and "--force" in err

    m2 = tmp_path / "m2.csv"
    assert run(capsys, "simulate", "--robot", "kuka-kr300-r2500", "--joints", nxt, "--out", m2, "--seed", 4)[0] == 0
    j = run_json(capsys, "plan", "add", "--session", s, "--data", m2)
    assert j["n_measured"] == 7

    j = run_json(capsys, "plan", "status", "--session", s)
    assert [h["n"] for h in j["history"]] == [5, 7]
    assert j["model"]["source"] == "nominal" and not j["stopped"]
    rc, out, _ = run(capsys, "plan", "status", "--session", s)
    assert rc == 0 and "sigma spread" in out and "running" in out


def test_init_with_calibration_and_candidate_file(capsys, tmp_path):
    # a calibration from simulated poses, then a candidate list instead of a grid
    train = tmp_path / "train.csv"
    cal = tmp_path / "cal.json"
    assert run(capsys, "simulate", "--robot", "kuka-kr300-r2500", "--kind", "pose", "--n", 40, "--out", train)[0] == 0
    assert run(capsys, "identify", "--robot", "kuka-kr300-r2500", "--data", train, "--out", cal)[0] == 0
    cand = tmp_path / "cand.csv"
    rng = np.random.default_rng(0)
    q = np.column_stack([rng.uniform(-20, 20, 60), rng.uniform(-80, -60, 60), rng.uniform(70, 100, 60),
                         rng.uniform(-20, 20, 60), rng.uniform(40, 80, 60), rng.uniform(-20, 20, 60)])
    q = np.round(q, 6)
    cand.write_text("q1,q2,q3,q4,q5,q6\n" + "\n".join(",".join(f"{v:.6f}" for v in row) for row in q) + "\n")
    s = tmp_path / "s.json"
    j = run_json(capsys, "plan", "init", "--robot", "kuka-kr300-r2500", "--candidates", cand, "--calib", cal,
                 "--session", s, "--n-init", 4)
    assert j["n_candidates"] == 60 and len(j["next"]) == 4
    assert j["model"]["source"] == "calibration"
    d = json.loads(s.read_text())
    assert d["model"]["calibration"]["path"] == str(cal) and len(d["model"]["calibration"]["sha256"]) == 64
    assert d["candidates_file"]["path"] == str(cand)
    np.testing.assert_allclose(d["candidates_deg"], q, atol=1e-9)
    # an existing session is not overwritten without --force
    rc, _, err = run(capsys, "plan", "init", "--robot", "kuka-kr300-r2500", "--candidates", cand, "--session", s)
    assert rc == 2 and "--force" in err


def test_bad_inputs_exit_2_with_a_clear_message(capsys, tmp_path, region):
    bad = tmp_path / "bad.toml"
    bad.write_text("q2 = [-200, -50]\n")
    rc, _, err = run(capsys, "plan", "init", "--robot", "kuka-kr300-r2500", "--region", bad, "--session", tmp_path / "s.json")
    assert rc == 2 and "bad.toml" in err and "q2" in err
    assert not (tmp_path / "s.json").exists()
    rc, _, err = run(capsys, "plan", "status", "--session", tmp_path / "missing.json")
    assert rc == 2 and "missing.json" in err
    broken = tmp_path / "broken.json"
    broken.write_text('{"kind": "edgecomp.plan", "format": 1}')
    rc, _, err = run(capsys, "plan", "next", "--session", broken)
    assert rc == 2 and "broken.json" in err and "missing key" in err
    # data with the wrong joints
    s = tmp_path / "s.json"
    assert run(capsys, "plan", "init", "--robot", "kuka-kr300-r2500", "--region", region, "--session", s,
               "--n-candidates", 100)[0] == 0
    d = tmp_path / "d.csv"
    d.write_text("q1,q2,q3,x,y,z\n0,-60,80,1000,0,1500\n")
    rc, _, err = run(capsys, "plan", "add", "--session", s, "--data", d)
    assert rc == 2 and "d.csv" in err
    with pytest.raises(SystemExit) as e:  # argparse: usage error, status 2
        main(["plan", "init", "--robot", "kuka-kr300-r2500", "--region", str(region),
              "--session", str(tmp_path / "t.json"), "--window", "0"])
    assert e.value.code == 2 and "--window: must be an integer >= 1" in capsys.readouterr().err
    assert not (tmp_path / "t.json").exists()


def test_auto_runs_the_loop_on_the_simulator(capsys, tmp_path, region):
    s = tmp_path / "auto.json"
    j = run_json(capsys, "plan", "auto", "--robot", "kuka-kr300-r2500", "--region", region, "--n-candidates", 300,
                 "--max-points", 10, "--holdout", 50, "--session", s)
    h = j["history"]
    assert h[0]["n"] == 5 and h[-1]["n"] == j["n_measured"] <= 10
    assert all("true_mean_mm" in e and e["true_max_mm"] >= e["true_mean_mm"] > 0 for e in h)
    assert j["stopped"]
    # 50 identification poses: the geometric stage is far better than nominal; the hybrid better still
    st = j["stages"]
    assert st["geometric"]["mean_mm"] < 0.2 * st["nominal"]["mean_mm"]
    assert st["hybrid"]["mean_mm"] < st["geometric"]["mean_mm"]
    loaded = PlanSession.load(s)
    assert loaded.n_measured == j["n_measured"] and loaded.simulator["holdout"] == 50
    # the human output prints one line per step
    rc, out, _ = run(capsys, "plan", "auto", "--robot", "kuka-kr300-r2500", "--region", region, "--n-candidates", 200,
                     "--max-points", 7, "--holdout", 20, "--identify", 0)
    assert rc == 0 and out.count("TRUE hybrid error mean") == 3 and "nominal model (model-free)" in out
