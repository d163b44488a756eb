"""rig.recording.reader: a session directory or one .mcap back into numpy columns, events, IFT."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rig.config import Config
from rig.errors import RigError
from rig.recording.proto import rig_pb2
from rig.recording.reader import load
from rig.recording.recorder import Recorder
from rig.runtime.sample import INDEX, N_FIELDS, SAMPLE_FIELDS


def rows_for(n: int, t0: int, experiment: int, first_cycle: int) -> list[list[float]]:
    out = []
    for i in range(n):
        r = [float(first_cycle + i) + k / 100 for k in range(N_FIELDS)]
        r[INDEX["cycle"]] = float(first_cycle + i)
        r[INDEX["wall_ns"]] = float(t0 + (first_cycle + i) * 10_000_000)
        r[INDEX["experiment"]] = float(experiment)
        out.append(r)
    return out


def stamped(rows: list[list[float]]) -> list[list[float]]:
    """Give the rows the wall-clock time they are pushed at, as the loop does."""
    for r in rows:
        r[INDEX["wall_ns"]] = float(time.time_ns())
        time.sleep(0.0002)
    return rows


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("sess")
    a = rows_for(200, 0, 0, 0) + rows_for(100, 0, 1, 200)
    b = rows_for(150, 0, 2, 300)
    with Recorder.start(d, "01_identify", cfg=Config()) as rec:
        for r in stamped(a[:250]):
            rec.push(r)
        rec.event("step", "inside experiment 1", 2.5)
        for r in stamped(a[250:]):
            rec.push(r)
    with Recorder.start(d, "02_ift", cfg=Config()) as rec:
        for r in stamped(b[:100]):
            rec.push(r)
        rec.ift_iteration(1, [1.0, 2.0, 3.0], 0.5, [0.0, 0.1, 0.2], [0.1, 0.1, 0.1])
        for r in stamped(b[100:]):
            rec.push(r)
    return d, a, b


def test_session_loads_all_files_in_order(session):
    d, a, b = session
    run = load(d)
    assert [f.name for f in run.files] == ["01_identify.mcap", "02_ift.mcap"]
    assert np.array_equal(run.samples.block, np.array(a + b))
    assert np.array_equal(run.samples.log_time_ns, [int(r[INDEX["wall_ns"]]) for r in a + b])
    assert run.experiments() == [0, 1, 2]
    assert len(run.events) == 1 and len(run.ift) == 1 and run.ift[0]["method"] == ""
    assert set(run.samples.keys()) == set(SAMPLE_FIELDS) and "dhat" in run.samples


def test_one_file_and_one_experiment(session):
    d, a, b = session
    assert np.array_equal(load(d / "02_ift.mcap").samples.block, np.array(b))
    one = load(d, experiment=1)
    assert np.array_equal(one.samples.block, np.array(a[200:]))
    assert [e["message"] for e in one.events] == ["inside experiment 1"] and one.ift == []
    zero = load(d, experiment=0)
    assert len(zero.samples) == 200 and zero.events == [] and zero.ift == []
    assert len(load(d, experiment=2).ift) == 1


def test_unknown_experiment_and_missing_paths_are_clear_errors(session, tmp_path):
    d, _, _ = session
    with pytest.raises(RigError, match="experiment 7"):
        load(d, experiment=7)
    with pytest.raises(RigError, match="no .mcap"):
        load(tmp_path)
    with pytest.raises(RigError, match="no such"):
        load(tmp_path / "absent.mcap")
    with pytest.raises(KeyError, match="level9_cm"):
        load(d).samples["level9_cm"]


def test_file_from_another_protobuf_writer(tmp_path):
    """Plain protobuf encoding (zero fields omitted): the reader falls back to parsing."""
    from mcap_protobuf.writer import Writer

    path = tmp_path / "other.mcap"
    rows = rows_for(5, 10**18, 0, 0)
    rows[2][INDEX["dhat"]] = 0.0  # omitted on the wire
    with open(path, "wb") as f:
        w = Writer(f)
        for r in rows:
            m = rig_pb2.Sample(**dict(zip(SAMPLE_FIELDS, r, strict=True)))
            w.write_message("/rig/sample", m, log_time=int(r[INDEX["wall_ns"]]),
                            publish_time=int(r[INDEX["wall_ns"]]))
        w.finish()
    assert np.array_equal(load(path).samples.block, np.array(rows))


@pytest.mark.slow
def test_a_file_cut_anywhere_loads_a_gap_free_prefix(tmp_path):
    """Wherever a crash cuts the file, the reader gives the rows of the complete chunks."""
    from rig.config import override

    cfg = override(Config(), {"record.flush_s": 0.05})
    with Recorder.start(tmp_path / "s", "run", cfg=cfg) as rec:
        for r in stamped(rows_for(300, 0, 0, 0)):
            rec.push(r)
            time.sleep(0.002)
    whole = (tmp_path / "s" / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for n_bytes in range(0, len(whole), 211):
        cut.write_bytes(whole[:n_bytes])
        run = load(cut)
        assert run.truncated == [cut]
        counts.append(len(run.samples))
        assert np.array_equal(run.samples["cycle"], np.arange(counts[-1]))
    assert counts == sorted(counts) and len(set(counts)) > 5  # several chunks, growing
    assert len(load(tmp_path / "s").samples) == 300 and load(tmp_path / "s").truncated == []
