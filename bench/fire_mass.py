#!/usr/bin/env python3
"""FIRE masses: unit masses vs masses = contact stiffness (FIRE preconditioned by diag K).

    .venv/bin/python bench/fire_mass.py --quick                   # N 1000, rho 0.60
    .venv/bin/python bench/fire_mass.py --n 5000 --rho 0.62 --max-it 80000 --jobs 2

A ballistic bed of N spheres (R = 0.125 mm, E 7000, nu 0.35, die radius 5 mm (N/40000)^(1/3))
is compressed affinely along z to rho (the punch's motion without relaxation: a state far from
equilibrium, as after a large punch increment near jamming).  From that state, for each
-gran_fire_mass: FIRE to the approach tolerance 1e-3 (at most --max-it iterations), then the
default method (lm, 1,000 iterations) to -gran_ftol 1e-6.  Recorded: iterations, seconds,
residual, energy every 1,000 FIRE iterations.

Outputs: bench/results/fire/fire_mass.csv, energy.csv, energy.png.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

OUT = common.RESULTS / "fire"
MASSES = ("unit", "stiffness")


def worker(args):
    import petsc4py

    petsc4py.init([sys.argv[0], "-gran_fire_mass", args.mass])
    import numpy as np
    from mpi4py import MPI

    from gran_petsc import options as gopt
    from gran_petsc.bed import Bed
    from gran_petsc.equilibrium import Equilibrium
    from gran_petsc.scene import Material
    from gran_petsc.system import ParticleSystem
    from gran_petsc.walls import Die

    gopt.apply_builtin()
    x, r, rc = common.deposited_bed(args.n, seed=args.seed, verbose=False)
    xc, rc, h = common.compress(x, r, rc, args.rho)
    die = Die(rc, (0.0, 0.0), 0.0, h)
    bed = Bed(x=xc, r=r, species=np.zeros(args.n, int))
    sysm = ParticleSystem(MPI.COMM_WORLD, bed, [Material(7000.0, 0.35)], die.walls(h))
    sysm.rebuild()
    fire = Equilibrium(sysm, method="fire")
    fire.ftol, fire.max_it = 1e-3, args.max_it
    trace = []
    test = fire._reason

    def traced(it):
        if it % 1000 == 0:
            ev = sysm.evaluate()
            trace.append((it, sysm.energy(), ev.residual, ev.f_mean))
        return test(it)

    fire._reason = traced
    t0 = time.perf_counter()
    res = fire.solve()
    t_fire = time.perf_counter() - t0
    ev = sysm.evaluate()
    row = {"n": args.n, "rho": args.rho, "seed": args.seed, "mass": args.mass,
           "fire_converged": int(res.converged), "fire_its": res.iterations,
           "fire_s": t_fire, "fire_residual": res.residual, "energy_end": sysm.energy(),
           "f_mean_end_N": ev.f_mean}
    lm = Equilibrium(sysm)
    t0 = time.perf_counter()
    res = lm.solve()
    row.update(lm_converged=int(res.converged), lm_reason=res.reason, lm_its=res.iterations,
               lm_s=time.perf_counter() - t0, lm_residual=res.residual)
    Path(args.json).write_text(json.dumps({"row": row, "trace": trace}))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--quick", action="store_true", help="N 1000, rho 0.60")
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--rho", type=float, default=0.62)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-it", type=int, default=80000)
    ap.add_argument("--mass", choices=MASSES, default="stiffness")
    ap.add_argument("--jobs", type=int, default=1, help="workers at once (np 1 each)")
    ap.add_argument("--json")
    ap.add_argument("--replot", action="store_true", help="only redraw energy.png from energy.csv")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    if args.replot:
        traces = {}
        for r in common.read_csv_rows(OUT / "energy.csv"):
            traces.setdefault(r["mass"], []).append(
                (int(r["iteration"]), float(r["energy_mJ"]), float(r["residual"]), 0.0))
        return plot(traces, args)
    if args.quick:
        args.n, args.rho, args.max_it = 1000, 0.60, 40000
    common.deposited_bed(args.n, seed=args.seed)     # once, before the workers share it
    work = common.WORK / "fire"
    work.mkdir(parents=True, exist_ok=True)
    procs, rows, traces = [], [], {}
    for mass in MASSES:
        js = work / f"n{args.n}_rho{args.rho}_{mass}.json"
        cmd = [sys.executable, __file__, "--worker", "--n", str(args.n), "--rho", str(args.rho),
               "--seed", str(args.seed), "--max-it", str(args.max_it), "--mass", mass,
               "--json", str(js)]
        procs.append((mass, js, subprocess.Popen(cmd)))
        if len(procs) >= args.jobs:
            procs[0][2].wait()
    for mass, js, p in procs:
        p.wait()
        d = json.loads(js.read_text())
        d["row"]["load1"] = common.load1()
        rows.append(d["row"])
        traces[mass] = d["trace"]
        print(f"[fire] {mass}: {d['row']}", flush=True)
    extra = {"jobs": f"{args.jobs} worker(s) at once, np 1 each"}
    common.write_csv(OUT / "fire_mass.csv", rows, extra=extra)
    common.write_csv(OUT / "energy.csv",
                     [{"mass": m, "iteration": it, "energy_mJ": e, "residual": res,
                       "f_mean_N": f} for m, tr in traces.items() for it, e, res, f in tr],
                     extra=extra)
    plot(traces, args)


def plot(traces, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for m, tr in traces.items():
        it = [t[0] for t in tr]
        ax[0].semilogy(it, [t[1] for t in tr], label=f"masses: {m}")
        ax[1].semilogy(it, [t[2] for t in tr], label=f"masses: {m}")
    ax[0].set(xlabel="FIRE iteration", ylabel="elastic energy (N mm)",
              title=f"N {args.n}, affine to rho {args.rho}")
    ax[1].set(xlabel="FIRE iteration", ylabel="max net force / mean contact force")
    ax[1].axhline(1e-3, color="k", lw=0.5)
    for a in ax:
        a.legend()
    fig.tight_layout()
    fig.savefig(OUT / "energy.png", dpi=120)
    print(f"[fire] wrote {OUT}")


if __name__ == "__main__":
    main()
