"""rig bench loop end to end (real recorder process, real headless Rerun server): the JSON
the issue asks for, every row recorded, and the helper processes kept off the loop's core.
Timing figures are printed by the benchmark, never asserted here."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time

import pytest

from rig.rt import helper_cpus

pytestmark = pytest.mark.slow


def test_bench_loop_json_has_the_issue_keys_and_records_every_row(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rig.cli", "bench", "loop", "--rate", "1000",
                          "--duration", "0.5", "--naive-duration", "0.2", "--keep",
                          str(tmp_path), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    for d in (r, r["naive"]):
        assert set(d["lateness_us"]) >= {"p50", "p99", "p999", "max"}
        for k in ("rate_hz", "cycles", "missed", "drift_us"):
            assert k in d
    assert r["cycles"] == 500 and r["naive"]["cycles"] == 200
    assert r["executed"] + r["missed"] == r["cycles"]
    assert r["recording"] and r["live"]
    # every row pushed reached the file: the hard loop's and the naive loop's
    assert r["recorder"]["samples"] == r["executed"] + r["naive"]["cycles"]
    assert r["recorder"]["dropped"] == 0
    assert (tmp_path / "bench_loop.mcap").stat().st_size > 0
    g = r["realtime"]
    assert {"fifo_priority", "cpu", "memory_locked", "other_threads", "refused"} <= set(g)
    assert g["other_threads"] == []  # nothing shares the loop's GIL during the benchmark
    assert r["bare"]["cycles"] == 200


def _group_members(pgid: int) -> list[int]:
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            with contextlib.suppress(OSError):
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[2]) == pgid:  # field 5 of stat: the process group
                    pids.append(int(d))
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux affinity")
def test_rerun_server_runs_off_the_loop_core():
    from rig.benchmarks.loop import start_rerun_server

    cpus = helper_cpus(-1)
    if cpus is None:
        pytest.skip("one core only: nothing to keep the server off")
    with contextlib.ExitStack() as stack:
        url = start_rerun_server(stack, cpus)
        assert url.startswith("rerun+http://127.0.0.1:")
        port = url.split(":")[2].split("/")[0]
        # the wrapper's process group: wrapper and server binary, with all their threads
        wrapper = next(int(p) for p in os.listdir("/proc") if p.isdigit()
                       and _cmdline(int(p)).endswith(f"--serve-grpc --port {port}")
                       and "-m rerun" in _cmdline(int(p)))
        deadline = time.monotonic() + 10
        while len(members := _group_members(wrapper)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(members) >= 2, "the server binary did not start"
        for pid in members:
            for tid in os.listdir(f"/proc/{pid}/task"):
                assert os.sched_getaffinity(int(tid)) == cpus


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""
