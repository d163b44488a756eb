"""Recording is part of a run's health: a recorder that cannot write (a full disk), dies or
falls behind stops the run safe, with the reason; writes of results and state stay atomic.

Disk-full cases use a real small file system (tests/_smallfs.py: a tmpfs of a few MB) that is
filled up while the run goes. "Within a second" is judged in rig time: the recorder process
publishes its failure together with the ring's write count at that moment, and the loop must
have stopped within 1 s (10 periods at h = 0.1 s) of that count.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _smallfs import fill, small_fs

from drivers.base import Status
from drivers.calibration import Calibration
from rig import config as configmod
from rig.files import WriteError, atomic_write_json
from rig.recording.recorder import Recorder
from rig.runtime.clock import VirtualClock
from rig.runtime.loop import ControlLoop
from rig.runtime.policy import HoldPumps
from rig.runtime.sample import N_FIELDS
from rig.sequencer.state import SessionState, StateStore
from sim.daq import SimDAQ
from sim.tanks import CoupledTanks

H = 0.1
ROOT = Path(__file__).resolve().parents[1]


def rig_loop(cfg, sink):
    daq = SimDAQ(CoupledTanks.at_steady_state((0.0, 1.75)), period_s=H)
    daq.open()
    loop = ControlLoop(daq, Calibration.from_config(cfg.calibration), cfg, clock=VirtualClock(),
                       sink=sink)
    return daq, loop


class AtTime:
    """HoldPumps that calls `action()` once, in the period at t_s."""

    def __init__(self, t_s, action):
        self.t_s, self.action, self.inner = t_s, action, HoldPumps((0.0, 1.75))
        self.done = False

    def start(self, reading):
        pass

    def step(self, t_s, reading):
        if not self.done and t_s >= self.t_s - 1e-9:
            self.done = True
            self.action()
        return self.inner.step(t_s, reading)


def no_stray_files(d: Path) -> None:
    assert not [p.name for p in d.rglob("*") if ".tmp" in p.name], "a temporary file was left"
    assert not [p.name for p in d.rglob("*.png") if p.stat().st_size == 0], "an empty plot"


# --------------------------------------------------------------------------- the loop trips


def test_a_disk_that_fills_mid_run_stops_it_within_a_second_with_the_pumps_at_0(tmp_path):
    with small_fs(tmp_path / "fs", 8) as fs:
        cfg = configmod.override(configmod.Config(), {"record.flush_s": 0.05})
        rec = Recorder.start(fs / "run", "run", cfg=cfg)
        daq, loop = rig_loop(cfg, rec)
        fill(fs)  # the recording's next chunk has nowhere to go
        res = loop.run(HoldPumps((0.0, 1.75)), duration_s=36000.0)
        rec.close()
    assert not res.completed
    assert res.trip["rule"] == "recorder" and res.trip["values"]["errno"] == errno.ENOSPC
    assert "No space left on device" in res.reason
    at = res.trip["values"]["rows_at_failure"]
    # (on a busy machine the disk may be full before the first chunk was written: at = 0)
    assert 0 <= at < 360000
    assert res.n_periods - at <= round(1.0 / H), "ran on unrecorded for more than 1 s"
    board = daq.board
    assert board.ao == [0, 0] and board.applied == [0, 0] and board.latched & Status.ESTOP
    trips = [e for e in res.events if e["kind"] == "trip"]
    assert len(trips) == 1 and "No space left" in trips[0]["message"]


@pytest.mark.slow
def test_recorder_action_warn_records_the_failure_once_and_runs_on(tmp_path):
    with small_fs(tmp_path / "fs", 8) as fs:
        cfg = configmod.override(configmod.Config(), {"record.flush_s": 0.05,
                                                      "safety.recorder_action": "warn"})
        rec = Recorder.start(fs / "run", "run", cfg=cfg)
        daq, loop = rig_loop(cfg, rec)
        fill(fs)
        res = loop.run(HoldPumps((0.0, 1.75)), duration_s=20000.0)
        rec.close()
    assert res.completed and res.trip is None and res.n_periods == 200000
    warnings = [e for e in res.events if e["kind"] == "warning" and e.get("rule") == "recorder"]
    assert len(warnings) == 1 and "No space left" in warnings[0]["message"]


def test_a_killed_recorder_process_stops_the_run_within_a_second(tmp_path):
    cfg = configmod.Config()
    rec = Recorder.start(tmp_path, "run", cfg=cfg)

    def kill():  # and wait until it is dead (without reaping it: the recorder does that)
        os.kill(rec.pid, signal.SIGKILL)
        os.waitid(os.P_PID, rec.pid, os.WEXITED | os.WNOWAIT)

    daq, loop = rig_loop(cfg, rec)
    res = loop.run(AtTime(5.0, kill), duration_s=3600.0)
    rec.close()
    assert res.trip["rule"] == "recorder"
    assert "killed by signal 9" in res.trip["message"]
    assert 0 <= res.trip["t_s"] - 5.0 <= 1.0
    assert daq.board.ao == [0, 0] and daq.board.latched & Status.ESTOP


def _stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T"


def _sigstop(pid: int) -> None:
    os.kill(pid, signal.SIGSTOP)
    for _ in range(1000):
        if _stopped(pid):
            return
        time.sleep(0.002)
    raise AssertionError("the recorder process did not stop")


def test_a_stuck_recorder_process_is_found_in_real_time(tmp_path):
    cfg = configmod.Config()  # h = 0.1 s: STALL_S = 10 s is 100 rows
    rec = Recorder.start(tmp_path, "run", cfg=cfg)
    try:
        _sigstop(rec.pid)
        row = [0.0] * N_FIELDS
        for _ in range(100):
            rec.push(row)
        assert rec.health(wait=False) is None  # 10 s of rows waiting: not yet a stall
        rec.push(row)
        problem = rec.health(wait=False)
        assert problem is not None and "took no rows" in problem["message"]
    finally:
        os.kill(rec.pid, signal.SIGCONT)
        rec.close()


def test_in_virtual_time_the_loop_waits_for_the_recorder_instead_of_dropping(tmp_path):
    cfg = configmod.Config()
    rec = Recorder.start(tmp_path, "run", cfg=cfg, ring_rows=64)
    try:
        _sigstop(rec.pid)
        row = [0.0] * N_FIELDS
        for _ in range(40):  # over half the ring
            rec.push(row)
        threading.Timer(0.3, os.kill, (rec.pid, signal.SIGCONT)).start()
        assert rec.health(wait=True) is None  # returns once the process has caught up
        assert rec._ring.pending() <= 16 and rec.dropped() == 0
    finally:
        os.kill(rec.pid, signal.SIGCONT)
        summary = rec.close()
    assert summary["samples"] == 40 and summary["dropped"] == 0


# --------------------------------------------------------------------------- atomic writes


def test_a_failed_write_keeps_the_previous_file_and_leaves_no_temporary(tmp_path):
    with small_fs(tmp_path / "fs", 1) as fs:
        p = fs / "result.json"
        atomic_write_json(p, {"good": 1})
        fill(fs)
        with pytest.raises(WriteError) as e:
            atomic_write_json(p, {"good": 2, "pad": "x" * 100000})
        assert str(e.value) == f"cannot write {p}: No space left on device"
        assert json.loads(p.read_text()) == {"good": 1}
        no_stray_files(fs)


def test_the_final_state_of_a_session_is_written_even_on_a_full_disk(tmp_path):
    with small_fs(tmp_path / "fs", 8) as fs:
        store = StateStore(fs / "session")
        state = SessionState()
        store.save(state)  # running: it holds back a little space for the end
        fill(fs)
        state.status, state.reason = "failed", "the recorder cannot write: disk full"
        store.save(state)
        again = store.load()
        assert again.status == "failed" and "disk full" in again.reason
        no_stray_files(fs)


# --------------------------------------------------------------------------- the commands


@pytest.mark.slow
@pytest.mark.realtime
def test_rig_run_on_a_disk_that_fills_stops_with_one_line_and_no_traceback(tmp_path):
    with small_fs(tmp_path / "fs", 24) as fs:
        out = fs / "run"
        p = subprocess.Popen(
            [sys.executable, "-m", "rig.cli", "run", "--design", "19.2,88.2,1.75",
             "--duration", "120", "--realtime", "--set", "record.flush_s=0.1", "--out",
             str(out), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=tmp_path)
        deadline = time.monotonic() + 60
        while not (out / "run.mcap").is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        fill(fs)
        stdout, stderr = p.communicate(timeout=120)
        no_stray_files(out)
    assert p.returncode == 1, stderr
    assert "Traceback" not in stderr
    stopped = [ln for ln in stderr.splitlines() if ln.startswith("stopped:")]
    assert len(stopped) == 1 and "No space left on device" in stopped[0]
    assert any("cannot write" in ln and "result.json" in ln for ln in stderr.splitlines())
    res = json.loads(stdout)
    assert res["trip"]["rule"] == "recorder"
    assert res["duration_s"] == 120 and res["n_periods"] < 1200
    assert res["n_periods"] - res["trip"]["values"]["rows_at_failure"] <= round(1.0 / H)
    assert any(e["kind"] == "trip" and "No space left" in e["message"] for e in res["events"])


def test_a_run_whose_recording_cannot_fit_is_refused_before_it_starts(tmp_path):
    with small_fs(tmp_path / "fs", 16) as fs:  # 120 s at 0.1 s needs about 17 MB
        r = subprocess.run([sys.executable, "-m", "rig.cli", "run", "--design",
                            "19.2,88.2,1.75", "--duration", "120", "--out", str(fs / "run")],
                           capture_output=True, text=True, cwd=tmp_path, timeout=120)
        assert not (fs / "run").exists()
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "MB free" in lines[0] and "needs about" in lines[0]


@pytest.mark.slow
def test_rig_tune_on_a_disk_that_fills_ends_failed_with_its_reason(tmp_path):
    with small_fs(tmp_path / "fs", 64) as fs:
        out = fs / "tune"
        p = subprocess.Popen(
            [sys.executable, "-m", "rig.cli", "tune", "--iterations", "2", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        deadline = time.monotonic() + 120
        while not (out / "state.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.02)  # the session runs: its recording and its state exist
        fill(fs)
        stdout, stderr = p.communicate(timeout=600)
        state = json.loads((out / "state.json").read_text())
        no_stray_files(out)
    # Which write fails first (the recording's, or a step's record) depends on how far the
    # recorder process lags: either way the session ends failed, saying why, in one line.
    assert p.returncode == 1, stderr
    assert "Traceback" not in stderr and "Traceback" not in stdout
    assert state["status"] == "failed"
    assert "No space left on device" in state["reason"]
    errors = [ln for ln in (stderr + stdout).splitlines() if "No space left" in ln]
    assert 1 <= len(errors) <= 2, stderr + stdout  # the error, and the summary's reason
