"""Whole runs (CLI) against closed-form solutions of small systems (physics.md)."""

import re

import numpy as np
import pytest
from conftest import planes_box, read_step, read_summary, run_scene


def n_wall(E, nu, R):
    return 4.0 / 3.0 * E / (1 - nu**2) * np.sqrt(R)


def plates_scene(E, nu, R, gap, approach, steps, die=None, centre=(0.0, 0.0, 0.0)):
    cz = centre[2]
    s = f"""
[material]
E = {E}
nu = {nu}
[particles]
file = "bed.csv"
[[walls]]
type = "plane"
name = "bottom"
point = [0.0, 0.0, {cz - gap / 2}]
normal = [0.0, 0.0, 1.0]
[[walls]]
type = "plane"
name = "top"
point = [0.0, 0.0, {cz + gap / 2}]
normal = [0.0, 0.0, -1.0]
displacement = [0.0, 0.0, {-approach}]
[load]
steps = {steps}
[solver]
tolerance = 1e-10
"""
    if die:
        s += f"""
[[walls]]
type = "cylinder"
name = "die"
point = [0.0, 0.0, 0.0]
axis = [0.0, 0.0, 1.0]
radius = {die}
"""
    return s


@pytest.mark.parametrize("case", ["plain", "die", "offcentre"])
def test_sphere_between_plates_hertz(tmp_path, case):
    E, nu, R = 7000.0, 0.35, 0.125
    gap, approach, steps = 2 * R, 0.3 * R, 6
    die = {"plain": None, "die": 1.01 * R, "offcentre": 1.5 * R}[case]
    c = (0.3 * R, -0.2 * R, 0.01) if case == "offcentre" else (0.0, 0.0, 0.0)
    out, _ = run_scene(tmp_path, plates_scene(E, nu, R, gap, approach, steps, die, c),
                       [c], [R])
    for k in range(1, steps + 1):
        d = approach * k / steps
        P = n_wall(E, nu, R) * (d / 2) ** 1.5
        st = read_step(out, k)
        assert st["walls/force"][0, 2] == pytest.approx(-P, rel=1e-8)
        assert st["walls/force"][1, 2] == pytest.approx(P, rel=1e-8)
        # overlap d/2 at each plate: the centre sits midway between them
        assert st["particles/x"][0, 2] == pytest.approx(c[2] - d / 2, abs=1e-9 * R)
        assert st["particles/x"][0, :2] == pytest.approx(c[:2], abs=1e-12)


ROUTES = {
    "default": (),                                   # FIRE to 1e-3, FIRE to 1e-10, LM checks
    "lm-polish": ("-gran_polish_max_it", "50"),      # FIRE to 1e-3, LM polishes
    "method-first": ("-gran_step_start", "method"),  # LM, FIRE only if it fails
    "fire-short": ("-gran_fallback_max_it", "10"),   # FIRE stops short: no polish, LM checks
    "lbfgs": ("-gran_method", "lbfgs", "-gran_max_it", "5000"),
    "fire-restart": ("-gran_fire_restart", "20"),    # FIRE from rest every 20 iterations
    # FIRE's 0.02 R clip on the particles that would move too far only (the default), or on
    # the whole step: one step of 0.2 R without a predictor, the top layer moves first and
    # fastest, the clip engages
    "particle-clip": ("-gran_fire_clip", "particle", "-gran_predictor", "none"),
    "global-clip": ("-gran_fire_clip", "global", "-gran_predictor", "none"),
    # L-BFGS first (bench/README: fewer iterations on compacted 40,000 beds); no predictor, so its
    # 0.05 R steps leave the skin and it must rebuild the list on the way
    "lbfgs-first": ("-gran_step_start", "method", "-gran_method", "lbfgs", "-gran_max_it",
                    "5000", "-gran_predictor", "none"),
    # -gran_step_start auto with the threshold at 0 contacts per particle (a step of this box
    # starts with none: no die, no predictor): L-BFGS, the method checks; cut short, FIRE
    # goes on from where it stopped
    "auto-lbfgs": ("-gran_step_start", "auto", "-gran_lbfgs_z", "0"),
    "auto-lbfgs-short": ("-gran_step_start", "auto", "-gran_lbfgs_z", "0",
                         "-gran_lbfgs_max_it", "3"),
}
# the routes whose first stage is the method, FIRE only when it fails
METHOD_FIRST = {"method-first": "lm to 1e-10", "lbfgs-first": "lbfgs to 1e-10"}


@pytest.mark.parametrize("route", ROUTES)
def test_simple_cubic_column_law(tmp_path, route):
    """4x4x4 simple cubic crystal in a box, top wall pushed down by delta: every contact
    in a column carries P with 3 (P/nH_pp)^(2/3) + 2 (P/nH_pw)^(2/3) = delta.  Every
    route through a load step lands on it to the same tolerance."""
    E, nu, R, n = 1000.0, 0.3, 1.0, 4
    g = np.arange(n) * 2 * R + R
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    x = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    L, delta = 2 * n * R, 0.2
    steps = 1 if route.endswith("-clip") or route == "lbfgs-first" else 4
    scene = f"""
[material]
E = {E}
nu = {nu}
[particles]
file = "bed.csv"
[load]
steps = {steps}
[solver]
tolerance = 1e-10
""" + planes_box([0, 0, 0], [L, L, L], moving=(5, [0, 0, -delta]))
    out, p = run_scene(tmp_path, scene, x, np.full(len(x), R),
                       extra=(*ROUTES[route], "-gran_log_stages"))
    # the stage log accounts for every iteration of a step, in the route's order
    stages = [ln for ln in p.stdout.splitlines() if ln.startswith("  stages: ")]
    rows = read_summary(out)                 # step 0 is solved too
    assert len(stages) == len(rows) == steps + 1
    first = METHOD_FIRST.get(route, "fire to 0.001")
    handed_over = 0
    for line, row in zip(stages, rows):
        parts = line[len("  stages: "):].split("; ")
        if route.startswith("auto"):
            # L-BFGS first; converged, the method checks; if not, the FIRE route follows
            assert parts[0].startswith("lbfgs to 1e-10:")
            if not parts[0].endswith("(not converged)"):
                assert [p.split(":")[0] for p in parts] == ["lbfgs to 1e-10", "lm to 1e-10"]
                parts = None
            else:
                handed_over += 1
                parts = parts[1:]
        if parts is not None:
            assert parts[0].startswith(first + ":")
        if parts is not None and route not in METHOD_FIRST:
            # FIRE from rest to the tolerance, LM checks; with a polish budget LM polishes
            # what FIRE brought to 1e-3
            short = "(not converged)" in parts[0]
            meth = "lbfgs to 1e-10" if route == "lbfgs" else "lm to 1e-10"
            nxt = [meth] if route == "lm-polish" and not short else ["fire to 1e-10", meth]
            assert [p.split(":")[0] for p in parts[1:1 + len(nxt)]] == nxt
        every = line[len("  stages: "):].split("; ")
        assert sum(int(s.split(": ")[1].split()[0]) for s in every) == int(row["newton_its"])
    # the short L-BFGS hands every loaded step to FIRE; the full one none
    assert handed_over == {"auto-lbfgs": 0, "auto-lbfgs-short": steps}.get(route, 0)
    if route.endswith("-clip"):
        assert sum(int(c) for c in re.findall(r"clipped (\d+)", p.stdout)) > 0, p.stdout
    if route == "lbfgs-first":
        assert int(re.search(r"lbfgs to 1e-10: \d+ its [\d.]+ s \(rebuilds (\d+)\)",
                             stages[-1])[1]) > 0, p.stdout
    n_pp = E * np.sqrt(2 * R) / (3 * (1 - nu**2))
    n_pw = n_wall(E, nu, R)
    for k in range(1, steps + 1):
        d = delta * k / steps
        P = (d / (3 * n_pp ** (-2 / 3) + 2 * n_pw ** (-2 / 3))) ** 1.5
        st = read_step(out, k)
        f = st["contacts/force"]
        assert len(f) == 48 + 32            # 3 per column in z, + 2 walls per column
        assert np.allclose(f, P, rtol=1e-8)
        assert st["walls/force"][5, 2] == pytest.approx(16 * P, rel=1e-8)
        assert np.allclose(st["walls/force"][[0, 1, 2, 3], :], 0.0, atol=1e-12)


def test_two_materials_two_radii_stack(tmp_path):
    """Spheres of different radius and material stacked between plates: same force through
    three contacts, sum of overlaps = approach, with the general Hertz constant."""
    R1, R2 = 0.1, 0.16
    E1, nu1, E2, nu2 = 7000.0, 0.3, 2500.0, 0.45
    gap = 2 * R1 + 2 * R2
    approach, steps = 0.04 * R1, 3
    scene = f"""
[[species]]
E = {E1}
nu = {nu1}
[[species]]
E = {E2}
nu = {nu2}
[particles]
file = "bed.csv"
[[walls]]
type = "plane"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
[[walls]]
type = "plane"
point = [0.0, 0.0, {gap}]
normal = [0.0, 0.0, -1.0]
displacement = [0.0, 0.0, {-approach}]
[[walls]]
type = "cylinder"
point = [0.0, 0.0, 0.0]
axis = [0.0, 0.0, 1.0]
radius = {R2 * 1.01}
[load]
steps = {steps}
[solver]
tolerance = 1e-10
"""
    x = [[0, 0, R1], [0, 0, 2 * R1 + R2]]
    out, _ = run_scene(tmp_path, scene, x, [R1, R2], species=[0, 1])
    es1, es2 = (1 - nu1**2) / E1, (1 - nu2**2) / E2
    n_bot = 4 / 3 / es1 * np.sqrt(R1)
    n_top = 4 / 3 / es2 * np.sqrt(R2)
    n_12 = 4 / 3 / (es1 + es2) * np.sqrt(R1 * R2 / (R1 + R2))
    for k in range(1, steps + 1):
        d = approach * k / steps
        P = (d / sum(nh ** (-2 / 3) for nh in (n_bot, n_top, n_12))) ** 1.5
        st = read_step(out, k)
        assert st["walls/force"][1, 2] == pytest.approx(P, rel=1e-8)
        pp = st["contacts/j"] >= 0
        assert st["contacts/force"][pp][0] == pytest.approx(P, rel=1e-8)
        assert st["contacts/radius"][pp][0] == pytest.approx(
            np.sqrt(R1 * R2 / (R1 + R2) * (P / n_12) ** (2 / 3)), rel=1e-7)
    rows = read_summary(out)
    assert [int(r["step"]) for r in rows] == list(range(steps + 1))
