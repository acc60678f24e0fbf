"""The Verlet list: it holds every contact for as long as the system says it is valid."""

import numpy as np
from mpi4py import MPI

from gran_petsc import neighbors
from gran_petsc import options as gopt
from gran_petsc.bed import Bed
from gran_petsc.scene import Material
from gran_petsc.system import ParticleSystem
from gran_petsc.walls import Cylinder, Plane

gopt.apply_builtin()


def _bed(seed=5):
    """288 spheres on a jittered grid whose gaps straddle the margin (0.4 mean radii), so
    that pairs just outside the list can close, between a floor and a die wall."""
    rng = np.random.default_rng(seed)
    g = np.arange(6) * 2.45
    x = np.stack(np.meshgrid(g, g, np.arange(8) * 2.45, indexing="ij"), -1).reshape(-1, 3)
    x = x - x.mean(axis=0) + rng.uniform(-0.08, 0.08, x.shape)
    r = rng.uniform(0.95, 1.05, len(x))
    walls = [Plane("floor", np.array([0, 0, x[:, 2].min() - 1.3]), np.array([0.0, 0.0, 1.0])),
             Cylinder("die", np.array([0.0, 0.0, 0.0]), np.array([0, 0, 1.0]),
                      float(np.hypot(x[:, 0], x[:, 1]).max()) + 1.3)]
    return Bed(x, r, np.zeros(len(x), int)), walls


def _missed(s, x):
    """Pairs and wall contacts closed at x (gap < 0) that the list does not hold."""
    nl, gid = s.contacts.nl, s.halo.gid
    listed = set(zip(gid[nl.a].tolist(), gid[nl.b].tolist()))
    listed |= {(j, i) for i, j in listed}
    d = np.linalg.norm(x[:, None] - x[None], axis=2) - s.r[:, None] - s.r[None]
    i, j = np.nonzero(np.triu(d < 0, 1))
    miss = [(a, b) for a, b in zip(i.tolist(), j.tolist()) if (a, b) not in listed]
    walls = set(zip(gid[nl.wp].tolist(), nl.ww.tolist()))
    for w, wall in enumerate(s.walls):
        gamma = wall.contact(x, s.r)[0]
        miss += [(a, f"wall {w}") for a in np.flatnonzero(gamma > 0) if (a, w) not in walls]
    return miss


def test_list_holds_every_contact_while_valid():
    """Random moves of the kind a rearrangement makes (a few particles far, the rest a
    little): every state the system calls valid has all its contacts in the list, and the
    list holds a lone particle's move of up to nearly the whole margin (the two largest
    displacements must sum to the margin; margin/2 for the largest alone before)."""
    bed, walls = _bed()
    s = ParticleSystem(MPI.COMM_WORLD, bed, [Material(100.0, 0.3)], walls, skin=0.4)
    s.rebuild()
    x0 = s.x_owned().copy()      # np 1: owned = all, in PETSc order = gid order
    assert np.array_equal(s.halo.gid, np.arange(bed.n))
    m = s.margin
    # pairs left out of the list whose gap is within 0.3 margin of it: moved head-on they
    # close as soon as their two moves sum to a little more than the margin
    nl = s.contacts.nl
    dist = np.linalg.norm(x0[:, None] - x0[None], axis=2) - s.r[:, None] - s.r[None]
    near = np.zeros_like(dist, bool)
    near[nl.a, nl.b] = near[nl.b, nl.a] = True
    oi, oj = np.nonzero(np.triu((dist < 1.3 * m) & ~near, 1))
    assert len(oi) > 20
    rng = np.random.default_rng(1)
    valid = invalid = closed = 0
    for trial in range(400):
        x = x0 + rng.normal(0.0, 0.01 * m, x0.shape)
        if trial % 2:    # a rearrangement: a few particles far, in any direction
            few = rng.choice(bed.n, rng.integers(1, 4), replace=False)
            u = rng.normal(size=(len(few), 3))
            u *= rng.uniform(0.2, 1.0, (len(few), 1)) * m / np.linalg.norm(u, axis=1)[:, None]
            x[few] += u
        else:            # an out-of-list pair head-on
            k = rng.integers(len(oi))
            i, j = oi[k], oj[k]
            e = (x0[j] - x0[i]) / np.linalg.norm(x0[j] - x0[i])
            x[i] += rng.uniform(0.3, 0.8) * m * e
            x[j] -= rng.uniform(0.3, 0.8) * m * e
            closed += np.linalg.norm(x[j] - x[i]) < s.r[i] + s.r[j]
        s.X.setArray(x.ravel())
        ev = s.evaluate()
        d = np.sort(np.linalg.norm(x - x0, axis=1))
        assert ev.valid == (d[-1] + d[-2] <= m)
        if ev.valid:
            valid += 1
            assert not _missed(s, x), trial
        else:
            invalid += 1
    assert valid > 50 and invalid > 50 and closed > 20
    # one particle moved by 0.9 margin straight at its nearest neighbour outside the list:
    # still valid, no contact missed
    x = x0.copy()
    s.X.setArray(x.ravel())
    out = ~np.isin(np.arange(bed.n), np.concatenate([nl.a, nl.b]))
    np.fill_diagonal(dist, np.inf)
    i = int(np.argmin(np.where(out, dist.min(axis=1), np.inf))) if out.any() else 0
    j = int(np.argmin(dist[i]))
    x[i] += 0.9 * m * (x0[j] - x0[i]) / np.linalg.norm(x0[j] - x0[i])
    s.X.setArray(x.ravel())
    assert s.evaluate().valid and not _missed(s, x)


def test_drift_is_half_the_two_largest_over_ranks():
    assert neighbors.drift([[0.3, 0.1], [0.2, 0.0]]) == 0.25
    assert neighbors.drift([[0.3, 0.25], [0.2, 0.0]]) == 0.275
    assert list(neighbors.top_two(np.array([0.1]))) == [0.1, 0.0]
    assert list(neighbors.top_two(np.array([0.1, 0.5, 0.3, 0.2]))) == [0.5, 0.3]
    # a tie, the maximum at either end, and against a full sort
    assert list(neighbors.top_two(np.array([0.4, 0.1, 0.4]))) == [0.4, 0.4]
    assert list(neighbors.top_two(np.array([0.1, 0.2, 0.9]))) == [0.9, 0.2]
    u = np.random.default_rng(3).random(1001)
    assert list(neighbors.top_two(u)) == list(np.sort(u)[::-1][:2])


def test_find_pairs_is_every_close_pair_in_petsc_order():
    """The candidate pairs are exactly those closer than R_a + R_b + margin with an owned end,
    each once with petsc(a) < petsc(b), sorted by (petsc a, petsc b) whatever the local order
    (the order fixes the summation order, so that np 1 and np 2 agree to the last bit)."""
    bed, _ = _bed(seed=7)
    rng = np.random.default_rng(3)
    petsc = rng.permutation(bed.n)          # local index -> PETSc index, shuffled
    n_owned, margin = 200, 0.6              # the rest play ghosts
    a, b = neighbors.find_pairs(bed.x, bed.r, petsc, n_owned, margin)
    d = np.linalg.norm(bed.x[:, None] - bed.x[None], axis=2)
    close = d < bed.r[:, None] + bed.r[None] + margin
    i, j = np.nonzero(np.triu(close, 1) & ((np.arange(bed.n) < n_owned)[:, None]
                                          | (np.arange(bed.n) < n_owned)[None]))
    want = sorted((min(petsc[p], petsc[q]), max(petsc[p], petsc[q])) for p, q in zip(i, j))
    assert len(want) > 500
    assert list(zip(petsc[a].tolist(), petsc[b].tolist())) == want


def test_row_norms():
    from gran_petsc.rows import norms, sq_norms

    v = np.random.default_rng(0).normal(size=(1000, 3))
    assert np.allclose(norms(v), np.linalg.norm(v, axis=1), rtol=1e-15, atol=0)
    assert np.allclose(sq_norms(v), (v * v).sum(axis=1), rtol=1e-15, atol=0)


def test_fire_hands_on_the_displacements_it_computed():
    """FIRE computes each step's displacements since the build (for the list's drift) and
    hands them to the next evaluation: they are those of the position it stepped to, to
    the last bit, through rebuilds (a squeezed bed in a closed box relaxes)."""
    from gran_petsc.equilibrium import Equilibrium

    bed, walls = _bed()
    x = bed.x * 0.8                                   # overlaps of ~0.04 radii
    walls = [Plane("floor", np.array([0, 0, x[:, 2].min() - 0.9]), np.array([0.0, 0.0, 1.0])),
             Plane("top", np.array([0, 0, x[:, 2].max() + 0.9]), np.array([0.0, 0.0, -1.0])),
             Cylinder("die", np.array([0.0, 0.0, 0.0]), np.array([0, 0, 1.0]),
                      float(np.hypot(x[:, 0], x[:, 1]).max()) + 0.9)]
    bed = Bed(x, bed.r, bed.species)
    s = ParticleSystem(MPI.COMM_WORLD, bed, [Material(100.0, 0.3)], walls, skin=0.4)
    s.rebuild()
    checked = []
    hint = s.hint_displacements

    def check(disp):
        checked.append(np.array_equal(disp, s.contacts.nl.displacements(s.x_owned())))
        hint(disp)

    s.hint_displacements = check
    eq = Equilibrium(s, method="fire")
    eq.ftol, eq.max_it = 1e-12, 250
    eq.solve()
    assert len(checked) > 200 and all(checked) and s.rebuilds > 3
