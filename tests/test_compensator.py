"""The runtime compensator (runtime/compensator.py) against graphs built here.

The test models are built with ``onnx.helper`` in this file, independently
of the exporter, and every output is held to a plain numpy evaluation of
the same maths (:func:`reference`). A BPNN-shaped joint map
``q_cmd = q + tanh(tanh(q W1 + b1) W2 + b2) W3 + b3``, an affine-plus-sine
forward model ``p``, ``sigma = s * |q|`` and ``dp = 1e-3 tanh(q D)``.

Refusals: every way a file can be wrong must end in ``ModelError`` naming the
file (and never in an onnxruntime traceback or a crash); wrong input to the
compensator ends in ``InputError``.

``build_model`` is also used by tests/test_cli_compensate.py and
bench/compensator.py.
"""

from __future__ import annotations

import json
import threading
import tracemalloc

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the test models are built with onnx.helper (train extra)")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from runtime.compensator import Compensator  # noqa: E402
from runtime.errors import InputError, ModelError  # noqa: E402
from runtime.robot import load_robot  # noqa: E402

ROBOT = "kuka-kr300-r2500"
OPSET = 17


# ---------------------------------------------------------------------------
# test models: parameters, numpy reference, ONNX graph
# ---------------------------------------------------------------------------


def model_params(dof: int = 6, hidden=(30, 15), seed: int = 0) -> dict:
    """Random weights of the test model (seeded)."""
    rng = np.random.default_rng(seed)
    sizes = (dof, *hidden, dof)
    layers = []
    for k, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        scale = 1e-3 if k == len(sizes) - 2 else 1.0 / np.sqrt(i)
        layers.append((rng.normal(0, scale, (i, o)), rng.normal(0, 0.1 if k < len(sizes) - 2 else 1e-4, o)))
    return {
        "dof": dof,
        "layers": layers,
        "B": rng.normal(0, 0.5, (dof, 3)),
        "b": rng.normal(0, 0.5, 3),
        "C": rng.normal(0, 0.01, (dof, 3)),
        "s": 1e-5,
        "D": rng.normal(0, 1.0, (dof, 3)),
    }


def reference(params: dict, q) -> dict:
    """The test model's outputs by plain numpy, q (n, dof) [rad]."""
    q = np.asarray(q, dtype=np.float64)
    h = q
    for k, (W, b) in enumerate(params["layers"]):
        h = h @ W + b
        if k < len(params["layers"]) - 1:
            h = np.tanh(h)
    return {
        "q_cmd": q + h,
        "p": q @ params["B"] + params["b"] + np.sin(q) @ params["C"],
        "sigma": params["s"] * np.sqrt(np.sum(q * q, axis=1, keepdims=True)),
        "dp": 1e-3 * np.tanh(q @ params["D"]),
    }


def _graph(params: dict, outputs, *, dtype=TensorProto.DOUBLE, batch="N", input_name="q"):
    np_dtype = np.float64 if dtype == TensorProto.DOUBLE else np.float32
    dof = params["dof"]
    inits, nodes = [], []

    def const(name, a):
        inits.append(numpy_helper.from_array(np.asarray(a, dtype=np_dtype), name))
        return name

    def node(op, ins, out, **kw):
        nodes.append(helper.make_node(op, ins, [out], **kw))
        return out

    x = input_name
    n = len(params["layers"])
    for k, (W, b) in enumerate(params["layers"]):
        x = node("MatMul", [x, const(f"W{k}", W)], f"mm{k}")
        x = node("Add", [x, const(f"b{k}", b)], f"z{k}" if k < n - 1 else "dq")
        if k < n - 1:
            x = node("Tanh", [x], f"h{k}")
    node("Add", [input_name, "dq"], "q_cmd")
    lin = node("Add", [node("MatMul", [input_name, const("B", params["B"])], "qB"), const("b", params["b"])], "lin")
    sinC = node("MatMul", [node("Sin", [input_name], "sq"), const("C", params["C"])], "sinC")
    node("Add", [lin, sinC], "p")
    nq = node("Sqrt", [node("ReduceSumSquare", [input_name], "ss", axes=[1], keepdims=1)], "nq")
    node("Mul", [nq, const("s", [params["s"]])], "sigma")
    node("Mul", [node("Tanh", [node("MatMul", [input_name, const("D", params["D"])], "qD")], "tD"), const("k", [1e-3])], "dp")
    widths = {"q_cmd": dof, "p": 3, "sigma": 1, "dp": 3}
    # drop the nodes of outputs not exported (and of nothing else)
    keep = set(outputs)
    needed = set(keep)
    kept = []
    for nd in reversed(nodes):
        if nd.output[0] in needed:
            kept.append(nd)
            needed.update(nd.input)
    kept.reverse()
    inits = [i for i in inits if i.name in needed]
    return helper.make_graph(
        kept,
        "edgecomp-test",
        [helper.make_tensor_value_info(input_name, dtype, [batch, dof])],
        [helper.make_tensor_value_info(o, dtype, [batch, widths[o]]) for o in outputs],
        inits,
    )


def selftest_json(params: dict, outputs, *, n: int = 8, seed: int = 99, atol: float = 1e-12) -> str:
    q = np.random.default_rng(seed).uniform(-2.5, 2.5, (n, params["dof"]))
    ref = reference(params, q)
    return json.dumps(
        {"q": q.tolist(), "outputs": {o: ref[o].tolist() for o in outputs}, "atol": {o: atol for o in outputs}}
    )


def build_model(
    params: dict | None = None,
    *,
    outputs=("q_cmd", "p", "sigma", "dp"),
    robot=None,
    kind: str = "bpnn",
    meta: dict | None = None,
    drop_meta=(),
    selftest: str | None = None,
    dtype=TensorProto.DOUBLE,
    batch="N",
    input_name="q",
) -> bytes:
    """Serialized test model with full edgecomp metadata (``meta`` overrides keys)."""
    params = params or model_params()
    robot = robot or load_robot(ROBOT)
    g = _graph(params, outputs, dtype=dtype, batch=batch, input_name=input_name)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="edgecomp-tests")
    m.ir_version = 8
    props = {
        "edgecomp.format": "1",
        "edgecomp.robot": robot.name,
        "edgecomp.robot_sha256": robot.sha256(),
        "edgecomp.kind": kind,
        "edgecomp.created": "2024-01-01T00:00:00Z",
        "edgecomp.metrics": json.dumps({"note": "test model"}),
        "edgecomp.dof": str(params["dof"]),
        "edgecomp.outputs": json.dumps(list(outputs)),
        "edgecomp.selftest": selftest if selftest is not None else selftest_json(params, outputs),
    }
    props.update(meta or {})
    for k in drop_meta:
        props.pop(k, None)
    helper.set_model_props(m, props)
    onnx.checker.check_model(m, full_check=True)
    return m.SerializeToString()


def rigid(rng) -> np.ndarray:
    a, b, c = rng.uniform(-np.pi, np.pi, 3)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


# ---------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def params():
    return model_params()


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, params):
    path = tmp_path_factory.mktemp("comp") / "m.onnx"
    path.write_bytes(build_model(params))
    return path


@pytest.fixture(scope="module")
def comp(model_file):
    return Compensator.load(model_file, robot=load_robot(ROBOT))


def write(tmp_path, data: bytes, name="m.onnx"):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def refused(path, match, **kw):
    with pytest.raises(ModelError, match=match) as ei:
        Compensator.load(path, **kw)
    assert str(path) in str(ei.value)
    assert "Traceback" not in str(ei.value) and "\n" not in str(ei.value)
    return str(ei.value)


# ---------------------------------------------------------------------------
# parity with the numpy reference
# ---------------------------------------------------------------------------


def test_batch_parity_10000(comp, params):
    q = np.random.default_rng(1).uniform(-3, 3, (10_000, 6))
    q0 = q.copy()
    ref = reference(params, q)
    np.testing.assert_allclose(comp.compensate(q), ref["q_cmd"], rtol=0, atol=1e-12)
    pred = comp.predict(q)
    assert set(pred) == {"p", "sigma", "dp"}
    for k in pred:
        assert pred[k].shape == ref[k].shape and pred[k].dtype == np.float64
        np.testing.assert_allclose(pred[k], ref[k], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(q, q0)  # input not mutated


def test_single_command_path_matches_batch(comp, params):
    q = np.random.default_rng(2).uniform(-3, 3, (300, 6))
    batch = comp.compensate(q)
    ref = reference(params, q)["q_cmd"]
    buf = np.empty(6)
    for i in range(q.shape[0]):
        one = comp.compensate_one(q[i])
        assert one.shape == (6,)
        np.testing.assert_allclose(one, ref[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(one, batch[i], rtol=0, atol=1e-15)
        assert comp.compensate_one(list(q[i]), out=buf) is buf
        np.testing.assert_array_equal(buf, one)
    # each call returns a fresh array: earlier results are not overwritten
    a = comp.compensate_one(q[0])
    b = comp.compensate_one(q[1])
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, comp.compensate_one(q[0]))


def test_single_command_path_does_not_grow_memory(comp):
    q = np.random.default_rng(3).uniform(-1, 1, 6)
    buf = np.empty(6)
    for _ in range(200):
        comp.compensate_one(q, out=buf)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(3000):
        comp.compensate_one(q, out=buf)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    assert grown < 8192, grown


def test_threads_share_a_compensator(comp, params):
    qs = np.random.default_rng(4).uniform(-2, 2, (2, 400, 6))
    ref = [reference(params, x)["q_cmd"] for x in qs]
    bad = []

    def work(k):
        for i in range(qs.shape[1]):
            if not np.allclose(comp.compensate_one(qs[k, i]), ref[k][i], rtol=0, atol=1e-12):
                bad.append((k, i))

    th = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    assert not bad


def test_attributes_and_selftest_record(comp, model_file):
    r = load_robot(ROBOT)
    assert (comp.dof, comp.kind, comp.robot_name, comp.robot_sha256) == (6, "bpnn", r.name, r.sha256())
    assert comp.outputs == ("q_cmd", "p", "sigma", "dp") and comp.has_sigma and comp.has_dp
    assert comp.metrics == {"note": "test model"} and comp.T_tracker_base is None and comp.n_iter is None
    assert comp.metadata["edgecomp.format"] == "1" and comp.path == model_file
    assert set(comp.selftest_max_error) == {"q_cmd", "p", "sigma", "dp"}
    assert max(comp.selftest_max_error.values()) < 1e-12
    assert len(comp.file_sha256) == 64


def test_seven_joint_model_and_minimal_outputs(tmp_path):
    iiwa = load_robot("kuka-lbr-iiwa14-r820")
    p7 = model_params(dof=7, hidden=(12,), seed=5)
    path = write(tmp_path, build_model(p7, outputs=("q_cmd", "p"), robot=iiwa, kind="geometric", meta={"edgecomp.n_iter": "4"}))
    c = Compensator.load(path, robot=iiwa)
    assert c.dof == 7 and c.n_iter == 4 and not c.has_sigma and not c.has_dp
    q = np.random.default_rng(6).uniform(-2, 2, (500, 7))
    ref = reference(p7, q)
    np.testing.assert_allclose(c.compensate(q), ref["q_cmd"], rtol=0, atol=1e-12)
    assert set(c.predict(q)) == {"p"}
    np.testing.assert_allclose(c.predict(q)["p"], ref["p"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.compensate_one(q[3]), ref["q_cmd"][3], rtol=0, atol=1e-12)
    assert c.compensate(np.zeros((0, 7))).shape == (0, 7)
    assert c.predict(np.zeros((0, 7)))["p"].shape == (0, 3)


def test_tracker_transform_is_read(tmp_path, params):
    T = rigid(np.random.default_rng(7))
    c = Compensator.load(write(tmp_path, build_model(params, meta={"edgecomp.tracker": json.dumps(T.tolist())})))
    np.testing.assert_allclose(c.T_tracker_base, T, rtol=0, atol=1e-15)
    assert not c.T_tracker_base.flags.writeable


def test_load_without_selftest_runs_without_the_vectors(tmp_path, params):
    path = write(tmp_path, build_model(params, drop_meta=("edgecomp.selftest",)))
    refused(path, "no 'edgecomp.selftest'")
    c = Compensator.load(path, selftest=False)
    assert c.selftest_max_error is None
    q = np.random.default_rng(8).uniform(-1, 1, (5, 6))
    np.testing.assert_allclose(c.compensate(q), reference(params, q)["q_cmd"], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------
# refusals: files
# ---------------------------------------------------------------------------


def test_missing_and_empty_files(tmp_path):
    refused(tmp_path / "nope.onnx", "cannot read")
    refused(write(tmp_path, b""), "empty file")
    refused(write(tmp_path, b"q1,q2\n1,2\n"), "not a usable ONNX model")


def test_truncated_file(tmp_path, params):
    blob = build_model(params)
    for frac in (0.1, 0.5, 0.9, 0.99):
        refused(write(tmp_path, blob[: int(len(blob) * frac)], f"t{frac}.onnx"), "not a usable ONNX model|self-test|metadata|output|input")


def test_random_bytes(tmp_path):
    rng = np.random.default_rng(9)
    for k in range(20):
        refused(write(tmp_path, rng.bytes(int(rng.integers(1, 5000))), f"r{k}.onnx"), None)


def test_corrupted_bytes_never_crash_and_never_load_wrong(tmp_path, params, capfd):
    """Random byte damage: the file is refused, or it loads and still computes the right thing
    (damage in a part that does not matter, e.g. the producer name)."""
    blob = build_model(params)
    rng = np.random.default_rng(10)
    q = rng.uniform(-2, 2, (50, 6))
    ref = reference(params, q)["q_cmd"]
    n_refused = 0
    for k in range(150):
        bb = bytearray(blob)
        for _ in range(int(rng.integers(1, 4))):
            bb[int(rng.integers(0, len(bb)))] = int(rng.integers(0, 256))
        path = write(tmp_path, bytes(bb), f"c{k}.onnx")
        try:
            c = Compensator.load(path)
        except ModelError as e:
            assert str(path) in str(e)
            n_refused += 1
            continue
        np.testing.assert_allclose(c.compensate(q), ref, rtol=0, atol=1e-12)
    assert n_refused > 100
    out, err = capfd.readouterr()  # refused quietly: no onnxruntime banner or log on stdout / stderr
    assert out == "" and err == ""


def test_damaged_weights_fail_the_selftest(tmp_path, params):
    """A flipped bit inside a weight tensor still parses: only the self-test can see it."""
    blob = build_model(params)
    W = params["layers"][1][0]
    raw = W.astype("<f8").tobytes()
    at = blob.index(raw) + 8 * 7 + 6  # a high-order byte of W[0, 7]
    bb = bytearray(blob)
    bb[at] ^= 0x10
    msg = refused(write(tmp_path, bytes(bb)), "self-test failed: output 'q_cmd'")
    assert "tolerance" in msg


def test_failing_selftest_vectors(tmp_path, params):
    st = json.loads(selftest_json(params, ("q_cmd", "p")))
    st["outputs"]["p"][3][1] += 1e-6
    refused(write(tmp_path, build_model(params, selftest=json.dumps(st))), r"self-test failed: output 'p' row 3 column 1")
    st = json.loads(selftest_json(params, ("q_cmd",)))
    st["q"][0][0] += 1e-3  # the inputs changed, not the expected outputs
    refused(write(tmp_path, build_model(params, selftest=json.dumps(st))), "self-test failed: output 'q_cmd' row 0")


@pytest.mark.parametrize(
    "selftest, match",
    [
        ("not json", "not valid JSON"),
        ("[1, 2]", "must be a JSON object"),
        ('{"q": [[0,0,0,0,0,0]], "atol": 1e-9}', "has no 'outputs'"),
        ('{"q": [[0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0,0,0]]}, "atol": 1e-9}', r"shape \(m >= 1, 6\)"),
        ('{"q": [[0,0,0,0,0,0]], "outputs": {"p": [[0,0,0]]}, "atol": 1e-9}', "at least 'q_cmd'"),
        ('{"q": [[0,0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0,0,0,0]], "zz": [[1]]}, "atol": 1e-9}', "output 'zz'"),
        ('{"q": [[0,0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0,0,0,0]]}, "atol": -1}', "tolerance"),
        ('{"q": [[0,0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0,0,0,0]]}, "atol": {"p": 1}}', "no tolerance for 'q_cmd'"),
        ('{"q": [[0,0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0]]}, "atol": 1}', "self-test expects"),
        ('{"q": [[0,0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0,0,0,0], [0,0,0,0,0,0]]}, "atol": 1}', "2 rows"),
        ('{"q": [["a",0,0,0,0,0]], "outputs": {"q_cmd": [[0,0,0,0,0,0]]}, "atol": 1}', "numbers"),
    ],
)
def test_malformed_selftest(tmp_path, params, selftest, match):
    refused(write(tmp_path, build_model(params, selftest=selftest)), match)


def test_model_for_another_robot(tmp_path, params):
    kr300 = load_robot(ROBOT)
    kr210 = load_robot("kuka-kr210-r2700")
    msg = refused(write(tmp_path, build_model(params, robot=kr210)), "built for robot", robot=kr300)
    assert kr210.name in msg and kr300.name in msg
    # same name, different description (an edited robot file)
    msg = refused(
        write(tmp_path, build_model(params, meta={"edgecomp.robot_sha256": kr210.sha256()}), "h.onnx"),
        "another description",
        robot=kr300,
    )
    assert kr300.name in msg
    # without a configured robot it loads (e.g. for inspection)
    assert Compensator.load(tmp_path / "h.onnx").robot_name == kr300.name


@pytest.mark.parametrize(
    "meta, drop, match",
    [
        ({}, ("edgecomp.format",), "no 'edgecomp.format'"),
        ({"edgecomp.format": "2"}, (), "format 2 is not supported"),
        ({"edgecomp.format": "one"}, (), "must be an integer"),
        ({}, ("edgecomp.robot",), "no 'edgecomp.robot'"),
        ({}, ("edgecomp.robot_sha256",), "no 'edgecomp.robot_sha256'"),
        ({"edgecomp.robot_sha256": "abc"}, (), "not a SHA-256"),
        ({}, ("edgecomp.kind",), "no 'edgecomp.kind'"),
        ({"edgecomp.dof": "7"}, (), "'edgecomp.dof' is 7 but input 'q' has 6"),
        ({"edgecomp.metrics": "{bad"}, (), "'edgecomp.metrics' is not valid JSON"),
        ({"edgecomp.metrics": "[1]"}, (), "must be a JSON object"),
        ({"edgecomp.outputs": '["q_cmd"]'}, (), "'edgecomp.outputs' lists"),
        ({"edgecomp.n_iter": "-1"}, (), "must be >= 0"),
        ({"edgecomp.tracker": "[[1, 0], [0, 1]]"}, (), "4x4"),
        ({"edgecomp.tracker": json.dumps((2 * np.eye(4)).tolist())}, (), "not a rigid transform"),
        ({"edgecomp.tracker": json.dumps(np.diag([1.0, 1.0, -1.0, 1.0]).tolist())}, (), "not a rigid transform"),
    ],
)
def test_bad_metadata(tmp_path, params, meta, drop, match):
    refused(write(tmp_path, build_model(params, meta=meta, drop_meta=drop)), match)


def test_graph_contract(tmp_path, params):
    refused(write(tmp_path, build_model(params, outputs=("q_cmd",)), "a.onnx"), "no output 'p'")
    refused(write(tmp_path, build_model(params, outputs=("p",)), "b.onnx"), "no output 'q_cmd'")
    refused(write(tmp_path, build_model(params, dtype=TensorProto.FLOAT), "c.onnx"), "must be float64")
    refused(write(tmp_path, build_model(params, batch=1), "d.onnx"), "dynamic batch dimension")
    refused(write(tmp_path, build_model(params, input_name="x"), "e.onnx"), "exactly one input 'q'")
    # float64 in, one float32 output
    m = onnx.load_from_string(build_model(params, outputs=("q_cmd", "p")))
    next(n for n in m.graph.node if n.output[0] == "p").output[0] = "p64"
    m.graph.node.append(helper.make_node("Cast", ["p64"], ["p"], to=TensorProto.FLOAT))
    m.graph.output[1].type.tensor_type.elem_type = TensorProto.FLOAT
    refused(write(tmp_path, m.SerializeToString(), "f.onnx"), r"output 'p' must be float64 \(tensor\(double\)\), it is tensor\(float\)")


def test_output_of_wrong_width(tmp_path, params):
    """p declared as [N, 6] (an exporter that wired q through)."""
    m = onnx.load_from_string(build_model(params, outputs=("q_cmd", "p")))
    g = m.graph
    node = next(n for n in g.node if n.output[0] == "p")
    g.node.remove(node)
    g.node.append(helper.make_node("Identity", ["q"], ["p"]))
    g.output.remove(g.output[1])
    g.output.append(helper.make_tensor_value_info("p", TensorProto.DOUBLE, ["N", 6]))
    refused(write(tmp_path, m.SerializeToString()), r"output 'p' must have shape \[N, 3\]")


# ---------------------------------------------------------------------------
# refusals: input
# ---------------------------------------------------------------------------


def test_wrong_input(comp):
    with pytest.raises(InputError, match=r"shape \(n, 6\)"):
        comp.compensate(np.zeros((3, 7)))
    with pytest.raises(InputError, match=r"shape \(n, 6\)"):
        comp.compensate(np.zeros(6))
    with pytest.raises(InputError, match=r"shape \(6,\)"):
        comp.compensate_one(np.zeros(7))
    with pytest.raises(InputError, match=r"shape \(6,\)"):
        comp.compensate_one(np.zeros((1, 6)))
    with pytest.raises(InputError, match=r"shape \(n, 6\)"):
        comp.predict(np.zeros((2, 5)))
    q = np.zeros((4, 6))
    q[2, 4] = np.nan
    with pytest.raises(InputError, match="row 2, joint 5"):
        comp.compensate(q)
    with pytest.raises(InputError, match="row 2, joint 5"):
        comp.predict(q)
    with pytest.raises(InputError, match="joint 3"):
        comp.compensate_one([0, 0, np.inf, 0, 0, 0])
    with pytest.raises(InputError, match="numbers"):
        comp.compensate_one(["a"] * 6)
    with pytest.raises(InputError, match="numbers"):
        comp.compensate([["a"] * 6])
    # still working after refusals
    assert np.all(np.isfinite(comp.compensate_one(np.zeros(6))))


def nan_model(p: dict) -> bytes:
    """A model whose q_cmd is NaN where q1 < 0 (q_cmd + 0 * log(q1)); self-test on q >= 0."""
    g = _graph(p, ("q_cmd", "p"))
    node = next(n for n in g.node if n.output[0] == "q_cmd")
    node.output[0] = "q_cmd0"
    g.node.extend(
        [
            helper.make_node("Slice", ["q", "s0", "s1", "s2"], ["q_1"]),
            helper.make_node("Log", ["q_1"], ["lq"]),
            helper.make_node("Mul", ["lq", "zero"], ["z"]),
            helper.make_node("Add", ["q_cmd0", "z"], ["q_cmd"]),
        ]
    )
    g.initializer.extend(
        [
            numpy_helper.from_array(np.array([0], np.int64), "s0"),
            numpy_helper.from_array(np.array([1], np.int64), "s1"),
            numpy_helper.from_array(np.array([1], np.int64), "s2"),
            numpy_helper.from_array(np.array([0.0]), "zero"),
        ]
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    st = json.loads(selftest_json(p, ("q_cmd",)))
    st["q"] = np.abs(st["q"]).tolist()
    st["outputs"]["q_cmd"] = reference(p, np.array(st["q"]))["q_cmd"].tolist()
    robot = load_robot(ROBOT)
    helper.set_model_props(
        m,
        {
            "edgecomp.format": "1",
            "edgecomp.robot": robot.name,
            "edgecomp.robot_sha256": robot.sha256(),
            "edgecomp.kind": "bpnn",
            "edgecomp.selftest": json.dumps(st),
        },
    )
    return m.SerializeToString()


def test_non_finite_model_output_is_refused(tmp_path):
    """A graph whose output is NaN for some inputs: never passed on as a command."""
    p = model_params(seed=11)
    c = Compensator.load(write(tmp_path, nan_model(p)))
    q = np.full((3, 6), 0.5)
    q[1, 0] = -0.5
    with pytest.raises(ModelError, match="non-finite 'q_cmd' for row 1") as ei:
        c.compensate(q)
    assert ei.value.row == 1
    with pytest.raises(ModelError, match="non-finite command"):
        c.compensate_one(q[1])
    np.testing.assert_allclose(c.compensate_one(q[0]), reference(p, q[:1])["q_cmd"][0], rtol=0, atol=1e-12)


def test_runtime_imports_no_trainer_dependencies(model_file):
    """Loading and running a model imports only numpy, onnxruntime and the stdlib."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from runtime.compensator import Compensator\n"
        f"c = Compensator.load({str(model_file)!r})\n"
        "c.compensate_one(np.zeros(6)); c.predict(np.zeros((2, 6)))\n"
        "bad = [m for m in ('torch', 'sklearn', 'scipy', 'onnx', 'trainer') if m in sys.modules]\n"
        "print('ok', ','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


# ---------------------------------------------------------------------------
# end to end: a model written by the exporter (trainer/export.py)
# ---------------------------------------------------------------------------


def identified(robot, seed: int = 31):
    """The robot with sub-millimetre errors on its DH table (an identified model)."""
    rng = np.random.default_rng(seed)
    v = robot.to_vector().copy()
    v[: 4 * robot.dof] += rng.normal(0, 4e-4, 4 * robot.dof)
    return robot.with_vector(v)


@pytest.fixture(scope="module")
def exported_geometric(tmp_path_factory):
    ex = pytest.importorskip("trainer.export", reason="the exporter is part of the train extra")
    nom = load_robot(ROBOT)
    model = identified(nom)
    path = tmp_path_factory.mktemp("exp") / "geometric.onnx"
    info = ex.export_compensator("geometric", nominal=nom, model=model, out=path, n_region=200, seed=3)
    return path, nom, model, info


def test_exported_geometric_model(exported_geometric):
    from runtime.kinematics import fk_point
    from trainer.compensation import hybrid_compensate

    path, nom, model, info = exported_geometric
    c = Compensator.load(path, robot=nom)
    assert (c.kind, c.dof, c.n_iter, c.robot_name) == ("geometric", 6, info.n_iter, nom.name)
    assert set(c.outputs) == set(info.outputs) and c.T_tracker_base is None
    assert max(c.selftest_max_error.values()) < 1e-9
    lo, hi = nom.limits[:, 0], nom.limits[:, 1]
    rng = np.random.default_rng(32)
    q = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (2000, 6))
    q_cmd = c.compensate(q)
    # second implementation: the Python chord-Newton with the same settings
    ref = hybrid_compensate(
        model, q, target_model=nom, n_iter=c.n_iter,
        position_only=c.metadata["edgecomp.position_only"] == "true", damping=float(c.metadata["edgecomp.damping"]),
    )
    ok = ref.converged  # the fixed-step iteration does not converge near singular configurations
    assert ok.mean() > 0.97, ok.mean()
    np.testing.assert_allclose(q_cmd[ok], ref.q_cmd[ok], rtol=0, atol=1e-9)
    # physics: the identified robot, given q_cmd, is where the nominal one is for q
    err = np.linalg.norm(fk_point(model, q_cmd) - fk_point(nom, q), axis=1)
    before = np.linalg.norm(fk_point(model, q) - fk_point(nom, q), axis=1)
    assert np.median(before) > 1e-3 and np.max(err[ok]) < 1e-6, (np.median(before), np.max(err[ok]))
    pred = c.predict(q)
    np.testing.assert_allclose(pred["p"], fk_point(model, q), rtol=0, atol=1e-9)
    np.testing.assert_allclose(pred["dp"], fk_point(model, q) - fk_point(nom, q), rtol=0, atol=1e-9)
    for i in range(0, 2000, 97):
        np.testing.assert_allclose(c.compensate_one(q[i]), q_cmd[i], rtol=0, atol=1e-12)
    # the same file, another robot / an edited robot file: refused
    refused(path, "built for robot", robot=load_robot("kuka-kr210-r2700"))
    edited = nom.with_vector(nom.to_vector() + np.r_[1e-4, np.zeros(nom.n_params - 1)])
    refused(path, "another description", robot=edited)


# ---------------------------------------------------------------------------
# the single-command path's q_cmd-only subgraph
# ---------------------------------------------------------------------------


def test_hot_path_subgraph_matches_onnx_extractor(params):
    """The stdlib protobuf cut keeps the nodes onnx.utils.Extractor keeps, and is a valid model."""
    from runtime.compensator import _graph_for_outputs

    for outputs in (("q_cmd", "p", "sigma", "dp"), ("q_cmd", "p")):
        blob = build_model(params, outputs=outputs)
        sub, kept, total = _graph_for_outputs(blob, ("q_cmd",))
        m = onnx.load_from_string(blob)
        ref = onnx.utils.Extractor(m).extract_model(["q"], ["q_cmd"])
        got = onnx.load_from_string(sub)
        onnx.checker.check_model(got, full_check=True)
        assert total == len(m.graph.node)
        assert sorted(n.output[0] for n in got.graph.node) == sorted(n.output[0] for n in ref.graph.node)
        assert kept == len(ref.graph.node) < total
        assert [o.name for o in got.graph.output] == ["q_cmd"]
        assert {p.key: p.value for p in got.metadata_props} == {p.key: p.value for p in m.metadata_props}


def test_hot_path_uses_the_subgraph(comp):
    # 2 MatMul + 2 Add + 1 Tanh per hidden layer, MatMul + Add out, + the final Add
    assert comp.hot_path == f"q_cmd subgraph ({3 * 2 + 2 + 1} of {len(onnx.load(comp.path).graph.node)} nodes)"


def test_hot_path_falls_back_to_the_full_graph(tmp_path, params, monkeypatch):
    import runtime.compensator as rc

    q = np.random.default_rng(12).uniform(-2, 2, (20, 6))
    ref = reference(params, q)["q_cmd"]
    # 1. a subgraph that computes something else (a bug in the cut): detected, not used
    other = build_model(model_params(seed=13), outputs=("q_cmd",))
    monkeypatch.setattr(rc, "_graph_for_outputs", lambda blob, keep: (other, 1, 2))
    c = Compensator.load(write(tmp_path, build_model(params), "a.onnx"))
    assert c.hot_path == "full graph"
    np.testing.assert_allclose([c.compensate_one(x) for x in q], ref, rtol=0, atol=1e-12)
    # 2. the cut fails
    monkeypatch.setattr(rc, "_graph_for_outputs", lambda blob, keep: (b"garbage", 1, 2))
    c = Compensator.load(write(tmp_path, build_model(params), "b.onnx"))
    assert c.hot_path == "full graph"
    np.testing.assert_allclose([c.compensate_one(x) for x in q], ref, rtol=0, atol=1e-12)


def test_hot_path_leaves_graphs_with_subgraphs_alone(tmp_path, params):
    """p through an If node (its branches read p0 from the outer scope): no cut, full graph."""
    m = onnx.load_from_string(build_model(params, outputs=("q_cmd", "p")))
    next(n for n in m.graph.node if n.output[0] == "p").output[0] = "p0"
    branch = lambda name: helper.make_graph(  # noqa: E731
        [helper.make_node("Identity", ["p0"], [f"p_{name}"])], name, [],
        [helper.make_tensor_value_info(f"p_{name}", TensorProto.DOUBLE, None)],
    )
    m.graph.node.extend([
        helper.make_node("Constant", [], ["cond"], value=numpy_helper.from_array(np.array(True))),
        helper.make_node("If", ["cond"], ["p"], then_branch=branch("then"), else_branch=branch("else")),
    ])
    onnx.checker.check_model(m, full_check=True)
    from runtime.compensator import _graph_for_outputs

    with pytest.raises(ValueError, match="subgraphs"):
        _graph_for_outputs(m.SerializeToString(), ("q_cmd",))
    c = Compensator.load(write(tmp_path, m.SerializeToString()))
    assert c.hot_path == "full graph"
    q = np.random.default_rng(14).uniform(-2, 2, (20, 6))
    ref = reference(params, q)
    np.testing.assert_allclose([c.compensate_one(x) for x in q], ref["q_cmd"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.predict(q)["p"], ref["p"], rtol=0, atol=1e-12)


def test_exported_bpnn_model(tmp_path):
    """A BPNN (6-30-15-6) from the exporter: q_cmd = q + dq(q) through the cut subgraph,
    p through the full graph; both equal the exporter's Python reference."""
    ex = pytest.importorskip("trainer.export", reason="the exporter is part of the train extra")
    pytest.importorskip("trainer.bpnn", reason="the BPNN estimator evaluates the reference")
    nom = load_robot(ROBOT)
    rng = np.random.default_rng(51)
    lo, hi = nom.limits[:, 0], nom.limits[:, 1]
    sizes = [6, 30, 15, 6]
    spec = {
        "kind": "mlp", "x_offset": 0.5 * (lo + hi), "x_scale": (hi - lo) / np.sqrt(12.0),
        "layers": [{"W": rng.normal(0, 1 / np.sqrt(a), (a, b)), "b": rng.normal(0, 0.1, b),
                    "activation": "tanh" if i < 2 else "linear"} for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))],
        "y_offset": np.zeros(6), "y_scale": np.full(6, 1e-3),
    }
    path = tmp_path / "bpnn.onnx"
    ex.export_compensator("bpnn", nominal=nom, residual_spec=spec, out=path, n_region=200, seed=4)
    c = Compensator.load(path, robot=nom)
    assert c.kind == "bpnn" and c.hot_path.startswith("q_cmd subgraph")
    q = rng.uniform(lo, hi, (3000, 6))
    ref = ex.reference_outputs("bpnn", q, nominal=nom, residual_spec=spec,
                               inverse_iter=int(c.metadata["edgecomp.inverse_iter"]))
    np.testing.assert_allclose(c.compensate(q), ref["q_cmd"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(c.predict(q)["p"], ref["p"], rtol=0, atol=1e-9)
    for i in range(0, 3000, 151):
        np.testing.assert_allclose(c.compensate_one(q[i]), ref["q_cmd"][i], rtol=0, atol=1e-9)
