"""Checkpoint/restart: kill -9 at random moments, HDF5 readable after each kill, --resume
gives the same summary as an uninterrupted run; a different scene is refused."""

import json
import os
import random
import re
import shutil
import signal
import subprocess
import time

import h5py
import pytest
from conftest import ENV, GRAN, JAM_SCENE, bed500_scene, gran, read_summary

SCENE = bed500_scene(0.70, 12)
COLS = ["step", "rho", "p_top", "p_bottom", "p_wall", "z_mean", "n_pp", "n_pw", "newton_its",
        "residual"]


def _check_readable(out):
    """Every step listed in results.h5 opens and is complete; nothing half-written is visible."""
    if not (out / "results.h5").exists():
        return []
    with h5py.File(out / "results.h5", "r") as f:
        steps = sorted(int(k) for k in f["steps"])
        for k in steps:
            g = f[f"steps/{k}"]
            assert g.attrs["complete"] == 1
            assert g["particles/x"].shape == (500, 3)
    return steps


@pytest.fixture(scope="module")
def ref12(tmp_path_factory):
    """SCENE run uninterrupted on one rank: the reference of the resume tests below."""
    tmp = tmp_path_factory.mktemp("ref12")
    (tmp / "s.toml").write_text(SCENE)
    gran("run", tmp / "s.toml", "--out", tmp / "ref", timeout=600)
    return tmp / "ref"


@pytest.mark.xdist_group("test_resume")   # shares the module fixture's run
def test_kill_and_resume_gives_the_same_run(tmp_path, ref12):
    (tmp_path / "s.toml").write_text(SCENE)
    ref = ref12
    out = tmp_path / "part"
    rng = random.Random(4)
    p = subprocess.Popen([GRAN, "run", tmp_path / "s.toml", "--out", out], env=ENV,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kills = 0
    deadline = time.time() + 40     # then the last resume runs to the end
    while time.time() < deadline:
        time.sleep(rng.uniform(0.3, 2.0))
        if p.poll() is not None:
            break
        p.send_signal(signal.SIGKILL)
        p.wait()
        kills += 1
        _check_readable(out)
        p = subprocess.Popen([GRAN, "run", tmp_path / "s.toml", "--out", out, "--resume"],
                             env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert p.wait(timeout=600) == 0
    assert kills >= 2
    steps = _check_readable(out)
    assert steps == list(range(13))
    a, b = read_summary(ref), read_summary(out)
    assert [[r[c] for c in COLS] for r in a] == [[r[c] for c in COLS] for r in b]
    assert not list(out.glob("**/.*.tmp"))


def test_resume_refuses_a_different_scene(tmp_path):
    (tmp_path / "s.toml").write_text(SCENE.replace("steps = 12", "steps = 1"))
    out = tmp_path / "o"
    gran("run", tmp_path / "s.toml", "--out", out, timeout=300)
    (tmp_path / "t.toml").write_text(SCENE.replace("steps = 12", "steps = 2"))
    before = (out / "summary.csv").read_text()
    p = gran("run", tmp_path / "t.toml", "--out", out, "--resume", check=False)
    assert p.returncode == 2 and "different scene" in p.stderr
    assert (out / "summary.csv").read_text() == before
    p = gran("run", tmp_path / "s.toml", "--out", out, "--resume")
    assert "already complete" in p.stdout + p.stderr


def test_kill_before_the_first_checkpoint(tmp_path):
    """Killed after step 0's summary row but before its checkpoint: --resume starts over and
    the summary holds step 0 once."""
    (tmp_path / "s.toml").write_text(SCENE.replace("steps = 12", "steps = 1"))
    out = tmp_path / "o"
    gran("run", tmp_path / "s.toml", "--out", out, timeout=300)
    ref = read_summary(out)
    (out / "checkpoint.h5").unlink()
    lines = (out / "summary.csv").read_text().splitlines()
    (out / "summary.csv").write_text("\n".join(lines[:2]) + "\n")
    gran("run", tmp_path / "s.toml", "--out", out, "--resume", timeout=300)
    assert [[r[c] for c in COLS] for r in read_summary(out)] == [[r[c] for c in COLS] for r in ref]


def test_killed_during_start_up_resumes_as_a_fresh_run(tmp_path):
    """Killed before run.json (what a start-up leaves: empty steps/, scene.toml, a probe):
    --resume runs the scene from the start; a directory with anything else is refused."""
    (tmp_path / "s.toml").write_text(SCENE.replace("steps = 12", "steps = 1"))
    ref = tmp_path / "ref"
    gran("run", tmp_path / "s.toml", "--out", ref, timeout=300)
    out = tmp_path / "o"
    (out / "steps").mkdir(parents=True)
    (out / "scene.toml").write_text("half")
    (out / ".write_test.tmp").write_text("ok")
    p = gran("run", tmp_path / "s.toml", "--out", out, "--resume", timeout=300)
    assert "starting over" in p.stdout
    assert [[r[c] for c in COLS] for r in read_summary(out)] == \
        [[r[c] for c in COLS] for r in read_summary(ref)]
    p = gran("run", tmp_path / "s.toml", "--out", tmp_path / "new", "--resume", timeout=300)
    assert [r["step"] for r in read_summary(tmp_path / "new")] == ["0", "1"]
    other = tmp_path / "other"
    (other / "steps").mkdir(parents=True)
    (other / "steps" / "mine.txt").write_text("keep")
    p = gran("run", tmp_path / "s.toml", "--out", other, "--resume", check=False)
    assert p.returncode == 2 and "holds no run" in p.stderr
    assert (other / "steps" / "mine.txt").read_text() == "keep"


@pytest.mark.parametrize("np_", [1, 2])
def test_killed_jamming_resumes_where_it_stopped(tmp_path, np_):
    """At 40,000 spheres the jamming alone takes hours: a run killed (SIGKILL) during it
    goes on from jamming.h5, the last punch step before the kill, and ends exactly where
    the uninterrupted run does (same punch decisions, same load steps)."""
    (tmp_path / "s.toml").write_text(JAM_SCENE)
    ref, out = tmp_path / "ref", tmp_path / "part"
    gran("run", tmp_path / "s.toml", "--out", ref, np_=np_, timeout=300)
    env = dict(ENV, GRAN_PETSC_KILL_JAM="9")   # the testing hook kills after punch step 9
    cmd = [GRAN, "run", str(tmp_path / "s.toml"), "--out", str(out)]
    if np_ > 1:
        cmd = ["mpirun", "-n", str(np_), *cmd]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0 and "jam    9" in p.stdout and "jammed:" not in p.stdout
    assert (out / "jamming.h5").exists() and not (out / "checkpoint.h5").exists()
    with h5py.File(out / "jamming.h5", "r") as f:
        assert f.attrs["punch_step"] == 9 and f["particles/x"].shape == (64, 3)
    r = gran("run", tmp_path / "s.toml", "--out", out, "--resume", np_=np_, timeout=300)
    log = r.stdout + r.stderr
    assert "resuming the approach after punch step 9" in log and "jam    9 " not in log
    assert "jam   10 " in log
    assert [[x[c] for c in COLS] for x in read_summary(out)] == \
        [[x[c] for c in COLS] for x in read_summary(ref)]
    assert not (out / "jamming.h5").exists()      # removed once the run completed


def test_killed_during_the_pushes_resumes_there(tmp_path):
    """The jammed state solved in full may not converge; the punch then pushes R/4 further,
    each push solved in full (at 40,000 spheres ~10 min each).  Killed during the second push,
    --resume goes on with that push, not from the last approach step.  LM held to 3
    iterations and tiny FIRE budgets (approach and polish) make every push of this 64-sphere
    bed fail, so both runs end in the same clean failure after six pushes."""
    scene = JAM_SCENE.replace("[die]", "[jamming]\npressure = 0.05\n[die]")
    (tmp_path / "s.toml").write_text(scene)
    opts = ["-gran_jam_fire_max_it", "100", "-gran_fallback_max_it", "10",
            "-gran_max_it", "3"]
    ref = gran("run", tmp_path / "s.toml", "--out", tmp_path / "ref", *opts, check=False)
    assert ref.returncode == 3 and "did not converge" in ref.stderr
    assert json.loads((tmp_path / "ref" / "run.json").read_text())["status"] == "failed"
    pushes = [ln for ln in ref.stdout.splitlines() if "one more increment" in ln]
    assert len(pushes) == 6
    first = int(pushes[0].split()[1]) + 1              # punch step of the first push
    out = tmp_path / "part"
    env = dict(ENV, GRAN_PETSC_KILL_JAM=str(first + 1))  # killed at the second push
    p = subprocess.run([GRAN, "run", str(tmp_path / "s.toml"), "--out", str(out), *opts],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    with h5py.File(out / "jamming.h5", "r") as f:
        assert f.attrs["pushes"] == 2 and f.attrs["punch_step"] == first + 1
    r = gran("run", tmp_path / "s.toml", "--out", out, "--resume", *opts, check=False)
    assert r.returncode == 3
    assert f"resuming the push 2 of punch step {first + 1}" in r.stdout
    jam = [ln for ln in r.stdout.splitlines() if ln.startswith("jam ")]
    # the same lines from the second push's polish on (push 1's line came before the kill),
    # but for the seconds each took
    def untimed(lines):
        return [re.sub(r"  [0-9.]+ s  ", "  ", ln) for ln in lines]
    assert untimed(jam) == untimed(pushes[2:])
    assert r.stderr.strip().splitlines()[-1] == ref.stderr.strip().splitlines()[-1]


def test_killed_in_the_critical_zone_resumes_in_it(tmp_path):
    """Once a critical state relaxed in full below p_jam, the approach goes on by R/4
    (the critical zone); a run killed there resumes in the zone, not creeping at the floor,
    and ends where the uninterrupted run does."""
    scene = JAM_SCENE.replace("[die]", "[jamming]\npressure = 0.05\n[die]")
    (tmp_path / "s.toml").write_text(scene)
    opts = ["-gran_jam_fire_max_it", "300"]
    ref = gran("run", tmp_path / "s.toml", "--out", tmp_path / "ref", *opts, timeout=300)
    jam = [ln for ln in ref.stdout.splitlines() if ln.startswith("jam ")]
    zone = int(next(ln for ln in jam if "(critical zone)" in ln).split()[1])
    out = tmp_path / "part"
    env = dict(ENV, GRAN_PETSC_KILL_JAM=str(zone + 1))
    p = subprocess.run([GRAN, "run", str(tmp_path / "s.toml"), "--out", str(out), *opts],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    with h5py.File(out / "jamming.h5", "r") as f:
        assert f.attrs["critical_zone"] == 1 and f.attrs["punch_step"] == zone + 1
    r = gran("run", tmp_path / "s.toml", "--out", out, "--resume", *opts, timeout=300)
    assert f"resuming the approach after punch step {zone + 1}" in r.stdout
    assert [[x[c] for c in COLS] for x in read_summary(out)] == \
        [[x[c] for c in COLS] for x in read_summary(tmp_path / "ref")]


@pytest.mark.parametrize("np_", [1, 2])
@pytest.mark.xdist_group("test_resume")   # shares the module fixture's run
def test_resume_without_the_step_files_keeps_the_displacement_origin(tmp_path, np_, ref12):
    """The checkpoint carries step 0's positions: a folder left with run.json, the scene,
    summary.csv and the checkpoint (step files deleted for disk, or remade from
    bench/paper_study.py's resume/) resumes, with the displacements still measured from step
    0, not from the resumed state."""
    (tmp_path / "s.toml").write_text(SCENE)
    ref = ref12
    if np_ > 1:
        ref = tmp_path / "ref"
        gran("run", tmp_path / "s.toml", "--out", ref, np_=np_, timeout=600)
    out = tmp_path / "part"
    cmd = [GRAN, "run", str(tmp_path / "s.toml"), "--out", str(out)]
    if np_ > 1:
        cmd = ["mpirun", "-n", str(np_), *cmd]
    p = subprocess.run(cmd, env=dict(ENV, GRAN_PETSC_FAULT=f"{np_ - 1},7"),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode != 0
    with h5py.File(out / "checkpoint.h5", "r") as f:
        assert f.attrs["step"] == 6
    for entry in out.iterdir():   # all but what README says a resume needs
        if entry.name not in ("run.json", "scene.toml", "summary.csv", "checkpoint.h5"):
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
    gran("run", tmp_path / "s.toml", "--out", out, "--resume", np_=np_, timeout=600)
    with h5py.File(ref / "steps" / "step_000000.h5", "r") as f:
        x0 = f["particles/x"][...]
    with h5py.File(out / "steps" / "step_000012.h5", "r") as f:
        x, u = f["particles/x"][...], f["particles/displacement"][...]
    assert abs(x - x0 - u).max() < 1e-12
    # and the resumed steps are the uninterrupted run's
    a, b = read_summary(ref), read_summary(out)
    assert [[r[c] for c in COLS] for r in a] == [[r[c] for c in COLS] for r in b]


def test_nonlocal_resume_repeats_the_uninterrupted_run(tmp_path):
    """The checkpoint keeps gamma_NL of the whole neighbor list (touching or not), the state
    each load step starts its fixed point from: a nonlocal run stopped after step 2 and
    resumed on 2 ranks writes the uninterrupted run's steps to the last digit (cold-started,
    as before 2026-12-17, step 3's force residual differed in the 7th digit)."""
    (tmp_path / "s.toml").write_text(bed500_scene(0.74, 4, '[model]\ncontact = "nonlocal"\n'))
    ref = tmp_path / "ref"
    gran("run", tmp_path / "s.toml", "--out", ref, np_=2, timeout=600)
    out = tmp_path / "part"
    p = subprocess.run(["mpirun", "-n", "2", GRAN, "run", tmp_path / "s.toml", "--out", out],
                       env=dict(ENV, GRAN_PETSC_FAULT="1,3"), capture_output=True, text=True,
                       timeout=600)
    assert p.returncode != 0 and "injected fault" in p.stderr
    with h5py.File(out / "checkpoint.h5", "r") as f:
        assert f.attrs["step"] == 2
        i, j, g = (f[f"gamma_nl/{k}"][...] for k in ("i", "j", "value"))
    assert len(i) > 0 and (j < 0).any() and (g != 0).all()
    # bench/paper_study.py keeps the resume files in the repository and remakes a lost
    # folder from them: that path repeats the run too
    study = _paper_study()
    remade = tmp_path / "remade"
    assert study.keep_resume(out, tmp_path / "kept")
    assert study.restore_resume(tmp_path / "kept", remade, (out / "scene.toml").read_text())
    cols = COLS + ["nl_sweeps", "gamma_nl_max"]
    a = read_summary(ref)
    assert len(a) == 5
    for folder in (out, remade):
        gran("run", tmp_path / "s.toml", "--out", folder, "--resume", np_=2, timeout=600)
        b = read_summary(folder)
        assert [[r[c] for c in cols] for r in a] == [[r[c] for c in cols] for r in b]
        with h5py.File(ref / "steps" / "step_000004.h5", "r") as f, \
                h5py.File(folder / "steps" / "step_000004.h5", "r") as h:
            for name in ("particles/x", "contacts/gamma_nl", "contacts/force"):
                assert (f[name][...] == h[name][...]).all(), (folder.name, name)


def _paper_study():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "paper_study.py"
    spec = importlib.util.spec_from_file_location("paper_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_launcher_says_when_a_rank_is_killed(tmp_path):
    """./run runs mpirun -q (a user error is one line): a rank killed by a signal (here
    SIGKILL by the testing hook, as the out-of-memory killer would) is still reported, with
    the --resume command, and the exit status is the rank's."""
    from conftest import ROOT

    scene = tmp_path / "s.toml"
    scene.write_text(JAM_SCENE)
    out = tmp_path / "out"
    p = subprocess.run([str(ROOT / "run"), str(scene), "--out", str(out)], capture_output=True,
                       text=True, timeout=300, env=dict(ENV, GRAN_PETSC_KILL_JAM="3"))
    assert p.returncode == 128 + signal.SIGKILL, p.stderr
    assert (f"run: a rank died of signal 9 (KILL); the steps completed before it are in {out} "
            f"('./run {scene} --out {out} --resume' goes on)") in p.stderr
    assert (out / "jamming.h5").exists()
