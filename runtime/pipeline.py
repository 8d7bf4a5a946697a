"""The per-command path of the daemon: target in, safe command out.

::

    CAN frame ─▶ FrameAssembler ─┐                 (decode, CRC, counter, sets)
    Modbus commit (target) ──────┴─▶ validate ─▶ nominal IK (Cartesian) ─▶ compensator
        ─▶ IMU trim hook ─▶ safety envelope ─▶ sink (encode + send)

:class:`Pipeline` is the same object live (``edgecomp run``, wall clock,
deadlines) and in replay (``edgecomp replay``, log time, no deadlines): it
does no I/O of its own and never blocks; the sink it is given encodes and
sends (a CAN bus, the Modbus output block, a log file). It never raises on
bad input or a bad model: every input is accounted for, in exactly one of

* ``frames_forwarded`` -- part of a target whose command was sent,
* ``drops[reason]`` -- dropped, by :class:`~drivers.messages.DropReason`,
* ``frames_pending`` -- held in a frame set not complete yet,
* ``unsent[why]`` -- taken, but no command went out (``stopped``: the
  envelope is in ``STOPPED``; ``sink``: the sink could not send),

so ``frames_in == forwarded + sum(drops) + pending + sum(unsent)``
(:attr:`PipelineStats.balanced`). An input is a CAN frame, or one Modbus
commit. Faults (:class:`~drivers.messages.FaultCode`) are counted per code.

Validation after assembly (drops): a target outside the envelope's joint
limits, or a Cartesian target the nominal IK does not reach on the branch of
the last command, is ``OUT_OF_RANGE``; a target older than ``deadline_s``
when its turn comes (live only) is ``STALE``.

Faults (to the envelope's ``on_fault``): the compensator raised
(``MODEL_EXCEPTION``, also for the trim hook), returned NaN/Inf or a wrong
shape (``MODEL_NONFINITE``), a correction over the limits
(``CORRECTION_LIMIT``, ``JOINT_LIMIT``), and, live only, a command ready
later than ``deadline_s`` after its target arrived (``DEADLINE_MISS``).

The compensator is any object with ``dof`` and ``compensate_one(q) -> q_cmd``
(``runtime.compensator.Compensator``, or a test double); its result is copied
at once (it may be a reused buffer). :meth:`Pipeline.set_compensator` swaps
it between two commands (the daemon's SIGHUP reload).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Protocol

import numpy as np

from drivers.can_protocol import FrameAssembler, MsgKind, n_parts
from drivers.messages import CartesianTarget, DropReason, FaultCode, JointTarget, State

from .config import IkConfig
from .errors import ModelError
from .ik import ik
from .robot import RobotModel
from .safety import SafetyEnvelope
from .transforms import xyz_rpy_to_T

__all__ = [
    "CompensatorLike",
    "Trim",
    "IdentityTrim",
    "Sink",
    "PipelineStats",
    "Pipeline",
    "UNSENT_REASONS",
    "pipeline_from_config",
    "latency_percentiles",
]

UNSENT_REASONS = ("stopped", "sink")
_N_DROP = max(int(r) for r in DropReason) + 1
_N_FAULT = max(int(c) for c in FaultCode) + 1
_LAT_N = 4096


class CompensatorLike(Protocol):
    dof: int

    def compensate_one(self, q) -> np.ndarray: ...


class Trim(Protocol):
    """The IMU trim hook: a last correction of the command from measured TCP motion."""

    def trim(self, q_cmd, t_s: float) -> np.ndarray:
        """Return the trimmed command (shape (dof,), rad) for the command ``q_cmd`` at time ``t_s``."""
        ...


class IdentityTrim:
    """The trim hook until the IMU issue fills it: returns the command unchanged."""

    def trim(self, q_cmd, t_s: float):
        return q_cmd


class Sink(Protocol):
    def send_command(self, q_cmd_rad: np.ndarray, *, seq: int, timestamp: float,
                     from_cartesian: bool) -> bool:
        """Encode and send one command; False if it did not go out. Must not raise."""
        ...


@dataclass(frozen=True)
class PipelineStats:
    """A snapshot of the pipeline's counters (totals since start).

    Attributes
    ----------
    frames_in : int
        Inputs seen (CAN frames, Modbus commits, and inputs lost before the
        pipeline saw them: receive-queue overflow).
    frames_forwarded, frames_pending : int
    drops : dict DropReason -> int
        Every reason present, zeros included.
    unsent : dict str -> int
        ``stopped`` and ``sink``.
    faults : dict FaultCode -> int
        Every code but NONE present.
    targets_in : int
        Complete targets the pipeline processed (before validation).
    commands_out : int
        Commands sent.
    counter_gaps : int
        Frames inferred lost from counter steps that were still taken.
    slew_limited, clipped : int
        Commands whose correction was rate-limited / clipped into the limits.
    state : State
    active_fault : FaultCode
    latency_p50_us, latency_p99_us, latency_max_us : float
        Processing time from the completing input to the sink returning, over
        the last 4096 commands [us] (NaN before the first).
    """

    frames_in: int
    frames_forwarded: int
    frames_pending: int
    drops: dict
    unsent: dict
    faults: dict
    targets_in: int
    commands_out: int
    counter_gaps: int
    slew_limited: int
    clipped: int
    state: State
    active_fault: FaultCode
    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float

    @property
    def frames_dropped(self) -> int:
        return sum(self.drops.values())

    @property
    def frames_unsent(self) -> int:
        return sum(self.unsent.values())

    @property
    def balanced(self) -> bool:
        """Every input is accounted for."""
        return self.frames_in == (self.frames_forwarded + self.frames_dropped + self.frames_pending
                                  + self.frames_unsent)


class Pipeline:
    """Target in, safe command out; see the module docstring.

    Parameters
    ----------
    robot : RobotModel
        The nominal model (targets, IK, limits).
    compensator : CompensatorLike
    envelope : SafetyEnvelope
    sink : Sink
    accept : iterable of MsgKind
        Target kinds taken from CAN (others count as ``UNKNOWN_ID``).
    assembly_timeout_s, max_counter_delta, resync_after_s
        :class:`~drivers.can_protocol.FrameAssembler` settings.
    deadline_s : float or None
        Per-command deadline [s]; ``None`` disables the deadline checks (replay).
    clock : callable() -> float
        The clock of the input timestamps (python-can's: ``time.time``),
        used for deadlines only.
    ik_config : IkConfig
    trim : Trim, optional
        Default :class:`IdentityTrim`.
    on_event : callable(event: str, fields: dict), optional
        Called on state changes and faults (not per command); must not raise.
    """

    def __init__(self, *, robot: RobotModel, compensator: CompensatorLike, envelope: SafetyEnvelope,
                 sink: Sink, accept=(MsgKind.TARGET_JOINT, MsgKind.TARGET_CARTESIAN),
                 assembly_timeout_s: float = 0.010, max_counter_delta: int = 2,
                 resync_after_s: float = 0.5, deadline_s: float | None = None,
                 clock: Callable[[], float] = time.time, ik_config: IkConfig = IkConfig(),
                 trim: Trim | None = None, on_event: Callable[[str, dict], None] | None = None):
        self.robot = robot
        self.dof = robot.dof
        self._check_compensator(compensator)
        self._comp = compensator
        self.envelope = envelope
        self.sink = sink
        self.trim = trim if trim is not None else IdentityTrim()
        self.deadline_s = None if deadline_s is None else float(deadline_s)
        self._clock = clock
        self._perf = time.perf_counter
        self.on_event = on_event
        self.assembler = FrameAssembler(dof=robot.dof, accept=accept, timeout_s=assembly_timeout_s,
                                        max_counter_delta=max_counter_delta, resync_after_s=resync_after_s)
        self._parts = {k: n_parts(k, robot.dof) for k in MsgKind}
        # nominal IK of Cartesian targets: they are TCP poses in the robot base frame
        self._ik_robot = replace(robot, T_world_base=np.eye(4))
        self._ik = ik_config
        seed = np.zeros(robot.dof) if ik_config.seed_deg is None else np.radians(ik_config.seed_deg)
        self._ik_seed = np.clip(seed, robot.limits[:, 0], robot.limits[:, 1])
        # counters (pipeline level; the assembler keeps its own)
        self._direct_in = 0
        self._drops = [0] * _N_DROP
        self._faults = [0] * _N_FAULT
        self._unsent = dict.fromkeys(UNSENT_REASONS, 0)
        self._forwarded = 0
        self._targets = 0
        self._commands = 0
        self._slew = 0
        self._clipped = 0
        self._lat = np.full(_LAT_N, np.nan)
        self._lat_i = 0
        self._last_state = envelope.state
        self._last_fault = FaultCode.NONE
        self.last_error: str | None = None

    # -- model ------------------------------------------------------------------

    def _check_compensator(self, comp) -> None:
        if not callable(getattr(comp, "compensate_one", None)):
            raise TypeError("compensator: needs a compensate_one(q) method")
        if int(getattr(comp, "dof", -1)) != self.dof:
            raise ValueError(f"compensator: is for {getattr(comp, 'dof', '?')} joints, "
                             f"{self.robot.name} has {self.dof}")

    @property
    def compensator(self):
        return self._comp

    def set_compensator(self, comp) -> None:
        """Swap the compensator (between two commands; raises before swapping if unusable)."""
        self._check_compensator(comp)
        self._comp = comp

    # -- inputs -----------------------------------------------------------------

    def feed_frame(self, msg) -> None:
        """Take one received CAN frame (``can.Message`` or any object with its fields)."""
        t0 = self._perf()
        res = self.assembler.feed_message(msg)
        if res is None or res.__class__ is DropReason:
            return
        if res.__class__ is JointTarget:
            self._process(res, self._parts[MsgKind.TARGET_JOINT], t0, False)
        elif res.__class__ is CartesianTarget:
            self._process(res, self._parts[MsgKind.TARGET_CARTESIAN], t0, True)

    def feed_target(self, target, *, n_inputs: int = 1) -> None:
        """Take one complete target (a Modbus commit: ``n_inputs = 1``)."""
        t0 = self._perf()
        self._direct_in += n_inputs
        if isinstance(target, CartesianTarget):
            self._process(target, n_inputs, t0, True)
        elif isinstance(target, JointTarget):
            self._process(target, n_inputs, t0, False)
        else:
            self._drops[DropReason.GARBAGE] += n_inputs

    def count_external(self, reason: DropReason, n: int = 1) -> None:
        """Count inputs dropped before they reached the pipeline (receive-queue
        overflow, a Modbus commit the server rejected)."""
        if n > 0:
            self.assembler.count_external(DropReason(reason), n)

    def poll(self, now: float) -> None:
        """Expire frame sets older than the assembly timeout at time ``now`` [s]."""
        self.assembler.poll(now)

    def finish(self) -> None:
        """End of input (log replay): sets still open are ``INCOMPLETE``."""
        self.assembler.flush()

    # -- the command ------------------------------------------------------------

    def _drop(self, reason: DropReason, n: int) -> None:
        self._drops[reason] += n

    def _nominal(self, target, cartesian: bool):
        if not cartesian:
            q = target.q_rad
            if q.shape != (self.dof,):
                return None
            return q
        T = xyz_rpy_to_T(target.xyz_m, target.rpy_rad)
        last = self.envelope.last_command
        seed = self._ik_seed if last is None else last
        cfg = self._ik
        try:
            res = ik(self._ik_robot, T, seed, tol_pos_m=cfg.tol_mm * 1e-3,
                     tol_rot_rad=math.radians(cfg.tol_deg), max_iter=cfg.max_iter)
        except Exception as exc:  # an InputError for a degenerate pose: just a bad target
            self.last_error = f"ik: {exc}"
            return None
        if not bool(res.converged[0]):
            return None
        return res.q[0]

    def _process(self, target, n: int, t0: float, cartesian: bool) -> None:
        self._targets += 1
        live = self.deadline_s is not None
        if live and self._clock() - target.timestamp > self.deadline_s:
            self._drop(DropReason.STALE, n)
            return
        q_nom = self._nominal(target, cartesian)
        if q_nom is None or not self.envelope.target_ok(q_nom):
            self._drop(DropReason.OUT_OF_RANGE, n)
            return

        fault = FaultCode.NONE
        q_model = None
        try:
            q_model = np.array(self._comp.compensate_one(q_nom), dtype=np.float64)
            q_model = self.trim.trim(q_model, target.timestamp)
        except Exception as exc:  # noqa: BLE001 - a model fault, not a daemon crash
            # runtime.compensator reports a NaN/Inf command as a ModelError
            fault = (FaultCode.MODEL_NONFINITE if isinstance(exc, ModelError) and "non-finite" in str(exc)
                     else FaultCode.MODEL_EXCEPTION)
            self.last_error = f"compensator: {exc!r}"
        if live and fault == FaultCode.NONE and self._clock() - target.timestamp > self.deadline_s:
            fault = FaultCode.DEADLINE_MISS

        v = self.envelope.step(q_nom, q_model, fault)
        if v.fault != FaultCode.NONE:
            self._faults[v.fault] += 1
        if v.slew_limited:
            self._slew += 1
        if v.clipped:
            self._clipped += 1
        if v.state != self._last_state or (v.fault != FaultCode.NONE and v.fault != self._last_fault):
            self._event(v)
        if v.q_cmd is None:
            self._unsent["stopped"] += n
        else:
            try:
                ok = self.sink.send_command(v.q_cmd, seq=target.seq, timestamp=target.timestamp,
                                            from_cartesian=cartesian)
            except Exception as exc:  # noqa: BLE001 - a sink must not raise, but never crash
                ok = False
                self.last_error = f"sink: {exc!r}"
            if ok:
                self._forwarded += n
                self._commands += 1
            else:
                self._unsent["sink"] += n
        self._lat[self._lat_i] = (self._perf() - t0) * 1e6
        self._lat_i = (self._lat_i + 1) % _LAT_N

    def _event(self, v) -> None:
        prev = self._last_state
        self._last_state = v.state
        if v.fault != FaultCode.NONE:
            self._last_fault = v.fault
        elif v.state == State.COMPENSATING:
            self._last_fault = FaultCode.NONE
        if self.on_event is None:
            return
        fields: dict[str, Any] = {"state": v.state.name, "previous": prev.name,
                                  "fault": v.fault.name, "active_fault": v.active_fault.name}
        if v.fault == FaultCode.MODEL_EXCEPTION and self.last_error:
            fields["error"] = self.last_error
        try:
            self.on_event("fault" if v.fault != FaultCode.NONE else "state", fields)
        except Exception:
            pass

    # -- counters ---------------------------------------------------------------

    def count_fault(self, code: FaultCode, n: int = 1) -> None:
        """Count a fault found outside the per-command path (bus error, reload failure, input timeout)."""
        self._faults[FaultCode(code)] += n

    def latency_samples(self) -> np.ndarray:
        """A copy of the last 4096 processing times [us] (NaN where unused)."""
        return self._lat.copy()

    @property
    def commands_out(self) -> int:
        """Commands sent so far."""
        return self._commands

    @property
    def targets_in(self) -> int:
        """Complete targets processed so far."""
        return self._targets

    def stats(self, *, latency: bool = True) -> PipelineStats:
        """A snapshot of the counters.

        Parameters
        ----------
        latency : bool
            Compute the latency percentiles (~50 us); without, they are NaN
            and the snapshot takes a few microseconds.
        """
        a = self.assembler.stats()
        drops = {r: a.drops[r] + self._drops[r] for r in DropReason}
        p50, p99, mx = latency_percentiles(self._lat) if latency else (math.nan,) * 3
        return PipelineStats(
            frames_in=a.frames_in + self._direct_in,
            frames_forwarded=self._forwarded,
            frames_pending=a.frames_pending,
            drops=drops,
            unsent=dict(self._unsent),
            faults={c: self._faults[c] for c in FaultCode if c != FaultCode.NONE},
            targets_in=self._targets,
            commands_out=self._commands,
            counter_gaps=a.counter_gaps,
            slew_limited=self._slew,
            clipped=self._clipped,
            state=self.envelope.state,
            active_fault=self.envelope.active_fault,
            latency_p50_us=float(p50),
            latency_p99_us=float(p99),
            latency_max_us=mx,
        )


def latency_percentiles(samples_us) -> tuple[float, float, float]:
    """(p50, p99, max) of latency samples [us], ignoring NaN; NaN when empty."""
    lat = np.asarray(samples_us, dtype=np.float64)
    lat = lat[np.isfinite(lat)]
    if not lat.size:
        return math.nan, math.nan, math.nan
    p50, p99 = np.percentile(lat, [50, 99])
    return float(p50), float(p99), float(lat.max())


def pipeline_from_config(config, compensator: CompensatorLike, sink: Sink, *, live: bool = True,
                         clock: Callable[[], float] = time.time, trim: Trim | None = None,
                         on_event: Callable[[str, dict], None] | None = None) -> Pipeline:
    """The pipeline of a :class:`runtime.config.DaemonConfig`.

    ``live`` enables the deadlines (``edgecomp run``); replay runs on log
    time without them. A Modbus source still takes both CAN target kinds
    (replay of a CAN log with a Modbus config).
    """
    from .config import CanEndpoint
    from .safety import SafetyLimits

    src = config.source
    can_src = src if isinstance(src, CanEndpoint) else CanEndpoint(bus=None)
    envelope = SafetyEnvelope(config.robot, SafetyLimits.from_config(config.safety, config.robot))
    return Pipeline(robot=config.robot, compensator=compensator, envelope=envelope, sink=sink,
                    accept=can_src.targets, assembly_timeout_s=can_src.assembly_timeout_s,
                    max_counter_delta=can_src.max_counter_delta, resync_after_s=can_src.resync_after_s,
                    deadline_s=config.cycle.deadline_s if live else None, clock=clock,
                    ik_config=config.ik, trim=trim, on_event=on_event)
