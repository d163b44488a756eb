"""What the control loop asks each period: a Policy turns a Reading into a Command.

The loop (rig.loop) owns timing, the DAQ, safety and recording; a policy owns only the
decision: a controller with its set-point and disturbance profiles, an open-loop step, an
IFT experiment. Policies are pure-ish small objects (no clocks, no I/O), so the same policy
runs in virtual time, against hardware and in tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from drivers.calibration import Reading

NAN = math.nan


@dataclass(slots=True)
class Command:
    """One period's outputs and the controller internals to record with them."""

    pumps_v: tuple[float, float]
    setpoint_cm: float = NAN
    r_prime: float = NAN
    dhat: float = NAN
    u: float = NAN
    done: bool = False  # the policy ends the run after this period (e.g. settled)


class Policy(Protocol):
    def start(self, reading: Reading) -> None:
        """Called once with the first reading, before the first step (bumpless start)."""

    def step(self, t_s: float, reading: Reading) -> Command:
        """The command for this period; t_s is the time since the run started."""


class HoldPumps:
    """Open loop: hold the pumps at fixed voltages (commissioning, settling, tests)."""

    def __init__(self, pumps_v: tuple[float, float]):
        self.pumps_v = (float(pumps_v[0]), float(pumps_v[1]))

    def start(self, reading: Reading) -> None:
        pass

    def step(self, t_s: float, reading: Reading) -> Command:
        return Command(self.pumps_v)
