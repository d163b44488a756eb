"""The experiments in a recording, and the time the report counts them in (rig_time).

A recording holds the rows of one or more runs of the control loop. Each run starts its own
experiment time at 0 (sample field t_s) and carries the index of the plan step it belongs to
(field experiment). An experiment of `rig tune` is usually two runs with the same index: the
settle phase (regulate until steady), then the experiment proper; a retried experiment has
more. The report counts time from the start of the experiment proper (the Table 2 windows
101-400 s...), so that is where rig_time is 0: the experiment proper's rows keep their t_s,
and the runs before it (settling, failed attempts) come before 0, back to back, each ending
where the next one starts. Rows are taken in the order given (the reader sorts by log time).

Pure numpy: `rig review` (rig.cli.review) and its tests use it on whole recordings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.runtime.sample import INDEX


@dataclass(frozen=True)
class Experiment:
    """The rows of one experiment: rows[start:stop], made of runs (row ranges, in order)."""

    index: int  # the plan step's index (sample field experiment)
    start: int
    stop: int
    runs: tuple[tuple[int, int], ...]  # (start, stop) of each run of the loop, last = proper
    rig_time_s: np.ndarray  # one per row: s since the start of the experiment proper

    @property
    def settle_s(self) -> float:
        """How long the runs before the experiment proper took (0 without any)."""
        return float(-self.rig_time_s[0]) if len(self.runs) > 1 else 0.0


def run_starts(t_s: np.ndarray, experiment: np.ndarray) -> np.ndarray:
    """Row indices where a run of the loop starts: the first row, and every row whose
    experiment index differs from the previous row's or whose t_s does not increase."""
    if not len(t_s):
        return np.zeros(0, dtype=np.int64)
    new = (np.diff(t_s) <= 0) | (np.diff(experiment) != 0)
    return np.concatenate(([0], np.flatnonzero(new) + 1)).astype(np.int64)


def split(block: np.ndarray, h: float) -> list[Experiment]:
    """The experiments of a block of sample rows (SAMPLE_FIELDS columns), in row order.

    Consecutive runs with the same experiment index make one experiment; h (the loop's
    period) is the length of a run's last period, which it still occupies."""
    if len(block) == 0:  # a recording cut short before its first complete chunk
        return []
    t = block[:, INDEX["t_s"]]
    exp = np.nan_to_num(block[:, INDEX["experiment"]], nan=-1.0)
    starts = run_starts(t, exp)
    bounds = list(zip(starts.tolist(), [*starts[1:].tolist(), len(t)], strict=True))
    out: list[Experiment] = []
    k = 0
    while k < len(bounds):
        j = k
        while j + 1 < len(bounds) and exp[bounds[j + 1][0]] == exp[bounds[k][0]]:
            j += 1
        runs = tuple(bounds[k:j + 1])
        out.append(Experiment(int(exp[runs[0][0]]), runs[0][0], runs[-1][1], runs,
                              _rig_time(t, runs, h)))
        k = j + 1
    return out


def _rig_time(t: np.ndarray, runs: tuple[tuple[int, int], ...], h: float) -> np.ndarray:
    """t_s for the last run; the earlier ones shifted to end where the next one starts."""
    parts = [t[a:b] for a, b in runs]
    out = [parts[-1]]
    end = float(parts[-1][0]) if len(parts[-1]) else 0.0  # where the run after this one starts
    for p in reversed(parts[:-1]):
        shifted = p + (end - (float(p[-1]) + h))  # its last period ends where the next starts
        out.insert(0, shifted)
        end = float(shifted[0])
    return np.concatenate(out)


__all__ = ["Experiment", "run_starts", "split"]
