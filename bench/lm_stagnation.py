#!/usr/bin/env python3
"""When to give up on LM in a load step: replay the LM residual histories of a run.

    mpirun -n 2 .venv/bin/gran-petsc run SCENE --out DIR -gran_monitor > mon.log
    .venv/bin/python bench/lm_stagnation.py mon.log [--csv out.csv]     (or mon.log.gz)

Reads the `-gran_monitor` lines of the load steps (LM lines carry "lambda"; a line at
iteration 0 starts a new solve) and, for each solve, whether it converged (last residual
below --ftol) and in how many iterations.  Then replays stagnation rules "stop at iteration k
once the best residual of the last W iterations is no better than 1/F of the best before them"
over every solve: how many converging solves a rule would have stopped (each costs a FIRE
fallback it did not need) and how many LM iterations it saves on the solves that failed
anyway (each ran to -gran_max_it).
"""

from __future__ import annotations

import argparse
import gzip
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

LINE = re.compile(r"^\s+it\s+(\d+)\s+force residual (\S+).*lambda")


def solves(path):
    """[(step, first attempt of the step?, residuals)] of the LM solves after jamming."""
    out, cur, step, first, started = [], None, 0, True, False
    path = Path(path)
    text = (gzip.open(path, "rt").read() if path.suffix == ".gz" else path.read_text())
    for line in text.splitlines():
        if line.startswith("step "):
            step = int(line.split()[1].split("/")[0]) + 1
            first, started = True, True
            continue
        m = LINE.match(line)
        if not (m and started):
            continue
        it, res = int(m.group(1)), float(m.group(2))
        if it == 0:
            cur = []
            out.append((step, first, cur))
            first = False
        cur.append(res)
    done = step - 1      # the last step with a progress line: later solves are cut off
    return [s for s in out if s[0] <= done]


def stop_at(res, window, factor):
    """First iteration at which the rule stops, or None."""
    best = np.minimum.accumulate(np.where(np.isfinite(res), res, np.inf))
    for k in range(window, len(res)):
        if best[k] > best[k - window] / factor:
            return k
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--ftol", type=float, default=1e-6)
    ap.add_argument("--csv", type=Path)
    args = ap.parse_args()
    S = [(st, fi, np.array(r)) for st, fi, r in solves(args.log) if len(r) > 1]
    conv = [r[-1] < args.ftol for _, _, r in S]
    print(f"{len(S)} LM solves ({sum(fi for _, fi, _ in S)} first attempts), "
          f"{sum(conv)} converged; iterations of the converged: median "
          f"{np.median([len(r) - 1 for (_, _, r), c in zip(S, conv) if c]):.0f}")
    rows = []
    for window in (25, 50, 100, 200):
        for factor in (1.01, 1.5, 2.0, 5.0, 10.0):
            lost = saved = lost_its = 0
            for (_, _, r), c in zip(S, conv):
                k = stop_at(r, window, factor)
                if k is None:
                    continue
                if c:
                    lost += 1
                    lost_its += len(r) - 1 - k
                else:
                    saved += len(r) - 1 - k
            rows.append({"window": window, "factor": factor, "converged_solves_stopped": lost,
                         "of_converged": sum(conv), "lm_its_saved_on_failed": saved,
                         "failed_solves": len(S) - sum(conv)})
            print(f"  W {window:4d} F {factor:4.1f}: stops {lost:3d} of {sum(conv)} converging "
                  f"solves; saves {saved:6d} LM its on the {len(S) - sum(conv)} failing ones")
    if args.csv:
        common.write_csv(args.csv, rows, command=" ".join(sys.argv))


if __name__ == "__main__":
    main()
