#!/usr/bin/env python3
"""Matrix format and preconditioner of the LM steps, on real load steps of the paper's scene.

    .venv/bin/python bench/matrix_pc.py                     # 5,000 spheres, 3 steps, np 2
    .venv/bin/python bench/matrix_pc.py --np 1 --variants aij_jacobi,baij_sor

State: step --step (default 20, rho 0.676) of the 5,000-sphere Hertz paper study
(bench/paper_study.py --n 5000; its run directory under bench/work/ must exist).  From there
the CLI runs --steps load steps of the study's size (d rho = (1 - rho_jam)/125) with each
variant's options and -log_view.  Variants (matrix type x CG preconditioner; the LM method
and all else default):

    aij_jacobi     -gran_mat_type aij  -pc_type jacobi    (the defaults before 2026-12-14)
    baij_jacobi    -gran_mat_type baij -pc_type jacobi
    aij_sor        -gran_mat_type aij  -pc_type sor
    baij_sor       -gran_mat_type baij -pc_type sor       (the defaults since)
    baij_pbjacobi  -gran_mat_type baij -pc_type pbjacobi

Equilibria right above jamming are not unique: the variants may take different paths (the
Newton iterations differ), so the cost per LM iteration is the fair comparison, besides the
total.  Writes bench/results/matrix_pc/matrix_pc.csv (one row per variant: wall time,
lm_its = the summary's newton_its, i.e. LM plus FIRE-fallback iterations, ms_per_it =
step time / lm_its, and GranSolve's event counts and times: KSPSolve, MatMult, GranAssembly
(its count is the number of LM iterations: one assembly each), GranContactDetect,
GranContactEval), headed by command, machine, date and commit.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402
from core_bench import parse_log_view  # noqa: E402

OUT = common.RESULTS / "matrix_pc"
WD = common.WORK / "matrix_pc"
VARIANTS = {
    "aij_jacobi": ["-gran_mat_type", "aij", "-pc_type", "jacobi"],
    "baij_jacobi": ["-gran_mat_type", "baij", "-pc_type", "jacobi"],
    "aij_sor": ["-gran_mat_type", "aij", "-pc_type", "sor"],
    "baij_sor": ["-gran_mat_type", "baij", "-pc_type", "sor"],
    "baij_pbjacobi": ["-gran_mat_type", "baij", "-pc_type", "pbjacobi"],
}
EVENTS = ("KSPSolve", "MatMult", "GranAssembly", "GranContactDetect", "GranContactEval")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default=str(common.WORK / "paper_study" / "n5000_hertz_nu0.35"
                                         / "run"), help="run directory to start from")
    ap.add_argument("--step", type=int, default=20)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--np", type=int, default=2, dest="np_")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--timeout", type=float, default=1800)
    args = ap.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variant(s) {', '.join(bad)}; known: {', '.join(VARIANTS)}")
    if not (Path(args.run) / "results.h5").exists():
        ap.error(f"{args.run}: no results.h5 (run bench/paper_study.py --n 5000 first)")

    rows_run = common.read_summary(args.run)
    rho_jam = rows_run[0]["rho"]
    x, r, rho = common.state_from_run(args.run, args.step)
    n = len(r)
    rc = common.die_radius_for(n)
    h = common.height_for(r, rc, rho)
    d_rho = (1.0 - rho_jam) / 125
    bed = common.write_bed_csv(WD / f"bed_n{n}_step{args.step}.csv", x, r)
    scene = common.write_scene(WD / "scene.toml", bed_file=bed, die_radius=rc, height=h,
                               final_density=rho + args.steps * d_rho, steps=args.steps,
                               output_every=1000, contacts=False)
    rows = []
    for name in names:
        res = common.run_cli(scene, WD / f"run_{name}", petsc=[*VARIANTS[name], "-log_view"],
                             np_=args.np_, timeout=args.timeout, log=WD / f"run_{name}.log")
        summ = common.read_summary(WD / f"run_{name}")
        _stages, events = parse_log_view(res["out"])
        its = int(sum(s_["newton_its"] for s_ in summ))
        step_s = sum(s_["seconds"] for s_ in summ)
        row = {"variant": name, "options": " ".join(VARIANTS[name]), "n": n, "np": args.np_,
               "rho0": round(rho, 6), "d_rho": d_rho, "steps_done": len(summ) - 1,
               "rc": res["rc"], "wall_s": round(res["wall"], 2), "step_s": round(step_s, 2),
               "lm_its": its, "ms_per_it": round(1e3 * step_s / its, 2) if its else "",
               "load1_before": res["load1_before"], "load1_after": res["load1_after"]}
        for ev in EVENTS:
            cnt, t = events.get(("GranSolve", ev), (0, 0.0))
            row[f"{ev}_count"], row[f"{ev}_s"] = cnt, t
        rows.append(row)
        print(f"{name:14s} rc {res['rc']}  {step_s:7.1f} s in steps  {its:5d} its  "
              f"{row['ms_per_it']} ms/it (LM+FIRE)  {row['GranAssembly_count']} LM its  "
              f"KSP {row['KSPSolve_s']:.1f} s  assembly "
              f"{row['GranAssembly_s']:.1f} s  detection {row['GranContactDetect_s']:.1f} s",
              flush=True)
    common.write_csv(OUT / "matrix_pc.csv", rows, command=shlex.join(["bench/matrix_pc.py",
                                                                      *sys.argv[1:]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
