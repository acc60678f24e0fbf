#!/bin/bash
# np 2 only, three alternating pairs
source <(sed -n '/^export/p;/^out=/p;/^run()/,/^}/p;/^J=/p' /tmp/p40/final.sh)
for k in 1 2 3; do
  run /tmp/old 2 n40000_np2_before_$k 0.6425809744 $J /tmp/p40 2000
  run /work/main 2 n40000_np2_after_$k 0.6425809744 $J /tmp/p40 2000
done
