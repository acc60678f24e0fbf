"""Ballistic deposition with restructuring: tangency, stability, packing, determinism, input."""

import math

import numpy as np
import pytest
from scipy.optimize import nnls
from scipy.spatial import cKDTree

from gran_petsc.deposition import DepositionError, ballistic_deposition, sample_radii
from gran_petsc.packing import bed_summary, packing_profile

R = 0.125
TOL = 1e-9 * R


def gaps(x, r, die_radius, floor_z, center):
    """Sphere-sphere pairs (within reach) with their gaps; floor and wall gaps per sphere."""
    pairs = cKDTree(x).query_pairs(2 * r.max() * (1 + 1e-6), output_type="ndarray")
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    pair_gap = d - r[pairs[:, 0]] - r[pairs[:, 1]]
    floor_gap = x[:, 2] - floor_z - r
    rh = np.hypot(x[:, 0] - center[0], x[:, 1] - center[1])
    wall_gap = die_radius - rh - r
    return pairs, pair_gap, floor_gap, wall_gap


CASES = {
    # name: (radii, die radius, floor_z, center)
    "mono": (sample_radii(300, R), 1.0, 0.0, (0.0, 0.0)),
    "uniform": (sample_radii(300, R, "uniform", 0.4, rng=np.random.default_rng(5)), 0.9, -1.5,
                (2.0, -1.0)),
    "lognormal": (sample_radii(300, R, "lognormal", 0.35, rng=np.random.default_rng(6)), 1.1,
                  0.25, (0.0, 0.0)),
    "narrow": (sample_radii(150, R), 0.32, 0.0, (0.0, 0.0)),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def bed(request):
    r, rc, fz, c = CASES[request.param]
    x = ballistic_deposition(r, rc, floor_z=fz, center=c, rng=np.random.default_rng(11))
    return x, r, rc, fz, c


@pytest.mark.xdist_group("test_deposition")   # shares the module fixture's run
def test_no_overlap_and_inside_die(bed):
    x, r, rc, fz, c = bed
    assert x.shape == (len(r), 3) and np.all(np.isfinite(x))
    _, pair_gap, floor_gap, wall_gap = gaps(x, r, rc, fz, c)
    assert pair_gap.min() >= -TOL
    assert floor_gap.min() >= -TOL
    assert wall_gap.min() >= -TOL
    assert np.any(floor_gap <= TOL) and np.any(pair_gap <= TOL)


@pytest.mark.xdist_group("test_deposition")   # shares the module fixture's run
def test_every_sphere_rests_stably(bed):
    """On the floor, or gravity (+z) is a non-negative combination of its support normals
    (contacts at tangency with spheres placed before it, the wall)."""
    x, r, rc, fz, c = bed
    pairs, pair_gap, floor_gap, wall_gap = gaps(x, r, rc, fz, c)
    support = [[] for _ in r]
    for (i, j), g in zip(pairs, pair_gap):
        if g <= TOL:
            support[max(i, j)].append(min(i, j))
    for i in range(len(r)):
        if floor_gap[i] <= TOL:
            continue
        normals = [(x[i] - x[j]) / np.linalg.norm(x[i] - x[j]) for j in support[i]]
        if wall_gap[i] <= TOL:
            h = x[i, :2] - np.asarray(c)
            normals.append(np.r_[-h / np.linalg.norm(h), 0.0])
        assert normals, f"sphere {i} floats"
        mu, res = nnls(np.array(normals).T, np.array([0.0, 0.0, 1.0]))
        assert res < 1e-6, f"sphere {i} is not in equilibrium on its supports"


def test_sphere_on_sphere_against_wall_matches_closed_form():
    """Die too narrow for two side by side: the second sphere rolls off the first onto the
    wall and slides down it to the opposite side, resting on the sphere and the wall."""
    rc = 1.2 * R
    x = ballistic_deposition(np.full(2, R), rc, rng=np.random.default_rng(3))
    w = rc - R
    g = np.hypot(*x[0, :2])
    assert x[0, 2] == pytest.approx(R, abs=TOL)
    assert np.hypot(*x[1, :2]) == pytest.approx(w, abs=TOL)
    # lowest point of the sphere/cylinder curve: diametrically opposite the first sphere
    assert np.dot(x[1, :2], x[0, :2]) == pytest.approx(-w * g, abs=1e-9)
    assert x[1, 2] == pytest.approx(R + math.sqrt((2 * R) ** 2 - (w + g) ** 2), abs=TOL)


@pytest.mark.parametrize("ratio", [1.0 + 1e-7, 2.0, 2.0 + 1e-9])
def test_degenerate_narrow_dies(ratio):
    """Dies a hair wider than a sphere, or exactly two diameters wide (spheres wedged level
    between a sphere and the wall): still no overlap and every sphere held."""
    r = np.full(80, R)
    rc = ratio * R
    x = ballistic_deposition(r, rc, rng=np.random.default_rng(1))
    pairs, pair_gap, floor_gap, wall_gap = gaps(x, r, rc, 0.0, (0.0, 0.0))
    assert min(pair_gap.min(), floor_gap.min(), wall_gap.min()) >= -TOL
    for i in range(1, len(r)):
        d = np.linalg.norm(x[:i] - x[i], axis=1) - 2 * R
        normals = [(x[i] - x[j]) / np.linalg.norm(x[i] - x[j]) for j in np.flatnonzero(d <= TOL)]
        if wall_gap[i] <= TOL:
            normals.append(np.r_[-x[i, :2] / np.linalg.norm(x[i, :2]), 0.0])
        assert nnls(np.array(normals).T, np.array([0.0, 0.0, 1.0]))[1] < 1e-6, i


def test_single_sphere_rests_on_floor():
    x = ballistic_deposition([0.3], 1.0, floor_z=2.0, center=(1.0, 1.0),
                             rng=np.random.default_rng(0))
    assert x[0, 2] == pytest.approx(2.3, abs=1e-12)
    assert np.hypot(x[0, 0] - 1.0, x[0, 1] - 1.0) <= 0.7


def test_bulk_packing_fraction_and_wall_layering():
    rc = 3.0
    r = np.full(5000, R)
    x = ballistic_deposition(r, rc, rng=np.random.default_rng(2024))
    s = bed_summary(x, r, rc)
    assert 9 * 2 * R < s["bed_height"] < 14 * 2 * R
    assert 0.55 <= s["packing_fraction_bulk"] <= 0.61
    # restructured deposits: ~3 supports below and ~3 spheres above each sphere
    assert 5.5 < s["contacts_per_particle_bulk"] < 6.5
    prof = packing_profile(x, r, rc, bins=40)
    d, phi = prof["wall_distance"] / R, prof["phi_wall"]
    bulk = s["packing_fraction_bulk"]
    assert phi[d < 0.3].max() < 0.25                       # vanishes at the wall
    peak = phi[(d > 0.9) & (d < 1.8)].max()                 # first layer, centres at r_wall - R
    trough = phi[(d > 1.8) & (d < 2.6)].min()
    assert peak > bulk - 0.01 and peak - trough > 0.05
    assert np.all(np.abs(phi[d > 5] - bulk) < 0.04)
    # centres pile up at r_wall - R: a number-density peak many times the bulk density
    wall_gap = np.maximum(rc - np.hypot(x[:, 0], x[:, 1]) - R, 0.0) / R   # -1e-15 -> 0
    mid = (x[:, 2] > 4 * R) & (x[:, 2] < s["bed_height"] - 4 * R)
    shell = np.histogram(wall_gap[mid], bins=20, range=(0.0, 4.0))[0]
    assert shell[0] > 4 * np.median(shell[5:])


def test_deterministic_for_a_seed():
    r = sample_radii(200, R, "uniform", 0.3, rng=np.random.default_rng(1))
    a = ballistic_deposition(r, 0.8, rng=np.random.default_rng(7))
    b = ballistic_deposition(r, 0.8, rng=np.random.default_rng(7))
    c = ballistic_deposition(r, 0.8, rng=np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(sample_radii(50, R, "lognormal", 0.2, rng=np.random.default_rng(3)),
                          sample_radii(50, R, "lognormal", 0.2, rng=np.random.default_rng(3)))


def test_sample_radii_distributions():
    rng = np.random.default_rng(0)
    assert np.all(sample_radii(10, 0.2) == 0.2)
    u = sample_radii(20000, 0.2, "uniform", 0.25, rng=rng)
    assert u.min() >= 0.15 and u.max() <= 0.25 and abs(u.mean() - 0.2) < 1e-3
    ln = sample_radii(20000, 0.2, "lognormal", 0.5, rng=rng)
    assert ln.shape == (20000,) and ln.min() >= 0.2 / 3 and ln.max() <= 0.6
    assert abs(np.median(ln) - 0.2) < 0.005


@pytest.mark.parametrize("kwargs, match", [
    (dict(count=0, radius=R), "count"),
    (dict(count=2.5, radius=R), "count"),
    (dict(count=10, radius=-1.0), "radius"),
    (dict(count=10, radius=float("nan")), "radius"),
    (dict(count=10, radius=R, distribution="gauss"), "distribution"),
    (dict(count=10, radius=R, distribution="uniform", spread=1.0), "spread"),
    (dict(count=10, radius=R, distribution="uniform", spread=-0.1), "spread"),
    (dict(count=10, radius=R, distribution="lognormal", spread=0.0), "spread"),
    (dict(count=10, radius=R, distribution="lognormal", spread=float("nan")), "spread"),
])
def test_sample_radii_bad_input(kwargs, match):
    with pytest.raises(DepositionError, match=match):
        sample_radii(rng=np.random.default_rng(0), **kwargs)


@pytest.mark.parametrize("radii, die, match", [
    ([], 1.0, "non-empty"),
    ([0.1, 0.0], 1.0, "> 0"),
    ([0.1, -0.2], 1.0, "> 0"),
    ([0.1, float("nan")], 1.0, "finite"),
    ([0.1, 1.0], 1.0, "die_radius"),
    ([0.1], 0.0, "die_radius"),
    ([0.1], -2.0, "die_radius"),
])
def test_deposition_bad_input(radii, die, match):
    with pytest.raises(DepositionError, match=match):
        ballistic_deposition(np.array(radii, float), die, rng=np.random.default_rng(0))


def test_die_too_short():
    r = np.full(200, R)
    with pytest.raises(DepositionError, match="too short"):
        ballistic_deposition(r, 0.5, max_height=0.5, rng=np.random.default_rng(0))
    x = ballistic_deposition(r[:20], 0.5, max_height=5.0, rng=np.random.default_rng(0))
    assert np.max(x[:, 2] + R) <= 5.0
    assert issubclass(DepositionError, ValueError)
