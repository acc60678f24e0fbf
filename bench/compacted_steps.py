"""Load steps of the compacted 5,000-sphere nonlocal bed (the hold tests' bed,
tests/data/bed_compacted_5000.csv: the 5,000-sphere study's equilibrium at rho 0.8568) or of the
committed jammed 500-sphere bed, run with given options: the A/B runs of bench/README.md,
"A hold of 5 in compacted beds" and "One evaluation per iteration".

    .venv/bin/python bench/compacted_steps.py OUT [--steps 10] [--np 2] [--bed compacted|500]
        [--repo DIR] [-- gran-petsc options]

--steps k: k increments of the study's (rho 0.8568 -> 0.8599 a step; the 500 bed: 4 steps to
rho 0.74 unless given). --repo runs another checkout's gran_petsc (e.g. a worktree of an older
commit) with this checkout's venv. Prints the step time (the sum of summary.csv's seconds),
the iterations and p_top of the last step; OUT holds the run and its log.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import common

RHO0, RHO1 = 0.8567638032, 0.8598776335656   # the compacted bed, its next increment


def scene(bed: str, steps: int) -> str:
    if bed == "compacted":
        # one step: RHO1 itself (the hold tests' scene), not its round trip through 1/rho
        final = RHO1 if steps == 1 else 1 / (1 / RHO0 - steps * (1 / RHO0 - 1 / RHO1))
        path, radius, height = (common.ROOT / "tests" / "data" / "bed_compacted_5000.csv",
                                2.5, 2.4316308947134724)
        bottom = -2.7755575615628914e-17
    else:
        path, radius, height, final, bottom = common.BED500, 1.0, common.BED500_HEIGHT, 0.74, 0.0
    return f"""[material]
E = 7000.0
nu = 0.35
[particles]
file = "{path}"
max_overlap = 0.5
[die]
radius = {radius!r}
bottom = {bottom!r}
height = {height!r}
final_density = {final!r}
[load]
steps = {steps}
[model]
contact = "nonlocal"
"""


def main() -> int:
    argv = sys.argv[1:]
    opts = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--np", dest="np_", type=int, default=2)
    ap.add_argument("--bed", choices=("compacted", "500"), default="compacted")
    ap.add_argument("--repo", type=Path, help="run this checkout's gran_petsc instead")
    args = ap.parse_args(argv)
    steps = args.steps or (10 if args.bed == "compacted" else 4)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scene.toml").write_text(scene(args.bed, steps))
    env = dict(os.environ, **common.MPI_ENV)
    if args.repo:
        env["PYTHONPATH"] = str(args.repo.resolve())
    cmd = [common.CLI, "run", str(args.out / "scene.toml"), "--out", str(args.out / "run"),
           "--overwrite", "-gran_log_stages", *opts]
    if args.np_ > 1:
        cmd = ["mpirun", "-n", str(args.np_), *cmd]
    # cwd outside the checkout: the venv's editable install must not shadow --repo
    with open(args.out / "run.log", "w") as log:
        p = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd="/")
    if p.returncode != 0:
        print(f"compacted_steps: gran-petsc exited {p.returncode}, see {args.out / 'run.log'}",
              file=sys.stderr)
        return p.returncode
    rows = common.read_summary(args.out / "run")
    log = (args.out / "run.log").read_text()
    print(f"{args.out}: steps 0-{steps} {sum(r['seconds'] for r in rows):.2f} s, "
          f"iterations {sum(int(r['newton_its']) for r in rows)}, halvings "
          f"{log.count('fire: gamma_NL held')}, p_top {rows[-1]['p_top']:.10g} MPa")
    return 0


if __name__ == "__main__":
    sys.exit(main())
