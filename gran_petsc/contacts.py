"""Contact geometry and forces over the candidate list: gather, kernel, scatter.

Conventions (physics.md): for a pair (a, b), n = (x_a - x_b)/|x_a - x_b| and the force on a is
+P n.  The solver's residual is the energy gradient g = -(contact forces), so its Jacobian is
the paper's stiffness K (symmetric).  Wall contacts: force on the particle is +P n_w.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from gran_petsc.laws import contact_radius, hertz_constant
from gran_petsc.rows import norms, spread


@dataclass
class ContactState:
    # particle-particle candidates [m]
    n: np.ndarray
    d: np.ndarray
    gamma: np.ndarray
    delta: np.ndarray
    P: np.ndarray
    dP: np.ndarray
    # particle-wall candidates [k]
    nw: np.ndarray
    gamma_w: np.ndarray
    delta_w: np.ndarray
    curv_w: np.ndarray
    axis_w: np.ndarray
    Pw: np.ndarray
    dPw: np.ndarray


class Contacts:
    """Static data of one neighbor list: who touches whom, Hertz constants, global weights."""

    def __init__(self, nl, r_local, species_local, materials, n_owned, law):
        self.nl, self.law, self.n_owned = nl, law, n_owned
        self.a, self.b, self.wp, self.ww = nl.a, nl.b, nl.wp, nl.ww
        E = np.array([m.E for m in materials])[species_local]
        nu = np.array([m.nu for m in materials])[species_local]
        self.r = r_local
        self.E, self.nu = E, nu
        a, b, p = self.a, self.b, self.wp
        self.nH = hertz_constant(E[a], nu[a], r_local[a], E[b], nu[b], r_local[b])
        self.nHw = hertz_constant(E[p], nu[p], r_local[p])
        self.rstar = r_local[a] * r_local[b] / (r_local[a] + r_local[b])
        self.owned_a = a < n_owned
        self.owned_b = b < n_owned
        # Cross-rank pairs live on both owners: half weight each in global sums.
        self.weight = np.where(self.owned_a & self.owned_b, 1.0, 0.5)
        self.rsum = r_local[a] + r_local[b]
        n_walls = int(self.ww.max()) + 1 if len(self.ww) else 0
        # neighbors.find_wall_candidates groups the candidates by wall: slices, not index
        # arrays (the wall part was ~6 % of an evaluation at 40,000 with index arrays)
        cut = np.searchsorted(self.ww, np.arange(n_walls + 1))
        self._wall_sel = [slice(cut[w], cut[w + 1]) for w in range(n_walls)]
        # owned particle <- its contacts (pairs 0..m-1, walls m..): -1 for the a end and for
        # walls, +1 for the b end; one sparse product scatters forces (and |.| stiffnesses)
        m, k = len(a), len(p)
        ia, ib = np.flatnonzero(self.owned_a), np.flatnonzero(self.owned_b)
        rows = np.concatenate([b[ib], a[ia], p])
        cols = np.concatenate([ib, ia, m + np.arange(k)])
        vals = np.concatenate([np.ones(len(ib)), -np.ones(len(ia)), -np.ones(k)])
        self._scatter = sparse.csr_matrix((vals, (rows, cols)), shape=(n_owned, m + k))
        self._scatter_abs = abs(self._scatter)

    @property
    def m(self):
        return len(self.a)

    def geometry(self, x, walls):
        """Pair and wall geometry at local positions x [n_local, 3]."""
        # np.take gathers rows 3x faster than fancy indexing; in-place ops spare temporaries
        dx = np.take(x, self.a, axis=0)
        dx -= np.take(x, self.b, axis=0)
        d = norms(dx)
        n = np.divide(dx, spread(d), out=dx)
        gamma = self.rsum - d
        k = len(self.wp)
        nw, gw, cw, aw = np.empty((k, 3)), np.empty(k), np.empty(k), np.empty((k, 3))
        for wall, sel in zip(walls, self._wall_sel):
            p = self.wp[sel]
            if len(p):
                gw[sel], nw[sel], cw[sel] = wall.contact(x[p], self.r[p])
                aw[sel] = wall.axis
        return n, d, gamma, nw, gw, cw, aw

    def evaluate(self, x, walls, gnl=None, gnl_w=None) -> ContactState:
        n, d, gamma, nw, gw, cw, aw = self.geometry(x, walls)
        return self.forces(n, d, gamma, nw, gw, cw, aw, gnl, gnl_w)

    def forces(self, n, d, gamma, nw, gw, cw, aw, gnl=None, gnl_w=None) -> ContactState:
        delta = gamma if gnl is None else gamma + gnl
        delta_w = gw if gnl_w is None else gw + gnl_w
        P, dP = self.law(self.nH, delta)
        Pw, dPw = self.law(self.nHw, delta_w)
        return ContactState(n, d, gamma, delta, P, dP, nw, gw, delta_w, cw, aw, Pw, dPw)

    # scatter ----------------------------------------------------------------------------
    def gradient(self, s: ContactState) -> np.ndarray:
        """Energy gradient (= minus net contact force) on owned particles [n_owned, 3]."""
        m = len(s.P)
        f = np.empty((m + len(s.Pw), 3))   # filled in place: a concatenation copied m x 3
        np.multiply(spread(s.P), s.n, out=f[:m])
        np.multiply(spread(s.Pw), s.nw, out=f[m:])
        return np.asarray(self._scatter @ f)

    def particle_stiffness(self, s: ContactState) -> np.ndarray:
        """Sum of normal contact stiffnesses dP on each owned particle [n_owned] (the trace of
        its diagonal block of K without the geometric term, over 1)."""
        return self._scatter_abs @ np.concatenate([s.dP, s.dPw])

    def particle_stiffness_blocks(self, s: ContactState) -> np.ndarray:
        """Each owned particle's diagonal block of K without the geometric term, sum of
        dP n n^T over its contacts, as [n_owned, 6]: xx, yy, zz, xy, xz, yz."""
        m = len(s.dP)
        nn = np.empty((m + len(s.dPw), 6))   # pairs, then walls: filled in place
        for rows, n, dP in ((nn[:m], s.n, s.dP), (nn[m:], s.nw, s.dPw)):
            for j, (u, w) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
                np.multiply(n[:, u], n[:, w], out=rows[:, j])
            rows *= dP[:, None]
        return np.asarray(self._scatter_abs @ nn)

    def contact_counts(self, s: ContactState) -> np.ndarray:
        """Number of force-carrying contacts (pairs and walls) on each owned particle."""
        return self._scatter_abs @ np.concatenate([s.P > 0, s.Pw > 0]).astype(float)

    def energy(self, s: ContactState) -> float:
        """This rank's share of U = sum 2/5 P delta (frozen gamma_NL)."""
        e = 0.4 * (np.dot(self.weight, s.P * np.maximum(s.delta, 0.0))
                   + np.dot(s.Pw, np.maximum(s.delta_w, 0.0)))
        return float(e)

    def force_sums(self, s: ContactState):
        """This rank's (sum of P, number of force-carrying contacts), pairs counted once."""
        # P = 0 off contact, so the sums need no masks
        return (float(np.dot(self.weight, s.P) + s.Pw.sum()),
                float(np.dot(self.weight, s.P > 0) + np.count_nonzero(s.Pw > 0)))

    def wall_forces(self, s: ContactState, n_walls: int) -> np.ndarray:
        """Force the particles exert on each wall [n_walls, 3] (this rank's share)."""
        f = -s.Pw[:, None] * s.nw
        return np.stack([np.bincount(self.ww, f[:, c], minlength=n_walls) for c in range(3)],
                        axis=1)

    def radius(self, s: ContactState):
        return contact_radius(self.rstar, s.delta), contact_radius(self.r[self.wp], s.delta_w)
