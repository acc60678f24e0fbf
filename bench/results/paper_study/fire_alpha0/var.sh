#!/bin/bash
# var.sh TAG "ENV..." "PETSC OPTIONS": four near-jamming 5,000-sphere steps, np 1, FIRE from
# each state to 1e-3, then to 1e-6 (bench/README.md, "FIRE's alpha at its start").
# States in $W (default /tmp/p5): scene.toml = bench/work/paper_study/n5000_hertz_nu0.35_rerun_1222/
# scene.toml; s0.h5, s5.h5, s10.h5, s15.h5 = that run's results.h5 steps/K/particles/x as "x"
# with the step's attrs "rho".  ENV sets FIRE's class constants through drv.py, e.g.
# "FIRE_N_DELAY=20"; the alpha0 rows of 2026-12-22 were "FIRE_ALPHA0=0.1" before it became
# the option: today `var.sh a01 "" "-gran_fire_alpha0 0.1"`.
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
tag=$1; envs=$2; opts=$3; W=${W:-/tmp/p5}
cd "$(dirname "$0")/../../../.."   # the checkout
for s in "0 0.6223273372" "5 0.6375560736" "10 0.6527848101" "15 0.6680135465"; do
  set -- $s
  env $envs .venv/bin/python bench/results/paper_study/fire_alpha0/drv.py bench/jamming_diag.py \
      --run $W --load $W/s$1.h5 --rho $2 --stages fire:1e-3:20000,fire:1e-6:60000 \
      --csv $W/diag_$tag.csv $opts > $W/${tag}_s$1.log 2>&1
  echo "$tag s$1 $(grep '^rho' $W/${tag}_s$1.log | awk '{printf "%s %s %s %s | ", $5, $6, $12, $13}')"
done
