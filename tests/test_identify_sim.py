"""Issue 'Kinematics core…' must-shows: identification on the simulated robot.

Held to the simulator's TRUE positions (noise-free) and its stated floor
(docs/simulator.md: KR300, robot seed 0, floor vs TRUE points 0.094 mm mean,
0.263 mm max), and to the simulator's true parameters.
"""

import numpy as np
import pytest

from runtime.measurements import Measurements
from runtime.robot import load_robot
from trainer.identify import holdout_stats, identify
from trainer.simulator import SimConfig, SimulatedRobot, tracker_pose

KR300_FLOOR_MEAN_MM = 0.094  # docs/simulator.md, "The unmodelled floor"
KR300_FLOOR_MAX_MM = 0.263


def true_points(sim, q, name="check"):
    return Measurements(kind="point", q=q, p=sim.true_point(q, t_s=np.inf), source=name)


def best_geometry(robot, sim, cal, frame):
    """The truth a geometric model can reach: the best geometric fit to the TRUE robot.

    No kinematic model separates the average gravity sag from the geometry
    (the KR300's d1 absorbs ~0.2 mm of it), so the reference is the projection
    of the TRUE behaviour (geometry + compliance + gears, noise-free) onto the
    identified parameterisation, fitted on 2000 configurations of the whole
    workspace with the same fixed (redundant) parameters. The noisy 50-pose
    estimate must match it within its reported standard deviations.
    """
    rng = np.random.default_rng(99)
    q = sim.sample_joints(2000, rng=rng)
    T = sim.true_tool_pose(q, t_s=np.inf)
    data = Measurements(kind="pose", q=q, p=T[:, :3, 3], R=T[:, :3, :3], source="truth")
    fixed = [p.name for p in cal.parameters if p.status != "identified"]
    ref = identify(robot, data, frame=frame, fix=fixed)
    return {p.name: p.value for p in ref.parameters}


@pytest.mark.parametrize("frame", ["base", "tracker"])
def test_kr300_50_poses_reach_the_floor_and_parameters_match_truth(frame):
    robot = load_robot("kuka-kr300-r2500")
    T = tracker_pose(distance_m=3.0, yaw_deg=30.0) if frame == "tracker" else None
    sim = SimulatedRobot(robot, SimConfig(), T_world_base=T)
    rng = np.random.default_rng(1)
    q = sim.sample_joints(50, rng=rng)
    train = sim.measure(q, "pose", rng=rng, t_s=np.full(50, np.inf))
    cal = identify(robot, train, frame=frame)
    hold = true_points(sim, sim.sample_joints(200, rng=np.random.default_rng(2)))
    h = holdout_stats(cal, hold)
    if frame == "base":
        assert 2.0 <= h["nominal"]["mean_mm"] <= 5.0, h
    else:  # 'nominal' is nominal kinematics with a best-fit tracker registration
        assert 1.5 <= h["nominal"]["mean_mm"] <= 5.0, h
    assert h["geometric"]["mean_mm"] <= 2 * KR300_FLOOR_MEAN_MM, h
    assert h["geometric"]["max_mm"] <= 2 * KR300_FLOOR_MAX_MM, h
    truth = best_geometry(robot, sim, cal, frame)
    z = {p.name: (p.value - truth[p.name]) / p.std for p in cal.identified()}
    assert len(z) >= 25
    worst = max(z, key=lambda n: abs(z[n]))
    assert abs(z[worst]) <= 3.0, (worst, z[worst], z)


def test_irb120_draw_wire_length_rmse_falls_70_percent():
    robot = load_robot("abb-irb120")
    sim = SimulatedRobot(robot, SimConfig())
    rng = np.random.default_rng(3)
    q = sim.sample_joints(200, rng=rng)
    train = sim.measure(q, "distance", rng=rng, t_s=np.full(200, np.inf))
    cal = identify(robot, train)
    qh = sim.sample_joints(200, rng=np.random.default_rng(4))
    L = np.linalg.norm(sim.true_point(qh, t_s=np.inf) - sim.anchor_world, axis=1)
    hold = Measurements(kind="distance", q=qh, L=L, source="check")
    h = holdout_stats(cal, hold)
    assert h["geometric"]["rms_mm"] <= 0.3 * h["nominal"]["rms_mm"], h
    # the anchor itself is found (to the accuracy the draw-wire geometry allows)
    assert np.linalg.norm(cal.anchor - sim.anchor_world) < 2e-3


@pytest.mark.parametrize("kind", ["point", "smr3"])
def test_kr300_point_and_smr3_data_also_reach_the_floor(kind):
    robot = load_robot("kuka-kr300-r2500")
    sim = SimulatedRobot(robot, SimConfig(), T_world_base=tracker_pose())
    rng = np.random.default_rng(5)
    n = 100 if kind == "point" else 50
    train = sim.measure(sim.sample_joints(n, rng=rng), kind, rng=rng, t_s=np.full(n, np.inf))
    cal = identify(robot, train, frame="tracker")
    h = holdout_stats(cal, true_points(sim, sim.sample_joints(200, rng=np.random.default_rng(6))))
    assert h["geometric"]["mean_mm"] <= 2 * KR300_FLOOR_MEAN_MM, h
    assert h["geometric"]["max_mm"] <= 2 * KR300_FLOOR_MAX_MM, h
