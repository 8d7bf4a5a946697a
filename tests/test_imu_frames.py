"""drivers.imu_frames against things outside itself.

* The frame table against cantools loading deploy/edgecomp.dbc; every frame
  byte-exact with cantools both ways (hypothesis over raw values).
* The E2E CRC against a bit-serial CRC-8 written here.
* Round trips of simulated (BNO055-quantised) IMU samples through the wire.
* Every drop reason of the assembler, and a fuzzed stream from which only
  original samples may come out.
"""

from __future__ import annotations

import math
import pathlib
import random

import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import can_protocol as cp
from drivers import imu_frames as imf
from drivers.errors import EncodeError
from drivers.imu_frames import IMU_FRAMES, IMU_IDS, ImuFrameAssembler, ImuFrameEncoder, ImuSample
from drivers.messages import DropReason

DBC_PATH = pathlib.Path(__file__).resolve().parents[1] / "deploy" / "edgecomp.dbc"
SETTINGS = settings(max_examples=100, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])
DEG = math.pi / 180


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC_PATH))


def crc8_bitwise(data: bytes) -> int:
    """Bit-serial CRC-8, poly 0x1D, init 0, no final XOR (E2E P01 effective parameters)."""
    reg = 0
    for byte in data:
        for bit in range(7, -1, -1):
            top = ((reg >> 7) & 1) ^ ((byte >> bit) & 1)
            reg = (reg << 1) & 0xFF
            if top:
                reg ^= 0x1D
    return reg


def e2e_ref(can_id: int, frame: bytes) -> int:
    did = 0xE000 | can_id
    return crc8_bitwise(bytes([did & 0xFF, did >> 8]) + bytes(frame[1:8]))


def features_from_raw(raw_vec, temp, fd_list=None):
    """SI features from raw wire integers (18 int16 + temperature)."""
    out = []
    for part in range(6):
        fd = IMU_FRAMES[IMU_IDS[part]]
        out += [raw_vec[3 * part + k] * fd.factor * fd.si_per_unit for k in range(3)]
    return np.array(out + [float(temp)])


def test_feature_order_is_the_runtime_order():
    from runtime.imu import FEATURE_NAMES

    assert imf.IMU_FEATURE_ORDER == FEATURE_NAMES
    assert imf.N_IMU_FEATURES == len(FEATURE_NAMES) == 19


def test_dbc_matches_imu_frame_table(db):
    by_id = {m.frame_id: m for m in db.messages}
    assert {i for i in by_id if i in cp.IMU_ID_RANGE} == set(IMU_FRAMES)
    assert list(IMU_IDS) == sorted(IMU_FRAMES) == list(range(0x130, 0x137))
    assert not set(IMU_FRAMES) & set(cp.FRAMES)
    for can_id, fd in IMU_FRAMES.items():
        m = by_id[can_id]
        assert m.name == fd.name and m.length == cp.DLC and not m.is_extended_frame
        assert m.senders == ["Imu"]
        assert m.dbc.attributes["E2E_DataID"].value == fd.data_id == 0xE000 | can_id
        assert m.dbc.attributes["EC_Part"].value == fd.part
        assert m.dbc.attributes["GenMsgCycleTime"].value == 10
        crc, ctr, seq = (m.get_signal_by_name(n) for n in ("CRC", "Counter", "Seq"))
        assert (crc.start, crc.length, ctr.start, ctr.length, seq.start, seq.length) == (0, 8, 8, 4, 12, 4)
        for k, name in enumerate(fd.signals):
            s = m.get_signal_by_name(name)
            assert (s.start, s.length, s.is_signed, s.byte_order) == (16 + 16 * k, 16, True, "little_endian")
            assert s.scale == fd.factor and s.offset == 0
            assert (s.minimum, s.maximum) == (-fd.limit, fd.limit)
            # the protocol range fits the int16
            assert fd.limit / fd.factor <= 2**15 - 1
    t = by_id[0x136]
    sig = {s.name: s for s in t.signals}
    assert (sig["Temp"].start, sig["Temp"].length, sig["Temp"].is_signed) == (16, 8, True)
    assert (sig["Calib"].start, sig["Calib"].length, sig["Calib"].is_signed) == (24, 8, False)
    assert (sig["SampleTime"].start, sig["SampleTime"].length) == (32, 16)
    assert (sig["Reserved"].start, sig["Reserved"].length) == (48, 16)
    assert (sig["Temp"].minimum, sig["Temp"].maximum) == (imf.TEMP_MIN_C, imf.TEMP_MAX_C)


# ---------------------------------------------------------------------- byte-exact

def _raw_strategy():
    parts = []
    for part in range(6):
        lim = round(IMU_FRAMES[IMU_IDS[part]].limit / IMU_FRAMES[IMU_IDS[part]].factor)
        parts.append(st.lists(st.integers(-lim, lim), min_size=3, max_size=3))
    return st.tuples(*parts)


@SETTINGS
@given(_raw_strategy(), st.integers(imf.TEMP_MIN_C, imf.TEMP_MAX_C), st.integers(0, 255), st.integers(0, 65535),
       st.integers(0, 15), st.lists(st.integers(0, 14), min_size=7, max_size=7))
def test_frames_byte_exact_with_cantools(db, raws, temp, calib, stime, seq, counters):
    raw = [r for part in raws for r in part]
    f = features_from_raw(raw, temp)
    ours = imf.encode_imu_frames(f, seq=seq, counters=counters, calib=calib, sample_time_ms=stime)
    assert [i for i, _ in ours] == list(IMU_IDS)
    for part, (can_id, data) in enumerate(ours):
        fd = IMU_FRAMES[can_id]
        m = db.get_message_by_frame_id(can_id)
        if fd.signals:
            vals = {name: raw[3 * part + k] * fd.factor for k, name in enumerate(fd.signals)}
        else:
            vals = {"Temp": temp, "Calib": calib, "SampleTime": stime, "Reserved": 0}
        ref = bytearray(m.encode(dict(CRC=0, Counter=counters[part], Seq=seq, **vals)))
        ref[0] = e2e_ref(can_id, ref)
        assert data == bytes(ref), fd.name
        assert data[0] == cp.e2e_crc(fd.data_id, data)
        dec = db.decode_message(can_id, data)
        assert dec["Counter"] == counters[part] and dec["Seq"] == seq
        mine = imf.decode_imu_frame(can_id, data)
        assert mine.counter == counters[part] and mine.seq == seq
        if fd.signals:
            for k, name in enumerate(fd.signals):
                assert mine.values[k] == pytest.approx(dec[name] * fd.si_per_unit, rel=1e-12, abs=1e-15)
        else:
            assert mine.values == (float(temp), calib, stime)


def test_simulated_samples_cross_the_wire_unchanged():
    from runtime.robot import load_robot
    from trainer.imu_sim import simulate_imu
    from trainer.simulator import SimulatedRobot

    sim = SimulatedRobot(load_robot("kuka-kr300-r2500"))
    data = simulate_imu(sim, 400, rng=np.random.default_rng(3))
    enc, asm = ImuFrameEncoder(counter_start=5, seq_start=9), ImuFrameAssembler()
    got = []
    for k in range(len(data)):
        frames = enc.sample(data.features[k], calib=0xFF, sample_time_ms=10 * k)
        for j, (can_id, payload) in enumerate(frames):
            r = asm.feed(can_id, payload, data.t_s[k] + 1e-4 * j)
        assert isinstance(r, ImuSample)
        got.append(r.features)
    got = np.array(got)
    np.testing.assert_allclose(got, data.features, rtol=0, atol=1e-12)
    assert asm.samples_out == len(data) and sum(asm.drop_counts.values()) == 0


def test_encode_rejects_what_the_wire_cannot_carry():
    f = features_from_raw([0] * 18, 20)
    good = imf.encode_imu_frames(f, seq=0, counters=[0] * 7)
    assert len(good) == 7
    for i, v in ((0, math.nan), (3, math.inf), (9, 2001e-6), (6, -161.0), (18, 126.0), (18, math.nan)):
        g = f.copy()
        g[i] = v
        with pytest.raises(EncodeError, match=imf.IMU_FEATURE_ORDER[i]):
            imf.encode_imu_frames(g, seq=0, counters=[0] * 7)
    with pytest.raises(EncodeError, match="shape"):
        imf.encode_imu_frames(f[:18], seq=0, counters=[0] * 7)
    with pytest.raises(EncodeError, match="counters"):
        imf.encode_imu_frames(f, seq=0, counters=[0] * 6)
    with pytest.raises(EncodeError, match="calib"):
        imf.encode_imu_frames(f, seq=0, counters=[0] * 7, calib=256)
    # the protocol range holds exactly at its edge
    g = f.copy()
    g[0] = 360.0 * DEG
    assert imf.decode_imu_frame(*imf.encode_imu_frames(g, seq=0, counters=[0] * 7)[0]).values[0] == \
        pytest.approx(360.0 * DEG, abs=1e-15)


def test_decode_drop_reasons(db):
    f = features_from_raw([1] * 18, 30)
    frames = imf.encode_imu_frames(f, seq=3, counters=[1] * 7)
    can_id, data = frames[0]
    assert imf.decode_imu_frame(0x137, data) is DropReason.UNKNOWN_ID
    assert imf.decode_imu_frame(0x110, data) is DropReason.UNKNOWN_ID
    assert imf.decode_imu_frame(can_id, data[:7]) is DropReason.WRONG_DLC
    assert imf.decode_imu_frame(can_id, "x" * 8) is DropReason.GARBAGE
    assert imf.decode_imu_frame("0x130", data) is DropReason.GARBAGE
    bad = bytearray(data)
    bad[4] ^= 0x01
    assert imf.decode_imu_frame(can_id, bytes(bad)) is DropReason.BAD_CRC
    # counter 15 with a valid CRC
    c15 = bytearray(data)
    c15[1] = (c15[1] & 0xF0) | 0x0F
    c15[0] = e2e_ref(can_id, c15)
    assert imf.decode_imu_frame(can_id, bytes(c15)) is DropReason.GARBAGE
    # out of range: a raw int16 past the protocol range, made by cantools
    m = db.get_message_by_frame_id(0x131)
    raw = bytearray(m.encode({"CRC": 0, "Counter": 0, "Seq": 0, "GyrX": 2040.0, "GyrY": 0, "GyrZ": 0},
                             strict=False))
    raw[0] = e2e_ref(0x131, raw)
    assert imf.decode_imu_frame(0x131, bytes(raw)) is DropReason.OUT_OF_RANGE
    # temperature frame: reserved bits, out-of-range temperature
    t_id, t_data = frames[6]
    r = bytearray(t_data)
    r[7] = 1
    r[0] = e2e_ref(t_id, r)
    assert imf.decode_imu_frame(t_id, bytes(r)) is DropReason.GARBAGE
    r = bytearray(t_data)
    r[2] = 0x80  # -128 deg C
    r[0] = e2e_ref(t_id, r)
    assert imf.decode_imu_frame(t_id, bytes(r)) is DropReason.OUT_OF_RANGE
    # the main assembler does not take IMU frames: the daemon routes 0x130-0x13F here
    assert cp.FrameAssembler(dof=6).feed(can_id, data, 0.0) is DropReason.UNKNOWN_ID


# ---------------------------------------------------------------------- assembler

def _sample(k):
    raw = [(k * 7 + i * 13) % 200 - 100 for i in range(18)]
    return features_from_raw(raw, 20 + k % 10)


def _feed_all(asm, frames, t0, dt=1e-4):
    r = None
    for j, fr in enumerate(frames):
        r = asm.feed(*fr, t0 + dt * j)
    return r


def test_assembler_takes_a_set_in_any_order():
    enc, asm = ImuFrameEncoder(), ImuFrameAssembler()
    s0 = enc.sample(_sample(0), calib=0xF3, sample_time_ms=70000)
    for can_id, data in reversed(s0[1:]):
        assert asm.feed(can_id, data, 0.0) is None
    assert asm.frames_pending == 6
    out = asm.feed(*s0[0], 0.001)
    assert isinstance(out, ImuSample) and out.seq == 0 and out.calib == 0xF3
    assert out.sample_time_ms == 70000 % 65536 and out.timestamp == 0.001
    np.testing.assert_allclose(out.features, _sample(0), atol=1e-12)
    assert not out.features.flags.writeable
    # the next sample, in order
    assert isinstance(_feed_all(asm, enc.sample(_sample(1)), 0.01), ImuSample)
    assert asm.samples_out == 2 and sum(asm.drop_counts.values()) == 0


def test_assembler_counter_rules():
    enc, asm = ImuFrameEncoder(), ImuFrameAssembler()
    s0 = enc.sample(_sample(0))
    _feed_all(asm, s0, 0.0)
    assert asm.feed(*s0[0], 0.002) is DropReason.COUNTER_REPEAT
    for _ in range(4):  # four samples lost: counter step 5 > 2
        enc.sample(_sample(0))
    assert asm.feed(*enc.sample(_sample(5))[0], 0.05) is DropReason.COUNTER_JUMP
    # after resync_after_s of silence any counter is taken
    asm2 = ImuFrameAssembler(resync_after_s=0.5)
    _feed_all(asm2, s0, 0.0)
    late = imf.encode_imu_frames(_sample(2), seq=9, counters=[11] * 7)
    assert isinstance(_feed_all(asm2, late, 1.0), ImuSample)
    assert sum(asm2.drop_counts.values()) == 0


def test_assembler_set_rules():
    # a part twice in one set
    asm = ImuFrameAssembler()
    a = imf.encode_imu_frames(_sample(1), seq=4, counters=[0] * 7)
    b = imf.encode_imu_frames(_sample(1), seq=4, counters=[1] * 7)
    assert asm.feed(*a[0], 0.0) is None
    assert asm.feed(*b[0], 0.001) is DropReason.MIXED_SEQUENCE
    # a newer set abandons the open one
    c = imf.encode_imu_frames(_sample(2), seq=5, counters=[2] * 7)
    assert asm.feed(*c[0], 0.002) is None
    assert asm.drop_counts[DropReason.INCOMPLETE] == 1
    # a frame of an older set
    d = imf.encode_imu_frames(_sample(2), seq=3, counters=[1] * 7)
    assert asm.feed(*d[1], 0.003) is DropReason.MIXED_SEQUENCE
    # stale: the rest of set 5 arrives after the timeout (its open frame and the late one)
    assert asm.feed(*c[1], 0.020) is DropReason.STALE
    assert asm.drop_counts[DropReason.STALE] == 2
    # poll expires an open set; flush ends the input
    e = imf.encode_imu_frames(_sample(3), seq=6, counters=[4] * 7)
    assert asm.feed(*e[2], 0.030) is None
    assert asm.poll(0.035) == 0 and asm.poll(0.050) == 1
    assert asm.feed(*e[3], 0.051) is None
    assert asm.flush() == 1 and asm.drop_counts[DropReason.INCOMPLETE] == 2
    # garbage timestamps
    assert asm.feed(*e[4], math.nan) is DropReason.GARBAGE
    assert asm.feed(*e[4], "now") is DropReason.GARBAGE
    # reusing the sequence number of the sample just handed out
    asm2 = ImuFrameAssembler()
    assert isinstance(_feed_all(asm2, a, 0.0), ImuSample)
    assert asm2.feed(*b[0], 0.02) is DropReason.MIXED_SEQUENCE
    with pytest.raises(ValueError):
        ImuFrameAssembler(timeout_s=0)


def test_fuzzed_stream_yields_only_original_samples():
    rnd = random.Random(7)
    enc, asm = ImuFrameEncoder(), ImuFrameAssembler(timeout_s=0.010)
    originals = {}
    t = 0.0
    out = []
    for k in range(300):
        f = _sample(k)
        frames = list(enc.sample(f, sample_time_ms=k))
        originals[k] = f
        rnd.shuffle(frames)
        for can_id, data in frames:
            t += 0.0003
            r = rnd.random()
            if r < 0.05:
                continue  # lost
            if r < 0.10:
                b = bytearray(data)
                b[rnd.randrange(8)] ^= 1 << rnd.randrange(8)
                data = bytes(b)
            if r < 0.13:
                can_id = rnd.choice(IMU_IDS)
            res = asm.feed(can_id, data, t)
            if rnd.random() < 0.03:  # a duplicate
                asm.feed(can_id, data, t)
            if isinstance(res, ImuSample):
                out.append(res)
        t += 0.008
    assert len(out) > 50  # about 0.87^7 of 300 sets survive intact
    for s in out:
        np.testing.assert_allclose(s.features, originals[s.sample_time_ms], atol=1e-12)
