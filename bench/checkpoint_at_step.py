"""A resumable run folder at a kept step of a finished (or running) run: its checkpoint.h5
holds that step's positions, summary.csv its rows up to that step, so `gran-petsc run SCENE
--out DEST --resume` (or bench/steps_from_checkpoint.sh DEST ...) solves the next steps from
the very state the run had (a step depends only on its start).  Hertz runs only: a nonlocal
step file does not keep the warm gamma_NL of the neighbor list the checkpoint holds.

    .venv/bin/python bench/checkpoint_at_step.py RUN_DIR STEP DEST
"""
import argparse
import csv
import shutil
import sys
from pathlib import Path

import h5py


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="the run folder (checkpoint.h5, steps/)")
    ap.add_argument("step", type=int, help="a step with a file in RUN_DIR/steps/")
    ap.add_argument("dest", type=Path, help="new folder (replaced if it exists)")
    a = ap.parse_args(argv)
    src = a.run / "steps" / f"step_{a.step:06d}.h5"
    for p in (src, a.run / "checkpoint.h5", a.run / "run.json", a.run / "summary.csv"):
        if not p.exists():
            sys.exit(f"checkpoint_at_step: no {p}")
    with h5py.File(a.run / "checkpoint.h5", "r") as f:
        if f.attrs.get("nonlocal_active"):
            sys.exit("checkpoint_at_step: a nonlocal run (its step files lack the warm gamma_NL)")
        attrs = dict(f.attrs)
        x0 = f["particles/x0"][...]
    with h5py.File(src, "r") as f:
        attrs.update({k: f.attrs[k] for k in ("step", "lam", "rho")})
        x = f["particles/x"][...]
    if a.dest.exists():
        shutil.rmtree(a.dest)
    a.dest.mkdir(parents=True)
    with h5py.File(a.dest / "checkpoint.h5", "w") as f:
        f.attrs.update(attrs)
        f["particles/x"] = x
        f["particles/x0"] = x0
    with open(a.run / "summary.csv") as fi, open(a.dest / "summary.csv", "w", newline="") as fo:
        rows = csv.reader(fi)
        w = csv.writer(fo, lineterminator="\n")
        w.writerow(next(rows))
        for r in rows:
            if r and not r[0].startswith("#") and int(r[0]) <= a.step:
                w.writerow(r)
    shutil.copy(a.run / "run.json", a.dest / "run.json")
    print(f"{a.dest}: step {a.step}, rho {attrs['rho']:.4f}")


if __name__ == "__main__":
    main()
