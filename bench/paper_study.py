#!/usr/bin/env python3
"""Issue 7.6: the paper's die-compaction study (Gonzalez & Cuitino 2016), reproducible.

    .venv/bin/python bench/paper_study.py --model hertz --nu 0.35            # 40,000 spheres
    .venv/bin/python bench/paper_study.py --model nonlocal --nu 0.45
    .venv/bin/python bench/paper_study.py --n 5000 --budget 5400             # scaled down
    .venv/bin/python bench/paper_study.py --model nonlocal --start-from n40000_hertz_nu0.35
                                                   # from that run's jammed state (step 0)
    .venv/bin/python bench/paper_study.py --model nonlocal \
        --start-from bench/results/paper_study/jammed/jammed_40000_nu0.35.h5   # a kept one
    .venv/bin/python bench/paper_study.py --model nonlocal --nu 0.45 --start-from ... \
        --report-only --hertz n40000_hertz_nu0.35_from_jammed_40000_nu0.35   # Eq. 6 the
                                                   # paper's way, K_H from that Hertz run

The paper's scene: N = 40,000 spheres of R = 0.125 mm, E = 7000 MPa, nu 0.35 or 0.45, a 10 mm
die (radius 5 mm), ballistic deposition with restructuring, jamming by the punch, then 125
load steps in equal steps of relative density to rho = 1 (Hertz; the nonlocal run stops
cleanly at the fold of the nonlocal law, which is "as far as it has solutions").  With --n
the die radius scales as N^(1/3) (same bed aspect ratio and wall fraction).  --start-from TAG
skips deposition and jamming: the bed is TAG's step 0 (positions and punch gap, written to
the work folder's jammed_bed.h5; the paper compares both models on one initial bed), and the
tag gets "_from_TAG"; --start-from BED.h5 takes a bed file that --write-jammed RUN_DIR BED.h5
wrote from a run's step 0 (results/paper_study/jammed/ keeps the states that take long to
make), and the tag gets "_from_" and the file's stem.  --label NAME appends "_NAME": a rerun
of a kept study (later code, other options) in folders of its own.

The run goes through the CLI (`mpirun -n NP gran-petsc run`), under a wall-clock --budget
(seconds; the run is stopped there, its converged steps stay); run the same command again
to go on: it resumes from the last checkpoint.  Afterwards `postprocess` writes the tables
next to the paper's numbers (physics.md) into the run's report/ folder, once with rho_c
fitted (the paper's way) and once with rho_c fixed at the measured jamming point (step 0,
`postprocess --rho-c start`; files *_rhoc_start.*); --report-only redoes just that.  This
script writes bench/results/paper_study/<tag>/: the scene, the full log, summary.csv, the
postprocess summary.md and its fit tables, and runs.csv (one row per invocation: wall time,
steps done, final rho, status), each CSV headed by the command, machine, date and commit,
and resume/: what --resume needs of the run folder (run.json, scene, summary, the checkpoint's
positions and step 0's; the folder itself, under bench/work with the step files, is not
committed).  A checkout without the run folder remakes it from resume/ and goes on after its
checkpoint; the step files before that are then missing from the run's ParaView series and
force statistics (summary.csv is whole).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

OUT = common.RESULTS / "paper_study"
WD = common.WORK / "paper_study"


def scene_toml(n, nu, model, steps, seed, every, start=None):
    rc = common.die_radius_for(n)
    if start is None:
        particles = (f'generator = "ballistic"\ncount = {n}\nradius = {common.R_PAPER!r}\n'
                     f"seed = {seed}\n")
        die = ""
    else:   # (bed file, bottom, gap) of another run's jammed state
        particles = f'file = "{start[0]}"\n'
        die = f"bottom = {start[1]!r}\nheight = {start[2]!r}\n"
    return (f"# the paper's die compaction (bench/paper_study.py), N = {n}\n"
            f"[material]\nE = 7000.0\nnu = {nu!r}\n\n"
            f"[particles]\n{particles}\n"
            f"[die]\nradius = {rc!r}\n{die}final_density = 1.0\n\n"
            f"[load]\nsteps = {steps}\n\n"
            f'[model]\ncontact = "{model}"\n\n'
            f"[output]\nevery = {every}\n")


def jammed_bed(res, dest, n, what):
    """Write step 0 (the jammed state) of results file res as a bed file: (name, bottom, gap)."""
    import h5py
    import numpy as np

    from gran_petsc.bed import Bed, write_bed

    if not res.exists():
        raise SystemExit(f"{what}: no {res}")
    with h5py.File(res, "r") as f:
        if "0" not in f["steps"]:
            raise SystemExit(f"{what}: {res} has no step 0")
        s0 = f["steps/0"]
        x, r = s0["particles/x"][...], f["particles/radius"][...]
        species = f["particles/species"][...]
        names = [str(n) for n in f["walls"].attrs["names"]]
        bottom = float(f["die"].attrs["bottom"])
        gap = float(s0["walls/point"][names.index("top"), 2]) - bottom
        rho = float(s0.attrs["rho"])
    if n is not None and len(r) != n:
        raise SystemExit(f"{what}: its bed has {len(r)} spheres, not --n {n}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    write_bed(Bed(x=x, r=r, species=np.asarray(species, dtype=int)), dest,
              {"die_bottom": bottom, "die_height": gap, "jammed": 1, "rho": rho,
               "source": str(res)})
    return dest.name, bottom, gap


def _start_bed(src, dest, n):
    """The --start-from bed in dest: src is a run TAG (its step 0) or a bed file that
    jammed_bed wrote (e.g. a committed jammed state)."""
    import h5py

    path = Path(src)
    if path.suffix == ".h5":
        if not path.is_file():
            raise SystemExit(f"--start-from {src}: no such file")
        with h5py.File(path, "r") as f:
            if "bed" not in f or "die_height" not in f["bed"].attrs:
                raise SystemExit(f"--start-from {src}: not a jammed bed (bench/paper_study.py "
                                 "--write-jammed writes one)")
            if n is not None and len(f["bed/r"]) != n:
                raise SystemExit(f"--start-from {src}: its bed has {len(f['bed/r'])} spheres, "
                                 f"not --n {n}")
            die = _die_attrs(f)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, dest)
        return (dest.name, *die)
    return jammed_bed(WD / src / "run" / "results.h5", dest, n, f"--start-from {src}")


def _bed_die(bed):
    """(bottom, gap) of a bed file written by jammed_bed."""
    import h5py
    with h5py.File(bed, "r") as f:
        return _die_attrs(f)


def _die_attrs(f):
    return float(f["bed"].attrs["die_bottom"]), float(f["bed"].attrs["die_height"])


# what gran-petsc --resume reads of a run folder; kept under results/ because the folder (in
# bench/work, with every 5th step file: 124 MB at step 22 at 40,000) is not committed, is lost
# with a checkout, and a 40,000-sphere run takes more hours than one session has
RESUME_FILES = ("run.json", "scene.toml", "summary.csv")


def keep_resume(run_dir, keep):
    """Copy run_dir's resume files to keep (replaced whole, so never half old, half new):
    the checkpoint's attributes, positions and gamma_NL (compressed, lossless: --resume then
    repeats the uninterrupted run), without the contact arrays that code before 2026-12-17
    wrote and --resume never read (40,000 spheres, step 22: 1.9 MB kept of 5.0), and with
    step 0's positions from the step file where code before 2026-12-16 wrote it without
    them."""
    import h5py

    ckpt, step0 = run_dir / "checkpoint.h5", run_dir / "steps" / "step_000000.h5"
    if not ckpt.exists():
        return False
    tmp = keep.with_name(keep.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in RESUME_FILES:
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, tmp / name)
    with h5py.File(ckpt, "r") as f, h5py.File(tmp / "checkpoint.h5", "w") as g:
        g.attrs.update(f.attrs)
        g["particles/x"] = f["particles/x"][...]
        if "particles/x0" in f:
            g["particles/x0"] = f["particles/x0"][...]
        elif step0.exists():
            with h5py.File(step0, "r") as s0:
                g["particles/x0"] = s0["particles/x"][...]
        for name in ("gamma_nl/i", "gamma_nl/j", "gamma_nl/value"):
            if name in f:
                g.create_dataset(name, data=f[name][...], compression="gzip", shuffle=True)
    shutil.rmtree(keep, ignore_errors=True)
    tmp.rename(keep)
    return True


def restore_resume(keep, run_dir, text):
    """A run folder lost with its checkout: remake it from the kept files, if they are of
    this scene (text); --resume then goes on after the kept checkpoint's step."""
    if (run_dir / "summary.csv").exists() or not (keep / "checkpoint.h5").exists():
        return False
    if (keep / "scene.toml").read_text() != text:
        return False
    shutil.rmtree(run_dir, ignore_errors=True)
    shutil.copytree(keep, run_dir)
    return True


def main(argv=None):
    petsc, argv = common.split_petsc_argv(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="Other -options go to PETSc / gran-petsc.")
    ap.add_argument("--n", type=int, default=40000, help="particles (default 40000)")
    ap.add_argument("--nu", type=float, default=0.35)
    ap.add_argument("--model", choices=("hertz", "nonlocal", "auto"), default="hertz")
    ap.add_argument("--steps", type=int, default=125)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--every", type=int, default=5,
                    help="write particles/contacts every k-th step (default 5)")
    ap.add_argument("--np", type=int, default=2, dest="np_")
    ap.add_argument("--budget", type=float, default=3600.0,
                    help="wall-clock seconds for this invocation (default 3600)")
    ap.add_argument("--start-from", metavar="TAG",
                    help="start from step 0 (the jammed state: positions and punch gap) of "
                         "the run TAG (e.g. n40000_hertz_nu0.35) instead of depositing and "
                         "jamming a bed; the same load steps follow; or a bed file that "
                         "--write-jammed wrote (the tag then ends _from_ its stem)")
    ap.add_argument("--write-jammed", nargs=2, metavar=("RUN_DIR", "BED_H5"),
                    help="do not run: write step 0 of the run in RUN_DIR (e.g. a "
                         "bench/jam_only.sh output) as a jammed bed file for --start-from")
    ap.add_argument("--hertz", metavar="TAG",
                    help="with --model nonlocal or auto: postprocess next to the Hertz run TAG "
                         "(e.g. n40000_hertz_nu0.35_from_jammed_40000_nu0.35), whose K_H, beta_H "
                         "Eq. 6 then takes, scaled by E/(1 - nu^2) for another nu (the paper's "
                         "way; without it, Eq. 7's); its run folder, or else its committed "
                         "bench/results/paper_study/TAG (summary and scene)")
    ap.add_argument("--label", metavar="NAME",
                    help="append _NAME to the tag: a rerun of a study beside the kept one "
                         "(e.g. with later code or other options), in folders of its own")
    ap.add_argument("--fresh", action="store_true", help="discard an earlier run of this tag")
    ap.add_argument("--report-only", action="store_true",
                    help="do not run: only postprocess the run as it stands")
    args = ap.parse_args(argv)

    tag = f"n{args.n}_{args.model}_nu{args.nu:g}"
    if args.write_jammed:   # a jammed state to keep (and commit): the run's step 0
        src, dest = map(Path, args.write_jammed)
        jammed_bed(src / "results.h5", dest, None, "--write-jammed")
        print(f"paper_study: wrote {dest} (step 0 of {src})")
        return 0
    if args.start_from:
        src = args.start_from
        tag += f"_from_{Path(src).stem if src.endswith('.h5') else src}"
    if args.label:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", args.label):
            ap.error(f"--label {args.label!r}: letters, digits, '_', '.', '-' only")
        tag += f"_{args.label}"
    wd, out = WD / tag, OUT / tag
    run_dir = wd / "run"
    hertz = None
    if args.hertz:   # checked before any work
        if args.model == "hertz":
            ap.error("--hertz: only with --model nonlocal or auto")
        hertz, why = hertz_reference(args.hertz)
        if why:
            ap.error(f"--hertz {args.hertz}: {why}")
    if args.report_only:
        if not common.read_summary(run_dir):
            ap.error(f"--report-only: no run of {tag} in {run_dir}")
        report(run_dir, wd, out, dict(os.environ, **common.MPI_ENV), hertz)
        return 0
    if args.fresh and wd.exists():
        shutil.rmtree(wd)
    start = None
    if args.start_from:   # before any folder is made: a wrong TAG leaves nothing behind
        bed = wd / "jammed_bed.h5"
        start = ((bed.name, *_bed_die(bed)) if bed.exists()
                 else _start_bed(args.start_from, bed, args.n))
    wd.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    scene = wd / "scene.toml"
    text = scene_toml(args.n, args.nu, args.model, args.steps, args.seed, args.every, start)
    keep = out / "resume"
    if restore_resume(keep, run_dir, text):
        scene.write_text(text)
        print(f"paper_study: {run_dir} remade from {keep} (the step files before it are not "
              "kept)")
    resume = (run_dir / "summary.csv").exists() and scene.exists() and scene.read_text() == text
    scene.write_text(text)
    (out / "scene.toml").write_text(text)

    cmd = [common.CLI, "run", str(scene), "--out", str(run_dir),
           "--resume" if resume else "--overwrite", *petsc]
    if args.np_ > 1:
        cmd = ["mpirun", "-n", str(args.np_), *cmd]
    cmd = ["timeout", "-k", "30", str(int(args.budget)), *cmd]
    # the invocation writes its own log under bench/work and appends it to the committed
    # run.log when it ends: a git operation that rewrites run.log meanwhile (stash, checkout)
    # would leave the run writing into the old, unlinked file
    live, log = wd / "invocation.log", out / "run.log"
    env = dict(os.environ, **common.MPI_ENV)
    l0, t0 = common.load1(), time.perf_counter()
    try:
        with open(live, "w") as fh:
            fh.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')}  {shlex.join(cmd)}\n")
            fh.flush()
            p = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env,
                               cwd=str(common.ROOT))
    finally:
        with open(log, "a") as dst:
            dst.write(live.read_text())
    wall = time.perf_counter() - t0
    rows = common.read_summary(run_dir)
    keep_resume(run_dir, keep)
    if (run_dir / "summary.csv").exists():
        shutil.copy(run_dir / "summary.csv", out / "summary.csv")
    status = {0: "finished", 124: "budget reached (resume with the same command)",
              3: "solver stopped (see run.log)",
              130: "interrupted (resume with the same command)"}.get(
        p.returncode, f"killed by signal {-p.returncode}" if p.returncode < 0
        else f"exit {p.returncode}")
    if p.returncode == 1 and ("gran-petsc: interrupted" in _tail(live)
                              or _run_status(run_dir) == "interrupted"):
        # mpirun's own code is 1; its output can end before the ranks' last line
        # (2026-12-18: SIGTERM after step 54, run.json "interrupted", no line in the log)
        status = "interrupted (resume with the same command)"
    last = rows[-1] if rows else {}
    row = {"tag": tag, "n": args.n, "model": args.model, "nu": args.nu, "np": args.np_,
           "resumed": int(resume), "rc": p.returncode, "status": status,
           "wall_s": round(wall, 1), "steps_done": int(last.get("step", -1)) if rows else -1,
           "rho_last": last.get("rho", float("nan")),
           "seconds_in_steps": round(sum(r["seconds"] for r in rows), 1),
           "load1_before": l0, "load1_after": common.load1()}
    prev = common.read_csv_rows(out / "runs.csv") if (out / "runs.csv").exists() else []
    common.write_csv(out / "runs.csv", prev + [row], command=shlex.join(sys.argv))
    print(f"{tag}: {status}; {row['steps_done']} of {args.steps} steps, rho "
          f"{row['rho_last']}, {wall:.0f} s")
    if rows:
        report(run_dir, wd, out, env, hertz)
    return 0


def _tail(path, nbytes=4096):
    with open(path, "rb") as fh:
        fh.seek(max(0, fh.seek(0, 2) - nbytes))
        return fh.read().decode(errors="replace")


def _run_status(run_dir):
    """run.json's status ("complete", "interrupted", "failed", ...), or "" without one."""
    from gran_petsc.errors import UserError
    from gran_petsc.output import read_run_meta
    try:
        return str(read_run_meta(run_dir).get("status", ""))
    except UserError:
        return ""


def hertz_reference(tag):
    """The folder --hertz TAG postprocesses next to, and why it cannot (None if it can): the
    run folder under bench/work, or else the committed bench/results/paper_study/TAG
    (summary.csv and scene.toml, so a fresh checkout has it).  From the latter Eq. 6's K_H,
    beta_H are the same with rho_c at jamming (*_rhoc_start); with rho_c fitted, Eq. 3 fits
    it to the summary's Z rows instead of the step files' (bench/README.md)."""
    from gran_petsc.postprocess.reader import PostprocessError, open_run
    for folder in (WD / tag / "run", OUT / tag):
        if (folder / "summary.csv").exists():
            try:
                model = open_run(folder).model
            except PostprocessError as e:
                return folder, str(e)
            if model != "hertz":
                return folder, f"that run's model is {model}, not hertz"
            if folder == OUT / tag:
                print(f"paper_study: --hertz {tag}: no run folder, so its committed {folder} "
                      "(summary and scene)")
            return folder, None
    return None, f"no Hertz run in {WD / tag / 'run'} or {OUT / tag}"


def report(run_dir, wd, out, env, hertz=None):
    """postprocess twice: rho_c fitted (the paper's way) -> summary.md, fit_*.csv; and
    rho_c fixed at the measured jamming point (step 0) -> *_rhoc_start.*.  With the run
    folder of a Hertz run (--hertz), a nonlocal run is postprocessed next to it: its Eq. 6
    takes that run's K_H, beta_H (the paper's way; scaled by E/(1 - nu^2) for another nu)."""
    logs = []
    dirs = [str(hertz), str(run_dir)] if hertz else [str(run_dir)]
    for variant, extra, suffix in (("report", [], ""),
                                   ("report_rhoc_start", ["--rho-c", "start"], "_rhoc_start")):
        cmd = [common.PY, "-m", "gran_petsc.postprocess", *dirs, "--out",
               str(wd / variant), *extra]
        pp = subprocess.run(cmd, capture_output=True, text=True,
                            env=dict(env, MPLBACKEND="Agg"), cwd=str(common.ROOT))
        logs.append(f"$ {shlex.join(cmd)}\n{pp.stdout}{pp.stderr}")
        for f in ("summary.md", "fit_coordination.csv", "fit_pressure.csv", "fit_forces.csv",
                  "paper_curves.csv"):
            if (wd / variant / f).exists():
                stem, ext = f.rsplit(".", 1)
                shutil.copy(wd / variant / f, out / f"{stem}{suffix}.{ext}")
    (out / "postprocess.log").write_text("\n".join(logs))


if __name__ == "__main__":
    sys.exit(main())
