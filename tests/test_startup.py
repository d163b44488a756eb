"""A start-up that cannot trip the device watchdog, on the real serial and CAN stacks.

The backends leave the watchdog unarmed at open (serial: no SET_WATCHDOG; CAN: the node is
parked pre-operational after its first exchange) and the control loop arms it just before
its first period (DAQ.arm_watchdog). However long the start-up between open and that period
takes (the recorder process, a tuning plan being prepared), the device watchdog does not
trip; a trip means the host stopped exchanging. The same after a reconnect or a reopen.
"""

from __future__ import annotations

import time

import pytest
from _can_rig import channel_name

from drivers import can_codec as codec
from drivers.base import LinkLost, Status
from drivers.calibration import Calibration
from drivers.can import CanDAQ
from drivers.serial import SerialDAQ
from rig import config as configmod
from rig.runtime.clock import WallClock
from rig.runtime.loop import ControlLoop
from rig.runtime.policy import HoldPumps
from rig.runtime.sink import MemorySink
from sim.board import TankDAQBoard
from sim.can_node import CanNode
from sim.serial_device import SerialDevice
from sim.tanks import CoupledTanks

pytestmark = pytest.mark.realtime

H = 0.05
WATCHDOG_MS = 200


def board() -> TankDAQBoard:  # free-running: the watchdog runs on the wall clock
    return TankDAQBoard(CoupledTanks.at_steady_state((0.0, 1.75)))


def run_loop(daq, seconds: float = 0.3):
    cfg = configmod.override(configmod.Config(), {"loop.period_s": H,
                                                  "safety.link_loss_periods": 5})
    loop = ControlLoop(daq, Calibration.from_config(cfg.calibration), cfg,
                       clock=WallClock(), sink=MemorySink())
    return loop.run(HoldPumps((0.0, 1.75)), duration_s=seconds)


def assert_ran_clean(res, b: TankDAQBoard) -> None:
    assert res.completed, (res.reason, res.trip)
    status = res.columns["status"].astype(int)
    assert not (status & Status.WDT_TRIPPED).any(), status
    assert b.wdt_trips == 0
    assert "watchdog_cleared" not in [e["kind"] for e in res.events]


@pytest.mark.slow
def test_serial_slow_start_up_then_a_run(tmp_path):
    b = board()
    with SerialDevice(b, link_dir=tmp_path) as dev, \
            SerialDAQ(port=dev.port, period_s=H, watchdog_ms=WATCHDOG_MS, latency_s=0.02) as daq:
        time.sleep(1.5 * WATCHDOG_MS / 1000)  # the rest of the rig starting, slowly
        assert b.watchdog_ms == 0 and b.wdt_trips == 0
        res = run_loop(daq)
        assert b.watchdog_ms == WATCHDOG_MS  # armed by the loop
        assert_ran_clean(res, b)
        # a reopen (the sequencer's recovery, a resumed session) starts unarmed again
        daq.close()
        assert b.watchdog_ms == 0
        daq.open()
        time.sleep(1.5 * WATCHDOG_MS / 1000)
        assert_ran_clean(run_loop(daq), b)


@pytest.mark.slow
def test_can_slow_start_up_then_a_run():
    ch = channel_name("startup")
    b = board()
    with CanNode(b, channel=ch) as node, CanDAQ(channel=ch, period_s=H) as daq:
        time.sleep(0.35)  # longer than the node's fixed 250 ms watchdog
        assert node.state == codec.STATE_PRE_OPERATIONAL and b.wdt_trips == 0
        res = run_loop(daq)
        assert node.state == codec.STATE_OPERATIONAL
        assert_ran_clean(res, b)
        daq.close()
        daq.open()
        time.sleep(0.35)
        assert_ran_clean(run_loop(daq), b)
        assert node.wdt_trips_at == []


def test_serial_reconnect_rearms_the_watchdog_only_when_it_was_armed(tmp_path):
    b = board()
    with SerialDevice(b, link_dir=tmp_path) as dev, \
            SerialDAQ(port=dev.port, period_s=H, watchdog_ms=WATCHDOG_MS, latency_s=0.02) as daq:
        for armed in (False, True):
            if armed:
                daq.arm_watchdog()
            dev.unplug()
            with pytest.raises(LinkLost):
                daq.read_status()
            dev.replug()
            t_end = time.monotonic() + 5.0
            while True:  # the reconnect happens in the first request after the back-off
                try:
                    daq.read_status()
                    break
                except LinkLost:
                    assert time.monotonic() < t_end, "did not reconnect"
                    time.sleep(0.02)
            assert b.watchdog_ms == (WATCHDOG_MS if armed else 0), armed
            b.clear_faults()  # (an armed watchdog tripped while unplugged)
        assert daq.stats.reconnects == 2
