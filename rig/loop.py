"""The hard-timed control loop: one code path for hardware, devices and the simulator.

Contract (the sequencer and the commands code against exactly this):

    loop = ControlLoop(daq, calibration, cfg, clock=WallClock() | VirtualClock(),
                       sink=recorder_or_MemorySink, supervisor=None)   # daq already open
    result = loop.run(policy, duration_s=300.0, experiment=3)          # -> RunResult
    loop.close()                                                       # outputs to 0

RunResult: completed (bool), reason ("duration", "done", "trip: <why>", "interrupted",
"error: <why>"), n_periods (periods executed), columns (this run's rig.sample.SAMPLE_FIELDS
as numpy arrays), timing (lateness_us / compute_us / rtt_us percentiles, missed, cycles),
events (list of dicts), trip (rule, message, values, t_s) or None.

One period k (deadline t0 + k h):
 1. wait for the absolute deadline (Clock.wait_until; WallClock sleeps then spins);
 2. EXCHANGE: send the command computed in period k-1, receive the inputs sampled now;
 3. counts -> cm / V (drivers.calibration), check safety (rig.safety.Supervisor);
 4. step the policy with the reading of this period -> command; limit it (voltage, slew);
 5. fill one sample row and sink.push(row).

Why the command goes out with the NEXT exchange: a TankDAQ EXCHANGE sets the outputs and
returns the inputs in one transaction, so the only way to send a command computed from the
sample of this period in the same period is a second transaction, which doubles the link
traffic and makes the output instant depend on the compute time. Sending it at the next
deadline makes the outputs change exactly on the deadlines (jitter = the wake-up lateness,
not the compute time) and is the same on every backend, including the lock-step simulator
(which advances its plant one period per exchange). The price is a known, constant
one-period computational delay: the plant the controller sees is the rig's plant times z^-1,
so a matched model has tau_model = tau_rig + h. Identification and IFT see the same loop and
estimate that delay with the rest.

Records: row k holds the inputs sampled at deadline k, pump*_cmd_v = the command computed
from them (applied from deadline k+1), pump*_applied_v = what the board applied at deadline
k (the command of k-1, or 0 when latched/clamped).

Overrun policy: when the loop wakes a full period or more after its deadline, the periods
whose slot has passed are skipped and counted (`missed` in the next row and in the timing),
never executed as a burst of catch-up cycles; a burst of overruns trips (safety.overrun_burst).

A DAQError in a period is counted and recorded as an event (no row: there is no data);
safety.link_loss_periods consecutive failures trip. SIGINT/SIGTERM (handlers installed only
when run() is called in the main thread) end the run after the current period: reason
"interrupted". Any exception ends the run safely: reason "error: <why>".

Safe state: on a trip or an error, DAQ.safe_stop() (outputs 0 and ESTOP latched: clear it with
daq.clear_faults() before the next run). On every other way out of run(), one exchange with
zero outputs (`zero_on_exit=True`, the default); a caller that chains runs bumplessly (settle,
then experiment) passes zero_on_exit=False and calls close() at the end; the pending command
then goes out with the first exchange of the next run and the device watchdog stays the
backstop in between. A watchdog trip found at the start of a run (the host was idle between
runs longer than the watchdog timeout) is cleared and recorded; ESTOP is never cleared here.

Clocks: WallClock for hardware and free-running devices (real-time settings from rig.rt
applied to the calling thread for the run and undone after); VirtualClock for the lock-step
simulator, where the loop runs as fast as the CPU allows and produces the same records.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.base import DAQ, DAQError, Status
from drivers.calibration import DAC_MAX, TANK_HEIGHT_CM, Calibration, Reading
from rig.clock import Clock
from rig.policy import Policy
from rig.rt import RealtimeSettings
from rig.safety import Supervisor, Violation
from rig.sample import INDEX, N_FIELDS, SAMPLE_FIELDS
from rig.sink import SampleSink

NAN = math.nan


@dataclass
class RunResult:
    completed: bool
    reason: str
    n_periods: int
    columns: dict[str, np.ndarray]
    timing: dict
    events: list[dict] = field(default_factory=list)
    trip: dict | None = None

    def summary(self) -> dict:
        """Everything but the columns (for JSON output and reports)."""
        return {"completed": self.completed, "reason": self.reason,
                "n_periods": self.n_periods, "timing": self.timing, "events": self.events,
                "trip": self.trip}


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else NAN


def timing_summary(columns: dict[str, np.ndarray], cycles: int, missed: int) -> dict:
    lat, comp, rtt = columns["lateness_us"], columns["compute_us"], columns["rtt_us"]
    return {
        "lateness_us": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "p999": _pct(lat, 99.9),
                        "max": float(lat.max()) if len(lat) else NAN},
        "compute_us": {"p50": _pct(comp, 50), "p99": _pct(comp, 99),
                       "max": float(comp.max()) if len(comp) else NAN},
        "rtt_us": {"p50": _pct(rtt, 50), "p99": _pct(rtt, 99),
                   "max": float(rtt.max()) if len(rtt) else NAN},
        "missed": int(missed),
        "cycles": int(cycles),
    }


class ControlLoop:
    """Runs policies against an open DAQ, one period at a time (see the module docstring)."""

    def __init__(self, daq: DAQ, calibration: Calibration, cfg: Any, *, clock: Clock,
                 sink: SampleSink, supervisor: Supervisor | None = None,
                 zero_on_exit: bool = True, realtime: RealtimeSettings | None = None):
        self.daq = daq
        self.cal = calibration
        self.cfg = cfg
        self.clock = clock
        self.sink = sink
        self.h = float(cfg.loop.period_s)
        info = daq.describe()
        self.n_ai, self.n_ao = info.n_ai, info.n_ao
        self.supervisor = supervisor or Supervisor(cfg.safety, calibration, self.h,
                                                   n_ai=self.n_ai, n_ao=self.n_ao)
        self.zero_on_exit = zero_on_exit
        if realtime is None and clock.realtime:
            realtime = RealtimeSettings(priority=cfg.loop.priority, cpu=cfg.loop.cpu)
        self.realtime = realtime
        self._ao: list[int] = [0] * self.n_ao  # goes out with the next exchange
        self._cycle = 0  # period index since the loop was created
        self._stop: str | None = None
        self._events: list[dict] = []
        # called with t_s about once per second of run time (between periods; keep it short)
        self.progress: Callable[[float], None] | None = None

    # ------------------------------------------------------------------ public
    def stop(self, reason: str = "interrupted") -> None:
        """Ask the running loop to end after the current period (thread- and signal-safe)."""
        self._stop = reason

    def close(self) -> None:
        """Outputs to 0 (one exchange). Does not close the DAQ (the caller opened it)."""
        self._zero_outputs()

    def run(self, policy: Policy, *, duration_s: float, experiment: int = 0) -> RunResult:
        n_total = max(1, int(round(duration_s / self.h)))
        self._stop = None
        self._events = []
        self.supervisor.set_emit(self._event)
        restore = self._install_signals()
        if self.realtime is not None:
            granted = self.realtime.apply()
            if granted.get("refused"):
                self._event("realtime", "real-time settings refused: "
                            + ", ".join(granted["refused"]), 0.0, granted=granted)
        data = array("d")
        trip: Violation | None = None
        reason = "duration"
        k_done = 0
        missed_total = 0
        try:
            trip, reason, k_done, missed_total = self._periods(policy, n_total, experiment, data)
        except BaseException as e:  # noqa: BLE001 - whatever happens, leave the rig safe
            reason = ("interrupted" if isinstance(e, KeyboardInterrupt)
                      else f"error: {type(e).__name__}: {e}")
            self._event("error", reason, NAN)
            self._safe_stop()
            if not isinstance(e, Exception | KeyboardInterrupt):
                raise
        finally:
            if self.realtime is not None:
                self.realtime.restore()
            restore()
        if trip is not None:
            reason = f"trip: {trip.message}"
        elif self.zero_on_exit or reason != "duration" and reason != "done":
            self._zero_outputs()
        arr = np.frombuffer(data, dtype=np.float64).reshape(-1, N_FIELDS) if len(data) else \
            np.zeros((0, N_FIELDS))
        columns = {name: arr[:, i].copy() for i, name in enumerate(SAMPLE_FIELDS)}
        n_rows = arr.shape[0]
        timing = timing_summary(columns, k_done, missed_total)
        timing["link_errors"] = sum(1 for e in self._events if e["kind"] == "link_error")
        timing["dropped"] = int(self.sink.dropped())
        return RunResult(completed=reason in ("duration", "done"), reason=reason,
                         n_periods=n_rows, columns=columns, timing=timing,
                         events=list(self._events),
                         trip=trip.as_dict() if trip is not None else None)

    # ------------------------------------------------------------------ the periods
    def _periods(self, policy: Policy, n_total: int, experiment: int, data: array
                 ) -> tuple[Violation | None, str, int, int]:
        h = self.h
        clock, daq, sup, sink, cal = self.clock, self.daq, self.supervisor, self.sink, self.cal
        wait_until, now, wall_ns = clock.wait_until, clock.now, clock.wall_ns
        exchange = daq.exchange
        check, limit = sup.check, sup.limit
        push, extend = sink.push, data.extend
        perf = time.perf_counter
        realtime = clock.realtime
        n_ai, n_ao = self.n_ai, self.n_ao
        # calibration as plain per-channel floats (the hot path avoids tuple comprehensions)
        zc = [float(v) for v in cal.level_zero_counts[:n_ai]]
        gc = [TANK_HEIGHT_CM / float(v) for v in cal.level_span_counts[:n_ai]]
        fs = [float(v) for v in cal.pump_full_scale_v[:n_ao]]
        vtoc = [DAC_MAX / v for v in fs]
        ctov = [v / DAC_MAX for v in fs]
        i_lv = INDEX["level1_cm"]
        i_ct = INDEX["level1_counts"]
        i_cmd = INDEX["pump1_cmd_v"]
        i_app = INDEX["pump1_applied_v"]
        i_t, i_cyc, i_wall = INDEX["t_s"], INDEX["cycle"], INDEX["wall_ns"]
        i_exp = INDEX["experiment"]
        i_sp, i_rp, i_dh, i_u = INDEX["setpoint_cm"], INDEX["r_prime"], INDEX["dhat"], INDEX["u"]
        i_st, i_lat, i_comp, i_rtt, i_mis = (INDEX["status"], INDEX["lateness_us"],
                                             INDEX["compute_us"], INDEX["rtt_us"], INDEX["missed"])
        row = [NAN] * N_FIELDS
        row[i_exp] = float(experiment)
        cycle0 = self._cycle
        ao = self._ao
        link_failure = sup.link_failure
        step = policy.step
        progress = self.progress
        prog_every = max(1, int(round(1.0 / h)))
        next_prog = prog_every if progress is not None else n_total + 1
        started = policy_started = False
        missed_total = 0
        missed = 0
        k = 0
        t0 = now()
        deadline = t0
        while k < n_total:
            wake = wait_until(deadline)
            late = wake - deadline
            if late >= h:  # overrun: skip every period whose slot has passed, count them
                m = int(late / h)
                k += m
                missed += m
                missed_total += m
                if k >= n_total:
                    break
                deadline = t0 + k * h
                late = wake - deadline
            t_s = k * h
            tw = perf()
            try:
                raw = exchange(ao)
            except DAQError as e:
                self._event("link_error", str(e), t_s, error=type(e).__name__)
                v = link_failure(t_s, e)
                if v is not None:
                    self._trip(v, t_s)
                    return v, "trip", k, missed_total
                k += 1
                deadline = t0 + k * h
                continue
            tx = perf()
            ai = raw.ai
            status = raw.status
            if not started:
                started = True
                status = self._first_status(raw, t_s)
                sup.reset(tuple(a * ctov[i] for i, a in enumerate(raw.ao_applied)))
            v = check(t_s, cycle0 + k, ai, status, missed)
            if v is not None:
                self._trip(v, t_s)
                self._fill_trip_row(row, raw, t_s, cycle0 + k, wall_ns(wake), late, tx - tw,
                                    missed)
                extend(row)
                push(row)
                return v, "trip", k + 1, missed_total
            levels = [(ai[i] - zc[i]) * gc[i] for i in range(n_ai)]
            applied = raw.ao_applied
            applied_v = [applied[i] * ctov[i] for i in range(n_ao)]
            reading = Reading(raw, levels, applied_v)
            if not policy_started:
                policy_started = True
                policy.start(reading)
            cmd = step(t_s, reading)
            volts = limit(list(cmd.pumps_v), t_s)
            for i in range(n_ao):
                c = int(volts[i] * vtoc[i] + 0.5)
                ao[i] = 0 if c < 0 else DAC_MAX if c > DAC_MAX else c
            tc = perf()
            # the row
            row[i_t] = t_s
            row[i_cyc] = cycle0 + k
            row[i_wall] = wall_ns(wake)
            for i in range(n_ai):
                row[i_lv + i] = levels[i]
                row[i_ct + i] = ai[i]
            for i in range(n_ao):
                row[i_cmd + i] = volts[i]
                row[i_app + i] = applied_v[i]
            row[i_sp] = cmd.setpoint_cm
            row[i_rp] = cmd.r_prime
            row[i_dh] = cmd.dhat
            row[i_u] = cmd.u
            row[i_st] = status
            row[i_lat] = late * 1e6 if realtime else 0.0
            row[i_comp] = (tc - tw - (tx - tw)) * 1e6
            row[i_rtt] = (tx - tw) * 1e6
            row[i_mis] = missed
            extend(row)
            push(row)
            missed = 0
            k += 1
            if cmd.done:
                self._cycle = cycle0 + k
                return None, "done", k, missed_total
            if self._stop is not None:
                self._cycle = cycle0 + k
                return None, self._stop, k, missed_total
            if k >= next_prog:
                next_prog = k + prog_every
                progress(t_s)
            deadline = t0 + k * h
        self._cycle = cycle0 + k
        return None, "duration", min(k, n_total), missed_total

    # ------------------------------------------------------------------ helpers
    def _first_status(self, raw, t_s: float) -> int:
        """A watchdog trip latched while the host was idle between runs is cleared (and
        recorded); anything else (ESTOP) is left for the supervisor to trip on."""
        status = raw.status
        if status & Status.WDT_TRIPPED and not status & Status.ESTOP:
            new = self.daq.clear_faults()
            self._event("watchdog_cleared", "device watchdog had tripped while the host was "
                        "idle before this run; cleared", t_s, status=status, after=new)
            status = status & ~int(Status.WDT_TRIPPED)
        return status

    def _fill_trip_row(self, row, raw, t_s, cycle, wall, late, rtt, missed) -> None:
        cal = self.cal
        levels = cal.levels_cm(raw.ai)
        applied = cal.pump_volts(raw.ao_applied)
        row[INDEX["t_s"]] = t_s
        row[INDEX["cycle"]] = cycle
        row[INDEX["wall_ns"]] = wall
        for i in range(self.n_ai):
            row[INDEX["level1_cm"] + i] = levels[i]
            row[INDEX["level1_counts"] + i] = raw.ai[i]
        for i in range(self.n_ao):
            row[INDEX["pump1_cmd_v"] + i] = 0.0
            row[INDEX["pump1_applied_v"] + i] = applied[i]
        for name in ("setpoint_cm", "r_prime", "dhat", "u"):
            row[INDEX[name]] = NAN
        row[INDEX["status"]] = raw.status
        row[INDEX["lateness_us"]] = late * 1e6 if self.clock.realtime else 0.0
        row[INDEX["compute_us"]] = 0.0
        row[INDEX["rtt_us"]] = rtt * 1e6
        row[INDEX["missed"]] = missed

    def _trip(self, v: Violation, t_s: float) -> None:
        self._safe_stop()
        self._event("trip", v.message, t_s, rule=v.rule, values=v.values)

    def _safe_stop(self) -> None:
        self._ao[:] = [0] * self.n_ao
        self.supervisor.note_output([0.0] * self.n_ao)
        self.daq.safe_stop()

    def _zero_outputs(self) -> None:
        self._ao[:] = [0] * self.n_ao
        self.supervisor.note_output([0.0] * self.n_ao)
        try:
            self.daq.exchange(tuple(self._ao))
        except Exception as e:  # noqa: BLE001 - the device watchdog is the backstop
            self._event("zero_failed", f"zeroing the outputs failed: {e}", NAN)

    def _event(self, kind: str, message: str, t_s: float, **data: Any) -> None:
        ev = {"kind": kind, "message": message, "t_s": t_s, **data}
        self._events.append(ev)
        with contextlib.suppress(Exception):  # recording must never stop the loop
            self.sink.event(kind, message, t_s, **data)

    def _install_signals(self):
        """SIGINT/SIGTERM -> stop after this period (main thread only). Returns the undo."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        old = {}

        def handler(signum, frame):
            self._stop = "interrupted"

        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError, OSError):
                old[sig] = signal.signal(sig, handler)

        def restore() -> None:
            for sig, h in old.items():
                signal.signal(sig, h)

        return restore
