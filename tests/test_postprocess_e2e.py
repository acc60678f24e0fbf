"""End to end: a tiny real run of the solver (500 spheres, 6 steps), then ./postprocess on it:
every figure and table is produced, summary.md holds the fitted tables, the numbers agree with
the solver's own summary, comparison mode, short runs and bad inputs."""

import csv
import math
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ENV, GRAN, ROOT, bed500_scene

SCENE = bed500_scene(0.66, 6)
FIGURES = ["fig3_coordination.png", "fig3_z_distribution.png", "fig3_neighbors.png",
           "fig4_sensitivity.png", "fig5_pressures.png", "fig6_force_pdf.png",
           "fig7_force_params.png", "fig9_radius_pdf.png", "fabric.png", "rattlers.png",
           "z_vs_wall_distance.png"]
TABLES = ["per_step.csv", "fit_coordination.csv", "fit_pressure.csv", "fit_forces.csv",
          "fit_radii.csv", "z_distribution.csv", "sensitivity.csv", "z_vs_wall_distance.csv",
          "paper_curves.csv"]


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _pp(*args, launcher=False, timeout=120):
    cmd = ([str(ROOT / "postprocess")] if launcher else
           [sys.executable, "-m", "gran_petsc.postprocess"]) + [str(a) for a in args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV,
                          cwd=ROOT)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pp_e2e")
    (tmp / "scene.toml").write_text(SCENE)
    out = tmp / "hertz"
    p = subprocess.run([GRAN, "run", str(tmp / "scene.toml"), "--out", str(out),
                        "-gran_max_it", "1000"], capture_output=True, text=True, timeout=300,
                       env=ENV)
    # A solver failure (exit 3) keeps the converged steps: enough for the postprocessor as long
    # as most of the 6 load steps are there.
    n_rows = len(_rows(out / "summary.csv")) if (out / "summary.csv").exists() else 0
    assert p.returncode == 0 or (p.returncode == 3 and n_rows >= 5), p.stdout + p.stderr
    return out


def _last_step(run_dir):
    return int(_rows(run_dir / "summary.csv")[-1]["step"])


@pytest.fixture(scope="module")
def processed(run_dir):
    p = _pp(run_dir, launcher=True)
    assert p.returncode == 0, p.stdout + p.stderr
    return run_dir / "figures"


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_all_figures_and_tables_written(processed):
    for name in FIGURES:
        f = processed / name
        assert f.exists(), name
        data = f.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    for name in TABLES:
        rows = _rows(processed / name)
        assert len(rows) >= 1, name
    md = (processed / "summary.md").read_text()
    for name in FIGURES + TABLES:
        assert f"`{name}`" in md


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_summary_md_holds_fitted_tables(processed):
    md = (processed / "summary.md").read_text()
    assert "| parameter | fitted [95 % CI] | paper (Hertz) |" in md
    for line in ("| rho_c |", "| Z_c |", "| Z_0 |", "| theta |"):
        assert line in md
    assert "0.5878" in md and "5.372" in md        # paper values next to the fit
    assert "| p_top | K_H |" in md and "| 1270 |" in md   # Eq. 7 for E=7000, nu=0.35
    assert "1.2·(R_i + R_j)" in md                  # documented neighbour definition
    # the fitted rho_c row carries a number and an interval
    row = next(line for line in md.splitlines() if line.startswith("| rho_c |"))
    val = float(row.split("|")[2].split("[")[0])
    assert 0.5 <= val <= 0.62


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_numbers_agree_with_the_solver(run_dir, processed):
    """Z-bar recomputed from the contacts (eps 0.005 %, Gap 4R) equals the solver's z_mean;
    the fits in the CSV have finite values inside their intervals."""
    summ = {int(r["step"]): r for r in _rows(run_dir / "summary.csv")}
    per = _rows(processed / "per_step.csv")
    assert len(per) == len(summ) >= 5
    for r in per:
        k = int(float(r["step"]))
        assert float(r["z_mean"]) == pytest.approx(float(summ[k]["z_mean"]), abs=1e-8)
        assert float(r["z_mean_geometric"]) == float(r["z_mean"])   # Hertz: gamma_NL = 0
        assert float(r["rho"]) == pytest.approx(float(summ[k]["rho"]), abs=1e-12)
        assert 0.0 < float(r["fabric_e3"]) <= 1 / 3 <= float(r["fabric_e1"]) < 1.0
        assert float(r["nbar_geo"]) > float(r["z_mean"])
    fits = _rows(processed / "fit_coordination.csv")
    eq3 = {r["parameter"]: r for r in fits if r["law"] == "Eq. 3"}
    assert set(eq3) == {"rho_c", "Z_c", "Z_0", "theta"}
    for r in eq3.values():
        assert r["status"] in ("ok", "at bound")
        assert float(r["ci95_low"]) <= float(r["value"]) <= float(r["ci95_high"])
    pres = [r for r in _rows(processed / "fit_pressure.csv") if r["law"] == "Eq. 6 (Hertz)"]
    kh = [r for r in pres if r["parameter"] == "K_H" and r["pressure"] == "p_top"][0]
    assert float(kh["eq7_K_H"]) == pytest.approx(7000 / (2 * math.pi * (1 - 0.35 ** 2)))
    curves = _rows(processed / "paper_curves.csv")
    assert len(curves) == len(summ)
    for r in curves:                 # the solver's pressures next to the paper's Eq. 6 (Hertz)
        k, rho = int(r["step"]), float(r["rho"])
        assert float(r["p_top"]) == pytest.approx(float(summ[k]["p_top"]), rel=1e-9)
        paper = 1301 * (rho - 0.5878) ** 1.491
        assert float(r["p_top_paper"]) == pytest.approx(paper, rel=1e-9)
        assert float(r["p_top_ratio"]) == pytest.approx(float(summ[k]["p_top"]) / paper)
    forces = _rows(processed / "fit_forces.csv")
    assert {r["contacts"] for r in forces} == {"PP", "PW"}
    alphas = [float(r["value"]) for r in forces if r["parameter"] == "alpha"
              and r["status"] in ("ok", "at bound")]
    assert len(alphas) >= 4 and all(0.3 <= a <= 6 for a in alphas)


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_independent_of_contact_order(run_dir, tmp_path):
    """A result written at another rank count stores contacts in another order (and either
    orientation): shuffle them and get the same statistics."""
    from gran_petsc.postprocess import Options, analyze_run, open_run

    cp = tmp_path / "shuffled"
    shutil.copytree(run_dir, cp, ignore=shutil.ignore_patterns("figures"))
    rng = np.random.default_rng(1)
    for f in sorted((cp / "steps").glob("step_[0-9][0-9][0-9][0-9][0-9][0-9].h5")):
        with h5py.File(f, "r+") as h:
            c = h["contacts"]
            m = len(c["i"])
            perm = rng.permutation(m)
            data = {k: c[k][...][perm] for k in c}
            i, j = data["i"], data["j"]
            sw = (j >= 0) & (rng.random(m) < 0.5)
            i[sw], j[sw] = j[sw].copy(), i[sw].copy()
            data["normal"][sw] *= -1
            for k, v in data.items():
                c[k][...] = v
    opt = Options(figures=False)
    a, b = analyze_run(open_run(run_dir), opt), analyze_run(open_run(cp), opt)
    for key in ("z_mean", "z_var", "nbar_geo", "nbar_moments", "fabric_e1",
                "force_fabric_anisotropy", "n_pp_bulk", "n_pw"):
        assert np.allclose(a.per_step[key], b.per_step[key], rtol=1e-9, equal_nan=True), key
    # fitted densities: the same histogram up to rounding of the mean force (a bin count may
    # move by one), so the fits agree well inside their 95 % intervals, mostly to 1e-4
    for key in ("pp_alpha", "pp_gamma", "pw_alpha", "pw_lambda"):
        va, vb = a.per_step[key], b.per_step[key]
        half = 0.5 * (a.per_step[key + "_hi"] - a.per_step[key + "_lo"])
        ok = np.isfinite(va)
        assert np.array_equal(ok, np.isfinite(vb)), key
        assert np.all(np.abs(va[ok] - vb[ok]) <= 0.1 * half[ok]), key
        assert np.mean(np.isclose(va[ok], vb[ok], rtol=1e-4)) >= 0.75, key
    assert a.eq3.values == pytest.approx(b.eq3.values, rel=1e-6)


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_geometric_coordination_leaves_gamma_nl_out(run_dir, tmp_path):
    """z_mean_geometric counts contacts on the geometric overlap alone: move every contact's
    overlap into gamma_NL (the effective overlap, and so z_mean, unchanged) and it is 0."""
    from gran_petsc.postprocess import Options, analyze_run, open_run

    cp = tmp_path / "moved"
    shutil.copytree(run_dir, cp, ignore=shutil.ignore_patterns("figures"))
    for f in sorted((cp / "steps").glob("step_[0-9][0-9][0-9][0-9][0-9][0-9].h5")):
        with h5py.File(f, "r+") as h:
            c = h["contacts"]
            c["gamma_nl"][...] = c["gamma_nl"][...] + c["overlap"][...]
            c["overlap"][...] = 0.0
    opt = Options(figures=False)
    a, b = analyze_run(open_run(run_dir), opt), analyze_run(open_run(cp), opt)
    assert np.array_equal(a.per_step["z_mean"], b.per_step["z_mean"])
    assert np.all(a.per_step["z_mean_geometric"][1:] > 4) and \
        np.all(b.per_step["z_mean_geometric"] == 0)


def _as_nonlocal(run_dir, dst, factor, nu=None):
    """A copy of the Hertz run marked nonlocal, pressures times factor(rho); nu rewritten."""
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns("figures"))
    with h5py.File(dst / "results.h5", "r+") as h:
        h.attrs["scene"] = str(h.attrs["scene"]) + '[model]\ncontact = "nonlocal"\n'
        if nu is not None:
            h["materials/nu"][...] = nu
    rows = _rows(dst / "summary.csv")
    for r in rows:
        for c in ("p_top", "p_bottom", "p_wall"):
            r[c] = str(float(r[c]) * factor(float(r["rho"])))
    with open(dst / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return dst


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_comparison_mode_uses_hertz_constants(run_dir, tmp_path):
    nl = _as_nonlocal(run_dir, tmp_path / "nonlocal", lambda r: 1.0 + 2.0 * (r - 0.6))
    out = tmp_path / "cmp"
    p = _pp(run_dir, nl, "--out", out, "--rho", "0.62,0.66")
    assert p.returncode == 0, p.stderr
    pres = _rows(out / "fit_pressure.csv")
    hz = {r["pressure"]: r for r in pres if r["run"] == "hertz" and r["parameter"] == "K_H"
          and r["law"] == "Eq. 6 (Hertz)"}
    fixed = {r["pressure"]: r for r in pres if r["run"] == "nonlocal"
             and r["parameter"] == "K_H" and r["status"] == "fixed"}
    assert set(fixed) == {"p_top", "p_bottom", "p_wall"}
    for col in fixed:
        assert float(fixed[col]["value"]) == pytest.approx(float(hz[col]["value"]), rel=1e-7)
    assert any(r["run"] == "nonlocal" and r["parameter"] == "K_NL" for r in pres)
    md = (out / "summary.md").read_text()
    assert "K_H, beta_H from Hertz run hertz" in md
    steps = {(r["run"], r["step"]) for r in _rows(out / "fit_forces.csv")}
    last = str(_last_step(run_dir))
    assert steps == {("hertz", "0"), ("hertz", last), ("nonlocal", "0"), ("nonlocal", last)}
    for name in FIGURES:
        assert (out / name).stat().st_size > 5000


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_a_summary_only_hertz_reference_gives_the_same_eq6_constants(run_dir, tmp_path):
    """Eq. 6 takes only the Hertz run's pressures: with rho_c at jamming, its summary.csv and
    scene.toml alone (what bench/paper_study.py commits of a run, and --hertz falls back to)
    give the nonlocal fit the same K_H, beta_H and so the same K_NL, beta_NL as the whole run
    folder.  With rho_c fitted, Eq. 3 fits it to the summary's Z rows instead of the step
    files' Z: here every step has its file, so the two differ only by the fit's tolerance."""
    nl = _as_nonlocal(run_dir, tmp_path / "nonlocal", lambda r: 1.0 + 2.0 * (r - 0.6))
    kept = tmp_path / "hertz"
    kept.mkdir()
    for f in ("summary.csv", "scene.toml"):
        shutil.copy(run_dir / f, kept / f)
    fits = {}
    for rho_c in ("start", "fit"):
        for ref, name in ((run_dir, "whole"), (kept, "kept")):
            out = tmp_path / f"{name}_{rho_c}"
            p = _pp(ref, nl, "--out", out, "--rho", "0.62,0.66", "--rho-c", rho_c)
            assert p.returncode == 0, p.stderr
            fits[ref, rho_c] = {(r["pressure"], r["parameter"]): float(r["value"])
                                for r in _rows(out / "fit_pressure.csv")
                                if r["run"] == "nonlocal" and r["value"]}
    a = fits[run_dir, "start"]
    assert {k for k, _ in a} == {"p_top", "p_bottom", "p_wall"}
    assert {"K_H", "beta_H", "K_NL", "beta_NL"} <= {k for _, k in a}
    assert fits[kept, "start"] == a
    assert fits[kept, "fit"] == pytest.approx(fits[run_dir, "fit"], rel=1e-4)


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_hertz_constants_scale_with_the_plane_strain_modulus(run_dir, tmp_path):
    """A nonlocal run at nu 0.45 against a Hertz run at nu 0.35: Hertz pressures of one bed
    scale by E/(1 - nu^2) (test_die.py), so the reference's K_H is scaled by
    (1 - 0.35^2)/(1 - 0.45^2) = 1.1003 and beta_H kept.  Then a nu 0.45 response that is the
    nu 0.35 one times that factor has K_NL times the factor and the same beta_NL: the
    nonlocal term does not absorb the modulus."""
    s = (1 - 0.35**2) / (1 - 0.45**2)
    extra = lambda r: 1.0 + 2.0 * (r - 0.6)   # noqa: E731
    nl35 = _as_nonlocal(run_dir, tmp_path / "nl35", extra)
    nl45 = _as_nonlocal(run_dir, tmp_path / "nl45", lambda r: s * extra(r), nu=0.45)
    out = tmp_path / "cmp"
    p = _pp(run_dir, nl35, nl45, "--out", out, "--rho", "0.62,0.66")
    assert p.returncode == 0, p.stderr
    pres = _rows(out / "fit_pressure.csv")

    def value(run, par, col):
        law = "Eq. 6 (Hertz)" if run == "hertz" else "Eq. 6 (nonlocal)"
        hit = [r for r in pres if r["run"] == run and r["parameter"] == par
               and r["pressure"] == col and r["law"] == law]
        assert len(hit) == 1, (run, par, col, hit)
        return float(hit[0]["value"])

    for col in ("p_top", "p_bottom", "p_wall"):
        kh = value("hertz", "K_H", col)
        assert value("nl35", "K_H", col) == pytest.approx(kh, rel=1e-9)
        assert value("nl45", "K_H", col) == pytest.approx(s * kh, rel=1e-9)
        assert value("nl45", "beta_H", col) == pytest.approx(value("hertz", "beta_H", col),
                                                             rel=1e-12)
        assert value("nl45", "K_NL", col) == pytest.approx(s * value("nl35", "K_NL", col),
                                                           rel=1e-4)
        assert value("nl45", "beta_NL", col) == pytest.approx(value("nl35", "beta_NL", col),
                                                              rel=1e-4)
    md = (out / "summary.md").read_text()
    assert "K_H, beta_H from Hertz run hertz, K_H x 1.1003 for its E, nu" in md


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_short_run_writes_na(run_dir, tmp_path):
    short = tmp_path / "short"
    shutil.copytree(run_dir, short, ignore=shutil.ignore_patterns("figures"))
    with h5py.File(short / "results.h5", "r+") as h:
        for k in list(h["steps"].keys()):
            if int(k) > 1:
                del h["steps"][k]
    lines = (short / "summary.csv").read_text().splitlines()
    damaged = "," + ",".join(lines[2].split(",")[1:])     # a row without its step number
    (short / "summary.csv").write_text("\n".join(lines[:3] + [damaged]) + "\n")
    p = _pp(short, "--out", tmp_path / "short_out")
    assert p.returncode == 0, p.stderr
    md = (tmp_path / "short_out" / "summary.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| rho_c |"))
    assert "n/a (too few points)" in row
    assert "| p_top | K_H | n/a" in md
    assert (tmp_path / "short_out" / "fig3_coordination.png").exists()


@pytest.mark.parametrize("setup,needle", [
    ("missing", "no such directory"),
    ("file", "not a directory"),
    ("empty", "not a gran-petsc result directory"),
    ("corrupt", "cannot open as HDF5"),
])
def test_bad_inputs_one_line_error(tmp_path, setup, needle):
    d = tmp_path / "d"
    if setup == "file":
        d.write_text("x")
    elif setup == "empty":
        d.mkdir()
    elif setup == "corrupt":
        d.mkdir()
        (d / "summary.csv").write_text("step,rho\n0,0.6\n")
        (d / "results.h5").write_text("not hdf5")
    p = _pp(d)
    assert p.returncode == 2
    err = p.stderr.strip()
    assert needle in err and "Traceback" not in err and len(err.splitlines()) == 1, err


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_bad_option_values(run_dir):
    p = _pp(run_dir, "--eps-tol", "abc")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = _pp(run_dir, "--rho", "7", "--out", run_dir / "never")
    assert p.returncode == 2 and "relative density" in p.stderr
    p = _pp(run_dir, "--rho-c", "1.5", "--out", run_dir / "never")
    assert p.returncode == 2 and "relative density" in p.stderr and "Traceback" not in p.stderr
    assert not (run_dir / "never").exists()


@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_rho_c_fixed_at_the_start(run_dir, tmp_path):
    """--rho-c start fixes Eq. 3's rho_c at the first step's density (a jammed bed's
    jamming density); Eq. 6 uses the same rho_c."""
    p = _pp(run_dir, "--rho-c", "start", "--out", tmp_path / "f")
    assert p.returncode == 0, p.stdout + p.stderr
    rho0 = float(_rows(run_dir / "summary.csv")[0]["rho"])
    rows = _rows(tmp_path / "f" / "fit_coordination.csv")
    eq3 = {r["parameter"]: r for r in rows if r["law"] == "Eq. 3"}
    assert eq3["rho_c"]["status"] == "fixed" and float(eq3["rho_c"]["value"]) == \
        pytest.approx(rho0, rel=1e-9)
    assert set(eq3) == {"rho_c", "Z_c", "Z_0", "theta"}
    md = (tmp_path / "f" / "summary.md").read_text()
    assert "ρc fixed (the run's first step (--rho-c start))" in md
    assert "fixed: the run's first step (--rho-c start)" in md



@pytest.mark.xdist_group("test_postprocess_e2e")   # shares the module fixture's run
def test_steps_results_h5_lacks_take_z_from_the_summary(run_dir, tmp_path):
    """A run that stores only some steps (output.every > 1, or remade from resume/) fits
    Eq. 3 to every summary row: summary.csv counts Z with the same eps_tol and Gap, so the
    fit equals the one with every step stored."""
    part = tmp_path / "part"
    shutil.copytree(run_dir, part, ignore=shutil.ignore_patterns("figures"))
    last = _last_step(run_dir)
    with h5py.File(part / "results.h5", "r+") as h:
        for k in list(h["steps"].keys()):
            if 0 < int(k) < last:
                del h["steps"][k]
    for d, out in ((run_dir, tmp_path / "full"), (part, tmp_path / "part_out")):
        p = _pp(d, "--rho-c", "start", "--out", out)
        assert p.returncode == 0, p.stdout + p.stderr

    def eq3(out):
        return {r["parameter"]: r for r in _rows(out / "fit_coordination.csv")
                if r["law"] == "Eq. 3"}
    full, got = eq3(tmp_path / "full"), eq3(tmp_path / "part_out")
    n_rows = len(_rows(run_dir / "summary.csv"))
    assert int(got["Z_c"]["n"]) == int(full["Z_c"]["n"]) == n_rows
    for k in ("Z_c", "Z_0", "theta"):
        assert float(got[k]["value"]) == pytest.approx(float(full[k]["value"]), rel=1e-6)
    md = (tmp_path / "part_out" / "summary.md").read_text()
    assert f"results.h5 (2 steps) and summary.csv (the {n_rows - 2} steps not stored" in md
    # the per-step table keeps a row for every step; h5-only columns are empty where unstored
    per = [r for r in _rows(tmp_path / "part_out" / "per_step.csv")]
    assert len(per) == n_rows
    sens = _rows(tmp_path / "part_out" / "sensitivity.csv")
    assert sorted(int(float(r["step"])) for r in sens) == [0, last]
