#!/usr/bin/env bash
# Run NSTEPS load steps of a run from its last checkpoint, in a copy, with other options: an A/B
# of solver options on the same states (the run folder itself is not touched).
#   bench/steps_from_checkpoint.sh RUN_DIR SCENE OUT NSTEPS [NP] [PETSc options]
#   e.g. bench/steps_from_checkpoint.sh bench/work/paper_study/TAG/run \
#        bench/work/paper_study/TAG/scene.toml /tmp/ab/particle 3 2 -gran_fire_clip particle
# OUT gets the checkpoint, run.json and summary.csv copied from RUN_DIR, then `gran-petsc run
# SCENE --out OUT --resume -gran_log_stages [options]` on NP ranks (default 2), stopped once
# NSTEPS more steps are in OUT/summary.csv; the step lines end OUT.log.  RUN_DIR may belong to a
# running job: copy between its steps (checkpoint.h5 is replaced whole, once per step).
set -euo pipefail
run=$1 scene=$2 out=$3 nsteps=$4; shift 4
np_=2
if [[ $# -gt 0 && $1 =~ ^[0-9]+$ ]]; then np_=$1; shift; fi
here=$(cd "$(dirname "$0")/.." && pwd)
for f in checkpoint.h5 run.json summary.csv; do
    [[ -f $run/$f ]] || { echo "steps_from_checkpoint: no $run/$f" >&2; exit 2; }
done
rm -rf "$out"; mkdir -p "$out"
cp "$run"/{checkpoint.h5,run.json,summary.csv} "$out"/
n0=$(grep -vc '^#' "$out/summary.csv")
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
mpirun -n "$np_" "$here/.venv/bin/gran-petsc" run "$scene" --out "$out" --resume \
    -gran_log_stages "$@" > "$out.log" 2>&1 &
pid=$!
while kill -0 $pid 2>/dev/null; do
    if [[ $(grep -vc '^#' "$out/summary.csv") -ge $((n0 + nsteps)) ]]; then kill -INT $pid; break; fi
    sleep 1
done
wait $pid || true
grep -E "^step|stages" "$out.log" | tail -$((2 * nsteps))
