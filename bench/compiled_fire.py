#!/usr/bin/env python3
"""What compiled FIRE iterations would save: the package's FIRE against the same FIRE in Numba.

    apt-get install python3-numba     # not part of ./run setup: a measurement, not the package
    .venv/bin/python bench/compiled_fire.py --run DIR --load S.h5 --rho RHO [--iterations N]

Step 1 of the 40,000-sphere study from the kept jammed state (results/paper_study/compiled_kernel/
fire_step1.txt):

    R=bench/results/paper_study; mkdir -p /tmp/r40
    cp $R/n40000_hertz_nu0.35_from_jammed_40000_nu0.35_rows_1222/scene.toml /tmp/r40/
    cp $R/jammed/jammed_40000_nu0.35.h5 /tmp/r40/jammed_bed.h5
    .venv/bin/python bench/compiled_fire.py --run /tmp/r40 --load /tmp/r40/jammed_bed.h5 \
        --rho 0.6425809744

The state is bench/jamming_diag.py's (--run, --load, --rho).  Both relax it for
--iterations FIRE iterations at -gran_ftol 1e-12 (never converged) with the package's defaults
(stiffness masses, particle clip, FIRE 2.0; no restart within 5,000 iterations): the package's
Fire (numpy/scipy) and one Numba loop per iteration doing the same arithmetic: pair and wall
forces, masses, the three dot products, the FIRE update, the clip and the list's drift.  The
Verlet list is rebuilt by the package's own code (cKDTree, numpy) in both, when the drift says
so; and the same loop with its own list, a Numba cell list (pairs in cell order, wall
candidates and Hertz constants by the package's numpy code).  The loop is compiled with
fastmath (what a compiled code would use).  The trajectories are compared after --check
iterations and at the end (the residual, the rebuilds); near jamming two summation orders may
part, and the time per iteration is the measurement.

On any rank count (`mpirun -n 2 .venv/bin/python bench/compiled_fire.py ...`, the same
arguments) the compiled passes run once per iteration between the package's halo gather and
its collectives (one for the sums and maxima, one for the list's drift, as the package's FIRE
has) with the package's list rebuilds: "compiled passes, halo, lists" (at np 1 also the fused
loops above).  The brief keeps the package's hot paths
in numpy/scipy: this only measures what that rule costs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv)

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402
from gran_petsc import options as gopt  # noqa: E402
from gran_petsc.equilibrium import Equilibrium, Fire  # noqa: E402
from gran_petsc.walls import Plane  # noqa: E402

try:
    import numba  # noqa: E402
except ImportError:
    sys.exit("compiled_fire: needs Numba (apt-get install python3-numba)")


@numba.njit(cache=False, fastmath=True, inline="always")
def wall_pass(x, wp, wkind, wpt, wdir, wrad, nHw, r, grad, k):
    """The wall candidates' part of an evaluation: grad, k += theirs; returns their (sum P,
    count, sum P dP).  wkind < 0: a plane, wdir its normal; else a cylinder, wdir its axis.
    Inlined into both loops (their code is then what it was with the loop written out)."""
    fsum = 0.0
    cnt = 0.0
    kps = 0.0
    for c in range(wp.shape[0]):
        p = wp[c]
        if wkind[c] < 0:
            dist = ((x[p, 0] - wpt[c, 0]) * wdir[c, 0] + (x[p, 1] - wpt[c, 1]) * wdir[c, 1]
                    + (x[p, 2] - wpt[c, 2]) * wdir[c, 2])
            g = r[p] - dist
            nx, ny, nz = wdir[c, 0], wdir[c, 1], wdir[c, 2]
        else:
            vx, vy, vz = x[p, 0] - wpt[c, 0], x[p, 1] - wpt[c, 1], x[p, 2] - wpt[c, 2]
            t = vx * wdir[c, 0] + vy * wdir[c, 1] + vz * wdir[c, 2]
            vx -= t * wdir[c, 0]
            vy -= t * wdir[c, 1]
            vz -= t * wdir[c, 2]
            rp = max(np.sqrt(vx * vx + vy * vy + vz * vz), 1e-300)
            g = r[p] - (wrad[c] - rp)
            nx, ny, nz = -vx / rp, -vy / rp, -vz / rp
        if g <= 0.0:
            continue
        root = np.sqrt(g)
        P = nHw[c] * g * root
        dP = 1.5 * nHw[c] * root
        grad[p, 0] -= P * nx
        grad[p, 1] -= P * ny
        grad[p, 2] -= P * nz
        k[p] += dP
        fsum += P
        cnt += 1.0
        kps += P * dP
    return fsum, cnt, kps


@numba.njit(cache=False, fastmath=True)
def fire_run(x, v, fs, it0, n_it, a, b, rsum, nH, wp, wkind, wpt, wdir, wrad, nHw, r,
             x_ref, margin, dmax, res_out):
    """FIRE iterations it0.. until n_it, or until the list must be rebuilt.  fs: [dt, alpha,
    n_pos, kbar, dt_max, dt_min, alpha0]; returns (next iteration, rebuilds needed)."""
    n = x.shape[0]
    grad = np.empty((n, 3))
    k = np.empty(n)
    step = np.empty((n, 3))
    dt, alpha, n_pos, kbar = fs[0], fs[1], int(fs[2]), fs[3]
    dt_max, dt_min, alpha0 = fs[4], fs[5], fs[6]
    it = it0
    need = False
    while it < n_it:
        # evaluation: gradient (-force), contact stiffness per particle, sums
        grad[:] = 0.0
        k[:] = 0.0
        fsum = 0.0
        cnt = 0.0
        kps = 0.0
        for c in range(a.shape[0]):
            i, j = a[c], b[c]
            dx = x[i, 0] - x[j, 0]
            dy = x[i, 1] - x[j, 1]
            dz = x[i, 2] - x[j, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz)
            g = rsum[c] - d
            if g <= 0.0:
                continue
            root = np.sqrt(g)
            P = nH[c] * g * root
            dP = 1.5 * nH[c] * root
            s = P / d
            grad[i, 0] -= s * dx
            grad[i, 1] -= s * dy
            grad[i, 2] -= s * dz
            grad[j, 0] += s * dx
            grad[j, 1] += s * dy
            grad[j, 2] += s * dz
            k[i] += dP
            k[j] += dP
            fsum += P
            cnt += 1.0
            kps += P * dP
        wf, wc, wk = wall_pass(x, wp, wkind, wpt, wdir, wrad, nHw, r, grad, k)
        fsum += wf
        cnt += wc
        kps += wk
        g2max = 0.0
        for i in range(n):
            g2 = grad[i, 0] ** 2 + grad[i, 1] ** 2 + grad[i, 2] ** 2
            if g2 > g2max:
                g2max = g2
        res_out[it] = np.sqrt(g2max) / (fsum / cnt) if cnt > 0 else 0.0
        # masses, the three sums (in the mass metric)
        Pw = 0.0
        vv = 0.0
        aa = 0.0
        for i in range(n):
            m = max(k[i], kbar)
            k[i] = m
            for e in range(3):
                f = -grad[i, e]
                Pw += f * v[i, e]
                vv += v[i, e] * m * v[i, e]
                aa += (f / m) * m * (f / m)
        if fsum > 0:
            kbar = kps / fsum
        if Pw > 0:
            n_pos += 1
            if n_pos > 5:
                dt = min(dt * 1.1, dt_max)
                alpha *= 0.99
            mix = alpha * (np.sqrt(vv / aa) if aa > 0 else 0.0)
            for i in range(n):
                for e in range(3):
                    v[i, e] = v[i, e] * (1 - alpha) + mix * (-grad[i, e] / k[i])
        else:
            n_pos = 0
            dt = max(dt * 0.5, dt_min)
            alpha = alpha0
            for i in range(n):
                for e in range(3):
                    x[i, e] -= 0.5 * dt * v[i, e]
                    v[i, e] = 0.0
        # step, the particle clip, the list's drift (two largest displacements)
        u1 = 0.0
        u2 = 0.0
        for i in range(n):
            big = 0.0
            for e in range(3):
                v[i, e] += dt * (-grad[i, e] / k[i])
                step[i, e] = dt * v[i, e]
                big = max(big, abs(step[i, e]))
            sc = dmax / big if big > dmax else 1.0
            d0 = 0.0
            d1 = 0.0
            for e in range(3):
                q = x[i, e] - x_ref[i, e]
                d0 += q * q
                q += step[i, e] * sc
                d1 += q * q
                x[i, e] += step[i, e] * sc
            u = np.sqrt(max(d0, d1))
            if u > u1:
                u2 = u1
                u1 = u
            elif u > u2:
                u2 = u
        it += 1
        if 0.5 * (u1 + u2) > 0.5 * margin:
            need = True
            break
    fs[0], fs[1], fs[2], fs[3] = dt, alpha, n_pos, kbar
    return it, need


@numba.njit(cache=False, fastmath=True)
def eval_pass(xl, n_owned, a, b, w, rsum, nH, wp, wkind, wpt, wdir, wrad, nHw, r, grad, k):
    """One rank's part of an evaluation (np >= 1): the gradient grad [n_owned, 3] and contact
    stiffness k [n_owned] of its owned particles from the local positions xl (owned, then
    ghosts); returns this rank's (sum w P, sum w, sum w P dP, max |grad|^2), pairs weighted by
    w (a pair across ranks lives on both owners)."""
    grad[:] = 0.0
    k[:] = 0.0
    fsum = 0.0
    cnt = 0.0
    kps = 0.0
    for c in range(a.shape[0]):
        i, j = a[c], b[c]
        dx = xl[i, 0] - xl[j, 0]
        dy = xl[i, 1] - xl[j, 1]
        dz = xl[i, 2] - xl[j, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        g = rsum[c] - d
        if g <= 0.0:
            continue
        root = np.sqrt(g)
        P = nH[c] * g * root
        dP = 1.5 * nH[c] * root
        s = P / d
        if i < n_owned:
            grad[i, 0] -= s * dx
            grad[i, 1] -= s * dy
            grad[i, 2] -= s * dz
            k[i] += dP
        if j < n_owned:
            grad[j, 0] += s * dx
            grad[j, 1] += s * dy
            grad[j, 2] += s * dz
            k[j] += dP
        fsum += w[c] * P
        cnt += w[c]
        kps += w[c] * P * dP
    wf, wc, wk = wall_pass(xl, wp, wkind, wpt, wdir, wrad, nHw, r, grad, k)   # owned
    fsum += wf
    cnt += wc
    kps += wk
    g2max = 0.0
    for i in range(n_owned):
        g2 = grad[i, 0] ** 2 + grad[i, 1] ** 2 + grad[i, 2] ** 2
        if g2 > g2max:
            g2max = g2
    return fsum, cnt, kps, g2max


@numba.njit(cache=False, fastmath=True)
def mass_dots(grad, v, k, kbar):
    """Masses max(k, kbar) into k; this rank's (F.v, v.M.v, a.M.a), a = F/M."""
    Pw = 0.0
    vv = 0.0
    aa = 0.0
    for i in range(grad.shape[0]):
        m = max(k[i], kbar)
        k[i] = m
        for e in range(3):
            f = -grad[i, e]
            Pw += f * v[i, e]
            vv += v[i, e] * m * v[i, e]
            aa += (f / m) * m * (f / m)
    return Pw, vv, aa


@numba.njit(cache=False, fastmath=True)
def step_pass(x, v, grad, k, x_ref, dt, alpha, mix, downhill, dmax):
    """FIRE's update of this rank's owned x, v (in place), the particle clip; returns the two
    largest displacements since the list's build (before or after the step)."""
    n = x.shape[0]
    if downhill:
        for i in range(n):
            for e in range(3):
                x[i, e] -= 0.5 * dt * v[i, e]
                v[i, e] = 0.0
    else:
        for i in range(n):
            for e in range(3):
                v[i, e] = v[i, e] * (1 - alpha) + mix * (-grad[i, e] / k[i])
    u1 = 0.0
    u2 = 0.0
    step = np.empty(3)
    for i in range(n):
        big = 0.0
        for e in range(3):
            v[i, e] += dt * (-grad[i, e] / k[i])
            step[e] = dt * v[i, e]
            big = max(big, abs(step[e]))
        sc = dmax / big if big > dmax else 1.0
        d0 = 0.0
        d1 = 0.0
        for e in range(3):
            q = x[i, e] - x_ref[i, e]
            d0 += q * q
            q += step[e] * sc
            d1 += q * q
            x[i, e] += step[e] * sc
        u = np.sqrt(max(d0, d1))
        if u > u1:
            u2 = u1
            u1 = u
        elif u > u2:
            u2 = u
    return u1, u2


@numba.njit(cache=False)
def cell_pairs(x, r, margin, n_owned):
    """Candidate pairs with |x_a - x_b| < r_a + r_b + margin, from a cell list of cells as
    wide as the largest reach, the particles copied in cell order (memory locality); pairs
    of two ghosts (local index >= n_owned) left out."""
    n = x.shape[0]
    reach = 2.0 * r.max() + margin
    lo = np.empty(3)
    nc = np.empty(3, np.int64)
    for e in range(3):
        lo[e] = x[:, e].min()
        nc[e] = max(1, int((x[:, e].max() - lo[e]) / reach) + 1)
    cell = np.empty(n, np.int64)
    for i in range(n):
        cx = min(int((x[i, 0] - lo[0]) / reach), nc[0] - 1)
        cy = min(int((x[i, 1] - lo[1]) / reach), nc[1] - 1)
        cz = min(int((x[i, 2] - lo[2]) / reach), nc[2] - 1)
        cell[i] = (cz * nc[1] + cy) * nc[0] + cx
    order = np.argsort(cell)
    xs = np.empty((n, 3))
    rs = np.empty(n)
    for t in range(n):
        xs[t] = x[order[t]]
        rs[t] = r[order[t]]
    ncell = nc[0] * nc[1] * nc[2]
    start = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    cap = 16 * n
    a = np.empty(cap, np.int64)
    b = np.empty(cap, np.int64)
    m = 0
    for c in range(ncell):
        cx = c % nc[0]
        cy = (c // nc[0]) % nc[1]
        cz = c // (nc[0] * nc[1])
        for dz in range(-1, 2):
            z = cz + dz
            if z < 0 or z >= nc[2]:
                continue
            for dy in range(-1, 2):
                y = cy + dy
                if y < 0 or y >= nc[1]:
                    continue
                for dx in range(-1, 2):
                    xx = cx + dx
                    if xx < 0 or xx >= nc[0]:
                        continue
                    q = (z * nc[1] + y) * nc[0] + xx
                    if q < c:   # each pair of cells once
                        continue
                    for s in range(start[c], start[c + 1]):
                        for t in range(start[q] if q > c else s + 1, start[q + 1]):
                            lim = rs[s] + rs[t] + margin
                            d2 = ((xs[s, 0] - xs[t, 0]) ** 2 + (xs[s, 1] - xs[t, 1]) ** 2
                                  + (xs[s, 2] - xs[t, 2]) ** 2)
                            if d2 < lim * lim and (order[s] < n_owned
                                                   or order[t] < n_owned):
                                if m == cap:   # grow
                                    a2 = np.empty(2 * cap, np.int64)
                                    b2 = np.empty(2 * cap, np.int64)
                                    a2[:cap] = a
                                    b2[:cap] = b
                                    a, b, cap = a2, b2, 2 * cap
                                a[m] = order[s]
                                b[m] = order[t]
                                m += 1
    return a[:m].copy(), b[:m].copy()


class CompiledList:
    """The candidate list a compiled code would keep: pairs from cell_pairs, wall candidates
    and Hertz constants from the package's numpy code (np 1: local = owned)."""

    def __init__(self, system):
        c = system.contacts
        self.system, self.E, self.nu, self.r = system, c.E, c.nu, c.r
        self.walls = system.walls
        self.kind = np.array([-1 if isinstance(w, Plane) else 1 for w in self.walls])
        self.pt = np.array([w.point for w in self.walls])
        self.dir = np.array([w.normal if isinstance(w, Plane) else w.axis for w in self.walls])
        self.rad = np.array([0.0 if isinstance(w, Plane) else w.radius for w in self.walls])
        # by PETSc index (replicated, as the radii): for ranks_list's local particles
        self.E_all = np.array([m.E for m in system.materials])[system.species]
        self.nu_all = np.array([m.nu for m in system.materials])[system.species]

    def build(self, x):
        from gran_petsc.laws import hertz_constant
        from gran_petsc.neighbors import find_wall_candidates

        E, nu, r, margin = self.E, self.nu, self.r, self.system.margin
        a, b = cell_pairs(x, r, margin, len(x))
        wp, ww = find_wall_candidates(x, r, self.walls, margin)
        return (a, b, r[a] + r[b], hertz_constant(E[a], nu[a], r[a], E[b], nu[b], r[b]), wp,
                self.kind[ww], self.pt[ww], self.dir[ww], self.rad[ww],
                hertz_constant(E[wp], nu[wp], r[wp]), r, x.copy())


def compiled_fire(system, n_it, own_list=False):
    """(seconds, rebuilds, seconds of them, residual per iteration) of n_it compiled FIRE
    iterations."""
    fire = Fire(Equilibrium(system, method="fire"))
    ev = system.evaluate()
    ksum, kcnt = fire._kbar_terms(ev)
    fs = np.array([0.2, fire.alpha0, 0, ksum / kcnt, fire.dt_max, 0.02 * 0.2, fire.alpha0])
    x = system.x_owned().copy()
    v = np.zeros_like(x)
    res = np.full(n_it, np.nan)
    dmax = 0.02 * system.r_mean
    rebuilds, it, t_rb = 0, 0, 0.0
    lists = CompiledList(system)
    lst = lists.build(x) if own_list else None   # the start's list, as the package's, untimed
    t = time.perf_counter()
    while it < n_it:
        if not own_list:
            c = system.contacts
            lst = (c.a, c.b, c.rsum, c.nH, c.wp, lists.kind[c.ww], lists.pt[c.ww],
                   lists.dir[c.ww], lists.rad[c.ww], c.nHw, c.r, c.nl.x_ref)
        it, need = fire_run(x, v, fs, it, n_it, *lst, system.margin, dmax, res)
        if need:
            t_rb -= time.perf_counter()
            if own_list:
                lst = lists.build(x)
            else:
                system.X.getArray()[:] = x.ravel()
                system.rebuild()
            rebuilds += 1
            t_rb += time.perf_counter()
    sec = time.perf_counter() - t
    system.X.getArray()[:] = x.ravel()
    return sec, rebuilds, t_rb, res


def ranks_list(system, lists):
    """A compiled code's list on any rank count: the package's new halo (ghosts within reach
    of this rank's box), the pairs among owned and ghost particles by cell_pairs, the
    weights, Hertz constants and wall candidates by the package's numpy code."""
    from gran_petsc.laws import hertz_constant
    from gran_petsc.neighbors import find_wall_candidates
    from gran_petsc.parallel import Halo

    system.halo.destroy()
    system.halo = Halo(system.part, system.x_owned(), 2.0 * float(system.r.max()) + system.margin)
    xl = system.halo.gather(system.X)
    n = system.n_owned
    r = system.r[system.halo.petsc]
    E, nu = lists.E_all[system.halo.petsc], lists.nu_all[system.halo.petsc]
    a, b = cell_pairs(xl, r, system.margin, n)
    w = np.where((a < n) & (b < n), 1.0, 0.5)
    wp, ww = find_wall_candidates(xl[:n], r[:n], system.walls, system.margin)
    return (a, b, w, r[a] + r[b], hertz_constant(E[a], nu[a], r[a], E[b], nu[b], r[b]), wp,
            lists.kind[ww], lists.pt[ww], lists.dir[ww], lists.rad[ww],
            hertz_constant(E[wp], nu[wp], r[wp]), r), xl[:n].copy()


def compiled_fire_ranks(system, n_it, lists, own_list=False):
    """(seconds, rebuilds, seconds of them, residual per iteration) of n_it FIRE iterations
    on any rank count: each iteration the package's halo gather, then the compiled passes
    (eval_pass, mass_dots, step_pass) with one collective for the sums and maxima and one for
    the list's drift, as the package's FIRE has; the package's list rebuilds, or with own_list
    ranks_list's."""
    part = system.part
    fire = Fire(Equilibrium(system, method="fire"))
    ksum, kcnt = part.sum_array(fire._kbar_terms(system.evaluate()))
    kbar = ksum / kcnt
    dt, alpha, n_pos = 0.2, fire.alpha0, 0
    dt_max, dt_min, alpha0 = fire.dt_max, 0.02 * 0.2, fire.alpha0
    n = system.n_owned
    v = np.zeros((n, 3))
    grad, k = np.empty((n, 3)), np.empty(n)
    res = np.full(n_it, np.nan)
    dmax = 0.02 * system.r_mean
    rebuilds, t_rb = 0, 0.0

    def arrays():
        c = system.contacts
        return (c.a, c.b, c.weight, c.rsum, c.nH, c.wp, lists.kind[c.ww], lists.pt[c.ww],
                lists.dir[c.ww], lists.rad[c.ww], c.nHw, c.r), c.nl.x_ref

    lst, x_ref = ranks_list(system, lists) if own_list else arrays()   # untimed, as at np 1
    part.comm.Barrier()
    t = time.perf_counter()
    for it in range(n_it):
        xl = system.halo.gather(system.X)
        fsum, cnt, kps, g2max = eval_pass(xl, n, *lst, grad, k)
        Pw, vv, aa = mass_dots(grad, v, k, kbar)
        rows = part.gather_rows([fsum, cnt, kps, Pw, vv, aa, g2max])
        fsum, cnt, kps, Pw, vv, aa = rows[:, :6].sum(axis=0)
        res[it] = np.sqrt(rows[:, 6].max()) / (fsum / cnt) if cnt > 0 else 0.0
        if fsum > 0:
            kbar = kps / fsum   # one iteration late, as the package's
        if Pw > 0:
            n_pos += 1
            if n_pos > 5:
                dt = min(dt * 1.1, dt_max)
                alpha *= 0.99
            mix, downhill = alpha * (np.sqrt(vv / aa) if aa > 0 else 0.0), False
        else:
            n_pos, dt, alpha, mix, downhill = 0, max(dt * 0.5, dt_min), alpha0, 0.0, True
        x = system.X.getArray().reshape(-1, 3)   # owned rows, writable view
        u1, u2 = step_pass(x, v, grad, k, x_ref, dt, alpha, mix, downhill, dmax)
        del x
        if 0.5 * np.sort(part.gather_rows([u1, u2]).ravel())[-2:].sum() > 0.5 * system.margin:
            t_rb -= time.perf_counter()
            if own_list:
                lst, x_ref = ranks_list(system, lists)
            else:
                system.rebuild()
                lst, x_ref = arrays()
            rebuilds += 1
            t_rb += time.perf_counter()
    part.comm.Barrier()
    return time.perf_counter() - t, rebuilds, t_rb, res


def package_fire(system, n_it):
    """(seconds, rebuilds, final residual) of n_it iterations of the package's FIRE."""
    eq = Equilibrium(system, method="fire")
    eq.ftol, eq.max_it = 1e-12, n_it
    r0 = system.rebuilds
    t = time.perf_counter()
    out = eq.solve()
    return time.perf_counter() - t, system.rebuilds - r0, out.residual


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common.add_state_arguments(ap)
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--check", type=int, default=30,
                    help="iterations over which the two trajectories are compared first")
    args = ap.parse_args(common.split_petsc_argv(sys.argv[1:])[1])
    comm = MPI.COMM_WORLD
    say = print if comm.rank == 0 else (lambda *a, **k: None)
    _, system = common.system_from_arguments(args, comm)
    assert gopt.get_str("gran_fire_mass") == "stiffness" and gopt.get_str(
        "gran_fire_clip") == "particle" and gopt.get_int("gran_fire_restart") >= 5000
    x0 = system.X.copy()
    lists = CompiledList(system)
    np_ = comm.size

    def reset():
        x0.copy(system.X)
        system.rebuild()

    def final_residual():
        return system.evaluate().residual

    # the first --check iterations: one trajectory (compiles the passes too)
    *_, res_r = compiled_fire_ranks(system, args.check + 1, lists)
    reset()
    _, _, res_p = package_fire(system, args.check)
    say(f"after {args.check} iterations: residual {res_p:.6e} (package) against "
        f"{res_r[args.check]:.6e} (compiled passes, np {np_}), relative difference "
        f"{abs(res_p - res_r[args.check]) / res_p:.1e}")
    if np_ == 1:
        reset()
        *_, res_c = compiled_fire(system, args.check + 1)
        say(f"  and {res_c[args.check]:.6e} (the compiled loop)")
    reset()
    t_p, rb_p, fin_p = package_fire(system, args.iterations)
    n = args.iterations
    n_all, m_all = comm.allreduce(system.n_owned), comm.allreduce(system.contacts.m)
    say(f"{n_all} particles, {m_all} candidate pairs (summed over ranks); Numba "
        f"{numba.__version__}; {n} FIRE iterations, np {np_}")
    say(f"  package                      {t_p:7.2f} s  {1e3 * t_p / n:6.2f} ms per iteration"
        f"  {rb_p:4d} list rebuilds  residual at the end {fin_p:.3e}")
    for own, name in ((False, "compiled passes, halo, lists"),
                      (True, "compiled passes, cell list")):
        reset()
        t_c, rb_c, t_rb, _ = compiled_fire_ranks(system, n, lists, own_list=own)
        t_c, t_rb = comm.allreduce(t_c, op=MPI.MAX), comm.allreduce(t_rb, op=MPI.MAX)
        if own:
            system.rebuild()   # the package's list at the passes' x, for the residual
        fin = final_residual()
        say(f"  {name:28s} {t_c:7.2f} s  {1e3 * t_c / n:6.2f} ms per iteration  {rb_c:4d} "
            f"list rebuilds  residual at the end {fin:.3e}")
        say(f"  {'':28s} of it {t_rb:.2f} s in the list rebuilds "
            f"({1e3 * t_rb / max(rb_c, 1):.1f} ms each), {1e3 * (t_c - t_rb) / n:.2f} ms per "
            f"iteration outside them; the package's time / this: {t_p / t_c:.2f}")
    if np_ > 1:
        return
    for own, name in ((False, "compiled, the package's list"), (True, "compiled, a cell list")):
        reset()
        t_c, rb_c, t_rb, _ = compiled_fire(system, n, own_list=own)
        if own:
            system.rebuild()   # the package's list at the loop's x, for the residual
        fin = final_residual()
        say(f"  {name:28s} {t_c:7.2f} s  {1e3 * t_c / n:6.2f} ms per iteration  {rb_c:4d} "
            f"list rebuilds  residual at the end {fin:.3e}")
        say(f"  {'':28s} of it {t_rb:.2f} s in the list rebuilds "
            f"({1e3 * t_rb / max(rb_c, 1):.1f} ms each), {1e3 * (t_c - t_rb) / n:.2f} ms per "
            f"iteration in the loop; the package's time / this: {t_p / t_c:.2f}")


if __name__ == "__main__":
    main()
