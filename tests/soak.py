"""Soak test: random small scenes, each must converge with force balance verified or fail
cleanly (exit 2/3, one message line, no traceback, earlier steps intact).

    .venv/bin/python tests/soak.py --runs 200 --seed 1 [--out bench/results/soak]

Not part of the default test run (tests/test_soak_short.py runs 3 of them).
"""

import argparse
import csv
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

HERE = Path(__file__).resolve().parent
GRAN = str(Path(sys.executable).parent / "gran-petsc")
ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1",
           # 3 ranks on 2 cores: do not busy-poll while waiting
           OMPI_MCA_mpi_yield_when_idle="1")


def random_scene(rng: random.Random):
    n = rng.randint(20, 120)
    radius = 0.1
    die = radius * rng.uniform(3.0, 5.0)
    dist = rng.choice(["mono", "mono", "uniform", "lognormal"])
    spread = {"mono": 0.0, "uniform": rng.uniform(0.05, 0.3),
              "lognormal": rng.uniform(0.05, 0.2)}[dist]
    nu = rng.choice([0.2, 0.3, 0.35, 0.4, 0.45, 0.49])
    steps = rng.randint(2, 8)
    final = rng.uniform(0.62, 0.85)
    model = rng.choice(["hertz", "hertz", "hertz", "nonlocal"])
    text = f"""
[material]
E = {rng.choice([1000.0, 7000.0, 70000.0])}
nu = {nu}
[particles]
generator = "ballistic"
count = {n}
radius = {radius}
distribution = "{dist}"
spread = {spread}
seed = {rng.randint(0, 10**6)}
[die]
radius = {die:.4f}
final_density = {final:.4f}
[load]
steps = {steps}
[model]
contact = "{model}"
"""
    return text, dict(n=n, nu=nu, steps=steps, final=final, model=model, dist=dist)


def check_balance(out: Path, tol=1e-5):
    """Per-particle force balance and punch balance from the written contact data."""
    with h5py.File(out / "results.h5") as f:
        n = f.attrs["n_particles"]
        worst = 0.0
        for k in f["steps"]:
            s = f[f"steps/{k}"]
            i, j = s["contacts/i"][...], s["contacts/j"][...]
            P, nrm = s["contacts/force"][...], s["contacts/normal"][...]
            if len(P) == 0:
                continue
            fv = P[:, None] * nrm
            net = np.zeros((n, 3))
            np.add.at(net, i, fv)
            pp = j >= 0
            np.add.at(net, j[pp], -fv[pp])
            worst = max(worst, np.linalg.norm(net, axis=1).max() / P.mean())
            wf = s["walls/force"][...]
            if abs(wf[1, 2]) > 0:
                assert abs(wf[1, 2] + wf[0, 2]) <= tol * abs(wf[1, 2]) + 1e-12
    return worst


def one(run_dir: Path, text: str, np_: int, timeout: int):
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "scene.toml").write_text(text)
    cmd = ([GRAN] if np_ == 1 else ["mpirun", "-n", str(np_), GRAN]) + [
        "run", str(run_dir / "scene.toml"), "--out", str(run_dir / "out"), "--overwrite"]
    t0 = time.time()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.time() - t0, ""
    dt = time.time() - t0
    err = p.stderr
    if p.returncode == 0:
        worst = check_balance(run_dir / "out")
        return ("converged" if worst < 1e-5 else f"UNBALANCED {worst:.2e}"), dt, ""
    lines = [ln for ln in err.splitlines() if ln.startswith("gran-petsc:")]
    clean = p.returncode in (2, 3) and "Traceback" not in err and lines
    if clean and (run_dir / "out" / "summary.csv").exists():
        with open(run_dir / "out" / "summary.csv") as fh:
            rows = list(csv.DictReader(fh))
        if rows:
            check_balance(run_dir / "out")
    verdict = "failed cleanly" if clean else f"BAD EXIT {p.returncode}"
    return verdict, dt, (lines or [err[-300:]])[-1]


def _write(out, rows, counts, planned):
    fields = list(dict.fromkeys(k for r in rows for k in r))
    tmp = out / "soak.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        fh.write(f"# command: {' '.join(sys.argv)}\n# date: {time.strftime('%Y-%m-%d %H:%M')}\n"
                 f"# runs done: {len(rows)} of {planned}\n")
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out / "soak.csv")
    (out / "counts.json").write_text(json.dumps(dict(counts, runs=len(rows)), indent=1))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE.parent / "bench" / "results" / "soak"))
    ap.add_argument("--work", default=str(HERE.parent / "bench" / "work" / "soak"))
    ap.add_argument("--timeout", type=int, default=600)
    ap.add_argument("--max-np", type=int, default=3)
    a = ap.parse_args(argv)
    rng = random.Random(a.seed)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, counts = [], {}
    for k in range(a.runs):
        text, meta = random_scene(rng)
        np_ = rng.choice([1, 2, 3])
        np_ = min(np_, a.max_np)
        status, dt, msg = one(Path(a.work) / f"run{k:04d}", text, np_, a.timeout)
        counts[status.split()[0]] = counts.get(status.split()[0], 0) + 1
        rows.append(dict(run=k, np=np_, status=status, seconds=round(dt, 1), message=msg, **meta))
        print(f"{k:4d} np={np_} {status:16s} {dt:6.1f}s {meta} {msg[:100]}", flush=True)
        _write(out, rows, counts, a.runs)   # after every run: a cut-short soak still reports
    print(counts)
    bad = sum(v for k, v in counts.items() if k not in ("converged", "failed"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
