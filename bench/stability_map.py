#!/usr/bin/env python3
"""Issue 7.2: stability map of the solvers over density, Poisson ratio and load-step size.

    .venv/bin/python bench/stability_map.py --quick    # 3 nu, lm + newtontr (+ default), 4 rho
    .venv/bin/python bench/stability_map.py            # full mode (below); long
    .venv/bin/python bench/stability_map.py --methods ntr,nls --nus 0.3,0.49 --rhos 0.7,0.9

Each cell is ONE load step, run with the CLI from an equilibrium state of the committed 500
bed (E 7000, die radius 1) at density rho_k, with the punch increment of 1/125 or 1/25 of the
compaction (d_rho = 0.41/125 = 0.00328 or 0.41/25 = 0.0164, the compaction being taken as
jamming 0.59 -> 1):

    gran-petsc run cell.toml -gran_method M -gran_fallback none -gran_max_cuts 0

(one method alone, no FIRE fallback, no increment cuts), and once with the defaults
("default": FIRE first, lm checks, the FIRE fallback, up to 6 cuts) to show what the
default does.  The outcome is converged (with Newton iterations of the step), stalled (max
iterations, LM damping blow-up, trust-region collapse, line-search failure, or the per-run
timeout), or diverged (NaN, fold of the nonlocal law, linear solver failure).
States: Hertz equilibria from one compaction of the bed with the default solver
(bench/work/states500/); for Hertz with one material they do not depend on nu (all contact
constants scale with E/(1-nu^2)), so the same states serve every nu.  Nonlocal: one nonlocal
compaction per nu (default solver), stopping at the fold; the gamma_NL methods
(-gran_nl_method picard|anderson) are then run from those states with the default x-solve
(jfnk) and `-gran_fallback none -gran_max_cuts 0`.
Full mode: nu in {0.3, 0.35, 0.4, 0.45, 0.49}; rho bins 0.62, 0.66, 0.70, 0.75, 0.80, 0.85,
0.90, 0.95, 0.98 (Hertz) / to the fold (nonlocal); methods newtonls, newtontr, newtontrdc, ntr,
nls, lm, default; picard, anderson; 2 step sizes: about 5 x 9 x 7 x 2 = 630 Hertz cells and
up to 5 x 9 x 2 x 2 = 180 nonlocal cells, 2-10 s each.
Quick mode: nu {0.35, 0.45, 0.49}; rho 0.62, 0.70, 0.80, 0.90; lm, newtontr, default (Hertz);
anderson, picard at nu 0.35 only, rho 0.62, 0.70, 0.80.

Outputs in bench/results/stability_map/: cells.csv, heatmap_<method>.png.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

OUT = common.RESULTS / "stability_map"
WD = common.WORK / "stability_map"
X_METHODS = ["newtonls", "newtontr", "newtontrdc", "ntr", "nls", "lm"]
STEPS = {125: 0.41 / 125, 25: 0.41 / 25}
STATUS_CODE = {"converged": 0, "stalled": 1, "timeout": 1, "diverged": 2, "error": 3,
               "no state": 4}


def states(contact, nu, rhos, args):
    """Equilibria of the 500 bed near each rho: one compaction (default solver, d_rho 0.01)
    from the jammed bed; rho bins it did not reach (fold, failure) are left out."""
    top = max(rhos) + 0.005
    nsteps = int(round((top - 0.62) / 0.01))
    out, rows = common.path500(final=round(top, 3), steps=nsteps, nu=nu, contact=contact,
                               timeout=args.path_timeout)
    st = {}
    for r in rhos:
        if not rows:
            continue
        best = min(rows, key=lambda q: abs(q["rho"] - r))
        if abs(best["rho"] - r) > 0.006:
            continue
        k = int(best["step"])
        x, rad, rho_k = common.state_from_run(out, k)
        bed = out.parent / f"state_step{k}.csv"
        if not bed.exists():
            common.write_bed_csv(bed, x, rad)
        st[r] = (bed, common.height_for(rad, common.BED500_RADIUS, rho_k), rho_k)
    return st


def cell(method, model, nu, rho, state, nsteps, args):
    bed, h, rho_k = state
    if rho_k + STEPS[nsteps] > 1.0:   # the CLI refuses final_density > 1
        return {"model": model, "method": method, "nu": nu, "rho_bin": rho, "rho_start": rho_k,
                "d_rho": STEPS[nsteps], "steps_per_compaction": nsteps, "status": "no state",
                "raw_status": "no state", "reason": "the step would end above rho = 1"}
    tag = f"{model}_{method}_nu{nu}_rho{rho}_s{nsteps}"
    wd = WD / tag
    # the states are solver output, not user beds: nonlocal ones overlap past R/2 at rho 0.95
    sc = common.write_scene(wd / "scene.toml", bed_file=bed, die_radius=common.BED500_RADIUS,
                            height=h, final_density=rho_k + STEPS[nsteps], steps=1, nu=nu,
                            contact=model,
                            contacts=False, max_overlap=1.0)
    if method == "default":
        petsc = []
    elif method in ("picard", "anderson"):
        petsc = ["-gran_nl_method", method, "-gran_fallback", "none", "-gran_max_cuts", "0"]
    else:
        petsc = ["-gran_method", method, "-gran_fallback", "none", "-gran_max_cuts", "0"]
    res = common.run_cli(sc, wd / "run", petsc=petsc, np_=1, timeout=args.timeout,
                         log=wd / "run.log")
    rows = common.read_summary(wd / "run")
    st = common.classify(res)
    if st == "timeout":
        st_show = "stalled"
    else:
        st_show = st
    step0_ok = bool(rows)
    row = {"model": model, "method": method, "nu": nu, "rho_bin": rho, "rho_start": rho_k,
           "d_rho": STEPS[nsteps], "steps_per_compaction": nsteps, "status": st_show,
           "raw_status": st, "reason": common.solver_reason(res["out"]) if res["rc"] else "",
           "step0_converged": step0_ok,
           "step0_its": rows[0]["newton_its"] if rows else float("nan"),
           "its": rows[1]["newton_its"] if len(rows) > 1 else float("nan"),
           "cuts_or_fallback": "" if method != "default" else _cuts(res["out"]),
           "seconds": rows[1]["seconds"] if len(rows) > 1 else float("nan"),
           "wall_s": res["wall"], "rc": res["rc"], "load1": res["load1_after"],
           "residual_at_failure": _failed_residual(res["out"]) if res["rc"] else float("nan"),
           "options": " ".join(petsc), "command": res["cmd"]}
    if not step0_ok and res["rc"] == 3:
        row["reason"] = "step 0 (start state) failed: " + row["reason"]
    return row


def _failed_residual(text):
    import re

    m = re.findall(r"force residual ([0-9.eE+-]+)", text)
    return float(m[-1]) if m else float("nan")


def _cuts(text):
    n = text.count("retrying with increment")
    return f"{n} cuts" if n else ""


def _typed(r):
    """A cells.csv row read back: numbers as numbers (as cell() makes them)."""
    out = dict(r)
    for k in ("nu", "rho_bin", "rho_start", "d_rho", "its", "step0_its", "seconds", "wall_s",
              "residual_at_failure"):
        try:
            out[k] = float(r[k]) if r.get(k) not in (None, "") else float("nan")
        except ValueError:
            pass
    out["steps_per_compaction"] = int(float(r["steps_per_compaction"]))
    return out


def heatmaps(rows, outdir):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["#4caf50", "#ffb300", "#e53935", "#7e57c2", "#bdbdbd"])
    for model, method in sorted({(r["model"], r["method"]) for r in rows}):
        mr = [r for r in rows if r["method"] == method and r["model"] == model]
        name = method if model == "hertz" or method in ("picard", "anderson") else \
            f"{model}_{method}"
        nus = sorted({r["nu"] for r in mr})
        rhos = sorted({r["rho_bin"] for r in mr})
        fig, axs = plt.subplots(1, 2, figsize=(2.0 + 1.0 * len(rhos) * 2, 1.6 + 0.55 * len(nus)),
                                squeeze=False)
        for ax, ns in zip(axs[0], (125, 25)):
            M = np.full((len(nus), len(rhos)), STATUS_CODE["no state"], float)
            for r in mr:
                if r["steps_per_compaction"] != ns:
                    continue
                i, j = nus.index(r["nu"]), rhos.index(r["rho_bin"])
                M[i, j] = STATUS_CODE.get(r["status"], 3)
                txt = (f"{int(r['its'])}" if r["status"] == "converged" and r["its"] == r["its"]
                       else r["status"][:5])
                if r.get("cuts_or_fallback"):
                    txt += "*"
                ax.text(j, i, txt, ha="center", va="center", fontsize=7)
            ax.imshow(M, cmap=cmap, vmin=-0.5, vmax=4.5, aspect="auto")
            ax.set_xticks(range(len(rhos)))
            ax.set_xticklabels([f"{x:.2f}" for x in rhos], fontsize=7)
            ax.set_yticks(range(len(nus)))
            ax.set_yticklabels([f"{x:g}" for x in nus], fontsize=7)
            ax.set_xlabel("rho (start of step)")
            ax.set_ylabel("nu")
            ax.set_title(f"{model} {method}: 1/{ns} of the compaction per step", fontsize=8)
        fig.text(0.01, 0.01, "green converged (number = Newton its), amber stalled, red diverged,"
                 " purple error, grey no state; * = default needed cuts", fontsize=6)
        fig.tight_layout(rect=(0, 0.05, 1, 1))
        fig.savefig(outdir / f"heatmap_{name}.png", dpi=130)
        plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--methods", default=None, help="Hertz x-methods (+ 'default'; '' = none)")
    ap.add_argument("--nl-methods", default=None, help="picard,anderson ('' = none)")
    ap.add_argument("--nus", default=None)
    ap.add_argument("--nl-nus", default=None)
    ap.add_argument("--rhos", default=None)
    ap.add_argument("--nl-rhos", default=None)
    ap.add_argument("--steps", default="125,25")
    ap.add_argument("--timeout", type=int, default=120, help="per cell (s)")
    ap.add_argument("--path-timeout", type=int, default=1500)
    ap.add_argument("--merge", action="store_true",
                    help="keep the cells of other methods, nu or rho bins already in cells.csv")
    args = ap.parse_args()
    q = args.quick
    methods = (args.methods if args.methods is not None else
               ("lm,newtontr,default" if q else ",".join(X_METHODS + ["default"])))
    nus = [float(v) for v in (args.nus or ("0.35,0.45,0.49" if q else "0.3,0.35,0.4,0.45,0.49"))
           .split(",")]
    rhos = [float(v) for v in (args.rhos or ("0.62,0.70,0.80,0.90" if q else
                                             "0.62,0.66,0.70,0.75,0.80,0.85,0.90,0.95,0.98"))
            .split(",")]
    nl_methods = args.nl_methods if args.nl_methods is not None else "anderson,picard"
    nl_nus = [float(v) for v in (args.nl_nus or ("0.35" if q else ",".join(map(str, nus))))
              .split(",")]
    nl_rhos = [float(v) for v in (args.nl_rhos or ("0.62,0.70,0.80" if q else
                                                   "0.62,0.66,0.70,0.75,0.80,0.85,0.90,0.95"))
               .split(",")]
    steps = [int(s) for s in args.steps.split(",")]
    cmd = " ".join(shlex.quote(a) for a in [common.PY] + sys.argv)
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    if args.merge and (OUT / "cells.csv").exists():
        # keep the cells of (model, method, nu, rho bin) not run now
        run_now = {("hertz", m, nu, rho) for m in methods.split(",") if m for nu in nus
                   for rho in rhos} | \
            {("nonlocal", m, nu, rho) for m in (nl_methods.split(",") if nl_methods else [])
             for nu in nl_nus for rho in nl_rhos}
        kept = [r for r in map(_typed, common.read_csv_rows(OUT / "cells.csv"))
                if (r.get("model"), r.get("method"), r["nu"], r["rho_bin"]) not in run_now]
    else:
        kept = []

    def save():
        common.write_csv(OUT / "cells.csv", kept + rows, command=cmd,
                         extra={"cell": "one load step from an equilibrium of the 500 bed; "
                                "-gran_fallback none -gran_max_cuts 0 except method 'default'"})

    hs = states("hertz", 0.35, rhos, args)
    for m in [s for s in methods.split(",") if s]:
        for nu in nus:
            for rho in rhos:
                for ns in steps:
                    if rho not in hs:
                        rows.append({"model": "hertz", "method": m, "nu": nu, "rho_bin": rho,
                                     "steps_per_compaction": ns, "status": "no state",
                                     "reason": "the Hertz compaction did not reach this rho"})
                        continue
                    rows.append(cell(m, "hertz", nu, rho, hs[rho], ns, args))
                    r = rows[-1]
                    print(f"[stab] hertz {m} nu {nu} rho {rho} 1/{ns}: {r['status']} "
                          f"its {r.get('its', '-')} {r.get('reason', '')}", flush=True)
        save()
    for nu in nl_nus if nl_methods else []:
        st = states("nonlocal", nu, nl_rhos, args)
        for m in nl_methods.split(","):
            for rho in nl_rhos:
                for ns in steps:
                    if rho not in st:
                        rows.append({"model": "nonlocal", "method": m, "nu": nu, "rho_bin": rho,
                                     "steps_per_compaction": ns, "status": "no state",
                                     "reason": "the nonlocal compaction did not reach this rho "
                                     "(fold or failure)"})
                        continue
                    rows.append(cell(m, "nonlocal", nu, rho, st[rho], ns, args))
                    r = rows[-1]
                    print(f"[stab] nonlocal {m} nu {nu} rho {rho} 1/{ns}: {r['status']} "
                          f"its {r.get('its', '-')} {r.get('reason', '')}", flush=True)
        save()
    save()
    heatmaps(kept + rows, OUT)
    print(f"[stab] wrote {OUT}")


if __name__ == "__main__":
    main()
