"""The robot library (``models/robots/*.toml``) and the robot file loader.

Every built-in robot is held to numbers from outside the code:

- flange positions at documented poses (UR's DH, ABB's product specification,
  KUKA's dimension drawings, the hybrid-gpr paper's Table IV), derived by hand
  in the comments below;
- a second chain built from the manufacturers' geometry the way a URDF is
  (joint origin + joint axis, no DH at all), which checks every joint's sign
  and zero, not just one pose;
- a second FK implementation that multiplies the elementary transforms of
  ``runtime.transforms`` straight from the TOML numbers (read here with
  tomllib), against ``runtime.kinematics`` on random configurations.

Then the loader's errors (one clear ``RobotFileError`` naming file and key),
the stability of ``RobotModel.sha256`` and the dict round trip.
"""

from __future__ import annotations

import json
import math
import re
import tomllib

import numpy as np
import pytest

from runtime.errors import InputError
from runtime.kinematics import fk_flange, fk_point, fk_tool, frames
from runtime.robot import (
    RobotFileError,
    builtin_robot_dir,
    load_robot,
    robot_from_dict,
    robot_to_dict,
)
from runtime.transforms import make_T, rot_x, rot_y, rot_z

REQUIRED = {"kuka-kr300-r2500", "kuka-lbr-iiwa14-r820", "kuka-kr210-r2700", "abb-irb120", "ur10"}
BUILTINS = sorted(p.stem for p in builtin_robot_dir().glob("*.toml"))
DEG = math.pi / 180.0


def _spec(name: str) -> dict:
    """The robot file, parsed here independently of the loader."""
    with open(builtin_robot_dir() / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def _random_q(robot, n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.limits[:, 0], robot.limits[:, 1], size=(n, robot.dof))


# --------------------------------------------------------------------------
# the library itself
# --------------------------------------------------------------------------


def test_library_ships_the_contract_robots():
    assert REQUIRED <= set(BUILTINS)


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_loads_by_name_and_by_path(name):
    path = builtin_robot_dir() / f"{name}.toml"
    r = load_robot(name)
    r2 = load_robot(path)
    assert r.name == name  # the file's name key matches its file name
    assert r.sha256() == r2.sha256()
    spec = _spec(name)
    assert r.dof == len(spec["joints"])
    assert isinstance(spec.get("description"), str) and spec["description"]
    assert isinstance(spec.get("reference"), str) and spec["reference"]
    # a header comment naming the source
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith("#")
    assert "Source" in path.read_text(encoding="utf-8")
    # internal units: m and rad, checked against the file's mm and degrees
    for i, j in enumerate(spec["joints"]):
        assert r.d[i] == pytest.approx(j["d_mm"] / 1000.0, abs=1e-15)
        assert r.a[i] == pytest.approx(j["a_mm"] / 1000.0, abs=1e-15)
        assert r.alpha[i] == pytest.approx(j["alpha_deg"] * DEG, abs=1e-15)
        assert np.allclose(r.limits[i], np.array(j["limits_deg"]) * DEG, rtol=0, atol=1e-15)
    assert r.dof == 7 if name == "kuka-lbr-iiwa14-r820" else r.dof == 6


# published data-sheet limits [deg], as given by the manufacturers
DATASHEET_LIMITS = {
    "kuka-lbr-iiwa14-r820": [(-170, 170), (-120, 120), (-170, 170), (-120, 120), (-170, 170), (-120, 120), (-175, 175)],
    "abb-irb120": [(-165, 165), (-110, 110), (-110, 70), (-160, 160), (-120, 120), (-400, 400)],
    "kuka-kr210-r2700": [(-185, 185), (-140, -5), (-120, 168), (-350, 350), (-125, 125), (-350, 350)],
    "ur10": [(-360, 360)] * 6,
}


@pytest.mark.parametrize("name", sorted(DATASHEET_LIMITS))
def test_limits_are_the_data_sheet_ones(name):
    r = load_robot(name)
    assert np.allclose(np.rad2deg(r.limits), np.array(DATASHEET_LIMITS[name], dtype=float), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------
# published poses
# --------------------------------------------------------------------------


def _flange_mm(name, q_deg):
    r = load_robot(name)
    T = fk_flange(r, np.deg2rad(np.asarray(q_deg, dtype=float)))[0]
    return T[:3, 3] * 1e3, T[:3, :3]


def test_ur10_zero_pose():
    # UR DH (Universal Robots support article "DH parameters for calculations of
    # kinematics and dynamics"): at q = 0 frame 1 has z1 = -y0, y1 = z0; a2, a3
    # run along x0; d4 along z3 = -y0; alpha4 = 90 turns z4 to -z0 so d5 goes down;
    # alpha5 = -90 turns z5 to -y0 so d6 goes along -y0:
    #   x = a2 + a3 = -1184.3, y = -(d4 + d6) = -256.141, z = d1 - d5 = 11.6 mm,
    # and the flange (tool) axis points along -y0.
    p, R = _flange_mm("ur10", [0, 0, 0, 0, 0, 0])
    assert np.allclose(p, [-612.0 - 572.3, -(163.941 + 92.2), 127.3 - 115.7], rtol=0, atol=1e-9)
    assert np.allclose(R[:, 2], [0, -1, 0], atol=1e-12)


def test_ur10_upright_pose():
    # (0, -90, 0, -90, 0, 0) deg is UR's arm-straight-up pose: shoulder -90 turns
    # the upper arm and forearm (a2, a3 < 0) up, wrist 1 -90 turns z4 to +z0 so d5
    # goes up as well; d4 and d6 stay along -y0:
    #   x = 0, y = -256.141, z = 127.3 + 612 + 572.3 + 115.7 = 1427.3 mm.
    p, R = _flange_mm("ur10", [0, -90, 0, -90, 0, 0])
    assert np.allclose(p, [0.0, -(163.941 + 92.2), 127.3 + 612.0 + 572.3 + 115.7], rtol=0, atol=1e-9)
    assert np.allclose(R[:, 2], [0, -1, 0], atol=1e-12)


def test_iiwa_zero_pose_stands_straight_up():
    # hybrid-gpr paper, Table IV: d = 360, 420, 400, 152 mm; at q = 0 every link is
    # vertical (KUKA's zero). (KUKA's bare flange would be 360 + 420 + 400 + 126 =
    # 1306 mm; the paper's d7 is 152 mm, and the paper's numbers are used.)
    p, R = _flange_mm("kuka-lbr-iiwa14-r820", [0] * 7)
    assert np.allclose(p, [0.0, 0.0, 360.0 + 420.0 + 400.0 + 152.0], rtol=0, atol=1e-9)
    assert np.allclose(R, np.eye(3), atol=1e-12)


def test_iiwa_reach_is_820_mm():
    # "R820": A2 to the wrist centre (A6) is 420 + 400 = 820 mm when A4 = 0,
    # whatever the other joints do; with A4 bent it is shorter.
    r = load_robot("kuka-lbr-iiwa14-r820")
    q = _random_q(r, 50, seed=11)
    q[:, 3] = 0.0
    F = frames(r, q)
    shoulder, wrist = F[:, 2, :3, 3], F[:, 6, :3, 3]
    assert np.allclose(shoulder, [0.0, 0.0, 0.360], atol=1e-12)
    assert np.allclose(np.linalg.norm(wrist - shoulder, axis=1), 0.820, rtol=0, atol=1e-12)
    q[:, 3] = np.deg2rad(60.0)  # elbow bent 60 deg: law of cosines
    F = frames(r, q)
    dist = np.linalg.norm(F[:, 6, :3, 3] - F[:, 2, :3, 3], axis=1)
    expect = math.sqrt(0.42**2 + 0.40**2 + 2 * 0.42 * 0.40 * math.cos(math.radians(60.0)))
    assert np.allclose(dist, expect, rtol=0, atol=1e-12)


def test_irb120_calibration_pose():
    # ABB IRB 120 product specification: 290 mm base to A2, 270 mm lower arm,
    # 70 mm A3 to the wrist axis, 302 mm to the wrist centre, 72 mm to the flange.
    # At the calibration pose (all zero) the lower arm is vertical and the upper
    # arm horizontal: wrist centre x = 302, z = 290 + 270 + 70 = 630 mm,
    # flange x = 302 + 72 = 374 mm, z = 630 mm, flange axis along +x.
    r = load_robot("abb-irb120")
    F = frames(r, np.zeros(6))[0]
    assert np.allclose(F[4, :3, 3] * 1e3, [302.0, 0.0, 630.0], rtol=0, atol=1e-9)  # DH frame 4 = wrist centre
    assert np.allclose(F[6, :3, 3] * 1e3, [374.0, 0.0, 630.0], rtol=0, atol=1e-9)
    assert np.allclose(F[6, :3, 2], [1.0, 0.0, 0.0], atol=1e-12)


def test_irb120_reach_is_580_mm():
    # product specification: reach 0.58 m (A1 axis to the wrist centre with the
    # arm stretched forward, A2 height aside) = 270 + sqrt(302^2 + 70^2) = 580.0 mm.
    # At q = 0 the wrist centre sits (302 forward, 70 up) from A3; A3 = -(90 deg -
    # atan(70 / 302)) (negative A3 raises the upper arm) lines it up with the lower
    # arm, and A2 = 90 deg lays the stretched arm forward.
    r = load_robot("abb-irb120")
    q3 = -math.atan2(302.0, 70.0)
    F = frames(r, np.array([[0.0, math.pi / 2, q3, 0.0, 0.0, 0.0]]))[0]
    wrist = F[4, :3, 3] * 1e3
    assert wrist[0] == pytest.approx(580.0, abs=0.05)
    assert wrist[2] == pytest.approx(290.0, abs=1e-9)


@pytest.mark.parametrize(
    "name, forearm_mm, flange_mm",
    [("kuka-kr300-r2500", 1000.0, 240.0), ("kuka-kr210-r2700", 1200.0, 215.0)],
)
def test_kuka_quantec_home_pose(name, forearm_mm, flange_mm):
    # KUKA KR QUANTEC dimension drawings: A2 675 mm above the floor and 350 mm
    # ahead of A1, A2-A3 1150 mm, A3-A4 offset 41 mm, A3 to wrist 1000 mm (R2500
    # ultra) / 1200 mm (R2700), wrist to flange 240 mm (ultra) / 215 mm.
    # Home (0, -90, 90, 0, 0, 0) deg: upper arm vertical, forearm horizontal
    # 41 mm below A3, flange facing forward:
    #   x = 350 + forearm + flange, y = 0, z = 675 + 1150 - 41 = 1784 mm;
    # $FLANGE has z forward and x down at home.
    p, R = _flange_mm(name, [0, -90, 90, 0, 0, 0])
    assert np.allclose(p, [350.0 + forearm_mm + flange_mm, 0.0, 675.0 + 1150.0 - 41.0], rtol=0, atol=1e-9)
    assert np.allclose(R, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)


# --------------------------------------------------------------------------
# a second chain, from the manufacturers' geometry (URDF style, no DH)
# --------------------------------------------------------------------------

_ROT = {"x": rot_x, "y": rot_y, "z": rot_z}


def _quantec(forearm, flange):
    # KUKA axes: A1 about -z (clockwise seen from above), A2 and A3 about +y,
    # A4 and A6 about -x, A5 about +y; axis zero = upper arm horizontal, forearm in
    # line (the ROS-Industrial kuka_experimental URDFs follow the controller's
    # joint values the same way). $FLANGE = link 6 turned +90 deg about y.
    joints = [((0, 0, 675), "-z"), ((350, 0, 0), "+y"), ((1150, 0, 0), "+y"), ((0, 0, -41), "-x"),
              ((forearm, 0, 0), "+y"), ((flange, 0, 0), "-x")]
    return joints, (0.0, 0.0, 0.0), rot_y(math.pi / 2)


CHAINS = {
    "kuka-kr300-r2500": _quantec(1000.0, 240.0),
    "kuka-kr210-r2700": _quantec(1200.0, 215.0),
    # ABB joint directions (A1 +z, A2/A3/A5 +y, A4/A6 +x; ROS-Industrial
    # abb_irb120_support uses the same); tool0 = link 6 turned +90 deg about y.
    # The paper's theta6 offset is 0, which leaves the DH flange frame turned by
    # 180 deg about the flange axis relative to tool0: hence the extra Rz(pi).
    "abb-irb120": (
        [((0, 0, 0), "+z"), ((0, 0, 290), "+y"), ((0, 0, 270), "+y"), ((0, 0, 70), "+x"),
         ((302, 0, 0), "+y"), ((72, 0, 0), "+x")],
        (0.0, 0.0, 0.0),
        rot_y(math.pi / 2) @ rot_z(math.pi),
    ),
    # KUKA iiwa axes z, y, z, -y, z, y, z (lbr_fri_ros2_stack iiwa14.urdf), all
    # links along +z at q = 0, lengths of the paper's Table IV.
    "kuka-lbr-iiwa14-r820": (
        [((0, 0, 0), "+z"), ((0, 0, 360), "+y"), ((0, 0, 0), "+z"), ((0, 0, 420), "-y"),
         ((0, 0, 0), "+z"), ((0, 0, 400), "+y"), ((0, 0, 0), "+z")],
        (0.0, 0.0, 152.0),
        np.eye(3),
    ),
}


def _chain_fk(chain, q):
    joints, flange_xyz_mm, flange_R = chain
    out = []
    for qi in q:
        T = np.eye(4)
        for (origin_mm, axis), qj in zip(joints, qi):
            sgn = 1.0 if axis[0] == "+" else -1.0
            T = T @ make_T(np.eye(3), np.asarray(origin_mm, dtype=float) * 1e-3)
            T = T @ make_T(_ROT[axis[1]](sgn * qj), np.zeros(3))
        T = T @ make_T(flange_R, np.asarray(flange_xyz_mm, dtype=float) * 1e-3)
        out.append(T)
    return np.array(out)


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_dh_table_matches_manufacturer_chain(name):
    r = load_robot(name)
    q = _random_q(r, 100, seed=5)
    A = fk_flange(r, q)
    B = _chain_fk(CHAINS[name], q)
    assert np.max(np.abs(A[:, :3, 3] - B[:, :3, 3])) < 1e-12
    assert np.max(np.abs(A[:, :3, :3] - B[:, :3, :3])) < 1e-12


# --------------------------------------------------------------------------
# a second FK implementation, straight from the TOML numbers
# --------------------------------------------------------------------------


def _trans(x, y, z):
    return make_T(np.eye(3), np.array([x, y, z], dtype=float))


def _rot(R):
    return make_T(R, np.zeros(3))


def _frame_T(tbl):
    x, y, z = (v * 1e-3 for v in tbl.get("xyz_mm", [0.0, 0.0, 0.0]))
    rx, ry, rz = (v * DEG for v in tbl.get("rpy_deg", [0.0, 0.0, 0.0]))
    return _trans(x, y, z) @ _rot(rot_x(rx) @ rot_y(ry) @ rot_z(rz))  # intrinsic XYZ (CONTRACT)


def _elementary_fk(spec, q):
    """Flange and tool poses by multiplying elementary transforms, one joint at a time."""
    base = _frame_T(spec.get("base", {}))
    tool = _frame_T(spec.get("tool", {}))
    flanges = []
    for qi in q:
        T = base
        for j, qj in zip(spec["joints"], qi):
            alpha = j["alpha_deg"] * DEG
            a = j["a_mm"] * 1e-3
            d = j["d_mm"] * 1e-3
            theta = j.get("sign", 1) * qj + j.get("theta_offset_deg", 0.0) * DEG
            if spec["convention"] == "dh":
                T = T @ _rot(rot_z(theta)) @ _trans(0, 0, d) @ _trans(a, 0, 0) @ _rot(rot_x(alpha))
            else:
                T = T @ _rot(rot_x(alpha)) @ _trans(a, 0, 0) @ _rot(rot_z(theta)) @ _trans(0, 0, d)
        flanges.append(T)
    flanges = np.array(flanges)
    return flanges, flanges @ tool


@pytest.mark.parametrize("name", BUILTINS)
def test_fk_matches_elementary_transforms(name):
    r = load_robot(name)
    q = _random_q(r, 100, seed=7)
    F_ref, T_ref = _elementary_fk(_spec(name), q)
    F = fk_flange(r, q)
    T = fk_tool(r, q)
    assert F.shape == (100, 4, 4) and T.shape == (100, 4, 4)
    assert np.max(np.abs(F - F_ref)) < 1e-12
    assert np.max(np.abs(T - T_ref)) < 1e-12
    assert np.max(np.abs(fk_point(r, q) - T_ref[:, :3, 3])) < 1e-12


def test_fk_with_base_and_tilted_tool_matches_elementary_transforms():
    # the builtins have no base and straight tools; exercise both
    spec = _spec("kuka-lbr-iiwa14-r820")
    spec["base"] = {"xyz_mm": [1200.0, -350.0, 80.0], "rpy_deg": [3.0, -7.0, 120.0]}
    spec["tool"] = {"xyz_mm": [12.0, -30.0, 95.0], "rpy_deg": [-20.0, 35.0, 10.0]}
    r = robot_from_dict(spec)
    q = _random_q(r, 100, seed=8)
    F_ref, T_ref = _elementary_fk(spec, q)
    assert np.max(np.abs(fk_flange(r, q) - F_ref)) < 1e-12
    assert np.max(np.abs(fk_tool(r, q) - T_ref)) < 1e-12


# --------------------------------------------------------------------------
# loader errors
# --------------------------------------------------------------------------

GOOD = """\
# a small, valid robot file
name = "test-bot"
convention = "dh"
description = "two joints"

[[joints]]
alpha_deg = 90.0
a_mm = 0.0
d_mm = 300.0
theta_offset_deg = 0.0
sign = 1
limits_deg = [-170.0, 170.0]

[[joints]]
alpha_deg = 0.0
a_mm = 400.0
d_mm = 0.0
theta_offset_deg = -90.0
sign = -1
limits_deg = [-120.0, 120.0]

[tool]
xyz_mm = [0.0, 0.0, 100.0]
rpy_deg = [0.0, 0.0, 0.0]
"""


def _write(tmp_path, text, name="bot.toml"):
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return p


def _second_joint(old, new):
    """Replace ``old`` by ``new`` in the second [[joints]] table only."""
    head, sep, tail = GOOD.rpartition("[[joints]]")
    assert old in tail
    return head + sep + tail.replace(old, new, 1)


def test_good_file_loads(tmp_path):
    r = load_robot(_write(tmp_path, GOOD))
    assert r.dof == 2 and r.convention == "dh"
    assert r.sign.tolist() == [1.0, -1.0]
    assert r.theta_offset[1] == pytest.approx(-math.pi / 2)


BAD = [
    ("missing key", _second_joint("a_mm = 400.0\n", ""), ["joints[2]", "a_mm", "missing"]),
    ("missing limits", _second_joint("limits_deg = [-120.0, 120.0]\n", ""), ["joints[2]", "limits_deg"]),
    ("non-numeric", _second_joint("d_mm = 0.0", 'd_mm = "zero"'), ["joints[2]", "d_mm", "zero"]),
    ("boolean as number", _second_joint("a_mm = 400.0", "a_mm = true"), ["joints[2]", "a_mm"]),
    ("nan", _second_joint("a_mm = 400.0", "a_mm = nan"), ["joints[2]", "a_mm", "finite"]),
    ("bad convention", GOOD.replace('convention = "dh"', 'convention = "DH-modified"'), ["convention", "DH-modified"]),
    ("missing convention", GOOD.replace('convention = "dh"\n', ""), ["convention"]),
    ("missing name", GOOD.replace('name = "test-bot"\n', ""), ["name"]),
    ("sign 2", _second_joint("sign = -1", "sign = 2"), ["joints[2]", "sign", "2"]),
    ("sign 0.5", _second_joint("sign = -1", "sign = 0.5"), ["joints[2]", "sign"]),
    ("sign bool", _second_joint("sign = -1", "sign = true"), ["joints[2]", "sign"]),
    ("limits reversed", _second_joint("[-120.0, 120.0]", "[120.0, -120.0]"), ["joints[2]", "limits_deg", "below"]),
    ("limits equal", _second_joint("[-120.0, 120.0]", "[5.0, 5.0]"), ["joints[2]", "limits_deg"]),
    ("limits length", _second_joint("[-120.0, 120.0]", "[-120.0, 0.0, 120.0]"), ["joints[2]", "limits_deg"]),
    ("unknown top key", GOOD.replace('description = "two joints"', 'colour = "orange"'), ["colour", "unknown"]),
    ("unknown joint key", _second_joint("sign = -1", "sign = -1\noffset_deg = 3.0"), ["joints[2]", "offset_deg"]),
    ("unknown tool key", GOOD.replace("rpy_deg = [0.0, 0.0, 0.0]", "rpy = [0.0, 0.0, 0.0]"), ["tool", "rpy"]),
    ("tool xyz length", GOOD.replace("xyz_mm = [0.0, 0.0, 100.0]", "xyz_mm = [0.0, 100.0]"), ["tool", "xyz_mm"]),
    ("description not text", GOOD.replace('description = "two joints"', "description = 2"), ["description"]),
    ("no joints", GOOD.split("[[joints]]")[0], ["joints"]),
    ("joints not tables", GOOD.split("[[joints]]")[0] + "joints = [1, 2]\n", ["joints[1]"]),
]


@pytest.mark.parametrize("what, text, words", BAD, ids=[b[0] for b in BAD])
def test_bad_file_gets_clear_error(tmp_path, what, text, words):
    p = _write(tmp_path, text)
    with pytest.raises(RobotFileError) as ei:
        load_robot(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    for w in words:
        assert w in msg, f"{what}: {w!r} not in {msg!r}"
    assert isinstance(ei.value, InputError) and isinstance(ei.value, ValueError)


def test_non_utf8_file(tmp_path):
    bad = GOOD.encode("utf-8").replace(b"# a small, valid robot file", b"# caf\xe9 robot", 1)
    p = _write(tmp_path, bad)
    with pytest.raises(RobotFileError) as ei:
        load_robot(p)
    msg = str(ei.value)
    assert str(p) in msg and "UTF-8" in msg
    assert "line 1" in msg and "column 6" in msg  # the byte \xe9 after "# caf"


def test_invalid_toml_names_line(tmp_path):
    lines = GOOD.splitlines(keepends=True)
    i = next(k for k, line in enumerate(lines) if line.startswith("d_mm"))
    lines[i] = "d_mm = \n"
    p = _write(tmp_path, "".join(lines))
    with pytest.raises(RobotFileError) as ei:
        load_robot(p)
    msg = str(ei.value)
    assert str(p) in msg and "invalid TOML" in msg
    assert re.search(rf"line {i + 1}\b", msg), msg


def test_unknown_builtin_name_lists_the_library():
    with pytest.raises(RobotFileError) as ei:
        load_robot("kuka-kr9999-nonexistent")
    msg = str(ei.value)
    assert "kuka-kr9999-nonexistent" in msg
    for name in REQUIRED:
        assert name in msg


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(RobotFileError, match="missing.toml"):
        load_robot(tmp_path / "missing.toml")
    d = tmp_path / "adir.toml"
    d.mkdir()
    with pytest.raises(RobotFileError, match="adir.toml"):
        load_robot(d)


def test_robot_from_dict_rejects_non_table():
    with pytest.raises(RobotFileError, match="<dict>"):
        robot_from_dict([1, 2, 3])


# --------------------------------------------------------------------------
# sha256 and the dict round trip
# --------------------------------------------------------------------------

# GOOD with other comments, spacing, key order, integer spelling and inline tables
REFORMATTED = """\
# the same robot, written differently
convention="dh"   # standard DH
name   =   "test-bot"

[[joints]]
limits_deg = [ -170, 170 ]
sign = 1
d_mm = 300
a_mm = 0
alpha_deg = 90
# theta_offset_deg left out: defaults to 0

[[joints]]
theta_offset_deg = -90
alpha_deg = 0
a_mm = 4.0e2
d_mm = 0
sign = -1
limits_deg = [-120, 120]

[tool]
rpy_deg = [0, 0, 0]
xyz_mm = [0, 0, 100]
"""


def test_sha256_ignores_comments_and_formatting(tmp_path):
    a = load_robot(_write(tmp_path, GOOD, "a.toml"))
    b = load_robot(_write(tmp_path, REFORMATTED, "b.toml"))
    assert a.sha256() == b.sha256()
    assert re.fullmatch(r"[0-9a-f]{64}", a.sha256())
    # description / reference are prose, not kinematics
    c = load_robot(_write(tmp_path, GOOD.replace("two joints", "other words"), "c.toml"))
    assert c.sha256() == a.sha256()


@pytest.mark.parametrize(
    "old, new",
    [
        ("d_mm = 300.0", "d_mm = 300.001"),
        ("a_mm = 400.0", "a_mm = 400.0001"),
        ("alpha_deg = 90.0", "alpha_deg = 90.001"),
        ("theta_offset_deg = -90.0", "theta_offset_deg = -90.01"),
        ("sign = -1", "sign = 1"),
        ("limits_deg = [-170.0, 170.0]", "limits_deg = [-170.0, 169.0]"),
        ("xyz_mm = [0.0, 0.0, 100.0]", "xyz_mm = [0.0, 0.0, 100.5]"),
        ("rpy_deg = [0.0, 0.0, 0.0]", "rpy_deg = [0.0, 0.0, 0.1]"),
        ('name = "test-bot"', 'name = "test-bot-2"'),
        ('convention = "dh"', 'convention = "mdh"'),
    ],
)
def test_sha256_changes_with_any_number(tmp_path, old, new):
    assert GOOD.count(old) == 1
    a = load_robot(_write(tmp_path, GOOD, "a.toml"))
    b = load_robot(_write(tmp_path, GOOD.replace(old, new), "b.toml"))
    assert a.sha256() != b.sha256()


def _assert_same_robot(r1, r2, tol=1e-12):
    assert r1.name == r2.name and r1.convention == r2.convention
    for f in ("alpha", "a", "theta_offset", "d", "sign", "limits", "T_flange_tool", "T_world_base"):
        assert np.allclose(getattr(r1, f), getattr(r2, f), rtol=0, atol=tol), f


@pytest.mark.parametrize("name", BUILTINS)
def test_dict_round_trip_builtin(name):
    r = load_robot(name)
    d = robot_to_dict(r)
    r2 = robot_from_dict(d)
    _assert_same_robot(r, r2)
    assert robot_to_dict(r2) == d
    assert r2.sha256() == r.sha256()
    q = _random_q(r, 20, seed=3)
    assert np.max(np.abs(fk_tool(r, q) - fk_tool(r2, q))) < 1e-12


def test_dict_round_trip_with_base_and_tilted_tool():
    spec = _spec("abb-irb120")
    spec["base"] = {"xyz_mm": [-2500.5, 310.25, 40.0], "rpy_deg": [0.4, -0.3, 178.0]}
    spec["tool"] = {"xyz_mm": [15.0, -8.0, 120.0], "rpy_deg": [25.0, -40.0, 60.0]}
    r = robot_from_dict(spec)
    d = robot_to_dict(r)
    assert d["base"]["xyz_mm"] == spec["base"]["xyz_mm"]
    assert np.allclose(d["tool"]["rpy_deg"], spec["tool"]["rpy_deg"], rtol=0, atol=1e-9)
    r2 = robot_from_dict(d)
    _assert_same_robot(r, r2, tol=1e-10)
    assert r2.sha256() == r.sha256()
    # the dict is plain data: JSON-safe numbers and lists only
    assert json.loads(json.dumps(d)) == d
