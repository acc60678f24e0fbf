"""Shared test helpers: PETSc init, small systems built in-process, mpirun launcher.

A test that uses a module-scoped fixture (one expensive run shared by several tests) carries
@pytest.mark.xdist_group(<its module>): `./run tests` runs pytest-xdist with --dist
loadgroup, which then keeps the group on one worker, so the run is made once."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import petsc4py

petsc4py.init([sys.argv[0]])

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
GRAN = str(VENV_BIN / "gran-petsc")
# The variables of an MPI job this process is in (petsc4py.init above made it an MPI
# singleton; the pytest-xdist workers inherit the controller's): an mpirun that sees them
# exits 1 without a word.
_JOB = ("PMIX_", "OMPI_MCA_ess", "OMPI_MCA_pmix", "OMPI_MCA_orte_", "OMPI_COMMAND",
        "OMPI_APP_CTX_")
ENV = dict({k: v for k, v in os.environ.items() if not k.startswith(_JOB)},
           OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1",
           OPENBLAS_NUM_THREADS="1",
           # 3 ranks on 2 cores (invariance tests): do not busy-poll while waiting
           OMPI_MCA_mpi_yield_when_idle="1")


DATA = ROOT / "tests" / "data"
BED500 = DATA / "bed_jammed_500.csv"
# the committed beds' dies (radius, bottom, height; rho where known), by file stem
BEDS = tomllib.loads((DATA / "beds.toml").read_text())

# a generated 64-sphere bed jammed by the punch (14 punch steps, ~2 s)
JAM_SCENE = """
[material]
E = 1000.0
nu = 0.2
[particles]
generator = "ballistic"
count = 64
radius = 0.1
seed = 659924
[die]
radius = 0.3462
final_density = 0.8126
[load]
steps = 5
"""


def die_scene(bed, radius, bottom, height, final_density, steps, tail=""):
    """A bed file of E 7 GPa, nu 0.35 spheres in a die, compacted to final_density in
    `steps` load steps; `tail` adds sections such as [model] or [solver]."""
    return f"""
[material]
E = 7000.0
nu = 0.35
[particles]
file = "{bed}"
max_overlap = 0.5
[die]
radius = {radius!r}
bottom = {bottom!r}
height = {height!r}
final_density = {final_density!r}
[load]
steps = {steps}
""" + tail


def bed_scene(name, final_density, steps, tail=""):
    """The committed bed tests/data/<name>.csv in its die (tests/data/beds.toml; see
    die_scene)."""
    d = BEDS[name]
    return die_scene(DATA / f"{name}.csv", d["radius"], d["bottom"], d["height"],
                     final_density, steps, tail)


def bed500_scene(final_density, steps, tail=""):
    """The committed jammed 500-sphere bed in its die (see die_scene)."""
    return bed_scene("bed_jammed_500", final_density, steps, tail)


def gran(*args, np_=1, timeout=300, check=True, cwd=None):
    """Run the gran-petsc CLI (under mpirun -n np_ when np_ > 1)."""
    cmd = ([GRAN] if np_ == 1 else ["mpirun", "-n", str(np_), GRAN]) + [str(a) for a in args]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV, cwd=cwd)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def write_bed(path, x, r, species=None):
    with open(path, "w") as f:
        f.write("x,y,z,r" + (",species" if species is not None else "") + "\n")
        for k in range(len(r)):
            row = [*x[k], r[k]] + ([int(species[k])] if species is not None else [])
            f.write(",".join(repr(float(v)) if i < 4 else str(v) for i, v in enumerate(row))
                    + "\n")


@pytest.fixture
def tmp(tmp_path):
    return tmp_path


def run_scene(tmp, scene, x=None, r=None, species=None, np_=1, extra=(), out="out",
              check=True, timeout=300):
    """Write bed.csv + scene.toml into tmp, run gran-petsc; return (out dir, process)."""
    tmp = Path(tmp)
    if x is not None:
        write_bed(tmp / "bed.csv", np.asarray(x, float), np.asarray(r, float), species)
    (tmp / "scene.toml").write_text(scene)
    p = gran("run", tmp / "scene.toml", "--out", tmp / out, "--overwrite", *extra, np_=np_,
             check=check, timeout=timeout)
    return tmp / out, p


def read_step(out, k):
    import h5py

    with h5py.File(Path(out) / "results.h5", "r") as f:
        g = f[f"steps/{k}"]
        return {name: g[name][...] for name in
                ("particles/x", "walls/force", "contacts/i", "contacts/j", "contacts/force",
                 "contacts/overlap", "contacts/radius")}


def read_summary(out):
    import csv

    with open(Path(out) / "summary.csv") as fh:
        return list(csv.DictReader(fh))


def planes_box(lo, hi, moving=None):
    """[[walls]] TOML for an axis-aligned box; moving = (index, displacement)."""
    out = []
    k = 0
    for ax in range(3):
        for side, val in ((1, lo[ax]), (-1, hi[ax])):
            p = [0.0, 0.0, 0.0]
            p[ax] = val
            n = [0.0, 0.0, 0.0]
            n[ax] = float(side)
            disp = ""
            if moving and moving[0] == k:
                disp = f"\ndisplacement = {list(moving[1])}"
            out.append(f"[[walls]]\ntype = \"plane\"\nname = \"w{k}\"\npoint = {p}\n"
                       f"normal = {n}{disp}\n")
            k += 1
    return "\n".join(out)


