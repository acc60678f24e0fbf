#!/usr/bin/env python3
"""Where the solvers stall right above jamming: relax a paper-study jamming state by stages.

    mpirun -n 2 .venv/bin/python bench/jamming_diag.py --rho 0.6236 \
        --stages fire:1e-4:1000 -log_view
    mpirun -n 2 .venv/bin/python bench/jamming_diag.py --rho 0.63 \
        --stages fire:1e-3:20000,lm:1e-6:300,fire:1e-6:20000,lm:1e-6:300 --save s063.h5

State: the jamming checkpoint (jamming.h5) of a paper-study run (--run, default the 40,000
Hertz nu 0.35 run under bench/work/paper_study/), or (--load) a state written by --save, a
jammed bed (paper_study.py --write-jammed) or a run's checkpoint.h5 (a converged load step),
compressed affinely in z to --rho.  Each stage method:ftol:max_it (fire, lm, or any
-gran_method) runs from where the previous one stopped; one line per stage (converged, reason,
iterations, force residual, p_top, seconds).  At the end: how many particles carry a net force
above 1e-1 ... 1e-6 of the mean contact force, and the ten worst (contacts, height, distance
from the axis): are a few rattlers or the whole bed out of balance?  Appends the stage rows to
--csv (default bench/results/paper_study/jamming_diag.csv) with command, machine and date.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv)

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402
from gran_petsc import observables  # noqa: E402
from gran_petsc.equilibrium import Equilibrium  # noqa: E402
from gran_petsc.parallel import log  # noqa: E402

RUN = common.WORK / "paper_study" / "n40000_hertz_nu0.35"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=RUN, help="paper-study tag directory")
    ap.add_argument("--rho", type=float, required=True)
    ap.add_argument("--stages", required=True, help="method:ftol:max_it,...")
    ap.add_argument("--load", type=Path, help="start from a --save file or a checkpoint.h5, "
                    "not jamming.h5")
    ap.add_argument("--save", type=Path, help="write the final positions here")
    ap.add_argument("--csv", type=Path, default=common.RESULTS / "paper_study" /
                    "jamming_diag.csv")
    args = ap.parse_args(common.split_petsc_argv(sys.argv[1:])[1])
    comm = MPI.COMM_WORLD
    src = args.load or args.run / "run" / "jamming.h5"
    die, system = common.system_at_rho(args.run / "scene.toml", src, args.rho, comm)
    h = die.height0
    rows = []
    for spec in args.stages.split(","):
        method, ftol, max_it = spec.split(":")
        eq = Equilibrium(system, method=method)
        eq.ftol, eq.max_it = float(ftol), int(max_it)
        t = time.perf_counter()
        res = eq.solve()
        sec = time.perf_counter() - t
        ev = system.evaluate()
        p = observables.die_pressures(system, ev, system.wall_forces(ev), die, h)[0]
        log(f"rho {args.rho} {spec}: {res.reason} its {res.iterations} lin "
            f"{res.linear_iterations} residual {res.residual:.3e} p_top {p:.4f} MPa "
            f"{sec:.1f} s")
        rows.append({"date": time.strftime("%Y-%m-%dT%H:%M:%S"), "source": str(src),
                     "rho": args.rho, "np": comm.size, "stage": spec,
                     "converged": int(res.converged), "reason": res.reason,
                     "iterations": res.iterations, "linear_iterations": res.linear_iterations,
                     "residual": res.residual, "p_top": p, "seconds": sec,
                     "ms_per_iteration": 1e3 * sec / max(res.iterations, 1)})
    ev = system.evaluate()
    nc = system.contacts.contact_counts(ev.state)
    part = system.part
    gn = part.allgather_owned(np.linalg.norm(ev.grad, axis=1) / ev.f_mean)
    nc = part.allgather_owned(nc)
    xo = part.allgather_owned(system.x_owned())
    if args.save:
        xa = xo[part.petsc_of_gid]
        if comm.rank == 0:
            with h5py.File(args.save, "w") as f:
                f["x"] = xa
                f.attrs["height"] = h
    if comm.rank != 0:
        return
    print(f"net force / mean contact force ({ev.f_mean:.3e} N), {len(gn)} particles:")
    for t in (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        print(f"  > {t:g}: {int((gn > t).sum())} particles")
    print("  the ten worst: residual, contacts, height above the floor, distance from the axis")
    r_xy = np.hypot(xo[:, 0] - die.center[0], xo[:, 1] - die.center[1])
    for i in np.argsort(gn)[-10:][::-1]:
        print(f"    {gn[i]:.3e}  {int(nc[i])}  {xo[i, 2] - die.bottom:.3f} of {h:.3f} mm  "
              f"{r_xy[i]:.3f} of {die.radius} mm")
    for row in rows:
        row.update({f"n_above_{t:g}": int((gn > t).sum()) for t in (1e-2, 1e-4, 1e-6)})
    old = common.read_csv_rows(args.csv) if args.csv.exists() else []
    cmd = " ".join(shlex.quote(a) for a in (["mpirun", "-n", str(comm.size)] if comm.size > 1
                                            else []) + [common.PY] + sys.argv)
    for row in rows:
        row["command"] = cmd
    common.write_csv(args.csv, old + rows, command=cmd)


if __name__ == "__main__":
    main()
