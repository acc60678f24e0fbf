#!/usr/bin/env bash
# The paper-size single steps, np 2: bench/peers/bench40k.sh [CODES] [STATES]
#   one load step of the 40,000-sphere Hertz nu 0.35 study from the same state in each code:
#   the kept jammed state to the study's step 1 (rho 0.6397 -> 0.6426), and the study's
#   stored step 100 (the rerun_1222 run folder) to step 101 (rho 0.9279 -> 0.9308).
#   The beds: bench/work/peers/beds/{jammed40k,study40k_step100}.csv (x,y,z,r at %.17g, from
#   bench/results/paper_study/jammed/jammed_40000_nu0.35.h5 and the run folder's
#   steps/step_000100.h5).  CSVs go to bench/results/peers/.  Peers capped at 600 s a step.
#   RUN_LABEL=rows_1222 takes step 100 from that label's run folder instead (its own bed file
#   and tag, ..._rows_1222).
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here/../.."
codes=${1:-"gran-petsc lammps liggghts lammps-fire"}; states=${2:-"step100 jammed"}
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
py=.venv/bin/python; B=-2.7755575615628914e-17   # the die bottom of the study's scene
label=${RUN_LABEL:-rerun_1222}; sfx=""; [ "$label" = rerun_1222 ] || sfx="_$label"
# the beds, where missing (the step-100 state needs the rerun's run folder under bench/work)
STATES="$states" LABEL="$label" SFX="$sfx" $py - <<'PY' || exit 1
import os
import sys
from pathlib import Path
import h5py
import numpy as np
beds = Path("bench/work/peers/beds"); beds.mkdir(parents=True, exist_ok=True)
with h5py.File("bench/results/paper_study/jammed/jammed_40000_nu0.35.h5") as f:
    x0, r = f["bed/x"][...], f["bed/r"][...]
run = Path("bench/work/paper_study/n40000_hertz_nu0.35_from_jammed_40000_nu0.35_"
           f"{os.environ['LABEL']}/run")
wanted = os.environ["STATES"].split()
for state, name, src in (("jammed", "jammed40k", None),
                         ("step100", "study40k_step100" + os.environ["SFX"],
                          run / "steps/step_000100.h5")):
    out = beds / f"{name}.csv"
    if state not in wanted or out.exists():
        continue
    if src is None:
        x = x0
    elif src.exists():
        with h5py.File(src) as f:
            x = f["particles/x"][...]
    else:
        sys.exit(f"bench40k.sh: {src} is missing (bench/paper_study.py with --label "
                 f"{os.environ['LABEL']} makes it)")
    np.savetxt(out, np.column_stack([x, r]), delimiter=",", header="x,y,z,r", comments="",
               fmt="%.17g")
PY
one() {  # bed height final_density tag
  for code in $codes; do
    echo "=== $code $4 $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
    if [ "$code" = gran-petsc ]; then
      $py bench/peers/peers.py gran-petsc --bed "$1" --height "$2" --die-radius 5.0 \
          --bottom=$B --np 2 --tag "$4" --timeout 1200 --final-density "$3" --steps 1 \
          | grep -E "^step|wrote"
    else
      chunk=500; [ "$code" = lammps-fire ] && chunk=200000
      timeout 1500 mpirun -n 2 $py bench/peers/peers.py run --code $code --bed "$1" \
          --height "$2" --die-radius 5.0 --bottom=$B --gamma-factor 0.005 --chunk $chunk \
          --max-seconds 600 --tag "$4" --final-density "$3" --steps 1 | grep -vE "^$"
    fi
  done
}
for st in $states; do
  case $st in
    step100) one bench/work/peers/beds/study40k_step100$sfx.csv 4.490234236269509 0.9308221240866054 _study40k_step100$sfx ;;
    jammed) one bench/work/peers/beds/jammed40k.csv 6.513484487826454 0.6425809744474612 _jammed40k ;;
    *) echo "bench40k.sh: unknown state '$st' (step100, jammed)"; exit 2 ;;
  esac
done
echo "=== done $(date +%T)"
