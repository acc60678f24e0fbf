"""Shared helpers of the gran-petsc benchmark suite (bench/*.py).

* provenance header lines for every CSV (command, machine, date, git commit, load average),
* beds: ballistic deposition (cached in bench/work/beds/) and affine compression,
* scene files and CLI runs (under `timeout`, with MPI environment), summary/HDF5 readers.

Nothing here edits the package; the CLI and the public API are used as a user would.
"""

from __future__ import annotations

import csv
import json
import datetime as _dt
import math
import os
import platform
import shlex
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]          # /work/main
BENCH = ROOT / "bench"
WORK = BENCH / "work"
RESULTS = BENCH / "results"
PY = str(ROOT / ".venv" / "bin" / "python")
CLI = str(ROOT / ".venv" / "bin" / "gran-petsc")
DATA = ROOT / "tests" / "data"
# the committed beds' dies (radius, bottom, height; rho where known), by file stem
BEDS = tomllib.loads((DATA / "beds.toml").read_text())
BED500 = DATA / "bed_jammed_500.csv"
BED500_HEIGHT = BEDS["bed_jammed_500"]["height"]
BED500_RADIUS = BEDS["bed_jammed_500"]["radius"]
R_PAPER = 0.125          # mm
DIE_RADIUS_40K = 5.0     # mm: the paper's 40,000 spheres in a 10 mm die

MPI_ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
           "OMPI_MCA_rmaps_base_oversubscribe": "1", "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# provenance --------------------------------------------------------------------------------
def split_petsc_argv(argv):
    """PETSc options (single dash, with their value) apart from ours (double dash)."""
    petsc_argv, mine, i = [], [], 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("-") and not a.startswith("--"):
            petsc_argv.append(a)
            if i + 1 < len(argv) and not argv[i + 1].startswith("-"):
                petsc_argv.append(argv[i + 1])
                i += 1
        else:
            mine.append(a)
        i += 1
    return petsc_argv, mine


def load1() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def git_commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except Exception:   # noqa: BLE001
        return "unknown"


def mem_total_gib() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal"):
            return int(line.split()[1]) / 2**20
    return float("nan")


def provenance(command: str | None = None, extra: dict | None = None) -> list[str]:
    """Comment lines ('# key: value') for the top of a CSV."""
    cmd = command or " ".join(shlex.quote(a) for a in [sys.executable] + sys.argv)
    lines = [f"command: {cmd}",
             f"machine: nproc={os.cpu_count()}, cpu={cpu_model()}, "
             f"mem={mem_total_gib():.1f} GiB, host={platform.node()}",
             f"date: {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}",
             f"git_commit: {git_commit()} (working tree may contain uncommitted edits by others)",
             f"load_average_1min_at_write: {load1():.2f}",
             "note: the 2-core machine was shared with other work; timings are noisy"]
    for k, v in (extra or {}).items():
        lines.append(f"{k}: {v}")
    return ["# " + ln for ln in lines]


def write_csv(path, rows: list[dict], command: str | None = None, extra: dict | None = None,
              columns: list[str] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if columns is None:
        columns = []
        for r in rows:
            for k in r:
                if k not in columns:
                    columns.append(k)
    with open(path, "w", newline="") as f:
        for ln in provenance(command, extra):
            f.write(ln + "\n")
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in columns})
    return path


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v) if abs(v) < 1e-3 or abs(v) > 1e6 else f"{v:.6g}"
    return v


def read_csv_rows(path) -> list[dict]:
    with open(path) as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    return list(csv.DictReader(lines))


# beds --------------------------------------------------------------------------------------
def die_radius_for(n: int) -> float:
    """Die radius that the paper's 40,000 spheres of R = 0.125 fill at 10 mm, scaled N^(1/3)."""
    return DIE_RADIUS_40K * (n / 40000.0) ** (1.0 / 3.0)


def deposited_bed(n: int, seed: int = 1, radius: float = R_PAPER, verbose=True):
    """(x [n,3], r [n], die_radius): ballistic deposition, cached in bench/work/beds/."""
    rc = die_radius_for(n)
    cache = WORK / "beds" / f"deposit_n{n}_s{seed}.npz"
    if cache.exists():
        d = np.load(cache)
        return d["x"], d["r"], float(d["die_radius"])
    from gran_petsc.deposition import ballistic_deposition

    r = np.full(n, radius)
    t0 = time.perf_counter()
    x = ballistic_deposition(r, rc, floor_z=0.0, rng=seed)
    dt = time.perf_counter() - t0
    if verbose:
        print(f"[bench] deposited {n} spheres in a die of radius {rc:.4f} mm in {dt:.1f} s "
              f"(load {load1():.2f})", flush=True)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, x=x, r=r, die_radius=rc, seconds=dt)
    return x, r, rc


def compress(x, r, die_radius, rho, mode="uniaxial", bottom=0.0):
    """Affine compression of a deposited bed to relative density rho (not an equilibrium).

    uniaxial: z scaled about the floor, the die unchanged (what the punch does);
    isotropic: all coordinates scaled about the die axis at the floor, die radius and gap
    scaled with them (more uniform overlaps; used for high rho).
    Returns (x, die_radius, height)."""
    vs = float(np.sum(4.0 / 3.0 * np.pi * r ** 3))
    top = float((x[:, 2] + r).max()) - bottom
    rho0 = vs / (np.pi * die_radius ** 2 * top)
    x = np.array(x, float)
    if mode == "uniaxial":
        h = vs / (np.pi * die_radius ** 2 * rho)
        x[:, 2] = bottom + (x[:, 2] - bottom) * (h / top)
        return x, die_radius, h
    s = (rho0 / rho) ** (1.0 / 3.0)
    x[:, :2] *= s
    x[:, 2] = bottom + (x[:, 2] - bottom) * s
    return x, die_radius * s, top * s


def write_bed_csv(path, x, r):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("x,y,z,r\n")
        for (a, b, c), rr in zip(x, r):
            f.write(f"{a!r},{b!r},{c!r},{rr!r}\n")
    return path


def read_bed_csv(path):
    d = np.loadtxt(path, delimiter=",", skiprows=1, comments="#")
    return d[:, :3], d[:, 3]


def _written_steps(f):
    return sorted(int(k) for k in f["steps"].keys())


def state_from_run(out_dir, step: int | None = None):
    """Positions (bed order), radii and rho of a written step (default last) of a CLI run,
    read through results.h5 (its /steps/<k> external links)."""
    import h5py

    with h5py.File(Path(out_dir) / "results.h5", "r") as f:
        r = f["particles/radius"][()]
        step = _written_steps(f)[-1] if step is None else step
        g = f["steps"][str(step)]
        x = g["particles/x"][()]
        rho = float(g.attrs["rho"])
    return x, r, rho


def last_fbar(out_dir, step=None, pp_only=True):
    """f-bar of the force-carrying contacts at a step (default: the last written)."""
    import h5py

    with h5py.File(Path(out_dir) / "results.h5", "r") as f:
        step = _written_steps(f)[-1] if step is None else step
        g = f["steps"][str(step)]
        fb = g["contacts/fbar"][()]
        j = g["contacts/j"][()]
    return fb[j >= 0] if pp_only else fb


# scenes and CLI runs ---------------------------------------------------------------------
def scene_text(bed_file, die_radius, height, final_density, steps, E=7000.0, nu=0.35,
               contact="hertz", nonlocal_tol=None, max_overlap=0.5, bottom=0.0,
               output_every=1, contacts=True, auto_threshold=None):
    model = f'contact = "{contact}"\n'
    if nonlocal_tol is not None:
        model += f"nonlocal_tol = {nonlocal_tol!r}\n"
    if auto_threshold is not None:
        model += f"auto_threshold = {auto_threshold!r}\n"
    return (f"[material]\nE = {E!r}\nnu = {nu!r}\n\n"
            f'[particles]\nfile = "{Path(bed_file).resolve()}"\nmax_overlap = {max_overlap!r}\n\n'
            f"[die]\nradius = {die_radius!r}\nbottom = {bottom!r}\nheight = {height!r}\n"
            f"final_density = {final_density!r}\n\n[load]\nsteps = {int(steps)}\n\n"
            f"[model]\n{model}\n[output]\nevery = {int(output_every)}\n"
            f"contacts = {'true' if contacts else 'false'}\n")


def write_scene(path, **kw):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(scene_text(**kw))
    return path


def run_cli(scene, out, petsc=(), np_=1, timeout=600, log=None, extra_env=None):
    """Run `gran-petsc run SCENE --out OUT --overwrite [petsc]` under timeout (and mpirun).

    Returns a dict: rc, wall (s), load1 before/after, stdout tail, log path."""
    cmd = [CLI, "run", str(scene), "--out", str(out), "--overwrite", *map(str, petsc)]
    if np_ > 1:
        cmd = ["mpirun", "-n", str(np_), *cmd]
    cmd = ["timeout", "-k", "10", str(int(timeout)), *cmd]
    env = dict(os.environ, **MPI_ENV, **(extra_env or {}))
    l0 = load1()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT))
    wall = time.perf_counter() - t0
    text = p.stdout + p.stderr
    if log is not None:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        Path(log).write_text(" ".join(shlex.quote(c) for c in cmd) + "\n" + text)
    return {"rc": p.returncode, "wall": wall, "load1_before": l0, "load1_after": load1(),
            "out": text, "cmd": " ".join(shlex.quote(c) for c in cmd)}


def read_summary(out_dir) -> list[dict]:
    p = Path(out_dir) / "summary.csv"
    if not p.exists():
        return []
    rows = read_csv_rows(p)
    for r in rows:
        for k, v in list(r.items()):
            try:
                r[k] = float(v) if v not in ("", None) else float("nan")
            except ValueError:
                pass
    return rows


STALL = ("MAX_IT", "MAXITS", "LM_LAMBDA", "TR_DELTA", "TR_REDUCTION", "LINE_SEARCH",
         "LS_FAILURE", "LOCAL_MIN", "STEPTOL", "FUNCTION_COUNT", "INNER")
DIVERGE = ("NAN", "DTOL", "LINEAR_SOLVE", "fold", "NONLOCAL", "JACOBIAN_DOMAIN", "INF")


def solver_reason(text: str) -> str:
    """The solver's reason from a 'solver failure' message (last DIVERGED_* / fold)."""
    import re

    m = re.findall(r"(DIVERGED_\w+|past the fold|CONVERGED_\w+)", text)
    return m[-1] if m else ""


def classify(res: dict) -> str:
    """converged / diverged / stalled / timeout / error from a run_cli result.

    stalled: no progress (max iterations, LM damping blow-up, trust region collapse, line
    search failure); diverged: NaN / fold of the nonlocal law / linear solver failure."""
    if res["rc"] == 0:
        return "converged"
    if res["rc"] in (124, 137):
        return "timeout"
    if res["rc"] == 3:
        reason = solver_reason(res["out"])
        if any(k in reason for k in DIVERGE):
            return "diverged"
        return "stalled"
    return "error"


def failure_reason(text: str) -> str:
    for ln in text.splitlines()[::-1]:
        if "did not converge" in ln or "error" in ln.lower() or "fold" in ln:
            return ln.strip()[:300]
    return text.strip().splitlines()[-1][:300] if text.strip() else ""


# the committed 500 bed and compressed states of it ---------------------------------------
def height_for(r, die_radius, rho):
    vs = float(np.sum(4.0 / 3.0 * np.pi * np.asarray(r) ** 3))
    return vs / (np.pi * die_radius ** 2 * rho)


def rho_of(r, die_radius, height):
    vs = float(np.sum(4.0 / 3.0 * np.pi * np.asarray(r) ** 3))
    return vs / (np.pi * die_radius ** 2 * height)


def path500(final=0.90, steps=28, nu=0.35, contact="hertz", np_=1, timeout=900, tag="",
            petsc=()):
    """A compaction of the committed 500 bed from its jammed state (rho 0.62) to `final`,
    every step written; cached in bench/work/states500/.  Returns (run dir, summary rows)."""
    name = f"path_{contact}_nu{nu}_to{final}_s{steps}{tag}"
    wd = WORK / "states500" / name
    out = wd / "run"
    if (wd / "done").exists():
        return out, read_summary(out)
    sc = write_scene(wd / "scene.toml", bed_file=BED500, die_radius=BED500_RADIUS,
                     height=BED500_HEIGHT, final_density=final, steps=steps, nu=nu,
                     contact=contact, contacts=True)
    res = run_cli(sc, out, petsc=petsc, np_=np_, timeout=timeout, log=wd / "run.log")
    (wd / "done").write_text(json.dumps({"rc": res["rc"], "wall": res["wall"],
                                         "load1": res["load1_after"], "cmd": res["cmd"]}))
    return out, read_summary(out)


def state500(rho, **kw):
    """Bed CSV + height of the written step of path500 closest to rho (an equilibrium)."""
    out, rows = path500(**kw)
    if not rows:
        raise RuntimeError(f"path500 {kw} produced no steps")
    return written_state(out, rho, BED500_RADIUS)


def written_state(out, rho, die_radius):
    """Bed CSV (beside the run dir) + height + rho of the written step of a CLI run whose rho
    is closest to `rho`: a converged equilibrium to start a window from."""
    import h5py

    with h5py.File(Path(out) / "results.h5", "r") as f:
        k = min(_written_steps(f), key=lambda s: abs(float(f["steps"][str(s)].attrs["rho"]) - rho))
    x, r, rho_k = state_from_run(out, k)
    bed = Path(out).parent / f"state_step{k}.csv"
    if not bed.exists():
        write_bed_csv(bed, x, r)
    return bed, height_for(r, die_radius, rho_k), rho_k


def call_ms(fn, repeat, best=False):
    """Milliseconds per call of fn after one warm-up call: the mean of repeat calls, or with
    best=True the fastest of them."""
    import time

    fn()
    times = []
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
        now = time.perf_counter()
        times.append(now - t)
        t = now
    return 1e3 * (min(times) if best else sum(times) / repeat)


def add_state_arguments(ap):
    """--run (a paper-study tag directory), --load (a kept state) and --rho: the state
    system_from_arguments builds, as bench/jamming_diag.py's."""
    ap.add_argument("--run", type=Path, required=True, help="paper-study tag directory")
    ap.add_argument("--load", type=Path, required=True)
    ap.add_argument("--rho", type=float, required=True)


def system_from_arguments(args, comm):
    """system_at_rho for add_state_arguments' --run, --load, --rho."""
    return system_at_rho(args.run / "scene.toml", args.load, args.rho, comm)


def system_at_rho(scene_path, src, rho, comm):
    """(die, system): a paper-study scene's bed at the positions of src compressed
    affinely in z to rho, as a load step's predictor does.  src: a jamming_diag --save file
    or a jamming.h5 (x, attrs height), a jammed bed (bed/x at its die_height), or a run's
    checkpoint.h5 (particles/x at its attrs rho; its die_height is the path's start, the
    jammed height, not the step's: compressing from it, before 2026-12-15 07:15,
    overcompressed the bed).  Call after petsc4py.init."""
    import h5py

    from gran_petsc import options as gopt
    from gran_petsc.app import load_bed, make_die, make_system, make_walls, scene_from_arg
    from gran_petsc.walls import Die

    scene = scene_from_arg(str(scene_path))
    gopt.apply_scene(scene.solver)
    gopt.apply_builtin()
    bed = load_bed(scene, comm)
    die = make_die(scene, bed)
    with h5py.File(src, "r") as f:
        if "height" in f.attrs:
            h0 = float(f.attrs["height"])
        elif "bed" in f:   # a jammed bed (paper_study.py --write-jammed)
            h0 = float(f["bed"].attrs["die_height"])
        else:
            h0 = die.height_for(bed.solid_volume(), float(f.attrs["rho"]))
        x = f["x"][...] if "x" in f else f["bed/x"][...] if "bed" in f else f["particles/x"][...]
    h = die.height_for(bed.solid_volume(), rho)
    x[:, 2] = die.bottom + (x[:, 2] - die.bottom) * (h / h0)
    die = Die(die.radius, die.center, die.bottom, h)
    walls, _, _ = make_walls(scene, die)
    system = make_system(scene, bed, walls, comm)
    system.X.setArray(x[system.part.owned_gid].ravel())
    system.rebuild()
    return die, system
