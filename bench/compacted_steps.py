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
import sys
from pathlib import Path

import common

BED = common.BEDS["bed_compacted_5000"]
RHO0, RHO1 = BED["rho"], BED["next_rho"]   # the compacted bed, its next increment


def write_scene(path: Path, bed: str, steps: int) -> Path:
    if bed == "compacted":
        # one step: RHO1 itself (the hold tests' scene), not its round trip through 1/rho
        final = RHO1 if steps == 1 else 1 / (1 / RHO0 - steps * (1 / RHO0 - 1 / RHO1))
        kw = dict(bed_file=common.DATA / "bed_compacted_5000.csv", die_radius=BED["radius"],
                  height=BED["height"], bottom=BED["bottom"], final_density=final)
    else:
        kw = dict(bed_file=common.BED500, die_radius=common.BED500_RADIUS,
                  height=common.BED500_HEIGHT, final_density=0.74)
    return common.write_scene(path, steps=steps, contact="nonlocal", **kw)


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
    scene = write_scene(args.out / "scene.toml", args.bed, steps)
    env = {"PYTHONPATH": str(args.repo.resolve())} if args.repo else None
    res = common.run_cli(scene, args.out / "run", ("-gran_log_stages", *opts), np_=args.np_,
                         timeout=7200, log=args.out / "run.log", extra_env=env)
    if res["rc"] != 0:
        print(f"compacted_steps: gran-petsc exited {res['rc']}, see {args.out / 'run.log'}",
              file=sys.stderr)
        return res["rc"]
    rows = common.read_summary(args.out / "run")
    log = (args.out / "run.log").read_text()
    print(f"{args.out}: steps 0-{steps} {sum(r['seconds'] for r in rows):.2f} s, "
          f"iterations {sum(int(r['newton_its']) for r in rows)}, halvings "
          f"{log.count('fire: gamma_NL held')}, p_top {rows[-1]['p_top']:.10g} MPa")
    return 0


if __name__ == "__main__":
    sys.exit(main())
