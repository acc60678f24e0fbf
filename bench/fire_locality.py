#!/usr/bin/env python3
"""How much of the bed FIRE still works on, along one load step right above jamming.

    .venv/bin/python bench/fire_locality.py --run DIR --load S.h5 --rho RHO \
        --every 500 --csv OUT.csv

The state is bench/jamming_diag.py's (--run, --load, --rho: a kept state compressed affinely
to a load step's rho).  FIRE (the load step's: -gran_method fire, to --ftol) runs from it; every
--every iterations the owned particles are sampled: how many carry a net force above 1e-2,
1e-4 and --ftol of the mean contact force, and how many moved more than 1e-3 and 1e-2 mean
radii since the last sample.  If most of the bed is balanced and still through most of the
iterations, a relaxation on the moving part only (an active set) would cost less per
iteration; if not, only fewer iterations help.  One row per sample to --csv.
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
from gran_petsc.rows import norms  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_state_arguments(ap)
    ap.add_argument("--ftol", type=float, default=1e-6)
    ap.add_argument("--max-it", type=int, default=80000)
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--csv", type=Path, required=True)
    args = ap.parse_args(common.split_petsc_argv(sys.argv[1:])[1])
    comm = MPI.COMM_WORLD
    die, system = common.system_from_arguments(args, comm)
    part = system.part
    eq = Equilibrium(system, method="fire")
    eq.ftol, eq.max_it = args.ftol, args.max_it
    r = system.r_mean
    rows, last = [], {"x": system.x_owned().copy()}
    check = eq._check

    def sampled(it):
        out = check(it)
        if it % args.every == 0 or out[0] != 0:
            ev = out[2]
            x = system.x_owned()
            # no contact force at all: nothing counts as out of balance (as the residual)
            g = norms(ev.grad) / ev.f_mean if ev.f_mean > 0 else np.zeros(len(x))
            d = norms(x - last["x"]) / r
            last["x"] = x.copy()
            counts = part.sum_array([len(g), *((g > t).sum() for t in (1e-2, 1e-4, args.ftol)),
                                     *((d > t).sum() for t in (1e-3, 1e-2))])
            row = dict(zip(("particles", "above_1e-2", "above_1e-4", "above_ftol",
                            "moved_1e-3R", "moved_1e-2R"), (int(c) for c in counts)))
            row.update(iteration=it, residual=out[1])
            rows.append(row)
            log(f"it {it:6d}  residual {out[1]:.3e}  net force above 1e-2 / 1e-4 / "
                f"{args.ftol:g}: {row['above_1e-2']} / {row['above_1e-4']} / "
                f"{row['above_ftol']}  moved > 1e-3 R / 1e-2 R: {row['moved_1e-3R']} / "
                f"{row['moved_1e-2R']} of {row['particles']}")
        return out

    eq._check = sampled
    t = time.perf_counter()
    res = eq.solve()
    log(f"{res.reason} its {res.iterations} residual {res.residual:.3e} "
        f"{time.perf_counter() - t:.1f} s")
    if comm.rank == 0:
        cmd = " ".join(shlex.quote(a) for a in (["mpirun", "-n", str(comm.size)]
                                                if comm.size > 1 else []) + [common.PY]
                       + sys.argv)
        common.write_csv(args.csv, rows, command=cmd,
                         extra={"source": str(args.load), "rho": args.rho})


if __name__ == "__main__":
    main()
