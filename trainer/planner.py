"""Active-learning measurement planner (hybrid-gpr paper, section II-C, Algorithm 1, III-C/E).

A session calibrates the residual of one sub-workspace with as few tracker
measurements as possible:

1. **Candidates** ``S``: a low-discrepancy grid over a joint-space box
   (:func:`candidate_grid`: scrambled Halton points, keeping the admissible
   ones -- tool above the floor, away from the wrist singularity, as
   :meth:`trainer.simulator.SimulatedRobot.admissible`), or a list of joint
   configurations from a file.
2. **Initial points**: ``n_init`` (default 5, the paper's) points of a
   Halton sequence over the candidates' box, each snapped to the nearest
   candidate (III-C: Halton beats random initialisation).
3. **Iteration**: fit the GPR (:class:`trainer.gpr.GPRResidual`) to the
   residuals measured so far, predict the latent position std ``sigma`` over
   ``S``, measure next the unmeasured candidate of largest ``sigma``.
4. **Stop** when the spread of the uncertainty, ``std(sigma over S)``, no
   longer changes (III-E): over the last ``window`` steps it moved by at most
   ``tol`` times its current value, i.e. with ``s`` the spreads in step order,
   ``max(s[-window-1:]) - min(s[-window-1:]) <= tol * s[-1]`` (defaults 3
   and 0.1). The paper warns that the spread can pause while the model still
   improves (V-A), so one step is too short; and the rule is not tested
   before ``min_points`` measurements (default 20; the paper's sessions
   stopped at 19 to 26): on the simulated KR300 the spread shows such false
   plateaus at 13-17 measurements, while the hyper-parameters still jump
   from step to step (bench/gpr-results.md). ``max_points`` caps the session.

Residuals are ``y = p_measured - p_model(q)`` with ``p_model`` the identified
geometric model (``Calibration.world_model()``, so the measurements must be
in the calibration's frame) or the nominal model (model-free). Pose / smr3
measurements add the orientation residual ``rotvec(R_meas R_model^T)`` [rad]
(6 outputs) unless ``position_only``; ``sigma`` is always the position part.

The session is a JSON file (:meth:`PlanSession.save`, written atomically), so
the person at the tracker can stop and resume: ``init`` -> measure -> ``add``
-> ``next`` -> ... -> ``status`` (``edgecomp plan``). File units: joints in
degrees, lengths in mm. Format (``"kind": "edgecomp.plan"``, ``"format": 1``)::

    {"robot": name, "robot_sha256": of the nominal robot, "nominal_robot": {robot file keys},
     "model": {"source": "calibration" | "nominal", "calibration": {"path", "sha256", "frame"} | null,
               "robot": {robot file keys of the model the residuals are taken against}},
     "region": {"source", "bounds_deg"} | null, "candidates_file": {"path", "sha256"} | null,
     "settings": {n_init, window, tol, min_points, max_points, seed, ard, n_restarts, position_only},
     "candidates_deg": [[q1..qN], ...], "init": [candidate indices],
     "measured": [{"q_deg", "p_mm", "R" (3x3, optional), "sigma_mm", "candidate", "source", "line"}],
     "history": [{"n", "sigma_max_mm", "sigma_spread_mm", "next", "kernel"[, "true_mean_mm", "true_max_mm"]}],
     "stopped": bool, "stop_reason": str | null, "simulator": {...} | null}

The residuals are recomputed from ``measured`` and the embedded model when
a session is loaded: the file holds the measurements, not derived numbers.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from runtime.errors import InputError
from runtime.fileio import atomic_write_text
from runtime.kinematics import fk_point, fk_tool
from runtime.measurements import Measurements
from runtime.robot import RobotModel, robot_from_dict, robot_to_dict
from runtime.transforms import rotvec_from_matrix

from .calibration import error_stats
from .gpr import GPRResidual, matern15
from .residual import scaling_from_data

__all__ = [
    "PlanSettings",
    "PlanSession",
    "candidate_grid",
    "halton_initial",
    "spread_settled",
    "hybrid_errors",
    "file_sha256",
    "truth_on_holdout",
    "run_auto",
    "FORMAT",
]

FORMAT = 1
MATCH_TOL_DEG = 1e-4  # a measured row within this of a candidate (every joint) is that candidate
_REPEAT_TOL_DEG = 1e-6


@dataclass(frozen=True)
class PlanSettings:
    """Settings of an active-learning session.

    Attributes
    ----------
    n_init : int
        Initial points from the Halton sequence (paper: 5).
    window : int
        Steps over which the sigma spread must settle before stopping (>= 1; default 3).
    tol : float
        Allowed relative change of the spread over the window (default 0.1).
    min_points : int
        The stopping rule is not tested before this many measurements (default 20).
    max_points : int
        Hard cap on the number of measurements.
    seed : int
        Seed of the Halton sequences and of the GPR optimizer restarts.
    ard : bool
        One GPR length scale per joint.
    n_restarts : int
        GPR optimizer restarts.
    position_only : bool
        Ignore orientations of pose / smr3 data (3 outputs).
    """

    n_init: int = 5
    window: int = 3
    tol: float = 0.1
    min_points: int = 20
    max_points: int = 60
    seed: int = 0
    ard: bool = True
    n_restarts: int = 2
    position_only: bool = False

    def __post_init__(self):
        for name, lo in (("n_init", 1), ("window", 1), ("min_points", 0), ("max_points", 1), ("seed", 0),
                         ("n_restarts", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise InputError(f"{name}: must be an integer >= {lo}, got {v!r}")
        if isinstance(self.tol, bool) or not isinstance(self.tol, (int, float)) or not (math.isfinite(self.tol) and self.tol > 0):
            raise InputError(f"tol: must be a positive number, got {self.tol!r}")
        if self.max_points < self.n_init:
            raise InputError(f"max_points ({self.max_points}) must be at least n_init ({self.n_init})")
        for name in ("ard", "position_only"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name}: must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_json(cls, d, where: str) -> "PlanSettings":
        if not isinstance(d, dict):
            raise InputError(f"{where}: key 'settings': expected an object")
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise InputError(f"{where}: key 'settings': unknown key(s) {sorted(unknown)}")
        return cls(**d)


# ---------------------------------------------------------------------------
# candidates, initial points, the stopping rule
# ---------------------------------------------------------------------------


def candidate_grid(robot: RobotModel, bounds, n: int, *, seed: int = 0, admissible=None) -> np.ndarray:
    """A low-discrepancy candidate grid ``S`` over a joint-space box.

    Scrambled Halton points (``scipy.stats.qmc.Halton``, seeded) in the box,
    keeping the admissible ones in sequence order until ``n`` are found.

    Parameters
    ----------
    robot : RobotModel
    bounds : array_like, shape (dof, 2)
        Per-joint ``[low, high]`` [rad] (``Region.bounds(robot)``).
    n : int
        Number of candidates.
    seed : int
    admissible : callable, optional
        ``admissible(q) -> (m,) bool``; default
        ``SimulatedRobot(robot).admissible`` (nominal geometry: tool above
        the floor, wrist away from its singularity).

    Returns
    -------
    S : ndarray, shape (n, dof) [rad]

    Raises
    ------
    InputError
        Fewer than 0.5 % of the box is admissible.
    """
    from scipy.stats import qmc

    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (robot.dof, 2) or not np.all(b[:, 0] <= b[:, 1]):
        raise InputError(f"bounds must have shape ({robot.dof}, 2) with low <= high")
    n = int(n)
    if n < 1:
        raise InputError(f"number of candidates must be >= 1, got {n}")
    if admissible is None:
        from .simulator import SimulatedRobot

        admissible = SimulatedRobot(robot).admissible
    gen = qmc.Halton(d=robot.dof, scramble=True, seed=int(seed))
    out, got, tried = [], 0, 0
    while got < n:
        m = max(256, 2 * (n - got))
        q = b[:, 0] + gen.random(m) * (b[:, 1] - b[:, 0])
        tried += m
        keep = q[admissible(q)][: n - got]
        out.append(keep)
        got += keep.shape[0]
        if got < n and tried > 200 * max(n, 50) and got < 0.005 * tried:
            raise InputError(
                "the region: fewer than 0.5 % of its configurations keep the tool above the floor and "
                "away from the wrist singularity; choose a larger region"
            )
    return np.concatenate(out, axis=0)


def halton_initial(candidates: np.ndarray, n_init: int, *, seed: int = 0) -> np.ndarray:
    """Indices of the ``n_init`` initial points: Halton points snapped to the candidates.

    The first ``n_init`` points of a scrambled Halton sequence over the
    candidates' bounding box; each is replaced by the nearest candidate not
    yet chosen (distance in box-normalised coordinates).

    Returns
    -------
    idx : ndarray of int, shape (min(n_init, m),)
    """
    from scipy.stats import qmc

    S = np.asarray(candidates, dtype=np.float64)
    m, dof = S.shape
    lo, hi = S.min(axis=0), S.max(axis=0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    u = (S - lo) / span
    h = qmc.Halton(d=dof, scramble=True, seed=int(seed)).random(min(n_init, m))
    taken = np.zeros(m, dtype=bool)
    idx = []
    for p in h:
        d2 = np.sum((u - p) ** 2, axis=1)
        d2[taken] = np.inf
        i = int(np.argmin(d2))
        taken[i] = True
        idx.append(i)
    return np.array(idx, dtype=int)


def spread_settled(spreads, window: int, tol: float) -> bool:
    """The stopping rule: the last ``window + 1`` spreads lie within ``tol * spreads[-1]``.

    Parameters
    ----------
    spreads : sequence of float
        ``std(sigma over S)`` after each step, in step order (same unit).
    window : int
    tol : float
        Relative.
    """
    s = np.asarray(spreads, dtype=np.float64)
    if s.size < window + 1:
        return False
    w = s[-(window + 1):]
    return bool(w.max() - w.min() <= tol * s[-1])


def hybrid_errors(p_true, model: RobotModel, residual, q) -> np.ndarray:
    """TRUE position error of the hybrid model ``|p_true - (p_model(q) + residual(q)[:, :3])|``, (n,) [m]."""
    p = fk_point(model, q)
    if residual is not None:
        p = p + residual.predict(q)[:, :3]
    return np.linalg.norm(np.asarray(p_true) - p, axis=1)


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None


# ---------------------------------------------------------------------------
# the session
# ---------------------------------------------------------------------------


def _rows_json(a, nd=None):
    a = np.asarray(a, dtype=np.float64)
    return a.tolist() if nd is None else np.round(a, nd).tolist()


class PlanSession:
    """One active-learning session (mutable state; saved as JSON).

    Create with :meth:`create` or :meth:`load`; feed measurements with
    :meth:`add`; ask for the next configurations with :meth:`propose`.

    Attributes
    ----------
    nominal : RobotModel
    model : RobotModel
        The geometric model the residuals are taken against (world frame).
    candidates : ndarray, shape (m, dof) [rad]
    init : ndarray of int
        Candidate indices of the initial points.
    settings : PlanSettings
    history : list of dict
    stopped : bool
    stop_reason : str or None
    """

    def __init__(self, *, nominal, model, candidates, init, settings, model_info, region=None,
                 candidates_file=None, measured=None, history=None, stopped=False, stop_reason=None,
                 simulator=None, created=None, source="<session>"):
        self.nominal = nominal
        self.model = model
        self.candidates = np.asarray(candidates, dtype=np.float64)
        self.init = np.asarray(init, dtype=int)
        self.settings = settings
        self.model_info = model_info
        self.region = region
        self.candidates_file = candidates_file
        self.measured = list(measured or [])
        self.history = list(history or [])
        self.stopped = bool(stopped)
        self.stop_reason = stop_reason
        self.simulator = simulator
        self.created = created or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        self.source = source
        self._x_scaling = scaling_from_data(self.candidates)

    # -- construction ---------------------------------------------------------------
    @classmethod
    def create(cls, nominal: RobotModel, candidates, *, settings: PlanSettings = PlanSettings(), calibration=None,
               calibration_path=None, region=None, candidates_file=None, simulator=None) -> "PlanSession":
        """A new session.

        Parameters
        ----------
        nominal : RobotModel
        candidates : array_like, shape (m, dof) [rad]
            The candidate set ``S`` (:func:`candidate_grid` or a file).
        settings : PlanSettings
        calibration : trainer.calibration.Calibration, optional
            Geometric model of the residuals (its ``world_model()``); nominal otherwise.
        calibration_path : str or Path, optional
            Where the calibration came from (recorded with its SHA-256).
        region : dict, optional
            ``{"source", "bounds_deg"}`` recorded for information.
        candidates_file : str or Path, optional
            The candidate list file (recorded with its SHA-256).
        simulator : dict, optional
            Description of the simulated robot (``plan auto``).

        Raises
        ------
        InputError
            Candidates of the wrong width or outside the joint limits, a
            calibration of another robot.
        """
        S = np.asarray(candidates, dtype=np.float64)
        if S.ndim != 2 or S.shape[1] != nominal.dof or S.shape[0] == 0:
            raise InputError(f"candidates: expected shape (m, {nominal.dof}), got {S.shape}")
        if not np.isfinite(S).all():
            raise InputError("candidates: not finite")
        bad = ~nominal.within_limits(S)
        if bad.any():
            where = candidates_file or "candidates"
            raise InputError(
                f"{where}: candidate row {int(np.flatnonzero(bad)[0]) + 1} is outside the joint limits of {nominal.name}"
            )
        if calibration is not None:
            if calibration.nominal.sha256() != nominal.sha256():
                raise InputError(
                    f"{calibration_path or 'calibration'}: is a calibration of {calibration.nominal.name} "
                    f"(robot file sha256 {calibration.nominal.sha256()[:12]}…), not of this {nominal.name} "
                    f"(sha256 {nominal.sha256()[:12]}…)"
                )
            model = calibration.world_model()
            info = {
                "source": "calibration",
                "calibration": {
                    "path": None if calibration_path is None else str(calibration_path),
                    "sha256": None if calibration_path is None else file_sha256(calibration_path),
                    "frame": calibration.frame,
                },
            }
        else:
            model = nominal
            info = {"source": "nominal", "calibration": None}
        cf = None
        if candidates_file is not None:
            cf = {"path": str(candidates_file), "sha256": file_sha256(candidates_file)}
        init = halton_initial(S, settings.n_init, seed=settings.seed)
        return cls(nominal=nominal, model=model, candidates=S, init=init, settings=settings, model_info=info,
                   region=region, candidates_file=cf, simulator=simulator)

    # -- measurements ----------------------------------------------------------------
    @property
    def n_measured(self) -> int:
        return len(self.measured)

    @property
    def n_outputs(self) -> int:
        if self.settings.position_only or not self.measured:
            return 3
        return 6 if all("R" in r for r in self.measured) else 3

    def measured_q(self) -> np.ndarray:
        """Joints of the measured rows, (n, dof) [rad]."""
        if not self.measured:
            return np.zeros((0, self.nominal.dof))
        return np.deg2rad(np.array([r["q_deg"] for r in self.measured], dtype=np.float64))

    def measured_candidates(self) -> np.ndarray:
        """Candidate indices already measured (rows that matched a candidate)."""
        return np.array(sorted({r["candidate"] for r in self.measured if r["candidate"] is not None}), dtype=int)

    def residuals(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q (n, dof) [rad], y (n, k))``: joints and residuals to the model [m, rad]."""
        q = self.measured_q()
        p = np.array([r["p_mm"] for r in self.measured], dtype=np.float64).reshape(-1, 3) * 1e-3
        T = fk_tool(self.model, q)
        y = p - T[:, :3, 3]
        if self.n_outputs == 6:
            R = np.array([r["R"] for r in self.measured], dtype=np.float64)
            y = np.concatenate([y, rotvec_from_matrix(R @ np.swapaxes(T[:, :3, :3], 1, 2))], axis=1)
        return q, y

    def add_measurements(self, meas: Measurements, *, allow_repeat: bool = False) -> dict:
        """Append measured rows (no refit); returns ``{"added", "matched", "off_grid"}``.

        Raises
        ------
        InputError
            Wrong number of joints, distance data, or (without ``allow_repeat``)
            a row whose joints repeat an already measured row; names the file
            and line.
        """
        src = meas.source or "<measurements>"
        if meas.dof != self.nominal.dof:
            raise InputError(
                f"{src}: has joint columns q1..q{meas.dof} but {self.nominal.name} has {self.nominal.dof} joints"
            )
        if meas.kind == "distance":
            raise InputError(f"{src}: distance (draw-wire) data cannot train the position residual; "
                             "measure points (x, y, z) or poses")
        q_deg = np.rad2deg(meas.q)
        S_deg = np.rad2deg(self.candidates)
        old = np.array([r["q_deg"] for r in self.measured], dtype=np.float64).reshape(-1, self.nominal.dof)
        rows, matched, off = [], 0, 0
        for i in range(len(meas)):
            line = int(meas.lines[i]) if meas.lines is not None else i + 2
            if not allow_repeat:
                prev = np.vstack([old] + [np.array(r["q_deg"])[None] for r in rows]) if rows else old
                if prev.size and np.any(np.max(np.abs(prev - q_deg[i]), axis=1) <= _REPEAT_TOL_DEG):
                    raise InputError(
                        f"{src}:{line}: these joints were already measured in this session "
                        "(the same file added twice?); pass --allow-repeat to add a repeated measurement"
                    )
            dev = np.max(np.abs(S_deg - q_deg[i]), axis=1)
            j = int(np.argmin(dev))
            cand = j if dev[j] <= MATCH_TOL_DEG else None
            matched += cand is not None
            off += cand is None
            row = {
                "q_deg": q_deg[i].tolist(),
                "p_mm": (meas.p[i] * 1e3).tolist(),
                "sigma_mm": float(meas.sigma[i] * 1e3),
                "candidate": cand,
                "source": src,
                "line": line,
            }
            if meas.R is not None:
                row["R"] = meas.R[i].tolist()
            rows.append(row)
        self.measured.extend(rows)
        return {"added": len(rows), "matched": matched, "off_grid": off}

    # -- the model ------------------------------------------------------------------------
    def fit(self) -> GPRResidual:
        """The GPR on every measured row (deterministic for the same rows and seed)."""
        if self.n_measured < 1:
            raise InputError("no measurements yet: measure the initial points and add them first")
        q, y = self.residuals()
        s = self.settings
        gpr = GPRResidual(ard=s.ard, n_restarts_optimizer=s.n_restarts, x_scaling=self._x_scaling,
                          random_state=s.seed)
        return gpr.fit(q, y)

    def sigma_map(self, gpr: GPRResidual) -> np.ndarray:
        """Latent position std over the candidates, shape (m,) [m]."""
        return gpr.predict(self.candidates, return_std=True)[1][:, 0]

    def _free(self) -> np.ndarray:
        free = np.ones(self.candidates.shape[0], dtype=bool)
        free[self.measured_candidates()] = False
        return free

    def pending_init(self) -> np.ndarray:
        """Initial points not measured yet (candidate indices)."""
        done = set(self.measured_candidates().tolist())
        return np.array([i for i in self.init if int(i) not in done], dtype=int)

    def in_init_phase(self) -> bool:
        return self.n_measured < self.settings.n_init and self.pending_init().size > 0

    def propose(self, count: int = 1, *, gpr: GPRResidual | None = None) -> np.ndarray:
        """Candidate indices to measure next.

        During the initial phase, the initial points not measured yet. Then
        the unmeasured candidate of largest sigma; for ``count > 1`` the
        following ones maximise the sigma that remains once the previous
        picks are measured (the GP variance does not depend on the measured
        values, so this is exact for the current hyper-parameters). Empty
        once the session has stopped or every candidate is measured.
        """
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise InputError(f"count must be an integer >= 1, got {count!r}")
        if self.in_init_phase():
            return self.pending_init()[:count]
        if self.stopped:
            return np.zeros(0, dtype=int)
        free = self._free()
        if not free.any():
            return np.zeros(0, dtype=int)
        gpr = gpr if gpr is not None else self.fit()
        sig = self.sigma_map(gpr)
        picks = [int(np.argmax(np.where(free, sig, -np.inf)))]
        if count > 1:
            xs = (self.candidates - gpr.x_offset_) / gpr.x_scale_
            X = [(self.measured_q() - gpr.x_offset_) / gpr.x_scale_]
            free[picks[0]] = False
            for _ in range(min(count, int(free.sum()) + 1) - 1):
                Xa = np.vstack(X + [xs[picks]])
                K = matern15(Xa, Xa, gpr.length_scale_, gpr.signal_var_) + (gpr.noise_var_ + 1e-10) * np.eye(len(Xa))
                Ks = matern15(xs, Xa, gpr.length_scale_, gpr.signal_var_)
                L = np.linalg.cholesky(K)
                V = np.linalg.solve(L, Ks.T)
                v = gpr.signal_var_ - np.sum(V * V, axis=0)
                i = int(np.argmax(np.where(free, v, -np.inf)))
                picks.append(i)
                free[i] = False
        return np.array(picks, dtype=int)

    # -- one step -----------------------------------------------------------------------
    def step(self, *, truth=None, gpr: GPRResidual | None = None) -> dict | None:
        """Fit, record the history entry for the current number of measurements, check the stop.

        Parameters
        ----------
        truth : callable, optional
            ``truth(gpr) -> {"mean_mm", "max_mm", ...}``: TRUE error of the
            hybrid model on held-out targets (simulator only).

        Returns
        -------
        dict or None
            The history entry; None while the initial points are incomplete.
        """
        if self.in_init_phase():
            return None
        gpr = gpr if gpr is not None else self.fit()
        sig = self.sigma_map(gpr)
        free = self._free()
        nxt = int(np.argmax(np.where(free, sig, -np.inf))) if free.any() else None
        entry = {
            "n": self.n_measured,
            "sigma_max_mm": float(sig.max() * 1e3),
            "sigma_spread_mm": float(sig.std() * 1e3),
            "next": nxt,
            "kernel": gpr.describe(),
        }
        if truth is not None:
            t = truth(gpr)
            entry["true_mean_mm"] = float(t["mean_mm"])
            entry["true_max_mm"] = float(t["max_mm"])
        if self.history and self.history[-1]["n"] == entry["n"]:
            self.history[-1] = entry
        else:
            self.history.append(entry)
        if not self.stopped:
            s = self.settings
            spreads = [h["sigma_spread_mm"] for h in self.history]
            if self.n_measured >= s.min_points and spread_settled(spreads, s.window, s.tol):
                self.stopped = True
                self.stop_reason = (
                    f"sigma spread settled: changed by at most {s.tol:g} (relative) over the last {s.window} steps"
                )
            elif self.n_measured >= s.max_points:
                self.stopped = True
                self.stop_reason = f"max_points ({s.max_points}) reached"
            elif nxt is None:
                self.stopped = True
                self.stop_reason = "every candidate is measured"
        return entry

    def add(self, meas: Measurements, *, allow_repeat: bool = False, truth=None) -> dict:
        """:meth:`add_measurements` then :meth:`step`; returns ``{"added", "matched", "off_grid", "entry"}``."""
        info = self.add_measurements(meas, allow_repeat=allow_repeat)
        info["entry"] = self.step(truth=truth)
        return info

    # -- file ---------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "kind": "edgecomp.plan",
            "created": self.created,
            "robot": self.nominal.name,
            "robot_sha256": self.nominal.sha256(),
            "nominal_robot": robot_to_dict(self.nominal),
            "model": {**self.model_info, "robot": robot_to_dict(self.model)},
            "region": self.region,
            "candidates_file": self.candidates_file,
            "settings": asdict(self.settings),
            "candidates_deg": _rows_json(np.rad2deg(self.candidates)),
            "init": [int(i) for i in self.init],
            "measured": self.measured,
            "history": self.history,
            "stopped": self.stopped,
            "stop_reason": self.stop_reason,
            "simulator": self.simulator,
        }

    def save(self, path, *, force: bool = False) -> Path:
        """Write the session atomically (``force``: replace an existing file)."""
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n", force=force)

    @classmethod
    def load(cls, path) -> "PlanSession":
        """Read a session file; a bad file raises :class:`InputError` naming it and the key."""
        path = Path(path)
        where = str(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{where}: session file not found (create it with 'edgecomp plan init')") from None
        except UnicodeDecodeError:
            raise InputError(f"{where}: not UTF-8 text") from None
        except json.JSONDecodeError as e:
            raise InputError(f"{where}:{e.lineno}: invalid JSON: {e.msg}") from None
        except OSError as e:
            raise InputError(f"{where}: cannot read: {e.strerror}") from None
        return cls.from_json(d, source=where)

    @classmethod
    def from_json(cls, d, *, source: str = "<session>") -> "PlanSession":
        w = source
        if not isinstance(d, dict) or d.get("kind") != "edgecomp.plan":
            raise InputError(f"{w}: not an edgecomp plan session (key 'kind' is not \"edgecomp.plan\")")
        if d.get("format") != FORMAT:
            raise InputError(f"{w}: key 'format': unsupported session format {d.get('format')!r} (expected {FORMAT})")
        for key in ("nominal_robot", "model", "settings", "candidates_deg", "init", "measured", "history"):
            if key not in d:
                raise InputError(f"{w}: missing key '{key}'")
        nominal = robot_from_dict(d["nominal_robot"], source=f"{w}: key 'nominal_robot'")
        if nominal.sha256() != d.get("robot_sha256"):
            raise InputError(f"{w}: key 'robot_sha256' does not match the embedded nominal robot (edited file?)")
        m = d["model"]
        if not isinstance(m, dict) or "robot" not in m:
            raise InputError(f"{w}: key 'model': expected an object with 'robot'")
        model = robot_from_dict(m["robot"], source=f"{w}: key 'model.robot'")
        info = {k: v for k, v in m.items() if k != "robot"}
        settings = PlanSettings.from_json(d["settings"], w)
        try:
            S = np.deg2rad(np.array(d["candidates_deg"], dtype=np.float64))
        except (TypeError, ValueError):
            raise InputError(f"{w}: key 'candidates_deg': expected rows of {nominal.dof} numbers") from None
        if S.ndim != 2 or S.shape[1] != nominal.dof or not np.isfinite(S).all():
            raise InputError(f"{w}: key 'candidates_deg': expected rows of {nominal.dof} finite numbers")
        init = np.asarray(d["init"])
        if init.ndim != 1 or (init.size and (init.dtype.kind not in "iu" or init.min() < 0 or init.max() >= len(S))):
            raise InputError(f"{w}: key 'init': expected candidate indices")
        measured = d["measured"]
        if not isinstance(measured, list):
            raise InputError(f"{w}: key 'measured': expected a list")
        for i, r in enumerate(measured):
            _check_row(r, nominal.dof, f"{w}: key 'measured[{i}]'", len(S))
        history = d["history"]
        if not isinstance(history, list) or not all(isinstance(h, dict) and "sigma_spread_mm" in h and "n" in h for h in history):
            raise InputError(f"{w}: key 'history': expected a list of steps with 'n' and 'sigma_spread_mm'")
        return cls(nominal=nominal, model=model, candidates=S, init=init, settings=settings, model_info=info,
                   region=d.get("region"), candidates_file=d.get("candidates_file"), measured=measured,
                   history=history, stopped=bool(d.get("stopped", False)), stop_reason=d.get("stop_reason"),
                   simulator=d.get("simulator"), created=d.get("created"), source=w)

    # -- reporting ----------------------------------------------------------------------
    def status(self) -> dict:
        """Machine-readable summary (no refit)."""
        return {
            "robot": self.nominal.name,
            "robot_sha256": self.nominal.sha256(),
            "model": self.model_info,
            "n_candidates": int(self.candidates.shape[0]),
            "n_measured": self.n_measured,
            "n_init": self.settings.n_init,
            "pending_init": [int(i) for i in self.pending_init()] if self.in_init_phase() else [],
            "settings": asdict(self.settings),
            "history": self.history,
            "stopped": self.stopped,
            "stop_reason": self.stop_reason,
        }

    def history_table(self) -> str:
        """The history as a text table (mm)."""
        truth = any("true_mean_mm" in h for h in self.history)
        head = f"{'n':>4}  {'sigma max':>10}  {'sigma spread':>12}"
        if truth:
            head += f"  {'TRUE mean':>10}  {'TRUE max':>9}"
        lines = [head + "   [mm]"]
        for h in self.history:
            s = f"{h['n']:>4}  {h['sigma_max_mm']:>10.4f}  {h['sigma_spread_mm']:>12.5f}"
            if truth:
                s += f"  {h.get('true_mean_mm', float('nan')):>10.4f}  {h.get('true_max_mm', float('nan')):>9.4f}"
            lines.append(s)
        return "\n".join(lines)


def _check_row(r, dof: int, where: str, n_cand: int) -> None:
    if not isinstance(r, dict):
        raise InputError(f"{where}: expected an object")
    for key, n in (("q_deg", dof), ("p_mm", 3)):
        v = r.get(key)
        if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
            raise InputError(f"{where}: key '{key}': expected {n} finite numbers")
    if "R" in r:
        R = np.asarray(r["R"], dtype=np.float64) if isinstance(r["R"], list) else None
        if R is None or R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise InputError(f"{where}: key 'R': expected a 3x3 rotation matrix")
    c = r.get("candidate")
    if c is not None and not (isinstance(c, int) and 0 <= c < n_cand):
        raise InputError(f"{where}: key 'candidate': expected a candidate index or null")


def truth_on_holdout(sim, model: RobotModel, q_hold) -> "callable":
    """``truth(gpr)`` for :meth:`PlanSession.step`: TRUE hybrid error on held-out targets (simulator)."""
    p_true = sim.true_point(q_hold)
    p_model = fk_point(model, q_hold)

    def truth(gpr):
        return error_stats(np.linalg.norm(p_true - p_model - gpr.predict(q_hold)[:, :3], axis=1))

    return truth



def run_auto(session: PlanSession, sim, *, rng: np.random.Generator, kind: str = "point", truth=None,
             on_step=None, max_steps: int | None = None) -> PlanSession:
    """Run a session to its stop against a simulated robot (``edgecomp plan auto``).

    Measures the initial points together, then one proposed candidate per
    step (:meth:`PlanSession.propose`), calling :meth:`PlanSession.add`
    after each measurement, until the session stops.

    Parameters
    ----------
    session : PlanSession
        Modified in place and returned.
    sim : trainer.simulator.SimulatedRobot
    rng : numpy.random.Generator
        Measurement noise.
    kind : {"point", "pose", "smr3"}
    truth : callable, optional
        ``truth(gpr)``, e.g. :func:`truth_on_holdout`.
    on_step : callable, optional
        ``on_step(entry)`` after every recorded history entry.
    max_steps : int, optional
        Stop the loop after this many measurements (safety; the session's
        ``max_points`` applies anyway).
    """
    cap = session.settings.max_points if max_steps is None else int(max_steps)
    while not session.stopped and session.n_measured < cap:
        idx = session.propose(session.settings.n_init if session.in_init_phase() else 1)
        if idx.size == 0:
            break
        q = session.candidates[idx]
        t0 = sim.config.t0_s + sim.config.dt_s * session.n_measured
        meas = sim.measure(q, kind, rng=rng, t_s=t0 + sim.config.dt_s * np.arange(len(idx)))
        meas = Measurements(kind=meas.kind, q=meas.q, p=meas.p, R=meas.R, sigma=meas.sigma, t_s=meas.t_s,
                            source="simulator")
        entry = session.add(meas, truth=truth)["entry"]
        if entry is not None and on_step is not None:
            on_step(entry)
    return session
