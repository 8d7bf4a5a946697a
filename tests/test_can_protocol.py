"""drivers.can_protocol against things outside itself.

* CRC-8 SAE J1850 against its published check value ("123456789" -> 0x4B,
  reveng catalogue / AUTOSAR SWS CRC) and a bit-serial reference written here;
  the E2E Profile 1 CRC against the test vectors published with the
  autosar-e2e package (Data ID 0x123, zero payload -> 0xCC, counter 1 -> 0x91).
* Every frame byte-exact against cantools loading deploy/edgecomp.dbc, both
  ways, with hypothesis over the values.
* Every drop reason of the assembler, its timeout, and a fuzzed stream in
  which nothing but an original target may ever come out.
"""

from __future__ import annotations

import math
import pathlib
import random
import struct

import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import can_protocol as cp
from drivers.can_protocol import FrameAssembler, FrameEncoder, MsgKind
from drivers.errors import EncodeError
from drivers.messages import (
    CartesianTarget,
    DropReason,
    FaultCode,
    JointCommand,
    JointTarget,
    State,
    StatusCount,
    StatusSummary,
)

DBC_PATH = pathlib.Path(__file__).resolve().parents[1] / "deploy" / "edgecomp.dbc"
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC_PATH))


def crc8_bitwise(data: bytes, init: int, xor_out: int, poly: int = 0x1D) -> int:
    """Bit-serial CRC-8, MSB first: an implementation independent of the table."""
    reg = init
    for byte in data:
        for bit in range(7, -1, -1):
            top = ((reg >> 7) & 1) ^ ((byte >> bit) & 1)
            reg = (reg << 1) & 0xFF
            if top:
                reg ^= poly
    return reg ^ xor_out


# ---------------------------------------------------------------------- CRC


def test_crc8_sae_j1850_check_value():
    assert cp.crc8_sae_j1850(b"123456789") == 0x4B


@SETTINGS
@given(st.binary(max_size=64), st.integers(0, 255), st.integers(0, 255))
def test_crc8_matches_bitwise_reference(data, init, xor_out):
    assert cp.crc8_sae_j1850(data, init=init, xor_out=xor_out) == crc8_bitwise(data, init, xor_out)


def test_e2e_p01_published_vectors():
    # autosar-e2e (MIT) tests: 8 zero bytes, Data ID 0x123, DataIDMode BOTH.
    frame = bytearray(8)
    assert cp.e2e_crc(0x123, frame) == 0xCC
    frame[1] = 0x01  # counter 1
    assert cp.e2e_crc(0x123, frame) == 0x91


@SETTINGS
@given(st.integers(0, 0xFFFF), st.binary(min_size=8, max_size=8))
def test_e2e_crc_is_crc8_over_data_id_and_bytes_1_to_7(data_id, frame):
    ref = crc8_bitwise(bytes([data_id & 0xFF, data_id >> 8]) + frame[1:], 0x00, 0x00)
    assert cp.e2e_crc(data_id, frame) == ref


# ---------------------------------------------------------------------- DBC


def test_dbc_matches_frame_table(db):
    # the IMU frames (0x130-0x13F) are held to the DBC by tests/test_imu_frames.py
    by_id = {m.frame_id: m for m in db.messages if m.frame_id not in cp.IMU_ID_RANGE}
    assert set(by_id) == set(cp.FRAMES)
    for can_id, fdef in cp.FRAMES.items():
        m = by_id[can_id]
        assert m.name == fdef.name
        assert m.length == cp.DLC
        assert not m.is_extended_frame
        assert m.dbc.attributes["E2E_DataID"].value == fdef.data_id
        assert m.dbc.attributes["EC_Part"].value == fdef.part
        crc, ctr = m.get_signal_by_name("CRC"), m.get_signal_by_name("Counter")
        assert (crc.start, crc.length, ctr.start, ctr.length) == (0, 8, 8, 4)
        for k, name in enumerate(fdef.signals):
            s = m.get_signal_by_name(name)
            assert (s.start, s.length, s.is_signed, s.byte_order) == (16 + 24 * k, 24, True, "little_endian")
            scale = cp.JOINT_SCALE_DEG if s.unit == "deg" else cp.POSITION_SCALE_MM
            assert s.scale == scale and s.offset == 0
            limit = cp.JOINT_LIMIT_DEG if s.unit == "deg" else cp.POSITION_LIMIT_MM
            assert (s.minimum, s.maximum) == (-limit, limit)
    assert not set(cp.IMU_ID_RANGE) & set(cp.FRAMES)
    status = by_id[cp.STATUS_ID]
    choices = status.get_signal_by_name("State").choices
    assert {int(k): str(v) for k, v in choices.items()} == {int(s): s.name for s in State}
    pages = {int(k) for k in status.get_signal_by_name("Page").choices}
    assert pages == set(cp.STATUS_PAGES)


def test_resolution_and_range_meet_the_requirement():
    assert cp.JOINT_SCALE_DEG <= 1e-4
    assert (2 ** 23 - 1) * cp.JOINT_SCALE_DEG >= 400.0
    assert (2 ** 23 - 1) * cp.POSITION_SCALE_MM >= cp.POSITION_LIMIT_MM


# ---------------------------------------------------------------------- byte-exact

joint_deg = st.floats(-400.0, 400.0, allow_nan=False)
pos_mm = st.floats(-8000.0, 8000.0, allow_nan=False)


def _cantools_frame(db, can_id, header, values, *, strict=True):
    """Encode with cantools; the CRC is computed over cantools' own bytes."""
    m = db.get_message_by_frame_id(can_id)
    sig = dict(header, CRC=0, **values)
    data = bytearray(m.encode(sig, strict=strict))
    data[0] = cp.e2e_crc(cp.FRAMES[can_id].data_id, data)
    return bytes(data)


@SETTINGS
@given(st.lists(joint_deg, min_size=1, max_size=7), st.integers(0, 15),
       st.lists(st.integers(0, 14), min_size=4, max_size=4),
       st.sampled_from([MsgKind.TARGET_JOINT, MsgKind.COMMAND_JOINT]))
def test_joint_frames_byte_exact_with_cantools(db, q_deg, seq, counters, kind):
    q_rad = [math.radians(v) for v in q_deg]
    # degrees(radians(x)) may land 1 ulp past 400: keep the input in range
    q_rad = [v if abs(math.degrees(v)) <= 400.0 else math.copysign(math.radians(400.0) * (1 - 1e-15), v)
             for v in q_rad]
    ours = cp.encode_joint_frames(kind, q_rad, seq=seq, counters=counters)
    assert len(ours) == (len(q_rad) + 1) // 2
    for p, (can_id, data) in enumerate(ours):
        fdef = cp.FRAMES[can_id]
        assert fdef.kind == kind and fdef.part == p
        vals = {name: math.degrees(q_rad[2 * p + k]) for k, name in enumerate(fdef.signals)
                if 2 * p + k < len(q_rad)}
        for name in fdef.signals:
            vals.setdefault(name, 0.0)
        if len(fdef.signals) == 1:
            vals["Reserved"] = 0
        ref = _cantools_frame(db, can_id, {"Counter": counters[p], "Seq": seq}, vals)
        assert data == ref, fdef.name
        # and cantools reads our bytes back to the same numbers
        dec = db.decode_message(can_id, data)
        assert dec["CRC"] == data[0] and dec["Counter"] == counters[p] and dec["Seq"] == seq
        ours_dec = cp.decode_frame(can_id, data)
        for k, name in enumerate(fdef.signals):
            assert ours_dec.values[k] == math.radians(dec[name])


@SETTINGS
@given(st.lists(pos_mm, min_size=3, max_size=3), st.lists(joint_deg, min_size=3, max_size=3),
       st.integers(0, 15), st.lists(st.integers(0, 14), min_size=3, max_size=3))
def test_cartesian_frames_byte_exact_with_cantools(db, xyz_mm, rpy_deg, seq, counters):
    xyz_m = [v / 1000.0 for v in xyz_mm]
    rpy_rad = [math.radians(v) for v in rpy_deg]
    rpy_rad = [v if abs(math.degrees(v)) <= 400.0 else math.copysign(math.radians(400.0) * (1 - 1e-15), v)
               for v in rpy_rad]
    ours = cp.encode_cartesian_frames(xyz_m, rpy_rad, seq=seq, counters=counters)
    si = xyz_m + rpy_rad
    for p, (can_id, data) in enumerate(ours):
        fdef = cp.FRAMES[can_id]
        vals = {}
        for k, name in enumerate(fdef.signals):
            v = si[2 * p + k]
            vals[name] = math.degrees(v) if name.startswith("R") else v * 1000.0
        assert data == _cantools_frame(db, can_id, {"Counter": counters[p], "Seq": seq}, vals)
        dec = db.decode_message(can_id, data)
        ours_dec = cp.decode_frame(can_id, data)
        for k, name in enumerate(fdef.signals):
            want = math.radians(dec[name]) if name.startswith("R") else dec[name] / 1000.0
            assert ours_dec.values[k] == want


@SETTINGS
@given(st.sampled_from(sorted(cp.FRAMES)), st.integers(-(2 ** 23), 2 ** 23 - 1),
       st.integers(-(2 ** 23), 2 ** 23 - 1), st.integers(0, 14), st.integers(0, 15))
def test_cantools_encoded_raw_frames_decode_the_same(db, can_id, raw_a, raw_b, counter, nib):
    """cantools -> ours: any raw value, in range or not, decodes as cantools says."""
    fdef = cp.FRAMES[can_id]
    if fdef.kind == MsgKind.STATUS:
        return
    m = db.get_message_by_frame_id(can_id)
    vals = {}
    for k, name in enumerate(fdef.signals):
        vals[name] = (raw_a, raw_b)[k] * m.get_signal_by_name(name).scale
    if len(fdef.signals) == 1:
        vals["Reserved"] = 0
    data = _cantools_frame(db, can_id, {"Counter": counter, "Seq": nib}, vals, strict=False)
    dec = cp.decode_frame(can_id, data)
    ref = db.decode_message(can_id, data)
    raws = (raw_a, raw_b)[: len(fdef.signals)]
    if any(abs(r) > 8_000_000 for r in raws):
        assert dec is DropReason.OUT_OF_RANGE
        return
    assert dec.counter == ref["Counter"] and dec.nibble == ref["Seq"]
    for k, name in enumerate(fdef.signals):
        want = math.radians(ref[name]) if m.get_signal_by_name(name).unit == "deg" else ref[name] / 1000.0
        assert dec.values[k] == want


@SETTINGS
@given(st.sampled_from(sorted(cp.STATUS_PAGES)), st.sampled_from(list(State)),
       st.sampled_from(list(FaultCode)), st.integers(0, 2 ** 32 - 1), st.integers(0, 14))
def test_status_frames_byte_exact_with_cantools(db, page, state, fault, count, counter):
    can_id, data = cp.encode_status_frame(page=page, state=state, counter=counter, fault_code=fault,
                                          commands_out=count, count=count)
    m = db.get_message_by_frame_id(can_id)
    sig = {"CRC": 0, "Counter": counter, "State": int(state), "Page": page}
    if page == 0:
        sig.update(FaultCode=int(fault), CommandsOut=count)
    else:
        name = [s.name for s in m.signals if s.multiplexer_ids == [page]][0]
        sig[name] = count
    ref = bytearray(m.encode(sig))
    ref[0] = cp.e2e_crc(cp.FRAMES[can_id].data_id, ref)
    assert data == bytes(ref)
    dec = db.decode_message(can_id, data, decode_choices=False)
    assert dec["Page"] == page and dec["State"] == int(state)
    ours = cp.decode_frame(can_id, data)
    assert ours.nibble == int(state)
    if page == 0:
        assert ours.values == (0, dec["FaultCode"], dec["CommandsOut"])
    else:
        assert ours.values == (page, count)


@SETTINGS
@given(st.lists(st.floats(-math.radians(400), math.radians(400)), min_size=1, max_size=7))
def test_joint_round_trip_within_half_lsb(q):
    frames = cp.encode_joint_frames(MsgKind.TARGET_JOINT, q, seq=3, counters=[0] * 4)
    got = []
    for can_id, data in frames:
        got.extend(cp.decode_frame(can_id, data).values)
    half_lsb = math.radians(cp.JOINT_SCALE_DEG / 2) * (1 + 1e-9)
    assert np.all(np.abs(np.array(got[: len(q)]) - q) <= half_lsb)
    # decode -> encode gives the same bytes back
    again = cp.encode_joint_frames(MsgKind.TARGET_JOINT, got[: len(q)], seq=3, counters=[0] * 4)
    assert again == frames


@pytest.mark.parametrize("bad", [[math.nan], [math.inf], [math.radians(400.001)], [[0.1, 0.2]], [0.0] * 8, []])
def test_encoder_refuses_bad_values(bad):
    with pytest.raises(EncodeError):
        cp.encode_joint_frames(MsgKind.COMMAND_JOINT, bad, seq=0, counters=[0] * 4)


def test_encoder_refuses_bad_cartesian_and_status():
    with pytest.raises(EncodeError):
        cp.encode_cartesian_frames([8.001, 0, 0], [0, 0, 0], seq=0, counters=[0] * 3)
    with pytest.raises(EncodeError):
        cp.encode_cartesian_frames([0, 0], [0, 0, 0], seq=0, counters=[0] * 3)
    with pytest.raises(EncodeError):
        cp.encode_status_frame(page=0x30, state=0, counter=0)
    with pytest.raises(EncodeError):
        cp.encode_status_frame(page=0, state=9, counter=0)


# ---------------------------------------------------------------------- assembler


def q_of(k: int, dof: int = 6) -> np.ndarray:
    """A target unique to set k, exactly representable on the wire."""
    raw = np.array([(k * 37 + 11 * j) % 4001 - 2000 for j in range(dof)], dtype=np.float64)
    return np.radians(raw * 0.05)


def feed_all(asm, frames, t):
    return [asm.feed(cid, data, t) for cid, data in frames]


def assert_accounted(asm):
    s = asm.stats()
    assert s.frames_in == s.frames_forwarded + s.frames_dropped + s.frames_pending


def test_complete_joint_set_in_any_order():
    enc, asm = FrameEncoder(), FrameAssembler(dof=6)
    frames = list(enc.joint_target(q_of(1)))
    out = feed_all(asm, frames[::-1], 1.0)
    assert out[:2] == [None, None]
    tgt = out[2]
    assert isinstance(tgt, JointTarget) and tgt.seq == 0 and tgt.timestamp == 1.0
    np.testing.assert_allclose(tgt.q_rad, q_of(1), rtol=0, atol=1e-12)
    assert not tgt.q_rad.flags.writeable
    assert asm.stats().messages_out == 1
    assert_accounted(asm)


def test_seven_joints_and_cartesian_and_command_and_status():
    enc = FrameEncoder(seq_start=5, counter_start=9)
    asm = FrameAssembler(dof=7)
    q7 = q_of(2, 7)
    tgt = feed_all(asm, enc.joint_target(q7), 0.0)[-1]
    np.testing.assert_allclose(tgt.q_rad, q7, atol=1e-12)
    cart = feed_all(asm, enc.cartesian_target([1.2345, -0.5, 2.0], [0.1, -0.2, 3.0]), 0.0)[-1]
    assert isinstance(cart, CartesianTarget) and cart.seq == 5
    np.testing.assert_allclose(cart.xyz_m, [1.2345, -0.5, 2.0], atol=5e-7)
    np.testing.assert_allclose(cart.rpy_rad, [0.1, -0.2, 3.0], atol=math.radians(2.5e-5) + 1e-12)
    ctl = FrameAssembler(dof=7, accept=(MsgKind.COMMAND_JOINT, MsgKind.STATUS))
    cmd = feed_all(ctl, enc.joint_command(q7), 0.0)[-1]
    assert isinstance(cmd, JointCommand) and cmd.dof == 7
    frames = enc.status_cycle(state=State.HOLD, fault_code=FaultCode.DEADLINE_MISS, commands_out=77,
                              drop_counts={DropReason.BAD_CRC: 4}, fault_counts={FaultCode.DEADLINE_MISS: 2})
    got = feed_all(ctl, frames, 0.0)
    assert got[0] == StatusSummary(int(State.HOLD), int(FaultCode.DEADLINE_MISS), 77, 0.0)
    counts = {g.drop_reason: g.count for g in got[1:] if isinstance(g, StatusCount) and g.drop_reason}
    faults = {g.fault_code: g.count for g in got[1:] if isinstance(g, StatusCount) and g.fault_code}
    assert counts[DropReason.BAD_CRC] == 4 and counts[DropReason.GARBAGE] == 0
    assert faults[FaultCode.DEADLINE_MISS] == 2
    assert len(got) == 1 + len(DropReason) + len(FaultCode) - 1
    # a controller does not take targets, the daemon does not take commands
    assert feed_all(ctl, enc.joint_target(q7), 0.0)[0] is DropReason.UNKNOWN_ID
    assert feed_all(asm, enc.joint_command(q7), 0.0)[0] is DropReason.UNKNOWN_ID


def test_bad_crc_and_wrong_dlc():
    enc, asm = FrameEncoder(), FrameAssembler(dof=6)
    (cid, data), *_ = enc.joint_target(q_of(3))
    flipped = bytes([data[0], data[1], data[2] ^ 0x10]) + data[3:]
    assert asm.feed(cid, flipped, 0.0) is DropReason.BAD_CRC
    assert asm.feed(cid, data[:7], 0.0) is DropReason.WRONG_DLC
    assert asm.feed(cid, data + b"\x00", 0.0) is DropReason.WRONG_DLC
    assert asm.drop_counts[DropReason.BAD_CRC] == 1 and asm.drop_counts[DropReason.WRONG_DLC] == 2
    assert_accounted(asm)


def test_counter_repeat_and_jump():
    enc, asm = FrameEncoder(), FrameAssembler(dof=6, max_counter_delta=2)
    sets = [enc.joint_target(q_of(k)) for k in range(8)]
    assert isinstance(feed_all(asm, sets[0], 0.000)[-1], JointTarget)
    # duplicate of the last frame: same counter
    assert asm.feed(*sets[0][2], 0.001) is DropReason.COUNTER_REPEAT
    # set 1 lost entirely: step 2 is within max_counter_delta -> taken, gap counted
    assert isinstance(feed_all(asm, sets[2], 0.008)[-1], JointTarget)
    assert asm.stats().counter_gaps == 3
    # sets 3, 4 lost: step 3 > 2 -> COUNTER_JUMP for every frame of set 5
    assert feed_all(asm, sets[5], 0.020) == [DropReason.COUNTER_JUMP] * 3
    # re-synchronised: set 6 is taken
    assert isinstance(feed_all(asm, sets[6], 0.024)[-1], JointTarget)
    assert asm.drop_counts[DropReason.COUNTER_REPEAT] == 1
    assert asm.drop_counts[DropReason.COUNTER_JUMP] == 3
    assert_accounted(asm)


def test_counter_resync_after_silence():
    asm = FrameAssembler(dof=6, resync_after_s=0.5)
    a, b = FrameEncoder(counter_start=0), FrameEncoder(counter_start=7, seq_start=9)
    assert isinstance(feed_all(asm, a.joint_target(q_of(1)), 0.0)[-1], JointTarget)
    # a restarted sender with other counters, after a long silence: taken
    assert isinstance(feed_all(asm, b.joint_target(q_of(2)), 1.0)[-1], JointTarget)


def test_stale_set_on_arrival_and_on_poll():
    enc, asm = FrameEncoder(), FrameAssembler(dof=6, timeout_s=0.010)
    f = enc.joint_target(q_of(4))
    assert asm.feed(*f[0], 0.000) is None
    assert asm.feed(*f[1], 0.005) is None
    # the last frame comes 12 ms after the first: the whole set is stale
    assert asm.feed(*f[2], 0.012) is DropReason.STALE
    assert asm.drop_counts[DropReason.STALE] == 3
    g = enc.joint_target(q_of(5))
    assert asm.feed(*g[0], 0.100) is None
    assert asm.poll(0.105) == 0
    assert asm.poll(0.111) == 1
    assert asm.stats().frames_pending == 0
    assert asm.drop_counts[DropReason.STALE] == 4
    assert_accounted(asm)


def test_incomplete_set_and_flush():
    enc, asm = FrameEncoder(), FrameAssembler(dof=6)
    s0, s1, s2 = (enc.joint_target(q_of(k)) for k in range(3))
    asm.feed(*s0[0], 0.0)
    asm.feed(*s0[1], 0.0)  # s0[2] lost
    out = feed_all(asm, s1, 0.004)  # newer set abandons the pending one
    assert isinstance(out[-1], JointTarget) and out[-1].seq == 1
    assert asm.drop_counts[DropReason.INCOMPLETE] == 2
    asm.feed(*s2[0], 0.008)
    assert asm.flush() == 1
    assert asm.drop_counts[DropReason.INCOMPLETE] == 3
    assert_accounted(asm)


def test_mixed_sequence():
    enc, asm = FrameEncoder(), FrameAssembler(dof=6)
    s0, s1 = enc.joint_target(q_of(0)), enc.joint_target(q_of(1))
    # reordered across sets: s1[0] overtakes s0[2]
    asm.feed(*s0[0], 0.0)
    asm.feed(*s0[1], 0.0)
    assert asm.feed(*s1[0], 0.001) is None  # abandons s0 (INCOMPLETE)
    assert asm.feed(*s0[2], 0.001) is DropReason.MIXED_SEQUENCE  # older seq
    out = feed_all(asm, s1[1:], 0.002)
    assert isinstance(out[-1], JointTarget) and out[-1].seq == 1
    np.testing.assert_allclose(out[-1].q_rad, q_of(1), atol=1e-12)
    # a second frame for a part already held, with a fresh counter but the same seq
    frames = cp.encode_joint_frames(MsgKind.TARGET_JOINT, q_of(2), seq=2, counters=[2, 2, 2])
    again = cp.encode_joint_frames(MsgKind.TARGET_JOINT, q_of(3), seq=2, counters=[3, 3, 3])
    assert asm.feed(*frames[0], 0.003) is None
    assert asm.feed(*again[0], 0.003) is DropReason.MIXED_SEQUENCE
    feed_all(asm, frames[1:], 0.003)
    # a new set that reuses the sequence number just handed out
    reuse = cp.encode_joint_frames(MsgKind.TARGET_JOINT, q_of(4), seq=2, counters=[4, 4, 4])
    assert asm.feed(*reuse[0], 0.004) is DropReason.MIXED_SEQUENCE
    assert asm.drop_counts[DropReason.MIXED_SEQUENCE] == 3
    assert_accounted(asm)


def test_out_of_range_unknown_id_and_garbage(db):
    asm = FrameAssembler(dof=6)
    # 410 deg is a valid int24 but outside the protocol range: made by cantools
    data = _cantools_frame(db, 0x110, {"Counter": 0, "Seq": 0}, {"Q1": 410.0, "Q2": 0.0}, strict=False)
    assert asm.feed(0x110, data, 0.0) is DropReason.OUT_OF_RANGE
    cart = _cantools_frame(db, 0x118, {"Counter": 0, "Seq": 0}, {"X": -8100.0, "Y": 0.0}, strict=False)
    assert asm.feed(0x118, cart, 0.0) is DropReason.OUT_OF_RANGE
    # unknown: foreign ID, reserved IMU ID, joint 7 frame on a 6-joint robot, extended ID
    assert asm.feed(0x7FF, bytes(8), 0.0) is DropReason.UNKNOWN_ID
    assert asm.feed(0x130, bytes(8), 0.0) is DropReason.UNKNOWN_ID
    j7 = cp.encode_joint_frames(MsgKind.TARGET_JOINT, q_of(1, 7), seq=0, counters=[0] * 4)[3]
    assert asm.feed(*j7, 0.0) is DropReason.UNKNOWN_ID

    class Msg:
        arbitration_id, data, timestamp = 0x110, bytes(8), 0.0
        is_error_frame = is_remote_frame = is_fd = False
        is_extended_id = True

    assert asm.feed_message(Msg()) is DropReason.UNKNOWN_ID
    Msg.is_extended_id, Msg.is_error_frame = False, True
    assert asm.feed_message(Msg()) is DropReason.GARBAGE
    assert asm.feed_message(object()) is DropReason.GARBAGE
    # garbage: wrong types, non-finite time, counter 15, reserved bits set
    assert asm.feed(0x110, "not bytes", 0.0) is DropReason.GARBAGE
    assert asm.feed(0x110, None, 0.0) is DropReason.GARBAGE
    assert asm.feed("0x110", bytes(8), 0.0) is DropReason.GARBAGE
    assert asm.feed(0x110, bytes(8), math.nan) is DropReason.GARBAGE
    assert asm.feed(0x110, bytes(8), None) is DropReason.GARBAGE
    c15 = _cantools_frame(db, 0x111, {"Counter": 15, "Seq": 0}, {"Q3": 0.0, "Q4": 0.0}, strict=False)
    assert asm.feed(0x111, c15, 0.0) is DropReason.GARBAGE
    asm7 = FrameAssembler(dof=7)
    res = _cantools_frame(db, 0x113, {"Counter": 0, "Seq": 0}, {"Q7": 1.0, "Reserved": 5}, strict=False)
    assert asm7.feed(0x113, res, 0.0) is DropReason.GARBAGE
    asm.count_external(DropReason.OVERFLOW, 3)
    d = asm.drop_counts
    assert d[DropReason.OUT_OF_RANGE] == 2 and d[DropReason.UNKNOWN_ID] == 4
    assert d[DropReason.GARBAGE] == 8 and d[DropReason.OVERFLOW] == 3
    assert_accounted(asm)


def test_every_drop_reason_is_exercised():
    """Guard: a new DropReason needs a test above (the names are grepped here)."""
    src = pathlib.Path(__file__).read_text()
    for r in DropReason:
        assert src.count(f"DropReason.{r.name}") >= 2, r


@SETTINGS
@given(st.lists(st.tuples(st.integers(-5, 0x800), st.binary(max_size=12),
                          st.floats(allow_nan=True, allow_infinity=True)), max_size=40))
def test_random_frames_never_raise_and_are_accounted(frames):
    asm = FrameAssembler(dof=6)
    for cid, data, t in frames:
        r = asm.feed(cid, data, t)
        assert r is None or isinstance(r, (DropReason, JointTarget, CartesianTarget))
    asm.poll(1e9)
    asm.flush()
    s = asm.stats()
    assert s.frames_in == len(frames) == s.frames_forwarded + s.frames_dropped


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 2 ** 32 - 1))
def test_faulty_stream_forwards_only_original_targets(seed):
    """Drop, duplicate, reorder, bit-flip, delay: whatever comes out is one of the
    sets that went in, whole, with its own sequence number."""
    rng = random.Random(seed)
    enc = FrameEncoder()
    sent = {}
    stream = []
    t = 0.0
    for k in range(60):
        q = q_of(k)
        frames = enc.joint_target(q)
        sent[k % 16, tuple(np.round(np.degrees(q) / cp.JOINT_SCALE_DEG).astype(int))] = k
        for cid, data in frames:
            stream.append([t, cid, data])
            t += 0.0002
        t += 0.004
    out = []
    for item in stream:
        roll = rng.random()
        if roll < 0.05:
            continue  # lost
        if roll < 0.10:
            out.append(list(item))  # duplicated
        elif roll < 0.15:
            b = bytearray(item[2])
            b[rng.randrange(8)] ^= 1 << rng.randrange(8)
            item = [item[0], item[1], bytes(b)]
        elif roll < 0.18:
            item = [item[0] + 0.02, item[1], item[2]]  # late
        elif roll < 0.20:
            item = [item[0], item[1], bytes(rng.randrange(256) for _ in range(rng.randrange(10)))]
        out.append(item)
    for i in range(len(out) - 1):
        if rng.random() < 0.05:
            out[i], out[i + 1] = out[i + 1], out[i]  # reordered
    asm = FrameAssembler(dof=6)
    got = 0
    for t, cid, data in sorted(out, key=lambda x: x[0]) if seed % 2 else out:
        r = asm.feed(cid, data, t)
        if isinstance(r, JointTarget):
            key = (r.seq, tuple(np.round(np.degrees(r.q_rad) / cp.JOINT_SCALE_DEG).astype(int)))
            assert key in sent, "forwarded a set that was never sent"
            got += 1
    asm.flush()
    s = asm.stats()
    assert s.frames_in == len(out) == s.frames_forwarded + s.frames_dropped
    assert got == s.messages_out and got > 0


def test_struct_layout_is_documented_one():
    """The header nibbles: counter low, sequence high (byte 1)."""
    (cid, data), *_ = cp.encode_joint_frames(MsgKind.TARGET_JOINT, [0.0] * 6, seq=0xA, counters=[0x3] * 3)
    assert data[1] == 0xA3 and struct.unpack("<BB6x", data)[1] == 0xA3
