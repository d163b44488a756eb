"""IFT engine: exact batch loop, exact sensitivities, fixed point, methods and safeguards."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from rig.control.discrete import fopdt_response
from rig.control.mude import IndependentMude, MudeDesign
from rig.tuning import ift
from rig.tuning.lti import PAPER_PLANTS, fopdt, independent_loop

H = 0.01


def _records(theta, plant, method, exc, noise=0.0, seed=0, lam=1.0, scale=None):
    rng = np.random.default_rng(seed)
    recs = {}
    pd = plant.discretise(H)
    for spec in ift.plan(method):
        r, s = ift.reference_for(spec, recs, exc, max_abs=scale)
        xi = noise * rng.standard_normal(len(r)) if noise else None
        y, u, d = independent_loop(*theta, lam, pd, r, xi)
        recs[spec.name] = ift.Record(r, y, u, d, scale=s)
    return recs


@pytest.mark.parametrize("name", ["example1", "example3"])
def test_batch_loop_equals_step_by_step_independent_mude(name):
    plant = PAPER_PLANTS[name]
    theta = (0.8, 1.2, 1.234)  # tau not a multiple of h
    n = 4000
    rng = np.random.default_rng(3)
    r = ift.excitation(1.0, n * H, H, period_s=15.0)
    xi = 0.05 * rng.standard_normal(n)
    ctrl = IndependentMude(MudeDesign(*theta, beta=0.5, Tm=1.0, lam=1.0, h=H))
    st = plant.stepper(H)
    ys, us, ds = np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(n):
        ys[i] = st.output() + xi[i]
        us[i] = ctrl.step(ys[i], r[i])
        ds[i] = ctrl.dhat
        st.update(us[i])
    y, u, d = independent_loop(*theta, 1.0, plant.discretise(H), r, xi)
    # example1's loop agrees to rounding. example3's A(z^-1) = (1 - p z^-1)^4, p = e^-0.01,
    # has A(1) ~ 1e-8 from O(1) coefficients: the transfer-function form itself loses ~8
    # digits at low frequency (the state-space stepper agrees with a cascade realisation to
    # 5e-16), and the slow closed-loop pole (|z| = 0.9987) accumulates that: ~7e-5 here,
    # far below the 0.05 noise. A structural difference would show at the 1e-2 level.
    tol = 1e-10 if name == "example1" else 2e-4
    assert np.max(np.abs(y - ys)) < tol
    assert np.max(np.abs(u - us)) < tol
    assert np.max(np.abs(d - ds)) < tol


def test_fopdt_plant_is_exact_zoh_like_rig_discrete():
    u = np.random.default_rng(0).standard_normal(2000)
    for tau in (1.0, 0.537, 2.333):
        y = fopdt(1.7, 1.3, tau).discretise(H).response(u)
        assert np.max(np.abs(y - fopdt_response(u, 1.7, 1.3, tau, H))) < 1e-12


def _cost(theta, plant_d, r, lam=1.0):
    y, _, d = independent_loop(*theta, lam, plant_d, r)
    e = y - fopdt_response(r, *theta, H)
    return (e @ e + d @ d) / (2 * len(r))


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_noise_free_gradient_is_the_exact_gradient_of_the_discrete_cost(name):
    # Gf is held fixed in the sensitivities (as in the paper): compare with finite
    # differences of J where the filter time constant stays at its nominal value
    plant = PAPER_PLANTS[name]
    pd = plant.discretise(H)
    exc = ift.excitation(1.0, 40.0, H, period_s=20.0)
    theta = np.array([0.85, 1.15, 1.123])
    recs = _records(theta, plant, "paper", exc)
    step = ift.ift_step(theta, recs, h=H, method="paper")

    def J(th):
        # controller with Tf = lam * tau0 fixed: lam scaled so lam * th[2] = theta[2]
        return _cost(th, pd, exc, lam=theta[2] / th[2])

    fd = np.zeros(3)
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-5 * theta[j]
        fd[j] = (J(theta + e) - J(theta - e)) / (2 * e[j])
    assert np.allclose(step.gradient, fd, rtol=1e-3, atol=1e-7 * np.max(np.abs(fd)))
    assert step.cost == pytest.approx(_cost(theta, pd, exc), rel=1e-12)


@pytest.mark.slow
def test_noise_free_fixed_point_is_the_true_theta():
    plant = PAPER_PLANTS["example1"]
    exc = ift.excitation(1.0, 100.0, H, period_s=30.0)
    for method in ift.METHODS:
        recs = _records((1.0, 1.0, 1.0), plant, method, exc)
        st = ift.ift_step((1.0, 1.0, 1.0), recs, h=H, method=method)
        assert np.max(np.abs(st.gradient)) < 1e-12
        assert np.max(np.abs(np.array(st.next_theta) - 1.0)) < 1e-9
    theta, prev = (0.8, 1.2, 1.2), None
    for i in range(1, 11):
        st = ift.ift_step(theta, _records(theta, plant, "best", exc), h=H, method="best",
                          iteration=i, previous=prev)
        prev, theta = st, st.next_theta
    assert np.linalg.norm(np.array(theta) - 1.0) < 0.005


def test_plans_and_references():
    assert [s.name for s in ift.plan("paper")] == ["e1", "e2", "e3"]
    assert [s.name for s in ift.plan("best")] == ["e1", "e1b"]
    assert [s.name for s in ift.plan("ift")] == ["e1", "e1b", "e2", "e3"]
    with pytest.raises(ift.IftError):
        ift.plan("fast")
    exc = ift.excitation(0.5, 10.0, H, period_s=4.0)
    assert len(exc) == 1000 and np.max(np.abs(exc)) == 0.5 and exc[0] == 0.5
    rec = ift.Record(exc, 3 * exc, exc / 2)
    r2, s2 = ift.reference_for(ift.plan("paper")[1], {"e1": rec}, exc, max_abs=1.0)
    assert s2 == pytest.approx(1 / 1.5) and np.max(np.abs(r2)) == pytest.approx(1.0)
    with pytest.raises(ift.IftError, match="needs the record of e1"):
        ift.reference_for(ift.plan("paper")[2], {}, exc)


def test_scaled_experiments_give_the_same_step():
    plant = PAPER_PLANTS["example1"]
    exc = ift.excitation(1.0, 60.0, H, period_s=20.0)
    a = ift.ift_step((0.8, 1.2, 1.2), _records((0.8, 1.2, 1.2), plant, "paper", exc), h=H,
                     method="paper")
    b = ift.ift_step((0.8, 1.2, 1.2), _records((0.8, 1.2, 1.2), plant, "paper", exc,
                                               scale=0.3), h=H, method="paper")
    assert np.allclose(a.next_theta, b.next_theta, rtol=1e-9)


def test_missing_experiment_is_a_clear_error():
    plant = PAPER_PLANTS["example1"]
    exc = ift.excitation(1.0, 20.0, H)
    recs = _records((0.8, 1.2, 1.2), plant, "paper", exc)
    with pytest.raises(ift.IftError, match="e1b"):
        ift.ift_step((0.8, 1.2, 1.2), recs, h=H, method="best")


def test_best_method_rejects_a_step_that_raised_the_cost_and_halves_it():
    plant = PAPER_PLANTS["example1"]
    exc = ift.excitation(1.0, 100.0, H, period_s=30.0)
    th0 = (0.8, 1.2, 1.2)
    s1 = ift.ift_step(th0, _records(th0, plant, "best", exc, 0.05, 1), h=H, method="best")
    # pretend the previous iteration had measured a far lower cost than the new theta gives
    fake = dataclasses.replace(s1, cost_unbiased=-1.0, cost_se=0.0)
    th1 = s1.next_theta
    s2 = ift.ift_step(th1, _records(th1, plant, "best", exc, 0.05, 2), h=H, method="best",
                      iteration=2, previous=fake)
    assert not s2.accepted and "rejected" in s2.reason
    expect = np.array(th0) + 0.5 * np.asarray(s1.base_step)
    assert np.allclose(s2.next_theta, expect)


def test_step_limit_and_positivity():
    plant = PAPER_PLANTS["example1"]
    exc = ift.excitation(1.0, 100.0, H, period_s=30.0)
    th0 = (0.5, 1.5, 1.5)
    st = ift.ift_step(th0, _records(th0, plant, "best", exc), h=H, method="best",
                      limits=ift.StepLimits(max_step=0.1))
    rel = np.abs(np.array(st.next_theta) - th0) / th0
    assert np.max(rel) == pytest.approx(0.1) and "limited" in st.reason
    v = ift.check_theta((1.0, -1.0, 1.0), (1, 1, 1), h=H)
    assert not v.ok and "T" in v.reason


def test_check_theta_stability_and_rs_margin():
    # a model with much too small k and T gives a high-gain loop: unstable on (1, 1, 1)
    v = ift.check_theta((0.1, 0.2, 0.3), (1.0, 1.0, 1.0), h=H)
    assert not v.ok and not v.stable and "unstable" in v.reason
    # tau = 0.3, lambda = 1 violates the robust-stability condition: reported, not enforced
    v = ift.check_theta((1.0, 1.3, 0.3), (1.0, 1.3, 0.3), h=H)
    assert v.ok and v.rs_margin < 0 and not v.rs_enforced and "reported only" in v.reason
    v = ift.check_theta((1.0, 1.3, 0.3), (1.0, 1.3, 0.3), h=H, min_rs_margin=0.0)
    assert not v.ok and "robust-stability margin" in v.reason
    v = ift.check_theta((1.0, 1.0, 1.0), (1, 1, 1), h=H, max_step=0.1,
                        theta_prev=(0.8, 1.0, 1.0))
    assert not v.ok and "exceeds the limit" in v.reason
    th, v = ift.safeguard((0.8, 1.0, 1.0), (1.0, 1.0, 1.0), (1, 1, 1), h=H, max_step=0.1)
    assert v.ok and "halved" in v.reason and th[0] == pytest.approx(0.85)
    assert math.isfinite(v.rs_margin)


# ---------------------------------------------------------------------------------------------
# best method on the coupled-tanks case: h = 0.1 s, k = 21.5 cm/V, rho ~ 0.01

H_RIG = 0.1
RIG_TRUE = (21.5, 103.0, 1.0)       # the simulated rig's small-signal model
RIG_START = (19.2, 88.2, 1.745)     # the paper's identified model


def _rig_excitation(theta, duration_s=600.0, fast_v=0.35, fast_period_s=6.0, slow_cm=2.0):
    """A fast square wave (edges a few tau apart: the delay) plus one slow period whose model
    level swing is slow_cm (the gain), both entered a quarter period in."""
    n = round(duration_s / H_RIG)

    def quarter(period):
        q = round(period / 4 / H_RIG)
        return ift.excitation(1.0, (n + q) * H_RIG, H_RIG, period_s=period)[q: q + n]

    slow = quarter(duration_s)
    peak = np.max(np.abs(fopdt_response(slow, *theta, H_RIG)))
    return fast_v * quarter(fast_period_s) + slow * slow_cm / peak


def _rig_records(theta, plant_d, rng, noise=0.05):
    exc = _rig_excitation(theta)
    recs = {}
    for spec in ift.plan("best"):
        y, u, d = independent_loop(*theta, 1.0, plant_d, exc, noise * rng.standard_normal(len(exc)))
        recs[spec.name] = ift.Record(exc, y, u, d)
    return recs


def test_closed_loop_prediction_equals_the_batch_loop():
    plant = fopdt(20.0, 95.0, 1.234)
    r = _rig_excitation(RIG_START, duration_s=200.0)
    y, u, d = ift.closed_loop(RIG_START, (20.0, 95.0, 1.234), r, h=H_RIG)
    y2, u2, d2 = independent_loop(*RIG_START, 1.0, plant.discretise(H_RIG), r)
    assert np.max(np.abs(y - y2)) < 1e-9 and np.max(np.abs(d - d2)) < 1e-9


def test_best_fit_noise_is_calibrated_at_the_true_theta():
    # at the true theta the fitted step is pure noise: step_snr averages about 1 and the
    # reported standard errors match the scatter of the fits
    pd = fopdt(*RIG_TRUE).discretise(H_RIG)
    rng = np.random.default_rng(7)
    steps = [ift.ift_step(RIG_TRUE, _rig_records(RIG_TRUE, pd, rng), h=H_RIG)
             for _ in range(12)]
    snr = np.mean([s.diagnostics["step_snr"] for s in steps])
    assert 0.4 < snr < 2.0, snr
    fits = np.array([s.diagnostics["theta_fit"] for s in steps])
    se = np.mean([s.diagnostics["fit_se"] for s in steps], axis=0)
    ratio = fits.std(axis=0) / se
    assert np.all((ratio > 0.4) & (ratio < 2.0)), ratio
    assert np.all(np.abs(fits.mean(axis=0) / RIG_TRUE - 1) < 0.02)


def test_previous_step_from_its_saved_dict_gives_the_same_next_theta():
    pd = fopdt(*RIG_TRUE).discretise(H_RIG)
    rng = np.random.default_rng(3)
    s1 = ift.ift_step(RIG_START, _rig_records(RIG_START, pd, rng), h=H_RIG)
    recs = _rig_records(s1.next_theta, pd, rng)
    a = ift.ift_step(s1.next_theta, recs, h=H_RIG, iteration=2, previous=s1)
    b = ift.ift_step(s1.next_theta, recs, h=H_RIG, iteration=2,
                     previous=json.loads(json.dumps(s1.as_dict())))
    assert a.next_theta == b.next_theta and a.converged_count == b.converged_count
    with pytest.raises(ift.IftError, match="not a saved IFT step"):
        ift.IftStep.from_dict({"theta": [1, 2, 3]})


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_best_converges_on_the_coupled_tanks_case_with_noise(seed):
    # the rig case: identified start, noise 0.05 cm, 600 s experiments; 10 iterations reach
    # the true small-signal model within 3 % per parameter (the measured-sensitivity scheme
    # "ift" stays about 10 % off in k, T and 75 % in tau here)
    pd = fopdt(*RIG_TRUE).discretise(H_RIG)
    rng = np.random.default_rng(seed)
    theta, prev = RIG_START, None
    for i in range(1, 11):
        st = ift.ift_step(theta, _rig_records(theta, pd, rng), h=H_RIG, iteration=i,
                          previous=prev)
        v = ift.check_theta(st.next_theta, theta, h=H_RIG, max_step=0.5, theta_prev=theta)
        assert v.ok, v.reason
        prev, theta = st, st.next_theta
    rel = np.abs(np.array(theta) / RIG_TRUE - 1)
    assert np.all(rel < 0.03), (theta, rel)
