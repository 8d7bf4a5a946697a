"""Tracker exports: ``runtime.measurements`` readers and writers.

Held to things outside the code:

- hand-computed values (degrees -> rad, mm -> m, a columns map with rad and
  m sources, the smr3 frame of a hand-drawn triangle);
- the pose rotation rebuilt here from scalar ``math.cos``/``math.sin``
  (``R = Rx Ry Rz`` written out), not with ``runtime.transforms``;
- eq. 6 of the bpnn paper transcribed literally (plain Python lists), a
  second construction of the same frame (Gram-Schmidt), and a known tool
  frame with SMRs at known offsets;
- hypothesis round trips ``read(write(m)) == m`` to the written precision;
- every error case: the message names file, line and column.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import InputError
from runtime.fileio import OutputExistsError
from runtime.measurements import (
    DEFAULT_SIGMA_M,
    DataFormatError,
    DataFormatWarning,
    Measurements,
    pose_from_smr3,
    read_joints,
    read_measurements,
    smr3_degenerate,
    write_joints,
    write_measurements,
)

Q6 = "q1,q2,q3,q4,q5,q6"
ROW_Q = "10,20,30,40,50,60"


def _file(tmp_path, text, name="data.csv", encoding="utf-8"):
    p = tmp_path / name
    p.write_bytes(text.encode(encoding) if isinstance(text, str) else text)
    return p


def _read(path, dof=6, **kw):
    kw.setdefault("warn", lambda msg: None)
    return read_measurements(path, dof=dof, **kw)


def _err(path, dof=6, **kw) -> str:
    with pytest.raises(DataFormatError) as ei:
        _read(path, dof=dof, **kw)
    return str(ei.value)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return [[1, 0, 0], [0, c, -s], [0, s, c]]


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, 0, s], [0, 1, 0], [-s, 0, c]]


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, -s, 0], [s, c, 0], [0, 0, 1]]


def _matmul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


# ---------------------------------------------------------------------------
# The four kinds
# ---------------------------------------------------------------------------


def test_point_kind_units_and_lines(tmp_path):
    p = _file(
        tmp_path,
        "# exported by a tracker\n\n" + Q6 + ",x,y,z\n" + ROW_Q + ",1000.5,-2,3e2\n# mid comment\n"
        "-90,0,0,0,0,180,0,0.25,-1\n",
    )
    m = _read(p)
    assert m.kind == "point" and len(m) == 2 and m.dof == 6
    pi = math.pi
    np.testing.assert_allclose(m.q[0], [pi / 18, pi / 9, pi / 6, 2 * pi / 9, 5 * pi / 18, pi / 3])
    np.testing.assert_allclose(m.q[1], [-math.pi / 2, 0, 0, 0, 0, math.pi])
    np.testing.assert_allclose(m.p, [[1.0005, -0.002, 0.3], [0.0, 0.00025, -0.001]])
    assert m.R is None and m.L is None and m.smr is None and m.ids is None
    np.testing.assert_array_equal(m.sigma, [DEFAULT_SIGMA_M] * 2)
    np.testing.assert_array_equal(m.lines, [4, 6])
    assert m.source == str(p)


def test_pose_kind_rotation_is_intrinsic_xyz(tmp_path):
    rx, ry, rz = 30.0, -45.0, 120.0
    p = _file(tmp_path, f"{Q6},x,y,z,rx,ry,rz,sigma_mm\n{ROW_Q},1,2,3,{rx},{ry},{rz},0.05\n")
    m = _read(p)
    assert m.kind == "pose"
    want = _matmul(_matmul(_rx(math.radians(rx)), _ry(math.radians(ry))), _rz(math.radians(rz)))
    np.testing.assert_allclose(m.R[0], want, atol=1e-15)
    np.testing.assert_allclose(m.p[0], [0.001, 0.002, 0.003])
    np.testing.assert_allclose(m.sigma, [5e-5])


def test_smr3_kind_keeps_raw_points_and_builds_eq6_frame(tmp_path):
    # P1 = (0, 2, 3), P2 = (0, 2, 0), P3 = (0, 0, 0) mm: by hand (see the eq. 6 test below)
    # n_x = (0,1,0), n_z = (1,0,0), n_y = (0,0,1), r_C = (0, 4/3, 1) mm.
    p = _file(tmp_path, f"{Q6},p1x,p1y,p1z,p2x,p2y,p2z,p3x,p3y,p3z,id\n{ROW_Q},0,2,3,0,2,0,0,0,0,A7\n")
    m = _read(p)
    assert m.kind == "smr3" and m.ids == ("A7",)
    np.testing.assert_allclose(m.smr[0], [[0, 0.002, 0.003], [0, 0.002, 0], [0, 0, 0]])
    np.testing.assert_allclose(m.R[0], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(m.p[0], [0, 4e-3 / 3, 1e-3])


def test_distance_kind_and_optional_columns(tmp_path):
    p = _file(tmp_path, f"id,{Q6},L,temp_c,t_s\np1,{ROW_Q},1234.5,21.5,0.25\np2,{ROW_Q},1234.6,21.6,1.5\n")
    m = _read(p)
    assert m.kind == "distance"
    np.testing.assert_allclose(m.L, [1.2345, 1.2346])
    np.testing.assert_allclose(m.temp_c, [21.5, 21.6])
    np.testing.assert_allclose(m.t_s, [0.25, 1.5])
    assert m.ids == ("p1", "p2") and m.p is None


def test_seven_joint_robot(tmp_path):
    p = _file(tmp_path, "q1,q2,q3,q4,q5,q6,q7,x,y,z\n1,2,3,4,5,6,7,1,2,3\n")
    m = _read(p, dof=7)
    assert m.dof == 7
    np.testing.assert_allclose(np.rad2deg(m.q[0]), [1, 2, 3, 4, 5, 6, 7])


def test_bom_crlf_quotes_and_blanks_are_tolerated(tmp_path):
    text = f'{Q6} , x , y , z , id\r\n{ROW_Q}, 1 , 2 , 3 ,"a, b"\r\n'
    m = _read(_file(tmp_path, b"\xef\xbb\xbf" + text.encode()))
    np.testing.assert_allclose(m.p[0], [0.001, 0.002, 0.003])
    assert m.ids == ("a, b",)


def test_european_format_equals_the_default_format(tmp_path):
    ref = _read(_file(tmp_path, f"{Q6},x,y,z,sigma_mm\n10.5,-20.25,30,40,50,60,1000.125,-2.5,3,0.015\n", "a.csv"))
    eu = _read(
        _file(tmp_path, "q1;q2;q3;q4;q5;q6;x;y;z;sigma_mm\n10,5;-20,25;30;40;50;60;1000,125;-2,5;3;0,015\n", "b.csv"),
        sep=";",
        decimal=",",
    )
    for f in ("q", "p", "sigma"):
        np.testing.assert_array_equal(getattr(eu, f), getattr(ref, f))


def test_european_thousand_separators_are_refused(tmp_path):
    p = _file(tmp_path, "q1;q2;q3;q4;q5;q6;x;y;z\n1;2;3;4;5;6;1.234,5;0;0\n")
    msg = _err(p, sep=";", decimal=",")
    assert msg.startswith(f"{p}:2: column 'x': '1.234,5' is not a number")
    assert "thousand" in msg


def test_comma_decimal_without_decimal_option_gets_a_hint(tmp_path):
    p = _file(tmp_path, "q1;q2;q3;q4;q5;q6;x;y;z\n1;2;3;4;5;6;1,5;0;0\n")
    msg = _err(p, sep=";")
    assert msg.startswith(f"{p}:2: column 'x': '1,5' is not a number") and "--decimal ','" in msg


def test_bad_format_options():
    with pytest.raises(InputError, match="separator"):
        read_measurements("nothing.csv", dof=6, sep=";;")
    with pytest.raises(InputError, match="both ','"):
        read_measurements("nothing.csv", dof=6, decimal=",")


# ---------------------------------------------------------------------------
# Columns map
# ---------------------------------------------------------------------------

ROS_EXPORT = (
    "stamp,shoulder_pan_joint,shoulder_lift_joint,elbow_joint,wrist_1_joint,wrist_2_joint,wrist_3_joint,"
    "measurement_x,measurement_y,measurement_z,std_m\n"
    "0.0,0.5,-1.0,0.25,0,1.5,-0.125,1.2345,-0.5,0.0005,0.00002\n"
)
ROS_MAP = """
q1 = {from = "shoulder_pan_joint", unit = "rad"}
q2 = {from = "shoulder_lift_joint", unit = "rad"}
q3 = {from = "elbow_joint", unit = "rad"}
q4 = {from = "wrist_1_joint", unit = "rad"}
q5 = {from = "wrist_2_joint", unit = "rad"}
q6 = {from = "wrist_3_joint", unit = "rad"}
x = {from = "measurement_x", unit = "m"}
y = {from = "measurement_y", unit = "m"}
z = {from = "measurement_z", unit = "m"}
sigma_mm = {from = "std_m", unit = "m"}
t_s = "stamp"
"""


def test_columns_map_rad_and_m_against_hand_values(tmp_path):
    data = _file(tmp_path, ROS_EXPORT)
    cmap = _file(tmp_path, ROS_MAP, "map.toml")
    m = _read(data, columns=cmap)
    np.testing.assert_array_equal(m.q[0], [0.5, -1.0, 0.25, 0.0, 1.5, -0.125])  # rad stays rad
    np.testing.assert_array_equal(m.p[0], [1.2345, -0.5, 0.0005])  # m stays m
    np.testing.assert_array_equal(m.sigma, [2e-5])
    np.testing.assert_array_equal(m.t_s, [0.0])
    # Written back in the canonical units: 0.5 rad = 28.6478897565... deg,
    # 1.2345 m = 1234.5 mm, 2e-5 m = 0.02 mm.
    out = write_measurements(tmp_path / "canon.csv", m)
    header, row = out.read_text().splitlines()
    assert header == "q1,q2,q3,q4,q5,q6,x,y,z,sigma_mm,t_s"
    cells = row.split(",")
    assert cells[:6] == ["28.647890", "-57.295780", "14.323945", "0.000000", "85.943669", "-7.161972"]
    assert cells[6:] == ["1234.500000", "-500.000000", "0.500000", "0.02", "0.000000"]


def test_columns_map_as_dict_mm_and_deg_and_rename(tmp_path):
    data = _file(tmp_path, "A1,A2,A3,A4,A5,A6,X,Y,Z,name\n90,0,0,0,0,0,1,2,3,pt1\n")
    cmap = {f"q{i}": {"from": f"A{i}", "unit": "deg"} for i in range(1, 7)}
    cmap.update(x={"from": "X", "unit": "mm"}, y="Y", z={"from": "Z"}, id="name")
    m = _read(data, columns=cmap)
    np.testing.assert_allclose(m.q[0], [math.pi / 2, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(m.p[0], [0.001, 0.002, 0.003])
    assert m.ids == ("pt1",)


def test_columns_map_names_map_file_and_key(tmp_path):
    data = _file(tmp_path, ROS_EXPORT)
    cases = [
        ('q1 = {from = "no_such_joint", unit = "rad"}', "key 'q1': column 'no_such_joint' is not in"),
        ('q1 = {from = "shoulder_pan_joint", unit = "mm"}', "key 'q1': unit 'mm' does not fit q1, which is an angle"),
        ('x = {from = "measurement_x", unit = "rad"}', "key 'x': unit 'rad' does not fit x, which is a length"),
        ('x = {from = "measurement_x", unit = "inch"}', "key 'x': unit 'inch'"),
        ('t_s = {from = "stamp", unit = "m"}', "key 't_s': t_s takes no unit"),
        ('joint1 = "shoulder_pan_joint"', "key 'joint1': not a column of the tracker format"),
        ('q1 = {from = "shoulder_pan_joint", scale = 2}', "key 'q1': unknown key(s) ['scale']"),
        ('q1 = 3', "key 'q1': expected"),
        ('q1 = "elbow_joint"\nq2 = "elbow_joint"', "key 'q2': column 'elbow_joint' is already the source of 'q1'"),
        ("q1 = {from = ", "invalid TOML"),
    ]
    for i, (toml_text, want) in enumerate(cases):
        cmap = _file(tmp_path, toml_text, f"map{i}.toml")
        msg = _err(data, columns=cmap)
        assert msg.startswith(f"{cmap}: "), msg
        assert want in msg, msg


def test_columns_map_shadowed_column_is_ignored_with_warning(tmp_path):
    data = _file(tmp_path, f"{Q6},x,y,z,x_corr\n{ROW_Q},1,2,3,1.5\n")
    got = []
    m = read_measurements(data, dof=6, columns={"x": "x_corr"}, warn=got.append)
    np.testing.assert_allclose(m.p[0], [0.0015, 0.002, 0.003])
    assert len(got) == 1 and "ignoring column 'x'" in got[0] and "'x_corr'" in got[0]


def test_mapped_column_errors_name_source_and_target(tmp_path):
    data = _file(tmp_path, "a1,q2,q3,q4,q5,q6,x,y,z\n1,2,3,4,5,6,1,2,3\nzz,2,3,4,5,6,1,2,3\n")
    msg = _err(data, columns={"q1": {"from": "a1", "unit": "rad"}})
    assert msg == f"{data}:3: column 'a1' (q1): 'zz' is not a number"


# ---------------------------------------------------------------------------
# smr3: the frame of eq. 6
# ---------------------------------------------------------------------------


def _eq6_literal(P1, P2, P3):
    """Eq. 6 of the bpnn paper, transcribed with plain Python lists."""

    def sub(a, b):
        return [a[i] - b[i] for i in range(3)]

    def cross(a, b):
        return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]

    def unit(a):
        n = math.sqrt(sum(v * v for v in a))
        return [v / n for v in a]

    n_x = unit(sub(P2, P3))
    n_z = unit(cross(sub(P2, P3), sub(P1, P2)))
    n_y = cross(n_z, n_x)
    r_C = [(P1[i] + P2[i] + P3[i]) / 3 for i in range(3)]
    return [[n_x[i], n_y[i], n_z[i], r_C[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]


def test_eq6_hand_example():
    # P2 - P3 = (0,2,0) -> n_x = (0,1,0); (P2-P3) x (P1-P2) = (0,2,0) x (0,0,3) = (6,0,0)
    # -> n_z = (1,0,0); n_y = n_z x n_x = (0,0,1); r_C = (0, 4/3, 1).
    T = pose_from_smr3([0, 2, 3], [0, 2, 0], [0, 0, 0])
    want = [[0, 0, 1, 0], [1, 0, 0, 4 / 3], [0, 1, 0, 1], [0, 0, 0, 1]]
    np.testing.assert_allclose(T, want, atol=1e-15)
    np.testing.assert_allclose(T, _eq6_literal([0, 2, 3], [0, 2, 0], [0, 0, 0]), atol=1e-15)


def _random_rotation(rng):
    Q, Rr = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(Rr))
    return Q if np.linalg.det(Q) > 0 else -Q


def test_eq6_literal_and_gram_schmidt_on_random_triangles():
    rng = np.random.default_rng(6)
    P = rng.normal(scale=0.5, size=(40, 3, 3)) + rng.normal(scale=2.0, size=(40, 1, 3))
    T = pose_from_smr3(P[:, 0], P[:, 1], P[:, 2])
    assert T.shape == (40, 4, 4)
    for k in range(40):
        np.testing.assert_allclose(T[k], _eq6_literal(*P[k].tolist()), atol=1e-12)
        # Gram-Schmidt: x along P3->P2, y the part of P2->P1 normal to x, z = x cross y.
        x = (P[k, 1] - P[k, 2]) / np.linalg.norm(P[k, 1] - P[k, 2])
        y = (P[k, 0] - P[k, 1]) - np.dot(P[k, 0] - P[k, 1], x) * x
        y /= np.linalg.norm(y)
        np.testing.assert_allclose(T[k, :3, :3], np.column_stack([x, y, np.cross(x, y)]), atol=1e-12)


def test_smr3_known_tool_frame_is_recovered():
    rng = np.random.default_rng(7)
    # A tool with SMRs at known offsets in its own frame "t" [m].
    s = np.array([[0.05, 0.08, 0.01], [0.11, -0.02, 0.0], [-0.07, -0.03, 0.02]])
    T_t_C = pose_from_smr3(s[0], s[1], s[2])
    for _ in range(20):
        T_w_t = np.eye(4)
        T_w_t[:3, :3] = _random_rotation(rng)
        T_w_t[:3, 3] = rng.uniform(-3, 3, size=3)
        P = s @ T_w_t[:3, :3].T + T_w_t[:3, 3]
        T_w_C = pose_from_smr3(P[0], P[1], P[2])
        # The frame moves with the tool: T_w_C = T_w_t T_t_C ...
        np.testing.assert_allclose(T_w_C, T_w_t @ T_t_C, atol=1e-12)
        # ... and the SMRs have fixed coordinates in it, with the eq. 6 layout:
        # centroid at the origin, P3 -> P2 along +x, all in z = 0, P1 at y > 0.
        local = (P - T_w_C[:3, 3]) @ T_w_C[:3, :3]
        np.testing.assert_allclose(local.sum(axis=0), 0, atol=1e-12)
        np.testing.assert_allclose(local[:, 2], 0, atol=1e-12)
        assert local[1, 0] > local[2, 0] and abs(local[1, 1] - local[2, 1]) < 1e-12
        assert local[0, 1] > local[1, 1]
        np.testing.assert_allclose(T_w_C[:3, :3].T @ T_w_C[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(T_w_C[:3, :3]) > 0


def test_smr3_degenerate_triples():
    p = np.array([0.0, 0, 0])
    assert smr3_degenerate(p, p, p)
    assert smr3_degenerate([0, 0, 0], [0.1, 0, 0], [0.1, 0, 0])  # two coincide
    assert smr3_degenerate([0, 0, 0], [0.1, 0, 0], [0.2, 1e-6, 0])  # collinear within noise
    assert not smr3_degenerate([0, 0, 0], [0.1, 0, 0], [0.05, 0.05, 0])
    with pytest.raises(ValueError, match="index 1"):
        pose_from_smr3([[0, 1, 0], [0, 0, 0]], [[1, 0, 0], [1, 0, 0]], [[0, 0, 0], [2, 0, 0]])


def test_smr3_degenerate_row_names_line_and_columns(tmp_path):
    p = _file(
        tmp_path,
        f"# c\n{Q6},p1x,p1y,p1z,p2x,p2y,p2z,p3x,p3y,p3z\n{ROW_Q},0,1,0,1,0,0,0,0,0\n\n"
        f"11,20,30,40,50,60,0,0,0,100,0,0,200,0,0\n",
    )
    msg = _err(p)
    assert msg.startswith(f"{p}:5: columns 'p1x', 'p1y'") and "collinear or coincident" in msg


# ---------------------------------------------------------------------------
# Round trips (hypothesis)
# ---------------------------------------------------------------------------



def _settings(n):
    # derandomize: the same examples on every run (deterministic tests)
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture],
    )


PREC = 6
TOL_MM = 0.5 * 10**-PREC * 1.0001  # half a unit of the last written decimal
_deg = st.floats(-360, 360, allow_nan=False)
_len_mm = st.floats(-5000, 5000, allow_nan=False)


def _ids():
    chars = st.characters(blacklist_categories=("Cs", "Cc"), blacklist_characters="\u2028\u2029\x85")
    return st.text(chars, max_size=8).filter(lambda s: s == s.strip())


@st.composite
def measurements(draw):
    kind = draw(st.sampled_from(["point", "pose", "smr3", "distance"]))
    dof = draw(st.sampled_from([6, 7]))
    n = draw(st.integers(1, 4))
    q_deg = np.array(draw(st.lists(st.lists(_deg, min_size=dof, max_size=dof), min_size=n, max_size=n)))
    q_deg[:, 0] = np.round(q_deg[:, 0]) + np.arange(n) * 1000.0  # distinct rows
    kw = {}
    if kind in ("point", "pose"):
        kw["p"] = np.array(draw(st.lists(st.tuples(_len_mm, _len_mm, _len_mm), min_size=n, max_size=n))) / 1000.0
    if kind == "pose":
        ry = st.sampled_from([-90.0, 90.0, 0.0]) | st.floats(-90, 90)  # gimbal lock included
        ang = draw(st.lists(st.tuples(st.floats(-180, 180), ry, st.floats(-180, 180)), min_size=n, max_size=n))
        kw["R"] = euler_rot(np.deg2rad(ang))
    if kind == "smr3":
        s = np.array([[50.0, 80.0, 10.0], [110.0, -20.0, 0.0], [-70.0, -30.0, 20.0]])
        smr = []
        for _ in range(n):
            ang = np.deg2rad(draw(st.tuples(st.floats(-180, 180), st.floats(-90, 90), st.floats(-180, 180))))
            t = np.array(draw(st.tuples(_len_mm, _len_mm, _len_mm)))
            smr.append((s @ euler_rot([ang])[0].T + t) / 1000.0)
        kw["smr"] = np.array(smr)
        T = pose_from_smr3(kw["smr"][:, 0], kw["smr"][:, 1], kw["smr"][:, 2])
        kw["p"], kw["R"] = T[:, :3, 3], T[:, :3, :3]
    if kind == "distance":
        kw["L"] = np.array(draw(st.lists(st.floats(0, 5000), min_size=n, max_size=n))) / 1000.0
    if draw(st.booleans()):
        kw["sigma"] = np.array(draw(st.lists(st.floats(1e-9, 10.0), min_size=n, max_size=n)))
    if draw(st.booleans()):
        kw["temp_c"] = np.array(draw(st.lists(st.floats(-40, 80), min_size=n, max_size=n)))
    if draw(st.booleans()):
        kw["t_s"] = np.array(draw(st.lists(st.floats(0, 2e9), min_size=n, max_size=n)))
    if draw(st.booleans()):
        kw["ids"] = tuple(draw(st.lists(_ids(), min_size=n, max_size=n)))
    return Measurements(kind=kind, q=np.deg2rad(q_deg), **kw)


def euler_rot(ang):
    """R = Rx Ry Rz, shape (n, 3, 3), from the scalar helpers above; ``ang`` (n, 3) [rad]."""
    return np.array([_matmul(_matmul(_rx(a), _ry(b)), _rz(c)) for a, b, c in np.asarray(ang, dtype=float)])


@_settings(150)
@given(m=measurements(), comment=st.none() | st.just("made by a test\nsecond line"))
def test_write_read_round_trip(tmp_path, m, comment):
    path = write_measurements(tmp_path / "rt.csv", m, force=True, comment=comment, precision=PREC)
    got = read_measurements(path, dof=m.dof, warn=lambda msg: pytest.fail(msg))
    assert got.kind == m.kind and len(got) == len(m)
    ang_tol = np.deg2rad(TOL_MM)  # half a written unit [deg] in rad
    len_tol = TOL_MM / 1000 + 1e-12  # half a written unit [mm] in m
    np.testing.assert_allclose(got.q, m.q, rtol=0, atol=ang_tol + 1e-12)
    fields = {"point": ("p",), "pose": ("p",), "smr3": ("smr", "p"), "distance": ("L",)}[m.kind]
    for f in fields:
        np.testing.assert_allclose(getattr(got, f), getattr(m, f), rtol=0, atol=len_tol)
    for f in ("p", "L", "smr"):
        if f not in fields:
            assert getattr(got, f) is None
    if m.kind == "pose":
        # three angles, each off by at most half a written unit
        np.testing.assert_allclose(got.R, m.R, rtol=0, atol=4 * ang_tol)
    if m.kind == "smr3":
        # R is rebuilt from points off by 1 nm on a ~0.2 m tool
        np.testing.assert_allclose(got.R, m.R, rtol=0, atol=1e-7)
    np.testing.assert_allclose(got.sigma, m.sigma, rtol=0.5 * 10 ** (1 - PREC) * 1.0001)  # PREC significant digits
    for f in ("temp_c", "t_s"):
        if getattr(m, f) is None:
            assert getattr(got, f) is None
        else:
            np.testing.assert_allclose(getattr(got, f), getattr(m, f), rtol=1e-15, atol=TOL_MM)
    assert got.ids == m.ids
    assert (got.R is None) == (m.kind in ("point", "distance"))
    if comment:
        assert path.read_text().startswith("# made by a test\n# second line\n")


def test_pose_round_trip_at_gimbal_lock(tmp_path):
    # ry = +-90 deg exactly (R[0, 2] = +-1, R[1, 2] = R[2, 2] = 0): rx and rz
    # are not separable, yet R must come back.
    Ry_pos = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    R = np.array(
        [
            euler_rot([[math.radians(30), 0, 0]])[0] @ Ry_pos @ euler_rot([[0, 0, math.radians(10)]])[0],
            euler_rot([[math.radians(-20), 0, 0]])[0] @ Ry_pos.T @ euler_rot([[0, 0, math.radians(50)]])[0],
            euler_rot([[0, math.radians(89.9999999), 0]])[0],
        ]
    )
    R[:2, 1:, 2] = 0.0  # exact zeros where cos(ry) multiplies
    m = Measurements(kind="pose", q=np.deg2rad(np.arange(18.0).reshape(3, 6)), p=np.zeros((3, 3)), R=R)
    got = read_measurements(write_measurements(tmp_path / "g.csv", m), dof=6)
    np.testing.assert_allclose(got.R, m.R, atol=1e-7)


@_settings(60)
@given(
    q_deg=st.integers(1, 4).flatmap(
        lambda n: st.lists(st.lists(_deg, min_size=7, max_size=7), min_size=n, max_size=n)
    ),
    extra_ids=st.booleans(),
    note=_ids(),
)
def test_joints_round_trip(tmp_path, q_deg, extra_ids, note):
    q = np.deg2rad(np.array(q_deg))
    n = len(q)
    extra = {"note": [note] * n}
    if extra_ids:
        extra["id"] = [str(i) for i in range(n)]
    path = write_joints(tmp_path / "j.csv", q, extra=extra, force=True)
    got_warn = []
    q2, extra2 = read_joints(path, dof=7, warn=got_warn.append)
    np.testing.assert_allclose(q2, q, rtol=0, atol=np.deg2rad(0.5e-9) * 1.0001 + 1e-15)
    assert extra2 == extra
    assert len(got_warn) == 1 and "'note'" in got_warn[0] and "'id'" not in got_warn[0]


def test_read_joints_id_only_gives_no_warning_and_uses_the_map(tmp_path):
    p = _file(tmp_path, "id,j1,j2\nA,0.5,1\nB,-0.5,0\n", "J.csv")
    got = []
    q, extra = read_joints(p, dof=2, columns={"q1": {"from": "j1", "unit": "rad"}, "q2": "j2"}, warn=got.append)
    np.testing.assert_allclose(q, [[0.5, math.radians(1)], [-0.5, 0.0]])
    assert extra == {"id": ["A", "B"]} and got == []
    with pytest.raises(DataFormatError) as ei:
        read_joints(p, dof=3, columns={"q1": "j1", "q2": "j2"})
    assert str(ei.value) == f"{p}:1: the file has joint columns q1..q2 but the robot has 3 joints"


def test_read_joints_errors_name_line_and_column(tmp_path):
    p = _file(tmp_path, "q1,q2\n1,2\n\n# x\n1,nan\n", "J.csv")
    with pytest.raises(DataFormatError, match=r"J\.csv:5: column 'q2': 'nan' is not a finite number"):
        read_joints(p, dof=2)


def test_writers_refuse_to_overwrite_and_bad_values(tmp_path):
    m = Measurements(kind="distance", q=np.zeros((1, 6)), L=np.array([1.0]))
    path = write_measurements(tmp_path / "o.csv", m)
    with pytest.raises(OutputExistsError):
        write_measurements(path, m)
    write_measurements(path, m, force=True)
    with pytest.raises(ValueError, match="line break"):
        bad_id = Measurements(kind="distance", q=np.zeros((1, 6)), L=np.ones(1), ids=("a\nb",))
        write_measurements(tmp_path / "x.csv", bad_id)
    with pytest.raises(ValueError, match="non-finite"):
        write_measurements(tmp_path / "x.csv", Measurements(kind="distance", q=np.zeros((1, 6)), L=np.array([np.nan])))
    with pytest.raises(ValueError, match="shape"):
        write_measurements(tmp_path / "x.csv", Measurements(kind="point", q=np.zeros((1, 6))))
    with pytest.raises(ValueError, match="joint column"):
        write_joints(tmp_path / "j.csv", np.zeros((1, 2)), extra={"q3": ["1"]})
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "j.csv").exists()


def test_ids_with_separators_quotes_and_hashes_survive(tmp_path):
    ids = ("a,b", 'say "hi"', "#7", "", "Grün ☃")
    m = Measurements(kind="point", q=np.deg2rad(np.arange(30.0).reshape(5, 6)), p=np.zeros((5, 3)), ids=ids)
    path = write_measurements(tmp_path / "ids.csv", m)
    assert read_measurements(path, dof=6).ids == ids
    q, extra = read_joints(write_joints(tmp_path / "j.csv", m.q, extra={"id": list(ids)}), dof=6)
    assert extra == {"id": list(ids)}


# ---------------------------------------------------------------------------
# Errors: one DataFormatError naming file, line and column
# ---------------------------------------------------------------------------

HEAD = f"# tracker export\n\n{Q6},x,y,z,sigma_mm\n"  # header on line 3
ROW = f"{ROW_Q},1,2,3,0.02\n"  # first data row on line 4

ERROR_CASES = [
    # (name, body after the header, expected message after "file:")
    ("not a number", ROW + "# note\n11,20,abc,40,50,60,1,2,3,0.02\n", "6: column 'q3': 'abc' is not a number"),
    ("nan", ROW + "11,20,30,40,50,60,nan,2,3,0.02\n", "5: column 'x': 'nan' is not a finite number"),
    ("inf", ROW + "11,20,30,40,50,60,1,-Inf,3,0.02\n", "5: column 'y': '-Inf' is not a finite number"),
    ("overflow", ROW + "11,20,30,40,50,60,1,2,1e999,0.02\n", "5: column 'z': '1e999' is not a finite number"),
    ("empty value", ROW + "11,20,30,40,50,60,1,2,,0.02\n", "5: column 'z': empty value"),
    ("underscore", "1_0,20,30,40,50,60,1,2,3,0.02\n", "4: column 'q1': '1_0' is not a number"),
    ("sigma zero", ROW + "11,20,30,40,50,60,1,2,3,0\n", "5: column 'sigma_mm': must be > 0, got '0'"),
    ("sigma negative", "11,20,30,40,50,60,1,2,3,-0.01\n", "4: column 'sigma_mm': must be > 0, got '-0.01'"),
    ("too few fields", ROW + "\n11,20,30,40,50,60,1,2,3\n", "6: 9 field(s), but the header (line 3) has 10"),
    ("too many fields", ROW + "11,20,30,40,50,60,1,2,3,0.02,7\n", "5: 11 field(s), but the header (line 3) has 10"),
    ("duplicate row", ROW + "# again\n11,2,3,4,5,6,1,2,3,0.02\n" + ROW_Q + ",1.0,2.0,3.0,0.05\n",
     "7: duplicate row: the same joints and measurement as line 4"),
    ("bad quoting", ROW + '11,20,30,40,50,60,1,2,3,"0.02\n', "5: bad quoting"),
]


@pytest.mark.parametrize("name,body,want", ERROR_CASES, ids=[c[0] for c in ERROR_CASES])
def test_value_errors_name_file_line_column(tmp_path, name, body, want):
    p = _file(tmp_path, HEAD + body)
    msg = _err(p)
    assert msg.startswith(f"{p}:{want}"), msg


HEADER_CASES = [
    ("dof", "q1,q2,q3,q4,q5,q6,x,y,z\n1,2,3,4,5,6,1,2,3\n", 7,
     "1: the file has joint columns q1..q6 but the robot has 7 joints"),
    ("gap in joints", "q1,q2,q4,q5,q6,q7,x,y,z\n1,2,3,4,5,6,1,2,3\n", 6,
     "1: has joint columns q1, q2, q4, q5, q6, q7: missing q3"),
    ("no joints", "x,y,z\n1,2,3\n", 6, "1: no joint columns; expected q1..q6"),
    ("point without z", f"{Q6},x,y\n{ROW_Q},1,2\n", 6, "1: point data needs columns x,y,z; missing z"),
    ("pose incomplete", f"{Q6},x,y,z,rx\n{ROW_Q},1,2,3,4\n", 6,
     "1: pose data needs columns x,y,z,rx,ry,rz; missing ry, rz"),
    ("smr3 incomplete", f"{Q6},p1x,p1y,p1z,p2x,p2y,p2z,p3x,p3y\n{ROW_Q},1,2,3,4,5,6,7,8\n", 6,
     "1: smr3 data needs columns p1x,p1y,p1z,p2x,p2y,p2z,p3x,p3y,p3z; missing p3z"),
    ("L and xyz", f"{Q6},x,y,z,L\n{ROW_Q},1,2,3,4\n", 6,
     "1: columns x, y, z (point/pose) and L (distance) cannot be in one file"),
    ("no measurement", f"{Q6},temp_c\n{ROW_Q},20\n", 6, "1: no measured columns"),
    ("duplicate column", f"{Q6},x,y,z,q2\n{ROW_Q},1,2,3,4\n", 6, "1: column 'q2' appears twice (fields 2 and 10)"),
    ("empty column name", f"{Q6},x,y,z,\n{ROW_Q},1,2,3,\n", 6, "1: field 10 of the header is empty"),
    ("no header", f"{ROW_Q},1,2,3\n", 6, "1: the first row looks like numbers, not a header"),
    ("header only", f"# c\n{Q6},x,y,z\n\n", 6, "2: header only, no data rows"),
]


@pytest.mark.parametrize("name,text,dof,want", HEADER_CASES, ids=[c[0] for c in HEADER_CASES])
def test_header_errors_name_file_line_columns(tmp_path, name, text, dof, want):
    p = _file(tmp_path, text)
    msg = _err(p, dof=dof)
    assert msg.startswith(f"{p}:{want}"), msg


def test_empty_and_comment_only_files(tmp_path):
    assert _err(_file(tmp_path, "", "e.csv")) == f"{tmp_path / 'e.csv'}: empty file: no header row"
    assert "only comments" in _err(_file(tmp_path, "# a\n\n# b\n", "c.csv"))


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(DataFormatError, match="cannot read"):
        _read(tmp_path / "nope.csv")


def test_non_utf8_names_line_of_first_bad_byte(tmp_path):
    text = f"# Messung\n{Q6},x,y,z,id\n{ROW_Q},1,2,3,a\n{ROW_Q},1,2,4,Gr\u00fcn\n"
    p = _file(tmp_path, text, encoding="latin-1")
    msg = _err(p)
    assert msg.startswith(f"{p}:4: not UTF-8 text") and "0xfc" in msg
    p16 = _file(tmp_path, text, "u16.csv", encoding="utf-16")
    assert "UTF-16" in _err(p16)
    # ... and the same text as UTF-8 reads fine
    assert _read(_file(tmp_path, text, "ok.csv")).ids == ("a", "Gr\u00fcn")


def test_first_bad_line_wins(tmp_path):
    # rows in file order: a bad value on line 5 before a wrong field count on line 6,
    # a non-positive sigma (line 7) and a duplicate of line 4 (line 8)
    bad_value = f"{ROW_Q[:-2]}61,x?,2,3,0.02\n"
    rest = "1,2\n" + f"{ROW_Q[:-2]}62,1,2,3,-1\n" + ROW
    p = _file(tmp_path, HEAD + ROW + bad_value + rest)
    assert _err(p).startswith(f"{p}:5: column 'x': 'x?' is not a number")
    p = _file(tmp_path, HEAD + ROW + rest, "b.csv")
    assert _err(p).startswith(f"{p}:5: 2 field(s)")
    p = _file(tmp_path, HEAD + ROW + rest.split("\n", 1)[1], "c.csv")
    assert _err(p).startswith(f"{p}:5: column 'sigma_mm': must be > 0")
    p = _file(tmp_path, HEAD + ROW + ROW, "d.csv")
    assert _err(p) == f"{p}:5: duplicate row: the same joints and measurement as line 4"


# ---------------------------------------------------------------------------
# Warnings for unknown columns
# ---------------------------------------------------------------------------


def test_unknown_columns_warn_through_callback(tmp_path):
    p = _file(tmp_path, f"{Q6},x,y,z,Temp,q0,comment\n{ROW_Q},1,2,3,20,0,hello\n")
    got = []
    m = read_measurements(p, dof=6, warn=got.append)
    assert m.temp_c is None  # 'Temp' is not 'temp_c': never silently used
    assert len(got) == 1
    assert got[0].startswith(f"{p}:1: ignoring columns 'Temp', 'q0', 'comment'")


def test_unknown_columns_warn_without_callback(tmp_path):
    p = _file(tmp_path, f"{Q6},x,y,z,extra\n{ROW_Q},1,2,3,20\n")
    with pytest.warns(DataFormatWarning, match="ignoring column 'extra'"):
        read_measurements(p, dof=6)
    q = _file(tmp_path, f"{Q6},x,y,z\n{ROW_Q},1,2,3\n", "clean.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_measurements(q, dof=6)


def test_cli_helper_keeps_the_signature(tmp_path, capsys):
    import argparse

    from edgecomp.commands._common import read_data_arg

    p = _file(tmp_path, f"{Q6},x,y,z,junk\n{ROW_Q},1,2,3,0\n")
    args = argparse.Namespace(columns=None, sep=",", decimal=".")
    m = read_data_arg(args, p, argparse.Namespace(dof=6))
    assert m.kind == "point"
    assert "warning:" in capsys.readouterr().err


def test_atomic_outputs_get_normal_permissions(tmp_path):
    import os

    from runtime.fileio import atomic_write_text

    old = os.umask(0o022)
    try:
        p = atomic_write_text(tmp_path / "out.csv", "x\n")
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777) == 0o644


def test_atomic_writer_leaves_nothing_on_failure(tmp_path):
    import pytest as _pytest

    from runtime.fileio import atomic_writer

    target = tmp_path / "big.csv"
    target.write_text("old\n")
    with _pytest.raises(RuntimeError):
        with atomic_writer(target, force=True, text=True) as f:
            f.write("half a file")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["big.csv"]  # no temporary file left
    with atomic_writer(target, force=True, text=True) as f:
        f.write("new\n")
    assert target.read_text() == "new\n"
