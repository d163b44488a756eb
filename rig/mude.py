"""The modified uncertainty and disturbance estimator (MUDE), paper Fig. 2, in discrete time.

Pure stateful objects: no clocks, no I/O. All signals are deviation variables around the
operating point except in `MudeController`, which adds the operating point and the actuator
limits for the shell.

    independent loop:  dhat = Gf Pn^-1 y - Gf e^{-tau s} u_m,   u = r' - dhat
    full loop:         r' = Gc c - Q y,   Gc = Gm (Pn^-1 + Q e^{-tau s})

Discretisation: see rig.discrete (ZOH blocks, ZOH-exact fractional delay, biproper blocks as
ratios of ZOH lags), so a matched FOPDT plant reproduces the continuous design: the
set-point response is exactly ZOH(Gm) Dl c (the sampled e^{-tau s}/(Tm s + 1) up to the
fractional-delay taps), the disturbance response is independent of Tm and follows paper
eq. (27) up to the sampling of a continuous design, an error first order in h
(tests/test_mude.py: below 1 % of k d for h <= tau/10 on lag-dominant loops and h <= tau/40
on balanced ones; 3 % for Example 1 at h = tau/10).

Anti-windup: the estimator's model branch is fed u_m = sat(u), the input the plant actually
receives, not the unlimited u. The only integrating path of the loop runs through that
branch (u = r' - dhat with dhat = Gf Pn^-1 y - Gf e^{-tau s} u_m gives the controller's
integrator 1/(1 - Gf e^{-tau s})). Fed the unlimited u, the estimator reads the gap
u - sat(u) as a disturbance and dhat keeps growing while the pump is at its limit: that is
the windup the paper saw on the rig. Fed sat(u), dhat stays the estimate of the real
disturbance, so nothing integrates against the limit and the controller leaves saturation
as soon as its proportional demand r' - dhat falls back inside the range. This is the
classic "model fed with the saturated input" scheme of IMC/Smith/DOB structures; it adds no
tuning knob and leaves the linear behaviour untouched while the limits are not hit. When
the plant gets something other than the clamped command (the board's own clamp, a safe
stop, manual override), `applied()` feeds the read-back instead. tests/test_antiwindup.py:
a 40 cm set-point step on the coupled-tanks model saturates the 5 V pump for ~100 s and
overshoots by 0.001 % with anti-windup, 37 % without.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rig.discrete import DelayBuffer, DelayLine, Lag1, LagRatio


@dataclass(frozen=True)
class MudeDesign:
    """Controller settings: nominal model theta = (k, T, tau), lambda, beta, Tm, sample time h."""

    k: float
    T: float
    tau: float
    beta: float
    Tm: float
    lam: float = 1.0
    h: float = 0.1

    def __post_init__(self) -> None:
        for name in ("k", "T", "tau", "Tm", "lam", "h"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"MUDE design: {name} must be positive and finite, got {v}")
        if not (self.beta >= 0 and math.isfinite(self.beta)):
            raise ValueError(f"MUDE design: beta must be >= 0, got {self.beta}")

    @property
    def Tf(self) -> float:
        return self.lam * self.tau

    @property
    def Q(self) -> float:
        return self.beta / self.k

    @property
    def Ke(self) -> float:
        return self.beta / self.T

    @property
    def rho(self) -> float:
        return self.tau / (self.T + self.tau)

    @property
    def theta(self) -> tuple[float, float, float]:
        return (self.k, self.T, self.tau)


class IndependentMude:
    """The inner loop alone (used by the IFT experiments): step(y, r') -> u.

    Internals after each step: r_prime, dhat, u (unlimited), u_sat (what the model branch
    was fed), u_delayed (Dl u_sat, the model's delayed input).
    """

    def __init__(self, design: MudeDesign, *, u_min: float = -math.inf,
                 u_max: float = math.inf, antiwindup: bool = True):
        self.design = design
        d = design
        self.line = DelayLine.for_model(d.tau, d.T, d.h)
        self.u_min, self.u_max, self.antiwindup = u_min, u_max, antiwindup
        self._c1 = LagRatio(T_num=d.T, T_den=d.Tf, h=d.h, gain=1.0 / d.k)  # Gf Pn^-1
        self._gf = Lag1(d.Tf, d.h)  # Gf
        self._dl = DelayBuffer(self.line)  # e^{-tau s}
        # the blocks' methods bound once (step() runs every period; reset() keeps the blocks)
        self._c1_step, self._gf_advance, self._dl_step = (self._c1.step, self._gf.advance,
                                                          self._dl.step)
        self.r_prime = self.dhat = self.u = self.u_sat = self.u_delayed = 0.0

    def reset(self, y: float = 0.0, u: float = 0.0) -> None:
        """Steady state with output y and input u (bumpless start): dhat = y/k - u."""
        self._c1.reset(y)
        self._dl.reset(u)
        self._gf.reset(u)
        self.u = self.u_sat = self.u_delayed = u
        self.dhat = y / self.design.k - u
        self.r_prime = u + self.dhat

    def step(self, y: float, r_prime: float) -> float:
        # ZOH(Gf) is strictly proper: its output now needs Dl u_sat of the previous sample,
        # which is only known once the previous u was computed (hence advance(), not step()).
        self.dhat = dhat = self._c1_step(y) - self._gf_advance(self.u_delayed)
        u = r_prime - dhat
        self.r_prime = r_prime
        self.u = u
        if self.antiwindup:
            lo, hi = self.u_min, self.u_max
            u_sat = lo if u < lo else hi if u > hi else u
        else:
            u_sat = u
        self.u_sat = u_sat
        self.u_delayed = self._dl_step(u_sat)  # Dl u_sat at this sample
        return u

    def applied(self, u_applied: float) -> None:
        """The plant really received u_applied for the sample of the last step() (deviation).

        Call between step() and the next step() when the actuator's read-back differs from
        the command (the board's own clamp, a rate limit, a safe stop, manual override):
        the model branch is then fed what the plant got, which keeps dhat honest and the
        loop free of windup against limits the controller was not told about. Ignored with
        antiwindup=False (that mode is the reference behaviour without anti-windup).
        """
        if not self.antiwindup:
            return
        self.u_sat = u_applied
        self.u_delayed = self._dl.replace_last(u_applied)


class FullMude:
    """Independent loop plus the two-degree-of-freedom outer part: step(y, c) -> u."""

    def __init__(self, design: MudeDesign, *, u_min: float = -math.inf,
                 u_max: float = math.inf, antiwindup: bool = True):
        d = design
        self.design = design
        self.inner = IndependentMude(design, u_min=u_min, u_max=u_max, antiwindup=antiwindup)
        self._gm_pn = LagRatio(T_num=d.T, T_den=d.Tm, h=d.h, gain=1.0 / d.k)  # Gm Pn^-1
        self._gm = Lag1(d.Tm, d.h)  # Gm
        self._dl_c = DelayBuffer(self.inner.line)  # e^{-tau s} on the set-point path
        self._Q = d.Q  # (a property of the design: computed once, not every period)
        # bound once, as in IndependentMude
        self._gm_pn_step, self._gm_step, self._dl_c_step, self._inner_step = (
            self._gm_pn.step, self._gm.step, self._dl_c.step, self.inner.step)

    def reset(self, y: float = 0.0, u: float = 0.0, c: float | None = None) -> None:
        """Steady state at output y, input u and set-point c (default c = y)."""
        c = y if c is None else c
        self.inner.reset(y, u)
        self._gm_pn.reset(c)
        self._dl_c.reset(c)
        self._gm.reset(c)

    def step(self, y: float, c: float) -> float:
        Q = self._Q
        gc = self._gm_pn_step(c) + Q * self._gm_step(self._dl_c_step(c))
        return self._inner_step(y, gc - Q * y)

    def applied(self, u_applied: float) -> None:
        """See IndependentMude.applied (deviation units)."""
        self.inner.applied(u_applied)

    # inspectable internals
    @property
    def r_prime(self) -> float:
        return self.inner.r_prime

    @property
    def dhat(self) -> float:
        return self.inner.dhat

    @property
    def u_delayed(self) -> float:
        return self.inner.u_delayed


class MudeController:
    """MUDE in absolute units for the shell: operating point (u0, y0) and actuator limits.

    step(y, setpoint) -> u takes and returns absolute values (cm, V) and returns the command
    already limited to [u_min, u_max]. `independent=True` gives the inner loop alone, with the
    reference then being r' (absolute: r' = u0 + deviation).
    """

    def __init__(self, design: MudeDesign, *, u0: float, y0: float, u_min: float = 0.0,
                 u_max: float = math.inf, independent: bool = False, antiwindup: bool = True):
        self.u0, self.y0 = u0, y0
        self.u_min, self.u_max = u_min, u_max
        cls = IndependentMude if independent else FullMude
        self.core = cls(design, u_min=u_min - u0, u_max=u_max - u0, antiwindup=antiwindup)
        self.independent = independent
        # the inner loop (IndependentMude): its r_prime, dhat and u after each step() are the
        # internals a policy records (deviation units; `u_unlimited` adds u0)
        self.inner = self.core if independent else self.core.inner
        self._inner = self.inner
        self._ref0 = u0 if independent else y0  # the reference's operating-point value
        self._core_step = self.core.step

    @property
    def design(self) -> MudeDesign:
        return self.core.design

    def reset(self, y: float, u: float, setpoint: float | None = None) -> None:
        """Bumpless start at the measured y with the actuator at u."""
        if self.independent:
            self.core.reset(y - self.y0, u - self.u0)
        else:
            self.core.reset(y - self.y0, u - self.u0,
                            None if setpoint is None else setpoint - self.y0)

    def step(self, y: float, reference: float) -> float:
        u = self._core_step(y - self.y0, reference - self._ref0) + self.u0
        lo, hi = self.u_min, self.u_max
        return lo if u < lo else hi if u > hi else u

    def applied(self, u_applied: float) -> None:
        """The actuator's read-back for the last step() (absolute, V); see
        IndependentMude.applied. Not needed when the limits given here are the only ones."""
        self.core.applied(u_applied - self.u0)

    @property
    def r_prime(self) -> float:
        return self._inner.r_prime

    @property
    def dhat(self) -> float:
        return self._inner.dhat

    @property
    def u_unlimited(self) -> float:
        return self._inner.u + self.u0
