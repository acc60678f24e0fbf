#!/usr/bin/env python3
"""What FIRE's masses cost per iteration: stiffness (scalar) against block (3x3) masses.

    .venv/bin/python bench/fire_block_cost.py --run DIR --load S.h5 --rho RHO

The state is bench/jamming_diag.py's (--run, --load, --rho).  Times, in ms (mean of --repeat
calls, np 1): one contact evaluation at a new x, the stiffness masses and their use (M^-1 f
and the two mass-metric dot products), the blocks (particle_stiffness_blocks), their cofactor
inverse (BlockMass), and their use (M^-1 f, M v and the dot products).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv)

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402
from gran_petsc.equilibrium import BlockMass, Equilibrium, Fire  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_state_arguments(ap)
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args(common.split_petsc_argv(sys.argv[1:])[1])
    _, system = common.system_from_arguments(args, MPI.COMM_WORLD)
    fire = Fire(Equilibrium(system, method="fire"))
    ev = system.evaluate()
    f = -ev.grad
    v = np.random.default_rng(0).normal(size=f.shape)
    kbar = 1.0

    def evaluate():
        system.X.getArray()[0] += 1e-15   # a new x: no cache hit
        system.evaluate()

    m = fire.stiffness_masses(ev, kbar)

    def use_scalar():
        a = f / m
        return np.vdot(v * m, v), np.vdot(a * m, a)

    B = system.contacts.particle_stiffness_blocks(ev.state)
    B[:, :3] += kbar / 3.0
    bm = BlockMass(B)

    def use_block():
        a = bm.solve(f)
        return np.vdot(bm.times(v), v), np.vdot(f, a)

    ms = common.call_ms   # mean of --repeat calls
    rows = [("contact evaluation", ms(evaluate, args.repeat)),
            ("stiffness masses", ms(lambda: fire.stiffness_masses(ev, kbar), args.repeat)),
            ("stiffness masses: use", ms(use_scalar, args.repeat)),
            ("blocks", ms(lambda: system.contacts.particle_stiffness_blocks(ev.state),
                          args.repeat)),
            ("blocks: inverse", ms(lambda: BlockMass(B), args.repeat)),
            ("blocks: use", ms(use_block, args.repeat))]
    print(f"{system.n_owned} particles, {system.contacts.m} candidate pairs, ms per call:")
    for name, t in rows:
        print(f"  {name:24s} {t:8.3f}")


if __name__ == "__main__":
    main()
