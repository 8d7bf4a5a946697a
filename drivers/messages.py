"""Value objects and codes shared by the CAN and Modbus drivers.

Everything here is in SI units (rad, m, s); the wire units (degrees, mm) are
converted in :mod:`drivers.can_protocol` and :mod:`drivers.modbus_server`
and nowhere else.

The integer values of :class:`DropReason`, :class:`FaultCode` and
:class:`State` are part of the wire protocols (status frame pages, Modbus
status word and counter registers): never renumber them, only append.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DropReason",
    "FaultCode",
    "State",
    "JointTarget",
    "CartesianTarget",
    "JointCommand",
    "StatusSummary",
    "StatusCount",
    "DROP_PAGE_BASE",
    "FAULT_PAGE_BASE",
]


class DropReason(enum.IntEnum):
    """Why an input frame (or a Modbus commit) was dropped.

    The value is the status-frame page that carries the counter of that
    reason, and the index of its counter in the Modbus output block.
    """

    BAD_CRC = 1
    """The E2E CRC of the frame does not match its bytes."""
    WRONG_DLC = 2
    """A protocol ID with a data length other than 8."""
    COUNTER_JUMP = 3
    """The rolling counter advanced by more than the allowed delta (frames lost)."""
    COUNTER_REPEAT = 4
    """The rolling counter did not advance (a repeated / duplicated frame)."""
    STALE = 5
    """The frame set was not complete within the assembly timeout."""
    INCOMPLETE = 6
    """A newer set started (or the input ended) before this set was complete."""
    MIXED_SEQUENCE = 7
    """The frame's sequence number does not belong to the set being assembled."""
    OUT_OF_RANGE = 8
    """A value outside the protocol range, or not finite (Modbus float32)."""
    UNKNOWN_ID = 9
    """An arbitration ID this receiver does not take (also extended IDs)."""
    GARBAGE = 10
    """Not a frame of this protocol at all: wrong types, error/remote/FD frame,
    reserved bits or reserved counter value set, an invalid target kind."""
    OVERFLOW = 11
    """Lost in a full receive queue before it could be looked at."""


class FaultCode(enum.IntEnum):
    """Faults the daemon reports (status frame, Modbus status word).

    The drivers only carry these codes; the daemon's safety envelope decides
    when they are raised.
    """

    NONE = 0
    MODEL_NONFINITE = 1
    MODEL_EXCEPTION = 2
    CORRECTION_LIMIT = 3
    JOINT_LIMIT = 4
    DEADLINE_MISS = 5
    INPUT_TIMEOUT = 6
    BUS_ERROR = 7
    MODEL_RELOAD_FAILED = 8


class State(enum.IntEnum):
    """Operating state of the daemon (4 bits on the wire)."""

    STARTING = 0
    COMPENSATING = 1
    PASSTHROUGH = 2
    HOLD = 3
    STOPPED = 4


#: Status page ``DROP_PAGE_BASE + reason`` carries the counter of a DropReason.
DROP_PAGE_BASE = 0x00
#: Status page ``FAULT_PAGE_BASE + code`` carries the counter of a FaultCode.
FAULT_PAGE_BASE = 0x40


def _frozen_vector(values, n: int, name: str) -> np.ndarray:
    arr = np.array(values, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) and n >= 0:
        raise ValueError(f"{name}: expected {n} values, got {arr.size}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class JointTarget:
    """A complete, validated joint target.

    Attributes
    ----------
    q_rad : ndarray, shape (dof,)
        Joint target [rad], float64, read-only.
    seq : int
        Sequence number of the set (CAN: 0..15; Modbus: the commit value 0..65535).
    timestamp : float
        Receive time of the frame (or commit) that completed the target [s].
    """

    q_rad: np.ndarray
    seq: int
    timestamp: float

    def __post_init__(self):
        object.__setattr__(self, "q_rad", _frozen_vector(self.q_rad, -1, "q_rad"))

    @property
    def dof(self) -> int:
        return int(self.q_rad.shape[0])


@dataclass(frozen=True, slots=True, eq=False)
class CartesianTarget:
    """A complete, validated Cartesian (TCP pose) target.

    Attributes
    ----------
    xyz_m : ndarray, shape (3,)
        TCP position in the robot base frame [m].
    rpy_rad : ndarray, shape (3,)
        Orientation as intrinsic XYZ Euler angles (rx, ry, rz) [rad], the
        convention of ``runtime.transforms.euler_xyz_to_matrix``.
    seq : int
        Sequence number of the set.
    timestamp : float
        Receive time of the frame (or commit) that completed the target [s].
    """

    xyz_m: np.ndarray
    rpy_rad: np.ndarray
    seq: int
    timestamp: float

    def __post_init__(self):
        object.__setattr__(self, "xyz_m", _frozen_vector(self.xyz_m, 3, "xyz_m"))
        object.__setattr__(self, "rpy_rad", _frozen_vector(self.rpy_rad, 3, "rpy_rad"))


@dataclass(frozen=True, slots=True, eq=False)
class JointCommand:
    """A complete corrected joint command as received by a controller.

    Attributes
    ----------
    q_rad : ndarray, shape (dof,)
        Joint command [rad].
    seq : int
        Sequence number of the set.
    timestamp : float
        Receive time of the completing frame [s].
    """

    q_rad: np.ndarray
    seq: int
    timestamp: float

    def __post_init__(self):
        object.__setattr__(self, "q_rad", _frozen_vector(self.q_rad, -1, "q_rad"))

    @property
    def dof(self) -> int:
        return int(self.q_rad.shape[0])


@dataclass(frozen=True, slots=True)
class StatusSummary:
    """Status page 0: state, active fault and the command counter."""

    state: int
    fault_code: int
    commands_out: int
    timestamp: float


@dataclass(frozen=True, slots=True)
class StatusCount:
    """A status counter page: the count of one drop reason or fault code."""

    state: int
    page: int
    count: int
    timestamp: float

    @property
    def drop_reason(self) -> DropReason | None:
        """The DropReason counted on this page, or None for a fault page."""
        if self.page < FAULT_PAGE_BASE:
            try:
                return DropReason(self.page - DROP_PAGE_BASE)
            except ValueError:
                return None
        return None

    @property
    def fault_code(self) -> FaultCode | None:
        """The FaultCode counted on this page, or None for a drop page."""
        if self.page > FAULT_PAGE_BASE:
            try:
                return FaultCode(self.page - FAULT_PAGE_BASE)
            except ValueError:
                return None
        return None
