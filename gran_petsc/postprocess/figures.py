"""PNG figures (matplotlib, Agg backend).  Every function overlays all runs given.

Numbering follows the paper: fig3_* coordination (Eqs. 3-5), fig4_* sensitivity, fig5_*
pressures (Eqs. 6-7), fig6_*/fig7_* force distributions (Eqs. 8-10), fig9_* contact radii
(Eq. 11); fabric.png, rattlers.png, z_vs_wall_distance.png go beyond the paper.
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gran_petsc.postprocess import fits as F  # noqa: E402
from gran_petsc.postprocess import paper as P  # noqa: E402
from gran_petsc.postprocess import statistics as S  # noqa: E402

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]
STYLES = ["-", "--", ":", "-."]
MIN_BIN = 5


def _c(k):
    return COLORS[k % len(COLORS)]


def _save(fig, out, name, dpi, desc, figures):
    path = out / name
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    figures.append((path, desc))


def _grid(n):
    n = max(n, 1)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.9 * rows), squeeze=False)
    for ax in axs.flat[n:]:
        ax.set_visible(False)
    return fig, list(axs.flat[:n])


def _finite(*a):
    ok = np.ones(len(a[0]), bool)
    for v in a:
        ok &= np.isfinite(v)
    return [np.asarray(v)[ok] for v in a]


def fig_coordination(analyses, out, dpi, figures):
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, an in enumerate(analyses):
        ps = an.per_step
        rho, z = _finite(ps["rho"], ps["z_mean"])
        a1.plot(rho, z, "o", ms=4, color=_c(k), mfc="none", label=an.title)
        f = an.eq3
        if f.ok and len(rho):
            rr = np.linspace(f["rho_c"], rho.max(), 300)
            a1.plot(rr, F.eq3(rr, f["rho_c"], f["Z_c"], f["Z_0"], f["theta"]), "-",
                    color=_c(k), lw=1.2,
                    label=f"Eq. 3: ρc={f['rho_c']:.4f}, Z̄c={f['Z_c']:.3f}, θ={f['theta']:.3f}")
            d = rho - f["rho_c"]
            ok = (d > 0) & (z - f["Z_c"] > 0)
            a2.loglog(d[ok], z[ok] - f["Z_c"], "o", ms=4, color=_c(k), mfc="none")
            dd = np.geomspace(max(d[ok].min(), 1e-6) if ok.any() else 1e-3,
                              d.max() if len(d) else 1, 100)
            a2.loglog(dd, f["Z_0"] * dd ** f["theta"], "-", color=_c(k),
                      label=f"{an.label}: Z̄0={f['Z_0']:.3f}, θ={f['theta']:.3f}")
    shown = set()
    for k, an in enumerate(analyses):
        pv = P.paper_values(an.run.nu0)
        rho = an.per_step["rho"][np.isfinite(an.per_step["rho"])]
        if pv is None or not len(rho) or an.run.nu0 in shown:
            continue
        shown.add(an.run.nu0)
        rr = np.linspace(pv["Eq. 3"]["rho_c"] + 1e-6, max(rho.max(), 0.6), 200)
        a1.plot(rr, P.coordination_curve(an.run.nu0, rr), "-", color=_c(k), alpha=0.3, lw=3,
                zorder=0,
                label=f"paper Eq. 3 (Hertz, ν={an.run.nu0:g})")
    a1.set_xlabel("relative density ρ")
    a1.set_ylabel("mean coordination Z̄ (bulk)")
    a1.legend(fontsize=7)
    a1.set_title("(a) Z̄(ρ) and Eq. 3")
    a2.set_xlabel("ρ − ρc")
    a2.set_ylabel("Z̄ − Z̄c")
    a2.set_title("(b) log–log")
    if a2.has_data():
        a2.legend(fontsize=7)
    _save(fig, out, "fig3_coordination.png", dpi,
          "Z̄(ρ) with the Eq. 3 fit and the paper's Eq. 3 (wide, faint) (a), log–log (b)",
          figures)


def fig_z_distribution(analyses, out, dpi, figures):
    n = max(len(an.chosen) for an in analyses)
    fig, axs = _grid(n)
    for k, an in enumerate(analyses):
        for ax, ch in zip(axs, an.chosen):
            zb = ch.z_bulk
            if zb is None or len(zb) == 0:
                continue
            nbar, p, nn = S.binomial_from_moments(zb)
            kmax = max(int(zb.max()), nn) + 1
            ks = np.arange(kmax + 1)
            emp = np.bincount(zb.astype(int), minlength=kmax + 1) / len(zb)
            w = 0.8 / len(analyses)
            ax.bar(ks - 0.4 + w * (k + 0.5), emp, width=w, color=_c(k), alpha=0.5,
                   label=f"{an.label} ρ={ch.rho:.3f}")
            if nn:
                ax.plot(ks, S.binomial_pmf(nn, p, ks), "o-", color=_c(k), ms=3,
                        label=f"B({nn}, {p:.3f}) (Eq. 4)")
            if math.isfinite(ch.nbar_geo) and ch.nbar_geo > 0:
                ng = int(math.ceil(ch.nbar_geo))
                ax.plot(ks, S.binomial_pmf(ng, zb.mean() / ng, ks), "x:", color=_c(k), ms=3,
                        label=f"B({ng}, Z̄/{ng}) (geometric N̄)")
            ax.set_xlabel("local coordination Z")
            ax.set_ylabel("P(Z)")
            ax.legend(fontsize=7)
    _save(fig, out, "fig3_z_distribution.png", dpi,
          "local Z distribution (bulk) vs the binomial of Eq. 4 at the chosen ρ", figures)


def fig_neighbors(analyses, out, dpi, figures):
    fig, ax = plt.subplots(figsize=(5.6, 4.2))
    for k, an in enumerate(analyses):
        ps = an.per_step
        for key, res, mk, name in (("nbar_geo", an.eq5_geo, "o", "geometric"),
                                   ("nbar_moments", an.eq5_mom, "s", "moments (Eq. 4)")):
            if key not in ps:
                continue
            z, nb = _finite(ps["z_mean"], ps[key])
            ax.plot(z, nb, mk, ms=4, mfc="none", color=_c(k), label=f"{an.label} N̄ {name}")
            if res.ok and len(z):
                zz = np.linspace(res["Z_c"], z.max(), 200)
                ax.plot(zz, F.eq5(zz, res["N_c"], res["N_0"], res["epsilon"], res["Z_c"]),
                        "-" if mk == "o" else "--", color=_c(k), lw=1,
                        label=f"Eq. 5: N̄c={res['N_c']:.3f}, ε={res['epsilon']:.3f}")
    ax.set_xlabel("Z̄")
    ax.set_ylabel("N̄ (nearest neighbours)")
    ax.legend(fontsize=6)
    _save(fig, out, "fig3_neighbors.png", dpi, "N̄ vs Z̄ and the Eq. 5 fit", figures)


def fig_sensitivity(analyses, out, dpi, figures):
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, an in enumerate(analyses):
        if an.sens_eps is None:
            continue
        rho = an.per_step["rho"]
        ls = STYLES[k % len(STYLES)]
        for a, e in enumerate(an.eps_list):
            a1.plot(rho, an.sens_eps[:, a], ls, marker=".", color=_c(a),
                    label=f"{an.label} ε={100 * e:g} %")
        for b, g in enumerate(an.gap_list):
            a2.plot(rho, an.sens_gap[:, b], ls, marker=".", color=_c(b),
                    label=f"{an.label} Gap={g / an.run.mean_radius:g}R")
    opt = analyses[0].options
    a1.set_title(f"(a) ε_tol, Gap = {opt.gap_text()}")
    a2.set_title(f"(b) Gap, ε_tol = {100 * opt.eps_tol:g} %")
    for ax in (a1, a2):
        ax.set_xlabel("ρ")
        ax.set_ylabel("Z̄")
        if ax.has_data():
            ax.legend(fontsize=6)
    _save(fig, out, "fig4_sensitivity.png", dpi, "sensitivity of Z̄ to ε_tol (a) and Gap (b)",
          figures)


def _log_start(rho, rc):
    """Where a fitted line starts on the log axis of rho - rho_c: half the smallest positive
    distance in the data (a series that holds rho_c itself, or points below it, would
    otherwise start the line at the 1e-6 floor, decades left of the data)."""
    d = np.asarray(rho, float) - rc
    d = d[np.isfinite(d) & (d > 0)]
    return max(0.5 * d.min(), 1e-6) if len(d) else 1e-6


def fig_pressures(analyses, out, dpi, figures):
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    marks = {"p_top": ("o", "-", "top punch"), "p_bottom": ("^", "-.", "bottom punch"),
             "p_wall": ("s", "--", "die wall")}
    for k, an in enumerate(analyses):
        s = an.run.summary
        rc = an.eq3.get("rho_c")
        for col, (mk, ls, name) in marks.items():
            rho, p = _finite(s["rho"], s[col])
            if not len(rho):
                continue
            a1.plot(rho, p, mk, ms=3, mfc="none", color=_c(k), label=f"{an.label} {name}")
            res = an.eq6.get(col)
            if math.isfinite(rc):
                d = rho - rc
                ok = (d > 0) & (p > 0)
                a2.loglog(d[ok], p[ok], mk, ms=3, mfc="none", color=_c(k))
            if res is not None and res.ok:
                rr = np.linspace(rc + 1e-6, rho.max(), 300)
                rr_log = np.geomspace(_log_start(rho, rc), rho.max() - rc, 200)
                vals = {**res.fixed, **res.values}
                y = F.eq6(rr, rc, vals["K_H"], vals["beta_H"], vals.get("K_NL", 0.0),
                          vals.get("beta_NL", 2.0))
                lab = ", ".join(f"{n}={vals[n]:.4g}" for n in res.names)
                a1.plot(rr, y, ls, color=_c(k), lw=1,
                        label=None if col == "p_bottom" else f"Eq. 6 {name}: {lab}")
                y2 = F.eq6(rc + rr_log, rc, vals["K_H"], vals["beta_H"], vals.get("K_NL", 0.0),
                           vals.get("beta_NL", 2.0))
                a2.loglog(rr_log, y2, ls, color=_c(k), lw=1)
        pv = P.paper_values(an.run.nu0)
        rho = s["rho"][np.isfinite(s["rho"])]
        if pv is not None and len(rho):
            rr = np.linspace(pv["Eq. 3"]["rho_c"] + 1e-6, rho.max(), 200)
            for col, name in (("p_top", "punch"), ("p_wall", "wall")):
                a1.plot(rr, P.pressure_curve(an.run.nu0, an.run.model, col, rr),
                        "--" if col == "p_wall" else "-", color=_c(k), alpha=0.3, lw=3,
                        zorder=0,
                        label=f"paper Eq. 6, ν={an.run.nu0:g}, {an.run.model} ({name})")
        if math.isfinite(rc) and math.isfinite(an.run.E0):
            if len(rho) and rho.max() > rc:
                rr = np.linspace(rc + 1e-6, rho.max(), 200)
                k7 = F.eq7_k_h(an.run.E0, an.run.nu0)
                a1.plot(rr, k7 * (rr - rc) ** 1.5, ":", color=_c(k), lw=1,
                        label=f"Eq. 7: K_H={k7:.0f} MPa, β=3/2")
                dd = np.geomspace(_log_start(rho, rc), rho.max() - rc, 100)
                a2.loglog(dd, k7 * dd ** 1.5, ":", color=_c(k), lw=1)
    a1.set_xlabel("ρ")
    a1.set_ylabel("pressure (MPa)")
    a1.legend(fontsize=6)
    a1.set_title("(a) pressures and Eq. 6")
    a2.set_xlabel("ρ − ρc")
    a2.set_ylabel("pressure (MPa)")
    a2.set_title("(b) log–log")
    _save(fig, out, "fig5_pressures.png", dpi,
          "punch and die-wall pressures vs ρ with the Eq. 6 fits, the Eq. 7 prediction and "
          "the paper's Eq. 6 curves (wide, faint)",
          figures)


def _density_panel(ax, x, fit, kind, color, mk, label):
    x = np.asarray(x, float)
    x = x[np.isfinite(x) & (x > 0)]
    if len(x) < 2:
        return
    edges, counts = F.histogram(x)
    w = np.diff(edges)
    c = 0.5 * (edges[1:] + edges[:-1])
    dens = counts / (len(x) * w)
    ok = counts > 0
    ax.semilogy(c[ok], dens[ok], mk, ms=4, mfc="none", color=color, label=f"{label} (n={len(x)})")
    ax._pp_floor = min(getattr(ax, "_pp_floor", np.inf), dens[ok].min() / 5.0)
    if fit is not None and fit.ok:
        xx, pdf = F.density_curve(fit, kind, edges[-1])
        pars = ", ".join(f"{n}={fit[n]:.3g}" for n in fit.names)
        ax.semilogy(xx, pdf, "-" if mk == "o" else "--", color=color, lw=1,
                    label=f"fit {pars}")
    ax.set_ylim(bottom=ax._pp_floor)


def fig_force_pdf(analyses, out, dpi, figures):
    n = max(len(an.chosen) for an in analyses)
    fig, axs = _grid(n)
    for k, an in enumerate(analyses):
        for ax, ch in zip(axs, an.chosen):
            _density_panel(ax, ch.fbar_pp, ch.fit_pp, "pp", _c(2 * k), "o",
                           f"{an.label} PP ρ={ch.rho:.3f}")
            _density_panel(ax, ch.fbar_pw, ch.fit_pw, "pw", _c(2 * k + 1), "s",
                           f"{an.label} PW")
            ax.set_xlabel("f̄ = f / ⟨f⟩")
            ax.set_ylabel("P(f̄)")
            ax.legend(fontsize=6)
    _save(fig, out, "fig6_force_pdf.png", dpi,
          "densities of normalised contact forces (PP bulk, PW) with Eq. 8 + 9/10 fits", figures)


def fig_force_params(analyses, out, dpi, figures):
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    spec = [("pp_alpha", "α (PP)"), ("pp_gamma", "γ (PP)"), ("pw_alpha", "α (PW)"),
            ("pw_lambda", "λ (PW)")]
    for ax, (key, name) in zip(axs.flat, spec):
        for k, an in enumerate(analyses):
            ps = an.per_step
            if key not in ps:
                continue
            rho, v, lo, hi = ps["rho"], ps[key], ps[key + "_lo"], ps[key + "_hi"]
            ok = np.isfinite(v) & np.isfinite(rho)
            err = np.vstack([v - lo, hi - v])[:, ok]
            err = np.where(np.isfinite(err), np.maximum(err, 0), 0)
            ax.errorbar(rho[ok], v[ok], yerr=err, fmt="o", ms=3, mfc="none", color=_c(k),
                        elinewidth=0.6, capsize=1.5, label=an.label)
        ax.set_xlabel("ρ")
        ax.set_ylabel(name)
        if ax.has_data():
            ax.legend(fontsize=7)
    _save(fig, out, "fig7_force_params.png", dpi,
          "evolution of α, γ (PP) and α, λ (PW) of Eq. 8 with ρ (95 % CI bars)", figures)


def fig_radius_pdf(analyses, out, dpi, figures):
    n = max(len(an.chosen) for an in analyses)
    fig, axs = _grid(n)
    for k, an in enumerate(analyses):
        for ax, ch in zip(axs, an.chosen):
            if ch.abar_pp is None:
                continue
            _density_panel(ax, ch.abar_pp, ch.fit_a_pp, "radius", _c(2 * k), "o",
                           f"{an.label} PP ρ={ch.rho:.3f}")
            _density_panel(ax, ch.abar_pw, ch.fit_a_pw, "radius", _c(2 * k + 1), "s",
                           f"{an.label} PW")
            ax.set_xlabel("ā = a / ⟨a⟩")
            ax.set_ylabel("P(ā)")
            ax.legend(fontsize=6)
    _save(fig, out, "fig9_radius_pdf.png", dpi,
          "densities of normalised contact radii with Eq. 11 fits", figures)


def fig_fabric(analyses, out, dpi, figures):
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for k, an in enumerate(analyses):
        ps = an.per_step
        rho = ps["rho"]
        for ax, tag in ((axs[0], "fabric"), (axs[1], "force_fabric")):
            for e, ls in zip(("e1", "e2", "e3"), STYLES):
                key = f"{tag}_{e}"
                if key in ps:
                    ax.plot(rho, ps[key], ls, color=_c(k), label=f"{an.label} {e}")
            if f"{tag}_zz" in ps:
                ax.plot(rho, ps[f"{tag}_zz"], ".", color=_c(k), ms=3, label=f"{an.label} zz")
        for tag, ls in (("fabric", "-"), ("force_fabric", "--")):
            key = f"{tag}_anisotropy"
            if key in ps:
                axs[2].plot(rho, ps[key], ls, color=_c(k), label=f"{an.label} {tag}")
    axs[0].set_title("material fabric ⟨n⊗n⟩ (bulk PP)")
    axs[1].set_title("force fabric Σ f n⊗n / Σ f")
    axs[2].set_title("anisotropy |dev|")
    for ax in axs:
        ax.set_xlabel("ρ")
        if ax.has_data():
            ax.legend(fontsize=6)
    _save(fig, out, "fabric.png", dpi, "fabric tensors: eigenvalues and anisotropy vs ρ",
          figures)


def fig_rattlers(analyses, out, dpi, figures):
    fig, ax = plt.subplots(figsize=(5.6, 4.2))
    for k, an in enumerate(analyses):
        ps = an.per_step
        if "rattler_fraction" in ps:
            ax.plot(ps["rho"], ps["rattler_fraction"], "o-", ms=3, color=_c(k),
                    label=f"{an.label} all")
        if "rattler_fraction_bulk" in ps:
            ax.plot(ps["rho"], ps["rattler_fraction_bulk"], "s--", ms=3, mfc="none",
                    color=_c(k), label=f"{an.label} bulk")
    ax.set_xlabel("ρ")
    ax.set_ylabel("rattler fraction (< 4 contacts)")
    if ax.has_data():
        ax.legend(fontsize=7)
    _save(fig, out, "rattlers.png", dpi, "rattler fraction vs ρ", figures)


def fig_wall_distance(analyses, out, dpi, figures):
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for k, an in enumerate(analyses):
        ls = STYLES[k % len(STYLES)]
        for q, ch in enumerate(an.chosen):
            if ch.wall_edges is None:
                continue
            c = 0.5 * (ch.wall_edges[1:] + ch.wall_edges[:-1]) / an.run.mean_radius
            ok = ch.wall_count >= MIN_BIN   # bins with too few particles are not drawn
            ax.plot(c[ok], ch.wall_z[ok], ls, marker="o", ms=3, color=_c(q),
                    label=f"{an.label} ρ={ch.rho:.3f} Z (PP)")
            ax.plot(c[ok], ch.wall_ztot[ok], ls, marker="x", ms=3, color=_c(q), alpha=0.5,
                    label=f"{an.label} ρ={ch.rho:.3f} Z incl. wall")
    ax.set_xlabel(f"distance of centre from die wall / R (bins of R/2 with >= {MIN_BIN} "
                  "particles)")
    ax.set_ylabel("mean Z")
    if ax.has_data():
        ax.legend(fontsize=6)
    _save(fig, out, "z_vs_wall_distance.png", dpi,
          "coordination vs distance from the die wall (particles away from the punches)",
          figures)


def make_figures(analyses, out, dpi=120):
    """Write every figure into ``out``; returns [(path, description)]."""
    figures = []
    fig_coordination(analyses, out, dpi, figures)
    has_chosen = any(an.chosen for an in analyses)
    if has_chosen:
        fig_z_distribution(analyses, out, dpi, figures)
    fig_neighbors(analyses, out, dpi, figures)
    fig_sensitivity(analyses, out, dpi, figures)
    fig_pressures(analyses, out, dpi, figures)
    if has_chosen:
        fig_force_pdf(analyses, out, dpi, figures)
    fig_force_params(analyses, out, dpi, figures)
    if has_chosen:
        fig_radius_pdf(analyses, out, dpi, figures)
    fig_fabric(analyses, out, dpi, figures)
    fig_rattlers(analyses, out, dpi, figures)
    if has_chosen:
        fig_wall_distance(analyses, out, dpi, figures)
    return figures
