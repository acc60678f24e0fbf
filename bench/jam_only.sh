#!/usr/bin/env bash
# Jam the paper-study bed (bench/paper_study.py's scene, Hertz nu 0.35) of N spheres on 2 ranks
# and stop at step 0: how long the jamming takes, with which options.
#   bench/jam_only.sh N TAG [PETSc options]    e.g. bench/jam_only.sh 5000 none -gran_jam_predictor none
# Log: bench/work/jam_only/TAG.log, its last line the wall seconds; the jammed state (step 0)
# as a bed file for `bench/paper_study.py --start-from`: bench/work/jam_only/TAG_jammed.h5.
set -euo pipefail
n=$1 tag=$2; shift 2
here=$(cd "$(dirname "$0")/.." && pwd)
wd=$here/bench/work/jam_only; mkdir -p "$wd"
"$here/.venv/bin/python" -c "import sys; sys.path.insert(0, '$here/bench'); import paper_study as p
print(p.scene_toml($n, 0.35, 'hertz', 125, 1, 5))" > "$wd/$tag.toml"
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1
t0=$(date +%s.%N)
mpirun -n 2 "$here/.venv/bin/gran-petsc" run "$wd/$tag.toml" --out "$wd/out_$tag" --overwrite \
    "$@" > "$wd/$tag.log" 2>&1 &
pid=$!
while kill -0 $pid 2>/dev/null; do        # step 0 written: the jamming is done
    if grep -q "^step    0" "$wd/$tag.log"; then kill -INT $pid; break; fi
    sleep 1
done
wait $pid || true
echo "wall $(echo "$(date +%s.%N) - $t0" | bc) s (command: $0 $n $tag $*)" >> "$wd/$tag.log"
if grep -q "^step    0" "$wd/$tag.log"; then
    "$here/.venv/bin/python" "$here/bench/paper_study.py" --write-jammed "$wd/out_$tag" \
        "$wd/${tag}_jammed.h5" >> "$wd/$tag.log"
fi
