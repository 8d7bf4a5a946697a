"""The runtime compensator: one ONNX file turns a nominal joint target into a command.

The runtime needs no Python maths, torch or scikit-learn: everything is in
the model file (CONTRACT, "Compensator model"). This module loads that file
with onnxruntime, checks it thoroughly once, and then runs it:

- :meth:`Compensator.compensate_one` -- the hot path of the daemon, one
  command at a time, through an I/O binding on pre-allocated buffers;
- :meth:`Compensator.compensate` -- a batch (an offline program);
- :meth:`Compensator.predict` -- the calibrated forward model ``p`` and the
  optional ``sigma`` / ``dp`` outputs.

What :meth:`Compensator.load` checks, in this order (the first failure
raises :class:`~runtime.errors.ModelError` naming the file and the problem;
a corrupt, truncated or non-ONNX file is one of those failures, never an
onnxruntime traceback):

1. the file can be read and onnxruntime accepts it as a model;
2. the graph has one input ``q`` (float64, ``[N, dof]`` with a dynamic
   ``N``) and the outputs ``q_cmd`` (float64 ``[N, dof]``) and ``p``
   (float64 ``[N, 3]``), optionally ``sigma`` (``[N, 1]``) and ``dp``
   (``[N, 3]``), all float64;
3. the metadata (``metadata_props``): ``edgecomp.format`` is a version this
   runtime reads (:data:`SUPPORTED_FORMATS`), ``edgecomp.robot``,
   ``edgecomp.robot_sha256`` and ``edgecomp.kind`` are present,
   ``edgecomp.dof`` (when present) matches the graph, ``edgecomp.metrics``
   and ``edgecomp.outputs`` parse, ``edgecomp.tracker`` (when present) is a
   rigid 4x4 transform ``T_tracker_base`` (translation in m);
4. with ``robot`` given: the model was built for that robot (same name, same
   :meth:`~runtime.robot.RobotModel.sha256` of the nominal description);
5. with ``selftest`` (the default): the self-test vectors stored in
   ``edgecomp.selftest`` are run through the session -- batch and the
   single-command path -- and every output must match within the stored
   tolerance.

The session runs on one intra-op and one inter-op thread, sequentially, with
all graph optimisations, and ignores any session configuration stored in the
model file: a model cannot change how the runtime runs it. Nothing loaded
executes code (ONNX only, no pickle, no custom-op libraries).

The command paths (:meth:`~Compensator.compensate_one` and
:meth:`~Compensator.compensate`) run a second session on the ``q_cmd``-only
subgraph of the same file (onnxruntime executes every node of a graph,
whatever outputs are fetched; for a BPNN the command needs 7 of ~50 nodes),
cut out with a few lines of protobuf wire-format reading (stdlib only) and
used only if it gives the full graph's commands on probe inputs and passes
the self-test; otherwise the full graph is used (``hot_path`` says which).
Its input and output are bound once to numpy buffers (I/O binding), which
measured ~2.5 us per call faster than ``session.run`` with a pre-allocated
input (bench/compensator.py shows both).

Threading: :meth:`compensate` and :meth:`predict` may be called from several
threads; :meth:`compensate_one` shares one set of buffers and serialises its
callers with a lock.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from pathlib import Path

import numpy as np

from .errors import InputError, MissingExtraError, ModelError

__all__ = [
    "Compensator",
    "SUPPORTED_FORMATS",
    "REQUIRED_OUTPUTS",
    "OPTIONAL_OUTPUTS",
    "parse_selftest",
]

SUPPORTED_FORMATS = (1,)
"""Values of ``edgecomp.format`` this runtime reads."""

REQUIRED_OUTPUTS = ("q_cmd", "p")
OPTIONAL_OUTPUTS = ("sigma", "dp")
_PREDICT_OUTPUTS = ("p", "sigma", "dp")
_SHA256_HEX = frozenset("0123456789abcdef")
_RIGID_TOL = 1e-6


def _ort():
    try:
        import onnxruntime
    except ImportError as e:  # pragma: no cover - the dev environment has it
        raise MissingExtraError(
            "the compensator needs onnxruntime: pip install 'edgecomp[runtime]'"
        ) from e
    return onnxruntime


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _session(blob: bytes):
    """An onnxruntime session for low latency: one thread, sequential, all optimisations."""
    ort = _ort()
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3  # errors only; problems surface as exceptions
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # enable_fallback=0: no provider retry (and no banner on stdout);
    # read_config_from_model=0: the file cannot override these options.
    return ort.InferenceSession(
        blob,
        sess_options=so,
        providers=["CPUExecutionProvider"],
        enable_fallback=0,
        read_config_from_model=0,
    )


# ---------------------------------------------------------------------------
# the q_cmd-only subgraph: a few protobuf fields, stdlib only
# ---------------------------------------------------------------------------
# ONNX field numbers (onnx.proto): ModelProto.graph = 7; GraphProto.node = 1,
# .output = 12, .value_info = 13; NodeProto.input = 1, .output = 2,
# .attribute = 5; AttributeProto.g = 6, .graphs = 11; ValueInfoProto.name = 1.


def _varint(b, i: int) -> tuple[int, int]:
    r = shift = 0
    while True:
        c = b[i]
        i += 1
        r |= (c & 0x7F) << shift
        if c < 0x80:
            return r, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _encode_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        c, n = n & 0x7F, n >> 7
        out.append(c | 0x80 if n else c)
        if not n:
            return bytes(out)


def _pb_fields(b):
    """Fields of a protobuf message: (number, wire type, payload or None, raw bytes of the field)."""
    i, n = 0, len(b)
    while i < n:
        start = i
        key, i = _varint(b, i)
        num, wt = key >> 3, key & 7
        val = None
        if wt == 0:
            _, i = _varint(b, i)
        elif wt == 1:
            i += 8
        elif wt == 5:
            i += 4
        elif wt == 2:
            ln, i = _varint(b, i)
            val = b[i : i + ln]
            i += ln
        else:
            raise ValueError(f"unsupported wire type {wt}")
        if i > n:
            raise ValueError("truncated message")
        yield num, wt, val, b[start:i]


def _pb_strings(msg, num: int) -> list[str]:
    return [bytes(v).decode("utf-8") for f, wt, v, _ in _pb_fields(msg) if f == num and wt == 2]


def _graph_for_outputs(blob: bytes, keep) -> tuple[bytes, int, int]:
    """The model with only the graph outputs ``keep`` and the nodes they need.

    Every other field is copied byte for byte (metadata, initializers, opsets).
    Refuses (ValueError) graphs with subgraphs (If / Loop / Scan), whose
    inputs are implicit. Returns ``(model bytes, nodes kept, nodes before)``.
    """
    mv = memoryview(blob)
    parts = list(_pb_fields(mv))
    gi = [k for k, (f, wt, _, _) in enumerate(parts) if f == 7 and wt == 2]
    if len(gi) != 1:
        raise ValueError("expected exactly one graph")
    gparts = list(_pb_fields(parts[gi[0]][2]))
    nodes = []  # (index in gparts, inputs, outputs)
    for k, (f, wt, val, _) in enumerate(gparts):
        if f == 1 and wt == 2:
            for af, awt, aval, _ in _pb_fields(val):
                if af == 5 and awt == 2 and any(x in (6, 11) for x, _, _, _ in _pb_fields(aval)):
                    raise ValueError("graph with subgraphs")
            nodes.append((k, _pb_strings(val, 1), _pb_strings(val, 2)))
    needed = set(keep)
    kept = set()
    for k, ins, outs in reversed(nodes):  # ONNX nodes are topologically sorted
        if needed.intersection(outs):
            kept.add(k)
            needed.update(x for x in ins if x)
    drop = {k for k, _, _ in nodes if k not in kept}
    for k, (f, wt, val, _) in enumerate(gparts):
        if f == 12 and wt == 2 and _pb_strings(val, 1) != [] and _pb_strings(val, 1)[0] not in keep:
            drop.add(k)
        elif f == 13 and wt == 2 and not needed.intersection(_pb_strings(val, 1)):
            drop.add(k)
    graph = b"".join(bytes(raw) for k, (_, _, _, raw) in enumerate(gparts) if k not in drop)
    out = bytearray()
    for k, (_, _, _, raw) in enumerate(parts):
        out += (_encode_varint((7 << 3) | 2) + _encode_varint(len(graph)) + graph) if k == gi[0] else bytes(raw)
    return bytes(out), len(kept), len(nodes)


# ---------------------------------------------------------------------------
# self-test vectors
# ---------------------------------------------------------------------------


def parse_selftest(text: str, *, dof: int, outputs, where: str = "edgecomp.selftest") -> dict:
    """Parse the ``edgecomp.selftest`` JSON of a model.

    The format::

        {"q": [[...dof values...], ...],                  # inputs [rad]
         "outputs": {"q_cmd": [[...]], "p": [[...]], ...}, # expected outputs
         "atol": {"q_cmd": 1e-12, "p": 1e-12, ...},        # or one number for all
         "rtol": 0.0}                                      # optional, default 0

    An output passes when ``|got - expected| <= atol + rtol * |expected|``
    element-wise. ``q_cmd`` must be among the expected outputs; every other
    expected output must be an output of the graph.

    Parameters
    ----------
    text : str
        The metadata value.
    dof : int
        Width of the graph's input ``q``.
    outputs : collection of str
        Names of the graph's outputs.
    where : str
        Prefix of error messages.

    Returns
    -------
    dict
        ``{"q": ndarray (m, dof), "outputs": {name: ndarray (m, k)},
        "atol": {name: float}, "rtol": float}``.

    Raises
    ------
    ValueError
        With a message saying what is wrong (the loader wraps it into a
        :class:`ModelError` naming the file).
    """
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{where} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a JSON object")
    for key in ("q", "outputs", "atol"):
        if key not in data:
            raise ValueError(f"{where} has no {key!r}")
    q = _float_matrix(data["q"], f"{where} 'q'")
    if q.shape[0] < 1 or q.shape[1] != dof:
        raise ValueError(f"{where} 'q' must have shape (m >= 1, {dof}), got {q.shape}")
    expected = data["outputs"]
    if not isinstance(expected, dict) or "q_cmd" not in expected:
        raise ValueError(f"{where} 'outputs' must be an object with at least 'q_cmd'")
    out = {}
    for name, value in expected.items():
        if name not in outputs:
            raise ValueError(f"{where} expects output {name!r}, which the graph does not have")
        a = _float_matrix(value, f"{where} output {name!r}")
        if a.shape[0] != q.shape[0]:
            raise ValueError(f"{where} output {name!r} has {a.shape[0]} rows, 'q' has {q.shape[0]}")
        out[name] = a
    atol = data["atol"]
    if isinstance(atol, dict):
        missing = [n for n in out if n not in atol]
        if missing:
            raise ValueError(f"{where} 'atol' has no tolerance for {', '.join(map(repr, missing))}")
        atol = {n: atol[n] for n in out}
    else:
        atol = {n: atol for n in out}
    rtol = data.get("rtol", 0.0)
    for name, tol in list(atol.items()) + [("rtol", rtol)]:
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not math.isfinite(tol) or tol < 0:
            raise ValueError(f"{where} tolerance {name!r} must be a finite number >= 0, got {tol!r}")
    return {"q": q, "outputs": out, "atol": {n: float(t) for n, t in atol.items()}, "rtol": float(rtol)}


def _float_matrix(value, where: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a list of rows of numbers") from None
    if a.ndim != 2:
        raise ValueError(f"{where} must be a list of rows of numbers (2-D), got {a.ndim}-D")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where} has non-finite values")
    return a


# ---------------------------------------------------------------------------
# the compensator
# ---------------------------------------------------------------------------


class Compensator:
    """A loaded, checked compensator model. Create with :meth:`load`.

    Attributes
    ----------
    path : Path
        The model file.
    dof : int
        Number of joints.
    kind : str
        ``edgecomp.kind`` (``geometric``, ``gpr``, ``elm``, ``bpnn``, ...).
    robot_name, robot_sha256 : str
        The robot the model was built for.
    metadata : dict of str to str
        All ``metadata_props`` of the file, as stored.
    metrics : dict
        ``edgecomp.metrics`` (empty when absent).
    created : str or None
        ``edgecomp.created``.
    n_iter : int or None
        ``edgecomp.n_iter`` (Jacobian steps unrolled in the graph).
    outputs : tuple of str
        The graph's outputs, in graph order.
    T_tracker_base : ndarray, shape (4, 4) or None
        ``edgecomp.tracker``: the robot base in the tracker frame
        (``p_tracker = T_tracker_base @ p_base``, m), read-only.
    file_sha256 : str
        SHA-256 of the file's bytes (for logs).
    selftest_max_error : dict of str to float or None
        Largest absolute deviation per output in the load-time self-test
        (None when the self-test was not run).
    hot_path : str
        What :meth:`compensate_one` runs: ``"q_cmd subgraph (k of n nodes)"``
        or ``"full graph"``.
    """

    def __init__(self, *_, **__):
        raise TypeError("use Compensator.load(path)")

    # -- loading -------------------------------------------------------------
    @classmethod
    def load(cls, path, *, robot=None, selftest: bool = True) -> "Compensator":
        """Load and check a compensator model file.

        Parameters
        ----------
        path : str or Path
            The ``.onnx`` file.
        robot : RobotModel or None
            The configured robot; the model must have been built for it
            (name and nominal-description hash).
        selftest : bool
            Run the stored self-test vectors (default). Only tools that
            inspect a broken model should turn this off.

        Returns
        -------
        Compensator

        Raises
        ------
        ModelError
            The file cannot be used; the message names it and says why.
        MissingExtraError
            onnxruntime is not installed.
        """
        path = Path(path)
        try:
            blob = path.read_bytes()
        except OSError as e:
            raise ModelError(f"{path}: cannot read the model: {e.strerror or e}") from None
        self = object.__new__(cls)
        self.path = path
        self.file_sha256 = hashlib.sha256(blob).hexdigest()
        self._lock = threading.Lock()
        try:
            self._open(blob)
            self._check_graph()
            self._check_metadata()
            if robot is not None:
                self._check_robot(robot)
            self._bind(blob)
            if selftest:
                self._run_selftest()
            else:
                self.selftest_max_error = None
                self._warm_up()
        except _Refused as e:
            raise ModelError(f"{path}: {e}") from None
        return self

    def _open(self, blob: bytes) -> None:
        if not blob:
            raise _Refused("empty file, not an ONNX model")
        try:
            self._sess = _session(blob)
            meta = self._sess.get_modelmeta()
            self.metadata = dict(meta.custom_metadata_map)
            self._inputs = self._sess.get_inputs()
            self._outputs = self._sess.get_outputs()
        except MemoryError:
            raise _Refused("not a usable ONNX model (out of memory while loading it)") from None
        except MissingExtraError:
            raise
        except Exception as e:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
            raise _Refused(f"not a usable ONNX model (corrupt, truncated or not ONNX): {_ort_reason(e)}") from None

    def _check_graph(self) -> None:
        ins = self._inputs
        if len(ins) != 1 or ins[0].name != "q":
            names = ", ".join(repr(i.name) for i in ins) or "none"
            raise _Refused(f"the graph must have exactly one input 'q', it has {names}")
        q = ins[0]
        if q.type != "tensor(double)":
            raise _Refused(f"input 'q' must be float64 (tensor(double)), it is {q.type}")
        shape = list(q.shape)
        if len(shape) != 2:
            raise _Refused(f"input 'q' must have shape [N, dof], it has {shape}")
        if not isinstance(shape[1], int) or shape[1] < 1:
            raise _Refused(f"input 'q' must have a fixed number of joints [N, dof], it has {shape}")
        if isinstance(shape[0], int):
            raise _Refused(f"input 'q' must have a dynamic batch dimension [N, {shape[1]}], it has {shape}")
        self.dof = dof = shape[1]
        outs = {o.name: o for o in self._outputs}
        missing = [n for n in REQUIRED_OUTPUTS if n not in outs]
        if missing:
            have = ", ".join(repr(o.name) for o in self._outputs) or "none"
            raise _Refused(f"the graph has no output {', '.join(map(repr, missing))} (outputs: {have})")
        widths = {"q_cmd": dof, "p": 3, "sigma": 1, "dp": 3}
        for name, width in widths.items():
            if name not in outs:
                continue
            o = outs[name]
            if o.type != "tensor(double)":
                raise _Refused(f"output {name!r} must be float64 (tensor(double)), it is {o.type}")
            s = list(o.shape or [])
            # a declared shape must not contradict [N, width]; undeclared (None)
            # dimensions are checked on the self-test's actual outputs
            if s and (len(s) != 2 or (isinstance(s[1], int) and s[1] != width)):
                raise _Refused(f"output {name!r} must have shape [N, {width}], it has {s}")
        self.outputs = tuple(o.name for o in self._outputs)
        self._widths = {n: w for n, w in widths.items() if n in outs}

    def _check_metadata(self) -> None:
        m = self.metadata
        fmt = m.get("edgecomp.format")
        if fmt is None:
            raise _Refused("no 'edgecomp.format' in the metadata: not an edgecomp compensator model")
        try:
            fmt_i = int(fmt.strip())
        except ValueError:
            raise _Refused(f"metadata 'edgecomp.format' must be an integer, got {fmt!r}") from None
        if fmt_i not in SUPPORTED_FORMATS:
            raise _Refused(
                f"model format {fmt_i} is not supported by this runtime (it reads format "
                f"{', '.join(map(str, SUPPORTED_FORMATS))}); use a matching edgecomp version"
            )
        self.format = fmt_i
        for key in ("edgecomp.robot", "edgecomp.robot_sha256", "edgecomp.kind"):
            if not m.get(key, "").strip():
                raise _Refused(f"no {key!r} in the metadata")
        self.robot_name = m["edgecomp.robot"].strip()
        self.robot_sha256 = m["edgecomp.robot_sha256"].strip().lower()
        if len(self.robot_sha256) != 64 or not set(self.robot_sha256) <= _SHA256_HEX:
            raise _Refused(f"metadata 'edgecomp.robot_sha256' is not a SHA-256 hex digest: {m['edgecomp.robot_sha256']!r}")
        self.kind = m["edgecomp.kind"].strip()
        if "edgecomp.dof" in m:
            dof = _meta_int(m, "edgecomp.dof", minimum=1)
            if dof != self.dof:
                raise _Refused(f"metadata 'edgecomp.dof' is {dof} but input 'q' has {self.dof} columns")
        self.n_iter = _meta_int(m, "edgecomp.n_iter", minimum=0) if "edgecomp.n_iter" in m else None
        self.created = m.get("edgecomp.created")
        self.metrics = {}
        if "edgecomp.metrics" in m:
            metrics = _meta_json(m, "edgecomp.metrics")
            if not isinstance(metrics, dict):
                raise _Refused("metadata 'edgecomp.metrics' must be a JSON object")
            self.metrics = metrics
        if "edgecomp.outputs" in m:
            listed = _meta_json(m, "edgecomp.outputs")
            if not isinstance(listed, list) or not all(isinstance(s, str) for s in listed):
                raise _Refused("metadata 'edgecomp.outputs' must be a JSON list of output names")
            if sorted(listed) != sorted(self.outputs):
                raise _Refused(
                    f"metadata 'edgecomp.outputs' lists {listed} but the graph's outputs are {list(self.outputs)}"
                )
        self.T_tracker_base = None
        if m.get("edgecomp.tracker", "").strip():
            T = _meta_json(m, "edgecomp.tracker")
            try:
                T = np.array(T, dtype=np.float64)
            except (TypeError, ValueError):
                raise _Refused("metadata 'edgecomp.tracker' must be a 4x4 matrix of numbers") from None
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise _Refused(f"metadata 'edgecomp.tracker' must be a finite 4x4 matrix, got shape {T.shape}")
            R = T[:3, :3]
            if (
                not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], rtol=0, atol=_RIGID_TOL)
                or not np.allclose(R.T @ R, np.eye(3), rtol=0, atol=_RIGID_TOL)
                or np.linalg.det(R) < 0
            ):
                raise _Refused("metadata 'edgecomp.tracker' is not a rigid transform (rotation + translation)")
            self.T_tracker_base = _readonly(T)

    def _check_robot(self, robot) -> None:
        if robot.name != self.robot_name:
            raise _Refused(
                f"the model was built for robot {self.robot_name!r}, but the configured robot is {robot.name!r}"
            )
        if robot.dof != self.dof:  # pragma: no cover - the same name with another dof is also another hash
            raise _Refused(f"the model has {self.dof} joints, robot {robot.name!r} has {robot.dof}")
        sha = robot.sha256()
        if sha != self.robot_sha256:
            raise _Refused(
                f"the model was built for another description of robot {robot.name!r} "
                f"(robot sha256 {self.robot_sha256[:12]}... in the model, {sha[:12]}... configured); "
                "retrain it for this robot file"
            )

    def _bind(self, blob: bytes) -> None:
        """The single-command path: a q_cmd-only session, I/O bound to numpy buffers."""
        ort = _ort()
        dof = self.dof
        self._q1 = np.zeros((1, dof))
        self._qcmd1 = np.zeros((1, dof))
        self._q1v, self._qcmd1v = self._q1[0], self._qcmd1[0]  # (dof,) views, made once
        # OrtValues over the numpy buffers (no copy); kept alive with them
        self._ov = (ort.OrtValue.ortvalue_from_numpy(self._q1), ort.OrtValue.ortvalue_from_numpy(self._qcmd1))
        self._predict_names = [n for n in _PREDICT_OUTPUTS if n in self._widths]
        self._hot, self.hot_path = self._sess, "full graph"
        if len(self.outputs) > 1:
            # onnxruntime runs every node of a graph whatever outputs are fetched; the
            # command alone needs a fraction of them for some kinds (BPNN: the joint map,
            # not the inverse in p). Any doubt about the subgraph: keep the full graph.
            try:
                sub, kept, total = _graph_for_outputs(blob, ("q_cmd",))
                hot = _session(sub)
                if [i.name for i in hot.get_inputs()] == ["q"] and [o.name for o in hot.get_outputs()] == ["q_cmd"]:
                    self._hot, self.hot_path = hot, f"q_cmd subgraph ({kept} of {total} nodes)"
            except Exception:  # noqa: BLE001 - an optimisation only
                pass
        self._io = self._make_binding(self._hot)
        if self._hot is not self._sess:
            # the subgraph must give the full graph's commands, exactly
            rng = np.random.default_rng(0)
            probe = np.vstack([np.zeros((1, dof)), rng.uniform(-1.0, 1.0, (3, dof))])
            (full,) = self._run(["q_cmd"], probe)
            try:
                sub_one = np.array([self._one(r) for r in probe])
                (sub_batch,) = self._run(["q_cmd"], probe, self._hot)
            except _Refused:
                sub_one = sub_batch = np.full_like(full, np.nan)
            ok = np.isfinite(full)
            same = all(
                a.shape == full.shape
                and np.array_equal(ok, np.isfinite(a))
                and np.allclose(a[ok], full[ok], rtol=1e-13, atol=1e-15)
                for a in (sub_one, sub_batch)
            )
            if not same:
                self._use_full_graph()

    def _use_full_graph(self) -> None:
        self._hot, self.hot_path = self._sess, "full graph"
        self._io = self._make_binding(self._sess)

    def _make_binding(self, sess):
        io = sess.io_binding()
        io.bind_ortvalue_input("q", self._ov[0])
        io.bind_ortvalue_output("q_cmd", self._ov[1])
        return io

    def _run_selftest(self) -> None:
        if not self.metadata.get("edgecomp.selftest", "").strip():
            raise _Refused("no 'edgecomp.selftest' in the metadata: the model cannot be checked")
        try:
            st = parse_selftest(self.metadata["edgecomp.selftest"], dof=self.dof, outputs=self.outputs)
        except ValueError as e:
            raise _Refused(str(e)) from None
        q = st["q"]
        names = list(dict.fromkeys(list(self._widths) + list(st["outputs"])))
        got = dict(zip(names, self._run(names, q)))
        for name, w in self._widths.items():
            if got[name].shape != (q.shape[0], w):
                raise _Refused(
                    f"self-test failed: output {name!r} has shape {got[name].shape} for {q.shape[0]} inputs, "
                    f"expected ({q.shape[0]}, {w})"
                )
        errors = {}
        for name, exp in st["outputs"].items():
            g = got[name]
            if g.shape != exp.shape:
                raise _Refused(f"self-test failed: output {name!r} has shape {g.shape}, the self-test expects {exp.shape}")
            dev = np.abs(g - exp)
            errors[name] = float(np.max(dev)) if np.all(np.isfinite(g)) else math.inf
            bad = ~(dev <= st["atol"][name] + st["rtol"] * np.abs(exp))
            if bad.any():
                r, c = np.argwhere(bad)[0]
                raise _Refused(
                    f"self-test failed: output {name!r} row {r} column {c} is {float(g[r, c])!r}, expected "
                    f"{float(exp[r, c])!r} (tolerance {st['atol'][name]:g}); {int(bad.sum())} value(s) out of tolerance: "
                    "the file is corrupt or was exported wrongly"
                )
        # the command paths (batch and single on the q_cmd subgraph) must give the same commands
        exp = st["outputs"]["q_cmd"]
        if self._hot is not self._sess:
            (hot,) = self._run(["q_cmd"], q, self._hot)
            if hot.shape != exp.shape or not np.all(np.abs(hot - exp) <= st["atol"]["q_cmd"] + st["rtol"] * np.abs(exp)):
                self._use_full_graph()  # the cut is at fault, not the file
        for r in range(q.shape[0]):
            one = self._one(q[r])
            exp = st["outputs"]["q_cmd"][r]
            if not np.all(np.abs(one - exp) <= st["atol"]["q_cmd"] + st["rtol"] * np.abs(exp)):
                raise _Refused(f"self-test failed: single-command path gives {one.tolist()} for row {r}, expected {exp.tolist()}")
        self.selftest_max_error = errors

    def _warm_up(self) -> None:
        q = np.zeros((2, self.dof))
        outs = self._run(list(self.outputs), q)
        for name, a in zip(self.outputs, outs):
            w = self._widths.get(name)
            if w is not None and a.shape != (2, w):
                raise _Refused(f"output {name!r} has shape {a.shape} for 2 inputs, expected (2, {w})")
        self._one(q[0])

    # -- running -------------------------------------------------------------
    def _run(self, names, q: np.ndarray, sess=None) -> list:
        try:
            return (self._sess if sess is None else sess).run(names, {"q": q})
        except Exception as e:
            raise _Refused(f"onnxruntime failed to run the model: {_ort_reason(e)}") from None

    def _one(self, q: np.ndarray) -> np.ndarray:
        with self._lock:
            self._q1[0] = q
            try:
                self._hot.run_with_iobinding(self._io)
            except Exception as e:
                raise _Refused(f"onnxruntime failed to run the model: {_ort_reason(e)}") from None
            return self._qcmd1[0].copy()

    def _fail(self, e: "_Refused") -> ModelError:
        return ModelError(f"{self.path}: {e}")

    def _check_batch(self, q, name: str = "q") -> np.ndarray:
        try:
            q = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be an array of numbers, shape (n, {self.dof})") from None
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise InputError(f"{name} must have shape (n, {self.dof}) [rad] for this model, got {q.shape}")
        finite = np.isfinite(q)
        if not finite.all():
            r, c = np.argwhere(~finite)[0]
            raise InputError(f"{name} row {r}, joint {c + 1}: {q[r, c]!r} is not a finite angle")
        return np.ascontiguousarray(q)

    def compensate(self, q) -> np.ndarray:
        """Joint commands for a batch of nominal targets.

        Parameters
        ----------
        q : array_like, shape (n, dof)
            Nominal joint targets [rad] (the offline program's joints).

        Returns
        -------
        q_cmd : ndarray, shape (n, dof)
            Joint commands [rad] that put the robot where the nominal model
            would have put it for ``q``.

        Raises
        ------
        InputError
            Wrong shape or non-finite input.
        ModelError
            The model produced a non-finite command (reported with the row).
        """
        q = self._check_batch(q)
        if q.shape[0] == 0:
            return np.zeros((0, self.dof))
        try:
            (out,) = self._run(["q_cmd"], q, self._hot)  # the q_cmd-only graph when there is one
        except _Refused as e:
            raise self._fail(e) from None
        _check_finite_out(self, "q_cmd", out)
        return out

    def compensate_one(self, q, out: np.ndarray | None = None) -> np.ndarray:
        """The joint command for one nominal target (the daemon's hot path).

        Runs the ``q_cmd`` subgraph (see ``hot_path``) through an I/O binding
        on buffers allocated at load; per call it allocates only the
        returned copy (none with ``out``) and two short-lived lists for the
        finiteness checks.

        Parameters
        ----------
        q : array_like, shape (dof,)
            Nominal joint target [rad].
        out : ndarray, shape (dof,), float64, optional
            Where to write the command instead of a new array.

        Returns
        -------
        q_cmd : ndarray, shape (dof,)
            Joint command [rad] (``out`` when given).

        Raises
        ------
        InputError
            Wrong shape or non-finite input.
        ModelError
            The model produced a non-finite command.
        """
        if type(q) is not np.ndarray or q.dtype != np.float64:
            try:
                q = np.asarray(q, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(f"q must be {self.dof} numbers [rad]") from None
        if q.shape != (self.dof,):
            raise InputError(f"q must have shape ({self.dof},) [rad] for this model, got {q.shape}")
        with self._lock:
            buf = self._q1v
            buf[...] = q
            # sum of Python floats: NaN / inf propagate; ~5x cheaper than np.isfinite on 6 values
            if not math.isfinite(sum(buf.tolist())):
                bad = [i + 1 for i in np.flatnonzero(~np.isfinite(buf))]
                raise InputError(
                    f"q joint {', '.join(map(str, bad))}: not a finite angle" if bad else "q: angles out of range"
                )
            try:
                self._hot.run_with_iobinding(self._io)
            except Exception as e:
                raise ModelError(f"{self.path}: onnxruntime failed to run the model: {_ort_reason(e)}") from None
            res = self._qcmd1v
            if not math.isfinite(sum(res.tolist())):
                raise ModelError(f"{self.path}: the model produced a non-finite command {res.tolist()} for q={buf.tolist()}")
            if out is None:
                return res.copy()
            out[...] = res
            return out

    def predict(self, q) -> dict:
        """The calibrated forward model (and the optional outputs) at ``q``.

        Parameters
        ----------
        q : array_like, shape (n, dof)
            Joint angles [rad], the command given to the robot.

        Returns
        -------
        dict of str to ndarray
            ``"p"``: shape (n, 3), position the robot reaches [m, robot base
            frame]; ``"sigma"``: shape (n, 1), predicted std of the position
            error [m], when the model has it; ``"dp"``: shape (n, 3),
            predicted position error of the uncorrected target [m], when the
            model has it.

        Raises
        ------
        InputError
            Wrong shape or non-finite input.
        """
        q = self._check_batch(q)
        names = self._predict_names
        if q.shape[0] == 0:
            return {n: np.zeros((0, self._widths[n])) for n in names}
        try:
            outs = self._run(names, q)
        except _Refused as e:
            raise self._fail(e) from None
        res = dict(zip(names, outs))
        for n, a in res.items():
            _check_finite_out(self, n, a)
        return res

    @property
    def has_sigma(self) -> bool:
        return "sigma" in self._widths

    @property
    def has_dp(self) -> bool:
        return "dp" in self._widths

    def __repr__(self) -> str:
        return (
            f"Compensator({str(self.path)!r}, kind={self.kind!r}, robot={self.robot_name!r}, "
            f"dof={self.dof}, outputs={list(self.outputs)})"
        )


class _Refused(Exception):
    """Internal: why a model is refused (the loader adds the file name)."""


def _check_finite_out(comp: Compensator, name: str, a: np.ndarray) -> None:
    ok = np.isfinite(a)
    if not ok.all():
        r = int(np.argwhere(~ok)[0][0])
        e = ModelError(f"{comp.path}: the model produced a non-finite {name!r} for row {r}")
        e.row = r  # index in the batch, for callers that know where the rows came from
        raise e


def _meta_int(m: dict, key: str, *, minimum: int) -> int:
    try:
        v = int(m[key].strip())
    except ValueError:
        raise _Refused(f"metadata {key!r} must be an integer, got {m[key]!r}") from None
    if v < minimum:
        raise _Refused(f"metadata {key!r} must be >= {minimum}, got {v}")
    return v


def _meta_json(m: dict, key: str):
    try:
        return json.loads(m[key])
    except json.JSONDecodeError as e:
        raise _Refused(f"metadata {key!r} is not valid JSON: {e}") from None


def _ort_reason(e: Exception) -> str:
    """onnxruntime's message without its C++ source locations, on one line."""
    msg = " ".join(str(e).split()) or type(e).__name__
    if len(msg) > 300:
        msg = msg[:297] + "..."
    return msg
