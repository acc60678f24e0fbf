"""Stiffness assembly into a PETSc matrix (AIJ with block size 3, or BAIJ).

The pattern comes from the candidate list, so it is fixed between neighbor-list rebuilds;
each Newton iteration only refills values (zeroEntries + setValues[Blocked]CSR).  Rows are
this rank's owned particles; columns are PETSc block indices, so no values go off-process.

Pair block (paper Algorithm 2, physics.md):  K_aa = dP n n - (P/d)(I - n n),  K_ab = -K_aa.
Wall block:  K = dP n n + P curv (I - n n - a a)  (curv = 1/r_perp inside a cylinder, 0 plane).
Rattlers (particles without any force-carrying contact) have zero rows, and a particle loaded
along one direction only has zero rows across it; such diagonal entries get the mean contact
stiffness so factorizations and preconditioners stay defined.  The net force is zero along
them, so this does not move the particle: it only "freezes" it there for the step.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc
from scipy import sparse

EYE = np.eye(3)


def pair_blocks(s, geometric=True, out=None):
    """Exact pair block [m, 3, 3] (into out if given); geometric=False drops
    -(P/d)(I - n n), which is negative under compression, leaving a positive semi-definite K
    (a Gauss-Newton-like model)."""
    # entry by entry on [m] arrays: broadcasting [m, 1, 1] and [m, 3, 1] factors over the
    # blocks runs numpy's inner loops three long (1.4x as long at 220,000 pairs), same values
    out = np.empty((len(s.dP), 3, 3)) if out is None else out
    c = s.P / s.d if geometric else None
    for k in range(3):
        for l_ in range(k, 3):
            nn = s.n[:, k] * s.n[:, l_]
            v = s.dP * nn
            if geometric:
                v -= c * ((1.0 if k == l_ else 0.0) - nn)
            out[:, k, l_] = v
            if l_ != k:
                out[:, l_, k] = v
    return out


def wall_blocks(s):
    nn = s.nw[:, :, None] * s.nw[:, None, :]
    aa = s.axis_w[:, :, None] * s.axis_w[:, None, :]
    return (s.dPw[:, None, None] * nn
            + (s.Pw * s.curv_w)[:, None, None] * (EYE - nn - aa))


class Stiffness:
    def __init__(self, contacts, petsc_local, start, n_total, comm, mat_type="aij",
                 geometric=True):
        self.geometric = geometric  # default for assemble(); callers may override per call
        c = contacts
        no = c.n_owned
        oa, ob = c.owned_a, c.owned_b
        ia, ib = np.flatnonzero(oa), np.flatnonzero(ob)
        own = np.arange(no)
        # (row local, column petsc, source block, sign); source: pairs 0..m-1, walls m..
        rows = np.concatenate([c.a[ia], c.a[ia], c.b[ib], c.b[ib], c.wp, own])
        cols = np.concatenate([petsc_local[c.a[ia]], petsc_local[c.b[ia]],
                               petsc_local[c.b[ib]], petsc_local[c.a[ib]],
                               petsc_local[c.wp], petsc_local[own]])
        keys = rows * n_total + cols
        ukeys, inv = np.unique(keys, return_inverse=True)
        self.n_blocks = len(ukeys)
        brow = ukeys // n_total
        bcol = ukeys % n_total
        bptr = np.concatenate([[0], np.cumsum(np.bincount(brow, minlength=no))])
        npair, nwall = len(ia) + len(ib), len(c.wp)
        pos = inv[:2 * npair + nwall]
        src = np.concatenate([ia, ia, ib, ib, c.m + np.arange(nwall)])
        sign = np.concatenate([np.ones(len(ia)), -np.ones(len(ia)),
                               np.ones(len(ib)), -np.ones(len(ib)), np.ones(nwall)])
        # block k of K = sum of +-(source block) over the contacts that touch it: one sparse
        # product per assembly instead of a gather and nine bincounts
        self.scatter = sparse.csr_matrix((sign, (pos, src)),
                                         shape=(self.n_blocks, c.m + nwall))
        self.diag_pos = inv[2 * npair + nwall:]
        if mat_type != "baij":
            self._scalar_csr(bptr, brow, bcol)
        self.bptr = bptr.astype(PETSc.IntType)
        self.bcols = bcol.astype(PETSc.IntType)
        self.mat_type = mat_type
        size = ((3 * no, 3 * n_total), (3 * no, 3 * n_total))
        if mat_type == "baij":
            self.mat = PETSc.Mat().createBAIJ(size, 3, csr=(self.bptr, self.bcols), comm=comm)
        else:
            self.mat = PETSc.Mat().createAIJ(size, bsize=3, csr=(self.sptr, self.scols),
                                             comm=comm)
        self.mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        self.contacts = contacts

    def _scalar_csr(self, bptr, brow, bcol):
        """AIJ only: the scalar CSR of the block pattern and the permutation of the block
        values into it (BAIJ takes the blocks as they are)."""
        # block j of block row i with q = j - ptr[i] holds V[j,k,l] at 9 ptr[i] + 3 k nb_i
        # + 3 q + l (row-oriented 3x3 blocks)
        nb = np.diff(bptr)
        q = np.arange(self.n_blocks) - bptr[brow]
        k = np.arange(3)[None, :, None]
        l_ = np.arange(3)[None, None, :]
        base = (9 * bptr[brow])[:, None, None]
        dest = base + 3 * k * nb[brow][:, None, None] + 3 * q[:, None, None] + l_
        self.perm = np.empty(9 * self.n_blocks, np.int64)
        self.perm[dest.ravel()] = np.arange(9 * self.n_blocks)
        sptr = (9 * bptr[:-1, None] + 3 * np.arange(3)[None, :] * nb[:, None]).ravel()
        self.sptr = np.append(sptr, 9 * self.n_blocks).astype(PETSc.IntType)
        scols = np.empty(9 * self.n_blocks, np.int64)
        scols[dest.ravel()] = (3 * bcol[:, None, None] + np.zeros((1, 3, 1), int) + l_).ravel()
        self.scols = scols.astype(PETSc.IntType)

    def blocks(self, s, rattler_k=0.0, shift=0.0, geometric=None):
        """Block values [n_blocks, 3, 3] of K at contact state s."""
        c = self.contacts
        geometric = self.geometric if geometric is None else geometric
        m = len(s.P)
        src = np.empty((m + len(s.Pw), 3, 3))   # filled in place, not concatenated
        pair_blocks(s, geometric, out=src[:m])
        src[m:] = wall_blocks(s)
        V = np.asarray(self.scatter @ src.reshape(-1, 9)).reshape(-1, 3, 3)
        # Rattlers, and directions no contact resists (a particle loaded only along z has
        # zero x, y rows), get the mean contact stiffness on the diagonal: their net force
        # is zero there, so this only keeps factorizations and preconditioners defined.
        diag = np.einsum("kii->ki", V[self.diag_pos])
        floppy = np.abs(diag) <= 1e-12 * rattler_k
        diag_add = np.where(floppy, rattler_k, 0.0) + shift * rattler_k
        V[self.diag_pos] += diag_add[:, :, None] * EYE
        return V

    def assemble(self, s, rattler_k=0.0, shift=0.0, mat=None, geometric=None):
        mat = mat or self.mat
        V = self.blocks(s, rattler_k, shift, geometric).reshape(-1)
        mat.zeroEntries()
        if self.mat_type == "baij":
            # petsc4py passes each block row's blocks one after another, 3x3 row-major each
            mat.setValuesBlockedCSR(self.bptr, self.bcols, V)
        else:
            mat.setValuesCSR(self.sptr, self.scols, V[self.perm])
        mat.assemble()
        return mat

    def destroy(self):
        self.mat.destroy()
