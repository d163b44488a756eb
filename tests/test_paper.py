"""rig paper: the paper's examples reproduced in simulation, and beaten by the default method."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rig.cli.app import main
from rig.paper import examples as paper


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_example1_default_method_within_001_for_several_seeds(seed):
    # IFT ends by rig tune's stopping rule (rig.tuning.stopping), well before the paper's 10
    res, _ = paper.example1(seed=seed)
    assert res["distance"] < 0.01
    n = res["stop"]["iterations"]
    assert res["theta"][0] == [0.8, 1.2, 1.2] and len(res["theta"]) == n + 1
    assert 2 <= n < 10 and res["stop"]["reason"].startswith("converged"), res["stop"]
    # the standard errors it reports cover the distance from the truth (3 of them)
    err = np.abs(np.array(res["theta_final"]) - 1.0)
    assert np.all(err < 3 * np.array(res["stop"]["se"])), (err, res["stop"]["se"])


@pytest.mark.slow
def test_example1_iterations_forces_exactly_n():
    res, _ = paper.example1(seed=1, iterations=4)
    assert len(res["theta"]) == 5 and res["stop"]["iterations"] == 4
    assert "4 iteration(s) asked for" in res["stop"]["reason"]


def test_example1_noise_free_fixed_point():
    res, _ = paper.example1(noise_std=0.0)
    assert res["distance"] < 0.005


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 11, 12345])
def test_table1_default_method_every_case_within_001(seed):
    # with the stopping rule: every case still within 0.01 of the truth, in fewer
    # iterations than the paper's 10 (3-5 for these seeds)
    res, _ = paper.table1(seed=seed)
    assert len(res["cases"]) == 4
    for c in res["cases"]:
        assert 2 <= c["iterations"] < 10, c
        assert c["stop"]["reason"].startswith("converged"), c
        assert c["distance"] < 0.01, c


@pytest.mark.slow
def test_paper_method_is_biased_and_the_default_is_not():
    # the same seed and conditions: the paper's scheme stops further from the truth
    best, _ = paper.example1(seed=5)
    pap, _ = paper.example1(seed=5, method="paper")
    assert pap["distance"] > 2 * best["distance"]


@pytest.mark.slow
def test_example2_tuned_beats_original():
    res, _ = paper.example2(seed=4)
    o, t = res["original"], res["tuned"]
    assert t["iae_sp"] < o["iae_sp"] and t["iae_ld"] < o["iae_ld"]
    assert t["tv_u"] * 5 <= o["tv_u"]


@pytest.mark.slow
def test_example3_close_to_paper_and_best_nyquist_fit():
    res, _ = paper.example3(seed=6)
    rel = np.abs(np.array(res["theta_final"]) / np.array(paper.PAPER_EXAMPLE3) - 1)
    assert np.all(rel < 0.10), rel
    rms = res["nyquist_rms"]
    assert rms["ift"] < min(rms["amigo"], rms["simc"], rms["dro"])


def test_cli_json_keys_and_plots(tmp_path, capsys):
    out = tmp_path / "s"
    rc = main(["paper", "example1", "--json", "--out", str(out), "--iterations", "3",
               "--method", "paper"])
    assert rc == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    for key in ("theta", "theta_final", "distance", "beta", "rho", "method"):
        assert key in res
    assert res["method"] == "paper" and len(res["theta"]) == 4
    assert "iteration  3" in cap.err  # progress on stderr
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["fig10_11_outputs.png", "fig12_dhat.png", "fig13_convergence.png"]
    assert all((out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert json.loads((out / "result.json").read_text())["distance"] == res["distance"]


@pytest.mark.parametrize("name,keys", [
    ("table1", ("cases",)),
    ("example2", ("theta_final", "original", "tuned")),
    ("example3", ("theta_final", "nyquist_rms")),
])
@pytest.mark.slow
def test_cli_other_examples_json(tmp_path, capsys, name, keys):
    rc = main(["paper", name, "--json", "--out", str(tmp_path / name), "--iterations", "2",
               "--initial", "0.9,1.1,1.1"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    for k in keys:
        assert k in res
    if name == "table1":
        assert len(res["cases"]) == 1 and res["cases"][0]["initial"] == [0.9, 1.1, 1.1]
        assert set(res["cases"][0]) >= {"initial", "final", "distance", "iterations"}
    if name == "example2":
        assert set(res["tuned"]) >= {"iae_sp", "iae_ld", "tv_u", "overshoot"}
    if name == "example3":
        assert set(res["nyquist_rms"]) >= {"ift", "amigo", "simc", "dro"}
    assert list((tmp_path / name).glob("*.png"))


def test_cli_bad_iterations_is_one_line_exit_2(tmp_path, capsys):
    assert main(["paper", "example1", "--iterations", "0", "--out", str(tmp_path / "x")]) == 2
    assert "iterations" in capsys.readouterr().err
