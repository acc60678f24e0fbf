"""Coordination, eps_tol and Gap filters, neighbours, fabric on hand-built contact sets."""

import math

import numpy as np
import pytest

from gran_petsc.postprocess import statistics as S
from gran_petsc.postprocess.reader import Wall

# 5 spheres of radius 0.5 (R_i + R_j = 1) in a die: bottom plane z=0, top plane z=10,
# cylinder radius 5 along z.
R = np.full(5, 0.5)
X = np.array([[0.0, 0.0, 5.0],     # far from every wall
              [4.2, 0.0, 5.0],     # 0.8 from the die
              [0.0, 0.0, 1.5],     # 1.5 from the bottom
              [0.0, 3.5, 8.0],     # 1.5 from the die, 2.0 from the top
              [0.0, 0.0, 6.0]])    # far
WALLS = [Wall("bottom", "plane", np.array([0.0, 0.0, 1.0]), float("nan")),
         Wall("top", "plane", np.array([0.0, 0.0, -1.0]), float("nan")),
         Wall("die", "cylinder", np.array([0.0, 0.0, 1.0]), 5.0)]
POINTS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [0.0, 0.0, 0.0]])

# contacts: strain = (overlap + gamma_nl)_+ / 1
CI = np.array([0, 0, 1, 2, 3, 4, 2, 1])
CJ = np.array([1, 2, 2, 3, 4, 0, -1, -3])
OVERLAP = np.array([2e-3, 7e-4, 2e-4, 7e-5, 3e-5, -1e-3, 4e-3, 1e-3])
GNL = np.array([0.0, 0.0, 0.0, 0.0, 3e-5, 5e-4, 0.0, 0.0])
# strains: 0.2 %, 0.07 %, 0.02 %, 0.007 %, 0.006 % (only with gamma_nl), 0 (negative), walls


def test_wall_distances_and_bulk():
    d = S.wall_distances(X, WALLS, POINTS)
    assert d[:, 1] == pytest.approx([5.0, 5.0, 0.8])
    assert d[:, 3] == pytest.approx([8.0, 2.0, 1.5])
    assert d[0, 2] == pytest.approx(1.5)
    assert S.bulk_mask(d, 0.5).tolist() == [True] * 5
    assert S.bulk_mask(d, 1.0).tolist() == [True, False, True, True, True]
    assert S.bulk_mask(d, 1.6).tolist() == [True, False, False, False, True]


def test_strain_pp_and_wall():
    s = S.contact_strain(CI, CJ, OVERLAP, GNL, R)
    assert s == pytest.approx([2e-3, 7e-4, 2e-4, 7e-5, 6e-5, 0.0, 8e-3, 2e-3])


@pytest.mark.parametrize("eps,z", [
    (1e-3, [1, 1, 0, 0, 0]),
    (5e-4, [2, 1, 1, 0, 0]),
    (1e-4, [2, 2, 2, 0, 0]),
    (5e-5, [2, 2, 3, 2, 1]),     # 0.006 % counts thanks to gamma_nl; walls never count
])
def test_coordination_eps_filter(eps, z):
    s = S.contact_strain(CI, CJ, OVERLAP, GNL, R)
    assert S.particle_coordination(CI, CJ, 5, s > eps).tolist() == z


def test_without_gamma_nl_the_weak_contact_drops():
    s = S.contact_strain(CI, CJ, OVERLAP, np.zeros(8), R)
    assert S.particle_coordination(CI, CJ, 5, s > 5e-5).tolist() == [2, 2, 3, 1, 0]


def test_coordination_grid_hand_values():
    s = S.contact_strain(CI, CJ, OVERLAP, GNL, R)
    d = S.wall_distances(X, WALLS, POINTS)
    g = S.coordination_grid(CI, CJ, s, 5, d, [1e-3, 5e-4, 5e-5], [0.5, 1.0, 1.6, 5.5])
    assert g[2, 0] == pytest.approx(10 / 5)          # all particles, eps 0.005 %
    assert g[2, 1] == pytest.approx(8 / 4)           # particle 1 excluded
    assert g[2, 2] == pytest.approx(3 / 2)           # bulk {0, 4}
    assert g[1, 1] == pytest.approx(3 / 4)           # z = [2,1,1,0,0] without particle 1
    assert g[0, 2] == pytest.approx(1 / 2)           # z = [1,1,0,0,0] on {0, 4}
    assert math.isnan(g[0, 3])                       # no bulk particle


def test_order_and_orientation_do_not_matter():
    rng = np.random.default_rng(0)
    perm = rng.permutation(8)
    i, j = CI[perm].copy(), CJ[perm].copy()
    swap = (j >= 0) & (rng.random(8) < 0.5)
    i[swap], j[swap] = j[swap], i[swap]
    s = S.contact_strain(i, j, OVERLAP[perm], GNL[perm], R)
    assert S.particle_coordination(i, j, 5, s > 5e-5).tolist() == [2, 2, 3, 2, 1]
    assert S.wall_coordination(i, j, 5, s > 5e-5).tolist() == [0, 1, 1, 0, 0]


def test_binomial_from_moments_eq4():
    nbar, p, n = S.binomial_from_moments(np.array([2, 2, 3, 2, 1]))
    assert p == pytest.approx(1 - 0.4 / 2.0)
    assert nbar == pytest.approx(2.5) and n == 3
    pmf = S.binomial_pmf(n, p, np.arange(4))
    assert pmf.sum() == pytest.approx(1.0)
    assert pmf[3] == pytest.approx(0.8 ** 3)
    assert math.isnan(S.binomial_from_moments(np.array([1, 5, 9]))[0])  # Var > mean


def test_neighbor_counts_cutoff():
    x = np.array([[0.0, 0, 0], [1.1, 0, 0], [2.2, 0, 0], [5.0, 0, 0]])
    r = np.full(4, 0.5)
    assert S.neighbor_counts(x, r, np.ones(4, bool), 1.2).tolist() == [1, 2, 1, 0]
    assert S.neighbor_counts(x, r, np.array([1]), 1.05).tolist() == [0]
    # unequal radii: the pair's own cut-off 1.2 (R_i + R_j)
    r2 = np.array([0.5, 0.4, 0.5, 0.5])   # 0-1: 1.1 > 1.08 ; 1-2: 1.1 > 1.08
    assert S.neighbor_counts(x, r2, np.ones(4, bool), 1.2).tolist() == [0, 0, 0, 0]
    r3 = np.array([0.5, 0.45, 0.5, 0.5])  # 1.2 * 0.95 = 1.14 > 1.1
    assert S.neighbor_counts(x, r3, np.ones(4, bool), 1.2).tolist() == [1, 2, 1, 0]


def test_fabric_tensors():
    n = np.eye(3)
    a = S.fabric_tensor(n)
    assert a == pytest.approx(np.eye(3) / 3)
    ev, an = S.fabric_summary(a)
    assert ev == pytest.approx([1 / 3] * 3) and an == pytest.approx(0.0, abs=1e-12)
    # force fabric: forces 2, 1, 1 along x, y, z
    af = S.fabric_tensor(n, np.array([2.0, 1.0, 1.0]))
    assert np.diag(af) == pytest.approx([0.5, 0.25, 0.25])
    ev, an = S.fabric_summary(S.fabric_tensor(np.array([[0, 0, 1.0], [0, 0, -1.0]])))
    assert ev == pytest.approx([1, 0, 0], abs=1e-12)
    assert an == pytest.approx(math.sqrt(6) / 3)


def test_profile_and_normalisation():
    m, c = S.profile([0.1, 0.2, 0.7, 3.0], [1.0, 3.0, 5.0, 9.0], np.array([0.0, 0.5, 1.0]))
    assert m.tolist() == [2.0, 5.0] and c.tolist() == [2, 1]
    assert S.normalize_by_mean([1.0, 3.0]).tolist() == [0.5, 1.5]


def test_choose_steps():
    from gran_petsc.postprocess.report import choose_steps

    keys = list(range(11))
    rhos = np.linspace(0.6, 0.7, 11)
    assert choose_steps(keys, rhos) == [0, 3, 7, 10]
    assert choose_steps(keys, rhos, [0.651, 0.6, 0.9]) == [0, 5, 10]
