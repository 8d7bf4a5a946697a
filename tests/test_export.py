"""ONNX export of the compensator (trainer/export.py) against references outside the graph.

- parity: on 10,000 random configurations per kind, onnxruntime (one thread)
  gives the Python reference's q_cmd within 1e-9 rad and p (dp, sigma) within
  1e-9 m (1e-6 mm); the reference is trainer.compensation.hybrid_compensate
  plus the estimators' own predict_from_spec;
- a third implementation: the residual formulas of the interfaces note written
  out here (Matérn GPR, ELM, MLP), used to check p and sigma and that the
  commands put the hybrid model on the nominal target (< 1 µm);
- physics: on a simulated robot with geometric errors only, the ONNX commands
  of the true model reach the nominal position; BPNN round trip p(q + Δq(q)) =
  fk_nominal(q); a tracker-frame calibration predicts what the tracker sees;
- the file: checker (full), self-contained, metadata, self-test accepted by
  runtime.compensator; bad input refused before anything is written.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from datetime import datetime

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from runtime.errors import InputError, ModelError
from runtime.fileio import OutputExistsError
from runtime.kinematics import fk_point, fk_tool, jacobian
from runtime.robot import load_robot
from runtime.transforms import invert_T, xyz_rpy_to_T
from synthetic_robots import synthetic_6r_dh, synthetic_7r
from trainer import export as ex
from trainer.calibration import Calibration
from trainer.onnxgraph import kinematics as gkin
from trainer.onnxgraph.builder import OPSET, GraphBuilder

N_PARITY = 10_000
SQ3 = math.sqrt(3.0)


# -- the interfaces note's formulas, written out independently ---------------------------


def oracle(spec: dict, q: np.ndarray):
    """(y (n, k), sigma (n, 1) or None) of a spec, straight from the interfaces note."""
    xs = (q - spec["x_offset"]) / spec["x_scale"]
    kind = spec["kind"]
    if kind == "gpr":
        r = np.sqrt((((xs[:, None, :] - spec["X"][None]) / spec["length_scale"]) ** 2).sum(axis=2))
        k = spec["signal_var"] * (1 + SQ3 * r) * np.exp(-SQ3 * r)
        y = (k @ spec["alpha"]) * spec["y_scale"] + spec["y_offset"]
        v = np.maximum(spec["signal_var"] - np.einsum("nm,mj,nj->n", k, spec["K_inv"], k), 0.0)
        return y, np.sqrt(v * np.sum(spec["y_scale"][:3] ** 2))[:, None]
    if kind == "elm":
        if spec["activation"] == "sigmoid":
            with np.errstate(over="ignore"):  # exp(large) = inf -> H = 0, the right limit
                H = 1.0 / (1.0 + np.exp(-(xs @ spec["W"] + spec["b"])))
        else:
            H = np.exp(-spec["gamma"] * ((xs[:, None, :] - spec["centers"][None]) ** 2).sum(axis=2))
        return (H @ spec["beta"]) * spec["y_scale"] + spec["y_offset"], None
    h = xs
    for L in spec["layers"]:
        h = h @ L["W"] + L["b"]
        h = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0), "sigmoid": lambda x: 1 / (1 + np.exp(-x)),
             "linear": lambda x: x}[L["activation"]](h)
    return h * spec["y_scale"] + spec["y_offset"], None


# -- random specs of the right shapes -------------------------------------------------------


def _scaling(robot):
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return 0.5 * (lo + hi), (hi - lo) / math.sqrt(12.0)


def gpr_spec(robot, rng, m=30, k=3, amp=2e-4):
    off, sc = _scaling(robot)
    X = rng.uniform(-1.7, 1.7, (m, robot.dof))
    ls = rng.uniform(1.0, 2.5, robot.dof)
    sv = 1.3
    r = np.sqrt((((X[:, None] - X[None]) / ls) ** 2).sum(axis=2))
    K = sv * (1 + SQ3 * r) * np.exp(-SQ3 * r) + 1e-2 * np.eye(m)
    K_inv = np.linalg.inv(K)
    return {"kind": "gpr", "x_offset": off, "x_scale": sc, "length_scale": ls, "signal_var": sv, "X": X,
            "alpha": K_inv @ rng.normal(0, 1, (m, k)), "K_inv": 0.5 * (K_inv + K_inv.T),
            "y_offset": rng.normal(0, amp, k), "y_scale": amp * rng.uniform(0.5, 2.0, k)}


def elm_spec(robot, rng, activation="sigmoid", h=40, k=3, amp=2e-4):
    off, sc = _scaling(robot)
    s = {"kind": "elm", "x_offset": off, "x_scale": sc, "activation": activation,
         "beta": rng.normal(0, 1, (h, k)) / math.sqrt(h), "y_offset": rng.normal(0, amp, k), "y_scale": np.full(k, amp)}
    if activation == "sigmoid":
        s.update(W=rng.normal(0, 1, (robot.dof, h)), b=rng.normal(0, 1, h))
    else:
        s.update(centers=rng.uniform(-1.7, 1.7, (h, robot.dof)), gamma=rng.uniform(0.1, 0.5, h))
    return s


def mlp_spec(robot, rng, hidden=(30, 15), amp=1e-3):
    """A BPNN-shaped spec (dof-30-15-dof, tanh): Δq of about a milliradian."""
    off, sc = _scaling(robot)
    sizes = [robot.dof, *hidden, robot.dof]
    layers = [{"W": rng.normal(0, 1 / math.sqrt(a), (a, b)), "b": rng.normal(0, 0.1, b),
               "activation": "tanh" if i < len(sizes) - 2 else "linear"}
              for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))]
    return {"kind": "mlp", "x_offset": off, "x_scale": sc, "layers": layers,
            "y_offset": rng.normal(0, amp / 3, robot.dof), "y_scale": np.full(robot.dof, amp)}


def perturbed(robot, rng, s_len=5e-4, s_ang=5e-4):
    """The robot with small errors on every parameter (an 'identified' model)."""
    v = robot.to_vector().copy()
    for i, n in enumerate(robot.param_names()):
        ang = n.startswith(("alpha", "theta")) or n.endswith(("rx", "ry", "rz"))
        v[i] += rng.normal(0, s_ang if ang else s_len)
    return robot.with_vector(v)


def in_limits(robot, n, seed):
    return np.random.default_rng(seed).uniform(robot.limits[:, 0], robot.limits[:, 1], (n, robot.dof))


def session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def run(path, q):
    s = session(path)
    names = [o.name for o in s.get_outputs()]
    return dict(zip(names, s.run(names, {"q": q})))


@pytest.fixture(scope="module")
def kr300():
    return load_robot("kuka-kr300-r2500")


@pytest.fixture(scope="module")
def iiwa():
    return load_robot("kuka-lbr-iiwa14-r820")


# -- the kinematics pieces are the runtime's kinematics ----------------------------------------


@pytest.mark.parametrize("make", [lambda: load_robot("kuka-kr300-r2500"), synthetic_6r_dh, synthetic_7r],
                         ids=["kr300-mdh", "synthetic-dh", "synthetic-7r"])
def test_graph_fk_and_jacobian_equal_runtime_kinematics(make):
    robot = make()
    g = GraphBuilder("kin")
    T, frames = gkin.forward(g, robot, "q", frames=True)
    Jt = gkin.jacobian_t(g, robot, T, frames, rows=6)
    g.rename(g.reshape(T, [0, 4, 4]), "T")
    g.rename(Jt, "Jt")
    m = g.model(inputs=[("q", ["N", robot.dof])], outputs=[("T", ["N", 4, 4]), ("Jt", ["N", robot.dof, 6])], metadata={})
    onnx.checker.check_model(m, full_check=True)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    q = np.random.default_rng(3).uniform(-3.2, 3.2, (500, robot.dof))
    T_g, Jt_g = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"]).run(None, {"q": q})
    assert np.abs(T_g - fk_tool(robot, q)).max() < 1e-13
    assert np.abs(np.swapaxes(Jt_g, 1, 2) - jacobian(robot, q)).max() < 1e-13


# -- parity on 10,000 configurations, every kind -------------------------------------------------

CASES = {  # case: (seed, spec)
    "geometric": (1, lambda r, rng: None),
    "gpr": (2, lambda r, rng: gpr_spec(r, rng)),
    "elm": (3, lambda r, rng: elm_spec(r, rng)),
    "elm-rbf": (4, lambda r, rng: elm_spec(r, rng, activation="rbf")),
    "bpnn": (5, lambda r, rng: mlp_spec(r, rng)),
}


def _hybrid_error(kw, q, q_cmd):
    """Position error of the hybrid model (oracle residual) at ``q_cmd`` against the nominal target of ``q``."""
    spec, model = kw.get("residual_spec"), kw.get("model") or kw["nominal"]
    y = oracle(spec, q_cmd)[0][:, :3] if spec is not None else 0.0
    return np.linalg.norm(fk_point(model, q_cmd) + y - fk_point(kw["nominal"], q), axis=1)


def _check_parity(path, kind, q, **kw):
    """ONNX against the Python reference: q_cmd 1e-9 rad, p / dp / sigma 1e-9 m.

    q_cmd is compared where the chord iteration converges (the reference puts the
    hybrid model within 1 µm of the target: at least 99 % of uniformly random
    configurations). Where it diverges (a few per thousand at the stretched-arm
    boundary, swinging joints by up to hundreds of radians), both give a useless
    command and the chaos of the divergence amplifies rounding, so there is no
    parity to hold.
    """
    got = run(path, q)
    ref = ex.reference_outputs(kind, q, **kw)
    assert set(got) == set(ref)
    dev = np.abs(got["q_cmd"] - ref["q_cmd"]).max(axis=1)
    if kind == "bpnn":
        ok = np.ones(len(q), dtype=bool)
    else:
        ok = _hybrid_error(kw, q, ref["q_cmd"]) < 1e-6
        assert ok.mean() >= 0.99
    assert dev[ok].max() <= 1e-9  # rad
    for name in ("p", "dp", "sigma"):
        if name in ref:
            assert np.abs(got[name] - ref[name]).max() <= 1e-9, name  # m (1e-6 mm), all configurations
    return got, ref


@pytest.mark.parametrize("case", list(CASES))
def test_parity_kr300(case, kr300, tmp_path):
    kind = case.split("-")[0]
    seed, make_spec = CASES[case]
    rng = np.random.default_rng(seed)
    model = perturbed(kr300, rng)
    spec = make_spec(kr300, rng)
    path = tmp_path / f"{case}.onnx"
    info = ex.export_compensator(kind, nominal=kr300, model=model, residual_spec=spec, out=path)
    assert info.path == path and info.size_bytes == path.stat().st_size
    # the file: full check, self-contained (no external data, nothing beside it)
    m = onnx.load(str(path))
    onnx.checker.check_model(m, full_check=True)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    assert all(t.data_location == onnx.TensorProto.DEFAULT and not t.external_data for t in m.graph.initializer)
    assert [(o.domain, o.version) for o in m.opset_import] == [("", OPSET)]
    assert [i.type.tensor_type.elem_type for i in m.graph.input] == [onnx.TensorProto.DOUBLE]
    assert all(o.type.tensor_type.elem_type == onnx.TensorProto.DOUBLE for o in m.graph.output)
    q = in_limits(kr300, N_PARITY, seed=11)
    got, ref = _check_parity(path, kind, q, nominal=kr300, model=model, residual_spec=spec,
                             n_iter=info.n_iter, inverse_iter=info.inverse_iter)
    assert ("sigma" in got) == (kind == "gpr")
    # the third implementation: p and sigma from the note's formulas
    if kind in ("gpr", "elm"):
        y, sigma = oracle(spec, q)
        assert np.abs(got["p"] - (fk_point(model, q) + y[:, :3])).max() <= 1e-9
        if sigma is not None:
            assert np.abs(got["sigma"] - sigma).max() <= 1e-9
            assert np.all(got["sigma"] >= 0)
    if kind != "bpnn":
        # the commands put the hybrid model on the nominal target
        err = _hybrid_error({"nominal": kr300, "model": model, "residual_spec": spec}, q, got["q_cmd"])
        assert np.mean(err < 1e-6) >= 0.995
        assert np.median(err) < 1e-9
        assert np.abs(got["dp"] - (got["p"] - fk_point(kr300, q))).max() < 1e-12


@pytest.mark.parametrize("kind", ["geometric", "bpnn"])
def test_parity_iiwa_seven_joints(kind, iiwa, tmp_path):
    rng = np.random.default_rng(7)
    model = perturbed(iiwa, rng)
    spec = None if kind == "geometric" else mlp_spec(iiwa, rng)
    path = tmp_path / "m.onnx"
    info = ex.export_compensator(kind, nominal=iiwa, model=model, residual_spec=spec, out=path)
    q = in_limits(iiwa, N_PARITY, seed=12)
    got, _ = _check_parity(path, kind, q, nominal=iiwa, model=model, residual_spec=spec,
                           n_iter=info.n_iter, inverse_iter=info.inverse_iter)
    assert got["q_cmd"].shape == (N_PARITY, 7)
    assert info.metadata["edgecomp.dof"] == "7"


def test_full_pose_with_orientation_residual(kr300, tmp_path):
    """position_only=False and a 6-output GPR: the 6-row error, orientation residual included."""
    rng = np.random.default_rng(21)
    model = perturbed(kr300, rng)
    spec = gpr_spec(kr300, rng, k=6)
    q = in_limits(kr300, 2000, seed=5)
    q = q[np.linalg.svd(jacobian(kr300, q), compute_uv=False)[:, -1] > 0.1]  # away from singularities
    path = tmp_path / "m.onnx"
    info = ex.export_compensator("gpr", nominal=kr300, model=model, residual_spec=spec, out=path,
                                 position_only=False, n_iter=4, region_q=q[:500])
    assert info.metadata["edgecomp.position_only"] == "false"
    got, ref = _check_parity(path, "gpr", q, nominal=kr300, model=model, residual_spec=spec, n_iter=4,
                             position_only=False)
    # the hybrid pose (orientation residual subtracted to first order) meets the nominal pose
    T = fk_tool(model, got["q_cmd"])
    y = oracle(spec, got["q_cmd"])[0]
    T_des = fk_tool(kr300, q)
    e_p = np.linalg.norm(T[:, :3, 3] + y[:, :3] - T_des[:, :3, 3], axis=1)
    M = T_des[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2)
    e_r = 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1) - y[:, 3:]
    assert np.quantile(e_p, 0.99) < 1e-6
    assert np.quantile(np.linalg.norm(e_r, axis=1), 0.99) < 1e-6


# -- physics and frames ------------------------------------------------------------------------------


def test_geometric_commands_reach_nominal_on_simulated_robot(kr300, tmp_path):
    from trainer.simulator import SimConfig, SimulatedRobot

    cfg = SimConfig.ideal(sigma_length_mm=0.4, sigma_alpha_deg=0.03, sigma_joint_offset_deg=0.05,
                          sigma_tool_mm=0.5, sigma_tool_deg=0.1, sigma_base_mm=0.3, sigma_base_deg=0.02)
    sim = SimulatedRobot(kr300, cfg)
    q = sim.sample_joints(400, rng=np.random.default_rng(2))
    path = tmp_path / "g.onnx"
    info = ex.export_compensator("geometric", nominal=kr300, model=sim.true_model, out=path, region_q=q)
    qc = run(path, q)["q_cmd"]
    reached = sim.true_tool_pose(qc)[:, :3, 3]
    before = np.linalg.norm(sim.true_tool_pose(q)[:, :3, 3] - fk_point(kr300, q), axis=1)
    after = np.linalg.norm(reached - fk_point(kr300, q), axis=1)
    assert before.mean() > 5e-4
    conv = json.loads(info.metadata["edgecomp.metrics"])["convergence"]
    assert conv["converged_fraction"] >= 0.99
    assert np.mean(after < 1e-6) >= conv["converged_fraction"] - 1e-12  # < 1 µm where the iteration converges
    # n_iter is the fewest steps that do it
    by_n = {int(k): v for k, v in conv["converged_fraction_by_n_iter"].items()}
    assert by_n[info.n_iter] == conv["converged_fraction"] >= by_n[8] - 1e-3
    assert all(by_n[n] < by_n[8] - 1e-3 for n in range(1, info.n_iter))


def test_bpnn_inverse_round_trip(kr300, tmp_path):
    """Commanding q_cmd(q) reaches the nominal pose of q, so p(q_cmd(q)) must be fk_nominal(q)."""
    rng = np.random.default_rng(4)
    spec = mlp_spec(kr300, rng)
    path = tmp_path / "b.onnx"
    info = ex.export_compensator("bpnn", nominal=kr300, residual_spec=spec, out=path)
    q = in_limits(kr300, 2000, seed=9)
    qc = run(path, q)["q_cmd"]
    assert np.abs(qc - (q + oracle(spec, q)[0])).max() < 1e-12
    p = run(path, qc)["p"]
    assert np.abs(p - fk_point(kr300, q)).max() < 1e-10
    conv = json.loads(info.metadata["edgecomp.metrics"])["convergence"]
    assert conv["max_rad"] <= 1e-10 and info.inverse_iter == int(info.metadata["edgecomp.inverse_iter"])
    assert info.metadata["edgecomp.n_iter"] == "0"


def _tracker_calibration(nominal, rng):
    robot = replace(perturbed(nominal, rng), T_world_base=nominal.T_world_base)
    return Calibration(nominal=nominal, robot=robot, frame="tracker",
                       T_tracker_base=xyz_rpy_to_T([2.1, -0.8, 0.35], [0.05, -0.1, 2.2]), anchor=None,
                       parameters=[], condition_number=1.0, dropped=[], fit={})


def test_tracker_frame_calibration(kr300, tmp_path):
    """Residual learned in the tracker frame; p and edgecomp.tracker reproduce what the tracker measures."""
    rng = np.random.default_rng(8)
    cal = _tracker_calibration(kr300, rng)
    spec = gpr_spec(kr300, rng)  # residual in the frame of cal.world_model(): the tracker's
    path = tmp_path / "t.onnx"
    info = ex.export_compensator("gpr", nominal=kr300, calibration=cal, residual_spec=spec, out=path)
    T_tb = np.array(json.loads(info.metadata["edgecomp.tracker"]))
    assert np.allclose(T_tb, cal.T_tracker_base @ invert_T(cal.robot.T_world_base), atol=1e-15)
    q = in_limits(kr300, 3000, seed=1)
    got = run(path, q)
    world = cal.world_model()
    p_tracker = got["p"] @ T_tb[:3, :3].T + T_tb[:3, 3]
    assert np.abs(p_tracker - (fk_point(world, q) + oracle(spec, q)[0])).max() < 1e-9
    # the command, seen from the tracker, puts the hybrid model on the nominal target
    qc = got["q_cmd"]
    target = fk_point(kr300, q) @ T_tb[:3, :3].T + T_tb[:3, 3]
    err = np.linalg.norm(fk_point(world, qc) + oracle(spec, qc)[0] - target, axis=1)
    assert np.mean(err < 1e-6) >= 0.995
    # sigma does not depend on the frame
    assert np.abs(got["sigma"] - oracle(spec, q)[1]).max() < 1e-9


def test_fitted_estimators_export(kr300, tmp_path):
    """Real estimators (30-point GPR, ELM): the graph agrees with their own predict (scikit-learn path)."""
    from trainer.elm import ELMResidual
    from trainer.gpr import GPRResidual

    rng = np.random.default_rng(6)
    qt = in_limits(kr300, 120, seed=2)
    y = 1e-4 * np.stack([np.sin(qt @ rng.normal(0, 0.5, kr300.dof)) for _ in range(3)], axis=1)
    q = in_limits(kr300, 1000, seed=3)
    gpr = GPRResidual(n_restarts_optimizer=0, random_state=0).fit(qt[:30], y[:30])
    elm = ELMResidual(n_hidden=50, random_state=0).fit(qt, y)
    for kind, est in (("gpr", gpr), ("elm", elm)):
        path = tmp_path / f"{kind}.onnx"
        ex.export_compensator(kind, nominal=kr300, residual_spec=est.to_spec(), out=path)
        got = run(path, q)
        if kind == "gpr":
            mean, std = est.predict(q, return_std=True)
            assert np.abs(got["sigma"] - std).max() < 1e-9
        else:
            mean = est.predict(q)
        assert np.abs(got["p"] - (fk_point(kr300, q) + mean)).max() < 1e-9


# -- the file's metadata and the runtime --------------------------------------------------------------


def test_metadata_and_runtime_load(kr300, tmp_path):
    from runtime.compensator import Compensator, parse_selftest

    rng = np.random.default_rng(10)
    cal = _tracker_calibration(kr300, rng)
    holdout = {"nominal": {"n": 10, "mean_mm": 1.0, "rms_mm": 1.1, "max_mm": 2.0}}
    path = tmp_path / "m.onnx"
    spec = gpr_spec(kr300, rng)
    info = ex.export_compensator("gpr", nominal=kr300, calibration=cal, residual_spec=spec, out=path, metrics=holdout)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta == info.metadata
    assert meta["edgecomp.format"] == "1"
    assert meta["edgecomp.robot"] == kr300.name
    assert meta["edgecomp.robot_sha256"] == kr300.sha256()
    assert meta["edgecomp.kind"] == "gpr"
    assert datetime.strptime(meta["edgecomp.created"], "%Y-%m-%dT%H:%M:%SZ")
    assert json.loads(meta["edgecomp.outputs"]) == ["q_cmd", "p", "dp", "sigma"]
    assert int(meta["edgecomp.n_iter"]) == info.n_iter >= 1
    metrics = json.loads(meta["edgecomp.metrics"])
    assert metrics["holdout"] == holdout
    assert metrics["parity"]["q_cmd_max"] <= 1e-9
    assert json.loads(meta["edgecomp.residual"])["n_points"] == 30
    st = parse_selftest(meta["edgecomp.selftest"], dof=6, outputs=info.outputs)
    ref = ex.reference_outputs("gpr", st["q"], nominal=kr300, calibration=cal, residual_spec=spec, n_iter=info.n_iter)
    for name, exp in st["outputs"].items():
        assert np.abs(exp - ref[name]).max() < 1e-15
    comp = Compensator.load(path, robot=kr300)  # self-test at load passes
    assert comp.n_iter == info.n_iter and comp.kind == "gpr"
    assert np.allclose(comp.T_tracker_base, cal.T_tracker_base, atol=1e-12)
    q = in_limits(kr300, 50, seed=4)
    assert np.abs(comp.compensate(q) - run(path, q)["q_cmd"]).max() == 0.0
    with pytest.raises(ModelError):
        Compensator.load(path, robot=load_robot("kuka-kr210-r2700"))


# -- refusals ------------------------------------------------------------------------------------------


def test_refusals_write_nothing(kr300, iiwa, tmp_path):
    rng = np.random.default_rng(0)
    out = tmp_path / "x.onnx"
    spec = gpr_spec(kr300, rng)
    cases = [
        (dict(kind="svm"), "model kind"),
        (dict(kind="gpr"), "needs residual_spec"),
        (dict(kind="geometric", residual_spec=spec), "no residual_spec"),
        (dict(kind="bpnn", residual_spec=spec), "'mlp'"),
        (dict(kind="gpr", residual_spec={**spec, "X": spec["X"][:, :5]}), "'X'"),
        (dict(kind="gpr", residual_spec={k: v for k, v in spec.items() if k != "K_inv"}), "'K_inv'"),
        (dict(kind="gpr", residual_spec={**spec, "signal_var": -1.0}), "signal_var"),
        (dict(kind="elm", residual_spec={**elm_spec(kr300, rng), "activation": "relu"}), "activation"),
        (dict(kind="bpnn", residual_spec={**mlp_spec(kr300, rng), "y_scale": np.ones(3)}), "y_scale"),
        (dict(kind="gpr", residual_spec={**spec, "alpha": np.full_like(spec["alpha"], np.nan)}), "non-finite"),
        (dict(kind="geometric", model=iiwa), "joints"),
        (dict(kind="geometric", calibration=_tracker_calibration(iiwa, rng)), "identified for robot"),
        (dict(kind="geometric", n_iter=-1), "n_iter"),
    ]
    for kw, words in cases:
        kind = kw.pop("kind")
        with pytest.raises(InputError, match=words):
            ex.export_compensator(kind, nominal=kr300, out=out, **kw)
        assert not out.exists()
    ex.export_compensator("geometric", nominal=kr300, out=out)
    with pytest.raises(OutputExistsError):
        ex.export_compensator("geometric", nominal=kr300, out=out)
    ex.export_compensator("geometric", nominal=kr300, out=out, force=True)


def test_graph_that_disagrees_is_not_written(kr300, tmp_path, monkeypatch):
    monkeypatch.setitem(ex.PARITY_ATOL, "q_cmd", 0.0)
    out = tmp_path / "x.onnx"
    with pytest.raises(ModelError, match="differs from the Python reference"):
        ex.export_compensator("geometric", nominal=kr300, model=perturbed(kr300, np.random.default_rng(1)), out=out)
    assert list(tmp_path.iterdir()) == []


def test_bpnn_that_cannot_be_inverted_is_refused(kr300, tmp_path):
    """Δq changing faster than q (Lipschitz > 1): the fixed point does not exist; nothing is written."""
    spec = mlp_spec(kr300, np.random.default_rng(2), amp=3.0)
    out = tmp_path / "x.onnx"
    with pytest.raises(ModelError, match="not inverted"):
        ex.export_compensator("bpnn", nominal=kr300, residual_spec=spec, out=out)
    assert not out.exists()


@pytest.mark.parametrize("position_only,n_geo", [(True, 4), (False, 5)])
def test_bpnn_on_identified_geometry_parity_and_round_trip(kr300, tmp_path, position_only, n_geo):
    """BPNNCompensator(identified, target_model=nominal): q_cmd = q_g + Δq(q_g), p on the identified model.

    Held to the Python reference, to BPNNCompensator.command (torch forward pass
    + hybrid_compensate) and to a round trip: commanding q_cmd(q) reaches the
    nominal position of q wherever the geometric stage converged.
    """
    from trainer.bpnn import BPNNCompensator
    from trainer.compensation import hybrid_compensate

    rng = np.random.default_rng(21)
    model = perturbed(kr300, rng)
    spec = mlp_spec(kr300, rng, amp=2e-4)
    spec["geometric_stage"] = {"n_iter": n_geo, "position_only": position_only}
    path = tmp_path / "bg.onnx"
    info = ex.export_compensator("bpnn", nominal=kr300, model=model, residual_spec=spec, out=path)
    assert info.n_iter == n_geo and info.metadata["edgecomp.n_iter"] == str(n_geo)
    assert json.loads(info.metadata["edgecomp.geometric_stage"])["n_iter"] == n_geo
    q = in_limits(kr300, 2500, seed=12)
    got = run(path, q)
    ref = ex.reference_outputs("bpnn", q, nominal=kr300, model=model, residual_spec=spec,
                               inverse_iter=info.inverse_iter)
    geo = hybrid_compensate(model, q, target_model=kr300, n_iter=n_geo, position_only=position_only)
    ok = geo.converged  # full pose: near the wrist singularity the chord iteration contracts slowly
    assert ok.mean() >= (0.99 if position_only else 0.9)
    # an independent evaluation: q_g from hybrid_compensate, Δq from the interfaces note's formula
    assert np.abs(ref["q_cmd"] - (geo.q_cmd + oracle(spec, geo.q_cmd)[0])).max() < 1e-12
    assert np.abs(got["q_cmd"] - ref["q_cmd"])[ok].max() <= 1e-9
    cmd = BPNNCompensator.from_spec(spec, robot=model, target_model=kr300).command(q)
    assert np.abs(got["q_cmd"] - cmd)[ok].max() <= 1e-9
    for name in ("p", "dp"):
        assert np.abs(got[name] - ref[name]).max() <= 1e-9, name
    # p is the identified model's position at q_m with q_m + Δq(q_m) = q
    qm = q.copy()
    for _ in range(30):
        qm = q - oracle(spec, qm)[0]
    assert np.abs(got["p"] - fk_point(model, qm)).max() < 1e-10
    assert np.abs(got["dp"] - (fk_point(model, qm) - fk_point(kr300, q))).max() < 1e-10
    # round trip: where the geometric stage converged (< 1 µm), p(q_cmd(q)) is the nominal position of q
    p = run(path, got["q_cmd"])["p"]
    err = np.linalg.norm(p - fk_point(kr300, q), axis=1)
    assert err[ok].max() < 1.01e-6 and np.median(err) < 1e-9
    # the model-free graph would be millimetres off here (the test can fail)
    assert np.median(np.linalg.norm(fk_point(kr300, q + oracle(spec, q)[0]) - fk_point(model, q), axis=1)) > 1e-4
    assert not np.allclose(got["q_cmd"], q + oracle(spec, q)[0], atol=1e-6)


def test_bpnn_geometric_stage_from_a_calibration_and_refusals(kr300, tmp_path):
    from runtime.compensator import Compensator

    rng = np.random.default_rng(5)
    cal = _tracker_calibration(kr300, rng)
    spec = mlp_spec(kr300, rng, amp=2e-4)
    spec["geometric_stage"] = {"n_iter": 4, "position_only": True}
    path = tmp_path / "c.onnx"
    ex.export_compensator("bpnn", nominal=kr300, calibration=cal, residual_spec=spec, out=path)
    q = in_limits(kr300, 300, seed=3)
    ref = ex.reference_outputs("bpnn", q, nominal=kr300, calibration=cal, residual_spec=spec)
    same = ex.reference_outputs("bpnn", q, nominal=kr300, model=cal.robot, residual_spec=spec)
    for name in ("q_cmd", "p", "dp"):
        np.testing.assert_array_equal(ref[name], same[name])
    comp = Compensator.load(path, robot=kr300)
    assert comp.kind == "bpnn"
    # no identified model: refused, naming the key, nothing written
    out = tmp_path / "x.onnx"
    with pytest.raises(InputError, match="geometric_stage"):
        ex.export_compensator("bpnn", nominal=kr300, residual_spec=spec, out=out)
    with pytest.raises(InputError, match="geometric_stage"):
        ex.reference_outputs("bpnn", q, nominal=kr300, residual_spec=spec)
    bad = dict(spec, geometric_stage={"n_iter": -1, "position_only": True})
    with pytest.raises(InputError, match="n_iter"):
        ex.export_compensator("bpnn", nominal=kr300, model=cal.robot, residual_spec=bad, out=out)
    bad = dict(spec, geometric_stage={"n_iter": 4, "position_only": "yes"})
    with pytest.raises(InputError, match="position_only"):
        ex.export_compensator("bpnn", nominal=kr300, model=cal.robot, residual_spec=bad, out=out)
    with pytest.raises(InputError, match="n_iter"):
        ex.export_compensator("bpnn", nominal=kr300, model=cal.robot, residual_spec=spec, n_iter=2, out=out)
    g = dict(gpr_spec(kr300, rng), geometric_stage={"n_iter": 4, "position_only": True})
    with pytest.raises(InputError, match="geometric stage"):
        ex.export_compensator("gpr", nominal=kr300, model=cal.robot, residual_spec=g, out=out)
    assert not out.exists()
