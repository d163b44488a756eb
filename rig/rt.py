"""Real-time settings for the control thread (Linux), applied when allowed and undone after.

- Timer slack 1 ns (`prctl(PR_SET_TIMERSLACK, 1)`): the kernel otherwise rounds a sleeping
  thread's wake-up up by 50 us by default; measured here: p50 lateness 65 us -> 15 us.
- SCHED_FIFO at `priority` and pinning to one core: ordinary threads and processes no longer
  delay the wake-up; measured here: p99.9 1.3 ms -> 50 us.

All three act on the calling thread only (Linux treats pid 0 as "this thread"), so run them
in the thread that runs the loop. When the process is not allowed one of them (no
CAP_SYS_NICE, not Linux, a container), the loop still runs: `RealtimeSettings.apply()` prints
one warning line per process and reports what it got. `restore()` puts the thread back as
it was, so work done between runs (IFT, design) does not compete at real-time priority.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from dataclasses import dataclass, field

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30

_warned: set[str] = set()  # one warning per process and kind, not one per run


def _warn_once(kind: str, text: str) -> None:
    if kind not in _warned:
        _warned.add(kind)
        print(f"rig: warning: {text}", file=sys.stderr, flush=True)


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def get_timer_slack_ns() -> int | None:
    libc = _libc()
    if libc is None:
        return None
    r = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return int(r) if r >= 0 else None


def set_timer_slack_ns(ns: int) -> bool:
    libc = _libc()
    if libc is None:
        return False
    return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0


@dataclass
class RealtimeSettings:
    """What to ask for; after apply(), what was granted (`granted`) and what was not."""

    priority: int = 80  # SCHED_FIFO priority, 0 = do not ask
    cpu: int = -1  # core to pin to, -1 = the last allowed core, None-like < -1 = do not pin
    timer_slack_ns: int = 1
    granted: dict = field(default_factory=dict)
    _saved: dict = field(default_factory=dict, repr=False)

    def apply(self) -> dict:
        """Apply to the calling thread; returns {"timer_slack", "fifo", "cpu"} as granted."""
        g: dict = {"timer_slack_ns": None, "fifo_priority": None, "cpu": None}
        refused: list[str] = []
        old_slack = get_timer_slack_ns()
        if old_slack is not None and set_timer_slack_ns(self.timer_slack_ns):
            self._saved["slack"] = old_slack
            g["timer_slack_ns"] = self.timer_slack_ns
        else:
            refused.append("timer slack")
        if self.priority > 0 and hasattr(os, "sched_setscheduler"):
            try:
                self._saved["sched"] = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                g["fifo_priority"] = self.priority
            except (OSError, PermissionError):
                self._saved.pop("sched", None)
                refused.append(f"SCHED_FIFO {self.priority}")
        if self.cpu >= -1 and hasattr(os, "sched_setaffinity"):
            try:
                allowed = sorted(os.sched_getaffinity(0))
                cpu = allowed[-1] if self.cpu == -1 else self.cpu
                if cpu not in allowed:
                    raise OSError(f"core {cpu} not in {allowed}")
                self._saved["affinity"] = set(allowed)
                os.sched_setaffinity(0, {cpu})
                g["cpu"] = cpu
            except (OSError, PermissionError):
                self._saved.pop("affinity", None)
                refused.append(f"pinning to core {self.cpu}")
        if refused:
            _warn_once("rt:" + ",".join(refused),
                       f"not allowed {', '.join(refused)}: loop timing will be less precise "
                       "(run with CAP_SYS_NICE or as root for hard timing)")
        g["refused"] = refused
        self.granted = g
        return g

    def restore(self) -> None:
        """Undo apply() on the calling thread (best effort, never raises)."""
        try:
            if "sched" in self._saved:
                policy, param = self._saved.pop("sched")
                os.sched_setscheduler(0, policy, param)
            if "affinity" in self._saved:
                os.sched_setaffinity(0, self._saved.pop("affinity"))
            if "slack" in self._saved:
                set_timer_slack_ns(self._saved.pop("slack"))
        except OSError:
            pass

    def __enter__(self) -> RealtimeSettings:
        self.apply()
        return self

    def __exit__(self, *exc) -> None:
        self.restore()
