"""The paper's fitted laws (Gonzalez & Cuitino 2016; physics.md "Paper results to
reproduce"), keyed by Poisson ratio, and its curves evaluated at a run's densities."""

from __future__ import annotations

import math

import numpy as np

from gran_petsc.postprocess import fits as F

PAPER = {
    0.35: {"Eq. 3": {"rho_c": 0.5878, "Z_c": 5.372, "Z_0": 6.552, "theta": 0.5009},
           "Eq. 5": {"N_c": 8.144, "N_0": 0.2547, "epsilon": 1.723},
           "punch": {"K_H": 1301, "beta_H": 1.491, "K_NL": 3466, "beta_NL": 2.254},
           "wall": {"K_H": 1237, "beta_H": 1.565, "K_NL": 1372, "beta_NL": 2.066}},
    0.45: {"Eq. 3": {"rho_c": 0.5916, "Z_c": 5.452, "Z_0": 6.347, "theta": 0.4863},
           "Eq. 5": {"N_c": 8.270, "N_0": 0.2334, "epsilon": 1.795},
           "punch": {"K_H": 1454, "beta_H": 1.498, "K_NL": 8640, "beta_NL": 2.453},
           "wall": {"K_H": 1306, "beta_H": 1.538, "K_NL": 5436, "beta_NL": 2.528}},
}
PAPER_FORCES = ("alpha from ~1 (exponential) at jamming toward 2 (Gaussian; nonlocal saturates "
                "~1.8); gamma_PP > 0.6 saturating ~0.8; gamma_PW = 1")


def paper_values(nu):
    """The paper's numbers for this Poisson ratio (within 0.025), or None."""
    if nu is None or not math.isfinite(nu):
        return None
    for k, v in PAPER.items():
        if abs(nu - k) < 0.025:
            return v
    return None


def pressure_curve(nu, model, col, rho):
    """The paper's Eq. 6 at rho for p_top/p_bottom (punch) or p_wall: the Hertz term for a
    Hertz run, both terms for a nonlocal (or auto) one; NaN where rho <= rho_c or no values.
    rho_c is the paper's Hertz Eq. 3 one, the only one it gives (K_H, beta_H of its nonlocal
    fits come from the Hertz run too)."""
    rho = np.asarray(rho, float)
    pv = paper_values(nu)
    if pv is None:
        return np.full(rho.shape, np.nan)
    c = pv["wall" if col == "p_wall" else "punch"]
    rc = pv["Eq. 3"]["rho_c"]
    nl = model != "hertz"
    y = F.eq6(rho, rc, c["K_H"], c["beta_H"], c["K_NL"] if nl else 0.0,
              c["beta_NL"] if nl else 2.0)
    return np.where(rho > rc, y, np.nan)


def coordination_curve(nu, rho):
    """The paper's Eq. 3 (Hertz) at rho: Z_c + Z_0 (rho - rho_c)^theta; NaN below rho_c."""
    rho = np.asarray(rho, float)
    pv = paper_values(nu)
    if pv is None:
        return np.full(rho.shape, np.nan)
    e = pv["Eq. 3"]
    return np.where(rho > e["rho_c"], F.eq3(rho, e["rho_c"], e["Z_c"], e["Z_0"], e["theta"]),
                    np.nan)
