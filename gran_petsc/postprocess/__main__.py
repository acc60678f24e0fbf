"""``python -m gran_petsc.postprocess DIR [DIR_B ...] [options]`` (see ``--help``)."""

from __future__ import annotations

import argparse
import os
import re
import sys

EXIT_USER, EXIT_INTERNAL = 2, 4

DESCRIPTION = """\
Figures (PNG), tables (CSV) and summary.md for gran-petsc result directories: coordination
(Eqs. 3-5), its sensitivity to eps_tol and Gap, pressures (Eqs. 6-7), contact-force (Eqs. 8-10)
and contact-radius (Eq. 11) densities, fabric, rattlers, coordination near the die wall.
Several directories are overlaid in the same figures (comparison mode); nonlocal runs use the
Hertz run's K_H, beta_H in Eq. 6 (one of another E, nu with K_H scaled by E/(1 - nu^2))."""


def parse_fraction(text):
    """'0.005%' -> 5e-5; '5e-5' -> 5e-5."""
    t = text.strip()
    try:
        if t.endswith("%"):
            return float(t[:-1]) / 100.0
        return float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number, or a percentage like 0.005%")


def parse_gap(text):
    """'4R' -> (4.0, None) in mean radii; '0.5mm' -> (None, 0.5); '4' -> (4.0, None)."""
    t = text.strip().lower().replace(" ", "")
    m = re.fullmatch(r"([0-9.eE+-]*)(r|mm)?", t)
    if not m or (m.group(1) == "" and m.group(2) != "r"):
        raise argparse.ArgumentTypeError(f"{text!r}: like 4R (mean radii) or 0.5mm")
    try:
        v = float(m.group(1)) if m.group(1) else 1.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: like 4R (mean radii) or 0.5mm")
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return (None, v) if m.group(2) == "mm" else (v, None)


def parse_rho(text):
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: comma-separated densities, e.g. 0.6,0.7")
    if not vals:
        raise argparse.ArgumentTypeError(f"{text!r}: give at least one density")
    return vals


def parse_rho_c(text):
    if text in ("fit", "start"):
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: fit, start, or a density such as 0.59")
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: a relative density in (0, 1)")
    return v


def make_parser():
    p = argparse.ArgumentParser(prog="postprocess", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dirs", nargs="+", metavar="DIR", help="gran-petsc result directory")
    p.add_argument("--eps-tol", type=parse_fraction, default=5e-5, metavar="EPS",
                   help="contact counts if (overlap+gamma_nl)_+/(R_i+R_j) > EPS "
                        "(default 0.005%%)")
    p.add_argument("--gap", type=parse_gap, default=(4.0, None), metavar="GAP",
                   help="bulk = centres farther than GAP from every wall: 4R (mean radii, "
                        "default; a plain number is also in radii) or 0.5mm")
    p.add_argument("--rho", type=parse_rho, default=None, metavar="R1,R2,...",
                   help="densities of the per-rho plots (nearest stored steps; default: 4 "
                        "spread from the first to the last step)")
    p.add_argument("--neighbor-cutoff", type=float, default=1.2, metavar="C",
                   help="nearest neighbours: centres closer than C*(R_i+R_j) (default 1.2)")
    p.add_argument("--rho-c", type=parse_rho_c, default="fit", metavar="RHO_C",
                   help="rho_c of Eq. 3 (and so of Eqs. 5, 6): fit (all four parameters "
                        "free, the paper's way; default), start (fixed at the run's first "
                        "step: the measured jamming density of a bed the punch jammed), or a "
                        "value")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default DIR/figures; DIR/figures/comparison for "
                        "several runs)")
    p.add_argument("--dpi", type=int, default=120, help="figure resolution (default 120)")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def main(argv=None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    args = make_parser().parse_args(argv)
    from gran_petsc.postprocess.reader import PostprocessError
    from gran_petsc.postprocess.report import Options, postprocess

    gap_r, gap_mm = args.gap
    opt = Options(eps_tol=args.eps_tol, gap=gap_r if gap_r is not None else 4.0, gap_mm=gap_mm,
                  rho=args.rho, neighbor_cutoff=args.neighbor_cutoff, dpi=args.dpi,
                  quiet=args.quiet, rho_c=args.rho_c)
    try:
        rep = postprocess(args.dirs, out=args.out, options=opt)
    except PostprocessError as e:
        print(f"postprocess: error: {e}", file=sys.stderr)
        return EXIT_USER
    except KeyboardInterrupt:
        print("postprocess: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line unless --debug
        if args.debug:
            raise
        msg = str(e).strip().splitlines()
        print(f"postprocess: internal error: {type(e).__name__}: {msg[0] if msg else ''} "
              "(rerun with --debug for a traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    if not args.quiet:
        print(f"postprocess: wrote {len(rep.figures)} figures, {len(rep.tables)} tables and "
              f"{rep.summary} in {rep.seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
