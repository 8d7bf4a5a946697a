"""Benchmark and must-show: the edge daemon over a 10-minute 250 Hz target log.

    python bench/replay.py                  # 10 min at 250 Hz: 150,000 commands (a few minutes)
    python bench/replay.py --minutes 1      # shorter
    python bench/replay.py --json
    edgecomp bench --only replay            # the rows of the project table (--quick: 1 minute)

1. **The log.** A planner stream of the simulated KR300 (waypoints sampled
   by ``trainer.simulator.SimulatedRobot`` in a cell around a home pose,
   minimum-jerk segments, ``runtime.targetlog``) at 250 Hz, written as an
   ASC log: 3 frames per target.
2. **The model.** A KR300 geometric compensator from ``trainer.export``
   (the nominal table plus sub-mm errors, as ``bench/compensator.py``);
   the onnx.helper test model when the exporter is not there.
3. **Offline replay** (``edgecomp replay``, a subprocess): every input frame
   accounted for (forwarded, or dropped with a reason), commands/s, peak
   resident memory of the process.
4. **Over the virtual bus**: the same frames sent by a planner on python-can's
   ``virtual`` interface to the live daemon (``runtime.daemon.Daemon`` in a
   thread, wall clock), set after set (each set waits for its command), the
   commands received by a controller on the same bus; every frame accounted
   for in the daemon's counters. This run uses a 1 s deadline: it is about
   accounting and values, and a deadline miss on a loaded machine (rightly)
   ramps the correction out; the default 2 ms deadline is used in 6.
5. **Equality**: the commands of 3 and 4 are decoded and compared on the
   wire with ``edgecomp compensate`` run on the same targets (the decoded
   wire values): equal to the last bit, except where the CSV value (9
   decimals) lies within 1e-9 deg of a rounding tie.
6. **Latency** frame-in -> frame-out over the virtual bus at 250 Hz and
   1 kHz (the planner paced by the clock; from sending the last frame of a
   set to receiving the last frame of its command), and **sustained**
   commands/s with up to 8 sets in flight.

Targets (issue 5): latency p50 <= 300 us, p99 <= 1 ms; sustained >= 5,000
commands/s; resident memory <= 150 MB. Everything in one process shares one
GIL here (the virtual bus is in-process): the planner and controller threads
compete with the daemon, which a real deployment does not have.
"""

from __future__ import annotations

import argparse
import csv
import gc
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from drivers.can_protocol import JOINT_SCALE_DEG, FrameAssembler, MsgKind  # noqa: E402
from drivers.messages import DropReason, JointCommand, JointTarget  # noqa: E402

ROBOT = "kuka-kr300-r2500"
HOME_DEG = np.array([0.0, -80.0, 90.0, 0.0, 40.0, 0.0])


# ------------------------------------------------------------------ inputs


def planner_targets(seconds: float, rate_hz: float, seed: int = 3):
    """(t, q) of a planner stream: ``seconds`` at ``rate_hz`` through simulator waypoints."""
    from runtime.robot import load_robot
    from runtime.targetlog import joint_trajectory
    from trainer.simulator import SimulatedRobot

    sim = SimulatedRobot(load_robot(ROBOT))
    home = np.radians(HOME_DEG)
    cell = np.stack([home - np.radians(25.0), home + np.radians(25.0)], axis=1)
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate_hz))
    wp = [home]
    while True:
        wp += list(sim.sample_joints(64, rng=rng, region=cell))
        t, q = joint_trajectory(np.array(wp), rate_hz=rate_hz, max_speed_rad_s=1.0)
        if len(t) >= n:
            return t[:n], q[:n]


def model_file(tmp: Path) -> tuple[Path, str]:
    """A KR300 geometric model from the exporter (or the test model)."""
    from runtime.robot import load_robot

    out = tmp / "kr300-geometric.onnx"
    try:
        from trainer.export import export_compensator

        nom = load_robot(ROBOT)
        rng = np.random.default_rng(1)
        v = nom.to_vector().copy()
        v[: 4 * nom.dof] += rng.normal(0, 4e-4, 4 * nom.dof)
        export_compensator("geometric", nominal=nom, model=nom.with_vector(v), residual_spec=None, out=out,
                           n_region=300, seed=0)
        return out, "geometric (trainer.export)"
    except Exception as e:  # noqa: BLE001 - the exporter is another issue's
        sys.path.insert(0, str(ROOT / "tests"))
        from test_compensator import build_model

        out = tmp / "test-model.onnx"
        out.write_bytes(build_model())
        return out, f"onnx.helper test model (exporter unavailable: {type(e).__name__})"


CONFIG = """
robot = "{robot}"
model = "{model}"
[source]
kind = "can"
interface = "virtual"
channel = "{channel}"
rx_queue_size = 4096
[cycle]
deadline_s = 0.002
[safety]
ramp_in = false                  # compare with the batch compensation from the first command on
max_correction_deg = {max_deg}
max_correction_mm = {max_mm}
max_slew_deg = {slew}
[status]
port = 0
"""


# ------------------------------------------------------------------ comparison


def decode(messages, accept):
    asm = FrameAssembler(dof=6, accept=accept, timeout_s=0.05)
    out = []
    for m in messages:
        r = asm.feed_message(m)
        if r is not None and not isinstance(r, DropReason):
            out.append(r)
    return out


def compensate_cli(model: Path, targets_deg: np.ndarray, tmp: Path) -> np.ndarray:
    """``edgecomp compensate`` on targets [deg]; the commands [deg] (9 decimals)."""
    j, c = tmp / "targets.csv", tmp / "compensated.csv"
    with open(j, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([f"q{i + 1}" for i in range(6)])
        w.writerows([[f"{v:.5f}" for v in row] for row in targets_deg])
    r = subprocess.run([sys.executable, "-m", "edgecomp", "compensate", "--model", str(model), "--joints", str(j),
                        "--out", str(c), "--force"], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"edgecomp compensate failed: {r.stderr.strip()}")
    return np.loadtxt(c, delimiter=",", skiprows=1, comments="#")[:, :6]


def wire_mismatches(cmd_deg: np.ndarray, ref_deg: np.ndarray) -> tuple[int, int, float]:
    """(mismatched values, values at a rounding tie, max |cmd - ref| [deg])."""
    r = ref_deg / JOINT_SCALE_DEG
    got = np.round(cmd_deg / JOINT_SCALE_DEG)
    tie = np.abs(r - np.floor(r) - 0.5) < 1e-9 / JOINT_SCALE_DEG + 1e-9
    bad = (~tie & (got != np.round(r))) | (tie & (np.abs(got - r) > 0.5 + 1e-6))
    return int(bad.sum()), int(tie.sum()), float(np.abs(cmd_deg - ref_deg).max())


def in_order_mismatches(cmd_deg: np.ndarray, ref_deg: np.ndarray) -> int:
    """Commands that are not, in order, the wire value of some reference command."""
    r = np.round(ref_deg / JOINT_SCALE_DEG)
    exact = np.abs(ref_deg / JOINT_SCALE_DEG - np.floor(ref_deg / JOINT_SCALE_DEG) - 0.5) > 1e-9 / JOINT_SCALE_DEG + 1e-9
    got = np.round(cmd_deg / JOINT_SCALE_DEG)
    j, bad = 0, 0
    for g in got:
        k = j
        while k < len(r) and not np.all((g == r[k]) | (~exact[k] & (np.abs(g - ref_deg[k] / JOINT_SCALE_DEG) <= 0.5 + 1e-6))):
            k += 1
        if k == len(r):
            bad += 1
        else:
            j = k + 1
    return bad


# ------------------------------------------------------------------ live, over the virtual bus


class Live:
    """The daemon in a thread; planner and controller on the same virtual channel."""

    def __init__(self, cfg_path: Path):
        import io

        from runtime.config import load_config
        from runtime.daemon import Daemon
        from runtime.jsonlog import JsonLog
        from runtime.sdnotify import SdNotify

        cfg = load_config(cfg_path)
        self.daemon = Daemon(cfg, notify=SdNotify(address=""), log=JsonLog(io.StringIO(), threaded=True))
        self.daemon.start()
        self.thread = threading.Thread(target=self.daemon.run, daemon=True)
        self.thread.start()
        # one bus for the planner and the controller (python-can's virtual bus
        # deep-copies every frame for every other bus on the channel)
        self.planner = self.controller = can.Bus(interface="virtual", channel=cfg.source.bus.channel)
        self.sent = 0

    def stop(self):
        self.daemon.request_stop()
        self.thread.join(10)
        self.planner.shutdown()
        self.daemon.log.close()


def _send_set(live: Live, frames):
    for m in frames:
        live.planner.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
        live.sent += 1


def lockstep(live: Live, sets, timeout_s: float = 0.05):
    """Each set waits for its command; returns (commands, missing)."""
    asm = FrameAssembler(dof=6, accept=(MsgKind.COMMAND_JOINT,), timeout_s=0.05)
    out, missing = [], 0
    for frames in sets:
        _send_set(live, frames)
        end = time.perf_counter() + timeout_s
        got = None
        while got is None and time.perf_counter() < end:
            r = live.controller.recv(timeout_s)
            if r is not None and r.arbitration_id < 0x110:
                res = asm.feed_message(r)
                if isinstance(res, JointCommand):
                    got = res
        if got is None:
            missing += 1
        else:
            out.append(got)
    return out, missing


def paced_latency(live: Live, sets, rate_hz: float, grace_s: float = 0.05) -> tuple[np.ndarray, int]:
    """One set per period, each waiting for its command (up to ``grace_s``,
    so a late command is never taken for the next set's); latency from
    sending the last target frame to receiving the last command frame [us].
    Returns (latencies, targets without a command: dropped)."""
    asm = FrameAssembler(dof=6, accept=(MsgKind.COMMAND_JOINT,), timeout_s=0.05)
    period = 1.0 / rate_hz
    lat, missing = [], 0
    t_next = time.perf_counter()
    for frames in sets:
        dt = t_next - time.perf_counter()
        if dt > 0:
            time.sleep(dt)  # sleeping, never spinning: one GIL for all threads
        for m in frames[:-1]:
            live.planner.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
        t0 = time.perf_counter()
        live.planner.send(can.Message(arbitration_id=frames[-1].arbitration_id, data=frames[-1].data,
                                      is_extended_id=False))
        live.sent += len(frames)
        end = t0 + grace_s
        got = False
        while not got:
            left = end - time.perf_counter()
            if left <= 0:
                break
            r = live.controller.recv(left)
            if r is not None and r.arbitration_id < 0x110 and isinstance(asm.feed_message(r), JointCommand):
                lat.append((time.perf_counter() - t0) * 1e6)
                got = True
        missing += not got
        t_next = max(t_next + period, time.perf_counter())
    return np.array(lat), missing


def sustained(live: Live, sets, window: int = 8) -> float:
    """Commands/s with up to ``window`` sets in flight (a set whose command
    does not come within 50 ms is given up)."""
    asm = FrameAssembler(dof=6, accept=(MsgKind.COMMAND_JOINT,), timeout_s=0.05)
    got = 0
    inflight = 0
    t0 = time.perf_counter()
    i = 0
    while i < len(sets) or inflight:
        while i < len(sets) and inflight < window:
            _send_set(live, sets[i])
            i += 1
            inflight += 1
        r = live.controller.recv(0.05)
        if r is None:
            inflight -= 1  # a command that does not come
            continue
        if r.arbitration_id < 0x110 and isinstance(asm.feed_message(r), JointCommand):
            got += 1
            inflight -= 1
    return got / (time.perf_counter() - t0)


def run_measured(cmd) -> tuple[subprocess.CompletedProcess, int]:
    """Run ``cmd``; (result, peak resident memory [KB]).

    The peak is ``VmHWM`` of ``/proc/PID/status``, polled: it belongs to the
    program run (``ru_maxrss`` would count the forked copy of this large
    process before the exec).
    """
    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        p = subprocess.Popen(cmd, stdout=fo, stderr=fe, text=True)
        peak = 0
        status = Path(f"/proc/{p.pid}/status")
        while p.poll() is None:
            try:
                for ln in status.read_text().splitlines():
                    if ln.startswith("VmHWM:"):
                        peak = max(peak, int(ln.split()[1]))
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
        fo.seek(0)
        fe.seek(0)
        return subprocess.CompletedProcess(cmd, p.returncode, fo.read(), fe.read()), peak


def process_rss_mb(cfg_path: Path, seconds: float = 2.0) -> float:
    """Peak resident memory of an idle ``edgecomp run`` on the virtual bus [MB]."""
    p = subprocess.Popen([sys.executable, "-m", "edgecomp", "run", "--config", str(cfg_path)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        time.sleep(seconds)
        status = Path(f"/proc/{p.pid}/status").read_text()
        hwm = [ln for ln in status.splitlines() if ln.startswith("VmHWM:")]
        return float(hwm[0].split()[1]) / 1024.0 if hwm else float("nan")
    finally:
        p.terminate()
        p.wait(10)


# ------------------------------------------------------------------ the run


def run(minutes: float, rate_hz: float = 250.0, *, latency_s: float = 10.0, log=print) -> dict:
    from runtime.robot import load_robot
    from runtime.targetlog import target_messages, write_log

    fig: dict = {"minutes": minutes, "rate_hz": rate_hz}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        model, kind = model_file(d)
        fig["model"] = kind
        geometric = kind.startswith("geometric")
        cfg = d / "c.toml"
        cfg.write_text(CONFIG.format(robot=ROBOT, model=model, channel=f"bench-{uuid.uuid4().hex}",
                                     max_deg=0.5 if geometric else 2.0, max_mm=10.0 if geometric else 50.0,
                                     slew=0.01 if geometric else 1.0))
        t, q = planner_targets(minutes * 60.0, rate_hz)
        msgs = target_messages(t, q=q)
        log_in = d / "planner.asc"
        t0 = time.perf_counter()
        write_log(log_in, msgs)
        fig["targets"], fig["frames"] = int(len(t)), len(msgs)
        log(f"log: {len(t)} targets, {len(msgs)} frames in {time.perf_counter() - t0:.1f} s")

        # offline replay, a subprocess (its peak memory is measured)
        out = d / "commands.asc"
        t0 = time.perf_counter()
        r, rss_kb = run_measured([sys.executable, "-m", "edgecomp", "replay", "--config", str(cfg), "--log",
                                  str(log_in), "--out", str(out), "--json"])
        if r.returncode != 0:
            raise RuntimeError(f"edgecomp replay failed: {r.stderr.strip()}")
        s = json.loads(r.stdout)
        fig["replay_wall_s"] = time.perf_counter() - t0
        fig["replay_rss_mb"] = rss_kb / 1024.0
        fig["replay_accounted"] = bool(s["accounted"] and s["frames_in"] == len(msgs))
        fig["replay_forwarded"] = s["frames_forwarded"]
        fig["replay_dropped"] = {k: v for k, v in s["frames_dropped"].items() if v}
        fig["replay_commands"] = s["commands_out"]
        fig["replay_commands_per_s"] = s["commands_out"] / fig["replay_wall_s"]
        log(f"replay: {s['commands_out']} commands in {fig['replay_wall_s']:.1f} s, accounted {s['accounted']}")

        # edgecomp compensate on the decoded targets
        targets = [x for x in decode(msgs, (MsgKind.TARGET_JOINT,)) if isinstance(x, JointTarget)]
        q_deg = np.round(np.degrees(np.array([x.q_rad for x in targets])) / JOINT_SCALE_DEG) * JOINT_SCALE_DEG
        ref = compensate_cli(model, q_deg, d)
        cmds = [x for x in decode(can.LogReader(str(out)), (MsgKind.COMMAND_JOINT,)) if isinstance(x, JointCommand)]
        cmd_deg = np.degrees(np.array([x.q_rad for x in cmds]))
        fig["replay_mismatches"], fig["replay_ties"], fig["replay_max_diff_deg"] = (
            wire_mismatches(cmd_deg, ref) if len(cmds) == len(ref) else (len(ref), 0, float("nan")))
        fig["correction_max_deg"] = float(np.abs(ref - q_deg).max())
        log(f"compare: {fig['replay_mismatches']} mismatches, {fig['replay_ties']} ties")

        def variant(name: str, deadline_s: float) -> Path:
            c = d / f"{name}.toml"
            c.write_text(cfg.read_text().replace("deadline_s = 0.002", f"deadline_s = {deadline_s}").replace(
                'channel = "bench-', f'channel = "{name}-'))
            return c

        # live over the virtual bus: every frame, set after set. The deadline
        # is 1 s here: this run is about accounting and values, the bench's
        # planner and controller share the daemon's GIL and a loaded machine's
        # cores, and a deadline miss (rightly) ramps the correction out. The
        # 2 ms deadline is in the latency runs (and tests/test_pipeline.py).
        sets = [msgs[i:i + 3] for i in range(0, len(msgs), 3)]
        live = Live(variant("equal", 1.0))
        try:
            t0 = time.perf_counter()
            got, missing = lockstep(live, sets)
            fig["live_wall_s"] = time.perf_counter() - t0
            time.sleep(0.3)
            st = live.daemon.pipeline.stats()
            fig["live_accounted"] = bool(st.balanced and st.frames_in == live.sent == len(msgs))
            fig["live_commands"], fig["live_missing"] = len(got), missing
            fig["live_dropped"] = {r.name: v for r, v in st.drops.items() if v}
            fig["live_faults"] = {c.name: v for c, v in st.faults.items() if v}
            # each command received equals edgecomp compensate of one target, in order
            # (a target dropped with a reason has no command)
            live_deg = np.degrees(np.array([x.q_rad for x in got]))
            fig["live_mismatches"] = in_order_mismatches(live_deg, ref)
            log(f"live: {len(got)} commands, {missing} missing, {fig['live_mismatches']} off "
                f"in {fig['live_wall_s']:.1f} s")
        finally:
            live.stop()
        del sets, got, msgs, targets, cmds  # a smaller heap for the timed runs
        gc.collect()

        # latency at 250 Hz and 1 kHz, the default 2 ms deadline
        live = Live(cfg)
        try:
            t_l, q_l = planner_targets(latency_s, 1000.0, seed=9)
            for hz in (250.0, 1000.0):
                n = int(latency_s * hz) if hz == 250.0 else int(latency_s * hz / 2)
                lat_sets = [list(s_) for s_ in _chunks(target_messages(t_l[:n], q=q_l[:n]), 3)]
                lat, miss = paced_latency(live, lat_sets, hz)
                key = f"{int(hz)}hz"
                fig[f"latency_{key}_n"], fig[f"latency_{key}_sent"] = int(lat.size), n
                fig[f"latency_{key}_p50_us"] = float(np.percentile(lat, 50)) if lat.size else float("nan")
                fig[f"latency_{key}_p99_us"] = float(np.percentile(lat, 99)) if lat.size else float("nan")
                fig[f"latency_{key}_over_period"] = int(np.sum(lat > 1e6 / hz))
                log(f"latency {key}: p50 {fig[f'latency_{key}_p50_us']:.0f} us, "
                    f"p99 {fig[f'latency_{key}_p99_us']:.0f} us ({lat.size} of {n} answered, "
                    f"{fig[f'latency_{key}_over_period']} after more than a period)")
            p = live.daemon.pipeline.stats()
            fig["pipeline_p50_us"], fig["pipeline_p99_us"] = p.latency_p50_us, p.latency_p99_us
        finally:
            live.stop()

        # sustained: a deadline that does not drop the sets queued by the flood
        live = Live(variant("flood", 0.5))
        try:
            flood = [list(s_) for s_ in _chunks(target_messages(t_l, q=q_l), 3)]
            fig["sustained_commands_per_s"] = sustained(live, flood)
            st = live.daemon.pipeline.stats()
            fig["sustained_dropped"] = {r.name: v for r, v in st.drops.items() if v}
            log(f"sustained: {fig['sustained_commands_per_s']:.0f} commands/s ({st.commands_out} of "
                f"{len(flood)} sets answered, dropped {fig['sustained_dropped'] or 'none'})")
        finally:
            live.stop()
        fig["daemon_rss_mb"] = process_rss_mb(cfg)
    return fig


def _chunks(seq, n):
    for i in range(0, len(seq), n):
        yield seq[i:i + n]


def rows_for(f: dict) -> list[dict]:
    n = f["targets"]
    return [
        {"name": f"replay {n} commands: frames accounted", "value": int(f["replay_accounted"]), "unit": "bool",
         "target": 1, "cmp": "==", "pass": f["replay_accounted"] and f["replay_forwarded"] == f["frames"],
         "note": f"model: {f['model']}; {f['frames']} frames; dropped {f['replay_dropped'] or 'none'}"},
        {"name": "replay == edgecomp compensate (values off)", "value": f["replay_mismatches"], "unit": "values",
         "target": 0, "cmp": "==", "pass": f["replay_mismatches"] == 0,
         "note": f"{f['replay_ties']} values at a rounding tie; max |diff| {f['replay_max_diff_deg']:.2g} deg; "
                 f"largest correction {f['correction_max_deg']:.3f} deg"},
        {"name": "replay throughput (offline, log I/O incl.)", "value": f["replay_commands_per_s"],
         "unit": "cmd/s", "target": None, "pass": None},
        {"name": f"virtual bus {n} commands: frames accounted", "value": int(f["live_accounted"]), "unit": "bool",
         "target": 1, "cmp": "==", "pass": f["live_accounted"],
         "note": f"{f['live_missing']} targets without a command (dropped: {f['live_dropped'] or 'none'}; "
                 f"faults: {f['live_faults'] or 'none'})"},
        {"name": "virtual bus == edgecomp compensate (commands off)", "value": f["live_mismatches"],
         "unit": "cmds", "target": 0, "cmp": "==", "pass": f["live_mismatches"] == 0},
        {"name": "frame-in -> frame-out 250 Hz p50", "value": f["latency_250hz_p50_us"], "unit": "us",
         "target": 300, "pass": f["latency_250hz_p50_us"] <= 300,
         "note": f"{f['latency_250hz_n']} of {f['latency_250hz_sent']} targets answered; daemon processing "
                 f"p50 {f['pipeline_p50_us']:.0f} us, p99 {f['pipeline_p99_us']:.0f} us"},
        {"name": "frame-in -> frame-out 250 Hz p99", "value": f["latency_250hz_p99_us"], "unit": "us",
         "target": 1000, "pass": f["latency_250hz_p99_us"] <= 1000},
        {"name": "frame-in -> frame-out 1 kHz p50", "value": f["latency_1000hz_p50_us"], "unit": "us",
         "target": 300, "pass": f["latency_1000hz_p50_us"] <= 300},
        {"name": "frame-in -> frame-out 1 kHz p99", "value": f["latency_1000hz_p99_us"], "unit": "us",
         "target": 1000, "pass": f["latency_1000hz_p99_us"] <= 1000},
        {"name": "sustained over the virtual bus", "value": f["sustained_commands_per_s"], "unit": "cmd/s",
         "target": 5000, "cmp": ">=", "pass": f["sustained_commands_per_s"] >= 5000},
        {"name": "resident memory, edgecomp run (idle)", "value": f["daemon_rss_mb"], "unit": "MB",
         "target": 150, "pass": f["daemon_rss_mb"] <= 150},
        {"name": "resident memory, edgecomp replay (peak)", "value": f["replay_rss_mb"], "unit": "MB",
         "target": 150, "pass": f["replay_rss_mb"] <= 150},
    ]


def results(quick: bool = False) -> list[dict]:
    """Rows for ``edgecomp bench`` (quick: a 1-minute log, 3 s latency runs)."""
    f = run(1.0 if quick else 10.0, latency_s=3.0 if quick else 10.0, log=lambda *a: print(*a, file=sys.stderr))
    return rows_for(f)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="log length (default 10: 150,000 commands)")
    ap.add_argument("--latency-s", type=float, default=10.0, help="seconds of the 250 Hz latency run (default 10)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    f = run(args.minutes, latency_s=args.latency_s, log=lambda *a: print(*a, file=sys.stderr))
    rows = rows_for(f)
    if args.json:
        print(json.dumps({"figures": f, "rows": rows}, indent=2, default=str))
    else:
        for r in rows:
            res = "pass" if r["pass"] else ("FAIL" if r["pass"] is False else "-")
            print(f"{r['name']:<50s} {r['value']!s:>12.12s} {r['unit']:<7s} {res}")
    return 0 if all(r["pass"] is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
