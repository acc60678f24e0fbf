"""Contact-law kernels and stiffness blocks: closed forms and finite differences."""

import numpy as np
import pytest
from mpi4py import MPI

from gran_petsc import options as gopt
from gran_petsc.bed import Bed
from gran_petsc.laws import contact_radius, hertz, hertz_constant, nonlocal_compliance
from gran_petsc.scene import Material
from gran_petsc.system import ParticleSystem
from gran_petsc.walls import Cylinder, Plane

gopt.apply_builtin()


def test_hertz_constant_equal_spheres_and_wall():
    E, nu, R = 7000.0, 0.35, 0.125
    assert hertz_constant(E, nu, R, E, nu, R) == pytest.approx(
        E * np.sqrt(2 * R) / (3 * (1 - nu**2)), rel=1e-14)
    assert hertz_constant(E, nu, R) == pytest.approx(4 / 3 * E / (1 - nu**2) * np.sqrt(R),
                                                     rel=1e-14)


def test_hertz_constant_general():
    E1, nu1, R1, E2, nu2, R2 = 7000.0, 0.3, 0.1, 2000.0, 0.45, 0.2
    estar = 1 / ((1 - nu1**2) / E1 + (1 - nu2**2) / E2)
    rstar = R1 * R2 / (R1 + R2)
    assert hertz_constant(E1, nu1, R1, E2, nu2, R2) == pytest.approx(
        4 / 3 * estar * np.sqrt(rstar), rel=1e-14)


def test_hertz_force_and_derivative():
    nH = np.array([3.0, 3.0, 3.0])
    d = np.array([-0.1, 0.0, 0.04])
    P, dP = hertz(nH, d)
    assert P.tolist() == [0.0, 0.0, pytest.approx(3 * 0.04**1.5)]
    h = 1e-7
    Pp, _ = hertz(nH, d + h)
    Pm, _ = hertz(nH, d - h)
    assert dP[2] == pytest.approx((Pp[2] - Pm[2]) / (2 * h), rel=1e-7)
    assert contact_radius(0.5, np.array([0.02]))[0] == pytest.approx(0.1)


def test_nonlocal_compliance_values():
    E, nu, R = 1.0, 0.3, 1.0
    c_pi = nonlocal_compliance(1.0, E, nu, R)
    assert c_pi == pytest.approx((1 + nu) * (3 - 2 * nu) / (4 * np.pi * R * E))
    # sign change between 74 and 80 degrees for nu = 0.3..0.45 (physics.md)
    for nu_, lo, hi in ((0.35, 75, 81), (0.45, 71, 77)):
        assert nonlocal_compliance(np.sin(np.radians(lo) / 2), E, nu_, R) < 0
        assert nonlocal_compliance(np.sin(np.radians(hi) / 2), E, nu_, R) > 0


def _cluster(seed=3):
    rng = np.random.default_rng(seed)
    n = 9
    r = rng.uniform(0.8, 1.2, n)
    x = rng.uniform(-1.6, 1.6, (n, 3)) * np.array([1, 1, 1.5])
    # squeeze them so that many pairs overlap
    species = rng.integers(0, 2, n)
    walls = [Plane("floor", np.array([0, 0, -2.0]), np.array([0.1, 0.0, 1.0]) / np.hypot(0.1, 1)),
             Cylinder("die", np.array([0.05, -0.02, 0.0]), np.array([0, 0, 1.0]), 2.4)]
    mats = [Material(1000.0, 0.3), Material(400.0, 0.45)]
    return Bed(x, r, species), walls, mats


@pytest.mark.parametrize("mat_type", ["aij", "baij"])
def test_stiffness_matches_finite_differences(mat_type):
    bed, walls, mats = _cluster()
    s = ParticleSystem(MPI.COMM_WORLD, bed, mats, walls, skin=2.0, mat_type=mat_type,
                       stiffness="exact")
    s.rebuild()
    ev = s.evaluate()
    assert (ev.state.P > 0).sum() >= 5 and (ev.state.Pw > 0).sum() >= 2
    K = s.assemble(s.X)
    n = 3 * bed.n
    Kd = K.getValues(range(n), range(n))
    assert np.allclose(Kd, Kd.T, atol=1e-9 * abs(Kd).max())
    X0 = s.X.getArray().copy()
    h = 1e-6
    fd = np.empty((n, n))
    for k in range(n):
        Xp = X0.copy()
        Xp[k] += h
        s.X.setArray(Xp)
        gp = s.evaluate().grad.ravel().copy()
        Xp[k] -= 2 * h
        s.X.setArray(Xp)
        gm = s.evaluate().grad.ravel().copy()
        fd[:, k] = (gp - gm) / (2 * h)
    s.X.setArray(X0)
    # directions no contact resists carry the diagonal regularization only: skip those
    # diagonal entries (zero in the finite differences)
    reg = np.diag((np.abs(np.diag(fd)) < 1e-12 * np.abs(fd).max()) & (np.diag(Kd) > 0))
    err = np.abs(np.where(reg, 0.0, Kd - fd)).max()
    assert err < 1e-6 * np.abs(Kd).max()


@pytest.mark.parametrize("opts, expected", [
    ({}, "baij"), ({"pc_type": "sor"}, "baij"), ({"pc_type": "gamg"}, "aij"),
    ({"pc_type": "bjacobi", "sub_pc_type": "gamg"}, "aij"),
    ({"gran_nl_x_pc_type": "hypre"}, "aij"), ({"gran_mat_type": "aij"}, "aij"),
    ({"gran_mat_type": "baij", "pc_type": "jacobi"}, "baij")])
def test_matrix_type_auto_follows_the_preconditioner(opts, expected):
    """-gran_mat_type auto: BAIJ (faster to fill and multiply) unless some -*pc_type names a
    preconditioner PETSc 3.18 cannot run on it; the matrix then solves with that PC."""
    from petsc4py import PETSc

    from gran_petsc import options as gopt

    o = PETSc.Options()
    for k, v in opts.items():
        o.setValue(k, v)
    try:
        assert gopt.matrix_type() == expected
        bed, walls, mats = _cluster()
        s = ParticleSystem(MPI.COMM_WORLD, bed, mats, walls, skin=2.0, stiffness="spd")
        s.rebuild()
        K = s.assemble(s.X, shift=0.1)
        assert K.getType() == ("seqbaij" if expected == "baij" else "seqaij")
        pc = opts.get("pc_type")
        if pc in ("gamg", "sor"):
            ksp = PETSc.KSP().create()
            ksp.setOperators(K)
            ksp.setType("cg")
            ksp.getPC().setType(pc)
            ksp.setTolerances(rtol=1e-10)
            b, u = K.createVecs()
            b.set(1.0)
            ksp.solve(b, u)
            r = b.duplicate()
            K.mult(u, r)
            r.axpy(-1.0, b)
            assert ksp.getConvergedReason() > 0 and r.norm() < 1e-8 * b.norm()
            ksp.destroy()
    finally:
        for k in opts:
            o.delValue(k)


def test_gradient_is_energy_derivative():
    bed, walls, mats = _cluster(5)
    s = ParticleSystem(MPI.COMM_WORLD, bed, mats, walls, skin=2.0)
    s.rebuild()
    X0 = s.X.getArray().copy()
    g = s.evaluate().grad.ravel().copy()
    h = 1e-6
    for k in range(0, 3 * bed.n, 4):
        Xp = X0.copy()
        Xp[k] += h
        s.X.setArray(Xp)
        ep = s.energy()
        Xp[k] -= 2 * h
        s.X.setArray(Xp)
        em = s.energy()
        assert (ep - em) / (2 * h) == pytest.approx(g[k], abs=1e-7 * np.abs(g).max())
    s.X.setArray(X0)


@pytest.mark.parametrize("method,reason", [("newtonls", "DIVERGED_LINE_SEARCH"),
                                           ("newtontr", "DIVERGED_TR_DELTA")])
def test_snes_stops_where_its_step_left_x_where_it_was(method, reason):
    """Where the SNES step falls below stol and x stays put (|x| and |F| the same to the
    last bit), our convergence test stops the solve as failed: PETSc's own test stops there,
    as converged on the step, and ours went on at the same x to max_it (a 1,000-sphere
    nonlocal step: 43 Newton-Krylov iterations).  A tiny step that moved x goes on."""
    from petsc4py import PETSc

    from gran_petsc.equilibrium import Equilibrium

    opts = PETSc.Options()
    for k in ("snes_type", "snes_linesearch_type"):   # the last test's method's defaults
        opts.delValue(k)
    bed, walls, mats = _cluster()
    s = ParticleSystem(MPI.COMM_WORLD, bed, mats, walls, skin=2.0)
    s.rebuild()
    eq = Equilibrium(s, method=method)
    eq.ftol = 1e-30                          # never balanced: the test decides by the step
    eq.set_operators()
    snes = eq.solver
    snes.setSolution(s.X)
    assert snes.getType() == method
    stol = snes.getTolerances()[2]
    assert eq._snes_test(snes, 0, (0.0, 0.0, 1.0)) == 0
    assert eq._snes_test(snes, 1, (10.0, 1e-3, 1.0)) == 0
    assert eq._snes_test(snes, 2, (10.0, 0.5 * stol * 10.0, 0.9)) == 0     # x moved
    assert eq._snes_test(snes, 3, (10.0, 2.0 * stol * 10.0, 0.9)) == 0     # a real step
    assert (eq._snes_test(snes, 4, (10.0, 0.5 * stol * 10.0, 0.9))
            == getattr(PETSc.SNES.ConvergedReason, reason))


def test_fire_block_masses_are_the_particles_normal_stiffness_blocks():
    """-gran_fire_mass block: each particle's mass is its sum of dP n n^T over its contacts
    (the diagonal block of K without the geometric term), whose trace is the stiffness
    mass; BlockMass applies M and M^-1 by cofactors."""
    from gran_petsc.equilibrium import BlockMass

    bed, walls, mats = _cluster()
    s = ParticleSystem(MPI.COMM_WORLD, bed, mats, walls, skin=2.0)
    s.rebuild()
    st, c = s.evaluate().state, s.contacts
    assert (st.P > 0).sum() >= 5 and (st.Pw > 0).sum() >= 2
    want = np.zeros((bed.n, 3, 3))
    for i, j, dP, n in zip(c.a, c.b, st.dP, st.n):
        want[i] += dP * np.outer(n, n)
        want[j] += dP * np.outer(n, n)
    for i, dP, n in zip(c.wp, st.dPw, st.nw):
        want[i] += dP * np.outer(n, n)
    B = c.particle_stiffness_blocks(st)
    full = B[:, [[0, 3, 4], [3, 1, 5], [4, 5, 2]]]
    assert np.allclose(full, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    assert np.allclose(B[:, :3].sum(axis=1), c.particle_stiffness(st), rtol=1e-12)
    B[:, :3] += 0.1 * np.abs(B).max()          # the floor: every block positive definite
    m = BlockMass(B)
    v = np.random.default_rng(1).normal(size=(bed.n, 3))
    M = B[:, [[0, 3, 4], [3, 1, 5], [4, 5, 2]]]
    assert np.allclose(m.times(v), np.einsum("nij,nj->ni", M, v), rtol=1e-12)
    assert np.allclose(m.solve(m.times(v)), v, rtol=1e-9, atol=1e-12)
