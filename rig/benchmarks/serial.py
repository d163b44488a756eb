"""rig bench serial: lock-step EXCHANGEs per second over a pseudo-terminal."""

from __future__ import annotations

import argparse

HELP = "lock-step exchanges per second over a pseudo-terminal"
DESCRIPTION = """The whole serial stack against the simulated TankDAQ-S: SerialDAQ (pyserial,
framing, CRC, SEQ matching, answer checks) -> a real pty -> the device thread (decoder, the
board, the coupled-tanks plant advanced one period per EXCHANGE) -> back. Prints exchanges
per second and the round-trip time percentiles, measured on this machine. The device runs in
this process (a second thread), as in the tests; a pty carries bytes at memory speed, so the
baud rate only changes the timeouts the driver derives."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=3.0, help="how long to run (default 3)")
    p.add_argument("--baud", type=int, default=115200,
                   choices=(115200, 230400, 460800, 921600), help="baud rate (default 115200)")
    p.add_argument("--period", type=float, default=0.01,
                   help="lock-step period of the plant, s (default 0.01)")


def run(args: argparse.Namespace) -> tuple[dict, str]:
    import tempfile
    import time

    from drivers.base import DAQError
    from drivers.serial import SerialDAQ
    from sim.board import TankDAQBoard
    from sim.serial_device import SerialDevice
    from sim.tanks import CoupledTanks

    board = TankDAQBoard(CoupledTanks.at_steady_state((0.0, 1.75)),
                         lockstep_period_s=args.period)
    ao = (0, int(round(1.75 / 12.0 * 4095)))
    rtts: list[float] = []
    errors = 0
    with tempfile.TemporaryDirectory() as links, \
            SerialDevice(board, link_dir=links) as dev, \
            SerialDAQ(port=dev.port, baud=args.baud, period_s=max(args.period, 0.01)) as daq:
        for _ in range(200):  # warm-up
            daq.exchange(ao)
        t_end = time.perf_counter() + args.seconds
        t0 = time.perf_counter()
        n = 0
        while True:
            t = time.perf_counter()
            if t >= t_end:
                break
            try:
                daq.exchange(ao)
            except DAQError:
                errors += 1
            rtts.append(time.perf_counter() - t)
            n += 1
        elapsed = time.perf_counter() - t0
        stats = daq.stats.as_dict()
        timeout_ms = daq.request_timeout_s * 1e3
    rtts.sort()

    def pct(q: float) -> float:
        return rtts[min(len(rtts) - 1, int(q * len(rtts)))] * 1e6

    rate = n / elapsed
    result = {
        "seconds": elapsed, "exchanges": n, "exchanges_per_s": rate, "errors": errors,
        "rtt_p50_us": pct(0.5), "rtt_p99_us": pct(0.99), "rtt_max_us": rtts[-1] * 1e6,
        "baud": args.baud, "request_timeout_ms": timeout_ms, "link": stats,
    }
    text = (f"serial lock-step over a pty: {rate:,.0f} exchanges/s ({n} in {elapsed:.2f} s, "
            f"{errors} errors)\n"
            f"  round trip p50 {pct(0.5):.0f} us   p99 {pct(0.99):.0f} us   "
            f"max {rtts[-1] * 1e6:.0f} us   (request timeout {timeout_ms:.2f} ms at "
            f"{args.baud} baud)\n"
            f"  link: timeouts {stats['timeouts']}, crc errors {stats['crc_errors']}, "
            f"retries {stats['retries']}")
    return result, text
