"""Contact detection: a Verlet list of candidate pairs and wall contacts, with a skin.

Candidates are every pair (at least one endpoint owned by this rank) closer than
R_i + R_j + margin, and every owned particle within margin of a wall.  The list stays valid
while the two largest displacements since it was built sum to less than margin: a pair left
out was at least margin apart, and closing that gap takes both of its particles' moves
(`drift`, half that sum, is what the solvers compare with margin/2; a particle against a
fixed wall is covered too, its own move being at most the sum).  In a rearrangement of a
compacted bed a few particles move while the rest stand still, so this holds the list longer
than the largest displacement alone (margin/2) would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from gran_petsc.rows import norms


@dataclass
class NeighborList:
    a: np.ndarray      # [m] local index, petsc(a) < petsc(b): the same pair on every rank
    b: np.ndarray      # [m]
    wp: np.ndarray     # [k] owned local index of a wall candidate
    ww: np.ndarray     # [k] wall index, ascending (Contacts slices the candidates by wall)
    x_ref: np.ndarray  # [n_owned, 3] owned positions at build time
    margin: float

    def displacements(self, x_owned: np.ndarray) -> np.ndarray:
        """Each owned particle's displacement since the build."""
        return norms(x_owned - self.x_ref)


def top_two(u: np.ndarray) -> np.ndarray:
    """The two largest of this rank's displacements u (zeros where it has fewer)."""
    if len(u) > 2:
        # argmax and two maxima: 24x faster than np.partition at 40,000 (20 against 480 us,
        # twice per FIRE iteration)
        i = int(np.argmax(u))
        return np.array([u[i], max(u[:i].max(initial=-np.inf), u[i + 1:].max(initial=-np.inf))])
    return np.sort(np.concatenate([np.zeros(2 - len(u)), u]))[::-1]


def drift(tops: np.ndarray) -> float:
    """Half the sum of the two largest displacements over all ranks, from each rank's
    top_two (rows): the list holds while this is below margin/2."""
    return 0.5 * float(np.sort(np.asarray(tops, float).ravel())[-2:].sum())


def find_pairs(x, r, petsc, n_owned, margin):
    """Candidate pairs among local particles x [n,3]; ghost-ghost pairs are dropped."""
    if len(x) < 2:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    # unbalanced (midpoint splits): built faster, the same pairs
    tree = cKDTree(x, balanced_tree=False)
    reach = (2.0 * r.max() + margin) * (1.0 + 1e-12)
    pairs = tree.query_pairs(reach, output_type="ndarray")
    a, b = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    keep = (a < n_owned) | (b < n_owned)
    a, b = a[keep], b[keep]
    swap = petsc[a] > petsc[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    # Exact test in a rank-independent order of operations, so both owners of a cross-rank
    # pair agree on whether it is a candidate.
    dx = np.take(x, a, axis=0)
    dx -= np.take(x, b, axis=0)
    d2 = dx[:, 0] * dx[:, 0] + dx[:, 1] * dx[:, 1] + dx[:, 2] * dx[:, 2]
    lim = r[a] + r[b] + margin
    keep = d2 < lim * lim
    a, b = a[keep], b[keep]
    # sorted by (petsc a, petsc b): a CSR matrix of the pairs' indices sorts them by rows
    # (a counting sort) and within rows (short sorts): 2.4x faster than an argsort of a
    # combined key (40,000 spheres: 4.7 against 11.3 ms), 5x faster than lexsort
    n = int(petsc.max()) + 1
    order = sparse.csr_matrix((np.arange(len(a)), (petsc[a], petsc[b])), shape=(n, n))
    order.sort_indices()
    order = order.data
    return a[order], b[order]


def find_wall_candidates(x_owned, r_owned, walls, margin):
    wp, ww = [], []
    for w, wall in enumerate(walls):
        gamma = wall.contact(x_owned, r_owned)[0]
        idx = np.flatnonzero(gamma > -margin)
        wp.append(idx)
        ww.append(np.full(len(idx), w, np.int64))
    if not wp:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    return np.concatenate(wp).astype(np.int64), np.concatenate(ww)


def build(x_local, r_local, petsc_local, n_owned, walls, margin) -> NeighborList:
    a, b = find_pairs(x_local, r_local, petsc_local, n_owned, margin)
    wp, ww = find_wall_candidates(x_local[:n_owned], r_local[:n_owned], walls, margin)
    return NeighborList(a, b, wp, ww, x_local[:n_owned].copy(), margin)
