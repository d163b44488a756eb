"""Helpers of the recording tests: `rerun mcap convert` and counting what an .rrd holds."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

APP_ID = "tankrig"


def rerun_exe() -> str:
    exe = shutil.which("rerun")
    assert exe, "the rerun command (rerun-sdk) is not on PATH"
    return exe


def rerun_binary() -> str:
    """The real viewer binary (the `rerun` command is a Python wrapper: ending the wrapper
    leaves the binary running, so processes a test must stop are started from this)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / "rerun"
    assert exe.is_file(), exe
    return str(exe)


def convert(mcap: Path, out: Path, *, recover: bool = False) -> Path:
    cmd = [rerun_exe(), "mcap", "convert", str(mcap), "--application-id", APP_ID, "-o", str(out)]
    if recover:
        cmd.append("--recover")
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    if not recover:  # convert exits 0 even when it could not read the file: look at the log
        assert "ERROR" not in p.stderr and "ERROR" not in p.stdout, p.stderr
    return out


def chunks_with(rrd: Path, entity: str, component: str):
    """(chunk, list-array column) for every chunk of `entity` that carries `component`."""
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path != entity:
            continue
        rb = chunk.to_record_batch()
        if component in rb.schema.names:
            out.append((chunk, rb.column(component)))
    return out


def sample_rows_in_rrd(rrd: Path) -> int:
    return sum(len(col) for _, col in chunks_with(rrd, "/rig/sample", "rig.Sample:message"))
