#!/usr/bin/env python3
"""Issue 7.1: accuracy vs speed of solver configurations (wall time vs error, Pareto front).

    .venv/bin/python bench/accuracy_speed.py --quick       # low window, ~12 configurations
    .venv/bin/python bench/accuracy_speed.py               # low + high windows, all configs
    .venv/bin/python bench/accuracy_speed.py --size 5000   # a 5,000 bed (see below)
    .venv/bin/python bench/accuracy_speed.py --models nonlocal --windows high --merge

Scene (default): the committed jammed 500 bed tests/data/bed_jammed_500.csv, die radius 1.0,
bottom 0, height 2.100134408602151, E 7000, nu 0.35, max_overlap 0.5.
  window "low":  rho 0.62 -> 0.64 (quick: 3 steps to 0.63; full: 6 steps);
  window "high": from the equilibrium near rho 0.84 of a Hertz compaction of the same bed
                 (bench/work/states500/, default solver) -> +0.01 in 3 steps.
  --size 5000:   window "low" (named n5000): a deposited 5,000 bed (die 2.5 mm) equilibrated
                 at rho 0.65 (as in core_bench.py) -> 0.66 in 3 steps; window "high" (n5000_high):
                 the written step nearest rho 0.84 of the Hertz nu 0.35 paper study at that N
                 (bench/paper_study.py --n 5000 --nu 0.35) -> +0.01 in 3 steps.
Each configuration is one `gran-petsc run` with PETSc options on the command line (np 1 by
default, `timeout` per run).  The reference is the same window at -gran_ftol 1e-10 (lm with
its default linear solver; nonlocal: also nonlocal_tol 1e-12).  Errors at the last step:
relative error of the punch pressure p_top, absolute error of Z (bulk), KS distance and L1
histogram distance of the particle-particle f-bar distributions (results.h5 contacts/fbar).
Time = sum of the per-step `seconds` in summary.csv (solver time; process start-up not
included; wall_s also recorded).  Caveat: near jamming the equilibrium is not unique, so a
method can converge tightly to a different equilibrium than the reference; that shows up as
"error" too.

Outputs in bench/results/accuracy_speed/: points.csv (every run), pareto_<window>_<model>.png.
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

OUT = common.RESULTS / "accuracy_speed"
WD = common.WORK / "accuracy_speed"
METHODS = ["lm", "newtontr", "newtontrdc", "newtonls", "ntr", "nls", "fire"]


def configs(model, quick):
    """(name, petsc options, scene extras) of every configuration of a model."""
    out = []
    if model == "hertz":
        # the default path (FIRE to 1e-3, FIRE on to ftol, LM checks), then each method alone
        # from the step's start (-gran_step_start method; FIRE only if it fails)
        for f in ("1e-4", "1e-6", "1e-8"):
            out.append((f"default ftol {f}", ["-gran_ftol", f], {}))
        first = ["-gran_step_start", "method"]
        meths = ["lm", "newtontr", "fire"] if quick else METHODS
        for m in meths:
            for f in ("1e-4", "1e-6", "1e-8"):
                if quick and m == "fire" and f != "1e-4":
                    continue
                out.append((f"{m} ftol {f}", ["-gran_method", m, *first, "-gran_ftol", f], {}))
        pcs = [("jacobi", ["-pc_type", "jacobi"]),
               ("bjacobi+icc", ["-pc_type", "bjacobi", "-sub_pc_type", "icc"]),
               ("gamg", ["-pc_type", "gamg"])]
        for m in (["lm"] if quick else ["lm", "newtontr", "newtonls"]):
            for pname, popts in pcs:
                out.append((f"{m} ftol 1e-6 cg+{pname}",
                            ["-gran_method", m, *first, "-gran_ftol", "1e-6", "-ksp_type", "cg",
                             *popts],
                            {}))
        return out
    # nonlocal: the default path (FIRE: the Hertz equilibrium, then coupled FIRE; the method
    # checks) and one knob of it changed at a time
    out.append(("default", [], {}))
    for t in ((1e-6,) if quick else (1e-6, 1e-8)):
        out.append((f"nltol {t:g}", [], {"nonlocal_tol": t}))
    out.append(("picard", ["-gran_nl_method", "picard"], {}))
    for held in ("sweep", "angles"):
        out.append((f"fire_nl_held {held}", ["-gran_fire_nl_held", held], {}))
    out.append(("fire_nl_every 1", ["-gran_fire_nl_every", "1"], {}))
    out.append(("fire_nl_rtol 0", ["-gran_fire_nl_rtol", "0"], {}))
    if not quick:
        for f in ("1e-4", "1e-8"):
            out.append((f"ftol {f}", ["-gran_ftol", f], {}))
        out.append(("fallback_nonlocal coupled", ["-gran_fallback_nonlocal", "coupled"], {}))
        out.append(("step_start method (lm + jfnk first)", ["-gran_step_start", "method"], {}))
        out.append(("nl_solver outer", ["-gran_nl_solver", "outer"], {}))
    return out


def paper_state(n, rho):
    """The written step nearest rho of the Hertz nu 0.35 paper study at N = n."""
    run = common.WORK / "paper_study" / f"n{n}_hertz_nu0.35" / "run"
    if not (run / "results.h5").exists():
        sys.exit(f"accuracy_speed: the high window at N = {n} starts from {run}: run "
                 f"`bench/paper_study.py --n {n} --nu 0.35` first")
    return common.written_state(run, rho, common.die_radius_for(n))


def windows(args):
    if args.size and args.size != 500:
        w = []
        if "low" in args.windows:
            from core_bench import prepare_equilibrium

            bed, info = prepare_equilibrium(args.size, 0.65, 2, args.timeout * 3)
            w.append(("n%d" % args.size, bed, info["die_radius"], info["height"], info["rho"],
                      info["rho"] + 0.01, 3))
        if "high" in args.windows:
            bed, h, rho = paper_state(args.size, 0.84)
            w.append(("n%d_high" % args.size, bed, common.die_radius_for(args.size), h, rho,
                      rho + 0.01, 3))
        return w
    w = [("low", common.BED500, common.BED500_RADIUS, common.BED500_HEIGHT, 0.62,
          0.63 if args.quick else 0.64, 3 if args.quick else 6)]
    if not args.quick and "high" in args.windows:
        bed, h, rho = common.state500(0.84)
        w.append(("high", bed, common.BED500_RADIUS, h, rho, rho + 0.01, 3))
    return [x for x in w if x[0] in args.windows]


def run_one(win, model, name, petsc, extra, args):
    wname, bed, rc, h, rho0, rho1, steps = win
    tag = "".join(ch if ch.isalnum() else "_" for ch in f"{wname}_{model}_{name}")
    wd = WD / tag
    sc = common.write_scene(wd / "scene.toml", bed_file=bed, die_radius=rc, height=h,
                            final_density=rho1, steps=steps, contact=model, nu=0.35, **extra)
    res = common.run_cli(sc, wd / "run", petsc=petsc, np_=args.np, timeout=args.timeout,
                         log=wd / "run.log")
    rows = common.read_summary(wd / "run")
    ok = res["rc"] == 0 and len(rows) == steps + 1
    row = {"window": wname, "model": model, "config": name, "options": " ".join(petsc)
           + "".join(f" [model] {k}={v}" for k, v in extra.items()),
           "status": common.classify(res), "rc": res["rc"], "steps_done": len(rows),
           "solver_seconds": sum(r["seconds"] for r in rows) if rows else float("nan"),
           "wall_s": res["wall"], "newton_its": sum(r["newton_its"] for r in rows) if rows else 0,
           "max_residual": max(r["residual"] for r in rows) if rows else float("nan"),
           "load1_before": res["load1_before"], "load1_after": res["load1_after"],
           "failure": "" if ok else common.failure_reason(res["out"]), "command": res["cmd"]}
    if rows:
        row["p_top"] = rows[-1]["p_top"]
        row["z_mean"] = rows[-1]["z_mean"]
    return row, (wd / "run" if ok else None), rows


def compare(row, run_dir, rows, ref):
    ref_row, ref_dir, ref_rows, ref_fb = ref
    if run_dir is None:
        return
    from scipy.stats import ks_2samp

    p, pr = rows[-1]["p_top"], ref_rows[-1]["p_top"]
    row["err_p_top_rel"] = abs(p - pr) / abs(pr)
    row["err_p_top_rel_maxsteps"] = max(abs(a["p_top"] - b["p_top"]) / abs(b["p_top"])
                                        for a, b in zip(rows[1:], ref_rows[1:]))
    row["err_z_abs"] = abs(rows[-1]["z_mean"] - ref_rows[-1]["z_mean"])
    fb = common.last_fbar(run_dir)
    row["err_fbar_ks"] = float(ks_2samp(fb, ref_fb).statistic)
    bins = np.linspace(0, max(6.0, fb.max(), ref_fb.max()), 61)
    h1, _ = np.histogram(fb, bins, density=True)
    h2, _ = np.histogram(ref_fb, bins, density=True)
    row["err_fbar_hist_l1"] = float(np.sum(np.abs(h1 - h2)) * (bins[1] - bins[0]))
    row["ref_p_top"] = pr
    row["ref_z_mean"] = ref_rows[-1]["z_mean"]


def pareto(points):
    """Indices of the non-dominated (time, error) points, sorted by time."""
    idx = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], np.inf
    for i in idx:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot(rows, png, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(13, 5.5))
    for ax, key, lab in ((axs[0], "err_p_top_rel", "relative error of p_top (last step)"),
                         (axs[1], "err_fbar_ks", "KS distance of f-bar (pp, last step)")):
        good = [r for r in rows if r.get(key) is not None and r["status"] == "converged"]
        floor = 1e-12
        pts = [(r["solver_seconds"], max(r[key], floor)) for r in good]
        for (t, e), r in zip(pts, good):
            ax.plot(t, e, "o", color="C0", ms=5)
            ax.annotate(r["config"], (t, e), fontsize=5.5, xytext=(3, 2),
                        textcoords="offset points")
        fr = pareto(pts)
        if fr:
            ax.plot([pts[i][0] for i in fr], [pts[i][1] for i in fr], "-", color="C3", lw=1.2,
                    label="Pareto front")
            ax.plot([pts[i][0] for i in fr], [pts[i][1] for i in fr], "o", mfc="none",
                    mec="C3", ms=9)
        bad = [r for r in rows if r["status"] != "converged"]
        ytop = max([p[1] for p in pts] + [1e-2]) * 3
        for r in bad:
            t = r["solver_seconds"] if r["solver_seconds"] == r["solver_seconds"] else r["wall_s"]
            ax.plot(t, ytop, "x", color="k", ms=7)
            ax.annotate(f"{r['config']} ({r['status']})", (t, ytop), fontsize=5.5,
                        rotation=30, xytext=(3, 2), textcoords="offset points")
        if bad:
            ax.plot([], [], "x", color="k", label="failed (plotted at top)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("solver wall time, s (sum of step seconds)")
        ax.set_ylabel(lab + f" (floored at {floor:g})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=130)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer configurations (on the 500 "
                    "bed also only the low window, 3 steps)")
    ap.add_argument("--size", type=int, default=500, help="500 (committed bed) or e.g. 5000")
    ap.add_argument("--models", default=None, help="hertz,nonlocal (default both)")
    ap.add_argument("--windows", default="low,high", type=lambda v: v.split(","),
                    help="which windows (default low,high; --quick on the 500 bed: low)")
    ap.add_argument("--np", type=int, default=1)
    ap.add_argument("--timeout", type=int, default=240, help="per run (s)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows of other models/windows already in points.csv")
    args = ap.parse_args()
    if not set(args.windows) <= {"low", "high"} or (args.quick and args.size == 500
                                                     and "low" not in args.windows):
        ap.error(f"--windows {','.join(args.windows)}: expected low and/or high "
                 "(--quick on the 500 bed: low)")
    cmd = " ".join(shlex.quote(a) for a in [common.PY] + sys.argv)
    models = (args.models or "hertz,nonlocal").split(",")
    # rows of the models not run now are kept: the Hertz and nonlocal halves can run apart
    prev = OUT / "points.csv"
    all_rows = [r for r in (common.read_csv_rows(prev) if prev.exists() else [])
                if r.get("model") not in models or r.get("window") not in
                [w[0] for w in windows(args)]] if args.merge else []

    def save(rows):
        OUT.mkdir(parents=True, exist_ok=True)
        common.write_csv(OUT / "points.csv", rows, command=cmd,
                         extra={"error_definitions": "err_p_top_rel = |p - p_ref|/p_ref at "
                                "the last step; err_z_abs = |Z - Z_ref|; err_fbar_ks = "
                                "two-sample KS statistic of pp f-bar; err_fbar_hist_l1 = "
                                "L1 distance of f-bar densities (61 bins)",
                                "reference": "lm, default KSP/PC, -gran_ftol 1e-10 "
                                "(nonlocal: nonlocal_tol 1e-12)"})

    for win in windows(args):
        for model in models:
            ref_opts = ["-gran_method", "lm", "-gran_ftol", "1e-10"]
            ref_extra = {"nonlocal_tol": 1e-12} if model == "nonlocal" else {}
            rrow, rdir, rrows = run_one(win, model, "reference ftol 1e-10", ref_opts, ref_extra,
                                        args)
            rrow["is_reference"] = 1
            all_rows.append(rrow)
            save(all_rows)
            print(f"[acc] {win[0]} {model} reference: {rrow['status']} "
                  f"{rrow['solver_seconds']:.2f} s", flush=True)
            if rdir is None:
                print(f"[acc] reference failed: {rrow['failure']}")
                continue
            ref = (rrow, rdir, rrows, common.last_fbar(rdir))
            rows = []
            for name, petsc, extra in configs(model, args.quick):
                row, d, srows = run_one(win, model, name, petsc, extra, args)
                compare(row, d, srows, ref)
                rows.append(row)
                save(all_rows + rows)   # a sweep stopped part-way keeps what it measured
                print(f"[acc] {win[0]} {model} {name}: {row['status']} "
                      f"{row['solver_seconds']:.2f} s  err_p {row.get('err_p_top_rel', '-')}",
                      flush=True)
            pts = [(r["solver_seconds"], r.get("err_p_top_rel")) for r in rows
                   if r["status"] == "converged" and r.get("err_p_top_rel") is not None]
            front = pareto(pts)
            names = [r for r in rows if r["status"] == "converged"
                     and r.get("err_p_top_rel") is not None]
            for i in front:
                names[i]["pareto_p_top"] = 1
            all_rows += rows
            plot(rows, OUT / f"pareto_{win[0]}_{model}.png",
                 f"gran-petsc accuracy vs speed: window {win[0]} (rho {win[4]:.4f} -> "
                 f"{win[5]:.4f}, {win[6]} steps), {model}, np {args.np}; reference "
                 f"{rrow['solver_seconds']:.2f} s")
            save(all_rows)
    print(f"[acc] wrote {OUT}")


if __name__ == "__main__":
    main()
