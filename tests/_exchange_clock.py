"""Timing a driver's exchanges against its promise.

An exchange returns within its timeout (plus the scheduler's wake-up latency), except when
this host stopped the driver past a deadline: then the backend gives the device one fresh
window (drivers.base.HOST_STALL_S), counted in stats.host_stalls, with the overrun summed in
stats.host_stall_s. The clock subtracts exactly that, and nothing when no stall was counted.
"""

from __future__ import annotations

import time


class ExchangeClock:
    """`with clock: daq.exchange(...)`; then `clock.last` and `clock.longest`, net of what the
    host took; `clock.stalls` counts the exchanges that had a host stall."""

    def __init__(self, daq) -> None:
        self.daq = daq
        self.last = self.longest = 0.0
        self.stalls = 0

    def __enter__(self) -> ExchangeClock:
        s = self.daq.stats
        self._n, self._s = s.host_stalls, s.host_stall_s
        self._t = time.monotonic()
        return self

    def __exit__(self, *exc) -> bool:
        elapsed = time.monotonic() - self._t
        s = self.daq.stats
        n = s.host_stalls - self._n
        if n:
            self.stalls += 1
            # each stall: the overrun itself, then a window no longer than the exchange's
            elapsed -= (s.host_stall_s - self._s) + n * self.daq.exchange_timeout_s
        self.last = elapsed
        self.longest = max(self.longest, elapsed)
        return False
