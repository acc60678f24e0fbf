#!/usr/bin/env bash
# Jam the default scene's bed for several seeds: the FIRE iterations summed over the jamming,
# and the jammed state, per seed (the jamming's cost is a lottery of paths near the jamming
# point; one seed does not time a change of code).
#   bench/jam_seeds.sh OUT [SEEDS...]          (default seeds 1 2 3 4)
# Each seed's scene is gran_petsc/scenes/default.toml with that seed and one load step to
# rho 0.6 (so the run after the jamming is short); run on 2 ranks with this checkout's .venv
# and the code of CHECKOUT (default: this checkout; e.g. a `git worktree add DIR COMMIT` for an
# earlier commit).  OUT gets the scenes, each run's log and jam_seeds.txt.
set -euo pipefail
out=$1; shift
seeds=("$@"); ((${#seeds[@]})) || seeds=(1 2 3 4)
here=$(cd "$(dirname "$0")/.." && pwd)
code_dir=$(cd "${CHECKOUT:-$here}" && pwd)
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
mkdir -p "$out"
code=$(git -C "$code_dir" log -1 --format=%h)
stamp=$(date -u '+%Y-%m-%d %H:%M')
echo "# CHECKOUT=$code_dir bench/jam_seeds.sh $out ${seeds[*]}; code $code; $stamp UTC" \
    > "$out/jam_seeds.txt"
for s in "${seeds[@]}"; do
    sed -e "s/^seed = .*/seed = $s/" -e 's/^steps = .*/steps = 1/' \
        -e 's/^final_density = .*/final_density = 0.6/' \
        "$here/gran_petsc/scenes/default.toml" > "$out/seed$s.toml"
    # CHECKOUT's package, not the editable install's (python -m looks in the working
    # directory first)
    (cd "$code_dir" && mpirun -n 2 "$here/.venv/bin/python" -m gran_petsc run "$out/seed$s.toml" \
        --out "$out/seed$s" --overwrite) > "$out/seed$s.log" 2>&1 || true
    its=$(awk '/^jam /{s += $9} END{print s + 0}' "$out/seed$s.log")
    jammed=$(grep -m1 '^jammed' "$out/seed$s.log" || echo 'no jammed line')
    echo "seed $s  FIRE its $its  $jammed" | tee -a "$out/jam_seeds.txt"
done
