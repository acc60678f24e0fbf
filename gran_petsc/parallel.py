"""The MPI layer: domain decomposition, PETSc numbering, ghost particles, reductions.

Nothing outside this module talks to MPI directly except through these objects, so the
physics kernels are the same code at np = 1.

* Particles are owned by ranks after recursive coordinate bisection (RCB) of their positions;
  each rank's particles are a contiguous block of the PETSc numbering (3 dofs each).
* Static per-particle data (radius, species, gid<->PETSc maps) is replicated: O(N) memory
  per rank, ~40 bytes/particle, which keeps the halo logic simple.
* Ghosts: the particles of other ranks within ``width`` of this rank's bounding box, pulled from
  the global position Vec by one PETSc Scatter (the "globalToLocal" of the ghosted layout).
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc


def log(msg: str) -> None:
    """Print on rank 0, flushed at once (progress lines must show up in redirected logs)."""
    if MPI.COMM_WORLD.rank == 0:
        print(msg, flush=True)


def rcb(x: np.ndarray, nparts: int) -> np.ndarray:
    """Recursive coordinate bisection of points ``x`` [n,3] into ``nparts`` parts.

    Cuts along the longest extent so that part sizes are proportional to the number of ranks
    on each side.  Deterministic (stable sorts): every rank computes the same answer.
    """
    part = np.zeros(len(x), dtype=np.int64)

    def split(idx, first, count):
        if count == 1 or len(idx) == 0:
            part[idx] = first
            return
        ext = x[idx].max(axis=0) - x[idx].min(axis=0)
        ax = int(np.argmax(ext))
        order = idx[np.argsort(x[idx, ax], kind="stable")]
        left = count // 2
        cut = (len(order) * left) // count
        split(order[:cut], first, left)
        split(order[cut:], first + left, count - left)

    split(np.arange(len(x)), 0, nparts)
    return part


class Partition:
    """Ownership of particles by ranks and the PETSc numbering.

    gid: index in the bed file.  petsc index p: rank r owns p in [start, start + n_owned).
    """

    def __init__(self, comm: MPI.Comm, x_all: np.ndarray):
        self.comm = comm
        self.rank, self.size = comm.rank, comm.size
        self.n_total = len(x_all)
        part = rcb(x_all, self.size)
        self.gid_of_petsc = np.argsort(part, kind="stable")   # petsc -> gid
        self.petsc_of_gid = np.empty_like(self.gid_of_petsc)
        self.petsc_of_gid[self.gid_of_petsc] = np.arange(self.n_total)
        counts = np.bincount(part, minlength=self.size)
        self.starts = np.concatenate([[0], np.cumsum(counts)])
        self.start = int(self.starts[self.rank])
        self.n_owned = int(counts[self.rank])
        self.owned_gid = self.gid_of_petsc[self.start:self.start + self.n_owned]

    def owner_of_petsc(self, p):
        return np.searchsorted(self.starts, p, side="right") - 1

    def create_vec(self) -> PETSc.Vec:
        return PETSc.Vec().createMPI((3 * self.n_owned, 3 * self.n_total), bsize=3,
                                     comm=self.comm)

    def release(self) -> None:
        """Destroy the PETSc objects Python has dropped since the last call (collective).

        petsc4py 3.18 defers destroying an object on a parallel communicator to this call,
        so that ranks collecting garbage in different orders cannot deadlock; without it
        every neighbor-list rebuild left its Vecs behind (5,000 spheres, np 1: 340 kB per
        rebuild; the 40,000-sphere study at np 2 grew to 8-9 GB on rank 0 in hours)."""
        PETSc.garbage_cleanup(self.comm)

    # reductions ---------------------------------------------------------------------------
    def sum(self, v):
        return self.comm.allreduce(v, op=MPI.SUM)

    def max(self, v):
        return self.comm.allreduce(v, op=MPI.MAX)

    def sum_array(self, a):
        a = np.ascontiguousarray(a, dtype=float)
        out = np.empty_like(a)
        self.comm.Allreduce(a, out, op=MPI.SUM)
        return out

    def max_array(self, a):
        a = np.ascontiguousarray(a, dtype=float)
        out = np.empty_like(a)
        self.comm.Allreduce(a, out, op=MPI.MAX)
        return out

    def gather_rows(self, a):
        """Every rank's small array a, one row per rank (one collective for reductions that
        are neither sums nor maxima, such as the two largest displacements)."""
        a = np.ascontiguousarray(a, dtype=float)
        out = np.empty((self.size, len(a)))
        self.comm.Allgather(a, out)
        return out

    def any(self, flag: bool) -> bool:
        return bool(self.comm.allreduce(bool(flag), op=MPI.LOR))

    def allgather_owned(self, a_owned: np.ndarray) -> np.ndarray:
        """Global array in PETSc order from each rank's owned rows (used for repartitioning)."""
        a_owned = np.ascontiguousarray(a_owned)
        rows = a_owned.shape[1:] if a_owned.ndim > 1 else ()
        per = int(np.prod(rows)) if rows else 1
        out = np.empty((self.n_total,) + rows, dtype=a_owned.dtype)
        counts = (np.diff(self.starts) * per).astype(int)
        self.comm.Allgatherv(a_owned, [out, counts, (self.starts[:-1] * per).astype(int),
                                       MPI._typedict[a_owned.dtype.char]])
        return out


    def gid_block(self):
        """The contiguous gid range [lo, hi) this rank writes in output files."""
        b = (np.arange(self.size + 1) * self.n_total) // self.size
        return int(b[self.rank]), int(b[self.rank + 1])

    def to_gid_blocks(self, values_owned: np.ndarray) -> np.ndarray:
        """Move owned rows (PETSc order) to the rank whose gid block holds them.

        Returns this rank's rows for gids gid_block()[0]..[1]-1, in gid order: parallel
        output writes contiguous slabs without gathering to one rank.
        """
        b = (np.arange(self.size + 1) * self.n_total) // self.size
        dest = np.searchsorted(b, self.owned_gid, side="right") - 1
        send = [(self.owned_gid[dest == s], values_owned[dest == s]) for s in range(self.size)]
        lo, hi = self.gid_block()
        out = np.empty((hi - lo,) + values_owned.shape[1:], values_owned.dtype)
        for gids, vals in self.comm.alltoall(send):
            out[gids - lo] = vals
        return out


class Halo:
    """Owned + ghost particles of this rank and the scatter that fills their positions.

    Local index l: 0..n_owned-1 are owned (PETSc order), n_owned.. are ghosts.
    """

    def __init__(self, part: Partition, x_owned: np.ndarray, width: float):
        self.part = part
        comm = part.comm
        lo = x_owned.min(axis=0) if len(x_owned) else np.full(3, np.inf)
        hi = x_owned.max(axis=0) if len(x_owned) else np.full(3, -np.inf)
        boxes = np.array(comm.allgather(np.concatenate([lo, hi])))
        send = []
        for s in range(part.size):
            if s == part.rank:
                send.append(np.empty(0, np.int64))
                continue
            blo, bhi = boxes[s, :3] - width, boxes[s, 3:] + width
            inside = np.all((x_owned >= blo) & (x_owned <= bhi), axis=1)
            send.append(part.start + np.flatnonzero(inside))
        recv = comm.alltoall(send)
        ghosts = np.sort(np.concatenate([np.asarray(g, np.int64) for g in recv]))
        self.n_owned = part.n_owned
        self.n_ghost = len(ghosts)
        self.n_local = self.n_owned + self.n_ghost
        self.petsc = np.concatenate([np.arange(part.start, part.start + part.n_owned), ghosts])
        self.gid = part.gid_of_petsc[self.petsc]
        self._xg = part.create_vec()
        self._xl = PETSc.Vec().createSeq(3 * self.n_local, bsize=3, comm=PETSc.COMM_SELF)
        isg = PETSc.IS().createBlock(3, self.petsc.astype(PETSc.IntType), comm=PETSc.COMM_SELF)
        self._scatter = PETSc.Scatter().create(self._xg, isg, self._xl, None)
        isg.destroy()

    def gather(self, X: PETSc.Vec) -> np.ndarray:
        """Positions [n_local, 3] of owned + ghost particles from the global Vec X."""
        self._scatter.scatter(X, self._xl, addv=PETSc.InsertMode.INSERT_VALUES,
                              mode=PETSc.ScatterMode.FORWARD)
        return self._xl.getArray(readonly=True).reshape(-1, 3).copy()

    def destroy(self):
        self._scatter.destroy()
        self._xl.destroy()
        self._xg.destroy()
