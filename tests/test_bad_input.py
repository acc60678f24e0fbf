"""Malformed scenes and bed files: non-zero exit, one clear message, no traceback, and an
existing output directory left untouched (corpus in tests/bad_inputs/)."""

import shutil
from pathlib import Path

import pytest
from conftest import gran

from gran_petsc.errors import UserError

CORPUS = Path(__file__).parent / "bad_inputs"
CASES = sorted(CORPUS.glob("*.toml"))


def expected(path):
    first = path.read_text().splitlines()[0]
    assert first.startswith("# expect: ")
    return first[len("# expect: "):]


def test_corpus_is_large_enough():
    assert len(CASES) >= 25


@pytest.mark.parametrize("scene", CASES, ids=[p.stem for p in CASES])
def test_bad_scene_fails_cleanly(tmp_path, scene):
    work = tmp_path / "w"
    shutil.copytree(CORPUS, work)
    out = work / "previous_run"
    out.mkdir()
    (out / "summary.csv").write_text("step,rho\n0,0.6\n")
    (out / "run.json").write_text('{"scene_hash": "x"}')
    before = sorted((p.name, p.read_bytes()) for p in out.iterdir())
    p = gran("run", work / scene.name, "--out", out, check=False, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    assert lines[0].startswith("gran-petsc: error:")
    assert expected(scene) in lines[0]
    assert sorted((q.name, q.read_bytes()) for q in out.iterdir()) == before


def test_existing_run_directory_is_refused(tmp_path):
    work = tmp_path / "w"
    shutil.copytree(CORPUS, work)
    scene = work / "ok.toml"
    scene.write_text('[material]\nE = 7000.0\nnu = 0.35\n[particles]\nfile = "good_bed.csv"\n'
                     '[die]\nradius = 1.0\nfinal_density = 0.05\n[load]\nsteps = 1\n')
    out = work / "o"
    out.mkdir()
    (out / "summary.csv").write_text("keep me")
    p = gran("run", scene, "--out", out, check=False)
    assert p.returncode == 2 and "already holds" in p.stderr
    assert (out / "summary.csv").read_text() == "keep me"
    p = gran("run", scene, "--out", out, "--resume", check=False)
    assert p.returncode == 2 and "holds no run" in p.stderr


def test_resume_with_a_corrupt_run_json_is_refused(tmp_path):
    """A run.json that is not JSON (a disk that filled mid-write of another tool): one line,
    nothing in the folder touched."""
    work = tmp_path / "w"
    shutil.copytree(CORPUS, work)
    scene = work / "ok.toml"
    scene.write_text('[material]\nE = 7000.0\nnu = 0.35\n[particles]\nfile = "good_bed.csv"\n'
                     '[die]\nradius = 1.0\nfinal_density = 0.05\n[load]\nsteps = 1\n')
    out = work / "o"
    out.mkdir()
    (out / "run.json").write_text('{"scene_hash": ')
    (out / "summary.csv").write_text("keep me")
    before = sorted((q.name, q.read_bytes()) for q in out.iterdir())
    p = gran("run", scene, "--out", out, "--resume", check=False)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert "run.json: unreadable" in lines[0] and "Traceback" not in p.stderr
    assert sorted((q.name, q.read_bytes()) for q in out.iterdir()) == before


def test_launcher_help_and_bad_arguments():
    """./run --help prints its usage (nothing of the script itself); a bad -np or a bare --out
    is one line and exit 2, before anything is set up or run."""
    import subprocess

    from conftest import ROOT
    p = subprocess.run([str(ROOT / "run"), "--help"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("gran-petsc launcher:") and "set -e" not in p.stdout
    assert "./run tests" in p.stdout
    for args, message in [(["-np", "0"], "-np needs a number of ranks"),
                          (["default", "-np"], "-np needs a number of ranks"),
                          (["--out"], "--out needs a directory")]:
        p = subprocess.run([str(ROOT / "run"), *args], capture_output=True, text=True,
                           timeout=60)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and message in lines[0], p.stderr


def test_launcher_bad_scene_is_one_line(tmp_path):
    """A scene error through ./run (2 ranks under mpirun) is our one line and exit 2, not
    followed by mpirun's job-aborted banner; nothing is written."""
    import subprocess

    from conftest import ENV, ROOT
    bad = tmp_path / "bad.toml"
    bad.write_text("[die]\nradius = -1\n")
    p = subprocess.run([str(ROOT / "run"), str(bad), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=300, env=ENV)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, p.stderr
    assert lines == [f"gran-petsc: error: {bad}: missing [material] (E, nu) or [[species]]"], \
        p.stderr
    assert not (tmp_path / "out").exists()


def test_unknown_command_line_option_and_help():
    p = gran("run", "--bogus", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = gran("--help")
    assert "run" in p.stdout and "PETSc options" in p.stdout


@pytest.mark.parametrize("option,value,message", [
    ("-gran_max_it", "abc", "-gran_max_it 'abc': expected an integer"),
    ("-gran_jam_fire_max_it", "-5", "-gran_jam_fire_max_it '-5': expected an integer >= 1"),
    ("-gran_predictor", "foo", "expected one of affine, secant, none"),
    ("-gran_jam_predictor", "secant", "expected one of affine, none"),
    ("-gran_step_start", "lm", "expected one of fire, method, auto"),
    ("-gran_polish_max_it", "-1", "-gran_polish_max_it '-1': expected an integer >= 0"),
    ("-gran_fire_restart", "-5", "-gran_fire_restart '-5': expected an integer >= 0"),
    ("-gran_fire_alpha0", "0", "-gran_fire_alpha0 '0': expected a finite number > 0"),
    ("-gran_fire_nl_every", "0", "-gran_fire_nl_every '0': expected an integer >= 1"),
    ("-gran_fire_nl_held", "lagged", "expected one of frozen, sweep, angles"),
    ("-gran_fire_nl_hold_start", "kept", "expected one of carried, reset"),
    ("-gran_jfnk_pc_shift", "-1", "-gran_jfnk_pc_shift '-1': expected a finite number >= 0"),
    ("-gran_fallback_nonlocal", "lagged", "expected one of hertz-first, coupled, frozen, outer"),
    ("-gran_lbfgs_m", "0", "-gran_lbfgs_m '0': expected an integer >= 1"),
    ("-gran_log_stages", "maybe", "-gran_log_stages 'maybe': expected true or false"),
    ("-gran_ftol", "0", "-gran_ftol '0': expected a finite number > 0"),
    ("-gran_skin", "nan", "-gran_skin 'nan': expected a finite number > 0"),
    ("-gran_metod", "lm", "unknown option -gran_metod; did you mean -gran_method?"),
])
def test_bad_solver_option_fails_cleanly(tmp_path, option, value, message):
    """Our PETSc options are checked before any work: one line, nothing written."""
    out = tmp_path / "o"
    p = gran("run", "default", "--out", out, option, value, check=False, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr + p.stdout, p.stderr
    assert message in lines[0]
    assert not out.exists()


def test_every_solver_method_is_a_scene_choice():
    """[solver] method takes the same names as -gran_method (lm, the default, included)."""
    from gran_petsc import equilibrium, scene

    assert sorted(scene.METHODS) == sorted(equilibrium.METHODS)
    text = ("[material]\nE = 1.0\nnu = 0.3\n[particles]\nfile = 'x.csv'\n[die]\nradius = 1.0\n"
            "height = 1.0\nfinal_density = 0.7\n[load]\nsteps = 1\n[solver]\nmethod = 'lm'\n")
    assert scene.parse_scene(text, "s.toml").solver["method"] == "lm"
    with pytest.raises(UserError, match="method"):
        scene.parse_scene(text.replace("'lm'", "'lmx'"), "s.toml")
