"""Every supervisor rule, tripped on the simulated rig: pumps at 0 within one period, reason kept.

A fault is injected from inside the run (the policy's step at t = 1 s), so it is visible in
the reading of the next period, k_fault. "Within one period" is checked on the board itself:
the period that sees the fault trips, and the very next thing the board receives is the
safe stop (outputs 0 and ESTOP): its commanded and applied outputs are 0 and ESTOP is latched,
with no further exchange in between.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.base import Status
from drivers.calibration import Calibration
from drivers.serial import SerialDAQ
from rig import config as configmod
from rig.runtime.clock import VirtualClock, WallClock
from rig.runtime.loop import ControlLoop
from rig.runtime.policy import HoldPumps
from rig.runtime.sink import MemorySink
from sim.board import TankDAQBoard
from sim.daq import SimDAQ
from sim.serial_device import SerialDevice
from sim.tanks import CoupledTanks

H = 0.1
T_FAULT = 1.0


class Inject:
    """HoldPumps that calls `fault(daq)` once, in the period at T_FAULT."""

    def __init__(self, daq, fault, pumps=(0.0, 1.75)):
        self.daq, self.fault, self.inner = daq, fault, HoldPumps(pumps)
        self.k_fault: int | None = None

    def start(self, reading):
        pass

    def step(self, t_s, reading):
        if self.k_fault is None and t_s >= T_FAULT - 1e-9 and self.fault is not None:
            self.fault(self.daq)
            self.k_fault = round(t_s / H) + 1  # the first period whose reading shows it
        return self.inner.step(t_s, reading)


def sim_rig(watchdog_ms=0, **overrides):
    cfg = configmod.override(configmod.Config(), {"loop.period_s": H, **overrides})
    daq = SimDAQ(CoupledTanks.at_steady_state((0.0, 1.75)), period_s=H, watchdog_ms=watchdog_ms)
    daq.open()
    return cfg, daq


def run(cfg, daq, fault, *, pumps=(0.0, 1.75), duration=5.0, clock=None):
    sink = MemorySink()
    loop = ControlLoop(daq, Calibration.from_config(cfg.calibration), cfg,
                       clock=clock or VirtualClock(), sink=sink)
    pol = Inject(daq, fault, pumps)
    res = loop.run(pol, duration_s=duration)
    return res, sink, pol.k_fault


def assert_tripped(res, sink, daq, rule, k_trip):
    assert not res.completed
    assert res.trip is not None and res.trip["rule"] == rule, res.trip
    assert res.reason == f"trip: {res.trip['message']}"
    trips = [e for e in sink.events if e["kind"] == "trip"]
    assert len(trips) == 1 and trips[0]["rule"] == rule and trips[0]["values"] == res.trip["values"]
    cyc = res.columns["cycle"]
    assert cyc[-1] == k_trip, f"tripped in period {cyc[-1]}, expected {k_trip}"
    assert res.trip["t_s"] == pytest.approx(k_trip * H)
    # the trip row records zero commands
    assert res.columns["pump1_cmd_v"][-1] == 0 and res.columns["pump2_cmd_v"][-1] == 0
    board = daq.board
    assert board.ao == [0, 0] and board.applied == [0, 0]
    assert board.latched & Status.ESTOP


def board_exchanges(daq):
    return daq.board.exchanges


def test_level_high():
    cfg, daq = sim_rig(**{"safety.level_high_cm": [27.0, 14.6, 27.0, 27.0]})
    res, sink, _ = run(cfg, daq, None, pumps=(0.0, 6.0), duration=60.0)
    lv = res.columns["level2_cm"]
    assert lv[-1] > 14.6 and (lv[:-1] <= 14.6).all()  # the first period above the limit
    assert_tripped(res, sink, daq, "level_high", int(res.columns["cycle"][-1]))
    assert res.trip["values"]["tank"] == 2
    # one exchange after the trip period's: the safe stop's zero outputs
    assert board_exchanges(daq) == res.n_periods + 1


def test_level_low():
    cfg, daq = sim_rig(**{"safety.level_low_cm": [-1.0, 13.5, -1.0, -1.0]})
    res, sink, _ = run(cfg, daq, None, pumps=(0.0, 0.0), duration=60.0)
    lv = res.columns["level2_cm"]
    assert lv[-1] < 13.5 and (lv[:-1] >= 13.5).all()
    assert_tripped(res, sink, daq, "level_low", int(res.columns["cycle"][-1]))


def test_sensor_out_of_range():
    cfg, daq = sim_rig()

    def fault(d):
        d.board.faults.stuck[2] = 60  # below sensor_min_counts (100), above the ADC fault band

    res, sink, k = run(cfg, daq, fault)
    assert_tripped(res, sink, daq, "sensor_range", k)
    assert res.trip["values"] == {"tank": 3, "counts": 60}
    assert not res.columns["status"][-1].astype(int) & Status.ADC_FAULT


def test_sensor_impossible_rate():
    cfg, daq = sim_rig()

    def fault(d):
        c = Calibration().level_counts(1, d.plant.levels_cm()[1])
        d.board.faults.stuck[1] = int(c + 300)  # a 2.7 cm jump in one period

    res, sink, k = run(cfg, daq, fault)
    assert_tripped(res, sink, daq, "sensor_rate", k)
    assert res.trip["values"]["step_cm"] > 2.0


def test_sensor_stuck():
    cfg, daq = sim_rig(**{"safety.stuck_s": 1.0})

    def fault(d):
        c = Calibration().level_counts(3, d.plant.levels_cm()[3])
        d.board.faults.stuck[3] = int(round(c))

    res, sink, k = run(cfg, daq, fault)
    # stuck from period k on: the reading of k + 10 is the 10th identical one after k
    assert_tripped(res, sink, daq, "sensor_stuck", k + 10)
    assert res.trip["values"]["tank"] == 4


def test_adc_fault_flag():
    cfg, daq = sim_rig()
    res, sink, k = run(cfg, daq, lambda d: d.board.faults.open_wire.add(0))
    assert_tripped(res, sink, daq, "adc_fault", k)
    assert "ADC_FAULT" in res.trip["values"]["flags"]


def test_float_switch_flag():
    cfg, daq = sim_rig()

    def fault(d):
        d.board.faults.float_switch = True

    res, sink, k = run(cfg, daq, fault)
    assert_tripped(res, sink, daq, "float_switch", k)


def test_estop_flag():
    cfg, daq = sim_rig()
    res, sink, k = run(cfg, daq, lambda d: d.estop())
    assert_tripped(res, sink, daq, "device", k)
    assert "ESTOP" in res.trip["message"]


def test_watchdog_flag():
    # the board's watchdog runs on wall time: a host stalled longer than it trips the board
    cfg, daq = sim_rig(watchdog_ms=50)
    res, sink, k = run(cfg, daq, lambda d: time.sleep(0.15))
    assert_tripped(res, sink, daq, "device", k)
    assert "WDT_TRIPPED" in res.trip["message"]


def test_overrun_burst():
    cfg, daq = sim_rig(**{"safety.overrun_burst": 3})
    clock = VirtualClock()
    res, sink, k = run(cfg, daq, lambda d: clock.advance(4.5 * H), clock=clock)
    # the step at k - 1 took 4.5 periods: the slots of k, k + 1, k + 2 passed (skipped), and
    # period k + 3, the first to run, sees the burst
    assert_tripped(res, sink, daq, "overruns", k + 3)
    assert res.columns["missed"][-1] == 3


@pytest.mark.slow
def test_link_loss_on_the_serial_device(tmp_path):
    board = TankDAQBoard(CoupledTanks.at_steady_state((0.0, 1.75)), lockstep_period_s=0.05)
    with SerialDevice(board, tmp_path) as dev:
        cfg = configmod.override(configmod.Config(), {"loop.period_s": 0.05,
                                                      "safety.link_loss_periods": 3})
        daq = SerialDAQ(port=dev.port, period_s=0.05, watchdog_ms=0)
        daq.open()
        try:
            sink = MemorySink()
            loop = ControlLoop(daq, Calibration(), cfg, clock=WallClock(), sink=sink)

            pol = Inject(daq, lambda d: setattr(board.faults, "drop_prob", 1.0))
            res = loop.run(pol, duration_s=3.0)
        finally:
            daq.close()
    assert res.trip is not None and res.trip["rule"] == "link_loss"
    assert res.trip["values"]["failures"] == 3
    # (a loaded host may time out a request now and then before the fault: that one is
    # followed by a good exchange, which resets the count)
    errors = [e for e in res.events if e["kind"] == "link_error" and e["t_s"] > T_FAULT]
    assert len(errors) == 3, errors
    # requests still reach the board (only its answers are lost): the safe stop got through
    assert board.applied == [0, 0] and board.latched & Status.ESTOP
    # it tripped at the third failed period after the fault: 0.15 s of periods after 1 s
    assert res.trip["t_s"] == pytest.approx(1.0 + 3 * 0.05, abs=1e-6)


def test_pump_voltage_and_slew_limits_limit_the_command():
    cfg, daq = sim_rig(**{"safety.pump_max_v": [12.0, 4.0], "safety.pump_slew_v_per_s": 5.0})
    res, sink, _ = run(cfg, daq, None, pumps=(0.0, 12.0), duration=3.0)
    assert res.completed
    cmd = res.columns["pump2_cmd_v"]
    steps = np.diff(np.concatenate([[1.75], cmd]))
    assert steps.max() <= 0.5 + 1e-9  # 5 V/s at 0.1 s
    assert cmd.max() == pytest.approx(4.0) and cmd[-1] == pytest.approx(4.0)
    assert res.columns["pump2_applied_v"].max() <= 4.0 + 12.0 / 4095
    rules = [e["rule"] for e in res.events if e["kind"] == "limit"]
    assert rules == ["pump_slew", "pump_limit"]


def test_warn_mode_records_and_carries_on():
    cfg, daq = sim_rig(**{"safety.action": "warn", "safety.level_high_cm": [27, 14.6, 27, 27]})
    res, sink, _ = run(cfg, daq, None, pumps=(0.0, 6.0), duration=8.0)
    assert res.completed and res.trip is None
    warnings = [e for e in res.events if e["kind"] == "warning"]
    assert len(warnings) == 1 and warnings[0]["rule"] == "level_high"
    assert res.columns["level2_cm"][-1] > 14.6
    # latched device faults trip even in warn mode
    cfg, daq = sim_rig(**{"safety.action": "warn"})
    res, sink, k = run(cfg, daq, lambda d: d.estop())
    assert_tripped(res, sink, daq, "device", k)


@pytest.mark.parametrize("stuck_s", [0.0, 0.5])
def test_fast_check_decides_exactly_as_the_rule_by_rule_check(stuck_s):
    # The per-period fast path (integer bands as lookup tables) must accept exactly what the
    # rules accept: counts walked across the range, level and rate limits (and stuck runs),
    # each period checked by one supervisor through check() and by a twin through the
    # rule-by-rule path alone.
    from rig.runtime.safety import Supervisor

    cfg = configmod.override(configmod.Config(), {"loop.period_s": H, "safety.action": "trip",
                                                  "safety.stuck_s": stuck_s})
    cal = Calibration.from_config(cfg.calibration)
    fast = Supervisor(cfg.safety, cal, H)
    slow = Supervisor(cfg.safety, cal, H)
    fast.reset((0.0, 0.0))
    slow.reset((0.0, 0.0))
    s = cfg.safety
    edges = sorted({int(v) for i in range(4) for v in (
        cal.level_counts(i, s.level_low_cm[i]), cal.level_counts(i, s.level_high_cm[i]),
        s.sensor_min_counts, s.sensor_max_counts)})
    rng = np.random.default_rng(3)
    ai = [edges[0] + 5] * 4
    fast_calls = tripped = 0
    for cycle in range(4000):
        for i in range(4):
            r = rng.random()
            if r < 0.02:  # a jump to near an edge (a rate violation, often)
                ai[i] = int(rng.choice(edges)) + int(rng.integers(-3, 4))
            elif r < 0.3:  # hold (stuck runs)
                pass
            elif r < 0.9:  # wander across the edge a count or two at a time
                ai[i] += int(rng.integers(-2, 3))
            else:  # a step just inside or outside the rate limit
                step = int(rng.choice(fast._step_ok[i] + np.arange(-1, 2)))
                ai[i] += int(rng.choice([-1, 1])) * step
            ai[i] = min(max(ai[i], -3), 4100)
        reading = tuple(ai)
        fast_calls += fast._prev_12 is not None
        a = fast.check(cycle * H, cycle, reading, 0, 0)
        b = slow._check_slow(cycle * H, cycle, reading, 0, 0)
        assert (a is None) == (b is None) and (a is None or a.rule == b.rule), (cycle, reading)
        tripped += a is not None
        if stuck_s:  # (the stuck bookkeeping only matters, and is only kept, when it is on)
            assert fast._same_since == slow._same_since
    assert tripped > 100 and fast_calls > 1000  # both paths were exercised


@pytest.mark.parametrize("error,cause", [
    ("LinkLost", "link lost"), ("DeviceSilent", "link lost"),
    ("DeviceFault", "device refuses the outputs (a latched fault)"),
    ("DeviceNack", "device refuses the exchanges")])
def test_failed_exchanges_trip_with_the_cause_they_show(error, cause):
    """Exchanges refused by a device whose fault is latched (NACK 5) are not a lost link."""
    import drivers.base as base
    from rig.runtime.safety import Supervisor

    cfg = configmod.override(configmod.Config(), {"loop.period_s": H})
    sup = Supervisor(cfg.safety, Calibration.from_config(cfg.calibration), H)
    e = base.DeviceNack(4, "EXCHANGE") if error == "DeviceNack" else getattr(base, error)("x")
    found = [sup.link_failure(k * H, e) for k in range(cfg.safety.link_loss_periods)]
    assert found[:-1] == [None] * (len(found) - 1)
    v = found[-1]
    assert v.rule == "link_loss" and v.message.startswith(f"{cause}: "), v.message
