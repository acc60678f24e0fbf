"""Fits of the paper's laws recover known parameters from synthetic data drawn from the law
itself, inside their reported 95 % intervals, and the intervals shrink with more data."""

import math

import numpy as np
import pytest

from gran_petsc.postprocess import fits as F

PAPER_EQ3 = {"rho_c": 0.5878, "Z_c": 5.372, "Z_0": 6.552, "theta": 0.5009}
PAPER_EQ5 = {"N_c": 8.144, "N_0": 0.2547, "epsilon": 1.723}


def _check(res, truth):
    assert res.ok, res.message
    for k, v in truth.items():
        lo, hi = res.ci(k)
        assert lo <= v <= hi, f"{res.law} {k}: truth {v} outside [{lo}, {hi}]"
        assert math.isfinite(res.stderr[k]) and res.stderr[k] > 0


def _shrinks(small, large, names):
    for k in names:
        assert large.half_width(k) < 0.6 * small.half_width(k), \
            f"{k}: CI {small.half_width(k)} -> {large.half_width(k)}"


def test_eq3_recovers_parameters_and_ci_shrinks():
    rng = np.random.default_rng(3)
    out = []
    for n in (25, 250):
        rho = np.linspace(0.59, 0.90, n)
        z = F.eq3(rho, *PAPER_EQ3.values()) + rng.normal(0.0, 0.03, n)
        res = F.fit_eq3(rho, z)
        _check(res, PAPER_EQ3)
        assert res.dof == n - 4
        out.append(res)
    _shrinks(*out, PAPER_EQ3)
    # the larger fit is tight: theta to +-0.05 of the truth
    assert abs(out[1]["theta"] - 0.5009) < 0.05


def test_eq3_with_rho_c_fixed_recovers_the_rest():
    """rho_c fixed (the measured jamming density): Zc, Z0, theta come back inside their
    intervals, tighter than with rho_c free on the same data; points below rho_c are left
    out."""
    rng = np.random.default_rng(10)
    rho = np.linspace(0.5878, 0.90, 60)
    z = F.eq3(rho, *PAPER_EQ3.values()) + rng.normal(0.0, 0.05, len(rho))
    rho_all, z_all = np.r_[0.57, 0.58, rho], np.r_[4.0, 4.1, z]   # below rho_c: ignored
    fixed = F.fit_eq3(rho_all, z_all, rho_c=PAPER_EQ3["rho_c"])
    free = F.fit_eq3(rho, z)
    rest = {k: v for k, v in PAPER_EQ3.items() if k != "rho_c"}
    _check(fixed, rest)
    assert fixed.names == ["Z_c", "Z_0", "theta"] and fixed.n == len(rho)
    assert fixed["rho_c"] == PAPER_EQ3["rho_c"] and fixed.fmt("rho_c").endswith("(fixed)")
    assert [r["status"] for r in fixed.rows()][-1] == "fixed"
    for k in rest:
        assert fixed.half_width(k) < free.half_width(k)
    assert not F.fit_eq3(rho[:3], z[:3], rho_c=0.5878).ok


def test_eq5_recovers_parameters_with_zc_fixed():
    rng = np.random.default_rng(5)
    out = []
    for n in (20, 200):
        z = np.linspace(5.6, 9.5, n)
        nb = F.eq5(z, *PAPER_EQ5.values(), 5.372) + rng.normal(0.0, 0.02, n)
        res = F.fit_eq5(z, nb, 5.372)
        _check(res, PAPER_EQ5)
        assert res.fixed["Z_c"] == 5.372
        out.append(res)
    _shrinks(*out, PAPER_EQ5)


def test_eq6_hertz_then_nonlocal_with_fixed_hertz_term():
    rng = np.random.default_rng(7)
    rho_c = 0.5878
    hz, nl = [], []
    for n in (20, 200):
        rho = np.linspace(0.60, 0.90, n)
        # additive noise: the least-squares fit (and its CI) assumes homoscedastic errors
        s_h = F.eq6(rho, rho_c, 1301.0, 1.491) + rng.normal(0, 0.5, n)
        r_h = F.fit_eq6_hertz(rho, s_h, rho_c)
        _check(r_h, {"K_H": 1301.0, "beta_H": 1.491})
        s_nl = F.eq6(rho, rho_c, 1301.0, 1.491, 3466.0, 2.254) + rng.normal(0, 0.5, n)
        r_nl = F.fit_eq6_nonlocal(rho, s_nl, rho_c, 1301.0, 1.491)
        _check(r_nl, {"K_NL": 3466.0, "beta_NL": 2.254})
        assert r_nl.fixed == {"rho_c": rho_c, "K_H": 1301.0, "beta_H": 1.491}
        hz.append(r_h)
        nl.append(r_nl)
    _shrinks(*hz, ["K_H", "beta_H"])
    _shrinks(*nl, ["K_NL", "beta_NL"])


def test_eq6_free_rho_c_diagnostic():
    rng = np.random.default_rng(11)
    rho = np.linspace(0.62, 0.85, 60)
    s = F.eq6(rho, 0.5878, 1301.0, 1.5) + rng.normal(0, 0.3, 60)
    res = F.fit_eq6_free(rho, s)
    _check(res, {"rho_c": 0.5878, "K_H": 1301.0, "beta_H": 1.5})


def test_eq7_values_match_the_paper_table():
    assert F.eq7_k_h(7000.0, 0.35) == pytest.approx(1269.6, abs=0.1)   # paper: 1269
    assert F.eq7_k_h(7000.0, 0.45) == pytest.approx(1397.0, abs=0.1)   # paper: 1397


def test_paper_curves_are_the_physics_md_laws():
    """The paper's Eq. 6 and Eq. 3 as postprocess draws and tabulates them (paper_curves.csv):
    Hertz runs the Hertz term, nonlocal runs both, punch or wall constants, the paper's rho_c."""
    from gran_petsc.postprocess import paper as P
    d35, d45 = 1.0 - 0.5878, 0.9 - 0.5916
    assert P.pressure_curve(0.35, "hertz", "p_top", 1.0) == pytest.approx(1301 * d35**1.491)
    assert P.pressure_curve(0.35, "hertz", "p_bottom", 1.0) == pytest.approx(1301 * d35**1.491)
    assert P.pressure_curve(0.35, "nonlocal", "p_wall", 1.0) == pytest.approx(
        1237 * d35**1.565 + 1372 * d35**2.066)
    assert P.pressure_curve(0.45, "auto", "p_top", 0.9) == pytest.approx(
        1454 * d45**1.498 + 8640 * d45**2.453)
    assert P.coordination_curve(0.35, 1.0) == pytest.approx(5.372 + 6.552 * d35**0.5009)
    assert np.isnan(P.pressure_curve(0.35, "hertz", "p_top", 0.58))   # below rho_c
    assert np.isnan(P.coordination_curve(0.2, 0.9))                    # a nu the paper lacks


def test_reductions_eq9_eq10():
    f0, lam = F.pp_reduction(1.44)
    assert f0 == pytest.approx(math.sqrt(0.44)) and lam == pytest.approx(0.7)
    assert F.pw_reduction(1.7) == (pytest.approx(0.7), 1.0)


@pytest.mark.parametrize("alpha,gamma,lam,f0,power", [
    (1.5, 0.7, 0.72, 0.7, 1.0), (2.0, 1.0, 1.5, 1.0, 1.0), (1.0, 0.4, 0.5, 0.0, 1.0),
    (1.8, 1.4, 1.1, 0.8, 3.0)])
def test_density_is_normalised(alpha, gamma, lam, f0, power):
    from scipy.integrate import quad

    tot = quad(lambda x: F.eq8_pdf(np.array([x]), alpha, gamma, lam, f0, power=power,
                                   upper=6.0)[0], 0.0, 30.0, limit=400, points=[f0, 1.0])[0]
    assert tot == pytest.approx(1.0, abs=2e-4)
    # samples from the same law have the law's mean
    x = F.eq8_sample(np.random.default_rng(0), 200000, alpha, gamma, lam, f0, power=power)
    mean = quad(lambda t: t * F.eq8_pdf(np.array([t]), alpha, gamma, lam, f0, power=power,
                                        upper=6.0)[0], 0.0, 30.0, limit=400)[0]
    assert x.mean() == pytest.approx(mean, rel=0.01)


def test_force_pp_fit_eq8_eq9():
    rng = np.random.default_rng(31)
    alpha, gamma = 1.6, 0.7
    f0, lam = F.pp_reduction(alpha)
    out = [F.fit_force_pp(F.eq8_sample(rng, n, alpha, gamma, lam, f0)) for n in (2000, 20000)]
    for r in out:
        _check(r, {"alpha": alpha, "gamma": gamma})
        assert r.n_samples in (2000, 20000)
    _shrinks(*out, ["alpha", "gamma"])


def test_force_pw_fit_eq8_eq10():
    rng = np.random.default_rng(22)
    alpha, lam = 1.8, 1.3
    f0, gamma = F.pw_reduction(alpha)
    out = [F.fit_force_pw(F.eq8_sample(rng, n, alpha, gamma, lam, f0)) for n in (1000, 10000)]
    for r in out:
        _check(r, {"alpha": alpha, "lambda": lam})
        assert r.fixed == {"gamma": 1.0}
    _shrinks(*out, ["alpha", "lambda"])


def test_general_eq8_fit():
    rng = np.random.default_rng(23)
    truth = {"alpha": 1.7, "gamma": 0.8, "lambda": 1.1, "f0": 0.5}
    out = [F.fit_eq8(F.eq8_sample(rng, n, *truth.values())) for n in (3000, 30000)]
    for r in out:
        _check(r, truth)
    _shrinks(*out, truth)


def test_radius_fit_eq11():
    rng = np.random.default_rng(24)
    truth = {"alpha": 2.0, "gamma": 1.5, "lambda": 1.2, "a0": 0.9}
    out = [F.fit_radius(F.eq8_sample(rng, n, 2.0, 1.5, 1.2, 0.9 ** 3, power=3.0))
           for n in (3000, 30000)]
    for r in out:
        _check(r, truth)
    _shrinks(*out, truth)


def test_too_few_points_is_reported_not_raised():
    r = F.fit_eq3([0.6, 0.61, 0.62], [6.0, 6.2, 6.3])
    assert not r.ok and r.message == F.NA_FEW and r.fmt("rho_c") == F.NA_FEW
    assert math.isnan(r.get("rho_c"))
    # a fixed rho_c (--rho-c start) is known even where Z-bar has too few points: Eq. 6
    # needs only it
    rf = F.fit_eq3([0.6, 0.61, 0.62], [6.0, 6.2, 6.3], rho_c=0.59)
    assert not rf.ok and rf.get("rho_c") == 0.59 and rf.fmt("rho_c") == "0.59 (fixed)"
    assert math.isnan(rf.get("Z_c"))
    assert not F.fit_eq5([6.0, 6.5], [9.0, 9.5], 5.0).ok
    assert not F.fit_eq6_hertz([0.6, 0.61], [1.0, 2.0], 0.58).ok
    assert not F.fit_eq6_hertz(np.linspace(0.6, 0.7, 10), np.ones(10), float("nan")).ok
    assert not F.fit_force_pp(np.ones(5)).ok
    assert not F.fit_radius(np.array([])).ok
    rows = r.rows(run="x")
    assert [row["status"] for row in rows] == [F.NA_FEW] * 4


def test_interval_coverage_is_close_to_95_percent():
    """Over 40 synthetic data sets the 95 % interval holds the truth in >= 34 (binomial
    expectation 38; P(< 34) ~ 1 % for a calibrated interval)."""
    rng = np.random.default_rng(99)
    alpha, gamma = 1.5, 0.75
    f0, lam = F.pp_reduction(alpha)
    rho = np.linspace(0.59, 0.9, 30)
    hits = {"alpha": 0, "gamma": 0, "theta": 0, "rho_c": 0}
    for _ in range(40):
        r = F.fit_force_pp(F.eq8_sample(rng, 1500, alpha, gamma, lam, f0))
        hits["alpha"] += r.contains("alpha", alpha)
        hits["gamma"] += r.contains("gamma", gamma)
        z = F.eq3(rho, *PAPER_EQ3.values()) + rng.normal(0.0, 0.03, len(rho))
        r3 = F.fit_eq3(rho, z)
        hits["theta"] += r3.contains("theta", PAPER_EQ3["theta"])
        hits["rho_c"] += r3.contains("rho_c", PAPER_EQ3["rho_c"])
    assert min(hits.values()) >= 34, hits


def test_log_axis_fit_lines_start_at_the_data():
    """fig5 (b): a series that holds rho_c itself (the jammed step) starts the fitted lines at
    half the smallest positive rho - rho_c, not at the 1e-6 floor decades left of the data."""
    from gran_petsc.postprocess.figures import _log_start
    rc = 0.6397
    rho = np.array([rc, rc + 0.0029, rc + 0.0058, 0.9])
    assert _log_start(rho, rc) == pytest.approx(0.5 * 0.0029)
    assert _log_start(np.array([rc - 0.01, np.nan, rc + 0.02]), rc) == pytest.approx(0.01)
    assert _log_start(np.array([rc - 0.01]), rc) == 1e-6
