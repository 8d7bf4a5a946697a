"""The safety envelope: what the daemon may send, whatever the model says.

Every command passes :meth:`SafetyEnvelope.step`, which sees the nominal
target ``q_target`` (already validated: finite, within the joint limits) and
the model's command ``q_model`` (or a fault the pipeline found: an exception,
a deadline miss) and returns the command to send. The *correction* is
``c = q_cmd - q_target``; the envelope bounds it:

1. **Non-finite** model output (NaN, Inf, wrong shape) is a
   ``MODEL_NONFINITE`` fault.
2. **Maximum correction** per joint (``max_correction_deg``) and of the TCP
   (``max_correction_mm``): over either is a ``CORRECTION_LIMIT`` fault. The
   TCP displacement of a correction is ``|J_p(q_target) c|`` (the position
   rows of the tool Jacobian, first order; the second-order term is
   ``~ reach * |c|^2``, below 0.01 um for 1 mrad on a 2.5 m arm). To keep it
   cheap it is only computed when the bound ``sum_i |c_i| r_i`` exceeds the
   limit, ``r_i`` being a fixed upper bound of the lever arm of joint ``i``
   (the link lengths beyond it plus the tool offset): a correction under the
   bound costs a dozen multiplications, the exact test (~70 us) runs only
   near the limit.
3. **Joint limits** (the robot file's, or ``limits_deg``, narrowed by
   ``limit_margin_deg``): a model command outside them is a ``JOINT_LIMIT``
   fault; the command sent is always clipped into them.
4. **Slew limit**: the correction changes by at most ``max_slew_deg`` per
   joint from one command to the next, in every state; it is not a fault
   (it shapes the ramps: start-up with ``ramp_in``, fault, recovery).

On a fault the envelope reacts as ``on_fault`` says:

``passthrough`` (the default)
    Send the nominal target plus a correction that ramps to zero at the slew
    limit, never a step; state ``PASSTHROUGH``. After
    ``recover_after_cycles`` good model outputs in a row the correction ramps
    back in (state ``COMPENSATING``); 0 keeps passthrough until restart.
``hold``
    Keep sending the last command sent (the robot stops where it is); state
    ``HOLD``, latched until the daemon restarts.
``stop``
    Send nothing (the controller's own communication watchdog stops the
    robot); state ``STOPPED``, latched until the daemon restarts.

**Why passthrough is the default.** It is the only reaction that neither
steps nor stops the motion: the robot keeps following the planner's nominal
path -- the path the cell was programmed and validated on, which the robot
would follow without edgecomp -- and loses only the compensation (1-5 mm of
absolute accuracy), smoothly. ``hold`` freezes the command while the planner
moves on: a velocity step from path speed to zero that the controller must
absorb, and a growing gap between planner and robot; ``stop`` hands the
decision to the controller's communication timeout (a protective stop that
interrupts the process). The fault is never silent: the state, the active
fault code and the counters go out in the status frame, the Modbus status
word and the Prometheus endpoint, so a PLC can still stop the cell. Choose
``stop`` where an uncompensated move is worse than a stop (drilling,
measuring).

Internals are SI (rad, m); :meth:`SafetyLimits.from_config` converts the
config's degrees and millimetres. The envelope holds state (last correction,
latch), nothing else; it never raises on bad model output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.messages import FaultCode, State

from .config import OnFault, SafetyConfig
from .kinematics import jacobian
from .robot import RobotModel

__all__ = ["SafetyLimits", "Verdict", "SafetyEnvelope", "lever_arms"]


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def lever_arms(robot: RobotModel) -> np.ndarray:
    """Upper bound of every joint's lever arm to the TCP, shape (dof,) [m].

    ``r_i = sum_{j >= i} sqrt(a_j^2 + d_j^2) + |t_flange_tool|``: the TCP is
    never farther than that from any point of joint ``i``'s axis (DH and
    modified DH alike), so ``|J_p c| <= sum_i r_i |c_i|``.
    """
    link = np.hypot(robot.a, robot.d)
    tail = np.cumsum(link[::-1])[::-1]
    return tail + float(np.linalg.norm(robot.T_flange_tool[:3, 3]))


@dataclass(frozen=True, eq=False)
class SafetyLimits:
    """The envelope's numbers in SI units.

    Attributes
    ----------
    lower_rad, upper_rad : ndarray, shape (dof,)
        Joint limits a command must keep, margin included [rad].
    max_correction_rad : ndarray, shape (dof,)
        Largest correction per joint [rad].
    max_correction_m : float
        Largest TCP displacement of the correction [m].
    max_slew_rad : ndarray, shape (dof,)
        Largest change of the correction per command [rad].
    on_fault : str
        ``passthrough``, ``hold`` or ``stop``.
    recover_after_cycles : int
        Good outputs in a row that end passthrough (0: never).
    ramp_in : bool
        The first correction ramps in from zero.
    """

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_correction_rad: np.ndarray
    max_correction_m: float
    max_slew_rad: np.ndarray
    on_fault: str = OnFault.PASSTHROUGH
    recover_after_cycles: int = 50
    ramp_in: bool = True

    def __post_init__(self):
        for f in ("lower_rad", "upper_rad", "max_correction_rad", "max_slew_rad"):
            object.__setattr__(self, f, _ro(getattr(self, f)))
        n = self.lower_rad.shape[0]
        for f in ("upper_rad", "max_correction_rad", "max_slew_rad"):
            if getattr(self, f).shape != (n,):
                raise ValueError(f"{f}: expected shape ({n},)")
        if not np.all(self.lower_rad < self.upper_rad):
            raise ValueError("lower_rad must be below upper_rad")
        if not (np.all(self.max_correction_rad > 0) and np.all(self.max_slew_rad > 0)
                and self.max_correction_m > 0):
            raise ValueError("limits must be positive")
        if self.on_fault not in OnFault.ALL:
            raise ValueError(f"on_fault: expected one of {OnFault.ALL}, got {self.on_fault!r}")

    @property
    def dof(self) -> int:
        return int(self.lower_rad.shape[0])

    @classmethod
    def from_config(cls, cfg: SafetyConfig, robot: RobotModel) -> "SafetyLimits":
        """Convert the ``[safety]`` table (deg, mm) for ``robot``."""
        if cfg.limits_deg is not None:
            lim = np.radians(np.array(cfg.limits_deg, dtype=np.float64))
        else:
            lim = np.array(robot.limits, dtype=np.float64)
        margin = math.radians(cfg.limit_margin_deg)
        dof = robot.dof
        corr = cfg.max_correction_deg or (0.5,) * dof
        slew = cfg.max_slew_deg or (0.01,) * dof
        return cls(
            lower_rad=lim[:, 0] + margin,
            upper_rad=lim[:, 1] - margin,
            max_correction_rad=np.radians(np.array(corr, dtype=np.float64)),
            max_correction_m=cfg.max_correction_mm * 1e-3,
            max_slew_rad=np.radians(np.array(slew, dtype=np.float64)),
            on_fault=cfg.on_fault,
            recover_after_cycles=cfg.recover_after_cycles,
            ramp_in=cfg.ramp_in,
        )


class Verdict:
    """What the envelope decided for one command.

    Attributes
    ----------
    q_cmd : ndarray, shape (dof,), or None
        The command to send [rad] (a new array), or None: send nothing.
    state : State
        State after this command.
    fault : FaultCode
        The fault this command raised (``NONE`` if none).
    active_fault : FaultCode
        The fault the state is in (``NONE`` while compensating).
    slew_limited : bool
        The correction was rate-limited (ramping).
    clipped : bool
        The command was clipped into the joint limits.
    """

    __slots__ = ("q_cmd", "state", "fault", "active_fault", "slew_limited", "clipped")

    def __init__(self, q_cmd, state, fault, active_fault, slew_limited=False, clipped=False):
        self.q_cmd = q_cmd
        self.state = state
        self.fault = fault
        self.active_fault = active_fault
        self.slew_limited = slew_limited
        self.clipped = clipped

    def __repr__(self) -> str:
        return (f"Verdict(state={self.state.name}, fault={self.fault.name}, active={self.active_fault.name}, "
                f"slew_limited={self.slew_limited}, clipped={self.clipped}, q_cmd={self.q_cmd!r})")


class SafetyEnvelope:
    """The stateful envelope of one robot; see the module docstring.

    The per-command arithmetic runs on Python floats (a robot has at most 7
    joints: cheaper than a dozen small numpy calls); the exact TCP size of a
    correction uses the numpy Jacobian, only near the limit.

    Parameters
    ----------
    robot : RobotModel
        The nominal model (for the TCP size of a correction).
    limits : SafetyLimits
    """

    def __init__(self, robot: RobotModel, limits: SafetyLimits):
        if limits.dof != robot.dof:
            raise ValueError(f"limits are for {limits.dof} joints, {robot.name} has {robot.dof}")
        self.robot = robot
        self.limits = limits
        self._n = robot.dof
        self._lo = limits.lower_rad.tolist()
        self._hi = limits.upper_rad.tolist()
        self._cmax = limits.max_correction_rad.tolist()
        self._smax = limits.max_slew_rad.tolist()
        self._mmax = float(limits.max_correction_m)
        self._arm = lever_arms(robot).tolist()
        self.reset()

    # -- state ----------------------------------------------------------------

    def reset(self) -> None:
        """Back to ``STARTING``: no correction, no latch (a new run)."""
        self.state = State.STARTING
        self.active_fault = FaultCode.NONE
        self._c_prev: list | None = None
        self._q_last: list | None = None
        self._good = 0

    @property
    def correction(self) -> np.ndarray | None:
        """The correction of the last command sent [rad] (a copy), None before the first."""
        return None if self._c_prev is None else np.array(self._c_prev)

    @property
    def last_command(self) -> np.ndarray | None:
        """The last command sent [rad] (a copy)."""
        return None if self._q_last is None else np.array(self._q_last)

    @property
    def latched(self) -> bool:
        return self.state in (State.HOLD, State.STOPPED)

    # -- checks ---------------------------------------------------------------

    def _within(self, q: list) -> bool:
        for v, lo, hi in zip(q, self._lo, self._hi):
            if not lo <= v <= hi:  # False for NaN too
                return False
        return True

    def target_ok(self, q_target) -> bool:
        """Whether a nominal target is finite and within the limits (input validation)."""
        try:
            q = np.asarray(q_target, dtype=np.float64)
        except (TypeError, ValueError):
            return False
        return q.shape == (self._n,) and self._within(q.tolist())

    def tcp_correction_m(self, q_target, c) -> float:
        """TCP displacement ``|J_p(q_target) c|`` of a correction ``c`` [m] (exact, first order)."""
        J = jacobian(self.robot, np.asarray(q_target, dtype=np.float64)[None, :])[0, :3]
        return float(np.linalg.norm(J @ np.asarray(c, dtype=np.float64)))

    def _tcp_over(self, q_target, c: list) -> float | None:
        """None if the TCP size of ``c`` is within the limit, else its size [m]."""
        bound = 0.0
        for ci, r in zip(c, self._arm):
            bound += abs(ci) * r
        if bound <= self._mmax:
            return None
        size = self.tcp_correction_m(q_target, c)
        return size if size > self._mmax else None

    # -- the step -------------------------------------------------------------

    def _verdict(self, q: list, fault, slew=False, clipped=False) -> Verdict:
        return Verdict(np.array(q), self.state, fault, self.active_fault, slew, clipped)

    def step(self, q_target, q_model, fault: FaultCode = FaultCode.NONE) -> Verdict:
        """Decide the command for one target.

        Parameters
        ----------
        q_target : ndarray, shape (dof,)
            Nominal joint target [rad]; must satisfy :meth:`target_ok` (the
            pipeline drops other targets before).
        q_model : array_like, shape (dof,), or None
            The model's (trimmed) command [rad]; ignored when ``fault`` is set.
        fault : FaultCode
            A fault the caller found (``MODEL_EXCEPTION``, ``DEADLINE_MISS``).

        Returns
        -------
        Verdict
            ``q_cmd`` is a new array.
        """
        fault = FaultCode(fault)
        if self.state == State.STOPPED:
            return Verdict(None, State.STOPPED, fault, self.active_fault)
        qt = np.asarray(q_target, dtype=np.float64).tolist()
        c_model = None
        if fault == FaultCode.NONE:
            try:
                qm = np.asarray(q_model, dtype=np.float64)
            except (TypeError, ValueError):
                qm = None
            if qm is None or qm.shape != (self._n,):
                fault = FaultCode.MODEL_NONFINITE
            else:
                qm = qm.tolist()
                if not all(map(math.isfinite, qm)):
                    fault = FaultCode.MODEL_NONFINITE
                else:
                    c_model = [m - t for m, t in zip(qm, qt)]
                    if any(abs(c) > cm for c, cm in zip(c_model, self._cmax)) \
                            or self._tcp_over(qt, c_model) is not None:
                        fault = FaultCode.CORRECTION_LIMIT
                    elif not self._within(qm):
                        fault = FaultCode.JOINT_LIMIT

        if self.state == State.HOLD:
            return self._verdict(self._q_last, fault)

        if fault != FaultCode.NONE:
            self.active_fault = fault
            self._good = 0
            on = self.limits.on_fault
            if on == OnFault.STOP:
                self.state = State.STOPPED
                return Verdict(None, State.STOPPED, fault, fault)
            if on == OnFault.HOLD:
                self.state = State.HOLD
                if self._q_last is None:  # nothing sent yet: hold the target itself
                    self._q_last = [min(max(v, lo), hi) for v, lo, hi in zip(qt, self._lo, self._hi)]
                    self._c_prev = [q - t for q, t in zip(self._q_last, qt)]
                return self._verdict(self._q_last, fault)
            self.state = State.PASSTHROUGH
            goal = None  # zero
        elif self.state == State.PASSTHROUGH:
            self._good += 1
            n = self.limits.recover_after_cycles
            if n and self._good >= n:
                self.state = State.COMPENSATING
                self.active_fault = FaultCode.NONE
                goal = c_model
            else:
                goal = None
        else:
            self.state = State.COMPENSATING
            goal = c_model

        prev = self._c_prev
        if prev is None:
            prev = [0.0] * self._n if (self.limits.ramp_in or goal is None) else goal
        limited = False
        c = []
        for i in range(self._n):
            d = (-prev[i]) if goal is None else goal[i] - prev[i]
            s = self._smax[i]
            if d > s:
                d, limited = s, True
            elif d < -s:
                d, limited = -s, True
            c.append(prev[i] + d)
        # a slewed correction lies joint by joint between two admissible ones;
        # its TCP size is checked again all the same (scaled, never stepped up)
        over = self._tcp_over(qt, c)
        if over is not None:
            k = self._mmax / over
            c = [ci * k for ci in c]
        q = [t + ci for t, ci in zip(qt, c)]
        clipped = not self._within(q)
        if clipped:
            q = [min(max(v, lo), hi) for v, lo, hi in zip(q, self._lo, self._hi)]
            c = [v - t for v, t in zip(q, qt)]
        self._c_prev = c
        self._q_last = q
        return self._verdict(q, fault, limited, clipped)
