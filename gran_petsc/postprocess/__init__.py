"""Postprocessing of gran-petsc results: statistics, fits of the paper's laws, figures.

Command line: ``./postprocess DIR [DIR_B ...] [--eps-tol 0.005%] [--gap 4R] [--rho 0.6,0.7]
[--neighbor-cutoff 1.2] [--out DIR/figures]`` (or ``python -m gran_petsc.postprocess``).

Python API::

    from gran_petsc.postprocess import postprocess, Options
    rep = postprocess(["results/hertz", "results/nonlocal"], out="cmp",
                      options=Options(eps_tol=5e-5, gap=4.0))
    rep.analyses[0].eq3["rho_c"], rep.analyses[0].eq6["p_top"].fmt("K_H")

Lower level: ``open_run(dir)`` -> :class:`Run` (``run.iter_steps()`` streams steps),
``analyze_run(run, Options())`` -> :class:`RunAnalysis` (per-step series, chosen-rho data,
Eq. 3/5 fits), ``fit_pressures([analyses])`` (Eq. 6), and the fit functions of
:mod:`gran_petsc.postprocess.fits` (``fit_eq3``, ``fit_eq5``, ``fit_eq6_hertz``,
``fit_eq6_nonlocal``, ``eq7_k_h``, ``fit_force_pp``, ``fit_force_pw``, ``fit_eq8``,
``fit_radius``), statistics of :mod:`gran_petsc.postprocess.statistics`, and the paper's
fitted laws in :mod:`gran_petsc.postprocess.paper` (``pressure_curve``,
``coordination_curve``).
"""

from gran_petsc.postprocess.fits import (FitResult, eq3, eq5, eq6, eq7_k_h, eq8_pdf,  # noqa: F401
                                         eq8_sample, fit_eq3, fit_eq5, fit_eq6_hertz,
                                         fit_eq6_nonlocal, fit_eq8, fit_force_pp,
                                         fit_force_pw, fit_radius)
from gran_petsc.postprocess.reader import PostprocessError, Run, Step, open_run  # noqa: F401
from gran_petsc.postprocess.report import (Options, Report, RunAnalysis,  # noqa: F401
                                           analyze_run, choose_steps, fit_pressures,
                                           postprocess)

__all__ = ["postprocess", "Options", "Report", "RunAnalysis", "analyze_run", "fit_pressures",
           "choose_steps", "open_run", "Run", "Step", "PostprocessError", "FitResult",
           "fit_eq3", "fit_eq5", "fit_eq6_hertz", "fit_eq6_nonlocal", "eq7_k_h",
           "fit_force_pp", "fit_force_pw", "fit_eq8", "fit_radius", "eq3", "eq5", "eq6",
           "eq8_pdf", "eq8_sample"]
