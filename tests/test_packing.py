"""Bed statistics: point-sampling packing fraction, contacts, profiles."""

import math

import numpy as np
import pytest

from gran_petsc.packing import bed_summary, packing_profile


def cubic_lattice(a, die_radius, layers, offset=(0.0, 0.0), floor_z=0.0):
    """Simple cubic lattice, spacing 2a, spheres of radius a sitting on the floor."""
    g = np.arange(-die_radius, die_radius + 1e-9, 2 * a)
    xx, yy, zz = np.meshgrid(g, g, floor_z + a + 2 * a * np.arange(layers), indexing="ij")
    x = np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])
    x = x[np.hypot(x[:, 0], x[:, 1]) <= die_radius - a]
    x[:, :2] += offset
    return x, np.full(len(x), a)


def test_simple_cubic_bulk_fraction_and_contacts():
    x, r = cubic_lattice(0.1, 2.0, 15, offset=(0.5, -0.3), floor_z=1.0)
    s = bed_summary(x, r, 2.0, floor_z=1.0, center=(0.5, -0.3), rng=np.random.default_rng(1))
    assert s["count"] == len(r)
    assert s["bed_height"] == pytest.approx(3.0)
    assert s["packing_fraction_bulk"] == pytest.approx(math.pi / 6, abs=0.01)
    assert s["packing_fraction_bulk_stderr"] < 0.002
    assert s["contacts_per_particle_bulk"] == 6.0
    assert s["rattler_fraction_bulk"] == 0.0
    assert s["floor_contacts"] == np.sum(x[:, 2] < 1.15)
    assert 4.0 < s["contacts_per_particle"] < 6.0


def test_polydisperse_estimator_matches_exact_volume():
    """Disjoint spheres of mixed sizes well inside the region: fraction = volume ratio."""
    rng = np.random.default_rng(0)
    pts = np.array([[i, j, k] for i in range(-3, 4) for j in range(-3, 4) for k in range(6)],
                   float) * 0.5 + [0.0, 0.0, 1.25]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < 1.3]
    r = rng.uniform(0.05, 0.24, len(pts))
    # a small sphere outside the bulk cylinder sets the top: the bulk region (gap 0.2 from
    # wall, floor, top) then holds every other sphere in full
    pts = np.vstack([pts, [1.9, 0.0, 4.5]])
    s = bed_summary(pts, np.r_[r, 0.05], 2.0, gap=0.2, n_samples=1_000_000, rng=rng)
    vol = math.pi * 1.8**2 * (4.55 - 0.2 - 0.2)
    assert s["packing_fraction_bulk"] == pytest.approx(np.sum(4 / 3 * math.pi * r**3) / vol,
                                                       abs=4 * s["packing_fraction_bulk_stderr"])


def test_wall_and_floor_contacts():
    x = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.3], [0.9, 0.0, 0.5]])
    s = bed_summary(x, np.full(3, 0.1), 1.0)
    assert (s["floor_contacts"], s["wall_contacts"]) == (1, 1)
    assert s["contacts_per_particle"] == pytest.approx(4 / 3)
    assert s["sphere_contacts_per_particle"] == pytest.approx(2 / 3)
    assert math.isnan(s["packing_fraction_bulk"])            # too shallow for a bulk region


def test_profiles_of_a_cubic_lattice():
    a = 0.1
    x, r = cubic_lattice(a, 2.0, 10)
    prof = packing_profile(x, r, 2.0, bins=40, n_samples=400_000, rng=np.random.default_rng(2))
    z, phi = prof["z"], prof["phi_z"]
    assert z.shape == phi.shape == (40,)
    # a layer's cross-section at height z: pi (a^2 - (z - z_c)^2) / (2a)^2, averaged over the
    # bin (width h, 4 bins per layer), times the share of the die covered by lattice columns
    h = z[1] - z[0]
    zc = a + 2 * a * np.floor(z / (2 * a))
    exact = math.pi * (a**2 - (z - zc) ** 2 - h**2 / 12) / (2 * a) ** 2
    area = len(x) / 10 * (2 * a) ** 2 / (math.pi * 2.0**2)    # lattice columns / die area
    assert np.allclose(phi, exact * area, atol=0.02)
    d, pw = prof["wall_distance"], prof["phi_wall"]
    assert d.shape == pw.shape == (40,) and d[0] > 0 and d[-1] < 10 * a
    assert np.all((pw >= 0) & (pw <= 1))
    assert pw[d < 0.02].max() < 0.1 and pw[d > 0.5].mean() == pytest.approx(math.pi / 6,
                                                                            abs=0.03)


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        bed_summary(np.zeros((3, 2)), np.ones(3), 1.0)
    with pytest.raises(ValueError, match="r must"):
        bed_summary(np.zeros((3, 3)), np.ones(2), 1.0)
    with pytest.raises(ValueError, match="bins"):
        packing_profile(np.zeros((1, 3)), np.ones(1), 2.0, bins=0)
