"""IMU on the tool: TCP position estimate, deviation monitor and opt-in drift trim.

The imu paper (imu-tcp-position-ann) estimates the TCP position from the 19
outputs of a cheap IMU (BNO055 class) on the tool with an MLP. This module is
the edge side of it (numpy and the standard library; onnxruntime only to
load an ONNX estimator):

- :data:`FEATURE_NAMES`: the 19 features, their order and SI units (shared
  with ``trainer/imu_sim.py``, ``trainer/imu.py`` and the CAN frames of
  ``drivers/imu_frames.py``);
- :func:`predict_mlp_spec`: the pure-numpy forward pass of an ``"mlp"`` spec
  (the interfaces note), batched;
- :class:`ImuEstimator`: a pre-allocated ring of the last feature frames and
  the estimate of the TCP position at the newest frame (hot path, no
  allocation), from an estimator JSON file (``trainer.imu.train_imu``) or an
  ONNX file;
- :class:`ImuMonitor`: deviation between the estimated TCP and the TCP the
  compensated command should reach; flag and counter over a threshold;
- :class:`DriftTrim`: an opt-in, slow, bounded, rate-limited Cartesian trim
  of the joint commands against slow drift, frozen (and decaying) on IMU
  dropout, stuck sensor, non-finite features or an implausible estimate.

Units: inside, SI (rad, rad/s, m/s^2, T, m, s); temperature in deg C.

Feature vector (one IMU frame), index: name [unit]
-------------------------------------------------
0-2 ``ori_x, ori_y, ori_z`` [rad]: fused orientation of the IMU in the Earth
frame (x magnetic north, y west, z up) as intrinsic ZYX Euler angles,
``R = Rz(ori_z) Ry(ori_y) Rx(ori_x)``: roll, pitch, heading (heading in
[0, 2 pi), as the BNO055 reports it). 3-5 ``gyr_*`` [rad/s]: angular
velocity, IMU frame. 6-8 ``acc_*`` [m/s^2]: accelerometer (specific force,
``+g`` up at rest), IMU frame. 9-11 ``mag_*`` [T]: magnetic field, IMU frame.
12-14 ``lin_*`` [m/s^2]: linear acceleration (``acc - grv``). 15-17
``grv_*`` [m/s^2]: gravity vector of the fusion, IMU frame. 18 ``temp``
[deg C]: sensor temperature.

Estimator window
----------------
The MLP sees ``window`` frames ``stride`` frames apart, the newest last:
``x = [f(k - (W-1) s), ..., f(k - s), f(k)]`` (``W * 19`` numbers) and
estimates the TCP position at frame ``k``.
"""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .errors import InputError, ModelError
from .kinematics import check_q, tool_pose_and_jacobian
from .robot import RobotModel

__all__ = [
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "FEATURE_GROUPS",
    "N_FEATURES",
    "ESTIMATOR_FORMAT",
    "predict_mlp_spec",
    "check_mlp_spec",
    "spec_from_json",
    "spec_to_json",
    "window_matrix",
    "ImuEstimator",
    "load_estimator",
    "ImuMonitor",
    "DriftTrimConfig",
    "DriftTrim",
    "TrimState",
    "TrimFault",
]

FEATURE_GROUPS = (
    ("ori", "rad"),
    ("gyr", "rad/s"),
    ("acc", "m/s^2"),
    ("mag", "T"),
    ("lin", "m/s^2"),
    ("grv", "m/s^2"),
)
FEATURE_NAMES: tuple[str, ...] = tuple(f"{g}_{a}" for g, _ in FEATURE_GROUPS for a in "xyz") + ("temp",)
FEATURE_UNITS: tuple[str, ...] = tuple(u for _, u in FEATURE_GROUPS for _ in range(3)) + ("degC",)
N_FEATURES = len(FEATURE_NAMES)  # 19

ESTIMATOR_FORMAT = "edgecomp-imu-estimator"
_ESTIMATOR_VERSION = 1
_ACTIVATIONS = ("tanh", "relu", "sigmoid", "linear")


# ---------------------------------------------------------------------------
# the "mlp" spec
# ---------------------------------------------------------------------------


def check_mlp_spec(spec, *, where: str = "spec") -> dict:
    """Validate an ``"mlp"`` spec and return it with float64 arrays.

    Keys (interfaces note): ``kind == "mlp"``, ``x_offset``, ``x_scale``
    (n_in,), ``layers`` (list of ``{"W": (in, out), "b": (out,),
    "activation"}``), ``y_offset``, ``y_scale`` (n_out,).
    ``x_s = (x - x_offset) / x_scale``; ``y = y_s * y_scale + y_offset``.

    Raises
    ------
    ModelError
        A missing key, a wrong shape, a non-finite number, a zero scale or an
        unknown activation; the message names the key.
    """
    if not isinstance(spec, dict):
        raise ModelError(f"{where}: expected a dict, got {type(spec).__name__}")
    if spec.get("kind") != "mlp":
        raise ModelError(f"{where}: key 'kind': expected 'mlp', got {spec.get('kind')!r}")

    def arr(key, value, ndim):
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ModelError(f"{where}: key '{key}': not a numeric array") from None
        if a.ndim != ndim:
            raise ModelError(f"{where}: key '{key}': expected {ndim} dimension(s), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ModelError(f"{where}: key '{key}': not finite")
        return a

    out = {"kind": "mlp"}
    for key in ("x_offset", "x_scale", "y_offset", "y_scale"):
        if key not in spec:
            raise ModelError(f"{where}: key '{key}' is missing")
        out[key] = arr(key, spec[key], 1)
    for key in ("x_scale", "y_scale"):
        if np.any(out[key] == 0):
            raise ModelError(f"{where}: key '{key}': a scale is zero")
    if out["x_offset"].shape != out["x_scale"].shape or out["y_offset"].shape != out["y_scale"].shape:
        raise ModelError(f"{where}: offsets and scales must have the same shapes")
    layers = spec.get("layers")
    if not isinstance(layers, (list, tuple)) or not layers:
        raise ModelError(f"{where}: key 'layers': expected a non-empty list")
    n_in = out["x_offset"].shape[0]
    checked = []
    for i, layer in enumerate(layers):
        k = f"layers[{i}]"
        if not isinstance(layer, dict):
            raise ModelError(f"{where}: key '{k}': expected a dict")
        act = layer.get("activation")
        if act not in _ACTIVATIONS:
            raise ModelError(f"{where}: key '{k}.activation': expected one of {_ACTIVATIONS}, got {act!r}")
        W = arr(f"{k}.W", layer.get("W"), 2)
        b = arr(f"{k}.b", layer.get("b"), 1)
        if W.shape[0] != n_in or b.shape != (W.shape[1],):
            raise ModelError(f"{where}: key '{k}': W {W.shape} / b {b.shape} do not follow an input of width {n_in}")
        n_in = W.shape[1]
        checked.append({"W": W, "b": b, "activation": act})
    if n_in != out["y_offset"].shape[0]:
        raise ModelError(f"{where}: the last layer has {n_in} outputs, y_offset {out['y_offset'].shape[0]}")
    out["layers"] = checked
    return out


def _activate(h: np.ndarray, act: str) -> np.ndarray:
    if act == "tanh":
        np.tanh(h, out=h)
    elif act == "relu":
        np.maximum(h, 0.0, out=h)
    elif act == "sigmoid":
        # 1 / (1 + exp(-h)), written so that it never overflows
        np.negative(h, out=h)
        np.clip(h, -700.0, 700.0, out=h)
        np.exp(h, out=h)
        h += 1.0
        np.reciprocal(h, out=h)
    return h


def predict_mlp_spec(spec: dict, x) -> np.ndarray:
    """Forward pass of an ``"mlp"`` spec, pure numpy, float64.

    Parameters
    ----------
    spec : dict
        An ``"mlp"`` spec (checked with :func:`check_mlp_spec`).
    x : array_like, shape (n, n_in)
        Unscaled inputs.

    Returns
    -------
    y : ndarray, shape (n, n_out)
    """
    s = check_mlp_spec(spec)
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != s["x_offset"].shape[0]:
        raise InputError(f"x: expected shape (n, {s['x_offset'].shape[0]}), got {x.shape}")
    h = (x - s["x_offset"]) / s["x_scale"]
    for layer in s["layers"]:
        h = _activate(h @ layer["W"] + layer["b"], layer["activation"])
    return h * s["y_scale"] + s["y_offset"]


def spec_to_json(spec: dict) -> dict:
    """An ``"mlp"`` spec with plain lists (JSON-serialisable)."""
    s = check_mlp_spec(spec)
    return {
        "kind": "mlp",
        **{k: s[k].tolist() for k in ("x_offset", "x_scale", "y_offset", "y_scale")},
        "layers": [{"W": L["W"].tolist(), "b": L["b"].tolist(), "activation": L["activation"]} for L in s["layers"]],
    }


def spec_from_json(obj: dict, *, where: str = "spec") -> dict:
    """The inverse of :func:`spec_to_json` (checked, float64 arrays)."""
    return check_mlp_spec(obj, where=where)


def window_matrix(features, *, window: int, stride: int) -> np.ndarray:
    """Stack feature windows: row ``k`` holds frames ``k - (W-1) s, ..., k`` (newest last).

    Parameters
    ----------
    features : ndarray, shape (n, f)
        Time-ordered frames.
    window, stride : int

    Returns
    -------
    X : ndarray, shape (n - (W-1) s, W f)
        Row ``j`` belongs to frame ``j + (W-1) s``. Same dtype as ``features``.
    """
    F = np.asarray(features)
    span = (window - 1) * stride
    n = F.shape[0] - span
    if n <= 0:
        return np.zeros((0, window * F.shape[1]), dtype=F.dtype)
    return np.concatenate([F[j * stride : j * stride + n] for j in range(window)], axis=1)


# ---------------------------------------------------------------------------
# the estimator (hot path)
# ---------------------------------------------------------------------------


class _SpecForward:
    """Allocation-free single-sample forward pass of a checked spec."""

    def __init__(self, spec: dict):
        self.x_offset = spec["x_offset"].copy()
        self.inv_x_scale = 1.0 / spec["x_scale"]
        self.y_offset = spec["y_offset"].copy()
        self.y_scale = spec["y_scale"].copy()
        self.layers = [(L["W"].copy(), L["b"].copy(), L["activation"]) for L in spec["layers"]]
        self.bufs = [np.empty(W.shape[1]) for W, _, _ in self.layers]
        self.xs = np.empty(self.x_offset.shape[0])

    def __call__(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        np.subtract(x, self.x_offset, out=self.xs)
        np.multiply(self.xs, self.inv_x_scale, out=self.xs)
        h = self.xs
        for (W, b, act), buf in zip(self.layers, self.bufs):
            np.dot(h, W, out=buf)
            buf += b
            _activate(buf, act)
            h = buf
        np.multiply(h, self.y_scale, out=out)
        out += self.y_offset
        return out


class _OnnxForward:
    """Single-sample forward pass through onnxruntime (input ``[1, W*19]`` float64)."""

    def __init__(self, path: Path):
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - onnxruntime is a core dependency
            raise ModelError(f"{path}: onnxruntime is not installed ({e})") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        try:
            self.sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelError(f"{path}: not a loadable ONNX model ({e})") from None
        inputs = self.sess.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"{path}: expected one input, got {len(inputs)}")
        self.in_name = inputs[0].name
        outs = [o.name for o in self.sess.get_outputs()]
        self.out_name = "p" if "p" in outs else outs[0]
        shape = inputs[0].shape
        self.n_in = shape[-1] if len(shape) == 2 and isinstance(shape[-1], int) else None
        self._ort = ort
        self.x = None
        self.y = np.empty((1, 3))
        self.io = None

    def _bind(self, n_in: int) -> None:
        # OrtValues over the numpy buffers (no copy per frame): I/O binding
        self.x = np.zeros((1, n_in))
        self._ov = (self._ort.OrtValue.ortvalue_from_numpy(self.x), self._ort.OrtValue.ortvalue_from_numpy(self.y))
        self.io = self.sess.io_binding()
        self.io.bind_ortvalue_input(self.in_name, self._ov[0])
        self.io.bind_ortvalue_output(self.out_name, self._ov[1])

    def __call__(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        if self.x is None or self.x.shape[1] != x.shape[0]:
            self._bind(x.shape[0])
        self.x[0] = x
        self.sess.run_with_iobinding(self.io)
        out[:] = self.y[0]
        return out


class ImuEstimator:
    """TCP position from a window of IMU frames (pre-allocated ring, no allocation per frame).

    Parameters
    ----------
    spec : dict
        ``"mlp"`` spec with ``window * 19`` inputs and 3 outputs (TCP
        position [m], robot base frame).
    window, stride : int
        Frames in the window and frames between them (``imu`` metadata of
        the estimator file).
    meta : dict, optional
        The rest of the estimator metadata (robot, rate, metrics).
    forward : callable, optional
        ``forward(x (W*19,), out (3,))``: replaces the spec's numpy pass
        (used for ONNX files).

    Notes
    -----
    :meth:`push` validates nothing but the shape (the :class:`DriftTrim`
    checks features); a frame with non-finite numbers should be followed by
    :meth:`reset`, which the trim does.
    """

    def __init__(self, spec: dict | None, *, window: int, stride: int = 1, meta: dict | None = None, forward=None):
        window, stride = int(window), int(stride)
        if window < 1 or stride < 1:
            raise ModelError(f"window and stride must be >= 1, got {window}, {stride}")
        n_in = window * N_FEATURES
        if spec is None:
            if forward is None:
                raise ModelError("an estimator needs a spec or a forward function")
            n_model = getattr(forward, "n_in", None)
            if n_model is not None and n_model != n_in:
                raise ModelError(f"model has {n_model} inputs; a window of {window} frames needs {n_in}")
            self.spec = None
        else:
            self.spec = check_mlp_spec(spec)
            if self.spec["x_offset"].shape[0] != n_in:
                raise ModelError(
                    f"spec has {self.spec['x_offset'].shape[0]} inputs; a window of {window} frames of "
                    f"{N_FEATURES} features needs {n_in}"
                )
            if self.spec["y_offset"].shape[0] != 3:
                raise ModelError(f"spec has {self.spec['y_offset'].shape[0]} outputs; the TCP position needs 3")
        self.window = window
        self.stride = stride
        self.span = (window - 1) * stride + 1
        self.meta = dict(meta or {})
        self._forward = forward if forward is not None else _SpecForward(self.spec)
        self._ring = np.zeros((2 * self.span, N_FEATURES))  # each frame stored twice: windows are contiguous
        self._x = np.empty(n_in)
        self._xv = self._x.reshape(window, N_FEATURES)
        self._p = np.empty(3)
        self._k = 0  # frames pushed since reset
        self._t_s = math.nan

    # -- construction -----------------------------------------------------------
    @classmethod
    def from_file(cls, path) -> "ImuEstimator":
        """Load an estimator JSON (``trainer.imu.train_imu``) or ONNX file.

        An ONNX file carries the window in its ``metadata_props``
        (``edgecomp.imu``: JSON with ``window``, ``stride``) and its ``mlp``
        spec is not needed: the graph is evaluated by onnxruntime.

        Raises
        ------
        ModelError
            Unreadable, not an estimator, wrong shapes (message names the file).
        """
        return load_estimator(path)

    # -- streaming ----------------------------------------------------------------
    def reset(self) -> None:
        """Forget every frame (after a gap or a bad frame)."""
        self._k = 0
        self._t_s = math.nan

    @property
    def ready(self) -> bool:
        """True when the window is full."""
        return self._k >= self.span

    @property
    def frames(self) -> int:
        """Frames pushed since the last reset."""
        return self._k

    def push(self, features, t_s: float = math.nan) -> None:
        """Append one frame, shape (19,), SI units (see module docstring)."""
        i = self._k % self.span
        self._ring[i] = features
        self._ring[i + self.span] = features
        self._k += 1
        self._t_s = t_s

    def estimate(self, out: np.ndarray | None = None) -> np.ndarray | None:
        """TCP position at the newest frame [m], shape (3,), or None before the window is full.

        ``out`` (3,) receives the result without allocating; otherwise an
        internal buffer is returned (overwritten by the next call).
        """
        if self._k < self.span:
            return None
        start = self._k % self.span  # oldest frame of the window
        np.copyto(self._xv, self._ring[start : start + self.span : self.stride])
        return self._forward(self._x, self._p if out is None else out)

    def estimate_batch(self, features) -> np.ndarray:
        """Estimates for a whole time-ordered stream (n, 19) -> (n, 3); NaN before the window is full."""
        F = np.asarray(features, dtype=np.float64)
        out = np.full((F.shape[0], 3), np.nan)
        X = window_matrix(F, window=self.window, stride=self.stride)
        if X.shape[0]:
            if isinstance(self._forward, _SpecForward):
                out[self.span - 1 :] = predict_mlp_spec(self.spec, X)
            elif isinstance(self._forward, _OnnxForward):
                f = self._forward
                out[self.span - 1 :] = f.sess.run([f.out_name], {f.in_name: X})[0][:, :3]
            else:
                for j in range(X.shape[0]):
                    self._forward(X[j], out[self.span - 1 + j])
        return out


def _estimator_from_dict(obj, where: str, forward=None) -> ImuEstimator:
    if not isinstance(obj, dict) or obj.get("format") != ESTIMATOR_FORMAT:
        raise ModelError(f"{where}: not an edgecomp IMU estimator (key 'format' must be '{ESTIMATOR_FORMAT}')")
    if obj.get("version") != _ESTIMATOR_VERSION:
        raise ModelError(f"{where}: key 'version': expected {_ESTIMATOR_VERSION}, got {obj.get('version')!r}")
    imu = obj.get("imu")
    if not isinstance(imu, dict):
        raise ModelError(f"{where}: key 'imu' is missing")
    names = imu.get("features")
    if list(names or []) != list(FEATURE_NAMES):
        raise ModelError(f"{where}: key 'imu.features': expected the 19 features {list(FEATURE_NAMES)}")
    try:
        window, stride = int(imu["window"]), int(imu["stride"])
    except (KeyError, TypeError, ValueError):
        raise ModelError(f"{where}: keys 'imu.window' and 'imu.stride' must be integers") from None
    if forward is not None and "spec" not in obj:
        spec = None
    else:
        spec = spec_from_json(obj.get("spec"), where=f"{where}: key 'spec'")
    return ImuEstimator(spec, window=window, stride=stride, meta=imu, forward=forward)


def load_estimator(path) -> ImuEstimator:
    """Load an IMU estimator from a JSON file or an ONNX file (see :meth:`ImuEstimator.from_file`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"{path}: estimator file not found") from None
    except OSError as e:
        raise ModelError(f"{path}: cannot read: {e.strerror}") from None
    if path.suffix.lower() == ".onnx":
        fwd = _OnnxForward(path)
        meta = fwd.sess.get_modelmeta().custom_metadata_map
        if meta.get("edgecomp.kind") != "imu":
            raise ModelError(f"{path}: metadata 'edgecomp.kind' is {meta.get('edgecomp.kind')!r}, not 'imu' "
                             "(not an IMU estimator)")
        try:
            obj = json.loads(meta["edgecomp.imu"])
            st = json.loads(meta["edgecomp.selftest"])
            x = np.array(st["x"], dtype=np.float64)
            want = np.array(st["outputs"][fwd.out_name], dtype=np.float64)
            atol = float(st["atol"][fwd.out_name])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(
                f"{path}: metadata 'edgecomp.imu' / 'edgecomp.selftest' missing or malformed ({e})"
            ) from None
        est = _estimator_from_dict(obj, str(path), forward=fwd)
        if x.ndim != 2 or x.shape[1] != est.window * N_FEATURES or want.shape != (x.shape[0], 3):
            raise ModelError(f"{path}: self-test vectors do not fit the window of {est.window} frames")
        got = fwd.sess.run([fwd.out_name], {fwd.in_name: x})[0]
        err = float(np.abs(got - want).max()) if want.size else 0.0
        if not err <= atol:
            raise ModelError(f"{path}: self-test failed: output differs from the stored reference by {err:.3g} m")
        return est
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{path}: not a JSON estimator file ({e})") from None
    return _estimator_from_dict(obj, str(path))


# ---------------------------------------------------------------------------
# monitor
# ---------------------------------------------------------------------------


class _CommandHistory:
    """Ring of recent commands: time [s], expected TCP [m], trim applied [m]."""

    def __init__(self, size: int):
        self.size = int(size)
        self.t = np.full(self.size, -math.inf)
        self.p = np.zeros((self.size, 3))
        self.u = np.zeros((self.size, 3))
        self.k = 0  # records written

    def clear(self) -> None:
        self.k = 0
        self.t[:] = -math.inf

    def push(self, t_s: float, p, u) -> None:
        i = self.k % self.size
        self.t[i] = t_s
        self.p[i] = p
        self.u[i] = u
        self.k += 1

    def interp(self, t_s: float, max_age_s: float, p_out: np.ndarray, u_out: np.ndarray) -> bool:
        """Expected TCP and trim at ``t_s``, linear between the two records around it.

        After the newest record: the newest (if at most ``max_age_s`` older).
        Returns False when no record fits (none, or ``t_s`` before the oldest).
        """
        n = min(self.k, self.size)
        if n == 0:
            return False
        i1 = (self.k - 1) % self.size
        t1 = self.t[i1]
        if t_s >= t1:
            if t_s - t1 > max_age_s:
                return False
            p_out[:] = self.p[i1]
            u_out[:] = self.u[i1]
            return True
        for j in range(1, n):
            i0 = (self.k - 1 - j) % self.size
            t0 = self.t[i0]
            if t0 <= t_s:
                w = (t_s - t0) / (t1 - t0) if t1 > t0 else 1.0
                np.subtract(self.p[i1], self.p[i0], out=p_out)
                p_out *= w
                p_out += self.p[i0]
                np.subtract(self.u[i1], self.u[i0], out=u_out)
                u_out *= w
                u_out += self.u[i0]
                return True
            i1, t1 = i0, t0
        return False


class ImuMonitor:
    """Deviation between the estimated TCP and the TCP the compensated command should reach.

    Feed every command with :meth:`command` (the TCP it should reach, e.g.
    the calibrated model's position of the *untrimmed* compensated command,
    which is the desired TCP) and every estimate with :meth:`check`. The
    estimate at time ``t`` is compared with the expected TCP at
    ``t - latency_s`` (command -> robot -> IMU delay), interpolated linearly
    between the two commands around that time.

    Parameters
    ----------
    threshold_mm : float
        A deviation above this raises :attr:`over_threshold` and counts.
    latency_s : float
        Age of the robot position the IMU sees relative to the command [s].
    max_age_s : float
        An estimate with no command within this age before it is not checked.
    history : int
        Commands kept.

    Attributes
    ----------
    deviation_m : float
        The last deviation (3D norm) [m]; NaN before the first check.
    over_threshold : bool
        The last deviation was above the threshold.
    count_over, count_checked : int
        Checks above the threshold, checks made.
    max_deviation_m : float
    """

    def __init__(self, *, threshold_mm: float = 1.0, latency_s: float = 0.0, max_age_s: float = 0.5,
                 history: int = 512):
        for name, v in (("threshold_mm", threshold_mm), ("latency_s", latency_s), ("max_age_s", max_age_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"ImuMonitor: {name} must be a number >= 0, got {v!r}")
        self.threshold_m = float(threshold_mm) * 1e-3
        self.latency_s = float(latency_s)
        self.max_age_s = float(max_age_s)
        self._hist = _CommandHistory(history)
        self._dev = np.empty(3)
        self._p = np.empty(3)
        self._u = np.empty(3)
        self.reset()

    def reset(self) -> None:
        self._hist.clear()
        self.deviation_m = math.nan
        self.deviation_vec_m = np.full(3, np.nan)
        self.over_threshold = False
        self.count_over = 0
        self.count_checked = 0
        self.max_deviation_m = 0.0

    def command(self, t_s: float, p_expected_m) -> None:
        """Record the TCP [m] the command sent at ``t_s`` should reach."""
        self._hist.push(t_s, p_expected_m, 0.0)

    def expected(self, t_s: float) -> np.ndarray | None:
        """Expected TCP [m] for an estimate taken at ``t_s``: the commands around ``t_s - latency_s``,
        interpolated (None if no command fits). The array is overwritten by the next call."""
        if not self._hist.interp(t_s - self.latency_s, self.max_age_s, self._p, self._u):
            return None
        return self._p

    def check(self, t_s: float, p_est_m) -> float | None:
        """Compare an estimate [m] taken at ``t_s``; returns the deviation [m] or None (no command)."""
        p_exp = self.expected(t_s)
        if p_exp is None:
            return None
        np.subtract(p_est_m, p_exp, out=self._dev)
        d = math.sqrt(float(self._dev @ self._dev))
        self.deviation_vec_m[:] = self._dev
        self.deviation_m = d
        self.count_checked += 1
        self.over_threshold = not d <= self.threshold_m  # NaN counts as over
        if self.over_threshold:
            self.count_over += 1
        if d > self.max_deviation_m:
            self.max_deviation_m = d
        return d


# ---------------------------------------------------------------------------
# drift trim
# ---------------------------------------------------------------------------


class TrimState(enum.IntEnum):
    """State of a :class:`DriftTrim`."""

    DISABLED = 0
    """Not enabled: commands pass unchanged (the monitor still runs)."""
    WAITING = 1
    """Enabled, no usable estimate yet (window filling, no command to compare with)."""
    ACTIVE = 2
    """Trimming."""
    FROZEN = 3
    """A fault: the drift estimate is held and the trim decays to zero; the alarm is raised."""


class TrimFault(enum.IntEnum):
    """Why a :class:`DriftTrim` froze (or what it refused); counted in :attr:`DriftTrim.faults`."""

    DROPOUT = 1
    """No IMU frame for more than ``timeout_s`` (counted once per dropout)."""
    STUCK = 2
    """Every feature unchanged (within ``stuck_tol``) for ``stuck_frames`` frames."""
    NONFINITE = 3
    """A frame with NaN or infinite features."""
    IMPLAUSIBLE = 4
    """A non-finite estimate, or one more than ``implausible_mm`` from the expected TCP."""
    BAD_FRAME = 5
    """A frame of the wrong shape or with a non-finite time."""
    INVALID_COMMAND = 6
    """The trimmed command was not finite or left the joint limits: the untrimmed one was sent."""


_CFG_NONNEG = ("latency_s",)


@dataclass(frozen=True)
class DriftTrimConfig:
    """Settings of the drift trim (units in the names).

    Defaults: a trim time constant of 600 s behind a 30 s low-pass, at most
    0.5 mm, at most 0.005 mm/s (0.3 mm/min); thermal drift has time
    constants of hours (hybrid-gpr paper IV-C: up to 0.3 mm, tau ~1.5 h).
    """

    enabled: bool = False
    gain_per_s: float = 1.0 / 600.0
    filter_tau_s: float = 30.0
    max_trim_mm: float = 0.5
    max_rate_mm_s: float = 0.005
    timeout_s: float = 0.1
    stuck_frames: int = 50
    stuck_tol: float = 0.0
    implausible_mm: float = 5.0
    decay_tau_s: float = 60.0
    recover_s: float = 1.0
    latency_s: float = 0.0
    max_age_s: float = 0.5
    damping_m: float = 1e-4
    history: int = 512
    monitor_threshold_mm: float = 1.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "enabled":
                if not isinstance(v, bool):
                    raise InputError(f"DriftTrimConfig.enabled: expected true or false, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"DriftTrimConfig.{f.name}: expected a finite number, got {v!r}")
            if f.name in ("stuck_frames", "history") and (not isinstance(v, int) or v < 2):
                raise InputError(f"DriftTrimConfig.{f.name}: expected an integer >= 2, got {v!r}")
            if f.name in ("latency_s", "stuck_tol", "recover_s"):
                if v < 0:
                    raise InputError(f"DriftTrimConfig.{f.name}: must be >= 0, got {v!r}")
            elif v <= 0:
                raise InputError(f"DriftTrimConfig.{f.name}: must be > 0, got {v!r}")

    @classmethod
    def from_mapping(cls, data, *, where: str = "[imu.trim]") -> "DriftTrimConfig":
        """From a config table (e.g. TOML); unknown keys are an error naming ``where`` and the key."""
        if not isinstance(data, dict):
            raise InputError(f"{where}: expected a table, got {type(data).__name__}")
        names = {f.name for f in fields(cls)}
        for k in data:
            if k not in names:
                raise InputError(f"{where}: unknown key '{k}' (expected one of {', '.join(sorted(names))})")
        try:
            return cls(**data)
        except InputError as e:
            raise InputError(f"{where}: {e}") from None


class DriftTrim:
    """Opt-in slow, bounded, rate-limited Cartesian trim of the joint commands against drift.

    The daemon calls :meth:`update` for every IMU frame and :meth:`trim` for
    every (compensated) joint command.

    Algorithm (all vectors in the robot base frame, SI):

    1. :meth:`trim` records, per command, the TCP ``p_exp`` the *untrimmed*
       command should reach (the model's forward position, or
       ``p_expected_m``) and the trim ``u`` it applied, then returns
       ``q + dq`` with ``J dq = [-u; 0]`` (damped least squares on the
       model's 6 x dof tool Jacobian at ``q``: the TCP moves by ``-u``, the
       orientation stays).
    2. :meth:`update` estimates the TCP ``p_est`` from the frame window and
       reconstructs the drift ``d_meas = p_est - p_exp + u`` with the records
       around time ``t - latency_s``, interpolated (the robot, commanded ``q + dq``, is at
       ``p_exp - u + d``; adding the known ``u`` back removes the trim from
       the measurement).
    3. ``d_hat`` low-passes ``d_meas``: ``d_hat += a (d_meas - d_hat)``,
       ``a = 1 - exp(-dt / filter_tau_s)``.
    4. ``u`` follows ``d_hat``: ``u += c (d_hat - u)``, ``c = 1 -
       exp(-gain_per_s dt)``, the step shortened to ``max_rate_mm_s dt``, then
       ``|u| <= max_trim_mm`` (a projection onto the ball).

    Why it cannot oscillate. ``d_meas`` does not depend on ``u`` when the
    model's Jacobian is exact (step 2 adds back exactly what step 1 took
    away), so there is no feedback loop at all: ``u`` is ``d`` through two
    first-order low-passes whose coefficients ``a, c`` lie in (0, 1) for any
    ``dt`` (exact exponential discretisation, so ``gain * dt < 1`` always
    holds). Each stage moves its state a fraction of the way to its input
    (a convex combination), so for a step of ``d`` the trim rises
    monotonically and never passes the step: no overshoot. The rate limit
    only shortens a step along its direction and the bound is a projection:
    both keep that. With a Jacobian error ``E`` (the TCP moves by ``(1 + E)``
    times the intended trim) a loop of gain ``E`` appears: the poles of
    ``(z - 1 + a)(z - 1 + c) + E a c`` stay real while ``(a - c)^2 >= 4 E a c``
    (defaults: ``a = 20 c``, so any ``E <= 4.5``) and inside the unit
    circle while ``E > -1`` (the trim moves the TCP the right way at all); the
    steady state still has zero error (``u = d / (1 + E)``). A calibrated
    model has ``|E| << 1``. There is no integrator of the error that could
    wind up: the states are bounded by the measurements and the clamp.

    Faults (:class:`TrimFault`) freeze the trim: ``d_hat`` is held, ``u``
    decays to zero (time constant ``decay_tau_s``, still rate-limited) and
    :attr:`alarm` is raised, until ``recover_s`` without a fault (and a
    refilled window) has passed. Commands stay valid: a trimmed command
    that is not finite or leaves the joint limits is replaced by the
    untrimmed one.

    Parameters
    ----------
    model : RobotModel
        The calibrated model (its world frame must be the estimator's frame,
        the robot base): gives ``p_exp`` and the Jacobian.
    estimator : ImuEstimator or compatible
        ``push(features, t_s)``, ``ready``, ``estimate() -> (3,) or None``, ``reset()``.
    config : DriftTrimConfig
    monitor : ImuMonitor, optional
        Fed with every command and estimate (default: one with
        ``config.monitor_threshold_mm`` and ``config.latency_s``).
    """

    def __init__(self, model: RobotModel, estimator, config: DriftTrimConfig = DriftTrimConfig(), *,
                 monitor: ImuMonitor | None = None):
        if not isinstance(config, DriftTrimConfig):
            raise TypeError("config must be a DriftTrimConfig")
        self.model = model
        self.estimator = estimator
        self.config = config
        self.monitor = monitor if monitor is not None else ImuMonitor(
            threshold_mm=config.monitor_threshold_mm, latency_s=config.latency_s, max_age_s=config.max_age_s,
            history=config.history)
        c = config
        self._max_trim = c.max_trim_mm * 1e-3
        self._max_rate = c.max_rate_mm_s * 1e-3
        self._implausible = c.implausible_mm * 1e-3
        self._hist = _CommandHistory(c.history)
        self._lam2 = c.damping_m**2
        self._v = np.zeros(6)
        self._JJt = np.empty((6, 6))
        self._f_prev = np.zeros(N_FEATURES)
        self._dmeas = np.empty(3)
        self._p_rec = np.empty(3)
        self._u_rec = np.empty(3)
        self.reset()

    # -- state ------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the start: no trim, no drift estimate, counters kept."""
        self._u = np.zeros(3)
        self._d_hat = np.zeros(3)
        self._t_adv = math.nan
        self._t_filter = math.nan
        self._t_frame = math.nan  # last good frame
        self._t_first = math.nan
        self._fault_until = -math.inf
        self._in_dropout = False
        self._same = 0
        self._have_prev = False
        self._have_estimate = False
        self._hist.clear()
        self.estimator.reset()
        if not hasattr(self, "faults"):
            self.faults = {f: 0 for f in TrimFault}
            self.alarm_count = 0
        self.last_fault: TrimFault | None = None

    @property
    def trim_m(self) -> np.ndarray:
        """The trim [m] (the TCP is moved by minus this), shape (3,), a copy."""
        return self._u.copy()

    @property
    def drift_estimate_m(self) -> np.ndarray:
        """The low-passed drift estimate ``d_hat`` [m], shape (3,), a copy."""
        return self._d_hat.copy()

    def _faulted(self, t: float) -> bool:
        return t < self._fault_until or self._in_dropout

    def state_at(self, t_s: float) -> TrimState:
        if self._faulted(t_s):
            return TrimState.FROZEN
        if not self.config.enabled:
            return TrimState.DISABLED
        return TrimState.ACTIVE if self._have_estimate else TrimState.WAITING

    @property
    def state(self) -> TrimState:
        """State at the time of the last call."""
        t = self._t_adv if math.isfinite(self._t_adv) else -math.inf
        return self.state_at(t)

    @property
    def alarm(self) -> bool:
        """A fault is active (the trim is frozen)."""
        return self.state == TrimState.FROZEN

    def _fault(self, kind: TrimFault, t: float) -> None:
        if not self._faulted(t):
            self.alarm_count += 1
        self.faults[kind] += 1
        self.last_fault = kind
        self._fault_until = max(self._fault_until, t + self.config.recover_s)
        self._have_estimate = False

    def _check_dropout(self, t: float) -> None:
        if math.isnan(self._t_first):
            self._t_first = t
        last = self._t_frame if math.isfinite(self._t_frame) else self._t_first
        if t - last > self.config.timeout_s:
            if not self._in_dropout:
                self._fault(TrimFault.DROPOUT, t)
                self._in_dropout = True
                self.estimator.reset()
                self._have_prev = False
            self._fault_until = max(self._fault_until, t + self.config.recover_s)
        else:
            self._in_dropout = False

    def _advance(self, t: float) -> None:
        """Move the trim to time ``t``: toward d_hat (active), toward 0 (frozen)."""
        if math.isnan(self._t_adv):
            self._t_adv = t
            return
        dt = t - self._t_adv
        if dt <= 0.0:
            return
        self._t_adv = t
        st = self.state_at(t)
        if st == TrimState.FROZEN or st == TrimState.DISABLED:
            target = None
            c = -math.expm1(-dt / self.config.decay_tau_s)
        elif st == TrimState.ACTIVE:
            target = self._d_hat
            c = -math.expm1(-dt * self.config.gain_per_s)
        else:
            return
        step = (-self._u if target is None else target - self._u) * c
        n = math.sqrt(float(step @ step))
        lim = self._max_rate * dt
        if n > lim:
            step *= lim / n
        self._u += step
        nu = math.sqrt(float(self._u @ self._u))
        if nu > self._max_trim:
            self._u *= self._max_trim / nu

    # -- the daemon's calls ---------------------------------------------------------
    def update(self, features, t_s: float) -> None:
        """Take one IMU frame (19 features, SI; see the module docstring) received at ``t_s`` [s]."""
        try:
            t = float(t_s)
            f = np.asarray(features, dtype=np.float64)
        except (TypeError, ValueError):
            t, f = math.nan, None
        if f is None or not math.isfinite(t) or f.shape != (N_FEATURES,):
            if math.isfinite(t):
                self._fault(TrimFault.BAD_FRAME, t)
                self._advance(t)
            else:
                self.faults[TrimFault.BAD_FRAME] += 1
            self.estimator.reset()
            self._have_prev = False
            return
        self._check_dropout(t)
        if not np.all(np.isfinite(f)):
            self._fault(TrimFault.NONFINITE, t)
            self.estimator.reset()
            self._have_prev = False
            self._t_frame = t  # the sensor is there; its data are bad
            self._advance(t)
            return
        # stuck: every feature unchanged for stuck_frames frames
        if self._have_prev and np.all(np.abs(f - self._f_prev) <= self.config.stuck_tol):
            self._same += 1
        else:
            self._same = 0
        self._f_prev[:] = f
        self._have_prev = True
        self._t_frame = t
        self._in_dropout = False
        if self._same >= self.config.stuck_frames - 1:
            self._fault(TrimFault.STUCK, t)
            self.estimator.reset()
            self._advance(t)
            return
        self.estimator.push(f, t)
        p = self.estimator.estimate() if self.estimator.ready else None
        if p is None:
            self._advance(t)
            return
        if not np.all(np.isfinite(p)):
            self._fault(TrimFault.IMPLAUSIBLE, t)
            self._advance(t)
            return
        self.monitor.check(t, p)
        if not self._hist.interp(t - self.config.latency_s, self.config.max_age_s, self._p_rec, self._u_rec):
            self._advance(t)  # no command to compare with: nothing to learn from this frame
            return
        np.subtract(p, self._p_rec, out=self._dmeas)
        if math.sqrt(float(self._dmeas @ self._dmeas)) > self._implausible:
            self._fault(TrimFault.IMPLAUSIBLE, t)
            self._advance(t)
            return
        self._dmeas += self._u_rec
        if not self._faulted(t) and self.config.enabled:
            if math.isnan(self._t_filter):
                self._t_filter = t
            dt = min(max(t - self._t_filter, 0.0), self.config.timeout_s)
            self._t_filter = t
            a = -math.expm1(-dt / self.config.filter_tau_s)
            self._d_hat += a * (self._dmeas - self._d_hat)
            self._have_estimate = True
        else:
            self._t_filter = t
        self._advance(t)

    def trim(self, q_cmd, t_s: float, *, p_expected_m=None) -> np.ndarray:
        """The trimmed command for the compensated command ``q_cmd`` (dof,) [rad] sent at ``t_s``.

        Parameters
        ----------
        q_cmd : array_like, shape (dof,)
        t_s : float
            Send time [s] (the clock of :meth:`update`).
        p_expected_m : array_like, shape (3,), optional
            The TCP the untrimmed command should reach [m] (default: the
            model's forward position of ``q_cmd``).

        Returns
        -------
        ndarray, shape (dof,)
            A new array; ``q_cmd`` itself when disabled, frozen at zero trim,
            or when the trimmed command would not be valid.
        """
        q = check_q(self.model, q_cmd)[0].copy()
        t = float(t_s)
        if not (math.isfinite(t) and np.all(np.isfinite(q))):
            return q
        self._check_dropout(t)
        self._advance(t)
        if p_expected_m is None or self.config.enabled:
            T, J = tool_pose_and_jacobian(self.model, q[None, :])
        if p_expected_m is None:
            p_exp = T[0, :3, 3]
        else:
            p_exp = np.asarray(p_expected_m, dtype=np.float64).reshape(3)
        self.monitor.command(t, p_exp)
        if not self.config.enabled or not self._u.any():
            self._hist.push(t, p_exp, 0.0)
            return q
        J = J[0]
        self._v[:3] = -self._u
        np.matmul(J, J.T, out=self._JJt)
        self._JJt.flat[::7] += self._lam2
        dq = J.T @ np.linalg.solve(self._JJt, self._v)
        q_new = q + dq
        if not (np.all(np.isfinite(q_new)) and self.model.within_limits(q_new)[0]):
            self.faults[TrimFault.INVALID_COMMAND] += 1
            self.last_fault = TrimFault.INVALID_COMMAND
            self._hist.push(t, p_exp, 0.0)  # what was applied: nothing
            return q
        self._hist.push(t, p_exp, self._u)
        return q_new
