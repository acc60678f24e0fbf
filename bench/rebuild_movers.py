#!/usr/bin/env python3
"""Which particles make the Verlet list rebuild: their displacements at each rebuild.

    .venv/bin/python bench/rebuild_movers.py --run DIR --load S.h5 --rho RHO \
        --method fire --skin 0.2 --max-it 3000 --csv OUT.csv

The state is bench/jamming_diag.py's (--run, --load, --rho: a kept state compressed affinely
to a load step's rho).  The solver (--method, to --ftol, at most --max-it iterations) runs
with the skin --skin mean radii; just before each rebuild the displacements since the last
build are sampled, in units of the skin: the five largest, the 20th and 100th largest, and how
many particles moved more than 1/4, 1/8 and 1/16 of it.  If a handful of particles trigger the
rebuilds while the rest stand still, refreshing only their pairs could replace most rebuilds.
One row per rebuild to --csv, the median, 90th percentile and maximum of each column printed.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv)

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402
from gran_petsc.equilibrium import Equilibrium  # noqa: E402
from gran_petsc.parallel import log  # noqa: E402

COLS = ["top1", "top2", "top3", "top4", "top5", "top20", "top100",
        "n_over_1/4", "n_over_1/8", "n_over_1/16"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_state_arguments(ap)
    ap.add_argument("--method", default="fire")
    ap.add_argument("--skin", type=float, default=0.2, help="in mean radii")
    ap.add_argument("--ftol", type=float, default=1e-3)
    ap.add_argument("--max-it", type=int, default=3000)
    ap.add_argument("--csv", type=Path, required=True)
    args = ap.parse_args(common.split_petsc_argv(sys.argv[1:])[1])
    comm = MPI.COMM_WORLD
    _, system = common.system_from_arguments(args, comm)
    system.margin = args.skin * system.r_mean
    system.rebuild()
    rows = []
    build = system.rebuild

    def sampled_rebuild():
        d = system.part.allgather_owned(system.contacts.nl.displacements(system.x_owned()))
        d = np.sort(d / system.margin)[::-1]
        rows.append(dict(zip(COLS, [*d[:5], d[19], d[99], int((d > 0.25).sum()),
                                    int((d > 0.125).sum()), int((d > 0.0625).sum())])))
        build()

    system.rebuild = sampled_rebuild   # the solvers call it on the instance
    eq = Equilibrium(system, method=args.method)
    eq.ftol, eq.max_it = args.ftol, args.max_it
    t = time.perf_counter()
    res = eq.solve()
    sec = time.perf_counter() - t
    log(f"{args.method} skin {args.skin}: {res.reason} its {res.iterations} residual "
        f"{res.residual:.3e} {sec:.1f} s, {len(rows)} rebuilds")
    if comm.rank != 0 or not rows:
        return
    a = np.array([[r[c] for c in COLS] for r in rows], float)
    print("displacements / skin at a rebuild: " + " ".join(COLS))
    for name, v in (("median", np.median(a, axis=0)), ("p90", np.percentile(a, 90, axis=0)),
                    ("max", a.max(axis=0))):
        print(f"  {name:6s} " + " ".join(f"{x:.3g}" for x in v))
    cmd = " ".join(shlex.quote(s) for s in (["mpirun", "-n", str(comm.size)] if comm.size > 1
                                            else []) + [common.PY] + sys.argv)
    common.write_csv(args.csv, rows, command=cmd,
                     extra={"iterations": res.iterations, "seconds": f"{sec:.1f}"})


if __name__ == "__main__":
    main()
