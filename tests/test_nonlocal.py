"""Nonlocal contact formulation: closed forms, an independent dense Algorithm 2, Hertz limit,
lateral contacts loaded through gamma_NL, the fold, and rank-count invariance."""

import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import (BED500, BEDS, ENV, GRAN, bed500_scene, bed_scene, die_scene, gran, read_step,
                      read_summary, run_scene)
from mpi4py import MPI
from scipy.optimize import brentq, fsolve

from gran_petsc import options as gopt
from gran_petsc.bed import Bed
from gran_petsc.equilibrium import HoldWatch
from gran_petsc.laws import hertz_constant, nonlocal_compliance
from gran_petsc.nonlocal_model import NonlocalModel
from gran_petsc.scene import Material
from gran_petsc.system import ParticleSystem
from gran_petsc.walls import Cylinder, Plane

gopt.apply_builtin()
MODEL = {"nonlocal_tol": 1e-12, "auto_threshold": 0.01, "nonlocal_scale": 1.0}
NONLOCAL = """[model]
contact = "nonlocal"
"""


def c_of(theta, E, nu, R):
    return nonlocal_compliance(math.sin(theta / 2), E, nu, R)


def plates(E, nu, R, approach, steps, contact="nonlocal", scale=1.0, tol=1e-11):
    return f"""
[material]
E = {E}
nu = {nu}
[particles]
file = "bed.csv"
[[walls]]
type = "plane"
point = [0.0, 0.0, {-R}]
normal = [0.0, 0.0, 1.0]
[[walls]]
type = "plane"
point = [0.0, 0.0, {R}]
normal = [0.0, 0.0, -1.0]
displacement = [0.0, 0.0, {-approach}]
[load]
steps = {steps}
[model]
contact = "{contact}"
nonlocal_scale = {scale}
nonlocal_tol = 1e-13
[solver]
tolerance = {tol}
"""


def test_physics_md_reference_value():
    """nu = 0.5, R = E = 1, d = 0.4: P = 0.4497 (Hertz) and 0.8151 (nonlocal)."""
    nH, cpi, d = 4 / 3 / 0.75, c_of(math.pi, 1.0, 0.5, 1.0), 0.4
    assert nH * d**1.5 == pytest.approx(0.4497, abs=1e-4)
    P = brentq(lambda P: P - nH * (d + P * cpi) ** 1.5, 0, 0.9)
    assert P == pytest.approx(0.8151, abs=1e-4)


@pytest.mark.parametrize("nu", [0.3, 0.45])
def test_sphere_between_plates_nonlocal_closed_form(tmp_path, nu):
    E, R, approach, steps = 1.0, 1.0, 0.8, 4
    out, _ = run_scene(tmp_path, plates(E, nu, R, approach, steps), [[0, 0, 0]], [R])
    nH, cpi = 4 / 3 * E / (1 - nu**2) * math.sqrt(R), c_of(math.pi, E, nu, R)
    for k in range(1, steps + 1):
        d = approach * k / steps
        P = brentq(lambda P: P - nH * (d / 2 + P * cpi) ** 1.5, 0, 10 * nH * d**1.5)
        st = read_step(out, k)
        assert st["walls/force"][1, 2] == pytest.approx(P, rel=1e-8)
        import h5py
        with h5py.File(out / "results.h5") as f:
            gnl = f[f"steps/{k}/contacts/gamma_nl"][...]
        assert np.allclose(gnl, P * cpi, rtol=1e-8)


def test_hertz_limit(tmp_path):
    """nonlocal_scale = 0 gives Hertz through the nonlocal code path (gamma_NL = 0 exactly, the
    forces to the solver tolerance); a tiny scale approaches it."""
    E, nu, R, approach, steps = 1.0, 0.3, 1.0, 0.4, 2
    hz, _ = run_scene(tmp_path, plates(E, nu, R, approach, steps, "hertz"), [[0, 0, 0]], [R],
                      out="hz")
    zero, _ = run_scene(tmp_path, plates(E, nu, R, approach, steps, scale=0.0), out="zero")
    tiny, _ = run_scene(tmp_path, plates(E, nu, R, approach, steps, scale=1e-6), out="tiny")
    for k in range(1, steps + 1):
        ph = read_step(hz, k)["walls/force"][1, 2]
        z = read_step(zero, k)
        assert z["walls/force"][1, 2] == pytest.approx(ph, rel=1e-10)
        import h5py
        with h5py.File(zero / "results.h5") as f:
            assert not f[f"steps/{k}/contacts/gamma_nl"][...].any()
        assert read_step(tiny, k)["walls/force"][1, 2] == pytest.approx(ph, rel=1e-5)


# --- independent dense Algorithm 2 -------------------------------------------------------

def dense_algorithm2(x, r, E, nu, walls, reach, tol=1e-15):
    """Straightforward loops (paper Algorithm 2): contact list with other-particle index or
    wall, gamma_NL by Picard sweeps over every contact and every other contact."""
    n = len(r)
    cons = []   # (i, j, w): j particle index or -1; w wall index or -1
    for i in range(n):
        for j in range(i + 1, n):
            if r[i] + r[j] - np.linalg.norm(x[i] - x[j]) > -reach:
                cons.append((i, j, -1))
        for w, wall in enumerate(walls):
            if wall.contact(x[i:i + 1], r[i:i + 1])[0][0] > -reach:
                cons.append((i, -1, w))

    def geom(c):
        i, j, w = c
        if j >= 0:
            d = np.linalg.norm(x[i] - x[j])
            return (r[i] + r[j] - d,
                    hertz_constant(E[i], nu[i], r[i], E[j], nu[j], r[j]))
        g = walls[w].contact(x[i:i + 1], r[i:i + 1])[0][0]
        return g, hertz_constant(E[i], nu[i], r[i])

    def direction(c, p):
        """unit vector from particle p toward contact c"""
        i, j, w = c
        if j >= 0:
            other = j if p == i else i
            v = x[other] - x[p]
            return v / np.linalg.norm(v)
        return -walls[w].contact(x[p:p + 1], r[p:p + 1])[1][0]

    gam = [geom(c) for c in cons]
    gnl = np.zeros(len(cons))
    for _ in range(10000):
        P = [nh * max(g + gn, 0.0) ** 1.5 for (g, nh), gn in zip(gam, gnl)]
        new = np.zeros(len(cons))
        for a, ca in enumerate(cons):
            ends = [ca[0]] + ([ca[1]] if ca[1] >= 0 else [])
            for p in ends:
                ua = direction(ca, p)
                for b, cb in enumerate(cons):
                    if b == a or p not in (cb[0], cb[1]):
                        continue
                    cos = float(np.dot(ua, direction(cb, p)))
                    s = math.sqrt(max(0.5 * (1 - cos), 1e-12))
                    new[a] += P[b] * nonlocal_compliance(s, E[p], nu[p], r[p])
        if np.abs(new - gnl).max() < tol:
            return cons, new
        gnl = new
    raise AssertionError("dense Algorithm 2 did not converge")


def _eight_spheres(uniform=False):
    """Eight spheres of two materials between a floor and a die wall, nonlocal, one rank
    (uniform: one material and one radius, as the paper's beds)."""
    rng = np.random.default_rng(12)
    n = 8
    r = rng.uniform(0.9, 1.1, n)
    x = rng.uniform(-1.7, 1.7, (n, 3))
    walls = [Plane("floor", np.array([0, 0, -2.3]), np.array([0.0, 0.0, 1.0])),
             Cylinder("die", np.array([0.0, 0.0, 0.0]), np.array([0, 0, 1.0]), 2.7)]
    mats = [Material(100.0, 0.3), Material(60.0, 0.42)]
    species = rng.integers(0, 2, n)
    if uniform:
        r, mats, species = np.full(n, 1.02), mats[:1], np.zeros(n, np.int64)
    s = ParticleSystem(MPI.COMM_WORLD, Bed(x, r, species), mats, walls, skin=0.6)
    s.nonlocal_model = NonlocalModel(s, MODEL)
    s.rebuild()
    E = np.array([m.E for m in mats])[species]
    nu = np.array([m.nu for m in mats])[species]
    return s, x, r, E, nu, walls


def _gamma_nl_by_key(s):
    """Our gamma_NL keyed as dense_algorithm2's contacts: (i, j, -1) or (i, -1, wall)."""
    nl, c, gid = s.nonlocal_model, s.contacts, s.halo.gid
    ours = {}
    for k in range(c.m):
        ours[(min(gid[c.a[k]], gid[c.b[k]]), max(gid[c.a[k]], gid[c.b[k]]), -1)] = nl.gamma_nl[k]
    for k in range(len(c.wp)):
        ours[(gid[c.wp[k]], -1, c.ww[k])] = nl.gamma_nl_w[k]
    return ours


@pytest.mark.parametrize("uniform", [False, True])
def test_vectorized_sweep_matches_dense_algorithm2(uniform):
    """Per-particle coefficients (two materials, radii apart) and the scalar ones of a bed
    of one material and radius (the paper's) give dense Algorithm 2's gamma_NL."""
    s, x, r, E, nu, walls = _eight_spheres(uniform)
    ev = s.evaluate()
    groups = s.nonlocal_model._st["groups"]
    scalar = [isinstance(b, float) for g in groups for b in g[4]]
    assert all(scalar) if uniform else not all(scalar)   # a group of one particle: scalars
    assert ev.finite and (ev.state.P > 0).sum() >= 6 and (ev.state.Pw > 0).sum() >= 2
    cons, ref = dense_algorithm2(x, r, E, nu, walls, reach=s.margin)
    ours = _gamma_nl_by_key(s)
    assert abs(ref).max() > 1e-3
    for con, g in zip(cons, ref):
        assert ours[con] == pytest.approx(g, abs=1e-10), con


def test_rebuilds_leave_no_petsc_objects_behind(capfd):
    """petsc4py 3.18 only queues a dropped parallel object for destruction: each rebuild's
    gamma_NL Vecs piled up (the 40,000-sphere study's ranks grew by ~0.5-1.7 MB/s).  After
    rebuilds and solves the queue is empty."""
    from petsc4py import PETSc

    s, *_ = _eight_spheres()
    for _ in range(5):
        s.evaluate()
        s.rebuild()
    capfd.readouterr()
    PETSc.garbage_view(MPI.COMM_WORLD)
    assert "Total entries: 0" in capfd.readouterr().out


def test_sweep_structure_kept_when_a_contact_leaves_the_reach():
    """The triplet structure is rebuilt with the Verlet list only: a contact that moves out
    of the reach (gap > skin) stays in it.  Its force is zero, so every other gamma_NL is
    the dense Algorithm 2's at the new positions, whose contact list no longer has it."""
    s, x, r, E, nu, walls = _eight_spheres()
    s.evaluate()
    nl, c, gid = s.nonlocal_model, s.contacts, s.halo.gid
    # the open pair whose gap is nearest the skin: pull its b particle out past the skin
    xl = s.halo.gather(s.X)
    d = np.linalg.norm(xl[c.a] - xl[c.b], axis=1)
    gap = d - r[gid[c.a]] - r[gid[c.b]]
    k = int(np.argmin(np.where(gap > 0, s.margin - gap, np.inf)))
    move = s.margin - gap[k] + 0.02 * s.margin
    assert 0 < move < 0.5 * s.margin            # the list stays valid, no rebuild
    x2 = x.copy()
    u = (xl[c.b[k]] - xl[c.a[k]]) / d[k]
    x2[gid[c.b[k]]] += move * u
    st = nl._st
    s.X.setArray(x2[gid[:s.n_owned]].ravel())
    s.evaluate()
    assert nl._st is st and st["near"][k]        # structure kept, the pair still in it
    cons, ref = dense_algorithm2(x2, r, E, nu, walls, reach=s.margin)
    pair = (min(gid[c.a[k]], gid[c.b[k]]), max(gid[c.a[k]], gid[c.b[k]]), -1)
    assert pair not in cons
    ours = _gamma_nl_by_key(s)
    for con, g in zip(cons, ref):
        assert ours[con] == pytest.approx(g, abs=1e-10), con


def test_lateral_contacts_loaded_by_gamma_nl(tmp_path):
    """Two spheres side by side between plates and two side walls, all lateral contacts
    exactly touching: compressing vertically loads them through gamma_NL (c(pi/2) > 0).
    By symmetry the unknowns are the plate force P, the lateral force Q (equal on the pair
    and wall contacts for equilibrium in x) and the sideways shift u of each sphere."""
    E, nu, R, approach = 1.0, 0.3, 1.0, 0.3
    scene = f"""
[material]
E = {E}
nu = {nu}
[particles]
file = "bed.csv"
[[walls]]
type = "plane"
point = [0.0, 0.0, {-R}]
normal = [0.0, 0.0, 1.0]
[[walls]]
type = "plane"
point = [0.0, 0.0, {R}]
normal = [0.0, 0.0, -1.0]
displacement = [0.0, 0.0, {-approach}]
[[walls]]
type = "plane"
point = [{-2 * R}, 0.0, 0.0]
normal = [1.0, 0.0, 0.0]
[[walls]]
type = "plane"
point = [{2 * R}, 0.0, 0.0]
normal = [-1.0, 0.0, 0.0]
[load]
steps = 2
[model]
contact = "nonlocal"
nonlocal_tol = 1e-13
[solver]
tolerance = 1e-8
"""
    out, _ = run_scene(tmp_path, scene, [[-R, 0, 0], [R, 0, 0]], [R, R])
    nw, npp = 4 / 3 * E / (1 - nu**2) * math.sqrt(R), E * math.sqrt(2 * R) / (3 * (1 - nu**2))
    c90, c180 = c_of(math.pi / 2, E, nu, R), c_of(math.pi, E, nu, R)
    assert c90 > 0

    def eqs(v, d):
        P, Q, u = v
        return [P - nw * max(d / 2 + P * c180 + 2 * Q * c90, 0) ** 1.5,
                Q - npp * max(-2 * u + 2 * (2 * P * c90 + Q * c180), 0) ** 1.5,
                Q - nw * max(u + 2 * P * c90 + Q * c180, 0) ** 1.5]

    d = approach
    P0 = nw * (d / 2) ** 1.5
    P, Q, u = fsolve(eqs, [P0, 0.1 * P0, 0.0], args=(d,), xtol=1e-12)
    assert Q > 0.01 * P
    st = read_step(out, 2)
    wf = st["walls/force"]
    assert wf[1, 2] == pytest.approx(2 * P, rel=1e-6)      # two spheres on the top plate
    assert -wf[2, 0] == pytest.approx(Q, rel=1e-6)          # left wall pushed toward -x
    assert wf[3, 0] == pytest.approx(Q, rel=1e-6)
    pp = st["contacts/j"] >= 0
    assert st["contacts/overlap"][pp][0] == pytest.approx(-2 * u, abs=1e-9)
    assert st["contacts/force"][pp][0] == pytest.approx(Q, rel=1e-6)


def test_auto_switches_by_its_estimate(tmp_path):
    """contact = "auto" on the jammed 500 bed: a threshold below the estimate (one sweep
    changes the total force by ~13 %) switches at step 0 and gives the nonlocal run; one
    above it stays Hertz."""
    tail = '[model]\ncontact = "{}"\nauto_threshold = {}\n'
    nl, _ = run_scene(tmp_path, bed500_scene(0.70, 3, tail.format("nonlocal", 0.01)), out="nl")
    low, p = run_scene(tmp_path, bed500_scene(0.70, 3, tail.format("auto", 1e-9)), out="low")
    assert "step 0: auto -> nonlocal" in p.stdout
    high, p = run_scene(tmp_path, bed500_scene(0.70, 3, tail.format("auto", 0.9)), out="high")
    assert "auto -> nonlocal" not in p.stdout
    a, b, c = read_summary(nl), read_summary(low), read_summary(high)
    assert len(a) == len(b) == len(c) == 4
    for ra, rb, rc in zip(a, b, c):
        assert rb["model"] == "nonlocal" and rc["model"] == "hertz"
        for key in ("p_top", "p_wall", "z_mean"):
            assert float(rb[key]) == pytest.approx(float(ra[key]), rel=1e-8), key
    # the nonlocal forces are larger: at rho 0.70, 58.6 against 43.2 MPa
    assert float(b[-1]["p_top"]) > 1.2 * float(c[-1]["p_top"])


def test_fold_stops_cleanly(tmp_path):
    """nu = 0.49: the nonlocal law has no solution past d = delta/2R ~ 0.83; pushing beyond
    stops the run at the last converged step with a clear message."""
    E, nu, R = 1.0, 0.49, 1.0
    nH, cpi = 4 / 3 * E / (1 - nu**2), c_of(math.pi, E, nu, R)
    # fold: dP/dd = inf where 1.5 nH (d + P c)^0.5 c = 1 (per plate overlap d)
    steps, approach = 10, 2 * 0.95
    out, p = run_scene(tmp_path, plates(E, nu, R, approach, steps, tol=1e-9), [[0, 0, 0]], [R],
                       check=False)
    assert p.returncode == 3, p.stdout + p.stderr
    assert "fold" in p.stderr and "Traceback" not in p.stderr
    rows = read_summary(out)
    last = int(rows[-1]["step"])
    assert 5 <= last < steps
    assert f"The run stops at the last converged step {last};" in p.stderr
    for row in rows[1:]:
        k = int(row["step"])
        d = approach * k / steps / 2
        p_max = ((1 / (1.5 * nH * cpi)) ** 2 - d) / cpi   # the map's slope reaches 1 here
        P = brentq(lambda P: P - nH * (d + P * cpi) ** 1.5, 0, p_max)
        assert read_step(out, k)["walls/force"][1, 2] == pytest.approx(P, rel=1e-7)


def test_die_fold_names_the_last_step_and_its_rho(tmp_path):
    """A die past the nonlocal fold (64 spheres, nu 0.45, rho ~0.97): the run stops at the
    last converged step and names that step's own rho, apart from how far the cut
    increments of the failing step got (those are not written)."""
    import re

    import h5py
    from conftest import JAM_SCENE

    steps = 10
    scene = (JAM_SCENE.replace("nu = 0.2", "nu = 0.45")
             .replace("final_density = 0.8126", "final_density = 1.0")
             .replace("steps = 5", f"steps = {steps}") + '[model]\ncontact = "nonlocal"\n')
    out, p = run_scene(tmp_path, scene, extra=["-gran_max_cuts", "3"], check=False)
    assert p.returncode == 3, p.stdout + p.stderr
    assert "fold" in p.stderr and "Traceback" not in p.stderr
    rows = read_summary(out)
    rho = [float(r["rho"]) for r in rows]
    last = int(rows[-1]["step"])
    assert 5 <= last < steps
    # equal steps of rho from the jammed state to final_density
    assert np.allclose(np.diff(rho), (1.0 - rho[0]) / steps, rtol=1e-6)
    assert f"The run stops at the last converged step {last} (rho {rho[-1]:.6g})" in p.stderr
    failing = re.search(r"load step (\d+) \(rho ([0-9.]+)\)", p.stderr)
    assert int(failing[1]) == last + 1
    # the failing rho: that of the last (cut) increment tried, inside the step
    assert rho[-1] < float(failing[2]) <= rho[-1] + (1.0 - rho[0]) / steps * (1 + 1e-5)
    # on this scene a cut increment converged inside the failing step (rho 0.968261)
    part = re.search(r"its cut increments converged up to rho ([0-9.]+), not written", p.stderr)
    assert part and rho[-1] < float(part[1]) < float(failing[2])
    with h5py.File(out / "results.h5", "r") as f:
        assert max(int(k) for k in f["steps"]) <= last


@pytest.mark.mpi
def test_nonlocal_same_on_one_and_two_ranks(tmp_path):
    scene = bed500_scene(0.6205, 1, """[model]
contact = "nonlocal"
[solver]
tolerance = 1e-7
""")
    o1, _ = run_scene(tmp_path, scene, np_=1, out="o1", timeout=600)
    o2, _ = run_scene(tmp_path, scene, np_=2, out="o2", timeout=600)
    import h5py
    for k in (0, 1):
        with h5py.File(o1 / "results.h5") as f1, h5py.File(o2 / "results.h5") as f2:
            a, b = f1[f"steps/{k}"], f2[f"steps/{k}"]
            wa, wb = a["walls/force"][...], b["walls/force"][...]
            assert np.allclose(wa, wb, rtol=0, atol=1e-6 * np.abs(wa).max())

            def pairs(g):
                i, j, v = g["contacts/i"][...], g["contacts/j"][...], g["contacts/gamma_nl"][...]
                lo = np.where(j >= 0, np.minimum(i, j), i)
                hi = np.where(j >= 0, np.maximum(i, j), j)
                return dict(zip(zip(lo, hi), v))
            A, B = pairs(a), pairs(b)
            scale = max(abs(v) for v in A.values())
            assert scale > 0
            assert max(abs(A.get(q, 0) - B.get(q, 0)) for q in set(A) | set(B)) < 1e-4 * scale


def test_coupled_fire_fallback_reaches_the_same_equilibrium(tmp_path):
    """Newton-Krylov alone (the method first, no fallback) converges the step: its
    preconditioner K stays defined with particles that have fewer than three contacts
    (their 3x3 blocks are singular; ILU failed at once on them).  A load step started by
    FIRE from the step's Hertz equilibrium (the default, hertz-first; that equilibrium by FIRE,
    or by L-BFGS as -gran_step_start auto does at 8 contacts per particle, here at 0) or on
    the coupled forces from the step's start (coupled), or polished by Newton-Krylov from
    FIRE's 1e-3 (-gran_polish_max_it), reaches the same equilibrium.  When Newton-Krylov
    fails (here: crippled to one iteration, the method first), FIRE on the coupled forces (gamma_NL
    re-solved every 10th iteration and held between, or every iteration) or from the Hertz
    equilibrium converges to the same equilibrium.  FIRE with gamma_NL frozen once does not
    get there (it hands back where the coupled residual is still large); nor do frozen FIRE
    solves alternating with gamma_NL solves (outer, the paper's Algorithm 1 with FIRE as the
    x-solver): here each round's gamma_NL leaves a coupled residual of 0.04-0.12, round after
    round, and the run stops cleanly (bench/README.md, "Algorithm 1 does not converge")."""
    scene = bed500_scene(0.6201, 1, NONLOCAL)
    method = ("-gran_step_start", "method")
    ref, _ = run_scene(tmp_path, scene, out="ref", timeout=600,
                       extra=method + ("-gran_fallback", "none", "-gran_max_cuts", "0"))
    r = read_summary(ref)
    crippled = method + ("-gran_nl_max_it", "1", "-gran_max_cuts", "0")
    coupled = ("-gran_fallback_nonlocal", "coupled")
    for name, extra in (("default", ()), ("coupled", coupled),
                        ("polish", coupled + ("-gran_polish_max_it", "10")),
                        ("fb", crippled + coupled),
                        ("every1", crippled + coupled + ("-gran_fire_nl_every", "1")),
                        ("hertzfirst", crippled),
                        ("lbfgs", ("-gran_lbfgs_z", "0", "-gran_log_stages"))):
        fb, p = run_scene(tmp_path, scene, out=name, timeout=600, extra=extra)
        if name == "lbfgs":
            assert "stages: lbfgs to 1e-06" in p.stdout   # the Hertz-first stage's
        f = read_summary(fb)
        assert len(f) == 2 and all(float(row["residual"]) < 1e-6 for row in f)
        assert int(f[1]["newton_its"]) > int(r[1]["newton_its"])   # the fallback did the work
        for a, b in zip(r, f):
            assert float(b["p_top"]) == pytest.approx(float(b["p_bottom"]), rel=1e-6), name
            for key in ("p_top", "p_bottom", "p_wall"):
                assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-5), name
    _, p = run_scene(tmp_path, scene, out="frozen", timeout=600, check=False,
                     extra=crippled + ("-gran_fallback_nonlocal", "frozen"))
    assert p.returncode != 0 and "did not converge" in p.stderr
    _, p = run_scene(tmp_path, scene, out="outer", timeout=600, check=False,
                     extra=crippled + ("-gran_fallback_nonlocal", "outer",
                                       "-gran_nl_max_outer", "8"))
    assert p.returncode == 3 and "Traceback" not in p.stderr
    assert "fire DIVERGED_NONLOCAL_OUTER" in p.stderr and "did not converge" in p.stderr


def test_compacted_step_starts_the_coupled_fire_at_a_hold_of_5(tmp_path):
    """-gran_step_start auto: a step that starts with -gran_lbfgs_z contacts per particle
    (here 0: every step) starts its coupled FIRE at a hold of at most
    -gran_fire_nl_every_compacted (5): the path of -gran_fire_nl_every 5, iteration for
    iteration; with 0 it keeps -gran_fire_nl_every (10), another path to the same
    equilibrium (bench/README.md, "A hold of 5 in compacted beds")."""
    scene = bed500_scene(0.6201, 1, NONLOCAL)
    z0 = ("-gran_lbfgs_z", "0")
    runs = {}
    for name, extra in (("capped", z0), ("every5", z0 + ("-gran_fire_nl_every", "5",
                                                        "-gran_fire_nl_every_compacted", "0")),
                        ("uncapped", z0 + ("-gran_fire_nl_every_compacted", "0"))):
        out, _ = run_scene(tmp_path, scene, out=name, timeout=600, extra=extra)
        runs[name] = read_summary(out)
    for a, b, c in zip(runs["capped"], runs["every5"], runs["uncapped"]):
        assert a["newton_its"] == b["newton_its"] and a["p_top"] == b["p_top"]
        for key in ("p_top", "p_wall"):
            assert float(c[key]) == pytest.approx(float(a[key]), rel=1e-5)
    assert [r["newton_its"] for r in runs["capped"]] != [r["newton_its"]
                                                         for r in runs["uncapped"]]


def test_generated_nonlocal_bed_jams_and_compacts_on_two_ranks(tmp_path):
    """A soak case: the Newton-Krylov polish of the jammed state failed (line search) after
    FIRE's approach; FIRE now converges it to the tolerance first. Every step must balance."""
    scene = """
[material]
E = 70000.0
nu = 0.3
[particles]
generator = "ballistic"
count = 83
radius = 0.1
distribution = "lognormal"
spread = 0.05517887452270124
seed = 181411
[die]
radius = 0.4692
final_density = 0.8034
[load]
steps = 3
[model]
contact = "nonlocal"
"""
    out, _ = run_scene(tmp_path, scene, np_=2, timeout=300)
    rows = read_summary(out)
    assert len(rows) == 4
    for r in rows:
        assert float(r["residual"]) < 1e-6
        assert float(r["p_top"]) == pytest.approx(float(r["p_bottom"]), rel=1e-5)


def test_newton_krylov_preconditioner_survives_singular_blocks(tmp_path):
    """Newton-Krylov alone (the method first, no fallback) converges a jammed 1,000-sphere
    bed's nonlocal equilibrium and a small step from it.  Particles with fewer than three
    loaded contacts have singular 3x3 blocks of K; ILU stopped at a zero pivot on them, so
    every Newton-Krylov solve failed before its first iteration and FIRE did all the work,
    unseen (until -gran_jfnk_pc_shift).  Without the shift this bed still fails: it does hold
    such a block."""
    scene = bed_scene("bed_jammed_1000", 0.59, 1, NONLOCAL)
    alone = ("-gran_step_start", "method", "-gran_fallback", "none", "-gran_max_cuts", "0",
             "-gran_log_stages")
    out, p = run_scene(tmp_path, scene, extra=alone, timeout=300)
    rows = read_summary(out)
    stages = [ln for ln in p.stdout.splitlines() if ln.startswith("  stages: ")]
    assert len(rows) == len(stages) == 2
    for row, line in zip(rows, stages):
        its = int(row["newton_its"])
        assert 0 < its < 50 and float(row["residual"]) < 1e-6
        assert line == f"  stages: jfnk to 1e-06: {its} its " + line.split(" its ")[1]
        assert "not converged" not in line and "fire" not in line
        assert float(row["p_top"]) == pytest.approx(float(row["p_bottom"]), rel=1e-6)
    _, p = run_scene(tmp_path, scene, out="noshift", check=False, timeout=300,
                     extra=alone + ("-gran_jfnk_pc_shift", "0"))
    assert p.returncode != 0
    assert "load step 0 did not converge" in p.stderr and "DIVERGED_LINE_SEARCH" in p.stderr


def test_unconverged_coupled_fire_is_not_handed_to_newton_krylov(tmp_path):
    """Where the coupled FIRE stops short of the tolerance (here: a budget of 30 iterations),
    the step fails at once, with FIRE's residual, and the increment would be cut: Newton-
    Krylov from there did not rescue a step and cost more than FIRE (5,000 spheres: 100
    iterations, 289 s, the residual from 2.8e-4 to 8.6e-2)."""
    scene = bed500_scene(0.6201, 1, NONLOCAL)
    _, p = run_scene(tmp_path, scene, check=False, timeout=300,
                     extra=("-gran_fallback_max_it", "10", "-gran_max_cuts", "0",
                            "-gran_fallback_nonlocal", "coupled", "-gran_log_stages"))
    assert p.returncode != 0
    assert "did not converge" in p.stderr
    assert "not checked (FIRE short of its tolerance)" in p.stderr
    stages = [ln for ln in p.stdout.splitlines() if ln.startswith("  stages: ")]
    assert stages[-1].startswith("  stages: fire to 1e-06: 30 its ")
    assert stages[-1].endswith("(not converged)") and "jfnk" not in stages[-1]


def test_hertz_start_is_not_checked_when_its_fire_stops_short(tmp_path):
    """hertz-first: the Hertz equilibrium is only the coupled FIRE's start, so where FIRE
    stops short of it (here: a budget of 10 + 30 iterations on a bed pressed below its
    jammed height) LM does not try to finish it (40,000 spheres: 1,000 LM iterations, 180 s,
    did not help the coupled FIRE that followed); the coupled FIRE goes on from FIRE's state."""
    scene = die_scene(BED500, 1.0, 0.0, 2.09, 0.63, 1, NONLOCAL)
    _, p = run_scene(tmp_path, scene, check=False, timeout=300,
                     extra=("-gran_fallback_max_it", "10", "-gran_max_cuts", "0",
                            "-gran_log_stages"))
    assert p.returncode == 3
    stages = [ln for ln in p.stdout.splitlines() if ln.startswith("  stages: ")]
    assert len(stages) == 1
    parts = stages[0][len("  stages: "):].split("; ")
    # the Hertz FIRE to 1e-3 and to 1e-6, no LM, then the coupled FIRE
    assert [pt.split(" its ")[0] for pt in parts] == ["fire to 0.001: 10", "fire to 1e-06: 30",
                                                      "fire to 1e-06: 30"]
    assert all(pt.endswith("(not converged)") for pt in parts)
    assert "not checked (the coupled FIRE goes on from it)" in p.stderr


def _watch(residuals, every=10):
    """(iteration, reason) of each halving HoldWatch calls for along a residual history
    sampled at every re-solve (every `every` iterations)."""
    w, out = HoldWatch(), []
    for it in range(0, len(residuals) * every, every):
        why = w.update(it, residuals[it // every])
        if why:
            out.append((it, why))
    return out


def test_hold_watch_tells_a_growing_oscillation_from_a_transient():
    """The shapes of the coupled residual met in the 5,000- and 1,000-sphere studies: an
    oscillation of period 500 iterations whose envelope grows x1.5 per 500 (the hold's mode)
    halves the hold within 2,500 iterations; an avalanche near jamming (1e-5 to 6e-2 at once,
    then decaying, rising again later) never does; a residual that grew fast and stays at
    0.4 halves it once, 5,000 iterations after its best."""
    it = np.arange(0, 12000, 10)
    osc = 1e-3 * 1.5 ** (it / 500) * (1.5 + np.sin(2 * np.pi * it / 500))
    got = _watch(osc)
    assert got and got[0][1] == "rising" and got[0][0] <= 2500
    aval = np.where(it < 1000, 1e-5, 6e-2 * np.exp(-(it - 1000) / 400.0))
    aval = np.maximum(aval, 1e-7) + np.where((it > 6000) & (it < 6200), 1e-2, 0.0)
    assert _watch(aval) == []
    stuck = np.where(it < 300, 1e-3, 0.4)
    assert _watch(stuck) == [(5000, "stuck")]   # then its best is 0.4: no second halving


def _compacted_scene(final_density, steps):
    """The 5,000-sphere nonlocal study's equilibrium at rho 0.8568 (its step 79) in its die."""
    return bed_scene("bed_compacted_5000", final_density, steps, NONLOCAL)


# the hold tests follow the coupled FIRE from FIRE's Hertz equilibrium: L-BFGS (the default
# there, -gran_step_start auto) lands on another Hertz equilibrium close by, from which the
# every-iteration reference ends 9e-5 away in p_top (two contacts of 25,327 differ)
HOLD_OPTS = ("-gran_log_stages", "-gran_max_cuts", "0", "-gran_step_start", "fire")
RHO0 = BEDS["bed_compacted_5000"]["rho"]        # the compacted bed (the study's step 79)
RHO1 = BEDS["bed_compacted_5000"]["next_rho"]   # its next increment (the study's step 80)


@pytest.fixture(scope="module")
def every1(tmp_path_factory):
    """The compacted bed's step with gamma_NL solved at every coupled FIRE iteration: the
    reference of the hold tests below, run once for them all (summary rows, stdout)."""
    tmp = tmp_path_factory.mktemp("compacted_every1")
    out, p = run_scene(tmp, _compacted_scene(RHO1, 1), np_=2, out="every1", timeout=600,
                       extra=HOLD_OPTS + ("-gran_fire_nl_every", "1"))
    return read_summary(out), p.stdout


@pytest.mark.xdist_group("test_nonlocal")   # shares the module fixture's run
def test_coupled_fire_hold_halves_in_a_compacted_bed(tmp_path, every1):
    """The 5,000-sphere nonlocal study's equilibrium at rho 0.8568 (its step 79) and its next
    increment: the coupled FIRE from the step's Hertz equilibrium, holding gamma_NL for 10
    iterations, grows an oscillation that FIRE does not damp (the study's step 80 failed at
    every increment cut); the hold halves and the step converges to the equilibrium that
    gamma_NL solved at every iteration gives, on 2 ranks and on 1.  The punch forces balance
    (frictionless walls)."""
    scene = _compacted_scene(RHO1, 1)
    stages = HOLD_OPTS
    out, p = run_scene(tmp_path, scene, np_=2, extra=stages, timeout=600)
    assert "fire: gamma_NL held 5 iterations" in p.stdout
    ref_rows, ref_stdout = every1
    assert "fire: gamma_NL held" not in ref_stdout
    # one rank: the halving is decided on global norms, so it happens there too, same result
    one, p2 = run_scene(tmp_path, scene, np_=1, out="np1", timeout=600, extra=stages)
    assert "fire: gamma_NL held 5 iterations" in p2.stdout
    rows, one_rows = read_summary(out), read_summary(one)
    assert len(rows) == len(ref_rows) == len(one_rows) == 2
    for a, b, c in zip(ref_rows, rows, one_rows):
        for r in (b, c):
            assert float(r["residual"]) < 1e-6
            assert float(r["p_top"]) == pytest.approx(float(r["p_bottom"]), rel=1e-6)
            for key in ("p_top", "p_wall", "z_mean"):
                assert float(r[key]) == pytest.approx(float(a[key]), rel=1e-5), key


@pytest.mark.xdist_group("test_nonlocal")   # shares the module fixture's run
def test_held_gamma_nl_without_lag_needs_no_halving_in_a_compacted_bed(tmp_path, every1):
    """The compacted bed above with gamma_NL swept once per held iteration
    (-gran_fire_nl_held sweep), or solved at every iteration at the last solve's angles
    (angles), instead of frozen: the held feedback no longer lags, so the hold of 10 stays
    and the step converges to the equilibrium that gamma_NL solved at every iteration
    gives (angles: 884 iterations where frozen took 3,126)."""
    scene = _compacted_scene(RHO1, 1)
    stages = HOLD_OPTS
    ref_rows = every1[0]
    for mode in ("sweep", "angles"):
        out, p = run_scene(tmp_path, scene, np_=2, out=mode, timeout=600,
                           extra=stages + ("-gran_fire_nl_held", mode))
        assert "fire: gamma_NL held" not in p.stdout
        rows = read_summary(out)
        assert len(rows) == len(ref_rows) == 2
        for a, b in zip(ref_rows, rows):
            assert float(b["residual"]) < 1e-6
            assert float(b["p_top"]) == pytest.approx(float(b["p_bottom"]), rel=1e-6)
            for key in ("p_top", "p_wall", "z_mean"):
                assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-5), (mode, key)


@pytest.mark.xdist_group("test_nonlocal")   # shares the module fixture's run
def test_loose_gamma_nl_far_from_balance_ends_at_the_same_equilibrium(tmp_path, every1):
    """-gran_fire_nl_rtol: the coupled FIRE's gamma_NL solves stop at max(TOL2, rtol x the
    coupled residual), the balance is checked at TOL2.  On the compacted bed, gamma_NL
    re-solved every iteration (the hold tests' reference, at the default rtol): the same
    iterations and equilibrium with half the sweeps or fewer (2,808 -> 1,184 in step 0)."""
    # from L-BFGS's Hertz equilibrium the two end on two equilibria 9e-5 apart (HOLD_OPTS)
    ref, _ = run_scene(tmp_path, _compacted_scene(RHO1, 1), np_=2, out="tight", timeout=600,
                       extra=HOLD_OPTS + ("-gran_fire_nl_every", "1", "-gran_fire_nl_rtol", "0"))
    rows, ref_rows = every1[0], read_summary(ref)
    assert len(rows) == len(ref_rows) == 2
    for a, b in zip(ref_rows, rows):
        assert float(b["residual"]) < 1e-6
        assert int(b["nl_sweeps"]) < 0.5 * int(a["nl_sweeps"])
        assert abs(int(b["newton_its"]) - int(a["newton_its"])) <= 0.05 * int(a["newton_its"])
        for key in ("p_top", "p_wall", "z_mean"):
            assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-6), key


def _checkpoint_attrs(out):
    import h5py

    with h5py.File(Path(out) / "checkpoint.h5", "r") as f:
        return dict(f.attrs)


def test_resume_goes_on_with_the_halved_hold(tmp_path):
    """The halved gamma_NL hold carries over to the run's later steps (unless
    -gran_fire_nl_hold_start reset), so it is run state: the checkpoint keeps it.  The
    compacted 5,000-sphere bed of the test above, two steps: the hold halves in step 1; a
    run stopped after step 1 and resumed does step 2 as the uninterrupted run does (held 5,
    1,224 iterations; resumed at the option's 10, with code of 2026-12-16 morning, it halved
    again after 3,500 iterations and took 4,020)."""
    scene = _compacted_scene(1 / (2 / RHO1 - 1 / RHO0), 2)
    stages = HOLD_OPTS
    ref, p = run_scene(tmp_path, scene, np_=2, out="ref", extra=stages, timeout=600)
    assert p.stdout.count("fire: gamma_NL held 5 iterations") == 1
    out = tmp_path / "part"
    p = subprocess.run(["mpirun", "-n", "2", GRAN, "run", tmp_path / "scene.toml", "--out", out,
                        *stages], capture_output=True, text=True, timeout=600,
                       env=dict(ENV, GRAN_PETSC_FAULT="0,2"))
    assert p.returncode != 0 and "injected fault" in p.stderr
    assert "fire: gamma_NL held 5 iterations" in p.stdout
    swept, reset = tmp_path / "swept", tmp_path / "reset"
    shutil.copytree(out, swept)
    shutil.copytree(out, reset)
    p = gran("run", tmp_path / "scene.toml", "--out", out, "--resume", *stages, np_=2,
             timeout=600)
    assert "resuming" in p.stdout and "gamma_NL held" not in p.stdout
    a, b = read_summary(ref), read_summary(out)
    assert len(a) == len(b) == 3
    # and, gamma_NL kept by the checkpoint too, the step is the same to the last digit
    keys = ("newton_its", "nl_sweeps", "p_top", "p_bottom", "p_wall", "z_mean", "residual")
    assert [b[2][k] for k in keys] == [a[2][k] for k in keys]
    assert _checkpoint_attrs(out)["fire_nl_hold"] == 5
    # resumed sweeping gamma_NL between solves: a hold halved while it was frozen is not
    # carried over; the step ends at the same equilibrium
    p = gran("run", tmp_path / "scene.toml", "--out", swept, "--resume", *stages,
             "-gran_fire_nl_held", "sweep", np_=2, timeout=600)
    assert "gamma_NL held" not in p.stdout
    attrs = _checkpoint_attrs(swept)
    assert attrs["fire_nl_hold"] == 10 and attrs["fire_nl_sweep"] == 1
    c = read_summary(swept)
    assert float(c[2]["residual"]) < 1e-6
    for key in ("p_top", "p_wall", "z_mean"):
        assert float(c[2][key]) == pytest.approx(float(a[2][key]), rel=1e-5), key
    # -gran_fire_nl_hold_start reset: each solve starts at 10 again, so steps 0-1 are the
    # carried run's (both start them at 10) and a resume after step 1 is that run: step 2
    # from 10, where it halves to 5 again, where the carried run's step 2 starts at 5 and
    # keeps it; the checkpoint says 10; it ends at an equilibrium close to the carried run's
    p = gran("run", tmp_path / "scene.toml", "--out", reset, "--resume", *stages,
             "-gran_fire_nl_hold_start", "reset", np_=2, timeout=600)
    assert p.stdout.count("fire: gamma_NL held 5 iterations") == 1
    assert _checkpoint_attrs(reset)["fire_nl_hold"] == 10
    d = read_summary(reset)
    assert len(d) == 3
    # the other path lands on another equilibrium close by (step 2's p_top 244.47 against
    # 244.62 MPa since FIRE clips particle by particle; with the global clip within 1e-5)
    for ra, rd in zip(a, d):
        assert float(rd["residual"]) < 1e-6
        for key in ("p_top", "p_wall", "z_mean"):
            assert float(rd[key]) == pytest.approx(float(ra[key]), rel=2e-3), key
