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


# ---------------------------------------------------------------------------------------------
# Profiles and the closed-loop MUDE policy


class Profile:
    """A piecewise-constant signal of time: "0:15,100:18,700:15" (time s : value).

    The value at t is that of the last breakpoint at or before t (the first one before it).
    """

    __slots__ = ("times", "values", "_i")

    def __init__(self, points: list[tuple[float, float]]):
        if not points:
            raise ValueError("a profile needs at least one time:value point")
        pts = sorted((float(t), float(v)) for t, v in points)
        for (t1, _), (t2, _) in zip(pts, pts[1:], strict=False):
            if t1 == t2:
                raise ValueError(f"profile has two values at t = {t1:g} s")
        if any(not (math.isfinite(t) and math.isfinite(v)) for t, v in pts):
            raise ValueError("profile times and values must be finite")
        self.times = tuple(t for t, _ in pts)
        self.values = tuple(v for _, v in pts)
        self._i = 0

    @classmethod
    def parse(cls, text: str) -> Profile:
        """Parse "t:v,t:v,..." (a single number means a constant)."""
        text = text.strip()
        try:
            if ":" not in text:
                return cls([(0.0, float(text))])
            pts = []
            for part in text.split(","):
                t, v = part.split(":")
                pts.append((float(t), float(v)))
        except ValueError:
            raise ValueError(f"profile {text!r}: expected time:value pairs like "
                             "'0:15,100:18,700:15'") from None
        return cls(pts)

    @classmethod
    def constant(cls, value: float) -> Profile:
        return cls([(0.0, value)])

    def value(self, t: float) -> float:
        # Runs are forward in time: move the cached index instead of bisecting.
        times, i = self.times, self._i
        if t < times[i]:
            i = 0
        n = len(times)
        while i + 1 < n and times[i + 1] <= t:
            i += 1
        self._i = i
        return self.values[i]

    def change_points(self) -> tuple[float, ...]:
        return self.times

    def __str__(self) -> str:
        return ",".join(f"{t:g}:{v:g}" for t, v in zip(self.times, self.values, strict=True))


class MudePolicy:
    """Closed-loop full MUDE on one tank and one pump, with set-point and disturbance profiles.

    `cv` is the controlled tank and `mv` the manipulated pump (0-based indices into the
    Reading); `dist` the disturbance pump, driven by `disturbance` (absolute V) or, without a
    profile, held at the voltage it had when the run started. The controller starts
    bumplessly from the first reading (measured level, applied pump voltage).

    Speed: with `fast=True` (default) each step runs `fused_mude_step`, the arithmetic of
    rig.mude.MudeController.step inlined into one closure of plain floats (the coefficients are
    read from the controller's own rig.discrete blocks after reset(), so the discretisation is
    still the one of rig.discrete; tests/test_loop.py checks both give the same numbers). The
    `controller` object is reset at start() but not advanced by the fused step.
    """

    def __init__(self, controller, setpoint: Profile, *, cv: int, mv: int,
                 disturbance: Profile | None = None, dist: int | None = None, n_ao: int = 2,
                 fast: bool = True):
        from rig.mude import FullMude, MudeController

        if not isinstance(controller, MudeController):
            raise TypeError("controller must be a rig.mude.MudeController")
        if disturbance is not None and (dist is None or dist == mv):
            raise ValueError("a disturbance profile needs a disturbance pump other than the "
                             "manipulated one")
        self.controller = controller
        self.setpoint = setpoint
        self.disturbance = disturbance
        self.cv, self.mv, self.dist, self.n_ao = cv, mv, dist, n_ao
        self.fast = fast and isinstance(controller.core, FullMude)
        self._hold = [0.0] * n_ao

    @classmethod
    def from_design(cls, design, *, u0: float, y0: float, u_min: float, u_max: float,
                    setpoint: Profile, cv: int, mv: int, disturbance: Profile | None = None,
                    dist: int | None = None, n_ao: int = 2, fast: bool = True) -> MudePolicy:
        from rig.mude import MudeController

        ctrl = MudeController(design, u0=u0, y0=y0, u_min=u_min, u_max=u_max)
        return cls(ctrl, setpoint, cv=cv, mv=mv, disturbance=disturbance, dist=dist, n_ao=n_ao,
                   fast=fast)

    def start(self, reading: Reading) -> None:
        self._hold = [float(v) for v in reading.pumps_applied_v[: self.n_ao]]
        self.controller.reset(reading.levels_cm[self.cv], reading.pumps_applied_v[self.mv],
                              self.setpoint.value(0.0))
        # the fused closure replaces the method on this instance (one call less per period)
        self.step = fused_mude_step(self) if self.fast else self._reference_step

    def step(self, t_s: float, reading: Reading) -> Command:
        """Before start(): the reference step; start() rebinds it (see the class doc)."""
        return self._reference_step(t_s, reading)

    def _reference_step(self, t_s: float, reading: Reading) -> Command:
        ctrl = self.controller
        c = self.setpoint.value(t_s)
        u = ctrl.step(reading.levels_cm[self.cv], c)
        pumps = list(self._hold)
        pumps[self.mv] = u
        if self.disturbance is not None:
            pumps[self.dist] = self.disturbance.value(t_s)
        return Command(tuple(pumps), c, ctrl.r_prime, ctrl.dhat, ctrl.u_unlimited)


def fused_mude_step(policy: MudePolicy):
    """policy.step as one closure: rig.mude.MudeController(FullMude).step inlined.

    Same operations in the same order as FullMude.step -> IndependentMude.step (LagRatio,
    Lag1, DelayBuffer of rig.discrete), starting from the blocks' current state.
    """
    ctrl = policy.controller
    core = ctrl.core
    inner = core.inner
    Q = core.design.Q
    y0, u0 = ctrl.y0, ctrl.u0
    umin, umax = ctrl.u_min, ctrl.u_max
    ilo, ihi, aw = inner.u_min, inner.u_max, inner.antiwindup
    b = core._gm_pn
    an1, ad1, g1, y1, x1 = b.an, b.ad, b.g, b.y, b.x_prev
    b = core._gm
    a2, c2, y2, x2 = b.a, b.c, b.y, b.x_prev
    b = inner._c1
    an3, ad3, g3, y3, x3 = b.an, b.ad, b.g, b.y, b.x_prev
    b = inner._gf
    a4, c4, y4 = b.a, b.c, b.y
    ud = inner.u_delayed
    dc, du = core._dl_c, inner._dl
    n, d, w0, w1 = dc.n, dc.d, dc.w0, dc.w1
    bufc, ic = list(dc.buf), dc.i
    bufu, iu = list(du.buf), du.i
    value = policy.setpoint.value
    dist_value = policy.disturbance.value if policy.disturbance is not None else None
    cv, mv, dist = policy.cv, policy.mv, policy.dist
    hold = list(policy._hold)
    two = len(hold) == 2

    def step(t_s: float, reading: Reading) -> Command:
        nonlocal y1, x1, y2, x2, y3, x3, y4, ud, ic, iu
        c = value(t_s)
        yd = reading.levels_cm[cv] - y0
        cd = c - y0
        # FullMude: gc = Gm Pn^-1 c + Q Gm Dl c
        y1 = ad1 * y1 + g1 * (cd - an1 * x1)
        x1 = cd
        bufc[ic] = cd
        dlc = w0 * bufc[(ic - d) % n] + w1 * bufc[(ic - d - 1) % n]
        ic = (ic + 1) % n
        y2 = a2 * y2 + c2 * x2
        x2 = dlc
        rp = y1 + Q * y2 - Q * yd
        # IndependentMude: dhat = Gf Pn^-1 y - Gf Dl u_sat; u = r' - dhat
        y3 = ad3 * y3 + g3 * (yd - an3 * x3)
        x3 = yd
        y4 = a4 * y4 + c4 * ud
        dhat = y3 - y4
        u = rp - dhat
        us = (ilo if u < ilo else ihi if u > ihi else u) if aw else u
        bufu[iu] = us
        ud = w0 * bufu[(iu - d) % n] + w1 * bufu[(iu - d - 1) % n]
        iu = (iu + 1) % n
        ua = u + u0
        ul = umin if ua < umin else umax if ua > umax else ua
        if two:  # the TankDAQ: build the pair directly
            other = hold[1 - mv] if dist_value is None else dist_value(t_s)
            return Command((other, ul) if mv == 1 else (ul, other), c, rp, dhat, ua)
        pumps = list(hold)
        pumps[mv] = ul
        if dist_value is not None:
            pumps[dist] = dist_value(t_s)
        return Command(tuple(pumps), c, rp, dhat, ua)

    return step
