"""IMU frames of the edgecomp CAN protocol (IDs 0x130-0x136 of the reserved 0x130-0x13F).

One IMU sample (the 19 features of a BNO055-class sensor on the tool) is a
set of seven frames with the same Seq, sent back to back at the sensor's
rate (100 Hz). Classic CAN, 11-bit IDs, DLC 8, Intel byte order, and the
2-byte E2E header of every protocol frame (``drivers.can_protocol``: byte 0
CRC of AUTOSAR E2E Profile 1 over Data ID ``0xE000 | ID`` and bytes 1..7,
byte 1 counter 0..14 | Seq << 4). Described for tools in
``deploy/edgecomp.dbc`` and for people in ``docs/imu.md``;
``tests/test_imu_frames.py`` holds this module byte-exact to cantools on
that DBC.

=====  =========  =====================================  =================  ==============
ID     name       bytes 2-3, 4-5, 6-7 (int16)            factor             protocol range
=====  =========  =====================================  =================  ==============
0x130  ImuOri     OriX (roll), OriY (pitch), OriZ (hdg)  0.0625 deg         +-360 deg
0x131  ImuGyr     GyrX, GyrY, GyrZ                       0.0625 deg/s       +-2000 deg/s
0x132  ImuAcc     AccX, AccY, AccZ (accelerometer)       0.01 m/s^2         +-160 m/s^2
0x133  ImuMag     MagX, MagY, MagZ                       0.0625 uT          +-2000 uT
0x134  ImuLin     LinX, LinY, LinZ (linear accel.)       0.01 m/s^2         +-160 m/s^2
0x135  ImuGrv     GrvX, GrvY, GrvZ (gravity vector)      0.01 m/s^2         +-160 m/s^2
0x136  ImuTemp    Temp int8 [deg C] (byte 2), Calib      1 deg C, -, 1 ms   -40..125 deg C
                  uint8 (byte 3), SampleTime uint16
                  (bytes 4-5), Reserved 0 (bytes 6-7)
=====  =========  =====================================  =================  ==============

The factors are the BNO055's output LSBs, so the sensor's values cross the
bus unchanged. Values cross this module in SI (rad, rad/s, m/s^2, T; deg C
for the temperature), in the feature order of ``runtime.imu.FEATURE_NAMES``
(:data:`IMU_FEATURE_ORDER`; ``drivers`` does not import ``runtime``, a test
checks they agree). Decoding never raises: bad input gives a
:class:`drivers.messages.DropReason`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from .can_protocol import COUNTER_MODULUS, DLC, IMU_ID_RANGE, SEQ_MODULUS, data_id_for, e2e_crc
from .errors import EncodeError
from .messages import DropReason

__all__ = [
    "ImuFrameDef",
    "IMU_FRAMES",
    "IMU_FRAMES_BY_NAME",
    "IMU_IDS",
    "IMU_FEATURE_ORDER",
    "N_IMU_FEATURES",
    "ImuSample",
    "DecodedImuFrame",
    "encode_imu_frames",
    "decode_imu_frame",
    "ImuFrameEncoder",
    "ImuFrameAssembler",
]

_DEG = math.pi / 180.0

IMU_FEATURE_ORDER: tuple[str, ...] = tuple(f"{g}_{a}" for g in ("ori", "gyr", "acc", "mag", "lin", "grv")
                                           for a in "xyz") + ("temp",)
N_IMU_FEATURES = 19


@dataclass(frozen=True)
class ImuFrameDef:
    """One IMU frame.

    Attributes
    ----------
    can_id, name, part, data_id
        Arbitration ID, DBC name, index in the sample's set (0..6), E2E Data ID.
    signals : tuple of str
        DBC names of the three int16 value signals (``()`` for ImuTemp).
    factor : float
        Wire unit per bit (deg, deg/s, m/s^2, uT).
    si_per_unit : float
        SI value of one wire unit (rad per deg, T per uT, ...).
    limit : float
        Protocol range in wire units (``+-limit``).
    """

    can_id: int
    name: str
    part: int
    data_id: int
    signals: tuple
    factor: float
    si_per_unit: float
    limit: float


def _vec(can_id, name, part, prefix, factor, si, limit):
    return ImuFrameDef(can_id, name, part, data_id_for(can_id), tuple(f"{prefix}{a}" for a in "XYZ"), factor, si,
                       limit)


_LIST = (
    _vec(0x130, "ImuOri", 0, "Ori", 0.0625, _DEG, 360.0),
    _vec(0x131, "ImuGyr", 1, "Gyr", 0.0625, _DEG, 2000.0),
    _vec(0x132, "ImuAcc", 2, "Acc", 0.01, 1.0, 160.0),
    _vec(0x133, "ImuMag", 3, "Mag", 0.0625, 1e-6, 2000.0),
    _vec(0x134, "ImuLin", 4, "Lin", 0.01, 1.0, 160.0),
    _vec(0x135, "ImuGrv", 5, "Grv", 0.01, 1.0, 160.0),
    ImuFrameDef(0x136, "ImuTemp", 6, data_id_for(0x136), (), 1.0, 1.0, 125.0),
)
#: The IMU frames by arbitration ID.
IMU_FRAMES: dict[int, ImuFrameDef] = {f.can_id: f for f in _LIST}
#: The IMU frames by DBC name.
IMU_FRAMES_BY_NAME: dict[str, ImuFrameDef] = {f.name: f for f in _LIST}
#: IDs of one sample's set, in part order.
IMU_IDS: tuple[int, ...] = tuple(f.can_id for f in _LIST)
assert all(i in IMU_ID_RANGE for i in IMU_IDS)

TEMP_MIN_C, TEMP_MAX_C = -40, 125
_VEC = struct.Struct("<BBhhh")
_TEMP = struct.Struct("<BBbBHH")
_RAW = {f.can_id: round(f.limit / f.factor) for f in _LIST}  # raw protocol limits (exact)


def _crc(can_id: int, buf) -> int:
    return e2e_crc(data_id_for(can_id), buf)


@dataclass(frozen=True, slots=True, eq=False)
class ImuSample:
    """One complete, validated IMU sample.

    Attributes
    ----------
    features : ndarray, shape (19,)
        SI units, order :data:`IMU_FEATURE_ORDER`; read-only.
    calib : int
        The sensor's calibration status byte (BNO055 CALIB_STAT: bits 6-7
        system, 4-5 gyro, 2-3 accelerometer, 0-1 magnetometer; 3 = calibrated).
    sample_time_ms : int
        The sensor's time stamp of the sample, ms, wraps at 65536.
    seq : int
        Sequence number of the set (0..15).
    timestamp : float
        Receive time of the frame that completed the sample [s].
    """

    features: np.ndarray
    calib: int
    sample_time_ms: int
    seq: int
    timestamp: float

    def __post_init__(self):
        a = np.array(self.features, dtype=np.float64).reshape(-1)
        if a.shape != (N_IMU_FEATURES,):
            raise ValueError(f"features: expected {N_IMU_FEATURES} values, got {a.size}")
        a.flags.writeable = False
        object.__setattr__(self, "features", a)


class DecodedImuFrame(tuple):
    """``(can_id, counter, seq, values)``: one frame that passed the stateless checks.

    ``values``: three SI values (vector frames) or ``(temp_c, calib, sample_time_ms)`` (ImuTemp).
    """

    __slots__ = ()

    def __new__(cls, can_id, counter, seq, values):
        return tuple.__new__(cls, (can_id, counter, seq, values))

    can_id = property(lambda s: s[0])
    counter = property(lambda s: s[1])
    seq = property(lambda s: s[2])
    values = property(lambda s: s[3])


def encode_imu_frames(features, *, seq: int, counters, calib: int = 0,
                      sample_time_ms: int = 0) -> tuple[tuple[int, bytes], ...]:
    """Encode one IMU sample into its seven frames.

    Parameters
    ----------
    features : array_like, shape (19,)
        SI units, :data:`IMU_FEATURE_ORDER`; each within the protocol range
        (values are rounded to the wire resolution, ties to even).
    seq : int
        Sequence number of the set (modulo 16).
    counters : sequence of int, length 7
        Rolling counter of each frame in part order (modulo 15).
    calib : int
        Calibration status byte 0..255.
    sample_time_ms : int
        Sensor time stamp (sent modulo 65536).

    Returns
    -------
    tuple of (int, bytes)

    Raises
    ------
    EncodeError
        Wrong shape, a non-finite or out-of-range value, a bad calib byte.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.shape != (N_IMU_FEATURES,):
        raise EncodeError(f"features: expected shape ({N_IMU_FEATURES},), got {f.shape}")
    cs = tuple(int(c) for c in counters)
    if len(cs) < len(_LIST):
        raise EncodeError(f"counters: need {len(_LIST)} values (one per frame), got {len(cs)}")
    if not (isinstance(calib, (int, np.integer)) and 0 <= int(calib) <= 255):
        raise EncodeError(f"calib: expected an integer 0..255, got {calib!r}")
    vals = f.tolist()
    nib = (int(seq) % SEQ_MODULUS) << 4
    out = []
    for fd in _LIST[:6]:
        raws = []
        for k in range(3):
            i = 3 * fd.part + k
            v = vals[i]
            if not math.isfinite(v):
                raise EncodeError(f"features[{i}] ({IMU_FEATURE_ORDER[i]}): value {v!r} is not finite")
            raw = round(v / fd.si_per_unit / fd.factor)
            if not -_RAW[fd.can_id] <= raw <= _RAW[fd.can_id]:
                raise EncodeError(f"features[{i}] ({IMU_FEATURE_ORDER[i]}): value {v!r} (SI) is outside the "
                                  f"protocol range +-{fd.limit:g}")
            raws.append(raw)
        buf = bytearray(_VEC.pack(0, (cs[fd.part] % COUNTER_MODULUS) | nib, *raws))
        buf[0] = _crc(fd.can_id, buf)
        out.append((fd.can_id, bytes(buf)))
    t = vals[18]
    if not math.isfinite(t):
        raise EncodeError(f"features[18] (temp): value {t!r} is not finite")
    traw = round(t)
    if not TEMP_MIN_C <= traw <= TEMP_MAX_C:
        raise EncodeError(f"features[18] (temp): {t!r} deg C is outside {TEMP_MIN_C}..{TEMP_MAX_C}")
    fd = _LIST[6]
    buf = bytearray(_TEMP.pack(0, (cs[6] % COUNTER_MODULUS) | nib, traw, int(calib), int(sample_time_ms) & 0xFFFF, 0))
    buf[0] = _crc(fd.can_id, buf)
    out.append((fd.can_id, bytes(buf)))
    return tuple(out)


def decode_imu_frame(can_id, data) -> DecodedImuFrame | DropReason:
    """Decode and check one IMU frame without state.

    Checks in the order of ``can_protocol.decode_frame``: known ID
    (``UNKNOWN_ID``), DLC 8 (``WRONG_DLC``), CRC (``BAD_CRC``), counter 15
    or reserved bits (``GARBAGE``), ranges (``OUT_OF_RANGE``). Never raises.
    """
    if isinstance(can_id, bool) or not isinstance(can_id, (int, np.integer)):
        return DropReason.GARBAGE
    fd = IMU_FRAMES.get(int(can_id))
    if fd is None:
        return DropReason.UNKNOWN_ID
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return DropReason.GARBAGE
    if isinstance(data, memoryview):
        if data.ndim != 1 or data.itemsize != 1:
            return DropReason.GARBAGE
        data = bytes(data)
    if len(data) != DLC:
        return DropReason.WRONG_DLC
    if _crc(fd.can_id, data) != data[0]:
        return DropReason.BAD_CRC
    counter, seq = data[1] & 0x0F, data[1] >> 4
    if counter >= COUNTER_MODULUS:
        return DropReason.GARBAGE
    if fd.part == 6:
        _, _, temp, calib, stime, reserved = _TEMP.unpack(data)
        if reserved:
            return DropReason.GARBAGE
        if not TEMP_MIN_C <= temp <= TEMP_MAX_C:
            return DropReason.OUT_OF_RANGE
        return DecodedImuFrame(fd.can_id, counter, seq, (float(temp), calib, stime))
    _, _, a, b, c = _VEC.unpack(data)
    lim = _RAW[fd.can_id]
    if not (-lim <= a <= lim and -lim <= b <= lim and -lim <= c <= lim):
        return DropReason.OUT_OF_RANGE
    k = fd.factor * fd.si_per_unit
    return DecodedImuFrame(fd.can_id, counter, seq, (a * k, b * k, c * k))


class ImuFrameEncoder:
    """Sender state (the IMU node, or a simulator): Seq per sample, counter per ID."""

    def __init__(self, *, counter_start: int = 0, seq_start: int = 0):
        self._counters = [counter_start % COUNTER_MODULUS] * len(_LIST)
        self._seq = seq_start % SEQ_MODULUS

    def sample(self, features, *, calib: int = 0, sample_time_ms: int = 0) -> tuple[tuple[int, bytes], ...]:
        """The seven frames of one sample (then Seq and counters advance)."""
        frames = encode_imu_frames(features, seq=self._seq, counters=self._counters, calib=calib,
                                   sample_time_ms=sample_time_ms)
        self._counters = [(c + 1) % COUNTER_MODULUS for c in self._counters]
        self._seq = (self._seq + 1) % SEQ_MODULUS
        return frames


class ImuFrameAssembler:
    """Receiver state: per-ID counter checks and set assembly into :class:`ImuSample`.

    The rules of ``can_protocol.FrameAssembler`` (docs/can-protocol.md),
    for the one message kind "IMU sample": counter step 0 ``COUNTER_REPEAT``,
    step > ``max_counter_delta`` ``COUNTER_JUMP`` (then re-synchronised),
    any step after ``resync_after_s`` of silence; a set is the seven frames
    with one Seq in any order; a Seq 1..7 ahead abandons the open set
    (``INCOMPLETE``), one behind or a part already held is
    ``MIXED_SEQUENCE``, a set not complete within ``timeout_s`` of its first
    frame is ``STALE`` (and so are its late frames). Never raises on bad
    input.

    Parameters
    ----------
    timeout_s : float
        Assembly timeout (default 10 ms: the seven frames go back to back).
    max_counter_delta : int
    resync_after_s : float

    Attributes
    ----------
    drop_counts : dict of DropReason -> int
    samples_out, frames_in : int
    """

    def __init__(self, *, timeout_s: float = 0.010, max_counter_delta: int = 2, resync_after_s: float = 0.5):
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s: expected a positive number, got {timeout_s!r}")
        if not 1 <= int(max_counter_delta) < COUNTER_MODULUS:
            raise ValueError(f"max_counter_delta: expected 1..{COUNTER_MODULUS - 1}, got {max_counter_delta!r}")
        self.timeout_s = float(timeout_s)
        self.max_counter_delta = int(max_counter_delta)
        self.resync_after_s = float(resync_after_s)
        self.drop_counts = {r: 0 for r in DropReason}
        self.samples_out = 0
        self.frames_in = 0
        self._last_counter: dict[int, int] = {}
        self._last_t: dict[int, float] = {}
        self._values = [None] * len(_LIST)
        self._n = 0
        self._seq = -1
        self._t0 = 0.0
        self._last_emit_seq = -1
        self._last_emit_t = -math.inf

    def _drop(self, reason: DropReason, n: int = 1) -> DropReason:
        self.drop_counts[reason] += n
        return reason

    def _abandon(self, reason: DropReason) -> None:
        if self._n:
            self.drop_counts[reason] += self._n
        self._values = [None] * len(_LIST)
        self._n = 0
        self._seq = -1

    @property
    def frames_pending(self) -> int:
        return self._n

    def poll(self, now: float) -> int:
        """Abandon the open set if it is older than ``timeout_s`` at ``now``; frames dropped."""
        if self._n and now - self._t0 > self.timeout_s:
            n = self._n
            self._abandon(DropReason.STALE)
            return n
        return 0

    def flush(self) -> int:
        """End of input: the open set is ``INCOMPLETE``; frames dropped."""
        n = self._n
        self._abandon(DropReason.INCOMPLETE)
        return n

    def feed(self, can_id, data, timestamp):
        """Take one frame; returns the completed :class:`ImuSample`, a :class:`DropReason`, or None (held)."""
        self.frames_in += 1
        try:
            t = float(timestamp)
        except (TypeError, ValueError):
            return self._drop(DropReason.GARBAGE)
        if not math.isfinite(t):
            return self._drop(DropReason.GARBAGE)
        dec = decode_imu_frame(can_id, data)
        if isinstance(dec, DropReason):
            return self._drop(dec)
        cid = dec.can_id
        last = self._last_counter.get(cid)
        if last is not None and t - self._last_t[cid] <= self.resync_after_s:
            step = (dec.counter - last) % COUNTER_MODULUS
            if step == 0:
                return self._drop(DropReason.COUNTER_REPEAT)
            if step > self.max_counter_delta:
                self._last_counter[cid] = dec.counter
                self._last_t[cid] = t
                return self._drop(DropReason.COUNTER_JUMP)
        self._last_counter[cid] = dec.counter
        self._last_t[cid] = t
        part = IMU_FRAMES[cid].part
        seq = dec.seq
        if self._n:
            if t - self._t0 > self.timeout_s:
                late = seq == self._seq
                self._abandon(DropReason.STALE)
                if late:
                    return self._drop(DropReason.STALE)
            else:
                ahead = (seq - self._seq) % SEQ_MODULUS
                if ahead == 0:
                    if self._values[part] is not None:
                        return self._drop(DropReason.MIXED_SEQUENCE)
                elif ahead < SEQ_MODULUS // 2:
                    self._abandon(DropReason.INCOMPLETE)
                else:
                    return self._drop(DropReason.MIXED_SEQUENCE)
        if not self._n:
            if seq == self._last_emit_seq and t - self._last_emit_t <= self.resync_after_s:
                return self._drop(DropReason.MIXED_SEQUENCE)
            self._seq = seq
            self._t0 = t
        self._values[part] = dec.values
        self._n += 1
        if self._n < len(_LIST):
            return None
        vals = self._values
        feats = [v for fv in vals[:6] for v in fv] + [vals[6][0]]
        sample = ImuSample(np.array(feats), int(vals[6][1]), int(vals[6][2]), seq, t)
        self._last_emit_seq, self._last_emit_t = seq, t
        self._values = [None] * len(_LIST)
        self._n = 0
        self._seq = -1
        self.samples_out += 1
        return sample
