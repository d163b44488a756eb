"""Every server the tool starts listens on 127.0.0.1 unless the user gives an address.

Each command runs in a network namespace of its own (`unshare -n`, loopback only; needs
root), so every listener there is one the command started, and a viewer someone already runs
on this machine's port 9876 is not in the way. The live viewer needs a display: Xvfb.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.realtime, pytest.mark.skipif(
    not all(shutil.which(x) for x in ("unshare", "ip", "ss")), reason="needs unshare, ip, ss")]

# Inside the namespace: bring loopback up, start the command, wait until its server listens
# (WAIT_FOR), print the listeners, then end every process that listens (the live viewer runs
# in a session of its own and would outlive the run) and the command's process group.
SCRIPT = r"""
set -u
ip link set lo up
setsid "$@" > cmd.log 2>&1 &
cmd=$!  # the group of the command and everything it starts
for i in $(seq 300); do
  if ss -ltnH | grep -q "$WAIT_FOR"; then break; fi
  sleep 0.1
done
sleep 1
echo LISTENERS
ss -ltnH
for pid in $(ss -ltnpH | grep -o 'pid=[0-9]*' | cut -d= -f2 | sort -u); do kill "$pid"; done
kill -9 "-$cmd" 2>/dev/null  # (what it leaves in /dev/shm, the next start removes)
wait "$cmd"
echo END
"""


def listeners_while(tmp_path, wait_for: str, *cmd: str) -> list[str]:
    r = subprocess.run(["unshare", "-n", "sh", "-c", SCRIPT, "sh", *cmd], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "WAIT_FOR": wait_for,
                            "PYTHONPATH": str(ROOT)})
    if "LISTENERS" not in r.stdout:
        pytest.skip(f"no network namespace here: {r.stderr.strip()[:200]}")
    block = r.stdout.split("LISTENERS", 1)[1].split("END", 1)[0]
    rows = [ln.split() for ln in block.strip().splitlines() if ln.strip()]
    local = [row[3] for row in rows]  # State Recv-Q Send-Q Local:Port Peer:Port
    assert local, (r.stdout, (tmp_path / "cmd.log").read_text())
    return local


def loopback(addr: str) -> bool:
    host = addr.rsplit(":", 1)[0]
    return host in ("127.0.0.1", "[::1]") or host.startswith("127.")


@pytest.mark.slow
def test_rig_bench_loop_rerun_server_listens_on_loopback_only(tmp_path):
    local = listeners_while(tmp_path, ":", sys.executable, "-m", "rig.cli", "bench", "loop",
                            "--rate", "100", "--duration", "20", "--naive-duration", "1")
    assert all(loopback(a) for a in local), local


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs xvfb-run (a display)")
def test_rig_run_live_viewer_listens_on_loopback_only(tmp_path):
    local = listeners_while(tmp_path, ":9876 ", "xvfb-run", "-a", sys.executable, "-m",
                            "rig.cli", "run", "--design", "19.2,88.2,1.75", "--realtime",
                            "--duration", "60", "--live", "--out", str(tmp_path / "run"))
    assert any(a.endswith(":9876") for a in local), local  # the viewer did start
    assert all(loopback(a) for a in local), local


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs xvfb-run (a display)")
def test_live_bind_lets_the_user_open_the_viewer_to_the_network(tmp_path):
    local = listeners_while(tmp_path, ":9876 ", "xvfb-run", "-a", sys.executable, "-m",
                            "rig.cli", "run", "--design", "19.2,88.2,1.75", "--realtime",
                            "--duration", "60", "--live", "--live-bind", "0.0.0.0",
                            "--out", str(tmp_path / "run"))
    assert "0.0.0.0:9876" in local, local
