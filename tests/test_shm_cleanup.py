"""Shared-memory segments carry their owner's pid; one left by a run killed too hard to clean
up (SIGKILL of its whole process group) is removed by the next start."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from multiprocessing import shared_memory
from pathlib import Path

import pytest

from rig.recording import ring

SHM = Path("/dev/shm")
pytestmark = pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm here")


def segments_of(pid: int) -> list[str]:
    return sorted(p.name for p in SHM.glob(f"{ring.PREFIX}{pid}_*"))


def test_segment_names_carry_the_owner_pid():
    r = ring.SampleRing(4, 16)
    try:
        assert r.name.startswith(f"{ring.PREFIX}{os.getpid()}_")
        assert segments_of(os.getpid()) == [r.name]
        assert ring.remove_stale() == []  # its owner (this process) is alive
        assert segments_of(os.getpid()) == [r.name]
    finally:
        r.close()
    assert segments_of(os.getpid()) == []


@pytest.mark.slow
def test_a_group_sigkill_leaves_a_segment_that_the_next_start_removes(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "rig.cli", "run", "--design", "19.2,88.2,1.75",
                          "--duration", "600", "--realtime", "--out", str(tmp_path / "a")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path,
                         start_new_session=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / "a" / "run.mcap").is_file() and time.monotonic() < deadline:
        time.sleep(0.05)
    left = segments_of(p.pid)
    assert len(left) == 1
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    for _ in range(500):  # the rest of the group (the recorder process) dies with it
        r = subprocess.run(["pgrep", "-g", str(p.pid)], capture_output=True)
        if r.returncode != 0:
            break
        time.sleep(0.01)
    # SIGKILL unlinks nothing: the segment is still there, unless a tankrig start in a
    # parallel test already removed it as stale (the very behaviour under test)
    assert segments_of(p.pid) in (left, []), "a segment of the killed run that is not its own"
    r = subprocess.run([sys.executable, "-m", "rig.cli", "run", "--design", "19.2,88.2,1.75",
                        "--duration", "5", "--out", str(tmp_path / "b")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert segments_of(p.pid) == []  # the next start removed the dead run's segment


def test_remove_stale_leaves_foreign_and_live_segments_alone():
    other = shared_memory.SharedMemory(create=True, size=64)  # not ours: no tankrig_ prefix
    try:
        assert other.name.lstrip("/") not in ring.remove_stale()
        assert (SHM / other.name.lstrip("/")).exists()
    finally:
        other.close()
        other.unlink()
