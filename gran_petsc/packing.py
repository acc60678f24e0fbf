"""Bed statistics: packing fraction (bulk, vs height, vs distance from the die wall), contacts.

Packing fractions are Monte Carlo estimates: the fraction of uniformly sampled points of a
region that lie inside some sphere. "Inside some sphere" is one nearest-neighbour query in a
lifted 4-D space: a centre x_j gets the 4th coordinate sqrt(r_max^2 - r_j^2), so
|p - x_j|^2 + r_max^2 - r_j^2 < r_max^2 exactly when |p - x_j| < r_j (works for any radii).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from gran_petsc.observables import RATTLER_CONTACTS

__all__ = ["bed_summary", "packing_profile"]

_CONTACT_TOL = 1e-7     # contact if gap <= this * mean radius


def _check(x, r, die_radius):
    x = np.asarray(x, float)
    r = np.asarray(r, float)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
        raise ValueError(f"x must be a non-empty (N, 3) array, got shape {x.shape}")
    if r.shape != (x.shape[0],):
        raise ValueError(f"r must have shape ({x.shape[0]},), got {r.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r)) and np.all(r > 0)):
        raise ValueError("x must be finite and r finite and > 0")
    if not (math.isfinite(die_radius) and die_radius > 0):
        raise ValueError(f"die_radius must be > 0, got {die_radius}")
    return x, r, float(die_radius)


class _Occupancy:
    """Is a point inside some sphere? One k=1 query in the lifted 4-D space."""

    def __init__(self, x, r):
        self.rmax = float(r.max())
        lift = np.sqrt(np.maximum(self.rmax**2 - r**2, 0.0))
        self.tree = cKDTree(np.column_stack([x, lift]))

    def __call__(self, pts):
        q = np.column_stack([pts, np.zeros(len(pts))])
        d, _ = self.tree.query(q, k=1, distance_upper_bound=self.rmax, workers=-1)
        return d < self.rmax


def _cylinder_points(rng, n, center, r_in, r_out, z0, z1):
    """n points uniform in the annulus r_in <= rho <= r_out (by area), z0 <= z <= z1."""
    rho = np.sqrt(rng.uniform(r_in**2, r_out**2, n))
    ang = rng.uniform(0.0, 2.0 * math.pi, n)
    return np.column_stack([center[0] + rho * np.cos(ang), center[1] + rho * np.sin(ang),
                            rng.uniform(z0, z1, n)])


def _contacts(x, r, die_radius, floor_z, center):
    """Per-sphere contact counts: sphere-sphere, wall, floor (gap <= tol)."""
    tol = _CONTACT_TOL * float(r.mean())
    tree = cKDTree(x)
    pairs = tree.query_pairs(2.0 * float(r.max()) + tol, output_type="ndarray")
    n = len(r)
    if len(pairs):
        d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
        pairs = pairs[d - r[pairs[:, 0]] - r[pairs[:, 1]] <= tol]
    pp = np.bincount(pairs.ravel(), minlength=n) if len(pairs) else np.zeros(n, int)
    rh = np.hypot(x[:, 0] - center[0], x[:, 1] - center[1])
    wall = (die_radius - rh - r <= tol).astype(int)
    floor = (x[:, 2] - floor_z - r <= tol).astype(int)
    return pp, wall, floor


def bed_summary(x, r, die_radius, floor_z=0.0, center=(0.0, 0.0), gap=None,
                n_samples=400_000, rng=None) -> dict:
    """Statistics of a bed with centres x (N, 3) and radii r (N,) in a die.

    Bulk region: inside the die, at least `gap` (default 4 mean r) from the wall, the floor and
    the bed top (max z + r). Keys: count, bed_height, packing_fraction_bulk (+ _stderr, NaN if
    the bulk region is empty), contacts_per_particle (sphere-sphere + wall + floor, gap <=
    1e-7 mean r), sphere_contacts_per_particle, contacts_per_particle_bulk and
    rattler_fraction_bulk (bulk = centre in the bulk region; rattler: < 4 contacts),
    n_bulk_particles, wall_contacts, floor_contacts, mean_radius. rng None: default_rng(0).
    """
    x, r, die_radius = _check(x, r, die_radius)
    rng = np.random.default_rng(0 if rng is None else rng)
    rmean = float(r.mean())
    gap = 4.0 * rmean if gap is None else float(gap)
    top = float(np.max(x[:, 2] + r))
    out = {"count": int(len(r)), "bed_height": top - floor_z, "mean_radius": rmean,
           "gap": gap}
    z0, z1, rb = floor_z + gap, top - gap, die_radius - gap
    if z1 > z0 and rb > 0 and n_samples > 0:
        pts = _cylinder_points(rng, int(n_samples), center, 0.0, rb, z0, z1)
        phi = float(np.mean(_Occupancy(x, r)(pts)))
        out["packing_fraction_bulk"] = phi
        out["packing_fraction_bulk_stderr"] = math.sqrt(phi * (1 - phi) / int(n_samples))
    else:
        out["packing_fraction_bulk"] = math.nan
        out["packing_fraction_bulk_stderr"] = math.nan
    pp, wall, floor = _contacts(x, r, die_radius, floor_z, center)
    total = pp + wall + floor
    out["contacts_per_particle"] = float(total.mean())
    out["sphere_contacts_per_particle"] = float(pp.mean())
    out["wall_contacts"] = int(wall.sum())
    out["floor_contacts"] = int(floor.sum())
    rh = np.hypot(x[:, 0] - center[0], x[:, 1] - center[1])
    bulk = (rh <= rb) & (x[:, 2] >= z0) & (x[:, 2] <= z1)
    out["n_bulk_particles"] = int(bulk.sum())
    if bulk.any():
        out["contacts_per_particle_bulk"] = float(total[bulk].mean())
        out["rattler_fraction_bulk"] = float(np.mean(total[bulk] < RATTLER_CONTACTS))
    else:
        out["contacts_per_particle_bulk"] = math.nan
        out["rattler_fraction_bulk"] = math.nan
    return out


def packing_profile(x, r, die_radius, floor_z=0.0, center=(0.0, 0.0), bins=40,
                    n_samples=400_000, rng=None, gap=None, wall_range=None) -> dict:
    """Packing fraction vs height and vs distance from the die wall (point sampling).

    Height: `bins` z-bins over [floor_z, bed top], whole cross-section. Wall: `bins` bins of
    distance from the wall over [0, wall_range] (default min(die_radius, 10 mean r)), sampled
    at least `gap` (default 4 mean r) above the floor and below the top when the bed is deep
    enough. n_samples points per profile. Returns z, phi_z, wall_distance, phi_wall (arrays of
    bin centres and fractions; NaN for a bin without samples).
    """
    x, r, die_radius = _check(x, r, die_radius)
    rng = np.random.default_rng(0 if rng is None else rng)
    bins = int(bins)
    if bins <= 0:
        raise ValueError(f"bins must be a positive integer, got {bins}")
    rmean = float(r.mean())
    gap = 4.0 * rmean if gap is None else float(gap)
    wall_range = min(die_radius, 10.0 * rmean) if wall_range is None else \
        min(float(wall_range), die_radius)
    top = float(np.max(x[:, 2] + r))
    occ = _Occupancy(x, r)
    n = int(n_samples)

    def binned(values, inside, edges):
        idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
        tot = np.bincount(idx, minlength=len(edges) - 1)
        hit = np.bincount(idx, weights=inside, minlength=len(edges) - 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return 0.5 * (edges[1:] + edges[:-1]), np.where(tot > 0, hit / tot, np.nan)

    pts = _cylinder_points(rng, n, center, 0.0, die_radius, floor_z, top)
    z, phi_z = binned(pts[:, 2], occ(pts), np.linspace(floor_z, top, bins + 1))
    z0, z1 = (floor_z + gap, top - gap) if top - floor_z > 2 * gap + 2 * rmean else \
        (floor_z, top)
    pts = _cylinder_points(rng, n, center, die_radius - wall_range, die_radius, z0, z1)
    dist = die_radius - np.hypot(pts[:, 0] - center[0], pts[:, 1] - center[1])
    s, phi_w = binned(dist, occ(pts), np.linspace(0.0, wall_range, bins + 1))
    return {"z": z, "phi_z": phi_z, "wall_distance": s, "phi_wall": phi_w}
