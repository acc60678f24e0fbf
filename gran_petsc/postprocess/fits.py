"""Fits of the paper's laws (Gonzalez & Cuitino 2016, Eqs. 3-11) with 95 % confidence intervals.

Every fit returns a :class:`FitResult`: best values, standard errors from the fit covariance
(``scipy.optimize.curve_fit``, covariance scaled by the reduced chi-square) and 95 % intervals
``value +- t_{0.975, dof} * stderr`` from the t-distribution with ``dof = n - n_params``.  A fit
with too few points (``dof < 1``) or a failed optimisation is returned with ``ok = False`` and a
message ("n/a (too few points)") instead of raising.

Regression laws (least squares on the values, unweighted):
  Eq. 3   Z - Zc = Z0 (rho - rhoc)^theta                 params rho_c, Z_c, Z_0, theta
          (or rho_c fixed, e.g. at the measured jamming density: Z_c, Z_0, theta)
  Eq. 5   N - Nc = N0 (Z - Zc)^eps, Zc fixed (Eq. 3)      params N_c, N_0, epsilon
  Eq. 6   sigma = K_H (rho-rhoc)^b_H [+ K_NL (rho-rhoc)^b_NL], rhoc fixed (Eq. 3 of the run);
          Hertz: K_H, beta_H free; nonlocal: K_H, beta_H fixed (Hertz run), K_NL, beta_NL free
  Eq. 7   K_H = E / (2 pi (1 - nu^2)), beta_H = 3/2        (prediction, no fit)

Densities (fitted to the histogram's bin probabilities: the model is normalised numerically and
integrated exactly over each bin, so there is no bin-centre bias near a singular f -> 0;
weighted by Poisson errors of the expected counts, two reweighting passes):
  Eq. 8   P(f) ~ f^(gamma-1) exp(-lambda^alpha |f - f0|^alpha)     params alpha, gamma, lambda, f0
  Eq. 9   particle-particle: f0 = sqrt(alpha-1), lambda = sqrt(alpha) - 1/2  -> alpha, gamma
  Eq. 10  particle-wall:     f0 = alpha - 1, gamma = 1                      -> alpha, lambda
  Eq. 11  P(a) ~ a^(3gamma-1) exp(-lambda^alpha |a^3 - a0^3|^alpha)  params alpha, gamma, lambda, a0
          (u = a^3 follows Eq. 8 with f0 = a0^3, which is how it is integrated).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, stats

NA_FEW = "n/a (too few points)"


# ---------------------------------------------------------------------------------------------
# Result type


@dataclass
class FitResult:
    """Outcome of one fit.  ``values``/``stderr``/``ci_low``/``ci_high`` map name -> float."""

    law: str
    names: list
    values: dict = field(default_factory=dict)
    stderr: dict = field(default_factory=dict)
    ci_low: dict = field(default_factory=dict)
    ci_high: dict = field(default_factory=dict)
    fixed: dict = field(default_factory=dict)
    n: int = 0
    dof: int = 0
    rss: float = float("nan")
    ok: bool = False
    message: str = ""
    cov: np.ndarray | None = None
    n_samples: int = 0
    warning: str = ""
    at_bound: list = field(default_factory=list)

    def __getitem__(self, k):
        if k in self.values:
            return self.values[k]
        return self.fixed[k]

    def get(self, k, default=float("nan")):
        if k in self.fixed:        # known whether or not the fit came off
            return self.fixed[k]
        if not self.ok:
            return default
        try:
            return self[k]
        except KeyError:
            return default

    def ci(self, k):
        return self.ci_low.get(k, float("nan")), self.ci_high.get(k, float("nan"))

    def half_width(self, k):
        lo, hi = self.ci(k)
        return 0.5 * (hi - lo)

    def contains(self, k, truth):
        lo, hi = self.ci(k)
        return bool(lo <= truth <= hi)

    def fmt(self, k, digits=4):
        """'value [lo, hi]' (or the message when the fit is not available)."""
        if k in self.fixed:
            return f"{_g(self.fixed[k], digits)} (fixed)"
        if not self.ok:
            return self.message or NA_FEW
        v = self.values[k]
        lo, hi = self.ci(k)
        tag = " (at bound)" if k in self.at_bound else ""
        if not (math.isfinite(lo) and math.isfinite(hi)):
            return f"{_g(v, digits)} [CI n/a]{tag}"
        return f"{_g(v, digits)} [{_g(lo, digits)}, {_g(hi, digits)}]{tag}"

    def rows(self, **extra):
        """CSV rows: one per parameter (fitted, then fixed)."""
        out = []
        for k in self.names:
            if not self.ok:
                out.append({**extra, "law": self.law, "parameter": k, "value": "",
                            "stderr": "", "ci95_low": "", "ci95_high": "", "n": self.n,
                            "dof": self.dof, "status": self.message or NA_FEW})
                continue
            out.append({**extra, "law": self.law, "parameter": k, "value": self.values[k],
                        "stderr": self.stderr[k], "ci95_low": self.ci_low[k],
                        "ci95_high": self.ci_high[k], "n": self.n, "dof": self.dof,
                        "status": "at bound" if k in self.at_bound else "ok"})
        for k, v in self.fixed.items():
            out.append({**extra, "law": self.law, "parameter": k, "value": v, "stderr": "",
                        "ci95_low": "", "ci95_high": "", "n": self.n, "dof": self.dof,
                        "status": "fixed"})
        return out


def _g(v, digits=4):
    if v is None or not math.isfinite(v):
        return "nan"
    return f"{v:.{digits}g}"


def _na(law, names, n, message=NA_FEW, fixed=None):
    return FitResult(law=law, names=list(names), n=int(n), dof=max(int(n) - len(names), 0),
                     ok=False, message=message, fixed=dict(fixed or {}))


def _finish(law, names, popt, pcov, n, rss, fixed=None, at_bound=()):
    dof = n - len(names)
    res = FitResult(law=law, names=list(names), n=int(n), dof=int(dof), rss=float(rss),
                    ok=True, fixed=dict(fixed or {}), cov=pcov)
    if at_bound:
        res.at_bound = [names[k] for k in at_bound]
        res.warning = ("at the bound of its range (ill-determined): "
                       + ", ".join(res.at_bound))
    t = stats.t.ppf(0.975, dof) if dof > 0 else float("inf")
    diag = np.diag(pcov) if pcov is not None else np.full(len(names), np.inf)
    for k, name in enumerate(names):
        v = float(popt[k])
        se = float(math.sqrt(diag[k])) if np.isfinite(diag[k]) and diag[k] >= 0 else float("inf")
        res.values[name] = v
        res.stderr[name] = se
        res.ci_low[name] = v - t * se
        res.ci_high[name] = v + t * se
    return res


def _curve_fit(f, x, y, p0, bounds, sigma=None, max_nfev=3000):
    """curve_fit that never warns or raises for an uncomputable covariance."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
        with np.errstate(invalid="ignore"):
            lo_in = np.where(np.isfinite(lo), lo + 1e-10 * (1 + np.abs(lo)), lo)
            hi_in = np.where(np.isfinite(hi), hi - 1e-10 * (1 + np.abs(hi)), hi)
        p0 = np.clip(np.asarray(p0, float), lo_in, hi_in)
        popt, pcov = optimize.curve_fit(f, x, y, p0=p0, bounds=(lo, hi), sigma=sigma,
                                        absolute_sigma=False, method="trf", max_nfev=max_nfev,
                                        x_scale="jac", ftol=1e-7, xtol=1e-7)
    r = (y - f(x, *popt)) / (1.0 if sigma is None else sigma)
    span = hi - lo
    tol = 1e-6 * np.where(np.isfinite(span), span, 1.0)
    at = [k for k in range(len(popt)) if (np.isfinite(lo[k]) and popt[k] - lo[k] <= tol[k])
          or (np.isfinite(hi[k]) and hi[k] - popt[k] <= tol[k])]
    return popt, pcov, float(r @ r), at


def _clean(*arrays):
    a = [np.asarray(v, float).ravel() for v in arrays]
    ok = np.ones(len(a[0]), bool)
    for v in a:
        ok &= np.isfinite(v)
    return [v[ok] for v in a]


def _offset_power_grid(d, y, exponents, positive=True):
    """Best (rss, c0, c1, e) of y = c0 + c1 d^e over the exponent grid, c0 and c1 by linear
    least squares (variable projection: the start of the nonlinear fits); with positive,
    only c1 > 0.  None if no exponent qualifies."""
    best = None
    ones = np.ones(len(d))
    for e in exponents:
        A = np.column_stack([ones, d ** e])
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        r = y - A @ coef
        s = r @ r
        if (coef[1] > 0 or not positive) and (best is None or s < best[0]):
            best = (s, coef[0], coef[1], e)
    return best


# ---------------------------------------------------------------------------------------------
# Eq. 3: Z - Zc = Z0 (rho - rhoc)^theta


def eq3(rho, rho_c, z_c, z_0, theta):
    return z_c + z_0 * np.maximum(np.asarray(rho, float) - rho_c, 0.0) ** theta


RHO_C_MIN = 0.5


def fit_eq3(rho, z, rho_c_min=RHO_C_MIN, rho_c=None):
    """Fit Eq. 3 with all four parameters free: rho_c in [rho_c_min, min(rho)) (default
    0.5, below random loose packing: no sphere packing jams there), theta in [0.05, 3].
    With ``rho_c`` given (e.g. the measured jamming density) it is fixed and Zc, Z0, theta
    are fitted to the points with rho >= rho_c.

    The start is the best point of a (rho_c, theta) grid where Zc, Z0 follow by linear least
    squares (variable projection), so the nonlinear fit does not depend on a guess.
    """
    if rho_c is not None:
        return _fit_eq3_fixed(rho, z, float(rho_c))
    names = ["rho_c", "Z_c", "Z_0", "theta"]
    rho, z = _clean(rho, z)
    n = len(rho)
    if n < len(names) + 1 or np.ptp(rho) <= 0:
        return _na("Eq. 3", names, n)
    rmin = rho.min()
    lo_rc = max(rmin - 0.4, 1e-3) if rho_c_min is None else min(rho_c_min, rmin - 1e-3)
    span = rmin - lo_rc
    offs = np.geomspace(1e-4 * max(span, 1e-3), span, 40)
    best = None
    for off in offs:
        b = _offset_power_grid(rho - (rmin - off), z, np.linspace(0.1, 2.5, 49))
        if b is not None and (best is None or b[0] < best[0]):
            best = (b[0], rmin - off, *b[1:])
    if best is None:
        return _na("Eq. 3", names, n, "n/a (Z does not increase with rho)")
    p0 = best[1:]
    bounds = ([lo_rc, -np.inf, 1e-9, 0.05], [rmin - 1e-9, np.inf, np.inf, 3.0])
    try:
        popt, pcov, rss, at = _curve_fit(eq3, rho, z, p0, bounds)
    except (RuntimeError, ValueError) as e:
        return _na("Eq. 3", names, n, f"n/a (fit failed: {e})")
    return _finish("Eq. 3", names, popt, pcov, n, rss, at_bound=at)


def _fit_eq3_fixed(rho, z, rho_c):
    names = ["Z_c", "Z_0", "theta"]
    fixed = {"rho_c": rho_c}
    rho, z = _clean(rho, z)
    if not math.isfinite(rho_c):
        return _na("Eq. 3", names, len(rho), "n/a (rho_c not finite)", fixed)
    keep = rho >= rho_c
    rho, z = rho[keep], z[keep]
    n = len(rho)
    if n < len(names) + 1 or np.ptp(rho) <= 0:
        return _na("Eq. 3", names, n, fixed=fixed)
    best = _offset_power_grid(rho - rho_c, z, np.linspace(0.05, 3.0, 120))
    if best is None:
        return _na("Eq. 3", names, n, "n/a (Z does not increase with rho)", fixed)

    def f(x, z_c, z_0, theta):
        return eq3(x, rho_c, z_c, z_0, theta)

    try:
        popt, pcov, rss, at = _curve_fit(f, rho, z, best[1:],
                                         ([-np.inf, 1e-9, 0.05], [np.inf, np.inf, 3.0]))
    except (RuntimeError, ValueError) as e:
        return _na("Eq. 3", names, n, f"n/a (fit failed: {e})", fixed)
    return _finish("Eq. 3", names, popt, pcov, n, rss, fixed, at)


# ---------------------------------------------------------------------------------------------
# Eq. 5: N - Nc = N0 (Z - Zc)^eps, Zc fixed


def eq5(z, n_c, n_0, eps, z_c):
    return n_c + n_0 * np.maximum(np.asarray(z, float) - z_c, 0.0) ** eps


def fit_eq5(z, nbar, z_c):
    names = ["N_c", "N_0", "epsilon"]
    z, nbar = _clean(z, nbar)
    if not math.isfinite(z_c):
        return _na("Eq. 5", names, len(z), "n/a (no Z_c from Eq. 3)", {"Z_c": z_c})
    keep = z > z_c
    z, nbar = z[keep], nbar[keep]
    n = len(z)
    if n < len(names) + 1 or np.ptp(z) <= 0:
        return _na("Eq. 5", names, n, fixed={"Z_c": z_c})
    best = _offset_power_grid(z - z_c, nbar, np.linspace(0.1, 4.0, 79), positive=False)

    def f(x, a, b, c):
        return eq5(x, a, b, c, z_c)

    bounds = ([-np.inf, -np.inf, 0.02], [np.inf, np.inf, 8.0])
    try:
        popt, pcov, rss, at = _curve_fit(f, z, nbar, best[1:], bounds)
    except (RuntimeError, ValueError) as e:
        return _na("Eq. 5", names, n, f"n/a (fit failed: {e})", {"Z_c": z_c})
    return _finish("Eq. 5", names, popt, pcov, n, rss, {"Z_c": z_c}, at)


# ---------------------------------------------------------------------------------------------
# Eq. 6 / 7: pressures


def eq6(rho, rho_c, k_h, beta_h, k_nl=0.0, beta_nl=2.0):
    d = np.maximum(np.asarray(rho, float) - rho_c, 0.0)
    return k_h * d ** beta_h + k_nl * d ** beta_nl


def eq7_k_h(E, nu):
    """Eq. 7: K_H = E / (2 pi (1 - nu^2)) (MPa); beta_H = 3/2."""
    return E / (2.0 * math.pi * (1.0 - nu * nu))


def _power_fit(d, y, beta_lo, beta_hi):
    """Best (K, beta) of y = K d^beta on a beta grid (K by linear least squares)."""
    best = None
    for b in np.linspace(beta_lo, beta_hi, 200):
        x = d ** b
        xx = x @ x
        if xx <= 0:
            continue
        k = (x @ y) / xx
        r = y - k * x
        if best is None or r @ r < best[0]:
            best = (r @ r, k, b)
    return best


def fit_eq6_hertz(rho, sigma, rho_c):
    """Eq. 6 Hertz term only: sigma = K_H (rho - rho_c)^beta_H, rho_c fixed."""
    names = ["K_H", "beta_H"]
    rho, sigma = _clean(rho, sigma)
    if not math.isfinite(rho_c):
        return _na("Eq. 6 (Hertz)", names, len(rho), "n/a (no rho_c from Eq. 3)",
                   {"rho_c": rho_c})
    keep = rho > rho_c
    rho, sigma = rho[keep], sigma[keep]
    n = len(rho)
    if n < len(names) + 1 or np.ptp(rho) <= 0:
        return _na("Eq. 6 (Hertz)", names, n, fixed={"rho_c": rho_c})
    d = rho - rho_c
    best = _power_fit(d, sigma, 0.2, 5.0)

    def f(x, k, b):
        return k * (x - rho_c) ** b

    try:
        popt, pcov, rss, at = _curve_fit(f, rho, sigma, best[1:], ([-np.inf, 0.05], [np.inf, 10.0]))
    except (RuntimeError, ValueError) as e:
        return _na("Eq. 6 (Hertz)", names, n, f"n/a (fit failed: {e})", {"rho_c": rho_c})
    return _finish("Eq. 6 (Hertz)", names, popt, pcov, n, rss, {"rho_c": rho_c}, at)


def fit_eq6_free(rho, sigma, rho_c_min=RHO_C_MIN):
    """Diagnostic, not the paper's procedure: sigma = K_H (rho - rho_c)^beta_H with rho_c
    free too (the pressure's own jamming density), params rho_c, K_H, beta_H."""
    names = ["rho_c", "K_H", "beta_H"]
    rho, sigma = _clean(rho, sigma)
    n = len(rho)
    if n < len(names) + 1 or np.ptp(rho) <= 0:
        return _na("Eq. 6 (rho_c free)", names, n)
    rmin = rho.min()
    lo_rc = min(rho_c_min, rmin - 1e-3)
    best = None
    for rc in np.linspace(lo_rc, rmin - 1e-4 * (rmin - lo_rc), 60):
        b = _power_fit(rho - rc, sigma, 0.2, 5.0)
        if b is not None and (best is None or b[0] < best[0]):
            best = (b[0], rc, b[1], b[2])
    if best is None:
        return _na("Eq. 6 (rho_c free)", names, n, "n/a (fit failed)")

    def f(x, rc, k, b):
        return k * np.maximum(x - rc, 0.0) ** b

    try:
        popt, pcov, rss, at = _curve_fit(f, rho, sigma, best[1:],
                                         ([lo_rc, -np.inf, 0.05], [rmin - 1e-9, np.inf, 10.0]))
    except (RuntimeError, ValueError) as e:
        return _na("Eq. 6 (rho_c free)", names, n, f"n/a (fit failed: {e})")
    return _finish("Eq. 6 (rho_c free)", names, popt, pcov, n, rss, at_bound=at)


def fit_eq6_nonlocal(rho, sigma, rho_c, k_h, beta_h):
    """Eq. 6 with K_H, beta_H fixed (from a Hertz run): fit K_NL, beta_NL."""
    names = ["K_NL", "beta_NL"]
    fixed = {"rho_c": rho_c, "K_H": k_h, "beta_H": beta_h}
    rho, sigma = _clean(rho, sigma)
    if not all(math.isfinite(v) for v in (rho_c, k_h, beta_h)):
        return _na("Eq. 6 (nonlocal)", names, len(rho),
                   "n/a (no rho_c or Hertz K_H, beta_H)", fixed)
    keep = rho > rho_c
    rho, sigma = rho[keep], sigma[keep]
    n = len(rho)
    if n < len(names) + 1 or np.ptp(rho) <= 0:
        return _na("Eq. 6 (nonlocal)", names, n, fixed=fixed)
    d = rho - rho_c
    resid = sigma - k_h * d ** beta_h
    best = _power_fit(d, resid, 0.5, 6.0)

    def f(x, k, b):
        dd = x - rho_c
        return k_h * dd ** beta_h + k * dd ** b

    try:
        popt, pcov, rss, at = _curve_fit(f, rho, sigma, best[1:], ([-np.inf, 0.1], [np.inf, 12.0]))
    except (RuntimeError, ValueError) as e:
        return _na("Eq. 6 (nonlocal)", names, n, f"n/a (fit failed: {e})", fixed)
    return _finish("Eq. 6 (nonlocal)", names, popt, pcov, n, rss, fixed, at)


# ---------------------------------------------------------------------------------------------
# Eq. 8-11: densities


def pp_reduction(alpha):
    """Eq. 9: (f0, lambda) of the particle-particle law."""
    return math.sqrt(max(alpha - 1.0, 0.0)), math.sqrt(alpha) - 0.5


def pw_reduction(alpha):
    """Eq. 10: (f0, gamma) of the particle-wall law."""
    return alpha - 1.0, 1.0


_S_GRID = {}


def _pow0(u, e):
    """u**e with 0**0 = 1 and 0**e = 0 for e > 0 (u >= 0)."""
    if e == 0:
        return np.ones_like(u)
    return np.where(u > 0, u, 0.0) ** e


def _grid(gamma, umax, m=2000):
    """Grid on [0, umax] dense enough near 0 for u^(gamma-1) (gamma < 1): u = umax s^(1/g)."""
    s = _S_GRID.get(m)
    if s is None:
        s = _S_GRID[m] = np.linspace(0.0, 1.0, m)
    g = min(gamma, 1.0)
    return umax * s ** (1.0 / g), g


def _eq8_cdf_table(alpha, gamma, lam, f0, umax):
    """(grid u, normalised CDF on u) of the Eq. 8 density on [0, umax]."""
    u, g = _grid(gamma, umax)
    # substitute t = u^g: u^(gamma-1) du = u^(gamma-g) dt / g, smooth in t
    t = u ** g
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        expo = -(lam ** alpha) * np.abs(u - f0) ** alpha
        h = np.exp(np.maximum(expo, -745.0)) * _pow0(u, gamma - g)
    h[~np.isfinite(h)] = 0.0
    c = np.concatenate([[0.0], np.cumsum(0.5 * (h[1:] + h[:-1]) * np.diff(t))])
    tot = c[-1]
    if not (tot > 0 and math.isfinite(tot)):
        return u, None
    return u, c / tot


def _umax(alpha, lam, f0, data_max=None):
    """Upper end of the integration grid: beyond it the density is below exp(-40) of its
    scale (the data range does not matter: the CDF is 1 past the grid)."""
    lam = max(lam, 1e-6)
    width = (40.0 ** (1.0 / alpha)) / lam
    return max(f0, 0.0) + width


def _eq8_norm(alpha, gamma, lam, f0, umax):
    u, g = _grid(gamma, umax)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        h = np.exp(np.maximum(-(lam ** alpha) * np.abs(u - f0) ** alpha, -745.0)) \
            * _pow0(u, gamma - g)
    return np.trapz(h, u ** g) / g


def eq8_pdf(f, alpha, gamma, lam, f0, power=1.0, upper=None):
    """Normalised density of Eq. 8 (power=1) or Eq. 11 (power=3, f0 = a0^3) at f > 0."""
    f = np.asarray(f, float)
    top = upper if upper is not None else np.max(f, initial=1.0)
    norm = _eq8_norm(alpha, gamma, lam, f0, _umax(alpha, lam, f0, top ** power))
    x = np.maximum(f, 1e-300)
    u = x ** power
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        pu = u ** (gamma - 1.0) * np.exp(-(lam ** alpha) * np.abs(u - f0) ** alpha) / norm
        return pu * power * x ** (power - 1.0)


def eq8_sample(rng, n, alpha, gamma, lam, f0, power=1.0):
    """n samples of Eq. 8 (or, power=3, of the contact-radius law Eq. 11) by inverse CDF."""
    umax = _umax(alpha, lam, f0, 1.0)
    u, cdf = _eq8_cdf_table(alpha, gamma, lam, f0, umax)
    q = rng.random(n)
    keep = np.concatenate([[True], np.diff(cdf) > 0])
    x = np.interp(q, cdf[keep], u[keep])
    return x ** (1.0 / power)


def _bin_probs(edges_pow, alpha, gamma, lam, f0, data_max_pow):
    umax = _umax(alpha, lam, f0, data_max_pow)
    u, cdf = _eq8_cdf_table(alpha, gamma, lam, f0, umax)
    if cdf is None:
        return np.full(len(edges_pow) - 1, 1e-300)
    c = np.interp(edges_pow, u, cdf, right=1.0)
    return np.maximum(np.diff(c), 0.0)


def histogram(samples, bins=None):
    """(edges, counts) of positive samples on [0, max]; bins ~ 2 n^(1/3), 8..60."""
    x = np.asarray(samples, float)
    x = x[np.isfinite(x) & (x > 0)]
    if bins is None:
        bins = int(np.clip(2.0 * len(x) ** (1.0 / 3.0), 8, 60))
    top = x.max() * (1.0 + 1e-9) if len(x) else 1.0
    counts, edges = np.histogram(x, bins=bins, range=(0.0, top))
    return edges, counts


def _fit_density(law, names, samples, unpack, p0_grid, bounds, power=1.0, fixed=None,
                 bins=None, min_samples=20):
    x = np.asarray(samples, float)
    x = x[np.isfinite(x) & (x > 0)]
    n_s = len(x)
    if n_s < min_samples:
        res = _na(law, names, n_s, fixed=fixed)
        res.n = n_s
        return res
    edges, counts = histogram(x, bins)
    ep = edges ** power
    dmax = ep[-1]
    y = counts / n_s
    nb = len(y)
    if nb < len(names) + 2:
        return _na(law, names, nb, fixed=fixed)

    def f(_xx, *p):
        return _bin_probs(ep, *unpack(p), dmax)

    # start: best point of a parameter grid (chi-square with Poisson errors of observed counts)
    sig0 = np.sqrt(np.maximum(counts, 1.0)) / n_s
    best = None
    for p in p0_grid:
        r = (y - f(None, *p)) / sig0
        s = r @ r
        if math.isfinite(s) and (best is None or s < best[0]):
            best = (s, p)
    p = np.asarray(best[1], float)
    xs = np.arange(nb, dtype=float)
    try:
        sigma = sig0
        for _ in range(2):  # reweight with the expected counts (Pearson chi-square)
            p, pcov, rss, at = _curve_fit(f, xs, y, p, bounds, sigma=sigma)
            expected = f(None, *p) * n_s
            sigma = np.sqrt(np.maximum(expected, 0.5)) / n_s
    except (RuntimeError, ValueError) as e:
        return _na(law, names, nb, f"n/a (fit failed: {e})", fixed)
    res = _finish(law, names, p, pcov, nb, rss, fixed, at)
    res.n_samples = n_s
    return res


def fit_force_pp(fbar, bins=None):
    """Eq. 8 with the particle-particle reduction Eq. 9: params alpha (>= 1), gamma."""
    grid = [(a, g) for a in (1.0, 1.2, 1.4, 1.7, 2.0, 2.5) for g in (0.3, 0.6, 1.0, 1.5, 2.5)]

    def unpack(p):
        a, g = p
        f0, lam = pp_reduction(a)
        return a, g, lam, f0

    return _fit_density("Eq. 8+9 (PP)", ["alpha", "gamma"], fbar, unpack, grid,
                        ([1.0, 0.02], [6.0, 20.0]), bins=bins)


def fit_force_pw(fbar, bins=None):
    """Eq. 8 with the particle-wall reduction Eq. 10: params alpha, lambda (gamma = 1)."""
    grid = [(a, l) for a in (1.0, 1.3, 1.6, 2.0, 2.5) for l in (0.3, 0.6, 1.0, 1.5, 2.5)]

    def unpack(p):
        a, lam = p
        f0, g = pw_reduction(a)
        return a, g, lam, f0

    return _fit_density("Eq. 8+10 (PW)", ["alpha", "lambda"], fbar, unpack, grid,
                        ([0.3, 0.01], [6.0, 50.0]), fixed={"gamma": 1.0}, bins=bins)


def fit_eq8(fbar, bins=None):
    """Eq. 8 with all four parameters free: alpha, gamma, lambda, f0."""
    grid = [(a, g, l, f0) for a in (1.0, 1.5, 2.0) for g in (0.5, 1.0, 2.0)
            for l in (0.5, 1.0, 2.0) for f0 in (0.0, 0.5, 1.0)]
    return _fit_density("Eq. 8", ["alpha", "gamma", "lambda", "f0"], fbar, lambda p: tuple(p),
                        grid, ([0.3, 0.02, 0.01, -2.0], [6.0, 20.0, 50.0, 5.0]), bins=bins)


def fit_radius(abar, bins=None):
    """Eq. 11 on normalised contact radii: params alpha, gamma, lambda, a0."""
    grid = [(a, g, l, a0) for a in (1.0, 1.5, 2.0, 3.0) for g in (0.5, 1.0, 2.0)
            for l in (0.5, 1.0, 2.0) for a0 in (0.0, 0.8, 1.0)]

    def unpack(p):
        a, g, lam, a0 = p
        return a, g, lam, a0 ** 3

    return _fit_density("Eq. 11", ["alpha", "gamma", "lambda", "a0"], abar, unpack, grid,
                        ([0.3, 0.02, 0.01, 0.0], [8.0, 30.0, 50.0, 3.0]), power=3.0,
                        bins=bins)


def density_curve(res: FitResult, kind: str, upper: float, m=300):
    """(x, pdf) of a fitted density law for plotting; kind in pp, pw, eq8, radius."""
    x = np.linspace(upper / m, upper, m)
    if not res.ok:
        return x, np.full(m, np.nan)
    if kind == "pp":
        a, g = res["alpha"], res["gamma"]
        f0, lam = pp_reduction(a)
        return x, eq8_pdf(x, a, g, lam, f0, upper=upper)
    if kind == "pw":
        a, lam = res["alpha"], res["lambda"]
        f0, g = pw_reduction(a)
        return x, eq8_pdf(x, a, g, lam, f0, upper=upper)
    if kind == "eq8":
        return x, eq8_pdf(x, res["alpha"], res["gamma"], res["lambda"], res["f0"], upper=upper)
    if kind == "radius":
        return x, eq8_pdf(x, res["alpha"], res["gamma"], res["lambda"], res["a0"] ** 3,
                          power=3.0, upper=upper)
    raise ValueError(kind)
