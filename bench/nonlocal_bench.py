#!/usr/bin/env python3
"""Nonlocal benchmark: cost of one gamma_NL sweep, sweeps per evaluation (Picard vs Anderson),
and the cost of a nonlocal load step relative to a Hertz one.

    .venv/bin/python bench/nonlocal_bench.py --quick            # N = 1000, 5000; 500-bed CLI
    .venv/bin/python bench/nonlocal_bench.py --sizes 1000,5000,20000,40000
    mpirun -n 2 .venv/bin/python bench/nonlocal_bench.py --worker --n 5000 --json out.json

Part A (in-process, np 1 by default): beds of N spheres (R = 0.125 mm, ballistic deposition,
die radius 5 mm (N/40000)^(1/3)) compressed AFFINELY AND ISOTROPICALLY (positions and die
scaled about the die axis at the floor) to rho = 0.65, 0.8, 0.9: compressed states, not
equilibria.  For each state and -gran_nl_method picard / anderson, a NonlocalModel
({"nonlocal_tol": 1e-10, "auto_threshold": 0.01, "nonlocal_scale": 1.0}) is attached and:
  * cold solve: NonlocalModel.solve from gamma_NL = 0 (sweeps_last, seconds);
  * warm solve: from the converged gamma_NL after a small random move (1e-3 R rms, like a
    late Newton step): sweeps, seconds;
  * one sweep: the map _G timed directly (median of reps); triplets_s: the triplet
    structure and sweep matrix built from scratch (after a list rebuild or a reach
    change); matrix_s: the matrix alone at a new position (what each solve does once).
Part B (CLI, the committed 500 bed, E 7000, nu 0.35): load steps of d_rho = 1/125 of the
compaction from equilibria at rho 0.62 (the jammed bed) and ~0.80 (a Hertz compaction of it),
hertz vs nonlocal (anderson, picard): mean seconds per load step excluding step 0 (which
re-equilibrates with gamma_NL), ratio nonlocal / hertz (target <= 2).

Outputs: bench/results/nonlocal/sweeps.csv, sweep_time.png, loadstep.csv.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

OUT = common.RESULTS / "nonlocal"
E, NU = 7000.0, 0.35
SNES_TYPE = {"picard": "nrichardson", "anderson": "anderson", "ngmres": "ngmres"}
D_RHO = (1.0 - 0.59) / 125


def worker(args, petsc_argv):
    import petsc4py

    petsc4py.init([sys.argv[0]] + petsc_argv)
    import numpy as np
    from mpi4py import MPI
    from petsc4py import PETSc

    from gran_petsc import options as gopt
    from gran_petsc.bed import Bed
    from gran_petsc.nonlocal_model import NonlocalFold, NonlocalModel
    from gran_petsc.scene import Material
    from gran_petsc.system import ParticleSystem
    from gran_petsc.walls import Die

    comm = MPI.COMM_WORLD
    opts = PETSc.Options()
    opts.setValue("gran_nl_max_sweeps", str(args.max_sweeps))
    gopt.apply_builtin()
    rows = []
    for rho in [float(v) for v in args.rhos.split(",")]:
        data = None
        if comm.rank == 0:
            x, r, rc = common.deposited_bed(args.n, seed=args.seed)
            x, rc, h = common.compress(x, r, rc, rho, mode=args.compress)
            data = (x, r, rc, h)
        x, r, rc, h = comm.bcast(data, root=0)
        bed = Bed(x=x, r=r, species=np.zeros(len(r), np.int64))
        die = Die(rc, (0.0, 0.0), 0.0, h)
        for method in args.methods.split(","):
            opts.setValue("gran_nl_method", method)
            opts.setValue("gran_nl_snes_type", SNES_TYPE[method])
            system = ParticleSystem(comm, bed, [Material(E, NU)], die.walls(h),
                                    skin=gopt.get_real("gran_skin"))
            nl = NonlocalModel(system, {"nonlocal_tol": args.nonlocal_tol,
                                        "auto_threshold": 0.01, "nonlocal_scale": 1.0})
            system.nonlocal_model = nl
            system.rebuild()
            c = system.contacts
            xl = system.halo.gather(system.X)
            geom = c.geometry(xl, system.walls)
            row = {"n": args.n, "np": comm.size, "rho": rho, "compress": args.compress,
                   "method": method, "nonlocal_tol": args.nonlocal_tol,
                   "max_sweeps": args.max_sweeps}
            # cold solve
            nl.gamma_nl[:] = 0.0
            nl.gamma_nl_w[:] = 0.0
            comm.Barrier()
            t0 = time.perf_counter()
            status = "converged"
            try:
                nl.solve(system, xl, geom)
            except NonlocalFold:
                status = f"not converged ({nl._snes.getConvergedReason()})"
            comm.Barrier()
            t_cold = time.perf_counter() - t0
            row.update(status_cold=status, sweeps_cold=nl.sweeps_last, seconds_cold=t_cold,
                       seconds_per_sweep_cold=t_cold / max(1, nl.sweeps_last))
            # triplets and one sweep, timed directly
            tt, tm = [], []
            for _ in range(args.reps):
                nl._st = None             # structure (per list / reach change) + matrix
                t0 = time.perf_counter()
                nl._M = nl._matrix(system, geom)
                tt.append(time.perf_counter() - t0)
            for _ in range(args.reps):    # matrix alone: what each new position costs
                t0 = time.perf_counter()
                nl._M = nl._matrix(system, geom)
                tm.append(time.perf_counter() - t0)
            g = nl._g.getArray(readonly=True).copy()
            tg = []
            for _ in range(args.reps):
                comm.Barrier()
                t0 = time.perf_counter()
                nl._G(g)
                comm.Barrier()
                tg.append(time.perf_counter() - t0)
            act = system.part.sum_array([float(c.m), float(len(c.wp)), float(nl._M.nnz)])
            gmax = system.part.max(float(np.abs(nl.gamma_nl).max(initial=0.0)))
            row.update(triplets_s=float(np.median(tt)), matrix_s=float(np.median(tm)),
                       sweep_G_s=float(np.median(tg)),
                       sweep_G_min_s=min(tg), pp_candidates=act[0], pw_candidates=act[1],
                       triplets=act[2], gamma_nl_max_over_R=gmax / system.r_mean)
            # warm solves after small moves (every particle, by gid, the same on all ranks)
            g_conv = (nl.gamma_nl.copy(), nl.gamma_nl_w.copy())
            for mv in ([float(v) for v in args.move.split(",")] if status == "converged"
                       else []):
                nl.gamma_nl, nl.gamma_nl_w = g_conv[0].copy(), g_conv[1].copy()
                rs = np.random.default_rng(11)
                d_all = rs.normal(size=(system.part.n_total, 3)) * (
                    mv * system.r_mean / np.sqrt(3))
                x2 = xl + d_all[system.halo.gid]
                geom2 = c.geometry(x2, system.walls)
                comm.Barrier()
                t0 = time.perf_counter()
                st2 = "converged"
                try:
                    nl.solve(system, x2, geom2)
                except NonlocalFold:
                    st2 = "not converged"
                comm.Barrier()
                t_warm = time.perf_counter() - t0
                row.update({f"status_warm_{mv:g}": st2, f"sweeps_warm_{mv:g}": nl.sweeps_last,
                            f"seconds_warm_{mv:g}": t_warm})
            row["load1"] = common.load1()
            rows.append(row)
            if comm.rank == 0:
                print(json.dumps({k: row.get(k) for k in ("n", "rho", "method", "status_cold",
                                                          "sweeps_cold", "sweep_G_s",
                                                          "sweeps_warm_0.001", "load1")}),
                      flush=True)
            nl.destroy()
            system.nonlocal_model = None
            system.K.destroy()
            system.halo.destroy()
            opts.delValue("gran_nl_snes_type")
    if comm.rank == 0:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))


def run_worker(n, args):
    js = common.WORK / "nonlocal" / f"sweeps_n{n}_np{args.np}.json"
    cmd = [common.PY, str(HERE / "nonlocal_bench.py"), "--worker", "--n", str(n),
           "--json", str(js), "--rhos", args.rhos, "--methods", args.methods,
           "--reps", str(args.reps), "--max-sweeps", str(args.max_sweeps),
           "--compress", args.compress, "--nonlocal-tol", str(args.nonlocal_tol),
           "--move", args.move]
    if args.np > 1:
        cmd = ["mpirun", "-n", str(args.np)] + cmd
    cmd = ["timeout", "-k", "10", str(args.timeout)] + cmd
    if js.exists():
        js.unlink()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, **common.MPI_ENV))
    print(f"[nonlocal] n={n}: rc {p.returncode}, {time.perf_counter() - t0:.1f} s, "
          f"load {common.load1():.2f}", flush=True)
    if p.returncode != 0 or not js.exists():
        print(p.stdout[-2000:], p.stderr[-3000:])
        return [{"n": n, "np": args.np, "error": f"rc {p.returncode}"}]
    rows = json.loads(js.read_text())
    for r in rows:
        r["command"] = " ".join(shlex.quote(c) for c in cmd)
    return rows


def plot_sweeps(rows, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(10, 4))
    for method, mk in (("picard", "o-"), ("anderson", "s--")):
        for rho in sorted({r["rho"] for r in rows if "rho" in r}):
            pts = sorted((r["n"], r["sweep_G_s"], r.get("sweeps_cold", 0)) for r in rows
                         if r.get("method") == method and r.get("rho") == rho)
            if not pts:
                continue
            axs[0].loglog([p[0] for p in pts], [p[1] for p in pts], mk,
                          label=f"{method} rho {rho}")
            axs[1].semilogx([p[0] for p in pts], [p[2] for p in pts], mk,
                            label=f"{method} rho {rho}")
    axs[0].axhline(0.3, color="k", lw=0.8, ls=":", label="target 0.3 s (40k)")
    axs[0].set_xlabel("N")
    axs[0].set_ylabel("seconds per gamma_NL sweep (_G)")
    axs[1].set_xlabel("N")
    axs[1].set_ylabel("sweeps, cold solve from gamma_NL = 0")
    for a in axs:
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=6)
    fig.suptitle("gamma_NL sweeps, affine isotropic states, np 1")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def loadstep_part(args, cmd):
    """CLI: hertz vs nonlocal load steps on the 500 bed from equilibria at 0.62 and ~0.80."""
    rows = []
    starts = [("jammed 0.62", common.BED500, common.BED500_HEIGHT, 0.62)]
    if not args.quick:
        bed, h, rho = common.state500(0.80)
        starts.append((f"hertz eq {rho:.3f}", bed, h, rho))
    k = args.load_steps
    for label, bed, h, rho0 in starts:
        rho0 = common.rho_of(common.read_bed_csv(bed)[1], common.BED500_RADIUS, h)
        for model, method in (("hertz", None), ("nonlocal", "anderson"), ("nonlocal", "picard")):
            wd = common.WORK / "nonlocal" / f"step_{label.split()[-1]}_{model}_{method}"
            sc = common.write_scene(wd / "scene.toml", bed_file=bed,
                                    die_radius=common.BED500_RADIUS, height=h,
                                    final_density=rho0 + k * D_RHO, steps=k, contact=model,
                                    nu=NU, contacts=False)
            pet = [] if method is None else ["-gran_nl_method", method]
            res = common.run_cli(sc, wd / "run", petsc=pet, np_=args.cli_np,
                                 timeout=args.step_timeout, log=wd / "run.log")
            srows = common.read_summary(wd / "run")
            later = [r for r in srows if r["step"] >= 1]
            row = {"start": label, "rho0": rho0, "d_rho": D_RHO, "steps": k, "model": model,
                   "nl_method": method or "", "np": args.cli_np, "status": common.classify(res),
                   "rc": res["rc"], "steps_done": len(later),
                   "step0_seconds": srows[0]["seconds"] if srows else float("nan"),
                   "mean_step_seconds": (sum(r["seconds"] for r in later) / len(later)
                                         if later else float("nan")),
                   "mean_newton_its": (sum(r["newton_its"] for r in later) / len(later)
                                       if later else float("nan")),
                   "mean_nl_sweeps": (sum(r.get("nl_sweeps", 0) or 0 for r in later) / len(later)
                                      if later and model != "hertz" else 0),
                   "p_top_last": later[-1]["p_top"] if later else float("nan"),
                   "wall_s": res["wall"], "load1_before": res["load1_before"],
                   "load1_after": res["load1_after"], "command": res["cmd"]}
            rows.append(row)
            print(f"[nonlocal] {label} {model} {method}: {row['status']} "
                  f"{row['mean_step_seconds']:.3g} s/step", flush=True)
    for r in rows:
        base = [b for b in rows if b["start"] == r["start"] and b["model"] == "hertz"]
        if base and base[0]["mean_step_seconds"] > 0:
            r["ratio_to_hertz"] = r["mean_step_seconds"] / base[0]["mean_step_seconds"]
    common.write_csv(OUT / "loadstep.csv", rows, command=cmd,
                     extra={"target": "nonlocal load step <= 2x a Hertz one",
                            "note": "step 0 (re-equilibration from the start state) excluded"})


def main():
    petsc_argv, mine = common.split_petsc_argv(sys.argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", "--sizes", dest="sizes", default=None)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--np", type=int, default=1, help="ranks of part A (target is np 1)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rhos", default="0.65,0.8,0.9")
    ap.add_argument("--methods", default="picard,anderson")
    ap.add_argument("--compress", default="isotropic", choices=["uniaxial", "isotropic"])
    ap.add_argument("--nonlocal-tol", type=float, default=1e-10)
    ap.add_argument("--max-sweeps", type=int, default=1000)
    ap.add_argument("--move", default="1e-3,1e-6", help="warm-start moves, rms / R")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--json", default=str(common.WORK / "nonlocal" / "sweeps.json"))
    ap.add_argument("--timeout", type=int, default=1200)
    ap.add_argument("--no-sweeps", action="store_true", help="skip part A")
    ap.add_argument("--no-loadstep", action="store_true", help="skip part B")
    ap.add_argument("--load-steps", type=int, default=3)
    ap.add_argument("--cli-np", type=int, default=1)
    ap.add_argument("--step-timeout", type=int, default=600)
    args = ap.parse_args(mine)
    if args.worker:
        return worker(args, petsc_argv)
    if args.sizes is None:
        args.sizes = "1000,5000" if args.quick else "1000,5000,20000,40000"
    OUT.mkdir(parents=True, exist_ok=True)
    cmd = " ".join(shlex.quote(a) for a in [common.PY] + sys.argv)
    if not args.no_sweeps:
        rows = []
        for n in [int(s) for s in args.sizes.split(",")]:
            common.deposited_bed(n)
            rows += run_worker(n, args)
        common.write_csv(OUT / "sweeps.csv", rows, command=cmd,
                         extra={"states": "affine isotropic compression of a deposited bed "
                                "(not equilibria)", "target": "<= 0.3 s per sweep at np 1, 40k"})
        plot_sweeps([r for r in rows if "error" not in r], OUT / "sweep_time.png")
    if not args.no_loadstep:
        loadstep_part(args, cmd)
    print(f"[nonlocal] wrote {OUT}")


if __name__ == "__main__":
    main()
