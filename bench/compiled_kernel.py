#!/usr/bin/env python3
"""What a compiled pair kernel would save: the numpy contact evaluation against one Numba loop.

    apt-get install python3-numba     # not part of ./run setup: a measurement, not the package
    .venv/bin/python bench/compiled_kernel.py --run DIR --load S.h5 --rho RHO

The state is bench/jamming_diag.py's (--run, --load, --rho).  Times, in ms (best of --repeat
calls, np 1): the package's evaluation at a new x (ParticleSystem.evaluate: gather, pair
geometry, Hertz law, scatter of the forces, the sums and the list's drift; pairs and walls), and
a Numba loop over the same pairs (not the wall candidates, ~3 % of the rows) computing the pair
gradient, force sum, contact count and energy in one pass (no n, d, P, dP arrays kept: what
FIRE's iterations need).  The loop's gradient is checked against the package's pair part.
The brief keeps the package's hot paths in numpy/scipy: this only measures what that rule
costs.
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

try:
    import numba  # noqa: E402
except ImportError:
    sys.exit("compiled_kernel: needs Numba (apt-get install python3-numba)")


@numba.njit(cache=False, fastmath=False)
def pair_pass(x, a, b, rsum, nH, w, n_owned, grad):
    """grad [n_owned, 3] += pair gradient (-force); returns (sum w P, sum w [P > 0], U)."""
    fsum = 0.0
    cnt = 0.0
    U = 0.0
    for k in range(a.shape[0]):
        i, j = a[k], b[k]
        dx = x[i, 0] - x[j, 0]
        dy = x[i, 1] - x[j, 1]
        dz = x[i, 2] - x[j, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        g = rsum[k] - d
        if g <= 0.0:
            continue
        P = nH[k] * g * np.sqrt(g)
        s = P / d
        # force on a is +P n, the gradient -P n; on b the opposite
        if i < n_owned:
            grad[i, 0] -= s * dx
            grad[i, 1] -= s * dy
            grad[i, 2] -= s * dz
        if j < n_owned:
            grad[j, 0] += s * dx
            grad[j, 1] += s * dy
            grad[j, 2] += s * dz
        fsum += w[k] * P
        cnt += w[k]
        U += 0.4 * w[k] * P * g
    return fsum, cnt, U


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_state_arguments(ap)
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args(common.split_petsc_argv(sys.argv[1:])[1])
    _, system = common.system_from_arguments(args, MPI.COMM_WORLD)
    c = system.contacts
    x = system.halo.gather(system.X)
    n_owned = system.n_owned
    m = c.m

    def evaluate():
        system.X.getArray()[0] += 1e-15   # a new x: no cache hit
        system.evaluate()

    grad = np.zeros((n_owned, 3))

    def compiled_pairs():
        grad[:] = 0.0
        return pair_pass(x, c.a, c.b, c.rsum, c.nH, c.weight, n_owned, grad)

    state = c.evaluate(x, system.walls)
    state.Pw[:] = 0.0   # the package's gradient of the pairs alone, for the check
    ref = c.gradient(state)
    compiled_pairs()
    err = float(np.abs(grad - ref).max() / np.abs(ref).max())
    def best(fn):
        return common.call_ms(fn, args.repeat, best=True)

    rows = [("the package's evaluation at a new x", best(evaluate)),
            ("the same pairs, one Numba loop", best(compiled_pairs))]
    print(f"{len(x)} local particles, {m} candidate pairs, "
          f"{int((state.P > 0).sum())} touching, "
          f"{len(c.wp)} wall candidates; "
          f"Numba {numba.__version__}; the loop's gradient against the package's: "
          f"{err:.1e} relative")
    for name, v in rows:
        print(f"  {name:40s} {v:7.2f} ms")


if __name__ == "__main__":
    main()
