"""A few hundred particles in a small die: punch balance, per-particle force balance, and the
same result on 1, 2 and 3 ranks (3 oversubscribed on 2 cores).

The bed is a Hertz equilibrium at rho = 0.72 (well past jamming), compressed in small steps
that need no rearrangement: near jamming, equilibria are not unique and rounding differences
between rank counts may pick different ones (bench/ compares statistics there instead)."""

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import JAM_SCENE, bed_scene, read_step, read_summary, run_scene

SCENE = bed_scene("bed_500_rho072", 0.726, 3, """[solver]
tolerance = 1e-8
""")


def _contacts(out, k):
    import h5py

    with h5py.File(Path(out) / "results.h5") as f:
        s = f[f"steps/{k}"]
        c = {n: s[f"contacts/{n}"][...] for n in ("i", "j", "force", "normal")}
        c["walls"] = s["walls/force"][...]
        c["n"] = f.attrs["n_particles"]
    return c


def _by_pair(c):
    i, j = c["i"], c["j"]
    lo = np.where(j >= 0, np.minimum(i, j), i)
    hi = np.where(j >= 0, np.maximum(i, j), j)
    return {(a, b): p for a, b, p in zip(lo, hi, c["force"])}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for np_ in (1, 2, 3):
        d = tmp_path_factory.mktemp(f"die{np_}")
        out[np_], _ = run_scene(d, SCENE, np_=np_, timeout=600)
    return out


@pytest.mark.xdist_group("test_die")   # shares the module fixture's run
def test_punch_forces_balance_and_particles_in_equilibrium(runs):
    out = runs[1]
    for row in read_summary(out)[1:]:
        assert float(row["p_top"]) > 1.0
        assert float(row["p_top"]) == pytest.approx(float(row["p_bottom"]), rel=1e-6)
        assert float(row["residual"]) < 1e-8
    c = _contacts(out, 3)
    f = c["force"][:, None] * c["normal"]          # force on i, along the j -> i normal
    net = np.zeros((c["n"], 3))
    np.add.at(net, c["i"], f)
    pp = c["j"] >= 0
    np.add.at(net, c["j"][pp], -f[pp])
    assert np.abs(net).max() < 1e-7 * c["force"].mean()
    # walls take exactly what the particles push: force on walls = - wall-contact forces
    for w in range(3):
        on = c["j"] == -1 - w
        assert np.allclose(c["walls"][w], -f[on].sum(axis=0), rtol=1e-12, atol=1e-12)


@pytest.mark.mpi
@pytest.mark.parametrize("np_", [2, 3])
@pytest.mark.xdist_group("test_die")   # shares the module fixture's run
def test_same_result_on_any_rank_count(runs, np_):
    s1, sn = read_summary(runs[1]), read_summary(runs[np_])
    for a, b in zip(s1, sn):
        for key in ("p_top", "p_bottom", "p_wall"):
            if a[key]:
                assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-6)
    for k in (1, 3):
        ca, cb = _contacts(runs[1], k), _contacts(runs[np_], k)
        assert np.allclose(ca["walls"], cb["walls"], rtol=0, atol=1e-6 * np.abs(ca["walls"]).max())
        A, B = _by_pair(ca), _by_pair(cb)
        fm = ca["force"].mean()
        # same contact network: every contact force agrees to 1e-4 of the mean force
        # (a contact missing on one side counts as force 0)
        diff = max(abs(A.get(q, 0.0) - B.get(q, 0.0)) for q in set(A) | set(B))
        assert diff < 1e-4 * fm



@pytest.mark.xdist_group("test_die")   # shares the module fixture's run
def test_hertz_depends_on_nu_only_through_the_plane_strain_modulus(runs, tmp_path):
    """Hertz: P = (4/3) E* sqrt(R*) gamma^(3/2) with E* = E/(1 - nu^2), walls alike, so at
    nu 0.45 the same bed takes the same positions and every force scales by
    (1 - 0.35^2)/(1 - 0.45^2) = 1.1003 (the paper's Eq. 7, K_H proportional to E*).  Why the
    paper's Hertz run at nu 0.45 is not repeated at 40,000 spheres (bench/README.md)."""
    out, _ = run_scene(tmp_path, SCENE.replace("nu = 0.35", "nu = 0.45"), timeout=600)
    ratio = (1 - 0.35**2) / (1 - 0.45**2)
    for a, b in zip(read_summary(runs[1]), read_summary(out)):
        assert float(b["rho"]) == pytest.approx(float(a["rho"]), rel=1e-12)
        for key in ("p_top", "p_bottom", "p_wall"):
            assert float(b[key]) == pytest.approx(ratio * float(a[key]), rel=1e-6)
        assert b["z_mean"] == a["z_mean"]
    xa, xb = read_step(runs[1], 3)["particles/x"], read_step(out, 3)["particles/x"]
    assert np.abs(xb - xa).max() < 1e-9 * 0.125   # R = 0.125 mm



def test_jamming_on_two_ranks_matches_one(tmp_path):
    """Found by the soak: in the jamming FIRE the particles of one rank stayed put, its cached
    evaluation was reused while the other rank re-evaluated, and the collectives deadlocked.
    Cache hits are now agreed on by all ranks.

    The punch steps up to the first jammed state are the same on both; the jammed states
    agree to the force tolerance only (FIRE's path depends on round-off), so the bisection
    after it may tip either way: on one machine both found the same jammed state, on another
    (2026-12-15) np 1 found rho 0.4922 unloaded and bisected on to 0.4959, np 2 found it jammed
    (p_top 4.4e-3 MPa).  Both jam inside that bracket, loaded and in force balance.  From there
    this 64-sphere bed has several equilibria per load step, and the round-off difference picks
    one or another (with point-block Jacobi the np 1 run took another branch at step 1 and
    ended at p_top 28.6 instead of 25.4 MPa): each step is an equilibrium on both, and at the
    final density the pressures agree within 25 %.  That load steps from one state are the
    same on any rank count is test_same_result_on_any_rank_count."""
    o1, p1 = run_scene(tmp_path, JAM_SCENE, out="o1")
    o2, p2 = run_scene(tmp_path, JAM_SCENE, out="o2", np_=2)

    def punch_steps(p):
        """(rho, decision) of the punch steps up to the first jammed state."""
        out = []
        for line in p.stdout.splitlines():
            if line.startswith("jam "):
                w = line.split()
                out.append((w[3], w[-1]))
                if w[-1] == "jammed":
                    break
        return out

    assert punch_steps(p1) == punch_steps(p2) and punch_steps(p1)[-1][1] == "jammed"
    bracket = float(punch_steps(p1)[-2][0]), float(punch_steps(p1)[-1][0])
    a, b = read_summary(o1), read_summary(o2)
    assert len(a) == len(b) == 6
    for r in (a[0], b[0]):
        assert bracket[0] < float(r["rho"]) <= bracket[1] + 1e-4
        assert float(r["p_top"]) >= 1e-6 * 1000.0       # default [jamming] pressure, 1e-6 E
    assert all(float(r["residual"]) < 1e-6 for r in a + b)
    assert float(b[-1]["rho"]) == pytest.approx(float(a[-1]["rho"]), rel=1e-9)
    assert float(b[-1]["p_top"]) == pytest.approx(float(a[-1]["p_top"]), rel=0.25)


def test_jamming_decides_when_relaxation_is_too_slow(tmp_path):
    """Near the jamming point FIRE slows down critically (10^4+ iterations at 1,000 spheres).
    With a FIRE budget far too small to relax, the protocol still jams the bed by the
    pressure of the unrelaxed states and solves the jammed state in full: step 0 carries load
    and is in force balance, close to where the generous budget jams it."""
    o1, _ = run_scene(tmp_path, JAM_SCENE, out="full")
    o2, _ = run_scene(tmp_path, JAM_SCENE, out="small",
                      extra=("-gran_jam_fire_max_it", "300"))
    a, b = read_summary(o1), read_summary(o2)
    assert len(a) == len(b) == 6
    p_jam = 1e-6 * 1000.0                       # default [jamming] pressure, 1e-6 E
    for rows in (a, b):
        assert float(rows[0]["p_top"]) >= p_jam
        assert all(float(r["residual"]) < 1e-6 for r in rows)
    assert abs(float(b[0]["rho"]) - float(a[0]["rho"])) < 0.01
    # far past jamming the two beds carry about the same load (equilibria differ near jamming
    # only); 64 spheres: the path alone moves it by 3 % (the generous budget's p_top at rho
    # 0.81: 26.53 MPa with FIRE's particle clip, 25.74 with the global one; the small budget's
    # 23.55 with either)
    assert float(b[-1]["p_top"]) == pytest.approx(float(a[-1]["p_top"]), rel=0.15)


def test_jamming_predictors_find_the_same_jamming_point(tmp_path):
    """The affine predictor (positions scaled with the punch gap before each relaxation) is
    only a start: with it or without it (the punch pushes the top layer, the bed follows)
    the bed jams at the same density, step 0 carries load in force balance, and far past
    jamming both carry the same load."""
    o1, _ = run_scene(tmp_path, JAM_SCENE, out="affine")
    o2, _ = run_scene(tmp_path, JAM_SCENE, out="none",
                      extra=("-gran_jam_predictor", "none"))
    a, b = read_summary(o1), read_summary(o2)
    assert len(a) == len(b) == 6
    for rows in (a, b):
        assert float(rows[0]["p_top"]) >= 1e-6 * 1000.0
        assert all(float(r["residual"]) < 1e-6 for r in rows)
    assert abs(float(b[0]["rho"]) - float(a[0]["rho"])) < 0.01
    # the same load curve: 64 spheres' equilibria differ by 9-18 % step by step between the
    # two paths (on an AMD EPYC, 2026-12-16: p_top ratios 0.89, 1.18, 0.91, 0.90 at steps
    # 2-5, 25.7 against 28.6 MPa last), so the curve's mean over the loaded steps is compared
    mean = [sum(float(r["p_top"]) for r in rows[2:]) / len(rows[2:]) for rows in (a, b)]
    assert mean[1] == pytest.approx(mean[0], rel=0.1)


def test_jamming_stops_creeping_at_the_critical_point(tmp_path):
    """Unrelaxed states between 0.1 p_jam and p_jam halve the increment; at the floor (R/32)
    they are solved in full instead of creeping on (found at 5,000 spheres: 10+ relaxations
    of 20,000 FIRE iterations each, Delta rho ~ 5e-4 apart).  A floor state that relaxes in
    full below p_jam puts the approach in the critical zone: it goes on by R/4 (found at
    40,000 spheres: R/32 steps of 10-15 min, each relaxing to no load).  A high jamming
    pressure and a small FIRE budget put this 64-sphere bed there."""
    scene = JAM_SCENE.replace("[die]", "[jamming]\npressure = 0.05\n[die]")
    out, p = run_scene(tmp_path, scene, extra=("-gran_jam_fire_max_it", "300"))
    log = (p.stdout + p.stderr).splitlines()
    assert any("increment at its floor" in line for line in log)
    rows = read_summary(out)
    assert float(rows[0]["p_top"]) >= 0.05
    assert all(float(r["residual"]) < 1e-6 for r in rows)
    # the punch step after entering the zone moves the punch by R/4: gap h = V_s / (A rho)
    jam = [line for line in log if line.startswith("jam ")]
    k = next(i for i, line in enumerate(jam) if "critical zone)" in line)
    rho_a, rho_b = (float(jam[i].split()[3]) for i in (k, k + 1))
    v_over_a = 64 * 4 / 3 * 0.1**3 / 0.3462**2          # JAM_SCENE: 64 spheres, R 0.1
    assert v_over_a / rho_a - v_over_a / rho_b == pytest.approx(0.25 * 0.1, rel=0.05)


def test_verlet_skin_changes_the_cost_not_the_equilibrium(tmp_path):
    """The candidate list holds every pair within reach either way, so a wider skin only
    trades list rebuilds for candidates: the same FIRE path (iterations, pressures, positions)
    with fewer rebuilds (the stage log counts them).  Near jamming, where FIRE rebuilds most."""
    from conftest import bed500_scene

    res = {}
    for skin in ("0.2", "0.4"):
        (tmp_path / skin).mkdir()
        out, p = run_scene(tmp_path / skin, bed500_scene(0.66, 6),
                           extra=("-gran_skin", skin, "-gran_log_stages"))
        rebuilds = sum(int(m) for m in re.findall(r"rebuilds (\d+)", p.stdout))
        res[skin] = read_summary(out), read_step(out, 6)["particles/x"], rebuilds
    (rows_a, x_a, reb_a), (rows_b, x_b, reb_b) = res["0.2"], res["0.4"]
    assert [r["newton_its"] for r in rows_a] == [r["newton_its"] for r in rows_b]
    for a, b in zip(rows_a, rows_b):
        assert float(a["p_top"]) == pytest.approx(float(b["p_top"]), rel=1e-9)
    assert np.allclose(x_a, x_b, rtol=0, atol=1e-12)
    assert 0 < reb_b < 0.7 * reb_a


@pytest.mark.mpi
@pytest.mark.xdist_group("test_die")   # shares the module fixture's run
def test_fire_block_masses_reach_the_same_equilibrium_on_any_rank_count(runs, tmp_path):
    """-gran_fire_mass block changes FIRE's path, not the equilibrium where it is unique
    (this compacted bed): FIRE alone, with block masses, at np 1 and np 2, lands on the
    default run's pressures; and the two rank counts take the same iterations."""
    opts = ("-gran_method", "fire", "-gran_fire_mass", "block", "-gran_fallback", "none",
            "-gran_step_start", "method")
    rows = {}
    for np_ in (1, 2):
        (tmp_path / str(np_)).mkdir()
        out, _ = run_scene(tmp_path / str(np_), SCENE, np_=np_, extra=opts, timeout=600)
        rows[np_] = read_summary(out)
    ref = read_summary(runs[1])
    assert [r["newton_its"] for r in rows[1]] == [r["newton_its"] for r in rows[2]]
    for a, b, c in zip(ref, rows[1], rows[2]):
        for key in ("p_top", "p_bottom", "p_wall"):
            assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-6)
            assert float(c[key]) == pytest.approx(float(b[key]), rel=1e-9)
