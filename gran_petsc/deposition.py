"""Initial bed: ballistic deposition with restructuring in a cylindrical die.

Spheres are dropped one at a time at a random (x, y), fall along -z until they touch the bed,
then roll over their supports (steepest descent, frictionless) until they rest on three
supports, on two at the bottom of their rolling circle, on the floor, or wedged against the
die wall (Jullien & Meakin 1989, J. Colloid Interface Sci. 127, 265; Visscher & Bolsterli 1972).

Every move is along an analytic path -- a vertical line, a circle (rolling over one sphere or
over two), or the sphere/cylinder intersection curve (rolling over a sphere along the wall) --
and each next contact is a root on that path (closed form, or companion-matrix roots refined
by bisection), so contacts are tangent to rounding; moves whose roots are ill-conditioned are
re-checked by sampling (a safety net that never lets a sphere overlap).
Placed spheres live in a uniform cell grid; a drop looks only at cells around its path.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import nnls

from gran_petsc.errors import UserError

__all__ = ["DepositionError", "sample_radii", "ballistic_deposition"]

_FLOOR = -1
_WALL = -2
_TWO_PI = 2.0 * math.pi
# A sphere gives up after this many moves; it stays at its last (tangent, overlap-free) spot.
_MAX_EVENTS = 200
# ... or after this many consecutive moves of ~zero length (degenerate geometry, see _roll_*).
_MAX_STUCK = 12
_TOUCH = 1e-10          # contact tolerance on the gap, relative to the dropped radius
_MU_TOL = 1e-12         # multiplier below which a support is not carrying the sphere
_LEVEL = 1e-6           # contacts with n_z below this are level: a vertical fall leaves them
_IMMEDIATE = 1e-9       # an entry this close *before* the start angle means "entering now"


class DepositionError(UserError, ValueError):
    """Bad input to the bed generator; the message says what is allowed."""


# ----------------------------------------------------------------------------------------------
# Radii


def _finite(name, v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise DepositionError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(v):
        raise DepositionError(f"{name} must be finite, got {v}")
    return v


def sample_radii(count: int, radius: float, distribution: str = "mono", spread: float = 0.0,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """Radii (count,) > 0.

    "mono": all equal `radius`; "uniform": uniform in [radius(1-spread), radius(1+spread)],
    0 <= spread < 1; "lognormal": median `radius`, log-std `spread` > 0, truncated (by
    resampling) to [radius/3, 3 radius]. rng: a Generator or a seed; None means seed 0.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)):
        raise DepositionError(f"count must be a positive integer, got {count!r}")
    if count <= 0:
        raise DepositionError(f"count must be a positive integer, got {count}")
    radius = _finite("radius", radius)
    if radius <= 0:
        raise DepositionError(f"radius must be > 0, got {radius}")
    spread = _finite("spread", spread)
    rng = np.random.default_rng(0 if rng is None else rng)
    if distribution == "mono":
        if spread < 0:
            raise DepositionError(f"spread must be >= 0, got {spread}")
        return np.full(int(count), radius)
    if distribution == "uniform":
        if not 0.0 <= spread < 1.0:
            raise DepositionError(f"uniform radii need 0 <= spread < 1, got {spread}")
        return radius * (1.0 + spread * (2.0 * rng.random(int(count)) - 1.0))
    if distribution == "lognormal":
        if spread <= 0:
            raise DepositionError(f"lognormal radii need spread (log-std) > 0, got {spread}")
        out = np.empty(0)
        lo, hi = radius / 3.0, 3.0 * radius
        while out.size < count:
            draw = radius * np.exp(spread * rng.standard_normal(int(count)))
            out = np.concatenate([out, draw[(draw >= lo) & (draw <= hi)]])
        return out[:count]
    raise DepositionError(f"distribution must be one of 'mono', 'uniform', 'lognormal', "
                          f"got {distribution!r}")


# ----------------------------------------------------------------------------------------------
# Roots on paths


def _lin_entry(a0, a1, b1):
    """First angle in [0, 2pi) where f = a0 + a1 cos + b1 sin goes from >= 0 to < 0 (inf: never).

    f = a0 + R cos(phi - alpha) enters f < 0 at alpha + arccos(-a0/R). An entry just before 0
    (within _IMMEDIATE) is a contact being entered right now, so it maps to 0.
    """
    ratio = -a0 / np.hypot(a1, b1)         # callers run under np.errstate(all="ignore")
    ok = ratio > -1.0                      # NaN (R == 0) -> False
    phi = np.arctan2(b1, a1) + np.arccos(np.minimum(ratio, 1.0))
    phi = np.mod(phi, _TWO_PI)
    phi[phi > _TWO_PI - _IMMEDIATE] = 0.0
    phi[~ok] = np.inf
    return phi


def _lin_entry1(a0, a1, b1):
    """Scalar _lin_entry."""
    R = math.hypot(a1, b1)
    if R == 0.0 or -a0 / R <= -1.0:
        return math.inf
    phi = (math.atan2(b1, a1) + math.acos(min(-a0 / R, 1.0))) % _TWO_PI
    return 0.0 if phi > _TWO_PI - _IMMEDIATE else phi


def _trig2_roots(a0, a1, b1, a2, b2):
    """Roots (M, 4) in [0, 2pi), NaN-padded, of a0 + a1 cos + b1 sin + a2 cos2 + b2 sin2.

    With z = e^{i phi} it is a quartic in z (batched companion eigenvalues); rows whose
    second harmonic vanishes use the closed form. Callers refine them (_bracket_entry).
    """
    a0, a1, b1, a2, b2 = (np.atleast_1d(np.asarray(v, float)) for v in (a0, a1, b1, a2, b2))
    M = a0.size
    out = np.full((M, 4), np.nan)
    c4 = 0.5 * (a2 - 1j * b2)
    scale = np.maximum.reduce([np.abs(a0), np.hypot(a1, b1), np.hypot(a2, b2)])
    quart = np.abs(c4) > 1e-13 * scale
    if quart.any():
        q = np.stack([0.5 * (a1 - 1j * b1), a0 + 0j, 0.5 * (a1 + 1j * b1),
                      0.5 * (a2 + 1j * b2)], axis=1)[quart] / c4[quart, None]
        comp = np.zeros((q.shape[0], 4, 4), complex)
        comp[:, 0, :] = -q
        comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
        z = np.linalg.eigvals(comp)
        ang = np.mod(np.angle(z), _TWO_PI)
        ang[np.abs(np.abs(z) - 1.0) > 1e-4] = np.nan
        out[quart] = ang
    lin = ~quart
    if lin.any():
        R = np.hypot(a1[lin], b1[lin])
        ratio = -a0[lin] / R
        al = np.arctan2(b1[lin], a1[lin])
        be = np.arccos(np.minimum(np.maximum(ratio, -1.0), 1.0))
        good = np.abs(ratio) <= 1.0 + 1e-12
        out[lin, 0] = np.where(good, np.mod(al + be, _TWO_PI), np.nan)
        out[lin, 1] = np.where(good, np.mod(al - be, _TWO_PI), np.nan)
    return out


def _bracket_entry(f_vec, f_one, roots, lo, hi, eps):
    """First parameter in [lo, hi] where f (feasible: f > -eps) turns infeasible, or inf.

    roots (M, k): approximate roots (NaN-padded), exact to ~1e-8 at worst (double roots).
    Each is bracketed within +-1e-6 and the first bracket with a feasible -> infeasible change
    is bisected with f_one(row, x); the feasible end is returned, so nothing ever overlaps.
    f_vec(x) evaluates rows of x (M, k); eps (M, 1).
    """
    roots = np.mod(roots + math.pi, _TWO_PI) - math.pi          # (-pi, pi]: paths start at >= 0
    a = np.minimum(np.maximum(roots - 1e-6, lo), hi)
    c = np.minimum(np.maximum(roots, lo), hi)
    b = np.minimum(np.maximum(roots + 1e-6, lo), hi)
    fa, fc, fb = f_vec(a) > -eps, f_vec(c) > -eps, f_vec(b) > -eps
    first = fa & ~fc
    second = ~first & fc & ~fb
    start = np.where(first, a, np.where(second, c, np.inf)).ravel()   # NaN compares False
    end = np.where(first, c, b).ravel()
    k0 = int(np.argmin(start))
    if not math.isfinite(start[k0]):
        return math.inf
    best = math.inf
    # Every bracket that may hold the first root (it starts before the earliest bracket end).
    for k in np.flatnonzero(start <= end[np.isfinite(start)].min()):
        row = int(k) // roots.shape[1]
        x0, x1, e = float(start[k]), float(end[k]), float(eps[row, 0])
        for _ in range(60):
            xm = 0.5 * (x0 + x1)
            if xm <= x0 or xm >= x1:
                break
            if f_one(row, xm) > -e:
                x0 = xm
            else:
                x1 = xm
        best = min(best, x0)
    return best


# ----------------------------------------------------------------------------------------------
# Cell grid of placed spheres


class _Grid:
    """Uniform cells of side h holding sphere ids (-1 = empty slot); grows in z and depth."""

    def __init__(self, x0, y0, z0, h, nx, ny, nz, cap=8):
        self.x0, self.y0, self.z0, self.h = x0, y0, z0, h
        self.nx, self.ny, self.nz = nx, ny, nz
        self.cells = np.full((nx, ny, nz, cap), -1, np.int32)
        self.count = np.zeros((nx, ny, nz), np.int32)

    def _ix(self, v, v0, n):
        return min(max(int(math.floor((v - v0) / self.h)), 0), n - 1)

    def insert(self, i, p):
        ix = self._ix(p[0], self.x0, self.nx)
        iy = self._ix(p[1], self.y0, self.ny)
        iz = max(int(math.floor((p[2] - self.z0) / self.h)), 0)
        if iz >= self.nz:
            grow = max(iz + 1 - self.nz, self.nz)
            self.cells = np.concatenate(
                [self.cells, np.full((self.nx, self.ny, grow, self.cells.shape[3]), -1,
                                     np.int32)], axis=2)
            self.count = np.concatenate(
                [self.count, np.zeros((self.nx, self.ny, grow), np.int32)], axis=2)
            self.nz += grow
        k = self.count[ix, iy, iz]
        if k == self.cells.shape[3]:
            self.cells = np.concatenate([self.cells, np.full(self.cells.shape, -1, np.int32)],
                                        axis=3)
        self.cells[ix, iy, iz, k] = i
        self.count[ix, iy, iz] = k + 1

    def query(self, lo, hi):
        """Ids of spheres whose centre cell meets the box [lo, hi] (any may be outside it)."""
        h = self.h
        ix0 = max(int(math.floor((lo[0] - self.x0) / h)), 0)
        ix1 = min(int(math.floor((hi[0] - self.x0) / h)), self.nx - 1)
        iy0 = max(int(math.floor((lo[1] - self.y0) / h)), 0)
        iy1 = min(int(math.floor((hi[1] - self.y0) / h)), self.ny - 1)
        iz0 = 0 if lo[2] == -math.inf else max(int(math.floor((lo[2] - self.z0) / h)), 0)
        iz1 = self.nz - 1 if hi[2] == math.inf else \
            min(int(math.floor((hi[2] - self.z0) / h)), self.nz - 1)
        if ix1 < ix0 or iy1 < iy0 or iz1 < iz0:
            return np.empty(0, np.int32)
        block = self.cells[ix0:ix1 + 1, iy0:iy1 + 1, iz0:iz1 + 1].ravel()
        return block[block >= 0]


# ----------------------------------------------------------------------------------------------
# Deposition


class _Depositor:
    def __init__(self, radii, die_radius, floor_z, center, rng, max_height):
        self.radii = radii
        self.Rc = die_radius
        self.fz = floor_z
        self.cx, self.cy = center
        self.rng = rng
        self.max_height = max_height
        self.rmax = float(radii.max())
        n = radii.size
        self.X = np.empty((n, 3))
        h = 2.0 * self.rmax
        nxy = int(math.ceil(2.0 * die_radius / h)) + 1
        # Initial depth: the bed at packing fraction 0.5; the grid grows if needed.
        height = float(np.sum(4.0 / 3.0 * math.pi * radii**3)) / (0.5 * math.pi * die_radius**2)
        nz = max(int(math.ceil(height / h)) + 2, 4)
        self.grid = _Grid(self.cx - die_radius, self.cy - die_radius, floor_z, h, nxy, nxy, nz)
        self.stats = {"capped": 0, "stuck": 0, "events": 0, "rescued": 0}

    # -- geometry helpers --------------------------------------------------------------------

    def _candidates(self, lo, hi):
        ids = self.grid.query(lo, hi)
        return ids, self.X[ids], self.radii[ids]

    def _touching(self, p, r, ids, C, Rk):
        """Contacts at p (ids, _FLOOR, _WALL) and their unit normals (toward the sphere)."""
        tol = _TOUCH * r
        d = p - C
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        sel = dist - (r + Rk) <= tol
        contacts = ids[sel].tolist()
        normals = list(d[sel] / dist[sel, None])
        if p[2] - self.fz - r <= tol:
            contacts.append(_FLOOR)
            normals.append(np.array([0.0, 0.0, 1.0]))
        hx, hy = p[0] - self.cx, p[1] - self.cy
        rh = math.hypot(hx, hy)
        if self.Rc - r - rh <= tol and rh > 0.0:
            contacts.append(_WALL)
            normals.append(np.array([-hx / rh, -hy / rh, 0.0]))
        return contacts, normals

    @staticmethod
    def _kkt(normals):
        """Supports that keep carrying the sphere, and whether it is at rest on three.

        Frictionless quasi-static motion: the sphere moves along d, the projection of -e_z on
        the cone {d : n_k.d >= 0} of the contact normals n_k; d = -e_z + sum mu_k n_k with
        mu >= 0, mu_k (n_k.d) = 0, and the supports with mu_k > 0 stay in contact. With a few
        contacts the active set is found by enumeration (exact, handles opposite normals).
        Returns (indices, stable); () means a free fall, and equilibria on <= 2 supports are
        left to the roll (a top is unstable, the bottom of a circle is not).
        """
        ns = [(float(n[0]), float(n[1]), float(n[2])) for n in normals]
        k = len(ns)
        if all(n[2] <= _LEVEL for n in ns):
            return (), False
        dot = [[a[0] * b[0] + a[1] * b[1] + a[2] * b[2] for b in ns] for a in ns]
        for i in range(k):                   # resting on three: e_z = N mu, mu >= 0
            for j in range(i + 1, k):
                for m in range(j + 1, k):
                    a, b, c = ns[i], ns[j], ns[m]
                    bc = (b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2],
                          b[0] * c[1] - b[1] * c[0])
                    det = a[0] * bc[0] + a[1] * bc[1] + a[2] * bc[2]
                    if abs(det) < 1e-9:
                        continue
                    # Cramer with e_z: mu_a = (b x c)_z / det, cyclic
                    mu = (bc[2] / det, (c[0] * a[1] - c[1] * a[0]) / det,
                          (a[0] * b[1] - a[1] * b[0]) / det)
                    if min(mu) >= -1e-12:
                        return (i, j, m), True
        best, best_norm = None, math.inf
        subsets = [((i,), (ns[i][2],)) for i in range(k) if ns[i][2] > _MU_TOL]
        for i in range(k):
            for j in range(i + 1, k):
                c = dot[i][j]
                g = 1.0 - c * c
                if g < 1e-12:                # parallel or opposite: no pair motion
                    continue
                mi = (ns[i][2] - c * ns[j][2]) / g
                mj = (ns[j][2] - c * ns[i][2]) / g
                if mi > _MU_TOL and mj > _MU_TOL:
                    subsets.append(((i, j), (mi, mj)))
        for tol in (1e-9, 1e-6):             # strict, then lenient for near-opposite normals
            for idx, mu in subsets:
                d = [sum(m * ns[q][t] for m, q in zip(mu, idx)) for t in range(3)]
                norm = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)     # |d + e_z|
                d[2] -= 1.0
                # ties go to fewer supports (singles come first)
                if norm < best_norm - 1e-12 and all(
                        n[0] * d[0] + n[1] * d[1] + n[2] * d[2] >= -tol for n in ns):
                    best, best_norm = idx, norm
            if best is not None:
                return best, False
        # Degenerate normals (tolerances): least-squares multipliers, keep the two largest.
        N = np.array(ns).T
        mu = nnls(np.vstack([N, 1e-8 * np.eye(k)]), np.r_[0.0, 0.0, 1.0, np.zeros(k)])[0]
        active = np.flatnonzero(mu > _MU_TOL)
        return tuple(active[np.argsort(-mu[active])[:2]]), False

    def _random_unit(self):
        a = self.rng.random() * _TWO_PI
        return math.cos(a), math.sin(a)

    # -- moves ---------------------------------------------------------------------------------

    def _fall(self, p, r, exclude):
        """Vertical fall from p (z may be inf); returns the new position."""
        x, y, z = p
        reach = r + self.rmax
        ids, C, Rk = self._candidates((x - reach, y - reach, -math.inf),
                                      (x + reach, y + reach, z + reach))
        D = r + Rk
        dh2 = (C[:, 0] - x) ** 2 + (C[:, 1] - y) ** 2
        ok = dh2 < D * D
        for e in exclude:
            ok &= ids != e
        zc = C[:, 2] + np.sqrt(np.maximum(D * D - dh2, 0.0))
        ok &= zc <= z + _TOUCH * r          # spheres above us are not in the way
        znew = self.fz + r
        if ok.any():
            znew = max(znew, float(zc[ok].max()))
        return np.array([x, y, znew]), (ids, C, Rk)

    def _circle_event(self, m, rho, e1, e2, r, ids, C, Rk, skip, phi_max):
        """First contact angle in [0, phi_max] on p = m + rho(cos e1 + sin e2) (inf: none)."""
        best = math.inf
        if ids.size:
            keep = np.ones(ids.size, bool)
            for s in skip:
                keep &= ids != s
            wk = m - C[keep]
            a0 = np.einsum("ij,ij->i", wk, wk) + rho * rho - (r + Rk[keep]) ** 2
            phi = _lin_entry(a0, 2.0 * rho * (wk @ e1), 2.0 * rho * (wk @ e2))
            if phi.size:
                best = float(phi.min())
        # Floor: m_z + rho(cos e1z + sin e2z) >= floor_z + r.
        best = min(best, _lin_entry1(m[2] - self.fz - r, rho * e1[2], rho * e2[2]))
        # Wall: W^2 - |g + rho(cos e1h + sin e2h)|^2 >= 0, a 2nd-order trig polynomial.
        W = self.Rc - r
        gx, gy = m[0] - self.cx, m[1] - self.cy
        if math.hypot(gx, gy) + rho > W - _TOUCH * r:
            g = np.array([gx, gy])
            e1h, e2h = e1[:2], e2[:2]
            s11, s22, s12 = e1h @ e1h, e2h @ e2h, e1h @ e2h
            a0 = W * W - g @ g - 0.5 * rho * rho * (s11 + s22)
            a1, b1 = -2.0 * rho * (g @ e1h), -2.0 * rho * (g @ e2h)
            a2, b2 = -0.5 * rho * rho * (s11 - s22), -rho * rho * s12
            ang = _trig2_roots(a0, a1, b1, a2, b2)

            def f_vec(x):
                return (a0 + a1 * np.cos(x) + b1 * np.sin(x) + a2 * np.cos(2 * x)
                        + b2 * np.sin(2 * x))

            def f_one(_, x):
                px = m[0] + rho * (math.cos(x) * e1[0] + math.sin(x) * e2[0]) - self.cx
                py = m[1] + rho * (math.cos(x) * e1[1] + math.sin(x) * e2[1]) - self.cy
                return W * W - px * px - py * py

            best = min(best, _bracket_entry(f_vec, f_one, ang, 0.0, phi_max,
                                            np.array([[1e-14 * W * W]])))
            # The quartic is poorly scaled when W << rho: re-check the move against the wall.
            t_end = min(best, phi_max)
            if t_end > 0.0:
                def pos_vec(t):
                    return m + rho * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)

                t_ok = self._first_overlap(pos_vec, np.linspace(0.0, t_end, 17), r,
                                           np.empty((0, 3)), np.empty(0), wall=True)[0]
                if t_ok < t_end:
                    best = t_ok
        return best if best <= phi_max else math.inf

    def _circle_box(self, m, rho, r):
        reach = rho + r + self.rmax
        return (m[0] - reach, m[1] - reach, m[2] - reach), (m[0] + reach, m[1] + reach,
                                                            m[2] + reach)

    def _roll1(self, p, r, s):
        """Roll over sphere s in the vertical plane, down to its equator."""
        c = self.X[s]
        D = r + self.radii[s]
        e1 = p - c
        e1 /= math.sqrt(e1 @ e1)
        t = np.array([0.0, 0.0, -1.0]) + e1[2] * e1
        nt = math.sqrt(t @ t)
        if nt < 1e-12:                       # balanced on top: unstable, pick a direction
            ux, uy = self._random_unit()
            e2 = np.array([ux, uy, 0.0])
        else:
            e2 = t / nt
        phi_end = math.atan2(max(e1[2], 0.0), -e2[2])
        ids, C, Rk = self._candidates(*self._circle_box(c, D, r))
        phi = self._circle_event(c, D, e1, e2, r, ids, C, Rk, (s,), phi_end)
        status = "event" if phi <= phi_end else "detach"
        phi = min(phi, phi_end)
        return c + D * (math.cos(phi) * e1 + math.sin(phi) * e2), status, (ids, C, Rk)

    def _roll2(self, p, r, a, b):
        """Roll over spheres a and b along their intersection circle."""
        ca, cb = self.X[a], self.X[b]
        Da, Db = r + self.radii[a], r + self.radii[b]
        w = cb - ca
        L = math.sqrt(w @ w)
        w /= L
        t = (Da * Da - Db * Db + L * L) / (2.0 * L)
        rho2 = Da * Da - t * t
        if rho2 <= 0.0:                      # squeezed in line between a and b
            return p, "stable", None
        rho = math.sqrt(rho2)
        m = ca + t * w
        v = p - m
        v -= (v @ w) * w
        nv = math.sqrt(v @ v)
        if nv == 0.0:
            return p, "stable", None
        e1 = v / nv
        e2 = np.array([w[1] * e1[2] - w[2] * e1[1], w[2] * e1[0] - w[0] * e1[2],
                       w[0] * e1[1] - w[1] * e1[0]])
        if e2[2] > 0.0:
            e2 = -e2
        if abs(e2[2]) < 1e-12:
            if e1[2] <= 1e-12:               # bottom of the circle (or a level circle)
                return m + rho * e1, "stable", None
            if self.rng.random() < 0.5:      # top of the circle: unstable, pick a side
                e2 = -e2
        phi_end = math.atan2(e2[2], e1[2]) + math.pi      # lowest point of the circle
        # Multipliers (up to the positive factor 1/(1-c^2)), c = n_a.n_b is constant on the
        # circle: lambda_a ~ n_az - c n_bz; a support whose lambda turns negative lets go.
        cab = (Da * Da + Db * Db - L * L) / (2.0 * Da * Db)
        lam = []
        for (ci, Di), (cj, Dj) in (((ca, Da), (cb, Db)), ((cb, Db), (ca, Da))):
            k = rho * (1.0 / Di - cab / Dj)
            lam.append((m[2] - ci[2]) / Di - cab * (m[2] - cj[2]) / Dj)
            lam.append(k * e1[2])
            lam.append(k * e2[2])
        phi_a, phi_b = _lin_entry1(*lam[:3]), _lin_entry1(*lam[3:])
        if min(phi_a, phi_b) < 1e-12:        # a support is letting go right here
            return self._roll1(p, r, b if phi_a <= phi_b else a)
        phi_lam = min(phi_a, phi_b)
        phi_max = min(phi_end, phi_lam)
        ids, C, Rk = self._candidates(*self._circle_box(m, rho, r))
        phi = self._circle_event(m, rho, e1, e2, r, ids, C, Rk, (a, b), phi_max)
        if phi <= phi_max:
            status = "event"
        else:
            phi = phi_max
            status = "event" if phi_lam < phi_end else "stable"
        return m + rho * (math.cos(phi) * e1 + math.sin(phi) * e2), status, (ids, C, Rk)

    def _roll_wall(self, p, r, s):
        """Roll over sphere s while sliding down the die wall (sphere/cylinder curve).

        psi = angle about the die axis; tau = |psi - psi_s| grows as the sphere descends:
        p = axis + W e(psi) + (c_z + sqrt(Q)) e_z, Q(tau) = Q0 + 2 W G cos(tau).
        """
        c = self.X[s]
        D = r + self.radii[s]
        W = self.Rc - r
        gx, gy = c[0] - self.cx, c[1] - self.cy
        G = math.hypot(gx, gy)
        if G < 1e-12 * self.Rc:              # support on the axis: level circle, neutral
            return p, "stable", None
        psis = math.atan2(gy, gx)
        sig = math.atan2(p[1] - self.cy, p[0] - self.cx) - psis
        sig = (sig + math.pi) % _TWO_PI - math.pi
        if abs(sig) < 1e-12:                 # top of the curve: unstable, pick a side
            sign = 1.0 if self.rng.random() < 0.5 else -1.0
            tau0 = 0.0
        else:
            sign = math.copysign(1.0, sig)
            tau0 = abs(sig)
        Q0 = D * D - W * W - G * G
        gam = 2.0 * W * G
        cos_end = -Q0 / gam
        if cos_end <= -1.0:                  # stays above the support: lowest point at pi
            tau_end = math.pi                # (level there if Q(pi) ~ 0: it lets go)
            end = "stable" if Q0 - gam > (1e-6 * r) ** 2 else "detach"
        else:
            tau_end, end = math.acos(min(cos_end, 1.0)), "detach"
        if p[2] - c[2] < 1e-6 * r:           # at the end already: level with the support
            return p, "detach", None
        best = math.inf

        # Height above the support from the horizontal distance h: (D - h)(D + h) keeps
        # precision where the curve turns vertical (h -> D), unlike Q0 + gam cos(tau).
        def pos(tau):
            psi = psis + sign * tau
            ex, ey = math.cos(psi), math.sin(psi)
            h = math.hypot(W * ex - gx, W * ey - gy)
            S = math.sqrt(max((D - h) * (D + h), 0.0))
            return np.array([self.cx + W * ex, self.cy + W * ey, c[2] + S])

        def pos_vec(t):
            psi = psis + sign * t
            ex, ey = np.cos(psi), np.sin(psi)
            h = np.hypot(W * ex - gx, W * ey - gy)
            S = np.sqrt(np.maximum((D - h) * (D + h), 0.0))
            return np.column_stack([self.cx + W * ex, self.cy + W * ey, c[2] + S])

        # Floor: c_z + sqrt(Q) = floor_z + r.
        hf = self.fz + r - c[2]
        if hf > 0.0:
            cf = (hf * hf - Q0) / gam
            if -1.0 <= cf <= 1.0:
                best = max(math.acos(cf), tau0)
        reach = D + r + self.rmax
        ids, C, Rk = self._candidates((c[0] - reach, c[1] - reach, c[2] - reach),
                                      (c[0] + reach, c[1] + reach, c[2] + reach))
        # Only spheres within reach of both the wall cylinder and the support sphere.
        Ck, Dk = C[ids != s], r + Rk[ids != s]
        gk = Ck[:, :2] - np.array([self.cx, self.cy])
        dc = Ck - c
        near = (np.hypot(gk[:, 0], gk[:, 1]) >= W - Dk) & \
            (np.einsum("ij,ij->i", dc, dc) <= (D + Dk) ** 2)
        Ck, Dk, gk = Ck[near], Dk[near], gk[near]
        if Dk.size:
            es = np.array([gx, gy]) / G
            esp = np.array([-es[1], es[0]])
            dz = c[2] - Ck[:, 2]
            dg = gk - np.array([gx, gy])
            # f_k = L + 2 dz S, L = K + alpha cos + beta sin; roots of L^2 - 4 dz^2 Q.
            K = np.einsum("ij,ij->i", dg, gk + np.array([gx, gy])) + dz * dz + D * D \
                - Dk * Dk
            al = 2.0 * W * (G - gk @ es)
            be = -2.0 * W * sign * (gk @ esp)
            f4 = 4.0 * dz * dz
            ang = _trig2_roots(K * K + 0.5 * (al * al + be * be) - f4 * Q0,
                               2.0 * K * al - f4 * gam, 2.0 * K * be,
                               0.5 * (al * al - be * be), al * be)
            Dk2 = (Dk * Dk)[:, None]
            cxk, cyk, czk = (Ck[:, j:j + 1] for j in range(3))

            def f_vec(x):                # from positions, as f_one (the algebraic f is
                psi = psis + sign * x    # poor where the curve turns vertical)
                ex, ey = np.cos(psi), np.sin(psi)
                h = np.hypot(W * ex - gx, W * ey - gy)
                S = np.sqrt(np.maximum((D - h) * (D + h), 0.0))
                return ((self.cx + W * ex - cxk) ** 2 + (self.cy + W * ey - cyk) ** 2
                        + (c[2] + S - czk) ** 2 - Dk2)

            def f_one(j, x):             # from the position itself: less cancellation
                d = pos(x) - Ck[j]
                return d @ d - Dk[j] * Dk[j]

            best = min(best, _bracket_entry(f_vec, f_one, ang, tau0, tau_end,
                                            1e-13 * (Dk * Dk)[:, None]))
        status = "event" if best <= tau_end else end
        t1 = min(best, tau_end)
        # Roots lose accuracy where the curve turns vertical (Q -> 0, dz/dtau -> inf): re-check
        # the whole move, sampled evenly in tau and in height; the position returned is the
        # one checked.
        S0, S1 = (math.sqrt(max(Q0 + gam * math.cos(t), 0.0)) for t in (tau0, t1))
        ts = np.concatenate([np.linspace(tau0, t1, 17), np.arccos(np.clip(
            (np.linspace(S0, S1, 17) ** 2 - Q0) / gam, -1.0, 1.0))])
        ts = np.sort(np.clip(ts, tau0, t1))
        ts[-1] = t1
        t_ok, p_ok = self._first_overlap(pos_vec, ts, r, Ck, Dk)
        if t_ok < t1:
            status = "event"
        return p_ok, status, (ids, C, Rk)

    def _first_overlap(self, pos_vec, ts, r, Ck, Dk, wall=False):
        """Safety net: largest t in ts[0].. such that the move up to t overlaps none of Ck
        (nor the floor, nor the wall if asked), with the position there.

        Returns ts[-1] when all samples are clear, else bisects the first bad interval.
        Its tolerance is looser than the roots' so that it only catches roots gone wrong.
        """
        eps = 1e-12 * r

        def worst(t):
            P = pos_vec(t)
            g = P[:, 2] - self.fz - r
            if wall:
                g = np.minimum(g, self.Rc - r - np.hypot(P[:, 0] - self.cx, P[:, 1] - self.cy))
            if len(Dk):
                d = P[:, None, :] - Ck[None, :, :]
                g = np.minimum(g, (np.sqrt(np.einsum("tkj,tkj->tk", d, d)) - Dk).min(axis=1))
            return g, P

        g, P = worst(ts)
        bad = np.flatnonzero(g < -eps)
        if bad.size == 0:
            return float(ts[-1]), P[-1]
        j = int(bad[0])
        if j == 0:
            return float(ts[0]), P[0]
        lo, hi, p_lo = float(ts[j - 1]), float(ts[j]), P[j - 1]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi:
                break
            g, P = worst(np.array([mid]))
            if g[0] < -eps:
                hi = mid
            else:
                lo, p_lo = mid, P[0]
        self.stats["rescued"] += 1
        return lo, p_lo

    # -- one drop ------------------------------------------------------------------------------

    def drop(self, i):
        r = float(self.radii[i])
        W = self.Rc - r
        u, v = self.rng.random(2)
        rad = W * math.sqrt(u)
        p = np.array([self.cx + rad * math.cos(_TWO_PI * v),
                      self.cy + rad * math.sin(_TWO_PI * v), math.inf])
        p, cand = self._fall(p, r, ())
        stuck = 0
        for _ in range(_MAX_EVENTS):
            self.stats["events"] += 1
            contacts, normals = self._touching(p, r, *cand)
            if _FLOOR in contacts:
                return p
            if not contacts:                 # cannot happen after a fall; be safe
                p, cand = self._fall(p, r, ())
                continue
            active, stable = self._kkt(normals)
            if stable:
                return p
            act = [contacts[k] for k in active]
            if not act:
                p, cand = self._fall(p, r, [c for c in contacts if c >= 0])
                continue
            if len(act) == 1:
                if act[0] == _WALL:          # wall alone cannot hold it
                    p, cand = self._fall(p, r, [c for c in contacts if c >= 0])
                    continue
                pn, status, cn = self._roll1(p, r, act[0])
            elif _WALL in act:
                pn, status, cn = self._roll_wall(p, r, act[0] if act[1] == _WALL else act[1])
            elif _FLOOR in act:
                return p
            else:
                pn, status, cn = self._roll2(p, r, act[0], act[1])
            if status == "stable":
                return pn
            d = pn - p
            stuck = stuck + 1 if d @ d < (1e-12 * r) ** 2 else 0
            if stuck >= _MAX_STUCK:          # degenerate support geometry: rest here
                self.stats["stuck"] += 1
                return pn
            if cn is None:
                reach = r + self.rmax
                cn = self._candidates(pn - reach, pn + reach)
            p, cand = pn, cn                 # at a detach all contacts are level: it falls
        # Cap reached: p is the last position found, tangent to its contacts, no overlap.
        self.stats["capped"] += 1
        return p

    def run(self):
        with np.errstate(all="ignore"):     # NaN/inf are handled explicitly in the roots
            return self._run()

    def _run(self):
        top_limit = None if self.max_height is None else self.fz + self.max_height
        for i in range(self.radii.size):
            p = self.drop(i)
            if top_limit is not None and p[2] + self.radii[i] - top_limit > 1e-9 * self.radii[i]:
                raise DepositionError(
                    f"the die is too short: sphere {i} rests with its top at "
                    f"{p[2] + self.radii[i] - self.fz:.6g} mm above the floor, "
                    f"max_height is {self.max_height:.6g} mm")
            self.X[i] = p
            self.grid.insert(i, p)
        return self.X


def _validate(radii, die_radius, floor_z, center, max_height):
    try:
        radii = np.asarray(radii, dtype=float)
    except (TypeError, ValueError):
        raise DepositionError("radii must be a 1-D array of numbers") from None
    if radii.ndim != 1 or radii.size == 0:
        raise DepositionError(f"radii must be a non-empty 1-D array, got shape {radii.shape}")
    die_radius = _finite("die_radius", die_radius)
    if die_radius <= 0:
        raise DepositionError(f"die_radius must be > 0, got {die_radius}")
    if not np.all(np.isfinite(radii)):
        k = int(np.flatnonzero(~np.isfinite(radii))[0])
        raise DepositionError(f"radii must be finite; radius {k} is {radii[k]}")
    if np.any(radii <= 0):
        k = int(np.flatnonzero(radii <= 0)[0])
        raise DepositionError(f"radii must be > 0; radius {k} is {radii[k]}")
    if np.any(radii >= die_radius):
        k = int(np.flatnonzero(radii >= die_radius)[0])
        raise DepositionError(f"every radius must be < die_radius = {die_radius}; "
                              f"radius {k} is {radii[k]}")
    floor_z = _finite("floor_z", floor_z)
    try:
        cx, cy = (float(c) for c in center)
    except (TypeError, ValueError):
        raise DepositionError(f"center must be two numbers (x, y), got {center!r}") from None
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise DepositionError(f"center must be finite, got {center!r}")
    if max_height is not None:
        max_height = _finite("max_height", max_height)
        if max_height <= 0:
            raise DepositionError(f"max_height must be > 0, got {max_height}")
    return radii, die_radius, floor_z, (cx, cy), max_height


def _deposit(radii, die_radius, floor_z=0.0, center=(0.0, 0.0), rng=None, max_height=None):
    """As ballistic_deposition, also returning counters: capped/stuck spheres (left at their
    last overlap-free spot), moves (events) and safety-net catches (rescued)."""
    radii, die_radius, floor_z, center, max_height = _validate(radii, die_radius, floor_z,
                                                               center, max_height)
    rng = np.random.default_rng(0 if rng is None else rng)   # a Generator passes through
    dep = _Depositor(radii, die_radius, floor_z, center, rng, max_height)
    return dep.run(), dep.stats


def ballistic_deposition(radii: np.ndarray, die_radius: float, floor_z: float = 0.0,
                         center=(0.0, 0.0), rng: np.random.Generator | None = None,
                         max_height: float | None = None) -> np.ndarray:
    """Centres (N, 3) of spheres with radii (N,) deposited in drop order in a die.

    Ballistic deposition with restructuring (Jullien & Meakin 1989, J. Colloid Interface
    Sci. 127, 265) in a cylinder of radius `die_radius` about `center` (x, y) with its floor at
    `floor_z`: contacts are tangent (no overlap beyond rounding), every sphere inside the die.
    rng: a Generator or a seed (None means seed 0); same seed, bit-identical bed.
    DepositionError for bad input, or if a sphere's top would rest above floor_z + max_height.
    """
    return _deposit(radii, die_radius, floor_z, center, rng, max_height)[0]
