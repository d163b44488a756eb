"""The live Rerun view of a running rig, fed from the recorder process (rig.record_worker).

It runs in the recorder process, never in the control loop's: Rerun's logging costs the
loop nothing there. Rows are decimated by experiment time to cfg.record.live_rate_hz (a
person cannot see more; a virtual-time run at 1000x then streams 1000x that per wall
second, still only a few thousand rows/s). Each kept row is logged exactly as the MCAP
import lays it out (struct component `rig.Sample:message` on /rig/sample, timeline
message_log_time), so the live view and `rig review` use one blueprint (rig.blueprint).

The viewer may go away at any time (closed window, dead server): logging keeps going into
the SDK's sink, which drops what it cannot deliver; an exception from Rerun disables the
live view for the rest of the run (one line on stderr) and never stops the recording.
"""

from __future__ import annotations

import json
import sys
import uuid

import numpy as np

from rig.blueprint import EVENT_ENTITY, IFT_ENTITY, SAMPLE_ENTITY, TIMELINE
from rig.record import APPLICATION_ID
from rig.sample import INDEX, SAMPLE_FIELDS


def sample_struct(block: np.ndarray):
    """rig.Sample rows as a pyarrow StructArray (field names and types as the MCAP import)."""
    import pyarrow as pa

    return pa.StructArray.from_arrays([pa.array(block[:, i], pa.float64())
                                       for i in range(len(SAMPLE_FIELDS))],
                                      fields=[pa.field(n, pa.float64(), nullable=False)
                                              for n in SAMPLE_FIELDS])


def decimate(t_s: np.ndarray, rate_hz: float, last_bin: float) -> tuple[np.ndarray, float]:
    """Indices of the rows starting a new 1/rate_hz bin of experiment time (first one wins)."""
    bins = np.floor(np.nan_to_num(t_s, nan=-1.0) * rate_hz)
    prev = np.concatenate(([last_bin], bins[:-1]))
    keep = np.flatnonzero(bins != prev)
    return keep, float(bins[-1]) if len(bins) else last_bin


class LiveStream:
    def __init__(self, rec, rate_hz: float) -> None:
        self.rec = rec
        self.rate_hz = rate_hz
        self._last_bin = float("nan")
        self.logged = 0
        self._dead = False

    @classmethod
    def open(cls, spec: dict) -> LiveStream | None:
        """Connect to spec["live_url"], or spawn a viewer; None (and a warning) if impossible."""
        try:
            import rerun as rr

            from rig.blueprint import build

            rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()),
                                     make_default=False, make_thread_default=False)
            bp = build()
            if spec.get("live_url"):
                rec.connect_grpc(spec["live_url"], default_blueprint=bp)
            else:
                rec.spawn(default_blueprint=bp)
            rec.send_recording_name(spec.get("recording_name", "rig"))
        except Exception as e:  # no viewer binary, bad URL...: record anyway
            print(f"rig: live view unavailable ({e}); recording continues", file=sys.stderr)
            return None
        return cls(rec, float(spec.get("live_rate_hz", 20.0)))

    def _guard(self, fn, *args) -> None:
        if self._dead:
            return
        try:
            fn(*args)
        except Exception as e:
            self._dead = True
            print(f"rig: live view stopped ({e}); recording continues", file=sys.stderr)

    def samples(self, block: np.ndarray) -> None:
        keep, self._last_bin = decimate(block[:, INDEX["t_s"]], self.rate_hz, self._last_bin)
        if len(keep):
            self._guard(self._send_samples, block[keep])

    def _send_samples(self, rows: np.ndarray) -> None:
        import rerun as rr

        t = rows[:, INDEX["wall_ns"]].astype(np.int64)
        rr.send_columns(SAMPLE_ENTITY, indexes=[rr.TimeColumn(TIMELINE, timestamp=t * 1e-9)],
                        columns=rr.DynamicArchetype.columns(
                            archetype="rig.Sample", components={"message": sample_struct(rows)}),
                        recording=self.rec)
        self.logged += len(rows)

    def event(self, m: dict) -> None:
        self._guard(self._send_event, m)

    def _send_event(self, m: dict) -> None:
        import rerun as rr

        self.rec.set_time(TIMELINE, timestamp=m["wall_ns"] * 1e-9)
        text = f"[{m['kind']}] {m['message']}"
        if m.get("data"):
            text += " " + json.dumps(m["data"], default=str)
        self.rec.log(EVENT_ENTITY + "/log", rr.TextLog(text, level=_level(m["kind"])))

    def ift(self, m: dict) -> None:
        self._guard(self._send_ift, m)

    def _send_ift(self, m: dict) -> None:
        import pyarrow as pa
        import rerun as rr

        row = pa.array([{"iteration": m["iteration"], "theta": m["theta"], "cost": m["cost"],
                         "gradient": m["gradient"], "step": m["step"],
                         "method": m.get("method", "")}])
        rr.send_columns(IFT_ENTITY,
                        indexes=[rr.TimeColumn(TIMELINE, timestamp=[m["wall_ns"] * 1e-9])],
                        columns=rr.DynamicArchetype.columns(archetype="rig.IftIteration",
                                                            components={"message": row}),
                        recording=self.rec)

    def flush(self) -> None:
        pass  # the SDK's sink flushes on its own; never wait for a viewer here

    def close(self) -> None:
        if self._dead:
            return
        try:
            self.rec.flush(timeout_sec=2.0)
        except TypeError:
            self.rec.flush()
        except Exception:
            pass
        try:
            self.rec.disconnect()
        except Exception:
            pass


def _level(kind: str) -> str:
    k = kind.lower()
    if k in ("trip", "fault", "error", "safety"):
        return "ERROR"
    if k in ("warn", "warning", "retry"):
        return "WARN"
    return "INFO"
