"""drivers.modbus_server driven by real clients on 127.0.0.1, ephemeral ports.

Debian's ``mbpoll`` (an independent C implementation of a Modbus master,
libmodbus) writes targets, commits them, reads the outputs and is refused
outside the writable block; pymodbus' own client checks the rest of the map.
mbpoll is required: without it these tests fail and say how to install it.
"""

from __future__ import annotations

import math
import re
import shutil
import struct
import subprocess

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from drivers import modbus_server as ms
from drivers.errors import DriverConfigError, EncodeError, TransportError
from drivers.messages import CartesianTarget, DropReason, FaultCode, JointTarget, State

HOST = "127.0.0.1"


@pytest.fixture(scope="module")
def mbpoll():
    path = shutil.which("mbpoll")
    if path is None:
        pytest.fail("mbpoll is not installed: it is the independent Modbus client these tests use. "
                    "Install it with: apt-get update && apt-get install -y mbpoll")
    return path


@pytest.fixture
def server():
    srv = ms.ModbusTargetServer(ms.ModbusServerConfig(host=HOST, port=0, dof=6))
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture
def client(server):
    c = ModbusTcpClient(HOST, port=server.port, timeout=2)
    assert c.connect()
    yield c
    c.close()


def run_mbpoll(mbpoll, port, *args):
    """mbpoll, PDU addressing (-0), one poll (-1); returns (exit code, output)."""
    cmd = [mbpoll, "-m", "tcp", "-p", str(port), "-0", "-1", "-o", "2", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    return r.returncode, r.stdout + r.stderr


def mbpoll_read(mbpoll, port, ref, count, kind):
    code, out = run_mbpoll(mbpoll, port, "-t", kind, *(["-B"] if "float" in kind or "int" in kind else []),
                           "-r", str(ref), "-c", str(count), HOST)
    assert code == 0, out
    vals = re.findall(r"^\[(\d+)\]:\s+(\S+)", out, flags=re.M)
    assert [int(a) for a, _ in vals][:1] == [ref], out
    return [float(v) for _, v in vals]


def f32(x) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


# ---------------------------------------------------------------------- mbpoll


def test_mbpoll_writes_target_commit_and_reads_outputs(mbpoll, server):
    port = server.port
    q_deg = ["12.5", "-45.125", "90.0001", "-179.99", "0.333", "399.5"]
    assert run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ms.HR_TARGET_KIND), HOST, "1")[0] == 0
    code, out = run_mbpoll(mbpoll, port, "-t", "4:float", "-B", "-r", str(ms.HR_TARGET_VALUES), HOST,
                           "--", *q_deg)
    assert code == 0, out
    assert server.get_target() is None  # not committed yet
    assert run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ms.HR_COMMIT), HOST, "41")[0] == 0
    tgt = server.get_target(timeout_s=1.0)
    assert isinstance(tgt, JointTarget) and tgt.seq == 41
    np.testing.assert_array_equal(tgt.q_rad, np.radians([f32(float(v)) for v in q_deg]))
    assert server.get_target() is None  # exactly one target per commit

    # the application publishes its corrected command; mbpoll reads it back
    q_cmd = np.radians([12.51, -45.12, 90.0, -180.0, 0.3, 399.49])
    server.publish(q_cmd_rad=q_cmd, seq_echo=tgt.seq, state=State.COMPENSATING, commands_out=1234567,
                   drop_counts={DropReason.BAD_CRC: 70000, DropReason.STALE: 3},
                   fault_counts={FaultCode.DEADLINE_MISS: 2})
    got = mbpoll_read(mbpoll, port, ms.OUT_Q_CMD, 6, "4:float")
    np.testing.assert_allclose(got, np.degrees(q_cmd), rtol=1e-5)  # mbpoll prints 6 digits
    head = mbpoll_read(mbpoll, port, ms.OUT_SEQ_ECHO, 5, "3")  # input registers, FC 4
    assert head == [41, int(State.COMPENSATING) | ms.STATUS_OUTPUT_VALID, 6, 0, 41]
    cnt = mbpoll_read(mbpoll, port, ms.OUT_COMMANDS_OUT, 3, "4:int")
    assert cnt == [1234567, 1, 0]  # commands out, commits accepted, commits rejected
    crc = ms.OUT_DROP_COUNTS + 2 * (int(DropReason.BAD_CRC) - 1)
    assert mbpoll_read(mbpoll, port, crc, 1, "4:int") == [70000]


def test_mbpoll_write_outside_writable_block_is_refused(mbpoll, server):
    port = server.port
    for ref in (ms.OUT_SEQ_ECHO, ms.OUT_Q_CMD, 50, ms.WRITABLE_COUNT, 5000):
        code, out = run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ref), HOST, "7")
        assert code != 0 and "Illegal data address" in out, (ref, out)
    # a write that starts inside and runs past the writable block is refused whole
    code, out = run_mbpoll(mbpoll, port, "-t", "4", "-r", str(ms.HR_COMMIT), HOST, "9", "9")
    assert code != 0 and "Illegal data address" in out
    assert server.get_target() is None
    assert mbpoll_read(mbpoll, port, ms.OUT_SEQ_ECHO, 1, "4") == [0]
    # reading the hole between the blocks is refused too
    code, out = run_mbpoll(mbpoll, port, "-t", "4", "-r", "60", "-c", "2", HOST)
    assert code != 0 and "Illegal data address" in out


# ---------------------------------------------------------------------- pymodbus client


def test_pymodbus_client_atomic_commit_rules(server, client):
    def target_block(kind, values, commit):
        regs = [kind, 0] + ms.floats_to_registers(list(values) + [0.0] * (7 - len(values)))
        return regs + [commit]

    # one FC 16 covering values and commit: the block as written is taken
    r = client.write_registers(0, target_block(1, [1, 2, 3, 4, 5, 6], 1))
    assert not r.isError()
    t1 = server.get_target(timeout_s=1.0)
    np.testing.assert_array_equal(t1.q_rad, np.radians([1, 2, 3, 4, 5, 6]))
    # values changed, commit unchanged: nothing taken
    client.write_registers(ms.HR_TARGET_VALUES, ms.floats_to_registers([9.0] * 6))
    client.write_register(ms.HR_COMMIT, 1)
    assert server.get_target() is None
    # commit changes: the values in the block at that moment are taken
    client.write_register(ms.HR_COMMIT, 2)
    t2 = server.get_target(timeout_s=1.0)
    assert t2.seq == 2
    np.testing.assert_array_equal(t2.q_rad, np.radians([9.0] * 6))
    # Cartesian target
    client.write_registers(0, target_block(2, [1500.25, -250.0, 800.0, 180.0, -0.5, 90.0], 3))
    t3 = server.get_target(timeout_s=1.0)
    assert isinstance(t3, CartesianTarget)
    np.testing.assert_allclose(t3.xyz_m, [1.50025, -0.25, 0.8], rtol=0, atol=1e-7)
    np.testing.assert_allclose(t3.rpy_rad, np.radians([180.0, -0.5, 90.0]), atol=1e-9)
    c = server.counters()
    assert c.commits_accepted == 3 and sum(c.commits_rejected.values()) == 0


@pytest.mark.parametrize("kind, values, reason", [
    (1, [math.nan, 0, 0, 0, 0, 0], DropReason.OUT_OF_RANGE),
    (1, [0, math.inf, 0, 0, 0, 0], DropReason.OUT_OF_RANGE),
    (1, [0, 0, 0, 0, 0, 400.5], DropReason.OUT_OF_RANGE),
    (2, [8000.5, 0, 0, 0, 0, 0], DropReason.OUT_OF_RANGE),
    (7, [0, 0, 0, 0, 0, 0], DropReason.GARBAGE),
])
def test_invalid_commits_are_rejected_and_reported(server, client, kind, values, reason):
    regs = [kind, 0] + ms.floats_to_registers(values + [0.0]) + [77]
    assert not client.write_registers(0, regs).isError()
    assert server.get_target() is None
    head = client.read_holding_registers(ms.OUT_SEQ_ECHO, count=5).registers
    assert head[ms.OUT_LAST_COMMIT_RESULT - ms.OUT_START] == int(reason)
    assert head[ms.OUT_LAST_COMMIT_SEEN - ms.OUT_START] == 77
    assert head[ms.OUT_STATUS - ms.OUT_START] & ms.STATUS_COMMIT_REJECTED
    assert server.counters().commits_rejected[reason] == 1
    rej = client.read_holding_registers(ms.OUT_COMMITS_REJECTED, count=2).registers
    assert rej == [0, 1]


def test_exception_responses(server, client):
    for addr in (ms.OUT_START, ms.OUT_START + ms.OUT_COUNT - 1, 40):
        r = client.write_register(addr, 1)
        assert r.isError() and r.exception_code == 0x02  # ILLEGAL_DATA_ADDRESS
    r = client.read_holding_registers(ms.OUT_START + ms.OUT_COUNT, count=1)
    assert r.isError() and r.exception_code == 0x02
    r = client.read_holding_registers(ms.OUT_START, count=ms.OUT_COUNT)
    assert not r.isError() and len(r.registers) == ms.OUT_COUNT
    r = client.read_coils(0, count=1)
    assert r.isError() and r.exception_code == 0x01  # ILLEGAL_FUNCTION
    assert server.counters().illegal_function == 1


def test_publish_outputs_word_order_and_status(server, client):
    q = np.radians([-1.0, 2.0, -3.0, 4.0, -5.0, 6.0])
    server.publish(q_cmd_rad=q, seq_echo=65535, state=State.HOLD, fault_code=FaultCode.CORRECTION_LIMIT,
                   output_valid=False, from_cartesian=True, commands_out=2 ** 32 + 5,
                   fault_counts={FaultCode.MODEL_RELOAD_FAILED: 9})
    regs = client.read_input_registers(ms.OUT_START, count=ms.OUT_COUNT).registers
    o = ms.OUT_Q_CMD - ms.OUT_START
    # ABCD: the high word of -1.0f (0xBF80) comes first
    assert regs[o:o + 2] == [0xBF80, 0x0000]
    np.testing.assert_allclose(ms.registers_to_floats(regs[o:o + 14]), list(np.degrees(q)) + [0.0], rtol=1e-7)
    status = regs[ms.OUT_STATUS - ms.OUT_START]
    assert status & 0x0F == State.HOLD and status >> 8 == FaultCode.CORRECTION_LIMIT
    assert status & ms.STATUS_FAULT_ACTIVE and status & ms.STATUS_FROM_CARTESIAN
    assert not status & ms.STATUS_OUTPUT_VALID
    assert regs[0] == 65535
    o = ms.OUT_COMMANDS_OUT - ms.OUT_START
    assert regs[o:o + 2] == [0, 5]  # uint32 wraps
    o = ms.OUT_FAULT_COUNTS - ms.OUT_START + 2 * (int(FaultCode.MODEL_RELOAD_FAILED) - 1)
    assert regs[o:o + 2] == [0, 9] and o + 2 == ms.OUT_COUNT
    with pytest.raises(EncodeError):
        server.publish(q_cmd_rad=[0.0] * 5, seq_echo=0)
    with pytest.raises(EncodeError):
        server.publish(q_cmd_rad=[0.0, 0, 0, 0, 0, math.nan], seq_echo=0)


def test_target_queue_is_bounded_and_callback_is_called():
    seen = []
    cfg = ms.ModbusServerConfig(host=HOST, port=0, dof=2, target_queue_size=2)
    with ms.ModbusTargetServer(cfg, on_target=seen.append) as srv:
        c = ModbusTcpClient(HOST, port=srv.port, timeout=2)
        assert c.connect()
        try:
            for commit in (1, 2, 3):
                c.write_registers(0, [1, 0] + ms.floats_to_registers([commit, -commit]) + [0] * 10 + [commit])
        finally:
            c.close()
        assert [t.seq for t in seen] == [1, 2, 3]
        assert [srv.get_target().seq, srv.get_target().seq, srv.get_target()] == [2, 3, None]
        assert srv.counters().target_queue_overflow == 1


def test_config_and_bind_errors():
    cfg = ms.ModbusServerConfig.from_mapping({"port": 1502, "dof": 7})
    assert cfg.host == "127.0.0.1" and cfg.port == 1502
    for bad, key in [({"port": 70000}, "modbus.port"), ({"dof": 8}, "modbus.dof"),
                     ({"host": "my plc"}, "modbus.host"), ({"prot": 1}, "modbus.prot"),
                     ({"device_id": True}, "modbus.device_id")]:
        with pytest.raises(DriverConfigError, match=re.escape(key)):
            ms.ModbusServerConfig.from_mapping(bad)
    with ms.ModbusTargetServer(ms.ModbusServerConfig(host=HOST, port=0)) as a:
        b = ms.ModbusTargetServer(ms.ModbusServerConfig(host=HOST, port=a.port))
        with pytest.raises(TransportError, match="cannot listen"):
            b.start()
