"""A/B of the triplet structure and sweep matrix: this checkout's NonlocalModel against an
older nonlocal_model.py, on one object (bench README, "Triplet structure without a sort").

    git show ae20c45:gran_petsc/nonlocal_model.py > /tmp/nonlocal_model_orig.py
    OMP_NUM_THREADS=1 .venv/bin/python bench/results/nonlocal/structure_ab.py 40000 0.65 \\
        /tmp/nonlocal_model_orig.py

N and rho as in bench/nonlocal_bench.py (an affine isotropic compression of the cached
deposited bed, np 1).  Prints the best of 5 times of each, the largest difference of the two
matrices as contact x contact (the new one summed over its half-edges) and of their products.
"""

import importlib.util
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init([sys.argv[0]])
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))     # bench/

import common  # noqa: E402
import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402
from scipy import sparse  # noqa: E402

from gran_petsc import options as gopt  # noqa: E402
from gran_petsc.bed import Bed  # noqa: E402
from gran_petsc.nonlocal_model import NonlocalModel  # noqa: E402
from gran_petsc.scene import Material  # noqa: E402
from gran_petsc.system import ParticleSystem  # noqa: E402
from gran_petsc.walls import Die  # noqa: E402


def best(f, k=5):
    ts = []
    for _ in range(k):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main():
    n, rho, old_path = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    spec = importlib.util.spec_from_file_location("nlm_old", old_path)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
    gopt.apply_builtin()
    x, r, rc = common.deposited_bed(n, seed=1)
    x, rc, h = common.compress(x, r, rc, rho, mode="isotropic")
    bed = Bed(x=x, r=r, species=np.zeros(len(r), np.int64))
    walls = Die(rc, (0.0, 0.0), 0.0, h).walls(h)
    system = ParticleSystem(MPI.COMM_WORLD, bed, [Material(7000.0, 0.35)], walls, skin=0.2)
    nl = NonlocalModel(system, {"nonlocal_tol": 1e-10, "auto_threshold": 0.01,
                                "nonlocal_scale": 1.0})
    system.nonlocal_model = nl
    system.rebuild()
    c = system.contacts
    geom = c.geometry(system.halo.gather(system.X), system.walls)
    near, near_w = geom[2] > -system.margin, geom[4] > -system.margin
    new_s = best(lambda: nl._structure(system, near, near_w))
    new_m = best(lambda: nl._matrix(system, geom))
    Mh, rows, nc = nl._matrix(system, geom).copy(), nl._rows.copy(), nl.m + nl.k
    S = sparse.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))),
                          shape=(nc, len(rows)))
    old_s = best(lambda: old.NonlocalModel._structure(nl, system, near, near_w))
    old_m = best(lambda: old.NonlocalModel._matrix(nl, system, geom))
    Mo = old.NonlocalModel._matrix(nl, system, geom).copy()
    D = (S @ Mh).tocsr() - Mo
    P = np.random.default_rng(1).random(nc)
    print(f"N {n} rho {rho}: structure old {1e3 * old_s:.1f} / new {1e3 * new_s:.1f} ms, "
          f"matrix old {1e3 * old_m:.1f} / new {1e3 * new_m:.1f} ms")
    print(f"  max |S M_new - M_old| {abs(D).max() if D.nnz else 0.0:.3g} (entries up to "
          f"{abs(Mo).max():.3g}, nnz {Mo.nnz} / {Mh.nnz}); products differ by "
          f"{np.abs(Mo @ P - np.bincount(rows, Mh @ P, nc)).max():.3g}")


if __name__ == "__main__":
    main()
