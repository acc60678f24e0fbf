#!/usr/bin/env python3
"""Issue 7.6: the nonlocal pressure's excess over Hertz next to the paper's curves.

    .venv/bin/python bench/paper_excess.py \\
        bench/results/paper_study/n40000_hertz_nu0.35_from_jammed_40000_nu0.35 \\
        bench/results/paper_study/n40000_nonlocal_nu0.45_from_jammed_40000_nu0.35 \\
        --out bench/results/paper_study/compare_n40000_nu0.45_from_hertz_nu0.35

HERTZ and NONLOCAL are folders with scene.toml and summary.csv (bench/results/paper_study/<tag>/
or a run folder) of two runs from one jammed state with the same load steps (rows matched by
step).  The Hertz pressures are scaled by E/(1 - nu^2) to the nonlocal run's E, nu: Hertz
equilibria of one bed do not depend on E, nu (tests/test_die.py).  For each step and for
the punch and the die wall: the measured ratio nonlocal/Hertz, and the ratio of the paper's
Eq. 6 fits (nonlocal over its Hertz term, physics.md) (a) at the same rho and (b) at the
same Hertz pressure, i.e. at the rho where the paper's Hertz curve has this bed's Hertz
pressure.  Our bed jams at a higher rho than the paper's, so (b) compares the nonlocal
effect at equal loading.  Writes paper_excess.csv and paper_excess.png into --out and prints
the ranges of measured / paper from 0.03 above the first step (right above jamming the two
runs' paths part).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import common  # noqa: E402

from gran_petsc.postprocess.paper import paper_values, pressure_curve  # noqa: E402

SIDES = (("punch", "p_top"), ("wall", "p_wall"))


def material(folder: Path):
    """(E, nu) of the run's scene.toml."""
    try:
        m = tomllib.loads((folder / "scene.toml").read_text()).get("material", {})
        return float(m["E"]), float(m["nu"])
    except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"paper_excess: {folder}/scene.toml: no [material] E, nu ({e})")


def summary(folder: Path):
    rows = common.read_summary(folder)
    if not rows:
        raise SystemExit(f"paper_excess: {folder}: no summary.csv rows")
    return {int(r["step"]): r for r in rows}


def excess_rows(hertz: Path, nonlocal_: Path):
    (eh, nuh), (en, nun) = material(hertz), material(nonlocal_)
    pv = paper_values(nun)
    if pv is None:
        raise SystemExit(f"paper_excess: the paper has no values for nu {nun:g}")
    scale = (en / (1 - nun**2)) / (eh / (1 - nuh**2))
    h, n = summary(hertz), summary(nonlocal_)
    rc = pv["Eq. 3"]["rho_c"]
    rows = []
    def paper_ratio(col, rho):
        """The paper's nonlocal Eq. 6 over its Hertz term at rho."""
        return float(pressure_curve(nun, "nonlocal", col, rho)
                     / pressure_curve(nun, "hertz", col, rho))

    for step in sorted(set(h) & set(n)):
        rho = n[step]["rho"]
        r = {"step": step, "rho": rho}
        for side, col in SIDES:
            c = pv[side]
            p_h, p_n = scale * h[step][col], n[step][col]
            # the rho at which the paper's Hertz curve carries this Hertz pressure
            rho_eq = rc + (p_h / c["K_H"]) ** (1 / c["beta_H"]) if p_h > 0 else float("nan")
            r.update({
                f"{side}_hertz": p_h, f"{side}_nonlocal": p_n,
                f"{side}_ratio": p_n / p_h if p_h > 0 else float("nan"),
                f"{side}_paper_ratio_same_rho": paper_ratio(col, rho),
                f"{side}_paper_rho_same_hertz": rho_eq,
                f"{side}_paper_ratio_same_hertz": paper_ratio(col, rho_eq),
            })
        rows.append(r)
    return rows, scale, nun


def plot(rows, nu, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    rho = np.array([r["rho"] for r in rows])
    for ax, (side, _) in zip(axes, SIDES):
        ax.plot(rho, [r[f"{side}_ratio"] for r in rows], "o", ms=3, mfc="none",
                label="gran-petsc: nonlocal / Hertz")
        ax.plot(rho, [r[f"{side}_paper_ratio_same_rho"] for r in rows], "-", color="0.5",
                label="paper's Eq. 6 fits, same ρ")
        ax.plot(rho, [r[f"{side}_paper_ratio_same_hertz"] for r in rows], "--", color="k",
                label="paper's Eq. 6 fits, same Hertz pressure")
        ax.set_xlabel("ρ")
        ax.set_title(f"{'punch' if side == 'punch' else 'die wall'}, ν = {nu:g}, "
                     f"{len(rows)} steps from ρ {rho[0]:.4f}")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("nonlocal pressure / Hertz pressure")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("hertz", type=Path, help="folder of the Hertz run (scene.toml, summary.csv)")
    ap.add_argument("nonlocal_", metavar="nonlocal", type=Path,
                    help="folder of the nonlocal run from the same jammed state")
    ap.add_argument("--out", type=Path, required=True, help="folder for the CSV and PNG")
    args = ap.parse_args(argv)
    rows, scale, nu = excess_rows(args.hertz, args.nonlocal_)
    args.out.mkdir(parents=True, exist_ok=True)
    common.write_csv(args.out / "paper_excess.csv", rows,
                     command=shlex.join(["bench/paper_excess.py", *sys.argv[1:]]),
                     extra={"hertz_scale": f"{scale:.6f}"})
    plot(rows, nu, args.out / "paper_excess.png")
    # right above jamming the two runs' paths part (equilibria are not unique there): the
    # summary starts 0.03 above the first step's rho
    far = [r for r in rows if r["rho"] >= rows[0]["rho"] + 0.03]
    for side, _ in SIDES:
        q = np.array([r[f"{side}_ratio"] / r[f"{side}_paper_ratio_same_hertz"] for r in far])
        s = np.array([r[f"{side}_ratio"] / r[f"{side}_paper_ratio_same_rho"] for r in far])
        mid = np.array([r[f"{side}_ratio"] / r[f"{side}_paper_ratio_same_hertz"] for r in far
                        if r["rho"] <= 0.90])
        print(f"{side}, rho {far[0]['rho']:.3f}-{far[-1]['rho']:.3f}: measured / paper ratio at "
              f"the same Hertz pressure {q.min():.3f}-{q.max():.3f} (to rho 0.90 "
              f"{mid.min():.3f}-{mid.max():.3f}, last {q[-1]:.3f}); at the same rho "
              f"{s.min():.3f}-{s.max():.3f}")
    print(f"paper_excess: wrote {args.out / 'paper_excess.csv'} and paper_excess.png "
          f"({len(rows)} steps, Hertz x {scale:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
