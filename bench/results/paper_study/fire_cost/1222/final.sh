#!/bin/bash
# final A/B: HEAD (50d856a, /tmp/old) against the working tree, alternating, alone
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
out=/work/main/bench/results/paper_study/fire_cost/1222
run() {  # tree np tag rho load run_dir its
  local tree=$1 np=$2 tag=$3 rho=$4 load=$5 rd=$6 its=$7
  cd $tree && PYTHONPATH=$tree mpirun --allow-run-as-root --oversubscribe -x PYTHONPATH -n $np /work/main/.venv/bin/python bench/jamming_diag.py --run $rd --load $load --rho $rho --stages fire:1e-12:$its --csv /tmp/p40/final_$tag.csv -log_view > $out/$tag.log 2>&1
  echo "$tag $(grep '^rho' $out/$tag.log | cut -d" " -f4-) $(grep -E '^GranContact' $out/$tag.log | awk '{printf "%s %s %s  ", $1, $2, $4}')"
}
J=/tmp/p40/s0.h5   # x and height of bench/results/paper_study/jammed/jammed_40000_nu0.35.h5 (the old bench/common.py reads no bed file)
for k in 1 2; do
  run /tmp/old 2 n40000_np2_before_$k 0.6425809744 $J /tmp/p40 2000
  run /work/main 2 n40000_np2_after_$k 0.6425809744 $J /tmp/p40 2000
done
for k in 1 2; do
  run /tmp/old 1 n40000_np1_before_$k 0.6425809744 $J /tmp/p40 2000
  run /work/main 1 n40000_np1_after_$k 0.6425809744 $J /tmp/p40 2000
done
