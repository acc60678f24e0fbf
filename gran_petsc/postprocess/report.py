"""Analysis of one or several runs and the written report (CSV tables, PNG figures, summary.md).

``analyze_run`` streams the steps of a run once (one step in memory at a time) and keeps only
per-step scalars plus the full contact sets of the few chosen densities.  ``postprocess``
analyses every run, fits the laws (pressures of nonlocal runs use the Hertz run's K_H, beta_H),
and writes the output directory.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gran_petsc.postprocess import fits as F
from gran_petsc.postprocess import statistics as S
from gran_petsc.postprocess.paper import (PAPER_FORCES, coordination_curve, paper_values,
                                          pressure_curve)
from gran_petsc.postprocess.reader import PostprocessError, Run, describe, open_run
from gran_petsc.scene import SCHEMA

OUTPUT_DEFAULTS = {key: default for key, _, default, _ in SCHEMA["output"]}

EPS_LIST = (1e-3, 5e-4, 1e-4, 5e-5)       # 0.1, 0.05, 0.01, 0.005 % (paper Fig. 4a)
GAP_LIST = (1.0, 2.0, 3.0, 4.0)           # in mean radii (paper Fig. 4b)
PRESSURES = ("p_top", "p_bottom", "p_wall")


@dataclass
class Options:
    eps_tol: float = 5e-5            # fraction (0.005 % = 5e-5)
    gap: float = 4.0                 # bulk gap, in mean radii (used if gap_mm is None)
    gap_mm: float | None = None      # bulk gap in mm (overrides gap)
    rho: list | None = None          # densities of the per-rho plots (default: 4, spread)
    neighbor_cutoff: float = S.DEFAULT_NEIGHBOR_CUTOFF
    n_rho: int = 4
    series_steps: int = 64           # N-bar and force-law fits on at most this many steps
    dpi: int = 120
    figures: bool = True
    quiet: bool = True
    rho_c: object = "fit"            # Eq. 3's rho_c: "fit" (free), "start" (first step), float

    def gap_of(self, run: Run) -> float:
        return self.gap_mm if self.gap_mm is not None else self.gap * run.mean_radius

    def gap_text(self):
        return f"{self.gap_mm:g} mm" if self.gap_mm is not None else f"{self.gap:g}R"


@dataclass
class Chosen:
    """Data kept at one chosen density."""

    step: int
    rho: float
    z_bulk: np.ndarray = None
    nbar_geo: float = float("nan")
    fbar_pp: np.ndarray = None
    fbar_pw: np.ndarray = None
    abar_pp: np.ndarray = None
    abar_pw: np.ndarray = None
    fit_pp: F.FitResult = None
    fit_pw: F.FitResult = None
    fit_a_pp: F.FitResult = None
    fit_a_pw: F.FitResult = None
    wall_edges: np.ndarray = None
    wall_z: np.ndarray = None
    wall_ztot: np.ndarray = None
    wall_count: np.ndarray = None


@dataclass
class RunAnalysis:
    run: Run
    options: Options
    per_step: dict = field(default_factory=dict)   # name -> np.array over stored steps
    eps_list: tuple = EPS_LIST
    gap_list: tuple = GAP_LIST
    sens_eps: np.ndarray = None                    # (steps, eps) at the chosen gap
    sens_gap: np.ndarray = None                    # (steps, gaps) at the chosen eps
    chosen: list = field(default_factory=list)
    eq3: F.FitResult = None
    eq5_geo: F.FitResult = None
    eq5_mom: F.FitResult = None
    eq6: dict = field(default_factory=dict)        # pressure -> FitResult (Hertz or nonlocal)
    eq6_ref: str = ""
    eq6_free: dict = field(default_factory=dict)   # pressure -> diagnostic fit, rho_c free
    gr_min: float = float("nan")
    seconds: float = 0.0
    z_source: str = "results.h5"

    @property
    def label(self):
        return self.run.label

    @property
    def title(self):
        return describe(self.run)


# ---------------------------------------------------------------------------------------------
# choosing densities


def choose_steps(keys, rhos, wanted=None, n=4):
    """Step numbers for the per-rho plots: nearest stored steps to ``wanted`` densities, or
    ``n`` steps evenly spread in rho from the first to the last stored step."""
    keys = list(keys)
    rhos = np.asarray(rhos, float)
    ok = np.isfinite(rhos)
    keys = [k for k, o in zip(keys, ok) if o]
    rhos = rhos[ok]
    if not keys:
        return []
    if wanted is None:
        targets = np.linspace(rhos.min(), rhos.max(), n)
    else:
        targets = np.asarray(wanted, float)
    out = []
    for t in targets:
        k = keys[int(np.argmin(np.abs(rhos - t)))]
        if k not in out:
            out.append(k)
    return sorted(out, key=lambda k: rhos[keys.index(k)])


# ---------------------------------------------------------------------------------------------
# one run


def _fit_triplet(res, names):
    out = {}
    for nm in names:
        out[nm] = res.get(nm)
        lo, hi = res.ci(nm) if res.ok else (float("nan"), float("nan"))
        out[nm + "_lo"], out[nm + "_hi"] = lo, hi
    return out


def analyze_run(run: Run, opt: Options, chosen_steps=None) -> RunAnalysis:
    """Stream the run's steps once; returns per-step series, chosen-rho data and fits of
    Eqs. 3 and 5 (Eq. 6 needs the other runs: see :func:`fit_pressures`)."""
    t0 = time.perf_counter()
    an = RunAnalysis(run=run, options=opt)
    eps = float(opt.eps_tol)
    gap = opt.gap_of(run)
    rbar = run.mean_radius
    eps_list = tuple(sorted(set(EPS_LIST) | {eps}, reverse=True))
    gap_list = tuple(sorted(set(g * rbar for g in GAP_LIST) | {gap}))
    an.eps_list, an.gap_list = eps_list, gap_list
    ie, ig = eps_list.index(eps), gap_list.index(gap)
    if chosen_steps is None:
        chosen_steps = choose_steps(run.step_keys, run.step_rhos(), opt.rho, opt.n_rho)
    chosen_set = set(chosen_steps)
    keys = run.step_keys
    if opt.series_steps and len(keys) > opt.series_steps:
        pick = np.unique(np.round(np.linspace(0, len(keys) - 1, opt.series_steps)).astype(int))
        series_set = {keys[k] for k in pick} | chosen_set
        run.notes.append(f"N-bar and the per-step force-law fits use {len(series_set)} of the "
                         f"{len(keys)} stored steps (evenly spread; Options.series_steps)")
    else:
        series_set = set(keys)
    die_w = next((w for w, wl in enumerate(run.walls) if wl.kind == "cylinder"), None)
    rows = []
    sens = []
    first = True
    for st in run.iter_steps():
        rec = {"step": st.step, "rho": st.rho}
        n = len(st.x)
        R = run.radius if run.radius is not None and len(run.radius) == n else np.full(n, rbar)
        dist = S.wall_distances(st.x, run.walls, st.wall_point)
        bulk = S.bulk_mask(dist, gap)
        rec["n_bulk"] = int(bulk.sum())
        if st.rattler is not None:
            rec["rattler_fraction"] = float(np.mean(st.rattler > 0))
            rec["rattler_fraction_bulk"] = (float(np.mean(st.rattler[bulk] > 0))
                                            if bulk.any() else float("nan"))
        if first:
            c, g = S.pair_distance_histogram(st.x, R)
            an.gr_min = S.gr_first_minimum(c, g)
            first = False
        in_series = st.step in series_set
        if in_series:
            nb_geo = S.neighbor_counts(st.x, R, bulk, opt.neighbor_cutoff)
            rec["nbar_geo"] = float(nb_geo.mean()) if len(nb_geo) else float("nan")
        con = st.contacts
        if con is None:
            rows.append(rec)
            sens.append(np.full((len(eps_list), len(gap_list)), np.nan))
            continue
        i, j = con["i"].astype(np.int64), con["j"].astype(np.int64)
        strain = S.contact_strain(i, j, con["overlap"], con["gamma_nl"], R)
        active = strain > eps
        pp, pw = j >= 0, j < 0
        grid = S.coordination_grid(i, j, strain, n, dist, eps_list, gap_list)
        sens.append(grid)
        z = S.particle_coordination(i, j, n, active)
        zb = z[bulk]
        rec["z_mean"] = grid[ie, ig]
        rec["z_var"] = float(zb.var()) if len(zb) else float("nan")
        rec["z_mean_all"] = float(z.mean()) if n else float("nan")
        # counted on the geometric overlap alone (gamma_NL left out; = z_mean for Hertz):
        # how much of a nonlocal/Hertz difference in Z is the counting convention
        geo = S.contact_strain(i, j, con["overlap"], np.zeros(len(i)), R) > eps
        rec["z_mean_geometric"] = S.mean_coordination(S.particle_coordination(i, j, n, geo),
                                                      bulk)
        nbm, pm, _ = S.binomial_from_moments(zb)
        rec["nbar_moments"], rec["p_moments"] = nbm, pm
        rec["n_pp"] = int((pp & active).sum())
        rec["n_pw"] = int((pw & active).sum())
        jj = np.where(pp, j, 0)
        sel_pp = pp & active & (bulk[i] | np.where(pp, bulk[jj], False))
        sel_pw = pw & active
        rec["n_pp_bulk"] = int(sel_pp.sum())
        # fabric of bulk pp contacts
        if "normal" in con:
            nrm = con["normal"][sel_pp]
            fab_m = S.fabric_tensor(nrm)
            fab_f = S.fabric_tensor(nrm, con["force"][sel_pp])
            for tag, a in (("fabric", fab_m), ("force_fabric", fab_f)):
                ev, an_ = S.fabric_summary(a)
                rec[f"{tag}_e1"], rec[f"{tag}_e2"], rec[f"{tag}_e3"] = ev
                rec[f"{tag}_zz"] = float(a[2, 2])
                rec[f"{tag}_anisotropy"] = an_
        # force densities (normalised by the mean of each selected set)
        fpp = S.normalize_by_mean(con["force"][sel_pp])
        fpw = S.normalize_by_mean(con["force"][sel_pw])
        if in_series:
            res_pp, res_pw = F.fit_force_pp(fpp), F.fit_force_pw(fpw)
            rec.update({"pp_" + k: v for k, v in _fit_triplet(res_pp, ["alpha",
                                                                       "gamma"]).items()})
            rec.update({"pw_" + k: v for k, v in _fit_triplet(res_pw, ["alpha",
                                                                       "lambda"]).items()})
        if st.step in chosen_set:
            ch = Chosen(step=st.step, rho=st.rho, z_bulk=zb, nbar_geo=rec.get("nbar_geo", np.nan),
                        fbar_pp=fpp, fbar_pw=fpw, fit_pp=res_pp, fit_pw=res_pw)
            if "radius" in con:
                ch.abar_pp = S.normalize_by_mean(con["radius"][sel_pp])
                ch.abar_pw = S.normalize_by_mean(con["radius"][sel_pw])
                ch.fit_a_pp = F.fit_radius(ch.abar_pp)
                ch.fit_a_pw = F.fit_radius(ch.abar_pw)
            if die_w is not None:
                planes = [w for w, wl in enumerate(run.walls) if w != die_w]
                away = np.all(dist[planes] > gap, axis=0) if planes else np.ones(n, bool)
                edges = np.arange(0.0, run.walls[die_w].radius + 0.5 * rbar, 0.5 * rbar)
                ztot = z + S.wall_coordination(i, j, n, active)
                ch.wall_edges = edges
                ch.wall_z, ch.wall_count = S.profile(dist[die_w][away], z[away], edges)
                ch.wall_ztot, _ = S.profile(dist[die_w][away], ztot[away], edges)
            an.chosen.append(ch)
        rows.append(rec)
    names = []
    for r in rows:
        for k in r:
            if k not in names:
                names.append(k)
    an.per_step = {k: np.array([r.get(k, np.nan) for r in rows], float) for k in names}
    if sens:
        arr = np.array(sens)
        an.sens_eps, an.sens_gap = arr[:, :, ig], arr[:, ie, :]
    zs = an.per_step.get("z_mean")
    stored = zs is not None and bool(np.any(np.isfinite(zs)))
    sm = run.summary
    have = {int(k) for k in an.per_step.get("step", [])}
    steps = [int(k) if math.isfinite(k) else None for k in sm.get("step", [])]  # None: damaged
    missing = [k for k in steps if k is not None and k not in have]
    if not stored or (missing and _summary_counts_z_alike(run, opt)):
        # summary.csv's z_mean stands in for the steps results.h5 lacks (it holds no
        # contacts, or only every k-th step, or the run was remade from a checkpoint); the
        # per-step series become the summary rows, h5-based columns mapped by step
        old = an.per_step
        pos = {int(k): q for q, k in enumerate(old.get("step", []))}
        row = np.array([pos.get(k, -1) for k in steps], int)   # each summary row's h5 row

        def by_step(a):   # rows of a (per stored step) at the summary's steps, nan elsewhere
            a = np.asarray(a, float)
            return np.where((row >= 0).reshape((-1,) + (1,) * (a.ndim - 1)),
                            a[np.maximum(row, 0)] if len(a) else np.nan, np.nan)

        new = {"step": sm["step"], "rho": sm["rho"]}
        for name, col in old.items():
            if name not in new:
                new[name] = by_step(col)
        if stored:
            h5_z = new["z_mean"]
            new["z_mean"] = np.where(np.isfinite(h5_z), h5_z, sm["z_mean"])
            if an.sens_eps is not None:
                an.sens_eps, an.sens_gap = by_step(an.sens_eps), by_step(an.sens_gap)
            an.z_source = (f"results.h5 ({len(pos)} steps) and summary.csv (the "
                           f"{len(missing)} steps not stored; the same eps_tol and Gap)")
        else:
            new["z_mean"] = sm["z_mean"]
            an.sens_eps = an.sens_gap = None
            an.z_source = "summary.csv (no contact data in results.h5)"
            run.notes.append("Z-bar taken from summary.csv: results.h5 holds no contacts")
        an.per_step = new
    ps = an.per_step
    an.eq3 = F.fit_eq3(ps["rho"], ps["z_mean"], rho_c=_fixed_rho_c(run, opt))
    zc = an.eq3.get("Z_c")
    an.eq5_geo = F.fit_eq5(ps.get("z_mean", []), ps.get("nbar_geo", np.full(len(ps["rho"]),
                                                                            np.nan)), zc)
    an.eq5_mom = F.fit_eq5(ps.get("z_mean", []), ps.get("nbar_moments",
                                                        np.full(len(ps["rho"]), np.nan)), zc)
    an.seconds = time.perf_counter() - t0
    return an


def _summary_counts_z_alike(run: Run, opt: Options):
    """Whether summary.csv's z_mean counts Z as this analysis does (the run's eps_tol and
    Gap, scene [output], equal to the options'): only then may its rows stand in for steps
    results.h5 does not store."""
    out = run.scene.get("output", {}) if isinstance(run.scene, dict) else {}
    try:
        eps = float(out.get("eps_tol", OUTPUT_DEFAULTS["eps_tol"]))
        gap = float(out.get("gap", OUTPUT_DEFAULTS["gap"]))
    except (TypeError, ValueError):
        return False
    return (math.isclose(eps, opt.eps_tol, rel_tol=1e-12)
            and math.isclose(gap * run.mean_radius, opt.gap_of(run), rel_tol=1e-9))


def _fixed_rho_c(run: Run, opt: Options):
    """None (Eq. 3 fits rho_c), the run's first-step density (--rho-c start: for a bed the
    punch jammed, the measured jamming density), or the given value."""
    if opt.rho_c == "fit":
        return None
    if opt.rho_c == "start":
        s = run.summary
        return float(s["rho"][int(np.argmin(s["step"]))]) if len(s["step"]) else float("nan")
    return float(opt.rho_c)


def _rho_c_source(opt: Options):
    return {"fit": "from Eq. 3", "start": "fixed: the run's first step (--rho-c start)"}.get(
        opt.rho_c, "fixed by --rho-c")


# ---------------------------------------------------------------------------------------------
# pressures (Eq. 6)


def _pressure_data(run: Run, col):
    s = run.summary
    return s["rho"], s[col]


def hertz_reference(an: RunAnalysis, analyses):
    """The Hertz run whose K_H, beta_H a nonlocal run uses: same E, nu if any, else the
    first Hertz run; None if there is none."""
    hz = [a for a in analyses if a.run.model == "hertz" and a is not an]
    same = [a for a in hz if math.isclose(a.run.E0, an.run.E0, rel_tol=1e-9)
            and math.isclose(a.run.nu0, an.run.nu0, rel_tol=1e-9)]
    return (same or hz or [None])[0]


def hertz_scale(an: RunAnalysis, ref: RunAnalysis):
    """Factor from the Hertz reference's K_H to this run's: Hertz forces are E/(1 - nu^2)
    times a function of the positions alone (walls rigid, one material), so the same bed
    takes the same Hertz equilibria at any E, nu and every pressure scales by E* (Eq. 7's
    K_H; tests/test_die.py checks it on the solver).  beta_H does not change."""
    return F.eq7_k_h(an.run.E0, an.run.nu0) / F.eq7_k_h(ref.run.E0, ref.run.nu0)


def fit_pressures(analyses):
    """Eq. 6 for every run: Hertz runs fit K_H, beta_H; nonlocal (and auto) runs fit K_NL,
    beta_NL with K_H, beta_H of their Hertz reference, K_H scaled by E/(1 - nu^2) when the
    reference has another E or nu (Eq. 7 values when no Hertz run was given).  rho_c always
    comes from the run's own Eq. 3 fit."""
    for an in analyses:
        if an.run.model == "hertz":
            rc = an.eq3.get("rho_c")
            for col in PRESSURES:
                rho, p = _pressure_data(an.run, col)
                an.eq6[col] = F.fit_eq6_hertz(rho, p, rc)
                an.eq6_free[col] = F.fit_eq6_free(rho, p)
    for an in analyses:
        if an.run.model == "hertz":
            continue
        rc = an.eq3.get("rho_c")
        ref = hertz_reference(an, analyses)
        for col in PRESSURES:
            rho, p = _pressure_data(an.run, col)
            if ref is not None and ref.eq6.get(col) is not None and ref.eq6[col].ok:
                scale = hertz_scale(an, ref)
                kh, bh = scale * ref.eq6[col]["K_H"], ref.eq6[col]["beta_H"]
                an.eq6_ref = f"K_H, beta_H from Hertz run {ref.label}"
                if not math.isclose(scale, 1.0, rel_tol=1e-12):
                    an.eq6_ref += (f", K_H x {scale:.4f} for its E, nu (E/(1 - nu^2) "
                                   f"{an.run.E0:g}/(1 - {an.run.nu0:g}^2) against "
                                   f"{ref.run.E0:g}/(1 - {ref.run.nu0:g}^2))")
            else:
                kh, bh = F.eq7_k_h(an.run.E0, an.run.nu0), 1.5
                an.eq6_ref = ("no usable Hertz run given: K_H, beta_H from Eq. 7 "
                              "(E/(2 pi (1-nu^2)), 3/2)")
            an.eq6[col] = F.fit_eq6_nonlocal(rho, p, rc, kh, bh)


# ---------------------------------------------------------------------------------------------
# next to the paper's curves


def paper_curve_rows(analyses):
    """Per summary row of each run whose nu the paper has: the measured pressures next to
    the paper's Eq. 6 at the same rho (and their ratio), and the bulk Z at stored steps next
    to the paper's Eq. 3 (Hertz runs; the paper fits Eq. 3 to Hertz only)."""
    rows = []
    for an in analyses:
        if paper_values(an.run.nu0) is None:
            continue
        s = an.run.summary
        rho = np.asarray(s["rho"], float)
        ps = an.per_step
        z_at = dict(zip(np.asarray(ps.get("step", []), int).tolist(),
                        np.asarray(ps.get("z_mean", []), float).tolist()))
        curves = {c: pressure_curve(an.run.nu0, an.run.model, c, rho) for c in PRESSURES}
        zc = coordination_curve(an.run.nu0, rho) if an.run.model == "hertz" else \
            np.full(rho.shape, np.nan)
        for k in range(len(rho)):
            if not (math.isfinite(s["step"][k]) and math.isfinite(rho[k])):
                continue           # a damaged summary row: nothing to set beside the paper
            step = int(s["step"][k])
            r = {"run": an.label, "model": an.run.model, "nu": an.run.nu0, "step": step,
                 "rho": rho[k]}
            for c in PRESSURES:
                meas, pap = float(s[c][k]), float(curves[c][k])
                r[c], r[f"{c}_paper"] = meas, pap
                r[f"{c}_ratio"] = meas / pap if pap > 0 else float("nan")
            r["z_bulk"] = z_at.get(step, float("nan"))
            r["z_paper"] = zc[k]
            rows.append(r)
    return rows


def _paper_curve_table(an, rows):
    """A few rows of paper_curves.csv for summary.md: near rho 0.70, 0.80, 0.90 and the last."""
    mine = [r for r in rows if r["run"] == an.label and math.isfinite(r["p_top_paper"])]
    if not mine:
        return None
    rho = np.array([r["rho"] for r in mine])
    pick = sorted({int(np.argmin(np.abs(rho - t))) for t in (0.70, 0.80, 0.90)
                   if rho.min() - 0.02 <= t <= rho.max()} | {len(mine) - 1})
    out = []
    for i in pick:
        r = mine[i]
        out.append([f"{r['rho']:.4f}", _p(r["p_top"]), _p(r["p_top_paper"]),
                    f"{r['p_top_ratio']:.3f}", _p(r["p_wall"]), _p(r["p_wall_paper"]),
                    f"{r['p_wall_ratio']:.3f}"])
    return _md_table(["ρ", "p_top (MPa)", "paper", "ratio", "p_wall (MPa)", "paper", "ratio"],
                     out)


# ---------------------------------------------------------------------------------------------
# tables


def _write_csv(path: Path, rows, columns=None):
    if columns is None:
        columns = []
        for r in rows:
            for k in r:
                if k not in columns:
                    columns.append(k)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _cell(r.get(k, "")) for k in columns})
    return path


def _cell(v):
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(v) else f"{float(v):.10g}"
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def _pct(e):
    return f"{100 * e:g} %"


def write_tables(analyses, out: Path, curve_rows):
    files = {}
    rows = []
    for an in analyses:
        ps = an.per_step
        for k in range(len(ps["rho"])):
            rows.append({"run": an.label, **{c: ps[c][k] for c in ps}})
    files["per_step"] = _write_csv(out / "per_step.csv", rows)
    # fits of Eq. 3 and 5
    rows = []
    for an in analyses:
        pv = paper_values(an.run.nu0) if an.run.model == "hertz" else None
        for res, law, nb in ((an.eq3, "Eq. 3", ""), (an.eq5_geo, "Eq. 5", "geometric"),
                             (an.eq5_mom, "Eq. 5", "moments (Eq. 4)")):
            for r in res.rows(run=an.label, model=an.run.model, nu=an.run.nu0,
                              neighbors=nb):
                r["paper"] = (pv or {}).get(law, {}).get(r["parameter"], "")
                rows.append(r)
    cols = ["run", "model", "nu", "law", "neighbors", "parameter", "value", "stderr",
            "ci95_low", "ci95_high", "n", "dof", "status", "paper"]
    files["fit_coordination"] = _write_csv(out / "fit_coordination.csv", rows, cols)
    # Eq. 6 / 7
    rows = []
    for an in analyses:
        pv = paper_values(an.run.nu0)
        for col, res in an.eq6.items():
            kind = "wall" if col == "p_wall" else "punch"
            k7 = F.eq7_k_h(an.run.E0, an.run.nu0)
            for r in res.rows(run=an.label, model=an.run.model, nu=an.run.nu0, pressure=col):
                r["eq7_K_H"] = k7 if r["parameter"] == "K_H" and kind == "punch" else (
                    1.5 if r["parameter"] == "beta_H" and kind == "punch" else "")
                r["paper"] = (pv or {}).get(kind, {}).get(r["parameter"], "")
                rows.append(r)
        for col, res in an.eq6_free.items():
            rows += res.rows(run=an.label, model=an.run.model, nu=an.run.nu0, pressure=col)
    cols = ["run", "model", "nu", "pressure", "law", "parameter", "value", "stderr",
            "ci95_low", "ci95_high", "n", "dof", "status", "eq7_K_H", "paper"]
    files["fit_pressure"] = _write_csv(out / "fit_pressure.csv", rows, cols)
    cols = ["run", "model", "nu", "step", "rho"] + [f"{c}{x}" for c in PRESSURES
                                                    for x in ("", "_paper", "_ratio")] \
        + ["z_bulk", "z_paper"]
    files["paper_curves"] = _write_csv(out / "paper_curves.csv", curve_rows, cols)
    # force and radius fits at chosen rho
    rows, rrows = [], []
    for an in analyses:
        for ch in an.chosen:
            for kind, res in (("PP", ch.fit_pp), ("PW", ch.fit_pw)):
                rows += res.rows(run=an.label, step=ch.step, rho=ch.rho, contacts=kind,
                                 n_contacts=len(ch.fbar_pp if kind == "PP" else ch.fbar_pw))
            for kind, res, a in (("PP", ch.fit_a_pp, ch.abar_pp), ("PW", ch.fit_a_pw,
                                                                    ch.abar_pw)):
                if res is not None:
                    rrows += res.rows(run=an.label, step=ch.step, rho=ch.rho, contacts=kind,
                                      n_contacts=len(a))
    cols = ["run", "step", "rho", "contacts", "n_contacts", "law", "parameter", "value",
            "stderr", "ci95_low", "ci95_high", "n", "dof", "status"]
    files["fit_forces"] = _write_csv(out / "fit_forces.csv", rows, cols)
    files["fit_radii"] = _write_csv(out / "fit_radii.csv", rrows, cols)
    # local Z distribution vs binomial
    rows = []
    for an in analyses:
        for ch in an.chosen:
            zb = ch.z_bulk
            if zb is None or len(zb) == 0:
                continue
            nbar, p, nn = S.binomial_from_moments(zb)
            kmax = max(int(zb.max()), nn) + 1
            ks = np.arange(kmax + 1)
            emp = np.bincount(zb.astype(int), minlength=kmax + 1) / len(zb)
            pmf = S.binomial_pmf(nn, p, ks)
            for k in ks:
                rows.append({"run": an.label, "step": ch.step, "rho": ch.rho, "Z": int(k),
                             "P_empirical": emp[k], "P_binomial_eq4": pmf[k],
                             "N_ceil": nn, "p": p})
    files["z_distribution"] = _write_csv(out / "z_distribution.csv", rows)
    # sensitivity
    rows = []
    for an in analyses:
        if an.sens_eps is None:
            continue
        ps = an.per_step
        for k in range(len(ps["rho"])):
            if not np.any(np.isfinite(an.sens_eps[k])):     # a step results.h5 lacks
                continue
            r = {"run": an.label, "step": ps["step"][k], "rho": ps["rho"][k]}
            for a, e in enumerate(an.eps_list):
                r[f"Z_eps_{_pct(e).replace(' ', '')}"] = an.sens_eps[k, a]
            for b, g in enumerate(an.gap_list):
                r[f"Z_gap_{g / an.run.mean_radius:g}R"] = an.sens_gap[k, b]
            rows.append(r)
    files["sensitivity"] = _write_csv(out / "sensitivity.csv", rows)
    # Z vs distance from the die wall
    rows = []
    for an in analyses:
        for ch in an.chosen:
            if ch.wall_edges is None:
                continue
            for b in range(len(ch.wall_edges) - 1):
                rows.append({"run": an.label, "step": ch.step, "rho": ch.rho,
                             "dist_lo": ch.wall_edges[b], "dist_hi": ch.wall_edges[b + 1],
                             "dist_over_R": 0.5 * (ch.wall_edges[b] + ch.wall_edges[b + 1])
                             / an.run.mean_radius,
                             "n_particles": int(ch.wall_count[b]), "Z_pp": ch.wall_z[b],
                             "Z_with_walls": ch.wall_ztot[b]})
    files["z_vs_wall_distance"] = _write_csv(out / "z_vs_wall_distance.csv", rows)
    return files


# ---------------------------------------------------------------------------------------------
# markdown


def _md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def _p(v, digits=4):
    if v is None or v == "" or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}g}" if isinstance(v, (int, float, np.floating)) else str(v)


def write_markdown(analyses, out: Path, figures, tables, opt: Options, seconds, curve_rows):
    L = []
    L.append("# gran-petsc postprocess\n")
    L.append(f"Analysis of {len(analyses)} run(s); eps_tol = {_pct(opt.eps_tol)}, "
             f"Gap = {opt.gap_text()}, nearest-neighbour cut-off = "
             f"{opt.neighbor_cutoff:g} (R_i+R_j). Confidence intervals are 95 % "
             "(fit covariance, t-distribution with n - n_params degrees of freedom); "
             "'n/a (too few points)' marks a fit with no degree of freedom left. "
             f"Total time {seconds:.1f} s.\n")
    rows = []
    for an in analyses:
        r = an.run
        ps = an.per_step
        rr = ps["rho"][np.isfinite(ps["rho"])]
        rows.append([an.label, str(r.path), r.model, _p(r.E0), _p(r.nu0), r.n,
                     len(r.step_keys), f"{rr.min():.4f}–{rr.max():.4f}" if len(rr) else "—",
                     f"{an.seconds:.1f} s"])
    L.append(_md_table(["run", "directory", "model", "E (MPa)", "ν", "N", "stored steps",
                        "ρ range", "analysis"], rows) + "\n")

    # 1. coordination
    L.append("## 1. Mechanical coordination number (paper Fig. 3)\n")
    L.append("Z counts particle–particle contacts with (γ + γ_NL)_+/(R_i+R_j) > eps_tol; "
             "Z̄ is the mean over bulk particles (centre farther than Gap from every wall "
             "surface), rattlers included. Fit of Eq. 3, Z̄ − Z̄c = Z̄0 (ρ − ρc)^θ, "
             + ("all four parameters free (ρc in [0.5, smallest ρ of the run)"
                if opt.rho_c == "fit" else
                "ρc fixed (" + _rho_c_source(opt).removeprefix("fixed: ")
                + "), Z̄c, Z̄0, θ fitted to the steps with ρ ≥ ρc")
             + "; a parameter that ends on its bound is marked 'at bound': ill-determined "
             "by the data).\n")
    for an in analyses:
        pv = (paper_values(an.run.nu0) or {}) if an.run.model == "hertz" else {}
        L.append(f"**{an.title}** — Eq. 3 (Z̄ from {an.z_source}, {an.eq3.n} points)\n")
        L.append(_md_table(["parameter", "fitted [95 % CI]", "paper (Hertz)"],
                           [[k, an.eq3.fmt(k), _p(pv.get("Eq. 3", {}).get(k))]
                            for k in [*an.eq3.fixed, *an.eq3.names]]) + "\n")
    L.append("**Nearest neighbours N̄ (Eqs. 4–5).** Definition used (geometric): j is a "
             "nearest neighbour of i when |x_i − x_j| < "
             f"{opt.neighbor_cutoff:g}·(R_i + R_j), counted for bulk particles over all "
             "particles. Eq. 4 treats the Z contacts of a particle as a binomial draw among "
             "its N candidate neighbours; the candidates are the particles of the first shell "
             "that touch or nearly touch (surface gap below 20 % of the contact distance), "
             "i.e. those compaction can bring into contact. The cut-off lies between the "
             "contact peak of g(r) and its first minimum"
             + "".join(f" (first minimum of g(r) at the first step of {an.label}: "
                       f"{an.gr_min:.3g} contact distances)" for an in analyses[:1]
                       if math.isfinite(an.gr_min))
             + ", so it does not depend on where exactly the minimum falls. "
             "For reference N̄ is also given from the moments of Z as Eq. 4 writes it, "
             "N̄ = Z̄/(1 − Var Z/Z̄) (no cut-off). Eq. 5, N̄ − N̄c = N̄0 (Z̄ − Z̄c)^ε, uses Z̄c "
             "from Eq. 3.\n")
    for an in analyses:
        pv = (paper_values(an.run.nu0) or {}) if an.run.model == "hertz" else {}
        rows = []
        for k in an.eq5_geo.names:
            rows.append([k, an.eq5_geo.fmt(k), an.eq5_mom.fmt(k),
                         _p(pv.get("Eq. 5", {}).get(k))])
        L.append(f"**{an.title}** — Eq. 5\n")
        L.append(_md_table(["parameter", f"geometric N̄ (cut-off {opt.neighbor_cutoff:g})",
                            "moments N̄ (Eq. 4)", "paper (Hertz)"], rows) + "\n")
    L.append("**Local Z distribution vs the binomial of Eq. 4** (bulk particles):\n")
    rows = []
    for an in analyses:
        for ch in an.chosen:
            zb = ch.z_bulk
            if zb is None or len(zb) == 0:
                continue
            nbar, p, nn = S.binomial_from_moments(zb)
            kmax = max(int(zb.max()), nn) + 1
            ks = np.arange(kmax + 1)
            emp = np.bincount(zb.astype(int), minlength=kmax + 1) / len(zb)
            tv = 0.5 * np.abs(emp - S.binomial_pmf(nn, p, ks)).sum() if nn else float("nan")
            rows.append([an.label, ch.step, f"{ch.rho:.4f}", len(zb), _p(zb.mean()),
                         _p(zb.var()), _p(p), _p(nbar), nn, _p(ch.nbar_geo), _p(tv, 3)])
    L.append(_md_table(["run", "step", "ρ", "bulk particles", "Z̄", "Var Z", "p", "N̄ (Eq. 4)",
                        "⌈N̄⌉", "N̄ geometric", "total-variation distance"], rows) + "\n")

    # 2. sensitivity
    L.append("## 2. Sensitivity of Z̄ to eps_tol and Gap (paper Fig. 4)\n")
    for an in analyses:
        if an.sens_eps is None:
            continue
        ps = an.per_step
        idx = [int(np.nonzero(ps["step"] == ch.step)[0][0]) for ch in an.chosen]
        hdr = ["ρ"] + [f"ε={_pct(e)}" for e in an.eps_list] + \
              [f"Gap={g / an.run.mean_radius:g}R" for g in an.gap_list]
        rows = [[f"{ps['rho'][k]:.4f}"] + [_p(v) for v in an.sens_eps[k]]
                + [_p(v) for v in an.sens_gap[k]] for k in idx]
        L.append(f"**{an.title}** (ε columns at Gap = {opt.gap_text()}, Gap columns at "
                 f"ε = {_pct(opt.eps_tol)})\n")
        L.append(_md_table(hdr, rows) + "\n")

    # 3. pressures
    L.append("## 3. Punch and die-wall pressures (paper Fig. 5)\n")
    L.append("Eq. 6, σ = K_H(ρ − ρc)^β_H + K_NL(ρ − ρc)^β_NL, least squares on σ (MPa) over "
             "the summary.csv rows with ρ > ρc; ρc of the run's Eq. 3 (fitted, or fixed by "
             "--rho-c). Hertz runs "
             "fit K_H, β_H; nonlocal runs fit K_NL, β_NL with K_H, β_H fixed from the Hertz "
             "run. Eq. 7: K_H = E/(2π(1 − ν²)), β_H = 3/2.\n")
    for an in analyses:
        pv = paper_values(an.run.nu0) or {}
        k7 = F.eq7_k_h(an.run.E0, an.run.nu0)
        rows = []
        for col, res in an.eq6.items():
            kind = "wall" if col == "p_wall" else "punch"
            for k in res.names:
                e7 = (_p(k7) if k == "K_H" else "1.5" if k == "beta_H" else "—") \
                    if kind == "punch" else "—"
                rows.append([col, k, res.fmt(k), e7, _p(pv.get(kind, {}).get(k))])
            for k, v in res.fixed.items():
                if k != "rho_c":
                    rows.append([col, k, f"{_p(v)} (fixed)", "—", _p(pv.get(kind, {}).get(k))])
        note = f" — {an.eq6_ref}" if an.eq6_ref else ""
        warn = " (ρc at the bound of its range: ill-determined by Z̄ alone)" \
            if "rho_c" in an.eq3.at_bound else ""
        L.append(f"**{an.title}** (ρc = {_p(an.eq3.get('rho_c'))} {_rho_c_source(opt)}"
                 f"{warn}){note}\n")
        L.append(_md_table(["pressure", "parameter", "fitted [95 % CI]", "Eq. 7", "paper"],
                           rows) + "\n")
        tab = _paper_curve_table(an, curve_rows)
        if tab:
            terms = "its Hertz term" if an.run.model == "hertz" else "both terms"
            L.append(f"Next to the paper's Eq. 6 curve at the same ρ ({terms}, the paper's "
                     f"ρc {paper_values(an.run.nu0)['Eq. 3']['rho_c']}; every row in "
                     "paper_curves.csv):\n")
            L.append(tab + "\n")
        if an.eq6_free:
            L.append("Diagnostic (not the paper's procedure): the Hertz term with ρc free, "
                     "i.e. the jamming density seen by the pressure itself:\n")
            rows = [[col, k, res.fmt(k)] for col, res in an.eq6_free.items()
                    for k in res.names]
            L.append(_md_table(["pressure", "parameter", "fitted [95 % CI]"], rows) + "\n")

    # 4. forces
    L.append("## 4. Contact-force distributions (paper Figs. 6, 7)\n")
    L.append("f̄ = f / mean f of each set: particle–particle (PP) contacts of bulk particles "
             "(at least one end in the bulk) and particle–wall (PW) contacts, each with strain "
             "> eps_tol (PW strain = (γ + γ_NL)_+/R_i). Fits of Eq. 8, P(f̄) ∝ f̄^(γ−1) "
             "exp(−λ^α |f̄ − f0|^α), to the histogram (bin probabilities of the numerically "
             "normalised law, Poisson weights), with Eq. 9 for PP (f0 = √(α−1), "
             "λ = √α − 1/2) and Eq. 10 for PW (f0 = α − 1, γ = 1). "
             f"Paper: {PAPER_FORCES}. The fits are repeated on every stored step (at most "
             f"{opt.series_steps}, evenly spread) for per_step.csv and Fig. 7.\n")
    rows = []
    for an in analyses:
        for ch in an.chosen:
            rows.append([an.label, ch.step, f"{ch.rho:.4f}", len(ch.fbar_pp),
                         ch.fit_pp.fmt("alpha"), ch.fit_pp.fmt("gamma"), len(ch.fbar_pw),
                         ch.fit_pw.fmt("alpha"), ch.fit_pw.fmt("lambda")])
    L.append(_md_table(["run", "step", "ρ", "PP contacts", "α_PP", "γ_PP", "PW contacts",
                        "α_PW", "λ_PW"], rows) + "\n")

    # 5. radii
    L.append("## 5. Contact-radius distributions (paper Fig. 9)\n")
    L.append("ā = a / mean a of each set (same sets as the forces); Eq. 11, P(ā) ∝ "
             "ā^(3γ−1) exp(−λ^α |ā³ − a0³|^α), all four parameters free (the paper notes "
             "that the reductions 9–10 do not hold for radii).\n")
    rows = []
    for an in analyses:
        for ch in an.chosen:
            for kind, res, a in (("PP", ch.fit_a_pp, ch.abar_pp), ("PW", ch.fit_a_pw,
                                                                    ch.abar_pw)):
                if res is None:
                    continue
                rows.append([an.label, ch.step, f"{ch.rho:.4f}", kind, len(a)]
                            + [res.fmt(k) for k in ("alpha", "gamma", "lambda", "a0")])
    L.append(_md_table(["run", "step", "ρ", "contacts", "n", "α", "γ", "λ", "a0"], rows)
             + "\n")

    # 6. beyond the paper
    L.append("## 6. Fabric, rattlers, coordination near the die wall\n")
    L.append("Material fabric ⟨n⊗n⟩ and force fabric Σ f n⊗n / Σ f over the bulk PP contacts "
             "(eigenvalues e1 ≥ e2 ≥ e3, zz = axial component, anisotropy = Frobenius norm "
             "of the deviator); rattler = particle with < 4 force-carrying contacts (walls "
             "included), as flagged by the solver.\n")
    rows = []
    for an in analyses:
        ps = an.per_step
        for ch in an.chosen:
            k = int(np.nonzero(ps["step"] == ch.step)[0][0])

            def g(c):
                return _p(ps[c][k], 3) if c in ps else "—"
            rows.append([an.label, f"{ch.rho:.4f}",
                         f"{g('fabric_e1')}/{g('fabric_e2')}/{g('fabric_e3')}",
                         g("fabric_zz"), g("fabric_anisotropy"),
                         f"{g('force_fabric_e1')}/{g('force_fabric_e2')}/"
                         f"{g('force_fabric_e3')}", g("force_fabric_zz"),
                         g("force_fabric_anisotropy"), g("rattler_fraction"),
                         g("rattler_fraction_bulk")])
    L.append(_md_table(["run", "ρ", "fabric e1/e2/e3", "fabric zz", "fabric anisotropy",
                        "force fabric e1/e2/e3", "force zz", "force anisotropy",
                        "rattlers (all)", "rattlers (bulk)"], rows) + "\n")
    L.append("Coordination vs distance from the die wall: particles farther than Gap from the "
             "punches, binned by the distance of their centre from the die surface in R/2 "
             "bins (z_vs_wall_distance.csv, figure z_vs_wall_distance.png).\n")

    L.append("## Tables\n")
    L += [f"- `{Path(p).name}`" for p in tables.values()]
    L.append("\n## Figures\n")
    L += [f"- `{Path(p).name}` — {desc}" for p, desc in figures]
    notes = [f"{an.label}: {n}" for an in analyses for n in dict.fromkeys(an.run.notes)]
    if notes:
        L.append("\n## Notes\n")
        L += [f"- {n}" for n in notes]
    path = out / "summary.md"
    path.write_text("\n".join(L) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# entry point


@dataclass
class Report:
    out: Path
    analyses: list
    tables: dict
    figures: list
    summary: Path
    seconds: float


def postprocess(dirs, out=None, options: Options | None = None, **kw) -> Report:
    """Analyse the result directories ``dirs`` and write tables, figures and summary.md to
    ``out`` (default: DIR/figures for one run, DIR_A/figures/comparison for several)."""
    t0 = time.perf_counter()
    opt = options or Options(**kw)
    if isinstance(dirs, (str, Path)):
        dirs = [dirs]
    if not dirs:
        raise PostprocessError("no result directory given")
    _check_options(opt)
    runs = []
    for d in dirs:
        runs.append(open_run(d))
    labels = [r.label for r in runs]
    for r in runs:
        if labels.count(r.label) > 1:
            r.label = f"{r.path.parent.name}/{r.path.name}"
    if out is None:
        out = runs[0].path / "figures" if len(runs) == 1 else \
            runs[0].path / "figures" / "comparison"
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PostprocessError(f"--out {out}: cannot create ({e.strerror})") from None
    analyses = []
    first_chosen_rho = None
    for r in runs:
        if first_chosen_rho is None:
            steps = choose_steps(r.step_keys, r.step_rhos(), opt.rho, opt.n_rho)
            rhos = dict(zip(r.step_keys, r.step_rhos()))
            first_chosen_rho = [rhos[k] for k in steps] if steps else None
            an = analyze_run(r, opt, steps)
        else:
            steps = choose_steps(r.step_keys, r.step_rhos(), first_chosen_rho or opt.rho,
                                 opt.n_rho)
            an = analyze_run(r, opt, steps)
        analyses.append(an)
        if not opt.quiet:
            print(f"postprocess: {an.label}: {len(r.step_keys)} steps in {an.seconds:.1f} s")
    fit_pressures(analyses)
    curve_rows = paper_curve_rows(analyses)
    tables = write_tables(analyses, out, curve_rows)
    figures = []
    if opt.figures:
        from gran_petsc.postprocess import figures as FG

        figures = FG.make_figures(analyses, out, dpi=opt.dpi)
    seconds = time.perf_counter() - t0
    summary = write_markdown(analyses, out, figures, tables, opt, seconds, curve_rows)
    return Report(out=out, analyses=analyses, tables=tables, figures=figures, summary=summary,
                  seconds=seconds)


def _check_options(opt: Options):
    if not (opt.eps_tol >= 0 and math.isfinite(opt.eps_tol)):
        raise PostprocessError(f"--eps-tol {opt.eps_tol}: must be a number >= 0")
    if opt.gap_mm is not None and not (opt.gap_mm >= 0 and math.isfinite(opt.gap_mm)):
        raise PostprocessError(f"--gap {opt.gap_mm}: must be >= 0")
    if not (opt.gap >= 0 and math.isfinite(opt.gap)):
        raise PostprocessError(f"--gap {opt.gap}: must be >= 0")
    if not (opt.neighbor_cutoff > 0 and math.isfinite(opt.neighbor_cutoff)):
        raise PostprocessError("--neighbor-cutoff: must be > 0")
    if not (opt.rho_c in ("fit", "start") or (isinstance(opt.rho_c, float)
                                               and 0 < opt.rho_c < 1)):
        raise PostprocessError(f"--rho-c {opt.rho_c}: fit, start, or a density in (0, 1)")
    if opt.rho is not None:
        for v in opt.rho:
            if not (0 < v <= 1.5):
                raise PostprocessError(f"--rho {v}: a relative density in (0, 1.5]")
