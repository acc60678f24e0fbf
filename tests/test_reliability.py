"""Faults never lose or fake results: solver failure, a failing MPI rank, signals, and an
unwritable or full disk."""

import json
import os
import signal
import subprocess
import time

import pytest
from conftest import ENV, GRAN, bed500_scene, gran, read_summary

SCENE = bed500_scene(0.70, 12)


@pytest.fixture
def scene(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(SCENE)
    return p


def test_unconverged_step_stops_cleanly(tmp_path, scene):
    """Too few iterations and no fallback: the first hard step fails after its cuts; the
    run exits 3 naming step, rho, residual and the solver's reason, and keeps what converged."""
    out = tmp_path / "o"
    p = gran("run", scene, "--out", out, "-gran_max_it", "3", "-gran_fallback", "none",
             "-gran_max_cuts", "1", check=False)
    assert p.returncode == 3, p.stderr
    msg = [ln for ln in p.stderr.splitlines() if ln.strip()][-1]
    assert msg.startswith("gran-petsc: solver failure: load step")
    assert "rho" in msg and "residual" in msg and "DIVERGED" in msg
    rows = read_summary(out)
    k = int(msg.split("load step ")[1].split()[0])
    assert [int(r["step"]) for r in rows] == list(range(k))
    assert all(float(r["residual"]) < 1e-6 for r in rows)
    assert json.loads((out / "run.json").read_text())["status"] == "failed"
    import h5py
    with h5py.File(out / "results.h5") as f:
        assert sorted(int(s) for s in f["steps"]) == list(range(k))


@pytest.mark.mpi
def test_failing_rank_ends_the_job_quickly(tmp_path, scene):
    env = dict(ENV, GRAN_PETSC_FAULT="1,2")
    t0 = time.time()
    p = subprocess.run(["mpirun", "-n", "2", GRAN, "run", scene, "--out", tmp_path / "o"],
                       capture_output=True, text=True, env=env, timeout=120)
    elapsed = time.time() - t0
    assert p.returncode != 0
    assert "injected fault" in p.stderr and "rank 1" in p.stderr
    assert elapsed < 60        # includes start-up and steps 0-1; the abort itself is prompt
    rows = read_summary(tmp_path / "o")
    assert [int(r["step"]) for r in rows] == [0, 1]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_after_last_complete_step(tmp_path, scene, sig):
    out = tmp_path / "o"
    # a shell's background job (`... &`, as a CI runner may start the suite) inherits SIGINT
    # ignored, and then the run rightly ignores it too: give the child the default back
    p = subprocess.Popen([GRAN, "run", scene, "--out", out], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # wait until a few steps are done
    t0 = time.time()
    while time.time() - t0 < 120:
        if (out / "summary.csv").exists() and len(read_summary(out)) >= 3:
            break
        time.sleep(0.1)
    p.send_signal(sig)
    time.sleep(0.05)
    p.send_signal(sig)      # a second one (Ctrl-C twice, mpirun forwarding) changes nothing
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    rows = read_summary(out)
    assert len(rows) >= 3
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    p = gran("run", scene, "--out", out, "--resume", timeout=600)
    assert len(read_summary(out)) == 13


def test_unwritable_output_directory(tmp_path, scene):
    p = gran("run", scene, "--out", "/proc/gran_petsc_cannot_write_here", check=False)
    assert p.returncode == 2
    assert "cannot write" in p.stderr and "Traceback" not in p.stderr


def test_disk_full_is_a_clear_error(tmp_path, scene):
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mnt)],
                       capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here: " + r.stderr.decode().strip())
    try:
        p = gran("run", scene, "--out", mnt / "o", check=False, timeout=600)
        assert p.returncode in (2, 4) and "Traceback" not in p.stderr.split("internal")[0]
        assert "disk full" in p.stderr or "No space" in p.stderr
        rows = read_summary(mnt / "o")
        import h5py
        with h5py.File(mnt / "o" / "results.h5") as f:
            for k in f["steps"]:
                assert f[f"steps/{k}"].attrs["complete"] == 1
        assert len(rows) >= 1
    finally:
        subprocess.run(["umount", str(mnt)])


def test_fire_converges_when_the_polish_fails(tmp_path):
    """Hertz: when the method fails again after FIRE's 1e-3 hand-back (found right after
    jamming at 5,000 spheres), FIRE goes on to the force tolerance.  Here the method is
    crippled to one iteration and no cuts are allowed, so only that last stage can converge
    the step: it must land on the equilibrium the intact method finds.  (By default FIRE
    polishes anyway; the method polishes with -gran_polish_max_it > 0.)"""
    s = tmp_path / "h.toml"
    s.write_text(bed500_scene(0.6201, 1))
    ref, fb = tmp_path / "ref", tmp_path / "fb"
    lm = ("-gran_polish_max_it", "1000")
    gran("run", s, "--out", ref, *lm)
    gran("run", s, "--out", fb, *lm, "-gran_max_it", "1", "-gran_max_cuts", "0")
    r, f = read_summary(ref), read_summary(fb)
    assert len(f) == 2 and all(float(row["residual"]) < 1e-6 for row in f)
    assert int(f[1]["newton_its"]) > int(r[1]["newton_its"])
    for key in ("p_top", "p_bottom", "p_wall"):
        assert float(f[1][key]) == pytest.approx(float(r[1][key]), rel=1e-4)
