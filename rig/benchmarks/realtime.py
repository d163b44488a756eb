"""Wall-clock paced link runs against a simulated device in its own process.

Shared by `rig bench serial --rate` and `rig bench can --rate` (and their tests): the device
is `rig simdevice ...` in a subprocess, free-running on the wall clock and SCHED_FIFO when the
OS allows it, as a board on its own CPU; the host side exchanges once per period on absolute
deadlines, SCHED_FIFO too, with the cyclic GC held off, as the control loop does.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import select
import signal
import subprocess
import sys
import time

from rig.rt import RealtimeSettings

DEVICE_PRIORITY = 50  # below the host loop's (rig.rt's default 80; 60 here): a board does not
HOST_PRIORITY = 60    # preempt the host, it only must not wait behind the host's other work


def start_simdevice(stack: contextlib.ExitStack, argv: list[str]) -> dict:
    """Start `rig simdevice ARGV --json --priority 50`; return its JSON line (port, node ...).
    The device is stopped (SIGTERM, then SIGKILL) when `stack` closes."""
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "simdevice", *argv, "--json",
                             "--priority", str(DEVICE_PRIORITY)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    def stop() -> None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    stack.callback(stop)
    ready, _, _ = select.select([proc.stdout], [], [], 30.0)
    if not ready:
        raise RuntimeError("rig simdevice printed nothing within 30 s")
    return json.loads(proc.stdout.readline())


@contextlib.contextmanager
def device_priority():
    """SCHED_FIFO DEVICE_PRIORITY for the calling thread while the block runs, so that the
    threads a simulated device starts inside it inherit it (for a device in this process).
    Yields the priority granted, or None."""
    rt = RealtimeSettings(priority=DEVICE_PRIORITY, cpu=-2, lock_memory=False)
    try:
        yield rt.apply()["fifo_priority"]
    finally:
        rt.restore()


def host_realtime(stack: contextlib.ExitStack) -> None:
    """The calling thread SCHED_FIFO (when allowed) and the cyclic GC off until `stack` closes.
    Call it before the DAQ arms its watchdog: the full collection here can take a while."""
    gc.collect()
    gc.disable()
    stack.callback(gc.enable)
    rt = RealtimeSettings(priority=HOST_PRIORITY, cpu=-2, lock_memory=False)
    rt.apply()
    stack.callback(rt.restore)


def paced_exchanges(daq, rate_hz: float, seconds: float, ao: tuple[int, int]) -> dict:
    """One daq.exchange(ao) per period on absolute deadlines for `seconds`: the round trips,
    the device clock's span, the failed exchanges (first few messages) and the elapsed time."""
    from drivers.base import DAQError

    period = 1.0 / rate_hz
    n = int(round(seconds * rate_hz))
    rtts: list[float] = []
    t_dev: list[float] = []
    failures: list[str] = []
    t_start = time.monotonic()
    for i in range(n):
        deadline = t_start + (i + 1) * period
        try:
            r = daq.exchange(ao)
            rtts.append(r.rtt_s)
            t_dev.append(r.t_device_s)
        except DAQError as e:
            failures.append(f"{i}: {e}")
        time.sleep(max(0.0, deadline - time.monotonic()))
    elapsed = time.monotonic() - t_start
    rtts.sort()
    return {
        "rate_hz": rate_hz, "exchanges": n, "elapsed_s": elapsed, "failed": len(failures),
        "failures": failures[:5],
        "rtt_p50_ms": rtts[len(rtts) // 2] * 1e3 if rtts else None,
        "rtt_p99_ms": rtts[int(len(rtts) * 0.99)] * 1e3 if rtts else None,
        "rtt_max_ms": rtts[-1] * 1e3 if rtts else None,
        "device_clock_s": (t_dev[-1] - t_dev[0]) if len(t_dev) > 1 else 0.0,
        "load_average": os.getloadavg(),
    }
