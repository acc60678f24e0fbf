#!/usr/bin/env python3
"""Which particles make FIRE rebuild its Verlet list in a load step, and how far the bed moves.

    .venv/bin/python bench/fire_trace.py SCENE CHECKPOINT RHO [--ftol 1e-3] [--max-it 20000]

The state: a run's checkpoint.h5 (or bench/checkpoint_at_step.py's) compressed affinely in z
to RHO, as the load step's predictor does; then FIRE to --ftol, np 1.  At each list rebuild
the three particles farthest from their place at the build are recorded (displacement in mean
radii, contacts, height, distance from the axis, displacement since the step's start).  At the
end: how many distinct particles triggered rebuilds, and the distribution of the displacement
from the step's start over the bed: a rearrangement of a few, or of the whole bed?
"""

import argparse
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv[:1])

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from gran_petsc.equilibrium import Equilibrium  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("checkpoint")
    ap.add_argument("rho", type=float)
    ap.add_argument("--ftol", type=float, default=1e-3)
    ap.add_argument("--max-it", type=int, default=20000)
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        sys.exit("fire_trace: np 1 only (it reads the owned rows as the whole bed)")
    die, s = common.system_at_rho(a.scene, a.checkpoint, a.rho, comm)
    h = die.height0
    R = s.r_mean
    x_start = s.x_owned().copy()
    rec = []
    rebuild = s.rebuild

    def traced_rebuild():
        xo = s.x_owned()
        d = np.linalg.norm(xo - s.contacts.nl.x_ref, axis=1)
        nc = s.contacts.contact_counts(s.evaluate().state)
        i = np.argsort(d)[-3:][::-1]
        rec.append({"d": d[i] / R, "nc": nc[i], "z": xo[i, 2] - die.bottom,
                    "r": np.hypot(xo[i, 0] - die.center[0], xo[i, 1] - die.center[1]),
                    "gid": s.part.owned_gid[i],
                    "since_start": np.linalg.norm(xo[i] - x_start[i], axis=1) / R,
                    "median": np.median(d) / R})
        rebuild()

    s.rebuild = traced_rebuild
    eq = Equilibrium(s, method="fire")
    eq.ftol, eq.max_it = a.ftol, a.max_it
    t, builds0 = time.perf_counter(), s.rebuilds
    res = eq.solve()
    clipped, downhill = eq.solver.counts
    rebuilds = s.rebuilds - builds0
    print(f"FIRE: {res.reason}, {res.iterations} iterations, residual {res.residual:.3e}, "
          f"{time.perf_counter() - t:.1f} s; clipped {clipped}, downhill {downhill}, "
          f"rebuilds {rebuilds}")
    gids = np.concatenate([r["gid"] for r in rec]) if rec else np.empty(0, int)
    u, c = np.unique(gids, return_counts=True)
    top = sorted(zip(c.tolist(), u.tolist()))[-5:][::-1]
    print(f"{len(u)} distinct particles among the 3 farthest at the rebuilds; most often "
          f"(times, gid): {top}")
    print("every n-th rebuild: the farthest particle's displacement since the build (R), "
          "contacts, height, distance from the axis (mm), since the step's start (R); the "
          "bed's median since the build")
    for r in rec[:: max(1, len(rec) // 12)]:
        print(f"  {r['d'][0]:.3f}  {int(r['nc'][0])}  z {r['z'][0]:.2f} of {h:.2f}  "
              f"r {r['r'][0]:.2f} of {die.radius}  {r['since_start'][0]:.2f}  "
              f"| median {r['median']:.4f}")
    tot = np.linalg.norm(s.x_owned() - x_start, axis=1) / R
    print(f"displacement from the step's start over {len(tot)} particles (R): median "
          f"{np.median(tot):.4f}, 90 % {np.percentile(tot, 90):.4f}, 99 % "
          f"{np.percentile(tot, 99):.4f}, max {tot.max():.4f}; above 0.1 R: "
          f"{int((tot > 0.1).sum())}, above 0.5 R: {int((tot > 0.5).sum())}")


if __name__ == "__main__":
    main()
