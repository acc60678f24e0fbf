#!/usr/bin/env python3
"""Issue 7.3: Hertz vs nonlocal vs auto on the same bed.

    .venv/bin/python bench/auto_model.py --quick     # nu 0.35, rho 0.62 -> 0.80, 18 steps
    .venv/bin/python bench/auto_model.py             # nu 0.35, 0.45, rho 0.62 -> 0.95, 33 steps

Three CLI runs per nu on the committed jammed 500 bed (die radius 1, E 7000, default solver,
np 1): [model] contact = hertz, nonlocal, auto (auto_threshold 0.01), the same load steps.
From summary.csv: per step the relative differences |p_NL - p_H| / p_NL of p_top and p_wall
and |Z_NL - Z_H| / Z_NL; the rho at which each first reaches 1 % and 5 % (linear interpolation
between steps; "first" = first crossing, "persistent" = after which it stays above), where
auto switched to nonlocal, auto's own deviation from the nonlocal run, and the time saved
by auto (sum of per-step seconds, nonlocal - auto).  A nonlocal run stops at the fold of
the nonlocal law (exit 3); steps up to there are compared.

Outputs in bench/results/auto_model/: steps.csv (every step of every run), summary.csv
(thresholds and times), compare_nu<nu>.png.

    .venv/bin/python bench/auto_model.py --summaries HERTZ_DIR NONLOCAL_DIR --label L

compares two runs already made (folders holding summary.csv, e.g. the paper study's runs from
one jammed state) step by step the same way, without running anything: L_steps.csv,
L_summary.csv and L.png in bench/results/auto_model/.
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

OUT = common.RESULTS / "auto_model"
WD = common.WORK / "auto_model"


def crossing(rho, d, thr):
    """(first, persistent) rho where d(rho) reaches thr, linearly interpolated."""
    rho, d = np.asarray(rho), np.asarray(d)
    first = pers = float("nan")
    above = d >= thr
    if above.any():
        k = int(np.argmax(above))
        first = _interp(rho, d, k, thr)
        # persistent: last index below thr, then the next one
        below = np.flatnonzero(~above)
        if len(below) == 0:
            pers = rho[0]
        elif below[-1] < len(d) - 1:
            pers = _interp(rho, d, below[-1] + 1, thr)
    return first, pers


def _interp(rho, d, k, thr):
    if k == 0:
        return float(rho[0])
    r0, r1, d0, d1 = rho[k - 1], rho[k], d[k - 1], d[k]
    return float(r0 + (thr - d0) * (r1 - r0) / (d1 - d0)) if d1 != d0 else float(r1)


def run_model(model, nu, final, steps, args):
    wd = WD / f"{model}_nu{nu}_to{final}_s{steps}"
    sc = common.write_scene(wd / "scene.toml", bed_file=common.BED500,
                            die_radius=common.BED500_RADIUS, height=common.BED500_HEIGHT,
                            final_density=final, steps=steps,
                            nu=nu, contact=model, contacts=False,
                            auto_threshold=args.auto_threshold if model == "auto" else None)
    res = common.run_cli(sc, wd / "run", np_=1, timeout=args.timeout, log=wd / "run.log")
    rows = common.read_summary(wd / "run")
    switched = ""
    for ln in res["out"].splitlines():
        if "auto -> nonlocal" in ln:
            switched = ln.strip().split(":")[0]
    return res, rows, switched


def model_gap(H, NL, out):
    """Per common step |NL - H| / NL of p_top, p_wall, z_mean; the crossings and maxima go
    into out.  Returns (rho, {key: relative differences})."""
    n = min(len(H), len(NL))
    rho = np.array([H[k]["rho"] for k in range(n)])
    diffs = {}
    for key in ("p_top", "p_wall", "z_mean"):
        d = np.array([abs(NL[k][key] - H[k][key]) / abs(NL[k][key]) for k in range(n)])
        diffs[key] = d
        for thr in (0.01, 0.05):
            f, p = crossing(rho, d, thr)
            out[f"rho_{key}_{int(thr * 100)}pct_first"] = f
            out[f"rho_{key}_{int(thr * 100)}pct_persistent"] = p
        out[f"max_reldiff_{key}"] = float(d.max()) if n else float("nan")
    return rho, diffs


def plot_compare(runs, rho, diffs, title, path, switch_rho=float("nan")):
    """p_top and Z per run ({model: rows}) and the relative differences against rho."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(14, 4))
    for model, rows in runs.items():
        st = {"hertz": "-", "nonlocal": "--", "auto": ":"}[model]
        axs[0].plot([r["rho"] for r in rows], [r["p_top"] for r in rows], st, label=model)
        axs[1].plot([r["rho"] for r in rows], [r["z_mean"] for r in rows], st, label=model)
    for key in diffs:
        axs[2].semilogy(rho, np.maximum(diffs[key], 1e-6), label=key)
    for thr in (0.01, 0.05):
        axs[2].axhline(thr, color="k", lw=0.7, ls=":")
    if switch_rho == switch_rho:
        for a in axs:
            a.axvline(switch_rho, color="grey", lw=0.7)
    axs[0].set_ylabel("p_top (MPa)")
    axs[1].set_ylabel("Z (bulk)")
    axs[2].set_ylabel("|nonlocal - hertz| / nonlocal")
    for a in axs:
        a.set_xlabel("rho")
        a.legend(fontsize=7)
        a.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def from_summaries(hertz_dir, nonlocal_dir, label, cmd):
    """The comparison of two finished (or partial) runs from their summary.csv files."""
    runs = {}
    for model, d in (("hertz", hertz_dir), ("nonlocal", nonlocal_dir)):
        rows = common.read_summary(d)
        if not rows:
            raise SystemExit(f"auto_model: no summary.csv in {d}")
        runs[model] = rows
    H, NL = runs["hertz"], runs["nonlocal"]
    n = min(len(H), len(NL))
    # one load path: the same rho at every common step, or the comparison means nothing
    if any(abs(H[k]["rho"] - NL[k]["rho"]) > 1e-9 for k in range(n)):
        raise SystemExit("auto_model: the two runs do not share their load steps (rho differs)")
    out = {"label": label, "hertz": str(hertz_dir), "nonlocal": str(nonlocal_dir),
           "common_steps": n, "last_rho": float(H[n - 1]["rho"]) if n else float("nan")}
    rho, diffs = model_gap(H, NL, out)
    for model, rows in runs.items():
        out[f"{model}_steps_done"] = len(rows) - 1
        out[f"{model}_seconds_common"] = sum(r["seconds"] for r in rows[:n])
    steps = [{"step": int(H[k]["step"]), "rho": rho[k],
              **{f"{m}_{key}": runs[m][k][key] for m in runs for key in diffs},
              **{f"reldiff_{key}": diffs[key][k] for key in diffs}} for k in range(n)]
    OUT.mkdir(parents=True, exist_ok=True)
    common.write_csv(OUT / f"{label}_steps.csv", steps, command=cmd)
    common.write_csv(OUT / f"{label}_summary.csv", [out], command=cmd,
                     extra={"note": "relative differences are |nonlocal - hertz| / nonlocal "
                            "per load step; z_mean is the bulk Z of summary.csv"})
    plot_compare(runs, rho, diffs, f"{label}: hertz vs nonlocal, {n} common steps",
                 OUT / f"{label}.png")
    print(f"[auto] {label}: {n} common steps to rho {out['last_rho']:.4f}; wrote "
          f"{OUT / label}_{{steps,summary}}.csv, {label}.png")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--nus", default=None)
    ap.add_argument("--final", type=float, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--auto-threshold", type=float, default=0.01)
    ap.add_argument("--timeout", type=int, default=1500)
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows of other nu already in steps.csv / summary.csv")
    ap.add_argument("--summaries", nargs=2, metavar=("HERTZ_DIR", "NONLOCAL_DIR"),
                    help="compare two runs already made (folders with summary.csv); runs "
                    "nothing")
    ap.add_argument("--label", help="with --summaries: the output files' name")
    args = ap.parse_args()
    if args.summaries:
        if not args.label:
            ap.error("--summaries needs --label")
        from_summaries(*args.summaries, args.label,
                       " ".join(shlex.quote(a) for a in [common.PY] + sys.argv))
        return
    nus = [float(v) for v in (args.nus or ("0.35" if args.quick else "0.35,0.45")).split(",")]
    final = args.final or (0.80 if args.quick else 0.95)
    steps = args.steps or int(round((final - 0.62) / 0.01))
    cmd = " ".join(shlex.quote(a) for a in [common.PY] + sys.argv)
    OUT.mkdir(parents=True, exist_ok=True)
    step_rows, summ = [], []
    if args.merge:   # keep the rows of the other nu already written
        for name, lst in (("steps.csv", step_rows), ("summary.csv", summ)):
            if (OUT / name).exists():
                lst += [r for r in common.read_csv_rows(OUT / name)
                        if float(r["nu"]) not in nus]
    for nu in nus:
        runs = {}
        for model in ("hertz", "nonlocal", "auto"):
            res, rows, sw = run_model(model, nu, final, steps, args)
            runs[model] = (res, rows, sw)
            for r in rows:
                step_rows.append({"nu": nu, "run": model, **{k: r.get(k) for k in (
                    "step", "rho", "p_top", "p_wall", "z_mean", "newton_its", "seconds", "model",
                    "nl_sweeps", "gamma_nl_max", "residual")}})
            print(f"[auto] nu {nu} {model}: rc {res['rc']} {len(rows)} steps "
                  f"{sum(r['seconds'] for r in rows):.1f} s {sw}", flush=True)
        H, NL, A = (runs[m][1] for m in ("hertz", "nonlocal", "auto"))
        out = {"nu": nu, "final_density": final, "steps": steps, "d_rho": (final - 0.62) / steps}
        rho, diffs = model_gap(H, NL, out)
        for k in range(len(rho)):
            for key in diffs:
                step_rows.append({"nu": nu, "run": "reldiff nonlocal-hertz", "step": k,
                                  "rho": rho[k], key: diffs[key][k]})
        m = min(len(A), len(NL))
        if m:
            out["auto_max_reldiff_p_top_vs_nonlocal"] = max(
                abs(A[k]["p_top"] - NL[k]["p_top"]) / abs(NL[k]["p_top"]) for k in range(m))
            out["auto_max_reldiff_z_vs_nonlocal"] = max(
                abs(A[k]["z_mean"] - NL[k]["z_mean"]) / abs(NL[k]["z_mean"]) for k in range(m))
        sw_rows = [r for r in A if r.get("model") == "nonlocal"]
        out["auto_switch_rho"] = sw_rows[0]["rho"] if sw_rows else float("nan")
        out["auto_switch_msg"] = runs["auto"][2]
        for model in ("hertz", "nonlocal", "auto"):
            res, rows, _ = runs[model]
            out[f"{model}_rc"] = res["rc"]
            out[f"{model}_steps_done"] = len(rows) - 1
            out[f"{model}_last_rho"] = rows[-1]["rho"] if rows else float("nan")
            out[f"{model}_seconds"] = sum(r["seconds"] for r in rows)
            out[f"{model}_seconds_common"] = sum(r["seconds"] for r in rows[:m])
            out[f"{model}_load1"] = res["load1_after"]
            out[f"{model}_command"] = res["cmd"]
        out["time_saved_by_auto_s"] = out["nonlocal_seconds_common"] - out["auto_seconds_common"]
        base = out["nonlocal_seconds_common"]
        out["time_saved_by_auto_frac"] = (out["time_saved_by_auto_s"] / base
                                          if base else float("nan"))
        summ.append(out)
        plot_compare({m: runs[m][1] for m in ("hertz", "nonlocal", "auto")}, rho, diffs,
                     f"500 bed, nu {nu}: hertz vs nonlocal vs auto (grey: auto switch)",
                     OUT / f"compare_nu{nu}.png", out["auto_switch_rho"])
    common.write_csv(OUT / "steps.csv", step_rows, command=cmd)
    common.write_csv(OUT / "summary.csv", summ, command=cmd,
                     extra={"note": "relative differences are |nonlocal - hertz| / nonlocal "
                            "per load step; near jamming the equilibria are not unique, so "
                            "'first' crossings at low rho can be path noise"})
    print(f"[auto] wrote {OUT}")


if __name__ == "__main__":
    main()
