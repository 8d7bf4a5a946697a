"""The edgecomp CAN protocol: frame codecs, E2E protection and set assembly.

The same protocol is described for tools in ``deploy/edgecomp.dbc`` and for
people in ``docs/can-protocol.md``; ``tests/test_can_protocol.py`` holds this
module byte-exact to cantools loading that DBC. Summary (classic CAN, 11-bit
IDs, DLC 8, Intel byte order everywhere):

=========  ==========================  =====================================
ID         message                     payload after the 2-byte E2E header
=========  ==========================  =====================================
0x100-103  CmdJoint12/34/56/7          q(2k+1), q(2k+2): int24, 5e-5 deg
0x110-113  TgtJoint12/34/56/7          as above (target from the planner)
0x118-11A  TgtCartXY/ZRx/RyRz          x, y, z: int24, 1e-3 mm; rx, ry, rz: 5e-5 deg
0x120      Status (multiplexed)        page, fault code / counters
0x130-13F  reserved for IMU frames     (counted as UNKNOWN_ID until then)
=========  ==========================  =====================================

Byte 0 is the CRC and the low nibble of byte 1 the rolling counter, laid out
and computed as AUTOSAR E2E Profile 1 with DataIDMode BOTH (CRC-8 SAE J1850
polynomial 0x1D over the Data ID low byte, high byte, then bytes 1..7;
counter 0..14, 15 is invalid). The high nibble of byte 1 is the set sequence
number (value frames) or the daemon state (status frame).

Everything here is pure except :class:`FrameEncoder` and
:class:`FrameAssembler`, which hold the counters a sender or receiver must
keep. Values cross this module in SI units (rad, m); the wire carries degrees
and mm. Decoding never raises: bad input bytes give a :class:`DropReason`.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from .errors import EncodeError
from .messages import (
    DROP_PAGE_BASE,
    FAULT_PAGE_BASE,
    CartesianTarget,
    DropReason,
    FaultCode,
    JointCommand,
    JointTarget,
    State,
    StatusCount,
    StatusSummary,
)

__all__ = [
    "MsgKind",
    "FrameDef",
    "DecodedFrame",
    "FRAMES",
    "FRAMES_BY_NAME",
    "KIND_IDS",
    "IMU_ID_RANGE",
    "STATUS_ID",
    "DLC",
    "COUNTER_MODULUS",
    "SEQ_MODULUS",
    "JOINT_SCALE_DEG",
    "POSITION_SCALE_MM",
    "JOINT_LIMIT_DEG",
    "POSITION_LIMIT_MM",
    "MAX_DOF",
    "STATUS_PAGES",
    "crc8_sae_j1850",
    "e2e_crc",
    "data_id_for",
    "n_parts",
    "encode_joint_frames",
    "encode_cartesian_frames",
    "encode_status_frame",
    "decode_frame",
    "FrameEncoder",
    "FrameAssembler",
    "AssemblerStats",
]

# --------------------------------------------------------------------------
# Constants of the protocol (mirrored in deploy/edgecomp.dbc; a test checks).
# --------------------------------------------------------------------------

DLC = 8
COUNTER_MODULUS = 15  # E2E Profile 1: counter 0..14, 15 is not a valid value
SEQ_MODULUS = 16
MAX_DOF = 7

JOINT_SCALE_DEG = 5e-05  # int24 -> +-419.43 deg of range, 5e-5 deg resolution
POSITION_SCALE_MM = 0.001  # int24 -> +-8388.6 mm of range, 1 um resolution
JOINT_LIMIT_DEG = 400.0
POSITION_LIMIT_MM = 8000.0
_JOINT_RAW_LIMIT = 8_000_000  # = JOINT_LIMIT_DEG / JOINT_SCALE_DEG, exactly
_POSITION_RAW_LIMIT = 8_000_000  # = POSITION_LIMIT_MM / POSITION_SCALE_MM, exactly

IMU_ID_RANGE = range(0x130, 0x140)
STATUS_ID = 0x120
_DATA_ID_BASE = 0xE000  # Data ID = 0xE000 | CAN ID


class MsgKind(enum.IntEnum):
    """The messages of the protocol (a message may span several frames)."""

    COMMAND_JOINT = 1
    TARGET_JOINT = 2
    TARGET_CARTESIAN = 3
    STATUS = 4


class _Unit(enum.IntEnum):
    DEG = 1
    MM = 2


@dataclass(frozen=True)
class FrameDef:
    """One CAN frame of the protocol.

    Attributes
    ----------
    can_id : int
        11-bit arbitration ID.
    name : str
        Message name in the DBC.
    kind : MsgKind
        The message the frame belongs to.
    part : int
        Index of the frame in its message's set (0-based).
    data_id : int
        16-bit E2E Data ID mixed into the CRC.
    signals : tuple of str
        DBC names of the value signals (``()`` for the status frame).
    units : tuple of _Unit
        Wire unit of each value signal.
    """

    can_id: int
    name: str
    kind: MsgKind
    part: int
    data_id: int
    signals: tuple
    units: tuple


def data_id_for(can_id: int) -> int:
    """The E2E Data ID of a protocol frame: ``0xE000 | can_id``."""
    return _DATA_ID_BASE | can_id


def _joint_frames(base: int, prefix: str, kind: MsgKind) -> list[FrameDef]:
    out = []
    for part in range(4):
        j1, j2 = 2 * part + 1, 2 * part + 2
        if j2 <= MAX_DOF:
            name, sigs = f"{prefix}{j1}{j2}", (f"Q{j1}", f"Q{j2}")
        else:
            name, sigs = f"{prefix}{j1}", (f"Q{j1}",)
        out.append(
            FrameDef(
                base + part,
                name,
                kind,
                part,
                data_id_for(base + part),
                sigs,
                (_Unit.DEG,) * len(sigs),
            )
        )
    return out


_FRAME_LIST = (
    _joint_frames(0x100, "CmdJoint", MsgKind.COMMAND_JOINT)
    + _joint_frames(0x110, "TgtJoint", MsgKind.TARGET_JOINT)
    + [
        FrameDef(0x118, "TgtCartXY", MsgKind.TARGET_CARTESIAN, 0, data_id_for(0x118),
                 ("X", "Y"), (_Unit.MM, _Unit.MM)),
        FrameDef(0x119, "TgtCartZRx", MsgKind.TARGET_CARTESIAN, 1, data_id_for(0x119),
                 ("Z", "Rx"), (_Unit.MM, _Unit.DEG)),
        FrameDef(0x11A, "TgtCartRyRz", MsgKind.TARGET_CARTESIAN, 2, data_id_for(0x11A),
                 ("Ry", "Rz"), (_Unit.DEG, _Unit.DEG)),
        FrameDef(STATUS_ID, "Status", MsgKind.STATUS, 0, data_id_for(STATUS_ID), (), ()),
    ]
)

#: Every frame of the protocol by arbitration ID.
FRAMES: dict[int, FrameDef] = {f.can_id: f for f in _FRAME_LIST}
#: Every frame of the protocol by DBC message name.
FRAMES_BY_NAME: dict[str, FrameDef] = {f.name: f for f in _FRAME_LIST}
#: The arbitration IDs of each message, ordered by part.
KIND_IDS: dict[MsgKind, tuple[int, ...]] = {
    k: tuple(f.can_id for f in _FRAME_LIST if f.kind == k) for k in MsgKind
}

#: Valid status pages: 0 (summary), one per DropReason, one per FaultCode.
STATUS_PAGES: frozenset[int] = frozenset(
    [0]
    + [DROP_PAGE_BASE + int(r) for r in DropReason]
    + [FAULT_PAGE_BASE + int(c) for c in FaultCode if c != FaultCode.NONE]
)
_STATE_VALUES = frozenset(int(s) for s in State)
_FAULT_VALUES = frozenset(int(c) for c in FaultCode)


def n_parts(kind: MsgKind, dof: int) -> int:
    """Number of frames in one set of ``kind`` for a robot with ``dof`` joints."""
    if kind in (MsgKind.COMMAND_JOINT, MsgKind.TARGET_JOINT):
        return (dof + 1) // 2
    if kind == MsgKind.TARGET_CARTESIAN:
        return 3
    return 1


# --------------------------------------------------------------------------
# CRC
# --------------------------------------------------------------------------


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _make_table(0x1D)


def crc8_sae_j1850(data, *, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """CRC-8 SAE J1850: polynomial 0x1D, not reflected.

    With the defaults (init 0xFF, final XOR 0xFF) this is the AUTOSAR
    ``Crc_CalculateCRC8`` / reveng "CRC-8/SAE-J1850", check value
    ``crc8_sae_j1850(b"123456789") == 0x4B``.

    Parameters
    ----------
    data : bytes-like
        Bytes to protect.
    init, xor_out : int
        Start value of the register and value XORed into the result.

    Returns
    -------
    int
        The CRC, 0..255.
    """
    crc = init
    table = _CRC8_TABLE
    for b in bytes(data):
        crc = table[crc ^ b]
    return crc ^ xor_out


def _prefix_state(data_id: int) -> int:
    # E2E P01, DataIDMode BOTH: the register starts at 0x00 (AUTOSAR start
    # value 0xFF handed in as "previous result", which the library XORs back
    # with 0xFF), takes the Data ID low byte, then high byte.
    crc = _CRC8_TABLE[data_id & 0xFF]
    return _CRC8_TABLE[crc ^ (data_id >> 8)]


_PREFIX = {can_id: _prefix_state(f.data_id) for can_id, f in FRAMES.items()}


def e2e_crc(data_id: int, frame) -> int:
    """E2E Profile 1 (DataIDMode BOTH) CRC of an 8-byte frame.

    The CRC covers the Data ID (low byte, then high byte) and bytes 1..7 of
    ``frame`` (byte 0 is where the CRC goes). Equal to AUTOSAR
    ``E2E_P01Protect`` with CRC offset 0, counter offset 8, length 64 bits;
    the effective CRC-8 parameters are polynomial 0x1D, init 0x00 and no
    final XOR.

    Parameters
    ----------
    data_id : int
        16-bit Data ID of the message.
    frame : bytes-like, length >= 8
        The frame; only bytes 1..7 are read.

    Returns
    -------
    int
        The CRC, 0..255.
    """
    crc = _prefix_state(data_id)
    table = _CRC8_TABLE
    for i in range(1, 8):
        crc = table[crc ^ frame[i]]
    return crc


def _crc_fast(prefix: int, frame) -> int:
    t = _CRC8_TABLE
    crc = t[prefix ^ frame[1]]
    crc = t[crc ^ frame[2]]
    crc = t[crc ^ frame[3]]
    crc = t[crc ^ frame[4]]
    crc = t[crc ^ frame[5]]
    crc = t[crc ^ frame[6]]
    return t[crc ^ frame[7]]


# --------------------------------------------------------------------------
# Frame codecs (pure)
# --------------------------------------------------------------------------

# crc, counter|nibble<<4, a[0:16], a[16:24] signed, b[0:16], b[16:24] signed
_VALUES = struct.Struct("<BBHbHb")
# crc, counter|state<<4, page=0, fault code, commands_out
_STATUS0 = struct.Struct("<BBBBI")
# crc, counter|state<<4, page, count, reserved
_STATUSN = struct.Struct("<BBBIB")
_PAGE = struct.Struct("<2xB5x")

_DEG_PER_RAD = 180.0 / math.pi


class DecodedFrame(NamedTuple):
    """One frame that passed the stateless checks (DLC, CRC, ranges).

    ``nibble`` is the set sequence number for value frames and the daemon
    state for the status frame. ``values`` holds the value signals in SI
    units (rad, m) for value frames, ``(page, fault_code, commands_out)`` for
    status page 0 and ``(page, count)`` for the other status pages.
    """

    can_id: int
    counter: int
    nibble: int
    values: tuple


def _to_raw(value_si: float, unit: _Unit, name: str, index: int) -> int:
    if not math.isfinite(value_si):
        raise EncodeError(f"{name}[{index}]: value {value_si!r} is not finite")
    if unit == _Unit.DEG:
        raw = round(math.degrees(value_si) / JOINT_SCALE_DEG)
        limit = _JOINT_RAW_LIMIT
    else:
        raw = round(value_si * 1000.0 / POSITION_SCALE_MM)
        limit = _POSITION_RAW_LIMIT
    if not -limit <= raw <= limit:
        wire = "+-400 deg" if unit == _Unit.DEG else "+-8000 mm"
        raise EncodeError(f"{name}[{index}]: value {value_si!r} (SI) is outside the protocol range {wire}")
    return raw


def _pack_values(fdef: FrameDef, counter: int, nibble: int, raws: tuple[int, int]) -> bytes:
    a, b = raws
    buf = bytearray(
        _VALUES.pack(0, (counter % COUNTER_MODULUS) | ((nibble % SEQ_MODULUS) << 4),
                     a & 0xFFFF, a >> 16, b & 0xFFFF, b >> 16)
    )
    buf[0] = _crc_fast(_PREFIX[fdef.can_id], buf)
    return bytes(buf)


def _check_counters(counters, n: int) -> tuple[int, ...]:
    cs = tuple(int(c) for c in counters)
    if len(cs) < n:
        raise EncodeError(f"counters: need {n} values (one per frame), got {len(cs)}")
    return cs


def encode_joint_frames(kind: MsgKind, q_rad, *, seq: int, counters) -> tuple[tuple[int, bytes], ...]:
    """Encode a joint set (target or command) into its frames.

    Parameters
    ----------
    kind : MsgKind
        ``MsgKind.TARGET_JOINT`` or ``MsgKind.COMMAND_JOINT``.
    q_rad : array_like, shape (dof,)
        Joint values [rad], 1 <= dof <= 7, each within +-400 deg.
    seq : int
        Sequence number of the set (taken modulo 16).
    counters : sequence of int
        Rolling counter of each frame, in part order (taken modulo 15).

    Returns
    -------
    tuple of (int, bytes)
        ``(arbitration_id, data)`` of each frame, ``ceil(dof / 2)`` frames.

    Raises
    ------
    EncodeError
        Wrong kind or shape, a non-finite or out-of-range value.
    """
    if kind not in (MsgKind.TARGET_JOINT, MsgKind.COMMAND_JOINT):
        raise EncodeError(f"kind: {kind!r} is not a joint message")
    q = np.asarray(q_rad, dtype=np.float64)
    if q.ndim != 1 or not 1 <= q.shape[0] <= MAX_DOF:
        raise EncodeError(f"q_rad: expected shape (dof,) with 1 <= dof <= {MAX_DOF}, got {q.shape}")
    dof = q.shape[0]
    parts = n_parts(kind, dof)
    cs = _check_counters(counters, parts)
    ids = KIND_IDS[kind]
    raws = [_to_raw(v, _Unit.DEG, "q_rad", i) for i, v in enumerate(q.tolist())]
    raws.append(0)  # unused second slot of the last frame for odd dof
    out = []
    for p in range(parts):
        fdef = FRAMES[ids[p]]
        out.append((fdef.can_id, _pack_values(fdef, cs[p], seq, (raws[2 * p], raws[2 * p + 1]))))
    return tuple(out)


def encode_cartesian_frames(xyz_m, rpy_rad, *, seq: int, counters) -> tuple[tuple[int, bytes], ...]:
    """Encode a Cartesian target into its three frames.

    Parameters
    ----------
    xyz_m : array_like, shape (3,)
        TCP position in the base frame [m], each within +-8 m.
    rpy_rad : array_like, shape (3,)
        Intrinsic XYZ Euler angles (rx, ry, rz) [rad], each within +-400 deg.
    seq : int
        Sequence number of the set (modulo 16).
    counters : sequence of int, length 3
        Rolling counter of each frame (modulo 15).

    Returns
    -------
    tuple of (int, bytes)
        Three ``(arbitration_id, data)`` frames.
    """
    xyz = np.asarray(xyz_m, dtype=np.float64)
    rpy = np.asarray(rpy_rad, dtype=np.float64)
    if xyz.shape != (3,) or rpy.shape != (3,):
        raise EncodeError(f"xyz_m and rpy_rad: expected shape (3,), got {xyz.shape} and {rpy.shape}")
    cs = _check_counters(counters, 3)
    vals = xyz.tolist() + rpy.tolist()
    out = []
    for p, can_id in enumerate(KIND_IDS[MsgKind.TARGET_CARTESIAN]):
        fdef = FRAMES[can_id]
        raws = tuple(
            _to_raw(vals[2 * p + k], fdef.units[k], "(x, y, z, rx, ry, rz)", 2 * p + k)
            for k in range(2)
        )
        out.append((can_id, _pack_values(fdef, cs[p], seq, raws)))
    return tuple(out)


def encode_status_frame(*, page: int, state: int, counter: int, fault_code: int = 0,
                        commands_out: int = 0, count: int = 0) -> tuple[int, bytes]:
    """Encode one status frame.

    Parameters
    ----------
    page : int
        0 for the summary page (``fault_code``, ``commands_out``);
        ``DropReason`` value for a drop counter, ``0x40 + FaultCode`` for a
        fault counter (``count``).
    state : int
        :class:`drivers.messages.State` value.
    counter : int
        Rolling counter (modulo 15).
    fault_code : int
        Active :class:`drivers.messages.FaultCode` (page 0).
    commands_out, count : int
        Counters; sent modulo 2**32.

    Returns
    -------
    (int, bytes)
        ``(STATUS_ID, data)``.
    """
    if page not in STATUS_PAGES:
        raise EncodeError(f"page: {page!r} is not a status page")
    if int(state) not in _STATE_VALUES:
        raise EncodeError(f"state: {state!r} is not a State")
    nib = (int(counter) % COUNTER_MODULUS) | (int(state) << 4)
    if page == 0:
        if int(fault_code) not in _FAULT_VALUES:
            raise EncodeError(f"fault_code: {fault_code!r} is not a FaultCode")
        buf = bytearray(_STATUS0.pack(0, nib, 0, int(fault_code), int(commands_out) & 0xFFFFFFFF))
    else:
        buf = bytearray(_STATUSN.pack(0, nib, page, int(count) & 0xFFFFFFFF, 0))
    buf[0] = _crc_fast(_PREFIX[STATUS_ID], buf)
    return STATUS_ID, bytes(buf)


_BYTES_TYPES = (bytes, bytearray, memoryview)


def decode_frame(can_id, data) -> DecodedFrame | DropReason:
    """Decode and check one frame without any state.

    Checks, in this order: known ID (``UNKNOWN_ID``), DLC 8 (``WRONG_DLC``),
    CRC (``BAD_CRC``), counter value 15 or reserved bits set (``GARBAGE``),
    value ranges (``OUT_OF_RANGE``). Counters, sequence and timing need state:
    see :class:`FrameAssembler`.

    Parameters
    ----------
    can_id : int
        Arbitration ID.
    data : bytes-like
        Frame payload.

    Returns
    -------
    DecodedFrame or DropReason
        Never raises.
    """
    if can_id.__class__ is not int:
        if isinstance(can_id, bool) or not isinstance(can_id, (int, np.integer)):
            return DropReason.GARBAGE
        can_id = int(can_id)
    fdef = FRAMES.get(can_id)
    if fdef is None:
        return DropReason.UNKNOWN_ID
    if not isinstance(data, _BYTES_TYPES):
        return DropReason.GARBAGE
    if isinstance(data, memoryview):
        if data.ndim != 1 or data.itemsize != 1:
            return DropReason.GARBAGE
        data = bytes(data)
    if len(data) != DLC:
        return DropReason.WRONG_DLC
    if _crc_fast(_PREFIX[fdef.can_id], data) != data[0]:
        return DropReason.BAD_CRC
    b1 = data[1]
    counter = b1 & 0x0F
    nibble = b1 >> 4
    if counter >= COUNTER_MODULUS:
        return DropReason.GARBAGE
    if fdef.kind == MsgKind.STATUS:
        page = data[2]
        if page not in STATUS_PAGES or nibble not in _STATE_VALUES:
            return DropReason.GARBAGE
        if page == 0:
            _, _, _, fault, cmds = _STATUS0.unpack(data)
            if fault not in _FAULT_VALUES:
                return DropReason.GARBAGE
            return DecodedFrame(fdef.can_id, counter, nibble, (0, fault, cmds))
        _, _, _, count, reserved = _STATUSN.unpack(data)
        if reserved:
            return DropReason.GARBAGE
        return DecodedFrame(fdef.can_id, counter, nibble, (page, count))
    _, _, alo, ahi, blo, bhi = _VALUES.unpack(data)
    a = alo + (ahi << 16)
    b = blo + (bhi << 16)
    units = fdef.units
    if len(units) == 1:
        if b:
            return DropReason.GARBAGE  # reserved slot of the joint-7 frame
        raws = (a,)
    else:
        raws = (a, b)
    values = []
    for raw, unit in zip(raws, units):
        if unit == _Unit.DEG:
            if not -_JOINT_RAW_LIMIT <= raw <= _JOINT_RAW_LIMIT:
                return DropReason.OUT_OF_RANGE
            values.append(math.radians(raw * JOINT_SCALE_DEG))
        else:
            if not -_POSITION_RAW_LIMIT <= raw <= _POSITION_RAW_LIMIT:
                return DropReason.OUT_OF_RANGE
            values.append(raw * POSITION_SCALE_MM / 1000.0)
    return DecodedFrame(fdef.can_id, counter, nibble, tuple(values))


# --------------------------------------------------------------------------
# Sender state
# --------------------------------------------------------------------------


class FrameEncoder:
    """Sender-side state: the set sequence numbers and per-ID counters.

    Every call returns the frames of one message, with the sequence number of
    that message kind and the counter of each frame advanced by one.

    Parameters
    ----------
    counter_start : int
        Initial counter of every ID (0..14).
    seq_start : int
        Initial sequence number of every message kind (0..15).
    """

    def __init__(self, *, counter_start: int = 0, seq_start: int = 0):
        self._counters = {can_id: counter_start % COUNTER_MODULUS for can_id in FRAMES}
        self._seq = {k: seq_start % SEQ_MODULUS for k in MsgKind}

    def _take(self, kind: MsgKind, parts: int) -> tuple[int, tuple[int, ...]]:
        ids = KIND_IDS[kind][:parts]
        cs = tuple(self._counters[i] for i in ids)
        seq = self._seq[kind]
        return seq, cs

    def _commit(self, kind: MsgKind, parts: int) -> None:
        for i in KIND_IDS[kind][:parts]:
            self._counters[i] = (self._counters[i] + 1) % COUNTER_MODULUS
        self._seq[kind] = (self._seq[kind] + 1) % SEQ_MODULUS

    def _joint(self, kind: MsgKind, q_rad):
        q = np.asarray(q_rad, dtype=np.float64)
        parts = n_parts(kind, q.shape[0] if q.ndim == 1 else 0)
        seq, cs = self._take(kind, max(parts, 1))
        frames = encode_joint_frames(kind, q, seq=seq, counters=cs)
        self._commit(kind, parts)
        return frames

    def joint_target(self, q_rad) -> tuple[tuple[int, bytes], ...]:
        """Frames of a joint target ``q_rad`` [rad], shape (dof,)."""
        return self._joint(MsgKind.TARGET_JOINT, q_rad)

    def joint_command(self, q_rad) -> tuple[tuple[int, bytes], ...]:
        """Frames of a corrected joint command ``q_rad`` [rad], shape (dof,)."""
        return self._joint(MsgKind.COMMAND_JOINT, q_rad)

    def cartesian_target(self, xyz_m, rpy_rad) -> tuple[tuple[int, bytes], ...]:
        """Frames of a Cartesian target (position [m], intrinsic XYZ Euler [rad])."""
        seq, cs = self._take(MsgKind.TARGET_CARTESIAN, 3)
        frames = encode_cartesian_frames(xyz_m, rpy_rad, seq=seq, counters=cs)
        self._commit(MsgKind.TARGET_CARTESIAN, 3)
        return frames

    def status(self, *, page: int, state: int, fault_code: int = 0, commands_out: int = 0,
               count: int = 0) -> tuple[int, bytes]:
        """One status frame (see :func:`encode_status_frame`)."""
        frame = encode_status_frame(page=page, state=state, counter=self._counters[STATUS_ID],
                                    fault_code=fault_code, commands_out=commands_out, count=count)
        self._counters[STATUS_ID] = (self._counters[STATUS_ID] + 1) % COUNTER_MODULUS
        return frame

    def status_cycle(self, *, state: int, fault_code: int, commands_out: int,
                     drop_counts=None, fault_counts=None) -> list[tuple[int, bytes]]:
        """All status pages: the summary, then one page per drop reason and fault code.

        Parameters
        ----------
        drop_counts : mapping DropReason -> int, optional
        fault_counts : mapping FaultCode -> int, optional
            Missing entries are sent as 0.
        """
        drop_counts = drop_counts or {}
        fault_counts = fault_counts or {}
        out = [self.status(page=0, state=state, fault_code=fault_code, commands_out=commands_out)]
        for r in DropReason:
            out.append(self.status(page=DROP_PAGE_BASE + int(r), state=state,
                                   count=int(drop_counts.get(r, 0))))
        for c in FaultCode:
            if c != FaultCode.NONE:
                out.append(self.status(page=FAULT_PAGE_BASE + int(c), state=state,
                                       count=int(fault_counts.get(c, 0))))
        return out


# --------------------------------------------------------------------------
# Receiver state
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class AssemblerStats:
    """Counters of a :class:`FrameAssembler`; every frame is in exactly one
    of ``frames_forwarded``, ``drops`` (summed) or ``frames_pending``.

    Attributes
    ----------
    frames_in : int
        Frames fed.
    frames_forwarded : int
        Frames that are part of a message handed out.
    frames_pending : int
        Frames held in a set that is not complete yet.
    messages_out : int
        Messages handed out.
    counter_gaps : int
        Frames inferred lost from counter steps within ``max_counter_delta``
        (not drops: the frame that showed the gap was taken).
    drops : dict of DropReason -> int
        Dropped frames by reason (every reason present, zeros included).
    """

    frames_in: int
    frames_forwarded: int
    frames_pending: int
    messages_out: int
    counter_gaps: int
    drops: dict

    @property
    def frames_dropped(self) -> int:
        return sum(self.drops.values())


class _Pending:
    __slots__ = ("seq", "t0", "values", "n", "parts", "last_emit_seq", "last_emit_t")

    def __init__(self, parts: int):
        self.parts = parts
        self.values = [None] * parts
        self.seq = -1
        self.t0 = 0.0
        self.n = 0
        self.last_emit_seq = -1
        self.last_emit_t = -math.inf

    def clear(self) -> None:
        for i in range(self.parts):
            self.values[i] = None
        self.seq = -1
        self.n = 0


_JOINT_KINDS = (MsgKind.TARGET_JOINT, MsgKind.COMMAND_JOINT)


class FrameAssembler:
    """Receiver-side state: counter checks and multi-frame set assembly.

    Feed every received frame to :meth:`feed`; it returns the complete
    message when a frame completes one, ``None`` when the frame was taken
    into a set still being assembled, or the :class:`DropReason` when the
    frame itself was dropped. Frames of a set that is abandoned later
    (``STALE``, ``INCOMPLETE``) are counted when that happens; see
    :meth:`stats` and ``on_drop``. Never raises on bad input.

    Rules (also in docs/can-protocol.md):

    * Counter, per arbitration ID: step 0 is ``COUNTER_REPEAT`` (dropped,
      state kept); a step of 1..``max_counter_delta`` is taken (steps > 1 are
      counted as ``counter_gaps``); a larger step is ``COUNTER_JUMP``
      (dropped, and the receiver re-synchronises to the new counter). After
      ``resync_after_s`` without a taken frame of that ID, any counter is
      taken (sender restart).
    * Sets: all frames of a set carry the same sequence number and may
      arrive in any order. A frame whose sequence number is 1..7 ahead of the
      set being assembled abandons that set (``INCOMPLETE``) and starts a new
      one; one 8..15 ahead (i.e. behind) is ``MIXED_SEQUENCE``, as is a second
      frame for a part already held, or a new set reusing the sequence number
      of the message just handed out. A set not complete within
      ``timeout_s`` of its first frame is ``STALE``, its late frames too.

    Parameters
    ----------
    dof : int
        Joints of the robot (1..7): sets the number of joint frames.
    accept : iterable of MsgKind
        Messages this receiver takes; frames of others count as
        ``UNKNOWN_ID``. The daemon takes targets, a controller commands and
        status.
    timeout_s : float
        Assembly timeout from the first frame of a set [s].
    max_counter_delta : int
        Largest counter step taken (1..14). 2 tolerates one lost frame per ID.
    resync_after_s : float
        Silence per ID after which the counter is not checked [s].
    on_drop : callable(reason, can_id, n_frames), optional
        Called for every drop (for logs); must not raise.
    """

    def __init__(self, *, dof: int, accept=(MsgKind.TARGET_JOINT, MsgKind.TARGET_CARTESIAN),
                 timeout_s: float = 0.010, max_counter_delta: int = 2,
                 resync_after_s: float = 0.5,
                 on_drop: Callable[[DropReason, int, int], None] | None = None):
        if not isinstance(dof, int) or not 1 <= dof <= MAX_DOF:
            raise ValueError(f"dof: expected an integer 1..{MAX_DOF}, got {dof!r}")
        if not 1 <= int(max_counter_delta) < COUNTER_MODULUS:
            raise ValueError(f"max_counter_delta: expected 1..{COUNTER_MODULUS - 1}, got {max_counter_delta!r}")
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s: expected a positive number, got {timeout_s!r}")
        if not (math.isfinite(resync_after_s) and resync_after_s > 0):
            raise ValueError(f"resync_after_s: expected a positive number, got {resync_after_s!r}")
        self.dof = dof
        self.accept = frozenset(MsgKind(k) for k in accept)
        self.timeout_s = float(timeout_s)
        self.max_counter_delta = int(max_counter_delta)
        self.resync_after_s = float(resync_after_s)
        self.on_drop = on_drop
        # arbitration id -> part index, only for accepted frames of this dof
        self._part: dict[int, int] = {}
        self._kind: dict[int, MsgKind] = {}
        self._pending: dict[MsgKind, _Pending] = {}
        for kind in self.accept:
            parts = n_parts(kind, dof)
            for p, can_id in enumerate(KIND_IDS[kind][:parts]):
                self._part[can_id] = p
                self._kind[can_id] = kind
            if kind != MsgKind.STATUS:
                self._pending[kind] = _Pending(parts)
        self._last_counter: dict[int, int] = {}
        self._last_t: dict[int, float] = {}
        self._drops = [0] * (max(int(r) for r in DropReason) + 1)
        self._frames_in = 0
        self._forwarded = 0
        self._messages = 0
        self._gaps = 0

    # -- accounting ---------------------------------------------------------

    def _drop(self, reason: DropReason, can_id, n: int = 1) -> DropReason:
        self._drops[reason] += n
        if self.on_drop is not None:
            try:
                self.on_drop(reason, can_id, n)
            except Exception:  # a logging hook must not break the hot path
                pass
        return reason

    def _abandon(self, kind: MsgKind, pend: _Pending, reason: DropReason) -> None:
        if pend.n:
            self._drop(reason, KIND_IDS[kind][0], pend.n)
        pend.clear()

    def stats(self) -> AssemblerStats:
        """A snapshot of the counters."""
        pending = sum(p.n for p in self._pending.values())
        return AssemblerStats(
            frames_in=self._frames_in,
            frames_forwarded=self._forwarded,
            frames_pending=pending,
            messages_out=self._messages,
            counter_gaps=self._gaps,
            drops={r: self._drops[r] for r in DropReason},
        )

    @property
    def drop_counts(self) -> dict:
        """Dropped frames by :class:`DropReason`."""
        return {r: self._drops[r] for r in DropReason}

    def count_external(self, reason: DropReason, n: int = 1) -> None:
        """Count frames dropped before they reached :meth:`feed` (e.g. a full
        receive queue: ``DropReason.OVERFLOW``) so the totals stay complete."""
        self._frames_in += n
        self._drop(DropReason(reason), None, n)

    # -- time ---------------------------------------------------------------

    def poll(self, now: float) -> int:
        """Abandon sets older than ``timeout_s`` at time ``now`` (``STALE``).

        Returns
        -------
        int
            Frames dropped.
        """
        dropped = 0
        for kind, pend in self._pending.items():
            if pend.n and now - pend.t0 > self.timeout_s:
                dropped += pend.n
                self._abandon(kind, pend, DropReason.STALE)
        return dropped

    def flush(self) -> int:
        """Abandon every set still being assembled (``INCOMPLETE``), e.g. at
        the end of a log. Returns the number of frames dropped."""
        dropped = 0
        for kind, pend in self._pending.items():
            dropped += pend.n
            self._abandon(kind, pend, DropReason.INCOMPLETE)
        return dropped

    # -- frames -------------------------------------------------------------

    def feed_message(self, msg):
        """:meth:`feed` for a ``can.Message`` (or any object with its fields).

        Error and remote frames and CAN FD frames are ``GARBAGE``; extended
        (29-bit) IDs are ``UNKNOWN_ID``.
        """
        try:
            if msg.is_error_frame or msg.is_remote_frame or getattr(msg, "is_fd", False):
                self._frames_in += 1
                return self._drop(DropReason.GARBAGE, getattr(msg, "arbitration_id", None))
            if msg.is_extended_id:
                self._frames_in += 1
                return self._drop(DropReason.UNKNOWN_ID, msg.arbitration_id)
            can_id, data, ts = msg.arbitration_id, msg.data, msg.timestamp
        except AttributeError:
            self._frames_in += 1
            return self._drop(DropReason.GARBAGE, None)
        return self.feed(can_id, data, ts)

    def feed(self, can_id, data, timestamp):
        """Take one frame.

        Parameters
        ----------
        can_id : int
            11-bit arbitration ID.
        data : bytes-like
            Payload.
        timestamp : float
            Receive time [s] (any monotonic-enough clock; python-can's).

        Returns
        -------
        JointTarget, CartesianTarget, JointCommand, StatusSummary, StatusCount, DropReason or None
            The completed message, the reason this frame was dropped, or
            ``None`` if the frame is held in a set not complete yet.
        """
        self._frames_in += 1
        try:
            t = float(timestamp)
        except (TypeError, ValueError):
            return self._drop(DropReason.GARBAGE, can_id)
        if not math.isfinite(t):
            return self._drop(DropReason.GARBAGE, can_id)
        dec = decode_frame(can_id, data)
        if dec.__class__ is DropReason:
            return self._drop(dec, can_id)
        cid = dec.can_id
        part = self._part.get(cid)
        if part is None:
            return self._drop(DropReason.UNKNOWN_ID, cid)

        # rolling counter, per ID
        last = self._last_counter.get(cid)
        if last is not None and t - self._last_t[cid] <= self.resync_after_s:
            step = (dec.counter - last) % COUNTER_MODULUS
            if step == 0:
                return self._drop(DropReason.COUNTER_REPEAT, cid)
            if step > self.max_counter_delta:
                self._last_counter[cid] = dec.counter
                self._last_t[cid] = t
                return self._drop(DropReason.COUNTER_JUMP, cid)
            self._gaps += step - 1
        self._last_counter[cid] = dec.counter
        self._last_t[cid] = t

        kind = self._kind[cid]
        if kind == MsgKind.STATUS:
            self._forwarded += 1
            self._messages += 1
            vals = dec.values
            if vals[0] == 0:
                return StatusSummary(dec.nibble, vals[1], vals[2], t)
            return StatusCount(dec.nibble, vals[0], vals[1], t)

        pend = self._pending[kind]
        seq = dec.nibble
        if pend.n:
            if t - pend.t0 > self.timeout_s:
                late_member = seq == pend.seq
                self._abandon(kind, pend, DropReason.STALE)
                if late_member:
                    return self._drop(DropReason.STALE, cid)
            else:
                ahead = (seq - pend.seq) % SEQ_MODULUS
                if ahead == 0:
                    if pend.values[part] is not None:
                        return self._drop(DropReason.MIXED_SEQUENCE, cid)
                elif ahead < SEQ_MODULUS // 2:
                    self._abandon(kind, pend, DropReason.INCOMPLETE)
                else:
                    return self._drop(DropReason.MIXED_SEQUENCE, cid)
        if not pend.n:
            if seq == pend.last_emit_seq and t - pend.last_emit_t <= self.resync_after_s:
                return self._drop(DropReason.MIXED_SEQUENCE, cid)
            pend.seq = seq
            pend.t0 = t
        pend.values[part] = dec.values
        pend.n += 1
        if pend.n < pend.parts:
            return None

        # complete
        flat = []
        for v in pend.values:
            flat.extend(v)
        n = pend.n
        pend.last_emit_seq = seq
        pend.last_emit_t = t
        pend.clear()
        self._forwarded += n
        self._messages += 1
        if kind == MsgKind.TARGET_CARTESIAN:
            return CartesianTarget(flat[0:3], flat[3:6], seq, t)
        if kind == MsgKind.TARGET_JOINT:
            return JointTarget(flat[: self.dof], seq, t)
        return JointCommand(flat[: self.dof], seq, t)
