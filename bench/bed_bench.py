"""Issue 3 benchmark: ballistic deposition of the paper's bed (40,000 spheres, R = 0.125 mm,
10 mm die): generation time, bulk packing fraction, packing-fraction profiles vs height and vs
distance from the die wall; optionally the jamming protocol's time and density.

    .venv/bin/python bench/bed_bench.py [--n 40000] [--jam] [--np 2]

Writes bench/results/bed/{bed_<n>.csv, profile_<n>.csv, profile_<n>.png, jam_<n>.txt}.
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gran_petsc.deposition import ballistic_deposition  # noqa: E402
from gran_petsc.packing import bed_summary, packing_profile  # noqa: E402


def header(args):
    load = os.getloadavg()[0]
    cpu = next((ln.split(":")[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), "?")
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    return (f"# command: {' '.join(sys.argv)}\n# date: {time.strftime('%Y-%m-%d %H:%M')}\n"
            f"# machine: {os.cpu_count()} cores, {cpu}\n# commit: {commit}\n"
            f"# load average (1 min) at start: {load:.2f}\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=40000)
    ap.add_argument("--radius", type=float, default=0.125)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jam", action="store_true", help="also run the jamming protocol")
    ap.add_argument("--np", type=int, default=2)
    ap.add_argument("--jam-timeout", type=int, default=3600)
    a = ap.parse_args()
    out = ROOT / "bench" / "results" / "bed"
    out.mkdir(parents=True, exist_ok=True)
    die = 5.0 * (a.n / 40000) ** (1 / 3)     # the paper's die, scaled at constant aspect
    head = header(a)
    r = np.full(a.n, a.radius)
    t0 = time.perf_counter()
    x = ballistic_deposition(r, die, 0.0, rng=np.random.default_rng(a.seed))
    t_gen = time.perf_counter() - t0
    s = bed_summary(x, r, die)
    prof = packing_profile(x, r, die, bins=40)
    with open(out / f"summary_{a.n}.txt", "w") as fh:
        fh.write(head)
        fh.write(f"n {a.n}\ndie_radius_mm {die:.4f}\ngeneration_seconds {t_gen:.1f}\n")
        for k in ("bed_height", "packing_fraction_bulk", "contacts_per_particle",
                  "contacts_per_particle_bulk", "rattler_fraction_bulk"):
            if k in s:
                fh.write(f"{k} {s[k]:.4f}\n")
    with open(out / f"profile_{a.n}.csv", "w") as fh:
        fh.write(head + "kind,coordinate_mm,packing_fraction\n")
        for z, p in zip(prof["z"], prof["phi_z"]):
            fh.write(f"height,{z:.5f},{p:.5f}\n")
        for w, p in zip(prof["wall_distance"], prof["phi_wall"]):
            fh.write(f"wall_distance,{w:.5f},{p:.5f}\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(prof["z"], prof["phi_z"], "o-", ms=3)
    ax[0].set_xlabel("height z (mm)")
    ax[0].set_ylabel("packing fraction")
    ax[1].plot(prof["wall_distance"] / a.radius, prof["phi_wall"], "o-", ms=3)
    ax[1].set_xlabel("distance from die wall / R")
    for axis in ax:
        axis.axhline(s["packing_fraction_bulk"], color="gray", ls="--", lw=1,
                     label=f"bulk {s['packing_fraction_bulk']:.3f}")
        axis.legend()
    fig.suptitle(f"ballistic deposition, {a.n} spheres, die radius {die:.2f} mm "
                 f"({t_gen:.0f} s)")
    fig.tight_layout()
    fig.savefig(out / f"profile_{a.n}.png", dpi=110)
    print(open(out / f"summary_{a.n}.txt").read())
    if a.jam:
        scene = out / f"jam_{a.n}.toml"
        scene.write_text(f"""[material]
E = 7000.0
nu = 0.35
[particles]
generator = "ballistic"
count = {a.n}
radius = {a.radius}
seed = {a.seed}
[die]
radius = {die}
final_density = 0.9
[load]
steps = 1
""")
        env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
                   OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
        gran = str(ROOT / ".venv" / "bin" / "gran-petsc")
        cmd = ["mpirun", "-n", str(a.np), gran, "bed", str(scene), "--out",
               str(ROOT / "bench" / "work" / f"jammed_{a.n}.csv"), "--jam", "--overwrite"]
        t0 = time.perf_counter()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, env=env,
                               timeout=a.jam_timeout)
            text, status = p.stdout + p.stderr, f"exit {p.returncode}"
        except subprocess.TimeoutExpired as e:
            text = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            status = f"timeout after {a.jam_timeout} s"
        with open(out / f"jam_{a.n}.txt", "w") as fh:
            fh.write(head + f"# {' '.join(cmd)}\n# {status}, {time.perf_counter() - t0:.0f} s\n")
            fh.write(text)
        print(status)


if __name__ == "__main__":
    main()
