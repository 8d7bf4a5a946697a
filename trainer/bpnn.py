"""BPNN compensator trained with the inverse-kinematics trick (bpnn paper, section 4, Algorithm 1).

API
---
::

    BPNNCompensator(robot, hidden=(30, 15), *, activation="tanh", solver="lbfgs", loss="task",
                    rot_weight_m=1.0, joint_weight_m=1e-4, max_epochs=300, iter_per_epoch=20,
                    patience=15, min_delta=1e-3, validation_fraction=0.15, max_time_s=None,
                    ik_options=None, alpha=0.0, target_model=None, geo_n_iter=4,
                    geo_position_only=True, n_threads=1, random_state=0, progress=False)
        .fit(q_n (n, dof) rad, T_meas (n, 4, 4) m | (n, 3) m, *, groups=None) -> self
        .predict(q (n, dof) rad) -> dq (n, dof) rad          # Δq at a target q
        .command(q (n, dof) rad) -> (n, dof) rad             # q + Δq(q): the joint command to send
        .geometric_stage(q) -> q_g (n, dof) rad              # only with target_model (else q)
        .to_spec() -> dict                                   # {"kind": "mlp", ...} (interfaces note)
        BPNNCompensator.from_spec(spec, robot=None) -> fitted BPNNCompensator
        fitted: n_inputs_ = n_outputs_ = dof, layers_, x_offset_, x_scale_, y_offset_, y_scale_,
                history_ (learning curve), ik_ (IK statistics), n_train_, n_val_, n_dropped_,
                dropped_, train_rows_, val_rows_ (row indices of q_n), position_only_,
                train_time_s_, stop_reason_
    ik_trick_pairs(robot, q_n, T_meas, **ik_options) -> IKTrickData(q_m, dq, keep, ...)
    decomposition_groups(m, n) -> (m * n, 2) int            # groups= for motion-decomposed data
    predict_from_spec(spec, q (n, dof) rad) -> (n, dof)     # pure numpy, a second implementation
    check_mlp_spec(spec) -> dict

The method (paper, Fig. 6 and Algorithm 1)
-------------------------------------------
The robot commanded to the nominal joints ``q_n`` really reaches the measured
tool pose ``T_meas`` (TRUE frame: base-registered data, the world frame of
``robot``). ``q_m = IK_nominal(T_meas)`` — computed by :func:`runtime.ik.ik`
seeded at ``q_n``, so on the same branch — is the command that *the nominal
model* believes reaches ``T_meas``. The robot reaches ``T_meas`` when commanded
``q_n``; so ``q_n`` is the corrected command for the desired pose
``FK_nominal(q_m)``, and ``Δq = q_n − q_m`` is the compensation *at*
``q_m``. The network is trained with ``q_m`` as input and ``Δq`` as output.
Rows whose IK did not converge or left the seed's branch (stretched elbow,
joint limits) are dropped and counted (``n_dropped_``, ``ik_``).

Sign convention (tested)
------------------------
**The command for a nominal target q is q + Δq(q)** (:meth:`command`): the
target ``q`` plays the role of ``q_m``, the command that of ``q_n``. (The
paper's section 4.1 writes ``q_a = q_n − Δq̂``, with ``Δq̂`` defined the other
way round; Algorithm 1's ``Δq = q_n − q_m`` makes it a ``+``.) A robot whose
joints really sit at ``q + δ`` gets ``Δq = −δ``.
``tests/test_bpnn.py`` shows ``q + Δq`` removes such an error and ``q − Δq``
doubles it.

Position-only data (a documented choice)
----------------------------------------
With measured points ``(n, 3)`` the inverse kinematics is under-determined
(3 equations for 6 or 7 joints). The choice here: **the orientation is held
at the nominal orientation of the command**, i.e. the IK target is
``[R_nominal(q_n) | p_meas]`` — a full 6-D IK, so for 6 joints the pair is
unique and on the seed's branch, and the learned map is as smooth as the pose
one. Consequence: the network changes the position only; the nominal-model
orientation of the command equals that of the target,
``R_nominal(q + Δq(q)) = R_nominal(q)`` (to the accuracy of the fit, tested),
so the robot's orientation error stays what it was without compensation
(nothing measured says how to change it). The alternative — the minimum-norm
``Δq`` of a position-only IK through the seed — was not taken: it rotates the
tool by whatever the joint metric makes cheapest. Motion-decomposed data
must be poses anyway (:mod:`trainer.decomposition`).

Network and training
--------------------
An MLP ``dof-h1-h2-…-dof`` (default 6-30-15-6 for 6 joints, the paper's
Table 4): ``activation`` on the hidden layers (``tanh``, the paper's
tan-sigmoid), a linear output layer, Xavier-uniform initial weights and zero
biases drawn from ``random_state``. Inputs are scaled per joint onto
[-1, 1] over the training range, ``x_s = (q − x_offset) / x_scale``; outputs
``Δq = y_s · y_scale + y_offset`` with the per-joint median and a robust
spread (1.4826 · MAD) of the training ``Δq`` (heavy tails near singularities
must not set the scale). torch, float64, at most ``n_threads`` threads.

``loss="task"`` (default) measures the error of a predicted ``Δq`` by the
pose error it causes, to first order: for row ``i``,
``‖W J(q_m,i) (Δq̂ − Δq)‖² + joint_weight_m² ‖Δq̂ − Δq‖²`` with ``J`` the
6×dof geometric Jacobian of ``robot`` at ``q_m`` and ``W = diag(1, 1, 1, w, w, w)``,
``w = rot_weight_m`` [m/rad]. Near a singularity the IK trick gives
``Δq`` of tens of mrad along directions that barely move the tool; a joint
space loss lets those rows dominate, the task metric weighs every row by
what matters. ``loss="joint"`` is the paper's plain mean squared error of
the scaled ``Δq``. ``history_`` reports the root mean square of the loss
per epoch: in metres (first-order pose error, task) or in units of the
robust spread of ``Δq`` (joint).

``solver="lbfgs"`` (default): ``torch.optim.LBFGS`` full batch with a
strong-Wolfe line search, ``iter_per_epoch`` iterations per epoch.
``solver="lm"``: Levenberg–Marquardt (the paper's MATLAB ``trainlm``), one
accepted step per epoch, the Jacobian of the residuals built in closed form
by back-propagating the output metric through the layers, ``JᵀJ``
accumulated in chunks; costly for large data (O(n · dof · P²) per epoch).
``alpha`` adds ``alpha · Σ‖W‖²`` (weights, not biases) to the normalised loss.
Early stopping: a seeded ``validation_fraction`` of the rows is held out;
training stops after ``patience`` epochs without a relative validation
improvement of ``min_delta``, at ``max_epochs`` or ``max_time_s``, or when the
optimiser has converged, and the parameters of the best validation epoch are
kept. ``progress=True`` shows a tqdm bar.

Motion-decomposed data (``trainer.decomposition``): 21,875 composed poses
carry only 301 measurement errors, each shared by a whole row (``T1_i``) or
column (``T2_j``) of the composition. A random split puts the same
measurement on both sides, so the validation loss cannot see the network
fitting measurement noise; ``fit(..., groups=decomposition_groups(m, n))``
holds out whole rows *and* columns instead.

On top of the identified geometry (``target_model``, an extension)
------------------------------------------------------------------
The paper's map is model-free: over a whole 6R workspace a nominal model
that is millimetres off needs a ``Δq(q)`` with strong coupling between all
joints, more than a 6-30-15-6 network represents (``bench/bpnn-results.md``:
the same network trained on noise-free direct poses is left at ~1 mm).
With ``robot`` = the identified model (``Calibration.world_model()``) and
``target_model`` = the nominal one, Algorithm 1 runs on the identified
model, the network learns only what the geometry leaves (compliance,
gears), and the command is ``q_g + Δq(q_g)`` with ``q_g`` the chord-Newton
geometric compensation (:meth:`geometric_stage`, the exporter's ``geometric``
graph). ``to_spec()`` then carries a ``"geometric_stage"`` entry: the ``mlp``
spec alone is *not* the whole compensator (an ONNX export must put the
geometric graph before the MLP).

Measured (simulated KR300, default SimConfig, 301 measured probe poses
composed into 21,875, 300 held-out targets over the joint limits, TRUE
errors; ``bench/bpnn.py`` writes ``bench/bpnn-results.md``)
-------------------------------------------------------------------------
- model-free, defaults (the paper's method): 3.54 -> 1.16 mm mean (-67 %),
  6.99 -> 5.36 mm max; orientation 0.144 -> 0.065 deg mean. The same network
  on noise-free direct poses: 1.18 mm: the 6-30-15-6 map, not the data, is
  the limit over the whole KR300 range (the issue's <= 0.05 mm mean and
  <= 10 % max are not reached).
- identified geometry + BPNN (``target_model``): 0.094 mm mean, 0.30 mm max
  (4.3 % of the uncompensated max); geometry alone 0.101 / 0.30 mm. The
  composed poses themselves are 0.097 mm mean off the truth (noise,
  compliance coupling), so 0.05 mm is below what the data resolve.
- ``fit`` on 21,875 samples (300 L-BFGS epochs, one thread): 87-97 s CPU,
  90-175 s wall clock on the shared 2-core machine depending on its load;
  Levenberg–Marquardt 3-3.5 s per epoch.
- a cell of the workspace (tests): 600 composed poses, 3.0 -> 0.14 mm mean.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from runtime.errors import InputError
from runtime.ik import ik
from runtime.kinematics import fk_tool, jacobian
from runtime.robot import RobotModel

from .residual import NotFittedError, check_inputs

__all__ = [
    "BPNNCompensator",
    "IKTrickData",
    "ik_trick_pairs",
    "decomposition_groups",
    "predict_from_spec",
    "check_mlp_spec",
    "ACTIVATIONS",
    "SOLVERS",
    "LOSSES",
]

ACTIVATIONS = ("tanh", "relu", "sigmoid", "linear")
SOLVERS = ("lbfgs", "lm")
LOSSES = ("task", "joint")
_MIN_ROWS = 8
_ORTHO_TOL = 1e-6


# -- small checks -------------------------------------------------------------------
def _positive_int(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise InputError(f"{name} must be an integer >= 1, got {v!r}")
    return int(v)


def _number(name: str, v, *, positive: bool = False, allow_zero: bool = True) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        x = float("nan")
    if isinstance(v, bool) or not math.isfinite(x) or x < 0 or (x == 0 and (positive or not allow_zero)):
        raise InputError(f"{name} must be a finite number {'>' if positive else '>='} 0, got {v!r}")
    return x


def _activate(z: np.ndarray, activation: str) -> np.ndarray:
    if activation == "tanh":
        return np.tanh(z)
    if activation == "relu":
        return np.maximum(z, 0.0)
    if activation == "sigmoid":
        # stable logistic: exp of a non-positive number only
        e = np.exp(-np.abs(z))
        return np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return z


# -- the spec ---------------------------------------------------------------------------
def check_mlp_spec(spec, *, where: str = "spec") -> dict:
    """Validate an ``"mlp"`` spec; returns a copy with float64 arrays.

    Raises
    ------
    InputError
        Missing keys, inconsistent layer widths, unknown activations, non-finite numbers.
    """
    if not isinstance(spec, dict) or spec.get("kind") != "mlp":
        got = spec.get("kind") if isinstance(spec, dict) else type(spec).__name__
        raise InputError(f"{where}: expected an 'mlp' spec, got kind {got!r}")
    out = {"kind": "mlp"}
    for key in ("x_offset", "x_scale", "y_offset", "y_scale"):
        if key not in spec:
            raise InputError(f"{where}: missing key {key!r}")
        a = np.array(spec[key], dtype=np.float64).reshape(-1)
        if a.size == 0 or not np.isfinite(a).all():
            raise InputError(f"{where}: {key!r} must be a non-empty finite vector")
        if key.endswith("scale") and np.any(a <= 0):
            raise InputError(f"{where}: {key!r} must be positive")
        out[key] = a
    if out["x_offset"].shape != out["x_scale"].shape or out["y_offset"].shape != out["y_scale"].shape:
        raise InputError(f"{where}: offsets and scales must have the same length")
    layers = spec.get("layers")
    if not isinstance(layers, (list, tuple)) or not layers:
        raise InputError(f"{where}: 'layers' must be a non-empty list")
    width = out["x_offset"].shape[0]
    out["layers"] = []
    for i, L in enumerate(layers):
        if not isinstance(L, dict) or not {"W", "b", "activation"} <= set(L):
            raise InputError(f"{where}: layers[{i}] needs 'W', 'b' and 'activation'")
        W = np.array(L["W"], dtype=np.float64)
        b = np.array(L["b"], dtype=np.float64).reshape(-1)
        if W.ndim != 2 or W.shape[0] != width or b.shape != (W.shape[1],):
            raise InputError(f"{where}: layers[{i}]: W must be ({width}, out) and b (out,), got {W.shape}, {b.shape}")
        if not (np.isfinite(W).all() and np.isfinite(b).all()):
            raise InputError(f"{where}: layers[{i}]: not finite")
        if L["activation"] not in ACTIVATIONS:
            raise InputError(f"{where}: layers[{i}]: activation must be one of {ACTIVATIONS}, got {L['activation']!r}")
        out["layers"].append({"W": W, "b": b, "activation": str(L["activation"])})
        width = W.shape[1]
    if width != out["y_offset"].shape[0]:
        raise InputError(f"{where}: the last layer has {width} outputs, y_offset has {out['y_offset'].shape[0]}")
    return out


def predict_from_spec(spec: dict, q) -> np.ndarray:
    """``Δq`` from an ``"mlp"`` spec, pure numpy (float64): the second implementation of ``predict``.

    Parameters
    ----------
    spec : dict
        :meth:`BPNNCompensator.to_spec` output.
    q : array_like, shape (n, dof)
        Nominal joint targets [rad].

    Returns
    -------
    dq : ndarray, shape (n, dof)
        Joint corrections [rad]; the command is ``q + dq``.
    """
    s = check_mlp_spec(spec)
    x = check_inputs(q, s["x_offset"].shape[0])
    h = (x - s["x_offset"]) / s["x_scale"]
    for L in s["layers"]:
        h = _activate(h @ L["W"] + L["b"], L["activation"])
    return h * s["y_scale"] + s["y_offset"]


# -- the IK trick -------------------------------------------------------------------------
@dataclass(frozen=True)
class IKTrickData:
    """Training pairs of Algorithm 1.

    Attributes
    ----------
    q_m : ndarray, shape (k, dof)
        Nominal IK of the measured poses [rad], the kept rows (network input).
    dq : ndarray, shape (k, dof)
        ``q_n − q_m`` [rad] of the kept rows (network output).
    keep : ndarray of bool, shape (n,)
        Rows whose IK converged on the seed's branch.
    not_converged, branch_changed : int
        Dropped rows by reason (a row can count in both).
    position_only : bool
        The data were points; the IK held the orientation at ``R_nominal(q_n)``.
    """

    q_m: np.ndarray
    dq: np.ndarray
    keep: np.ndarray
    not_converged: int
    branch_changed: int
    position_only: bool


def _check_measured(T_meas, n: int) -> tuple[np.ndarray, bool]:
    try:
        T = np.asarray(T_meas, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("T_meas: not a numeric array") from None
    if T.ndim == 2 and T.shape == (n, 3):
        position_only = True
    elif T.ndim == 3 and T.shape == (n, 4, 4):
        position_only = False
    else:
        raise InputError(
            f"T_meas: expected measured tool poses (n, 4, 4) [m] or tool points (n, 3) [m] with n = {n} "
            f"(one per row of q_n), got shape {T.shape}"
        )
    bad = ~np.isfinite(T.reshape(n, -1)).all(axis=1)
    if bad.any():
        raise InputError(f"T_meas: row {int(np.flatnonzero(bad)[0])} is not finite")
    if not position_only:
        R = T[:, :3, :3]
        dev = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        bad = (dev > _ORTHO_TOL) | (np.linalg.det(R) < 0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(
                f"T_meas: row {i}: rotation part is not a proper rotation (max |RᵀR − I| = {dev[i]:.3g})"
            )
    return T, position_only


def ik_trick_pairs(robot: RobotModel, q_n, T_meas, **ik_options) -> IKTrickData:
    """Algorithm 1, steps 1-4: ``q_m = IK_nominal(T_meas)`` seeded at ``q_n``, ``Δq = q_n − q_m``.

    Parameters
    ----------
    robot : RobotModel
        The nominal model (its world frame is the frame of ``T_meas``).
    q_n : array_like, shape (n, dof)
        Commanded joints [rad].
    T_meas : array_like, shape (n, 4, 4) or (n, 3)
        Measured tool poses ``T_world_tool`` [m], or tool points [m]
        (position-only: the orientation is held at ``R_nominal(q_n)``, see the
        module docstring).
    **ik_options
        Passed to :func:`runtime.ik.ik` (``tol_pos_m``, ``max_iter``, …).

    Returns
    -------
    IKTrickData
    """
    q = check_inputs(q_n, robot.dof, "q_n")
    T, position_only = _check_measured(T_meas, q.shape[0])
    if position_only:
        tgt = fk_tool(robot, q)
        tgt[:, :3, 3] = T
    else:
        tgt = T
    res = ik(robot, tgt, q, **ik_options)
    keep = res.converged & res.branch_kept
    return IKTrickData(
        q_m=res.q[keep],
        dq=(q - res.q)[keep],
        keep=keep,
        not_converged=int((~res.converged).sum()),
        branch_changed=int((~res.branch_kept).sum()),
        position_only=position_only,
    )


def _check_groups(groups, n: int) -> np.ndarray:
    try:
        g = np.asarray(groups)
    except (TypeError, ValueError):
        raise InputError("groups: not an array") from None
    if g.ndim == 1:
        g = g[:, None]
    if g.ndim != 2 or g.shape[0] != n or g.shape[1] < 1 or not np.issubdtype(g.dtype, np.integer):
        raise InputError(f"groups: expected integer labels of shape ({n},) or ({n}, g), got {g.shape} {g.dtype}")
    return g


def _split(rng: np.random.Generator, n: int, frac: float, groups: np.ndarray | None):
    """Training and validation row indices (sorted); see :meth:`BPNNCompensator.fit` for ``groups``."""
    if groups is None:
        perm = rng.permutation(n)
        n_val = max(1, int(round(frac * n)))
        iv, it = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    else:
        held = np.ones(n, dtype=bool)
        free = np.ones(n, dtype=bool)
        for c in range(groups.shape[1]):
            labels = np.unique(groups[:, c])
            k = max(1, int(round(frac * labels.size)))
            if k >= labels.size:
                raise InputError(f"groups: column {c} has {labels.size} label(s), too few to hold some out")
            out = np.isin(groups[:, c], rng.permutation(labels)[:k])
            held &= out
            free &= ~out
        iv, it = np.flatnonzero(held), np.flatnonzero(free)
    if iv.size < 1 or it.size < 2:
        raise InputError(f"too few rows ({n}) to hold out a validation set (training {it.size}, validation {iv.size})")
    return it, iv


def decomposition_groups(m: int, n: int) -> np.ndarray:
    """Group labels ``(m * n, 2)`` of motion-decomposed poses: row ``i * n + j`` is ``(i, j)``.

    Composed pose ``(i, j)`` shares the measurement error of ``T1_i`` with its
    row and that of ``T2_j`` with its column (:func:`trainer.decomposition.compose`
    row order); pass to :meth:`BPNNCompensator.fit` as ``groups``.
    """
    m, n = _positive_int("m", m), _positive_int("n", n)
    return np.stack([np.repeat(np.arange(m), n), np.tile(np.arange(n), m)], axis=1)


# -- torch helpers (imported lazily: only fit needs torch) ----------------------------------
def _torch():
    import torch

    return torch


class _ThreadLimit:
    """Use at most ``n`` torch threads inside the block, restore the setting after."""

    def __init__(self, torch, n: int):
        self.torch, self.n = torch, n

    def __enter__(self):
        self.old = self.torch.get_num_threads()
        self.torch.set_num_threads(max(1, min(self.n, self.old)))

    def __exit__(self, *exc):
        self.torch.set_num_threads(self.old)
        return False


def _xavier(rng: np.random.Generator, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Xavier-uniform weights ``(in, out)`` and zero biases."""
    out = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        lim = math.sqrt(6.0 / (a + b))
        out.append((rng.uniform(-lim, lim, (a, b)), np.zeros(b)))
    return out


def _act_torch(torch, z, activation: str):
    if activation == "tanh":
        return torch.tanh(z)
    if activation == "relu":
        return torch.relu(z)
    if activation == "sigmoid":
        return torch.sigmoid(z)
    return z


def _act_grad_torch(torch, z, a, activation: str):
    """Derivative of the activation at ``z`` (``a`` = activation(z))."""
    if activation == "tanh":
        return 1.0 - a * a
    if activation == "relu":
        return (z > 0).to(z.dtype)
    if activation == "sigmoid":
        return a * (1.0 - a)
    return torch.ones_like(z)


def _robust_scale(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median and 1.4826 · MAD per column, the spread floored so no column divides by ~0."""
    off = np.median(y, axis=0)
    sc = 1.4826 * np.median(np.abs(y - off), axis=0)
    sd = y.std(axis=0)
    sc = np.where(sc > 0, sc, sd)
    floor = max(1e-3 * float(sc.max(initial=0.0)), 1e-12)
    return off, np.maximum(sc, floor)


class BPNNCompensator:
    """BPNN joint compensator trained by the IK trick: nominal target ``q`` -> ``Δq`` [rad].

    Parameters
    ----------
    robot : RobotModel
        The nominal model: the inverse kinematics of Algorithm 1 and the
        Jacobian of the task loss. The measured poses must be in its world
        frame (base-registered).
    hidden : sequence of int
        Hidden layer sizes (default ``(30, 15)``: the paper's 6-30-15-6).
    activation : {"tanh", "relu", "sigmoid"}
        Hidden-layer activation; the output layer is linear.
    solver : {"lbfgs", "lm"}
        Full-batch L-BFGS (default) or Levenberg–Marquardt.
    loss : {"task", "joint"}
        First-order pose error of the ``Δq`` error (default) or the plain MSE
        of the scaled ``Δq`` (the paper); see the module docstring.
    rot_weight_m : float
        ``loss="task"``: weight of 1 rad of orientation error against 1 m of
        position error [m/rad].
    joint_weight_m : float
        ``loss="task"``: weight of 1 rad of joint error [m/rad] added to every
        row (keeps the metric definite: singular directions, 7-joint null space).
    max_epochs, iter_per_epoch, patience : int
        Epoch limit, L-BFGS iterations per epoch, early-stopping patience [epochs].
    min_delta : float
        Relative validation improvement that resets the patience.
    validation_fraction : float
        Share of the rows held out for early stopping, in (0, 0.5].
    max_time_s : float, optional
        Wall-clock cap of the training loop [s].
    ik_options : dict, optional
        Passed to :func:`runtime.ik.ik`.
    alpha : float
        L2 penalty on the weights (``>= 0``), relative to the normalised loss.
    target_model : RobotModel, optional
        The nominal model the program was written on, when ``robot`` is the
        identified model (module docstring); ``None``: model-free (the paper).
    geo_n_iter : int
        Chord-Newton steps of :meth:`geometric_stage`.
    geo_position_only : bool
        :meth:`geometric_stage` matches the position only (default, as
        :func:`trainer.compensation.hybrid_compensate`) or the full pose.
    n_threads : int
        Largest number of torch threads used (the previous setting is
        restored). Default 1: on a shared 2-core machine two threads were
        about 10x slower per evaluation of these small matrices.
    random_state : int
        Seed of the initial weights and the validation split.
    progress : bool
        Show a tqdm progress bar over the epochs.
    """

    kind = "bpnn"

    def __init__(self, robot: RobotModel, hidden=(30, 15), *, activation: str = "tanh", solver: str = "lbfgs",
                 loss: str = "task", rot_weight_m: float = 1.0, joint_weight_m: float = 1e-4,
                 max_epochs: int = 300, iter_per_epoch: int = 20, patience: int = 15, min_delta: float = 1e-3,
                 validation_fraction: float = 0.15, max_time_s: float | None = None, ik_options: dict | None = None,
                 alpha: float = 0.0, target_model: RobotModel | None = None, geo_n_iter: int = 4,
                 geo_position_only: bool = True, n_threads: int = 1, random_state: int = 0, progress: bool = False):
        self.robot = robot
        self.hidden = hidden
        self.activation = activation
        self.solver = solver
        self.loss = loss
        self.rot_weight_m = rot_weight_m
        self.joint_weight_m = joint_weight_m
        self.max_epochs = max_epochs
        self.iter_per_epoch = iter_per_epoch
        self.patience = patience
        self.min_delta = min_delta
        self.validation_fraction = validation_fraction
        self.max_time_s = max_time_s
        self.ik_options = ik_options
        self.n_threads = n_threads
        self.random_state = random_state
        self.alpha = alpha
        self.target_model = target_model
        self.geo_n_iter = geo_n_iter
        self.geo_position_only = geo_position_only
        self.progress = progress

    # -- sklearn-ish plumbing -------------------------------------------------------------
    @property
    def n_inputs(self) -> int | None:
        return getattr(self, "n_inputs_", None)

    @property
    def n_outputs(self) -> int | None:
        return getattr(self, "n_outputs_", None)

    def is_fitted(self) -> bool:
        return hasattr(self, "layers_")

    def _check_fitted(self) -> None:
        if not self.is_fitted():
            raise NotFittedError(f"{type(self).__name__} is not fitted yet: call fit() first")

    def _checked_params(self) -> dict:
        if not isinstance(self.robot, RobotModel):
            raise InputError(f"robot must be a RobotModel, got {type(self.robot).__name__}")
        try:
            hidden = tuple(self.hidden)
        except TypeError:
            raise InputError(f"hidden must be a sequence of layer sizes, got {self.hidden!r}") from None
        if not hidden:
            raise InputError("hidden must name at least one hidden layer")
        hidden = tuple(_positive_int("hidden layer size", h) for h in hidden)
        if self.activation not in ACTIVATIONS[:3]:
            raise InputError(f"activation must be one of {ACTIVATIONS[:3]}, got {self.activation!r}")
        if self.solver not in SOLVERS:
            raise InputError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.loss not in LOSSES:
            raise InputError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        vf = _number("validation_fraction", self.validation_fraction, positive=True)
        if vf > 0.5:
            raise InputError(f"validation_fraction must be in (0, 0.5], got {self.validation_fraction!r}")
        seed = self.random_state
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InputError(f"random_state must be a non-negative integer, got {seed!r}")
        if self.target_model is not None:
            if not isinstance(self.target_model, RobotModel):
                raise InputError(f"target_model must be a RobotModel or None, got {type(self.target_model).__name__}")
            if self.target_model.dof != self.robot.dof:
                raise InputError(f"target_model has {self.target_model.dof} joints, robot has {self.robot.dof}")
            if not (isinstance(self.geo_n_iter, (int, np.integer)) and 0 <= self.geo_n_iter <= 100):
                raise InputError(f"geo_n_iter must be an integer in 0..100, got {self.geo_n_iter!r}")
        if self.ik_options is not None and not isinstance(self.ik_options, dict):
            raise InputError(f"ik_options must be a dict, got {type(self.ik_options).__name__}")
        return dict(
            hidden=hidden,
            rot_w=_number("rot_weight_m", self.rot_weight_m),
            joint_w=_number("joint_weight_m", self.joint_weight_m, positive=True),
            max_epochs=_positive_int("max_epochs", self.max_epochs),
            iter_per_epoch=_positive_int("iter_per_epoch", self.iter_per_epoch),
            patience=_positive_int("patience", self.patience),
            min_delta=_number("min_delta", self.min_delta),
            vf=vf,
            max_time_s=None if self.max_time_s is None else _number("max_time_s", self.max_time_s, positive=True),
            n_threads=_positive_int("n_threads", self.n_threads),
            alpha=_number("alpha", self.alpha),
            seed=int(seed),
        )

    # -- fit ----------------------------------------------------------------------------
    def fit(self, q_n, T_meas, *, groups=None) -> "BPNNCompensator":
        """Train on commanded joints and the measured tool poses (Algorithm 1).

        Parameters
        ----------
        q_n : array_like, shape (n, dof)
            Commanded joints [rad] (``dof`` = ``robot.dof``).
        T_meas : array_like, shape (n, 4, 4) or (n, 3)
            Measured tool poses ``T_world_tool`` [m] in the world frame of
            ``robot`` (base-registered), or measured tool points [m]
            (position-only, see the module docstring).
        groups : array_like of int, shape (n,) or (n, g), optional
            Rows that share a measurement error share a label, and the
            validation split never separates them: a seeded
            ``validation_fraction`` of the labels of each column is held out;
            validation rows have *all* their labels held out, training rows
            *none*, the other rows are not used. Motion-decomposed data:
            :func:`decomposition_groups` (row ``i`` shares ``T1_i``, column
            ``j`` shares ``T2_j``), so the validation set measures how the
            network does on measurements it has not seen.

        Returns
        -------
        self

        Raises
        ------
        InputError
            Wrong shapes or values, bad hyper-parameters, or fewer than 8 rows
            left after dropping the rows whose IK failed.
        """
        p = self._checked_params()
        robot = self.robot
        data = ik_trick_pairs(robot, q_n, T_meas, **(self.ik_options or {}))
        groups = None if groups is None else _check_groups(groups, data.keep.shape[0])
        n_all, kept = data.keep.shape[0], data.q_m.shape[0]
        if kept < _MIN_ROWS:
            raise InputError(
                f"only {kept} of {n_all} rows have a converged inverse kinematics on the seed's branch; "
                f"need at least {_MIN_ROWS} (are the poses in the robot's base frame, with the right tool?)"
            )
        X, Y = data.q_m, data.dq
        dof = robot.dof

        # scaling
        lo, hi = X.min(axis=0), X.max(axis=0)
        x_off, x_sc = 0.5 * (lo + hi), 0.5 * (hi - lo)
        x_sc = np.where(x_sc > 1e-9, x_sc, 1.0)
        y_off, y_sc = _robust_scale(Y)
        Xs, Ys = (X - x_off) / x_sc, (Y - y_off) / y_sc

        # metric: residual row block C_i (r, dof) applied to the scaled output error
        if self.loss == "task":
            J = jacobian(robot, X).copy()
            J[:, 3:] *= p["rot_w"]
            A = np.concatenate([J, np.broadcast_to(p["joint_w"] * np.eye(dof), (kept, dof, dof))], axis=1)
            L = np.linalg.cholesky(np.swapaxes(A, 1, 2) @ A)  # A^T A = L L^T
            C = np.swapaxes(L, 1, 2) * y_sc[None, None, :]  # r_i = L^T diag(y_sc) (f - y_s)
        else:
            C = None

        # split
        rng = np.random.default_rng(np.random.SeedSequence([p["seed"], 0xB9]))
        it, iv = _split(rng, kept, p["vf"], None if groups is None else groups[data.keep])
        sizes = [dof, *p["hidden"], dof]
        init = _xavier(rng, sizes)

        torch = _torch()
        t0 = time.perf_counter()
        with _ThreadLimit(torch, p["n_threads"]):
            params, hist, reason = self._train(torch, init, Xs, Ys, C, it, iv, p)
        self.train_time_s_ = time.perf_counter() - t0

        acts = [self.activation] * len(p["hidden"]) + ["linear"]
        self.layers_ = [{"W": W, "b": b, "activation": a} for (W, b), a in zip(params, acts)]
        self.x_offset_, self.x_scale_ = x_off, x_sc
        self.y_offset_, self.y_scale_ = y_off, y_sc
        self.n_inputs_ = self.n_outputs_ = dof
        self.position_only_ = data.position_only
        self.n_train_, self.n_val_ = int(it.size), int(iv.size)
        kept_rows = np.flatnonzero(data.keep)
        self.train_rows_, self.val_rows_ = kept_rows[it], kept_rows[iv]
        self.n_dropped_ = int(n_all - kept)
        self.dropped_ = np.flatnonzero(~data.keep)
        self.ik_ = {"n": int(n_all), "kept": int(kept), "not_converged": data.not_converged,
                    "branch_changed": data.branch_changed}
        self.history_ = hist
        self.stop_reason_ = reason
        self._net = None  # torch forward, rebuilt on demand
        return self

    def _train(self, torch, init, Xs, Ys, C, it, iv, p):
        dt = torch.float64
        Xt, Yt = torch.tensor(Xs[it], dtype=dt), torch.tensor(Ys[it], dtype=dt)
        Xv, Yv = torch.tensor(Xs[iv], dtype=dt), torch.tensor(Ys[iv], dtype=dt)
        Ct = None if C is None else torch.tensor(C[it], dtype=dt)
        Cv = None if C is None else torch.tensor(C[iv], dtype=dt)
        params = [(torch.tensor(W, dtype=dt, requires_grad=True), torch.tensor(b, dtype=dt, requires_grad=True))
                  for W, b in init]
        flat = [t for pair in params for t in pair]
        act = self.activation

        def forward(X):
            h = X
            for k, (W, b) in enumerate(params):
                h = h @ W + b
                if k < len(params) - 1:
                    h = _act_torch(torch, h, act)
            return h

        def mse(X, Y, Cm):  # mean squared residual norm, in the metric's units (m² or scaled²)
            e = forward(X) - Y
            if Cm is not None:
                e = torch.einsum("nij,nj->ni", Cm, e)
            return (e * e).sum(dim=1).mean()

        with torch.no_grad():
            zero = torch.zeros_like(Yt)
            e0 = zero - Yt if Ct is None else torch.einsum("nij,nj->ni", Ct, zero - Yt)
            norm = float((e0 * e0).sum(dim=1).mean()) or 1.0

        unit = "m" if C is not None else "scaled"
        hist = {"epoch": [], "train_rms": [], "val_rms": [], "time_s": [], "unit": unit,
                "metric": "first-order pose error (task metric)" if C is not None
                else "error of the scaled dq (1 = the robust spread of dq)"}
        to_unit = 1.0

        def record(epoch, t_start):
            with torch.no_grad():
                tr, va = float(mse(Xt, Yt, Ct)), float(mse(Xv, Yv, Cv))
            hist["epoch"].append(epoch)
            hist["train_rms"].append(math.sqrt(tr) * to_unit)
            hist["val_rms"].append(math.sqrt(va) * to_unit)
            hist["time_s"].append(time.perf_counter() - t_start)
            return va

        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=p["max_epochs"], desc="bpnn", unit="epoch")

        t_start = time.perf_counter()
        best = record(0, t_start)
        best_params = [t.detach().clone() for t in flat]
        best_epoch, reason = 0, "max_epochs"
        best_sig, sig_epoch = best, 0
        if self.solver == "lbfgs":
            opt = torch.optim.LBFGS(flat, lr=1.0, max_iter=p["iter_per_epoch"], history_size=50,
                                    line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15)

            def closure():
                opt.zero_grad()
                loss = mse(Xt, Yt, Ct) / norm
                if p["alpha"] > 0:
                    loss = loss + p["alpha"] * sum((W * W).sum() for W, _ in params)
                loss.backward()
                return loss

            step = lambda: opt.step(closure)  # noqa: E731
        else:
            step = _LMStepper(torch, params, act, Xt, Yt, Ct, norm, alpha=p["alpha"])
        prev_train = None
        try:
            for epoch in range(1, p["max_epochs"] + 1):
                out = step()
                va = record(epoch, t_start)
                tr = hist["train_rms"][-1]
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(train=f"{tr:.3g}{unit}", val=f"{hist['val_rms'][-1]:.3g}{unit}")
                if not math.isfinite(va):
                    reason = "diverged"
                    break
                if va < best:  # the parameters of the best validation epoch are kept
                    best, best_epoch = va, epoch
                    best_params = [t.detach().clone() for t in flat]
                if va < best_sig * (1.0 - p["min_delta"]):  # a real improvement resets the patience
                    best_sig, sig_epoch = va, epoch
                if epoch - sig_epoch >= p["patience"]:
                    reason = "early_stopping"
                    break
                if self.solver == "lm" and out is False:
                    reason = "converged"
                    break
                if prev_train is not None and abs(prev_train - tr) <= 1e-12 * max(tr, 1e-300):
                    reason = "converged"
                    break
                prev_train = tr
                if p["max_time_s"] is not None and time.perf_counter() - t_start > p["max_time_s"]:
                    reason = "max_time_s"
                    break
        finally:
            if bar is not None:
                bar.close()
        hist["best_epoch"] = best_epoch
        hist["best_val_rms"] = math.sqrt(best) * to_unit
        arrays = [t.numpy().astype(np.float64) for t in best_params]
        return [(arrays[2 * k], arrays[2 * k + 1]) for k in range(len(arrays) // 2)], hist, reason

    # -- predict --------------------------------------------------------------------------
    def _torch_forward(self):
        torch = _torch()
        if getattr(self, "_net", None) is None:
            self._net = [(torch.tensor(L["W"]), torch.tensor(L["b"]), L["activation"]) for L in self.layers_]
        return torch, self._net

    def predict(self, q) -> np.ndarray:
        """Joint correction ``Δq`` at nominal targets (torch forward pass, float64).

        Parameters
        ----------
        q : array_like, shape (n, dof)
            Nominal joint targets [rad].

        Returns
        -------
        dq : ndarray, shape (n, dof)
            [rad]; the command is ``q + dq`` (:meth:`command`).

        Raises
        ------
        NotFittedError
            Before :meth:`fit`.
        InputError
            Wrong width or non-finite values.
        """
        self._check_fitted()
        x = check_inputs(q, self.n_inputs_)
        torch, net = self._torch_forward()
        with torch.no_grad():
            h = torch.tensor((x - self.x_offset_) / self.x_scale_, dtype=torch.float64)
            for W, b, a in net:
                h = _act_torch(torch, h @ W + b, a)
            y = h.numpy()
        return y * self.y_scale_ + self.y_offset_

    def command(self, q) -> np.ndarray:
        """The joint command for nominal targets ``q`` [rad], shape (n, dof).

        Model-free (``target_model=None``): ``q + Δq(q)``. With a
        ``target_model`` (``robot`` is then the identified model):
        ``q_g + Δq(q_g)``, ``q_g = geometric_stage(q)``.
        """
        self._check_fitted()
        x = check_inputs(q, self.n_inputs_)
        if self.target_model is not None:
            x = self.geometric_stage(x)
        return x + self.predict(x)

    def geometric_stage(self, q) -> np.ndarray:
        """``q_g``: the identified model's command for the nominal pose of ``q``, shape (n, dof) [rad].

        :func:`trainer.compensation.hybrid_compensate` (chord-Newton,
        ``geo_n_iter`` steps, position-only unless ``geo_position_only`` is
        false) of ``robot`` towards ``fk_tool(target_model, q)``: the same
        graph the ONNX exporter unrolls for the geometric kind. Without a
        ``target_model`` it is ``q`` itself.
        """
        x = check_inputs(q, self.robot.dof if isinstance(self.robot, RobotModel) else None)
        if self.target_model is None:
            return x
        from .compensation import hybrid_compensate

        if not isinstance(self.robot, RobotModel):
            raise InputError("geometric_stage needs the identified model as robot")
        return hybrid_compensate(self.robot, x, target_model=self.target_model, n_iter=int(self.geo_n_iter),
                                 position_only=bool(self.geo_position_only)).q_cmd

    # -- spec -----------------------------------------------------------------------------
    def to_spec(self) -> dict:
        """The ``"mlp"`` spec (docs in ``/work/notes/interfaces.md``): the numbers the ONNX exporter needs.

        ``x_s = (q − x_offset) / x_scale``; each layer ``h = act(h @ W + b)``;
        ``Δq = y_s · y_scale + y_offset`` [rad]; the command is ``q + Δq``.
        """
        self._check_fitted()
        return {
            "kind": "mlp",
            "x_offset": self.x_offset_.copy(),
            "x_scale": self.x_scale_.copy(),
            "layers": [{"W": L["W"].copy(), "b": L["b"].copy(), "activation": L["activation"]} for L in self.layers_],
            "y_offset": self.y_offset_.copy(),
            "y_scale": self.y_scale_.copy(),
            **({} if self.target_model is None else {"geometric_stage": {
                "n_iter": int(self.geo_n_iter), "position_only": bool(self.geo_position_only)}}),
        }

    @classmethod
    def from_spec(cls, spec: dict, robot: RobotModel | None = None,
                  target_model: RobotModel | None = None) -> "BPNNCompensator":
        """A fitted compensator that predicts from ``spec`` (no training history).

        A spec with a ``"geometric_stage"`` needs ``robot`` (the identified
        model) and ``target_model`` (the nominal one), or :meth:`command`
        would silently skip the geometric stage.
        """
        s = check_mlp_spec(spec)
        stage = spec.get("geometric_stage")
        if stage is not None and (robot is None or target_model is None):
            raise InputError("spec has a geometric_stage: give robot (the identified model) and target_model (nominal)")
        dof = s["x_offset"].shape[0]
        if s["y_offset"].shape[0] != dof:
            raise InputError(
                f"spec: a BPNN maps {dof} joints to {dof} corrections, got {s['y_offset'].shape[0]} outputs"
            )
        if robot is not None and robot.dof != dof:
            raise InputError(f"spec has {dof} joints, robot {robot.name} has {robot.dof}")
        hidden = tuple(L["W"].shape[1] for L in s["layers"][:-1])
        acts = {L["activation"] for L in s["layers"][:-1]}
        kw = {} if stage is None else dict(target_model=target_model, geo_n_iter=int(stage["n_iter"]),
                                           geo_position_only=bool(stage["position_only"]))
        est = cls(robot, hidden=hidden or (1,), activation=acts.pop() if len(acts) == 1 else "tanh", **kw)
        est.layers_ = s["layers"]
        est.x_offset_, est.x_scale_ = s["x_offset"], s["x_scale"]
        est.y_offset_, est.y_scale_ = s["y_offset"], s["y_scale"]
        est.n_inputs_ = est.n_outputs_ = dof
        est._net = None
        return est


class _LMStepper:
    """One Levenberg–Marquardt step per call (Marquardt's diagonal scaling, adaptive λ).

    The residual of row ``i`` is ``C_i (f(x_i) − y_i)`` (``C_i`` = identity for the
    joint loss). Its Jacobian with respect to every weight is built in closed
    form: the output metric ``C_i`` is back-propagated through the layers, so
    ``∂r/∂W_l[a, b] = a_{l−1}[a] · δ_l[:, b]`` and ``∂r/∂b_l = δ_l``.
    """

    _CHUNK = 2048

    def __init__(self, torch, params, activation, X, Y, C, norm, alpha: float = 0.0):
        self.torch, self.params, self.act = torch, params, activation
        self.X, self.Y, self.C, self.norm = X, Y, C, norm
        self.lam = 1e-3
        self.P = sum(W.numel() + b.numel() for W, b in params)
        # the L2 penalty alpha * |W|^2 on the normalised mean loss, as a sum of squares
        self.rho = float(alpha) * X.shape[0] * float(norm)
        self.wmask = torch.cat([torch.full((t.numel(),), float(k == 0), dtype=torch.float64)
                                for W, b in params for k, t in enumerate((W, b))])

    def _flat(self):
        return self.torch.cat([t.detach().reshape(-1) for W, b in self.params for t in (W, b)])

    def _set(self, theta):
        i = 0
        with self.torch.no_grad():
            for W, b in self.params:
                for t in (W, b):
                    n = t.numel()
                    t.copy_(theta[i:i + n].view_as(t))
                    i += n

    def _cost(self, X, Y, C):
        h = X
        for k, (W, b) in enumerate(self.params):
            h = h @ W + b
            if k < len(self.params) - 1:
                h = _act_torch(self.torch, h, self.act)
        e = h - Y
        if C is not None:
            e = self.torch.einsum("nij,nj->ni", C, e)
        return e

    def _normal_equations(self):
        torch = self.torch
        P = self.P
        G = torch.zeros((P, P), dtype=torch.float64)
        g = torch.zeros(P, dtype=torch.float64)
        k_out = self.Y.shape[1]
        for s in range(0, self.X.shape[0], self._CHUNK):
            X = self.X[s:s + self._CHUNK]
            Y = self.Y[s:s + self._CHUNK]
            C = None if self.C is None else self.C[s:s + self._CHUNK]
            m = X.shape[0]
            # forward, keeping activations
            acts, zs = [X], []
            h = X
            for k, (W, b) in enumerate(self.params):
                z = h @ W + b
                zs.append(z)
                h = _act_torch(torch, z, self.act) if k < len(self.params) - 1 else z
                acts.append(h)
            e = h - Y
            if C is None:
                delta = torch.eye(k_out, dtype=torch.float64).expand(m, k_out, k_out)
                r = e
            else:
                delta = C
                r = torch.einsum("nij,nj->ni", C, e)
            rows = delta.shape[1]
            blocks = []
            for k in range(len(self.params) - 1, -1, -1):
                W, b = self.params[k]
                a_prev = acts[k]
                # dr/dW_k[a, b] = a_prev[a] * delta[:, :, b]
                blocks.append((torch.einsum("na,nrb->nrab", a_prev, delta).reshape(m, rows, -1), delta))
                if k > 0:
                    d = _act_grad_torch(torch, zs[k - 1], acts[k], self.act)
                    delta = torch.einsum("nrb,ab->nra", delta, W.detach()) * d[:, None, :]
            Jr = torch.cat([t for jw, jb in reversed(blocks) for t in (jw, jb)], dim=2).reshape(m * rows, P)
            G += Jr.T @ Jr
            g += Jr.T @ r.reshape(-1)
        return G, g

    def _total(self, theta, e) -> float:
        pen = self.rho * float((self.wmask * theta * theta).sum()) if self.rho > 0 else 0.0
        return float((e * e).sum()) + pen

    def __call__(self):
        torch = self.torch
        with torch.no_grad():
            theta = self._flat()
            cost = self._total(theta, self._cost(self.X, self.Y, self.C))
            G, g = self._normal_equations()
            if self.rho > 0:
                G = G + torch.diag(self.rho * self.wmask)
                g = g + self.rho * self.wmask * theta
            diag = torch.diagonal(G).clone() + 1e-12
            while self.lam < 1e10:
                A = G + self.lam * torch.diag(diag)
                step = torch.linalg.solve(A, g)
                self._set(theta - step)
                new = self._total(theta - step, self._cost(self.X, self.Y, self.C))
                if math.isfinite(new) and new < cost:
                    self.lam = max(self.lam * 0.1, 1e-12)
                    return True
                self.lam *= 10.0
            self._set(theta)
            return False
