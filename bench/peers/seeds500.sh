#!/usr/bin/env bash
# Statistics over 500-sphere beds, np 1: bench/peers/seeds500.sh [SEEDS]
#   for each seed: ballistic deposition (peers.py make-bed, deterministic per seed), jammed to
#   rho 0.62 by LAMMPS damped MD (the mid steps time-capped, so not bitwise repeatable), then
#   bench.sh's 6 steps to rho 0.64 in all four codes.  Beds in bench/work/peers/beds/
#   (git-ignored), CSVs in bench/results/peers/<code>_n500_np1_s<seed>.csv.
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here/../.."
py=.venv/bin/python; beds=bench/work/peers/beds; mkdir -p "$beds"
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMP_NUM_THREADS=1
for s in ${1:-11 12 13}; do
  echo "=== seed $s $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
  top=$($py bench/peers/peers.py make-bed --n 500 --die-radius 1.0 --seed "$s" \
        --out "$beds/loose_500_s$s.csv" | sed -n 's/.*top \([0-9.]*\).*/\1/p')
  [ -n "$top" ] || { echo "seeds500.sh: make-bed failed for seed $s"; exit 1; }
  $py bench/peers/peers.py run --code lammps --bed "$beds/loose_500_s$s.csv" --height "$top" \
      --die-radius 1.0 --final-density 0.62 --steps 20 --tol-mid 1e-2 --tol 1e-6 --dt 5e-5 \
      --gamma-factor 0.005 --max-seconds-mid 2 --max-seconds 60 --tag "_jam_s$s" \
      --out "bench/work/peers/jam_500_s$s.csv" --save "$beds/jammed_500_s$s.csv" | tail -2
  bench/peers/bench.sh "$beds/jammed_500_s$s.csv" 2.100134408602151 1.0 "_s$s" 1
done
echo "=== done $(date +%T)"
