"""Run directories: logs/<UTC timestamp>_<command>/ with the resolved config and results.

Every file a session writes goes through write-then-rename, so a crash never leaves a
half-written result, state or config behind.
"""

from __future__ import annotations

import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig import config as configmod
from rig.errors import RigError
from rig.files import atomic_write_json, atomic_write_text

DEFAULT_ROOT = Path("logs")
BYTES_PER_SAMPLE = 152  # what a recorded period costs on disk, about (MCAP, zstd chunks)
SPACE_MARGIN = 16 << 20  # config copies, results, plots, the MCAP header


def recording_bytes(run_s: float, period_s: float) -> int:
    """The disk space a run of run_s seconds at period_s will need, about."""
    return int(BYTES_PER_SAMPLE * run_s / period_s) + SPACE_MARGIN


def _existing_ancestor(p: Path) -> Path:
    p = p.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_free_space(where: Path, need_bytes: int) -> None:
    """RigError unless the file system of `where` (or its nearest existing parent) has
    need_bytes free: a run that cannot be recorded should not start."""
    base = _existing_ancestor(where)
    try:
        usage = shutil.disk_usage(base)
    except OSError:
        return  # cannot tell: the recorder's health check still stops a run that cannot write
    free = usage.free
    if usage.total and free < need_bytes:  # (total 0: a pseudo file system, /proc...)
        raise RigError(f"{where}: {free / 1e6:.1f} MB free on its file system, the run needs "
                       f"about {need_bytes / 1e6:.1f} MB; free some space or use --logs/--out "
                       "elsewhere")


def _check_out(d: Path, overwrite: bool) -> None:
    """--out: a new directory, or an empty one, or (overwrite) a previous run's."""
    if d.exists() and not d.is_dir():
        raise RigError(f"--out {d}: exists and is not a directory")
    if d.is_dir() and not overwrite:
        try:
            names = sorted(x.name for x in d.iterdir())
        except OSError as e:
            raise RigError(f"--out {d}: cannot read it ({e.strerror})") from None
        if names:
            shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
            raise RigError(f"--out {d}: not empty ({shown}); choose a new directory, or pass "
                           "--overwrite to write over what is there")


STAMPED = re.compile(r"^\d{8}T\d{6}Z_")  # the names RunDir.create gives under logs/


def newest_session(root: str | Path | None, holding: str) -> Path | None:
    """The newest session directory under logs/ (or root) holding a file that matches the
    glob `holding`, None when there is none. By the UTC stamp in its name, not the file
    times: a logs/ copied from the rig keeps its names but seldom its times. OSError when
    root cannot be listed."""
    root = Path(root) if root is not None else DEFAULT_ROOT
    dirs = [d for d in root.iterdir() if STAMPED.match(d.name) and d.is_dir()
            and any(d.glob(holding))]
    return max(dirs, key=lambda d: d.name) if dirs else None


def newest_recorded(root: str | Path | None = None) -> Path:
    """The newest session directory that holds a recording (RigError: none)."""
    where = Path(root) if root is not None else DEFAULT_ROOT
    try:
        found = newest_session(root, "*.mcap")
    except OSError as e:
        raise RigError(f"{where}: cannot list recorded runs ({e.strerror}); give RUN, or "
                       "--logs DIR") from None
    if found is None:
        raise RigError(f"{where}: no recorded run there; give RUN, or --logs DIR")
    return found


def utc_stamp(t: float | None = None) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if t is None else t))


CONFIG_COPIES = frozenset({"config.toml", "config.source.toml"})  # what RunDir.create writes


def remove_unstarted(d: str | Path) -> bool:
    """Remove a run directory that holds nothing but the config copies RunDir.create wrote:
    its start failed before the rig ran, and a run that never started leaves no directory
    behind. Anything else in it (a recording, a state) keeps it. Returns whether it went."""
    d = Path(d)
    try:
        names = {x.name for x in d.iterdir()}
        if not names <= CONFIG_COPIES:
            return False
        for name in names:
            (d / name).unlink()
        d.rmdir()
    except OSError:
        return False  # kept: the error the caller is raising is the one to tell
    return True


@dataclass
class RunDir:
    """One run's directory. Create it only after the config has been validated."""

    dir: Path
    command: str
    fresh: bool = False  # this run made the directory (not a --resume, not an existing --out)

    @classmethod
    def create(cls, cfg: configmod.Config, command: str, *, logs: str | Path | None = None,
               out: str | Path | None = None, config_text: str | None = None,
               overwrite: bool = False, need_bytes: int = 0) -> RunDir:
        """The run's directory: under logs/ with a timestamp, or exactly `out` (new or empty
        unless overwrite). need_bytes: refuse unless that much disk space is free there."""
        if out is not None:
            d = Path(out)
            _check_out(d, overwrite)
        else:
            root = Path(logs) if logs is not None else DEFAULT_ROOT
            d = root / f"{utc_stamp()}_{command}"
            n = 1
            while d.exists():  # two sessions in the same second
                n += 1
                d = root / f"{utc_stamp()}_{command}_{n}"
        if need_bytes:
            check_free_space(d, need_bytes)
        fresh = not d.exists()
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise RigError(f"{d}: cannot create the run directory ({e.strerror})") from None
        s = cls(dir=d, command=command, fresh=fresh)
        atomic_write_text(d / "config.toml", configmod.dumps(cfg))
        if config_text is not None:
            atomic_write_text(d / "config.source.toml", config_text)
        return s

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        """An existing session directory (for --resume and review)."""
        d = Path(path)
        if not (d / "config.toml").is_file():
            raise RigError(f"{d}: not a session directory (no config.toml)")
        name = d.name.split("_", 1)[1] if "_" in d.name else d.name
        return cls(dir=d, command=name)

    def discard_if_unstarted(self) -> bool:
        """After a failed start: remove the directory if this run made it and it holds
        nothing but the config copies (remove_unstarted). Whether it went."""
        return self.fresh and remove_unstarted(self.dir)

    def path(self, name: str) -> Path:
        return self.dir / name

    def write_json(self, name: str, obj: Any) -> Path:
        p = self.dir / name
        atomic_write_json(p, obj)
        return p

    def write_text(self, name: str, text: str) -> Path:
        p = self.dir / name
        atomic_write_text(p, text)
        return p

    def read_config(self) -> configmod.Config:
        return configmod.load(self.dir / "config.toml")
