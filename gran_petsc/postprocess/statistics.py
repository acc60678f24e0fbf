"""Per-step statistics of a packing, vectorised over contacts (numpy only, no Python loops
over particles or contacts).

Conventions (physics.md, paper Sec. 3.1):

* A stored contact is a pair ``(i, j)``; ``j >= 0`` is another particle, ``j = -1 - w`` is
  wall ``w``.  Contacts are an unordered set (any rank count, any order).
* Contact strain: particle-particle ``(overlap + gamma_nl)_+ / (R_i + R_j)``.  Particle-wall
  ``(overlap + gamma_nl)_+ / R_i``: a sphere pressed into a rigid plane by ``gamma`` carries the
  Hertz force of a sphere pair (its mirror image) overlapping by ``2 gamma``, relative to ``2R``.
* A contact counts (mechanical coordination, force/radius statistics) if its strain is
  ``> eps_tol``.  ``Z`` of a particle counts particle-particle contacts only.
* Distance of a centre from a wall surface: plane ``(x - point) . normal``; cylinder
  ``radius - |x - point|_perp`` (distance from the axis).  Bulk particles: centre farther than
  ``gap`` (mm) from every wall.  Rattlers are kept in every mean, as in the paper.
* Nearest neighbours (for N-bar of Eqs. 4-5): see :func:`neighbor_counts`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import binom

DEFAULT_NEIGHBOR_CUTOFF = 1.2


def wall_distances(x, walls, points):
    """Signed distances (n_walls, N) of centres from each wall surface, positive inside."""
    x = np.asarray(x, float)
    out = np.empty((len(walls), len(x)))
    for w, wall in enumerate(walls):
        d = x - np.asarray(points[w], float)
        a = np.asarray(wall.direction, float)
        if wall.kind == "cylinder":
            perp = d - np.outer(d @ a, a)
            out[w] = wall.radius - np.linalg.norm(perp, axis=1)
        else:
            out[w] = d @ a
    return out


def bulk_mask(dist, gap):
    """Particles whose centre is farther than ``gap`` from every wall (dist from
    :func:`wall_distances`)."""
    if len(dist) == 0:
        return np.ones(dist.shape[1] if dist.ndim == 2 else 0, bool)
    return np.all(dist > gap, axis=0)


def contact_strain(i, j, overlap, gamma_nl, radius):
    """(overlap + gamma_nl)_+ / (R_i + R_j) (pp) or / R_i (particle-wall)."""
    i = np.asarray(i)
    j = np.asarray(j)
    pp = j >= 0
    r = np.asarray(radius, float)
    denom = r[i] + np.where(pp, r[np.where(pp, j, 0)], 0.0)
    return np.maximum(np.asarray(overlap, float) + np.asarray(gamma_nl, float), 0.0) / denom


def particle_coordination(i, j, n, mask=None):
    """Per-particle number of particle-particle contacts (selected by ``mask``)."""
    i = np.asarray(i)
    j = np.asarray(j)
    sel = j >= 0
    if mask is not None:
        sel = sel & mask
    return (np.bincount(i[sel], minlength=n) + np.bincount(j[sel], minlength=n))[:n]


def wall_coordination(i, j, n, mask=None):
    """Per-particle number of particle-wall contacts (selected by ``mask``)."""
    i = np.asarray(i)
    sel = np.asarray(j) < 0
    if mask is not None:
        sel = sel & mask
    return np.bincount(i[sel], minlength=n)[:n]


def mean_coordination(z, bulk):
    """Mean of Z over the bulk particles (NaN when there are none)."""
    return float(z[bulk].mean()) if bulk.any() else float("nan")


def coordination_grid(i, j, strain, n, dist, eps_list, gap_list):
    """Mean Z for every (eps_tol, gap) pair: array (len(eps_list), len(gap_list))."""
    out = np.full((len(eps_list), len(gap_list)), np.nan)
    bulks = [bulk_mask(dist, g) for g in gap_list]
    for a, eps in enumerate(eps_list):
        z = particle_coordination(i, j, n, strain > eps)
        for b, bulk in enumerate(bulks):
            out[a, b] = mean_coordination(z, bulk)
    return out


def neighbor_counts(x, radius, which, cutoff=DEFAULT_NEIGHBOR_CUTOFF):
    """Number of nearest neighbours of the particles ``which`` (bool mask or indices).

    Definition: j is a nearest neighbour of i when their centres are closer than
    ``cutoff * (R_i + R_j)`` (default 1.2).  Why: Eq. 4 treats the Z contacts of a particle as
    a binomial draw among its N candidate neighbours; the candidates are the particles of the
    first coordination shell that are touching or nearly touching (surface gap below 20 % of
    the contact distance), i.e. those that compaction can bring into contact.  In a jammed
    monodisperse bed g(r) has its contact peak at r = R_i + R_j and a first minimum near
    1.3-1.4 contact distances, before the split second peak (sqrt(3) and 2 diameters); 1.2
    keeps the contact peak and its near-contact tail, lies well inside the first shell and is
    insensitive to the exact position of the
    first minimum.  The cutoff is an option (``--neighbor-cutoff``); N-bar is also reported
    from the moments of Z (Eq. 4: N = Z / (1 - Var Z / Z)), which needs no cutoff.
    """
    x = np.asarray(x, float)
    r = np.asarray(radius, float)
    idx = np.nonzero(which)[0] if np.asarray(which).dtype == bool else np.asarray(which)
    n = len(x)
    if len(idx) == 0 or n < 2:
        return np.zeros(len(idx), int)
    tree = cKDTree(x)
    pairs = tree.query_pairs(cutoff * 2.0 * r.max(), output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(len(idx), int)
    a, b = pairs[:, 0], pairs[:, 1]
    if np.ptp(r) > 1e-12 * r.max():  # unequal radii: apply the pair's own cut-off
        dx = x[a] - x[b]
        keep = np.einsum("ij,ij->i", dx, dx) < (cutoff * (r[a] + r[b])) ** 2
        a, b = a[keep], b[keep]
    cnt = np.bincount(a, minlength=n) + np.bincount(b, minlength=n)
    return cnt[idx]


def pair_distance_histogram(x, radius, rmax=1.8, bins=72):
    """Histogram of r / (R_i + R_j) for pairs closer than rmax contact distances, divided by
    the shell volume (a g(r) up to a constant); returns (centres, g)."""
    x = np.asarray(x, float)
    r = np.asarray(radius, float)
    if len(x) < 2:
        return np.array([]), np.array([])
    tree = cKDTree(x)
    pairs = tree.query_pairs(rmax * 2.0 * r.max(), output_type="ndarray")
    if len(pairs) == 0:
        return np.array([]), np.array([])
    a, b = pairs[:, 0], pairs[:, 1]
    s = np.linalg.norm(x[a] - x[b], axis=1) / (r[a] + r[b])
    edges = np.linspace(0.5, rmax, bins + 1)
    h = np.histogram(s, edges)[0].astype(float)
    c = 0.5 * (edges[1:] + edges[:-1])
    shell = (edges[1:] ** 3 - edges[:-1] ** 3)
    return c, h / shell


def gr_first_minimum(centres, g):
    """Position (in contact distances) of the first minimum of g after the contact peak."""
    if len(g) < 5 or not np.any(g > 0):
        return float("nan")
    k = int(np.argmax(g))
    sm = np.convolve(g, np.ones(3) / 3.0, mode="same")
    rng = np.nonzero((centres > centres[k]) & (centres < 1.6))[0]
    if len(rng) == 0:
        return float("nan")
    return float(centres[rng[np.argmin(sm[rng])]])


def binomial_from_moments(z):
    """Eq. 4: p = 1 - Var(Z)/Z-bar, N-bar = Z-bar / p, N = ceil(N-bar).

    Returns (N-bar, p, N); NaN/0 when the moments give no valid binomial (p <= 0)."""
    z = np.asarray(z, float)
    if len(z) < 2:
        return float("nan"), float("nan"), 0
    m, v = z.mean(), z.var()
    if m <= 0:
        return float("nan"), float("nan"), 0
    p = 1.0 - v / m
    if not 0.0 < p <= 1.0:
        return float("nan"), float("nan"), 0
    nbar = m / p
    return float(nbar), float(p), int(math.ceil(nbar - 1e-9))


def binomial_pmf(n, p, k):
    """B(n, p) probabilities at the integers k (zero where undefined)."""
    k = np.asarray(k)
    if n <= 0 or not (0.0 < p <= 1.0):
        return np.zeros(len(k))
    return binom.pmf(k, n, p)


def fabric_tensor(normals, weights=None):
    """sum w n(x)n / sum w (material fabric for w = 1, force fabric for w = f)."""
    nrm = np.asarray(normals, float)
    if len(nrm) == 0:
        return np.full((3, 3), np.nan)
    w = np.ones(len(nrm)) if weights is None else np.asarray(weights, float)
    tot = w.sum()
    if tot <= 0:
        return np.full((3, 3), np.nan)
    cols = [np.ascontiguousarray(nrm[:, k]) for k in range(3)]
    wc = [w * c for c in cols]
    a = np.empty((3, 3))
    for p in range(3):
        for q in range(p, 3):
            a[p, q] = a[q, p] = np.dot(wc[p], cols[q])
    return a / tot


def fabric_summary(a):
    """(eigenvalues descending, anisotropy = Frobenius norm of the deviator a - tr(a)/3 I)."""
    if not np.all(np.isfinite(a)):
        return np.full(3, np.nan), float("nan")
    ev = np.sort(np.linalg.eigvalsh(0.5 * (a + a.T)))[::-1]
    dev = a - np.trace(a) / 3.0 * np.eye(3)
    return ev, float(np.sqrt(np.sum(dev * dev)))


def zz_component(a):
    """Axial (z) component of a fabric tensor, the loading direction of the die."""
    return float(a[2, 2])


def profile(dist, values, edges):
    """Mean and count of ``values`` in bins of ``dist`` (NaN for empty bins)."""
    dist = np.asarray(dist, float)
    values = np.asarray(values, float)
    k = np.digitize(dist, edges) - 1
    ok = (k >= 0) & (k < len(edges) - 1)
    cnt = np.bincount(k[ok], minlength=len(edges) - 1)
    s = np.bincount(k[ok], values[ok], minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)
    return mean, cnt


def normalize_by_mean(v):
    v = np.asarray(v, float)
    m = v.mean() if len(v) else float("nan")
    return v / m if len(v) and m > 0 else v
