"""Nonlocal contact formulation (Gonzalez & Cuitino, JMPS 60 (2012) 333): the gamma_NL sweep.

Each contact c = (i, j) gets an effective overlap gamma_c + gamma_NL_c with

    gamma_NL_c = sum_{k at i, k != c} P_k c_i(theta_cik) + sum_{k at j, k != c} P_k c_j(theta_cjk),

theta the angle at the particle between the directions to the two contacts (toward a wall:
minus its normal), c = 1/n^NL the compliance (laws.nonlocal_compliance).  A wall is rigid:
its contact gets only the particle-side sum, but its force enters the sums of the particle's
other contacts.  Since P depends on gamma_NL, this is a fixed point gamma = G(gamma), solved
by a SNES (prefix gran_nl_) on F(gamma) = gamma - G(gamma): Picard sweeps (the paper's
Algorithm 2; nrichardson with a basic line search) or Anderson / NGMRES acceleration.

Parallel layout (all MPI in parallel.py / PETSc SF): contact c is owned by the rank owning
its lower-PETSc endpoint (wall contacts by the particle's owner); the other endpoint's rank
holds a ghost copy.  Each sweep, a PETSc SF broadcasts gamma_NL from owners to ghost copies
and reduces the ghost side's half-sum back to the owner.

Vectorized over triplets (pairs of half-edges meeting at an owned particle): which contacts
meet where is kept until the neighbor list or the reach changes; at each position x the
angles give the compliances, a CSR matrix M (receiving half-edge x source contact), and a
sweep at fixed x is one product M @ P, summed over each contact's two half-edges.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc
from scipy import sparse

from gran_petsc.laws import nonlocal_coefficients, nonlocal_compliance_at


EV_SWEEP = PETSc.Log.Event("GranNonlocal")
EV_MATRIX = PETSc.Log.Event("GranNLMatrix")     # the sweep matrix at a new x (in GranNonlocal)


class NonlocalFold(Exception):
    """The gamma_NL fixed point has no solution: past the fold of the nonlocal law."""


def _options():
    from gran_petsc import options as gopt

    return gopt


class NonlocalModel:
    def __init__(self, system, model: dict, active=True):
        gopt = _options()
        self.tol = model["nonlocal_tol"] * system.r_mean
        self.loose = 1.0         # the coupled FIRE's factor on tol, far from its balance
        self.scale = model.get("nonlocal_scale", 1.0)
        self.threshold = model["auto_threshold"]
        self.active = active
        self.max_sweeps = gopt.get_int("gran_nl_max_sweeps")
        method = gopt.get_str("gran_nl_method")
        if method not in ("picard", "anderson", "ngmres"):
            from gran_petsc.errors import UserError

            raise UserError(f"-gran_nl_method {method!r}: expected picard, anderson or ngmres")
        self.method = method
        self.gamma_nl = np.zeros(0)
        self.gamma_nl_w = np.zeros(0)
        self.version = 0
        self.sweeps_last = 0
        self.sweeps_total = 0
        self.evaluations = 0
        self.failed = None       # message of the last fold / divergence
        self._keys = None
        self._st = None          # triplet structure of the current neighbor list
        self._M = self._rows = None   # the last sweep matrix, and each of its rows' contact
        self._snes = None
        self._sf = None
        self._g = self._f = None

    # layout (after each neighbor-list rebuild) -------------------------------------------
    def rebuild(self, system):
        c, halo, part = system.contacts, system.halo, system.part
        pa, pb = halo.petsc[c.a], halo.petsc[c.b]
        keys = _pair_keys(pa, pb, part.n_total)
        self.m, self.k = c.m, len(c.wp)
        self._st = None
        self.own_pp = np.flatnonzero(c.owned_a)
        self.ghost_pp = np.flatnonzero(~c.owned_a)
        self.n_own = len(self.own_pp) + self.k
        # local contact index of each owned-vector entry: pp owned, then walls
        self.own_local = np.concatenate([self.own_pp, self.m + np.arange(self.k)])
        # SF: leaves = ghost copies, roots = owned entries on the owner rank
        owner = part.owner_of_petsc(pa[self.ghost_pp])
        gkeys = keys[self.ghost_pp]
        req = [gkeys[owner == s] for s in range(part.size)]
        got = part.comm.alltoall(req)
        own_keys = keys[self.own_pp]
        reply = []
        for q in got:
            idx = np.searchsorted(own_keys, q)
            if len(q) and (idx.max() >= len(own_keys) or np.any(own_keys[idx] != q)):
                raise RuntimeError("nonlocal halo: a ghost contact has no owner copy")
            reply.append(idx)
        back = part.comm.alltoall(reply)
        remote = np.zeros((len(self.ghost_pp), 2), PETSc.IntType)
        for s in range(part.size):
            sel = np.flatnonzero(owner == s)
            remote[sel, 0] = s
            remote[sel, 1] = back[s]
        if self._sf is not None:
            self._sf.destroy()
        self._sf = PETSc.SF().create(comm=system.comm)
        self._sf.setGraph(self.n_own, None, remote.ravel())
        self._sf.setUp()
        # warm start: carry gamma_NL over by contact key
        gnl = np.zeros(self.m)
        if self._keys is not None and len(self._keys[0]):
            old_keys, old_g = self._keys[0], self.gamma_nl
            i = np.searchsorted(old_keys, keys)
            i = np.minimum(i, len(old_keys) - 1)
            hit = old_keys[i] == keys
            gnl[hit] = old_g[i[hit]]
        gw = np.zeros(self.k)
        if self._keys is not None and len(self._keys[1]):
            wkeys = _wall_keys(halo.petsc[c.wp], c.ww)
            old_w, old_gw = self._keys[1], self.gamma_nl_w
            order = np.argsort(old_w)
            i = np.minimum(np.searchsorted(old_w[order], wkeys), len(old_w) - 1)
            hit = old_w[order][i] == wkeys
            gw[hit] = old_gw[order][i[hit]]
        self.gamma_nl, self.gamma_nl_w = gnl, gw
        self._keys = (keys, _wall_keys(halo.petsc[c.wp], c.ww))
        self.version += 1
        self._make_snes(system)

    def seed(self, system, i, j, value):
        """Start the next rebuild's carry-over from gamma_NL by gid pair (j = -1 - wall), as
        the checkpoint keeps it: a resumed run starts where the uninterrupted one went on."""
        pg, wall = system.part.petsc_of_gid, j < 0
        pa, pb = pg[i[~wall]], pg[j[~wall]]
        keys = _pair_keys(np.minimum(pa, pb), np.maximum(pa, pb), system.part.n_total)
        order = np.argsort(keys)
        self._keys = (keys[order], _wall_keys(pg[i[wall]], -1 - j[wall]))
        self.gamma_nl, self.gamma_nl_w = value[~wall][order], value[wall]

    def snapshot(self):
        """gamma_NL with its contact keys: a retried load step restarts from it (a warm start
        left by a failed attempt can lead the fixed point off the physical branch)."""
        return (self._keys, self.gamma_nl.copy(), self.gamma_nl_w.copy(), self.active)

    def restore(self, snap):
        """Back to a snapshot; the next rebuild maps it onto the new contact list by key."""
        self._keys, g, gw, self.active = snap
        self.gamma_nl, self.gamma_nl_w = g.copy(), gw.copy()
        self.failed = None
        self.version += 1

    def _make_snes(self, system):
        for o in (self._snes, self._g, self._f):
            if o is not None:
                o.destroy()
        gopt = _options()
        prefix = "gran_nl_"
        snes_type = {"picard": "nrichardson", "anderson": "anderson", "ngmres": "ngmres"}
        gopt.set_default(prefix + "snes_type", snes_type[self.method])
        gopt.set_default(prefix + "snes_linesearch_type", "basic")
        gopt.set_default(prefix + "snes_anderson_m", gopt.get_int("gran_nl_anderson_m"))
        s = PETSc.SNES().create(comm=system.comm)
        s.setOptionsPrefix(prefix)
        self._g = PETSc.Vec().createMPI((self.n_own, PETSc.DECIDE), comm=system.comm)
        self._f = self._g.duplicate()
        s.setFunction(self._residual, self._f)
        s.setConvergenceTest(self._converged)
        s.setTolerances(max_it=self.max_sweeps)
        s.setFromOptions()
        self._snes = s

    # the map G ------------------------------------------------------------------------------
    def _structure(self, system, near, near_w):
        """Which half-edges meet at each owned particle (the triplets): it changes only with
        the list and the reach masks, not with x.

        The half-edges are ordered by the degree of their particle, then by particle, so the
        particles of one degree d hold a stack of d x d blocks (cosines by one batched
        product: the matrix at 40,000 spheres in 38 ms, 64 gathering each triplet's normals);
        the sweep matrix's rows are the half-edges, its entries the blocks' off-diagonal
        ones in their order."""
        c = system.contacts
        no = system.n_owned
        oa, ob = np.flatnonzero(c.owned_a), np.flatnonzero(c.owned_b)
        oa, ob = oa[near[oa]], ob[near[ob]]
        wsel = np.flatnonzero(near_w)
        p = np.concatenate([c.a[oa], c.b[ob], c.wp[wsel]])
        con = np.concatenate([oa, ob, self.m + wsel])          # local contact index
        # u (from particle toward contact) = sign * normal of that contact
        sign = np.concatenate([-np.ones(len(oa)), np.ones(len(ob)), -np.ones(len(wsel))])
        deg = np.bincount(p, minlength=no)
        order = np.lexsort((p, deg[p]))                        # by degree, then particle
        p, con, sign = p[order], con[order], sign[order]
        dp = deg[p]
        nc = self.m + self.k
        # the sweep matrix has a row per half-edge (its contact's sum at that particle; a
        # bincount adds a contact's two), so its CSR order is the blocks' order without
        # their diagonals: no sort, and each position's values are one ordered gather (a
        # row per contact took an argsort of 2.5 million entries and a scattered gather)
        nh, off, cols, groups, f0 = len(p), [], [], [], 0
        # one pass per degree present (a few dozen at most), vectorized within each: the
        # d x d blocks of the nq particles of degree d, their off-diagonal (i, j)
        for d in np.unique(dp[dp >= 2]):
            d = int(d)
            h0 = int(np.searchsorted(dp, d))
            nq = int(np.searchsorted(dp, d, side="right") - h0) // d
            i, j = np.nonzero(~np.eye(d, dtype=bool))   # a contact is not its own source
            q = d * np.arange(nq)[:, None]
            off.append((f0 + d * q + d * i + j).ravel())
            cols.append(con[(h0 + q + j).ravel()])
            pq = p[h0:h0 + nq * d:d]
            b = nonlocal_coefficients(c.E[pq], c.nu[pq], c.r[pq])
            # one material and radius (the paper's beds): scalars, since a [nq, 1, 1] factor
            # broadcast over the d x d blocks took 1.5x as long (11.6 against 7.8 ms at
            # 40,000 spheres, rho 0.70), for the same values
            groups.append((d, nq, h0, f0, tuple(
                float(self.scale * bi[0]) if len(bi) and np.ptp(bi) == 0
                else self.scale * bi[:, None, None] for bi in b)))
            f0 += nq * d * d
        cat = lambda a: np.concatenate(a) if a else np.zeros(0, np.int64)  # noqa: E731
        indptr = np.zeros(nh + 1, np.int64)
        np.cumsum(dp - 1, out=indptr[1:])          # degree-1 half-edges: empty rows
        self._st = {
            "near": near, "near_w": near_w, "con": con, "sign": sign,
            "groups": groups, "n_full": f0, "off": cat(off),
            # built once; each position only replaces its values
            "M": sparse.csr_matrix((np.zeros(int(indptr[-1])), cat(cols), indptr),
                                   shape=(nh, nc)),
        }

    def _matrix(self, system, geom):
        """The sweep matrix at this x: M[h, k] = compliance of contact k's force at half-edge
        h's particle, so that M @ P, summed over each contact's half-edges (self._rows),
        gives each contact's local part of gamma_NL."""
        n, _, gamma, nw, gw, _, _ = geom
        near = gamma > -system.margin     # reach: contacts the largest plausible gamma_NL
        near_w = gw > -system.margin      # could close
        st = self._st
        # a contact that left the reach may stay (its terms are what they are: more exact,
        # not less); only one that entered it needs the structure rebuilt
        if (st is None or np.any(near & ~st["near"])
                or np.any(near_w & ~st["near_w"])):
            self._structure(system, near, near_w)
            st = self._st
        con, sign = st["con"], st["sign"]
        u = np.empty((len(con), 3))
        for d in range(3):
            ud = np.concatenate([n[:, d], nw[:, d]]).take(con)
            ud *= sign
            u[:, d] = ud
        full = np.empty(st["n_full"])
        for d, nq, h0, f0, (b0, b1, b2) in st["groups"]:
            U = u[h0:h0 + nq * d].reshape(nq, d, 3)
            blk = full[f0:f0 + nq * d * d].reshape(nq, d, d)
            np.matmul(U, U.transpose(0, 2, 1), out=blk)        # cos theta
            # s = sin(theta/2) = sqrt((1 - cos)/2), kept off 0 (the compliance has 1/s;
            # the diagonal, cos = 1, is dropped by off)
            np.subtract(1.0, blk, out=blk)
            blk *= 0.5
            np.maximum(blk, 1e-12, out=blk)
            nonlocal_compliance_at(np.sqrt(blk), b0, b1, b2, out=blk)
        M = st["M"]
        M.data = full.take(st["off"])
        self._rows = con                   # each row's contact
        return M

    def _spread(self, g_own):
        """gamma_NL of every local contact from the owned entries (ghost copies via SF)."""
        g_own = np.ascontiguousarray(g_own, dtype=float)
        g_all = np.empty(self.m + self.k)
        g_all[self.own_local] = g_own
        leaf = np.empty(len(self.ghost_pp))
        self._sf.bcastBegin(MPI.DOUBLE, g_own, leaf, MPI.REPLACE)
        self._sf.bcastEnd(MPI.DOUBLE, g_own, leaf, MPI.REPLACE)
        g_all[self.ghost_pp] = leaf
        return g_all

    def _G(self, g_own):
        """One sweep: owned gamma_NL -> G(gamma_NL) for owned contacts."""
        c = self._contacts
        g_all = self._spread(g_own)
        P_all, _ = c.law(self._nH_all, self._gamma_all + g_all)
        # each contact's sum over this rank's half-edges; a ghost contact has only its
        # b side here, which goes to the owner
        local = np.bincount(self._rows, self._M @ P_all, self.m + self.k)
        root = local[self.own_local]
        leafdata = local[self.ghost_pp]
        self._sf.reduceBegin(MPI.DOUBLE, leafdata, root, MPI.SUM)
        self._sf.reduceEnd(MPI.DOUBLE, leafdata, root, MPI.SUM)
        return root, g_all

    def _load(self, system, geom):
        """The overlaps and contact state the map G evaluates the law at (this x)."""
        c = self._contacts = system.contacts
        self._gamma_all = np.concatenate([geom[2], geom[4]])
        self._nH_all = np.concatenate([c.nH, c.nHw])

    def _owned_gamma(self):
        """The last gamma_NL of the owned contacts (the warm start)."""
        return np.concatenate([self.gamma_nl, self.gamma_nl_w])[self.own_local]

    def _residual(self, _snes, G, F):
        g = G.getArray(readonly=True)
        new, _ = self._G(g)
        F.setArray(g - new)

    def _converged(self, snes, it, _norms):
        fmax = self._f.norm(PETSc.NormType.INFINITY)
        gmax = self._g.norm(PETSc.NormType.INFINITY)
        if not (np.isfinite(fmax) and np.isfinite(gmax)) or gmax > self._blowup:
            return PETSc.SNES.ConvergedReason.DIVERGED_FNORM_NAN
        if it > 0 and fmax < self.tol * self.loose:
            return PETSc.SNES.ConvergedReason.CONVERGED_FNORM_ABS
        if it >= self.max_sweeps:
            return PETSc.SNES.ConvergedReason.DIVERGED_MAX_IT
        return 0

    def solve(self, system, x, geom, held_angles=False):
        """gamma_NL at positions x (geometry geom), warm-started; returns (pp, wall) arrays.
        held_angles: at the last solve's sweep matrix (its angles), unless the list changed."""
        if not self.active:
            return np.zeros(self.m), np.zeros(self.k)
        EV_SWEEP.begin()
        try:
            self._load(system, geom)
            if not (held_angles and self._matrix_current):
                EV_MATRIX.begin()
                try:
                    self._M = self._matrix(system, geom)
                finally:
                    EV_MATRIX.end()
            self._blowup = system.r_mean   # gamma_NL of a radius: no physical solution
            self._g.setArray(self._owned_gamma())
            self._snes.solve(None, self._g)
            reason = self._snes.getConvergedReason()
            its = self._snes.getIterationNumber()
            self.sweeps_last = its
            self.sweeps_total += its
            self.evaluations += 1
            g_all = self._spread(self._g.getArray(readonly=True))
            if reason <= 0:
                self.failed = (f"the gamma_NL fixed point did not converge ({its} sweeps, "
                               f"{self.method}): past the fold of the nonlocal contact law, "
                               "where it has no solution")
                raise NonlocalFold(self.failed)
            self.failed = None
            self.gamma_nl, self.gamma_nl_w = g_all[:self.m].copy(), g_all[self.m:].copy()
            self.version += 1
            return self.gamma_nl, self.gamma_nl_w
        finally:
            EV_SWEEP.end()

    def tighten(self):
        """Back to TOL2; a gamma_NL solved looser no longer counts as solved at its x."""
        if self.loose != 1.0:
            self.loose = 1.0
            self.version += 1

    @property
    def _matrix_current(self):
        """Whether the last sweep matrix belongs to the current neighbor list (a rebuild
        drops the triplet structure, and the matrix goes with it)."""
        return self._st is not None

    def sweep(self, system, x, geom):
        """One Picard sweep from the last gamma_NL at the overlaps of x, with the sweep
        matrix of the last solve (angles move far less between solves than forces do): the
        coupled FIRE's held iterations, where a frozen gamma_NL is a delayed feedback.  A
        sweep that leaves the physical range falls back to a full solve."""
        if not self.active:
            return np.zeros(self.m), np.zeros(self.k)
        if not self._matrix_current:
            return self.solve(system, x, geom)
        EV_SWEEP.begin()
        try:
            self._load(system, geom)
            new, _ = self._G(self._owned_gamma())
            bad = not np.all(np.isfinite(new)) or np.abs(new).max(initial=0.0) > system.r_mean
            if not system.part.max(float(bad)):
                g_all = self._spread(new)
                self.gamma_nl, self.gamma_nl_w = g_all[:self.m], g_all[self.m:]
                self.sweeps_total += 1
                self.version += 1
                return self.gamma_nl, self.gamma_nl_w
        finally:
            EV_SWEEP.end()
        return self.solve(system, x, geom)

    def estimate(self, system, ev):
        """auto: relative change of the total contact force one sweep of gamma_NL from 0
        would make, sum |P(delta + gNL) - P(delta)| / sum P."""
        c = system.contacts
        geom = c.geometry(ev.x, system.walls)
        self._load(system, geom)
        self._M = self._matrix(system, geom)
        own, _ = self._G(np.zeros(self.n_own))
        g_all = self._spread(own)
        P0, _ = c.law(self._nH_all, self._gamma_all)
        P1, _ = c.law(self._nH_all, self._gamma_all + g_all)
        w = np.concatenate([c.weight, np.ones(self.k)])
        tot = system.part.sum_array([np.dot(w, np.abs(P1 - P0)), np.dot(w, P0)])
        return tot[0] / tot[1] if tot[1] > 0 else 0.0

    def destroy(self):
        for o in (self._snes, self._sf, self._g, self._f):
            if o is not None:
                o.destroy()


def _pair_keys(pa, pb, n):
    """A contact's key from its PETSc endpoints pa < pb: sorted as the neighbor list is."""
    return pa.astype(np.int64) * n + pb


def _wall_keys(p, w):
    """A wall contact's key from its particle's PETSc index and the wall's index."""
    return p.astype(np.int64) * 1024 + w


def attach(system, scene):
    """Install the nonlocal model on the system (contact = nonlocal or auto)."""
    auto = scene.model["contact"] == "auto"
    system.nonlocal_model = NonlocalModel(system, scene.model, active=not auto)
    return system.nonlocal_model
