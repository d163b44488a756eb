"""rig bench virtual: control periods per second of wall time in virtual time.

The whole closed loop as `rig run` runs it on the sim backend: ControlLoop on a VirtualClock,
the lock-step SimDAQ (TankDAQ board logic + the nonlinear four-tank plant), the supervisor,
full MUDE, and recording to MCAP through the recorder process (--no-record: MemorySink).
--profile runs it under cProfile and prints where the time goes.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time

HELP = "virtual-time periods per second (MUDE + nonlinear tanks + recording)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rig.commands.common import add_config_options

    p.add_argument("--periods", type=int, default=200_000,
                   help="control periods to run (default 200000)")
    p.add_argument("--no-record", action="store_true", help="MemorySink instead of MCAP")
    p.add_argument("--profile", action="store_true", help="run under cProfile, print the top")
    p.add_argument("--keep", metavar="DIR", help="keep the recording in DIR")
    add_config_options(p)


def run(args: argparse.Namespace):
    from drivers.base import daq_from_config
    from drivers.calibration import Calibration
    from rig.benchmarks.loop import bench_policy
    from rig.clock import VirtualClock
    from rig.commands.common import resolve_config
    from rig.loop import ControlLoop
    from rig.sink import MemorySink

    cfg = resolve_config(args, {"daq.backend": "sim"})
    h = cfg.loop.period_s
    n = max(1, args.periods)
    profile_text = ""
    with contextlib.ExitStack() as stack:
        out_dir = args.keep or stack.enter_context(tempfile.TemporaryDirectory(prefix="rigbench"))
        daq = daq_from_config(cfg, realtime=False)
        info = daq.open()
        stack.callback(daq.close)
        if args.no_record:
            sink = MemorySink()
        else:
            from rig.record import Recorder

            sink = Recorder.start(out_dir, "bench_virtual", cfg=cfg, device=info)
        loop = ControlLoop(daq, Calibration.from_config(cfg.calibration), cfg,
                           clock=VirtualClock(), sink=sink)
        policy = bench_policy(cfg, h)
        if args.profile:
            import cProfile
            import io
            import pstats

            prof = cProfile.Profile()
            t0 = time.perf_counter()
            prof.enable()
            res = loop.run(policy, duration_s=n * h)
            prof.disable()
            wall = time.perf_counter() - t0
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(18)
            profile_text = s.getvalue()
        else:
            t0 = time.perf_counter()
            res = loop.run(policy, duration_s=n * h)
            wall = time.perf_counter() - t0
        rec = sink.close() if not args.no_record else {}
    rate = res.n_periods / wall
    result = {"periods": res.n_periods, "wall_s": wall, "periods_per_s": rate,
              "us_per_period": 1e6 / rate, "virtual_s": res.n_periods * h,
              "speedup": res.n_periods * h / wall, "reason": res.reason,
              "recording": not args.no_record, "recorder": rec, "profiled": args.profile,
              "compute_us": res.timing["compute_us"], "rtt_us": res.timing["rtt_us"]}
    text = (f"rig bench virtual: {res.n_periods} periods in {wall:.2f} s: "
            f"{rate:,.0f} periods/s ({1e6 / rate:.2f} us/period, {result['speedup']:,.0f}x real "
            f"time at h = {h:g} s); recording {'on' if result['recording'] else 'off'}"
            f"{', dropped ' + str(rec.get('dropped', 0)) if rec else ''}; {res.reason}"
            f"{' (under cProfile: slower)' if args.profile else ''}")
    if profile_text:
        text += "\n" + profile_text
    return result, text
