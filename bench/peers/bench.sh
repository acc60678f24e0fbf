#!/usr/bin/env bash
# Peer benchmark driver: bench/peers/bench.sh BED HEIGHT DIE_RADIUS TAG [NPS] [CODES]
#   runs gran-petsc and the peer codes on BED (6 equal density steps 0.62 -> 0.64 style:
#   rho_0 from HEIGHT to 0.64), each bounded by timeouts; CSVs go to bench/results/peers/.
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
py="$root/.venv/bin/python"
bed=$1; height=$2; rc=$3; tag=$4; nps=${5:-"1 2"}; codes=${6:-"gran-petsc lammps liggghts lammps-fire"}
maxs=${MAXS:-60}
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMP_NUM_THREADS=1
mpi() { if [ "$1" -gt 1 ]; then echo "mpirun --allow-run-as-root --oversubscribe -n $1"; fi; }
for np in $nps; do
  for code in $codes; do
    echo "=== $code np$np $tag $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
    if [ "$code" = gran-petsc ]; then
      timeout 900 "$py" "$here/peers.py" gran-petsc --bed "$bed" --height "$height" \
        --die-radius "$rc" --np "$np" --tag "$tag" --timeout "${GPT:-880}" --final-density "${FD:-0.64}" --steps "${NS:-6}" | grep -E "^step|wrote"
    else
      chunk=500; [ "$code" = lammps-fire ] && chunk=200000
      timeout 900 $(mpi "$np") "$py" "$here/peers.py" run --code "$code" --bed "$bed" \
        --height "$height" --die-radius "$rc" --gamma-factor 0.005 --chunk $chunk \
        --max-seconds "$maxs" --tag "$tag" --final-density "${FD:-0.64}" --steps "${NS:-6}" | grep -vE "^$"
    fi
  done
done
