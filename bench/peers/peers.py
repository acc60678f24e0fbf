#!/usr/bin/env python3
"""Peer-code benchmark: the same die compaction in LAMMPS and LIGGGHTS (Debian packages).

Subcommands
  hertz-check   one-contact force tests in each code vs. gran-petsc's Hertz law -> CSV
  run           quasi-static compaction of a bed CSV in one peer code -> CSV per code/size
  make-bed      ballistic bed (gran_petsc.deposition) for larger sizes -> CSV

Units (all codes, LAMMPS/LIGGGHTS `units lj`, i.e. every conversion factor = 1):
  length mm, force N, pressure N/mm^2 = MPa, mass g, time ms  (N = g mm / ms^2).
  Density 7.85e-3 g/mm^3 (steel).  Statics do not depend on it: the number of MD/FIRE
  iterations to a given residual is invariant under rho -> c rho, dt -> sqrt(c) dt,
  gamma -> sqrt(c) gamma; only the product matters, and dt is set from the contact stiffness.

Hertz constants (identical to gran_petsc.laws.hertz_constant, frictionless, rigid walls):
  pair  P = n^H d^1.5, n^H = 4/3 E* sqrt(R*),  E* = [(1-nu1^2)/E1 + (1-nu2^2)/E2]^-1,
        R* = R1 R2/(R1+R2)
  wall  n^H_w = 4/3 E/(1-nu^2) sqrt(R)   (die cylinder treated as flat, as gran-petsc does)
  LAMMPS pair_style granular `hertz kn`: F = kn sqrt(R* d) d  ->  kn = 4/3 E*  (any radii)
     fix wall/gran granular `hertz kn`: planes Reff = R -> kn = 4/3 E/(1-nu^2);
     zcylinder Reff = R (-2 Rc)/(R - 2 Rc) (LAMMPS's curvature term) -> kn scaled by
     sqrt(R/Reff) = sqrt((2 Rc - R)/(2 Rc)), exact for a monodisperse bed.
  LIGGGHTS `model hertz`: F = 4/3 Y* sqrt(R* d) d, Y* as E* above, walls Reff = R_i for every
     primitive (flat) -> exact with a wall material of E_w = 1e20 (relative error ~1e-17).
Verified by `hertz-check` (bench/results/peers/hertz_check.csv).

Measurements are made with one evaluator (numpy, same definitions as gran_petsc.observables)
on the positions each code reaches, so pressures, Z and the residual are computed identically
for every code: residual = max_i |net contact force on i| / mean force over force-carrying
contacts (pairs + walls); Z = pair contacts with overlap/(Ri+Rj) > 5e-5 averaged over bulk
particles (centre farther than 4 R_mean from every wall).
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
RESULTS = ROOT / "bench" / "results" / "peers"
WORK = ROOT / "bench" / "work" / "peers"
DENSITY = 7.85e-3          # g/mm^3
E_WALL_LIGGGHTS = 1.0e20   # "rigid" wall material for LIGGGHTS (MPa)
COLUMNS = ["code", "n", "np", "step", "gap", "rho", "p_top", "p_bottom", "p_wall", "z_mean",
           "residual", "seconds", "md_steps", "check_seconds", "converged", "n_pp", "n_pw",
           "cpu_seconds", "load1"]


# ------------------------------------------------------------------------------------------
# Hertz constants and the common evaluator
# ------------------------------------------------------------------------------------------
def estar(E1, nu1, E2=math.inf, nu2=0.0):
    return 1.0 / ((1.0 - nu1 ** 2) / E1 + (1.0 - nu2 ** 2) / E2)


def nh_pair(E, nu, R1, R2):
    return 4.0 / 3.0 * estar(E, nu, E, nu) * np.sqrt(R1 * R2 / (R1 + R2))


def nh_wall(E, nu, R):
    return 4.0 / 3.0 * estar(E, nu) * np.sqrt(R)


def lammps_kn(E, nu, R, Rc):
    """(kn pair, kn plane, kn zcylinder) for LAMMPS `hertz` (F = kn sqrt(Reff d) d)."""
    kn_pair = 4.0 / 3.0 * estar(E, nu, E, nu)
    kn_plane = 4.0 / 3.0 * estar(E, nu)
    reff_cyl = R * (-2.0 * Rc) / (R - 2.0 * Rc)
    return kn_pair, kn_plane, kn_plane * math.sqrt(R / reff_cyl)


@dataclass
class Die:
    radius: float
    bottom: float

    @property
    def area(self):
        return math.pi * self.radius ** 2


class Evaluator:
    """Contact forces and observables at given positions (gran-petsc definitions)."""

    def __init__(self, r, E, nu, die: Die, eps_tol=5e-5, gap=4.0):
        self.r, self.E, self.nu, self.die = np.asarray(r, float), E, nu, die
        self.eps_tol, self.gap = eps_tol, gap * float(np.mean(r))
        self.nhw = nh_wall(E, nu, self.r)
        self.rmax = float(self.r.max())
        rm = float(np.mean(r))
        # as gran-petsc (-gran_overlap_floor 1e-9): net forces below this count as zero
        self.f_floor = float(nh_pair(E, nu, rm, rm) * (1e-9 * rm) ** 1.5)

    def evaluate(self, x, top):
        r, n = self.r, len(self.r)
        tree = cKDTree(x)
        pairs = tree.query_pairs(2.0 * self.rmax, output_type="ndarray")
        a, b = pairs[:, 0], pairs[:, 1]
        dx = x[a] - x[b]
        d = np.sqrt(np.einsum("ij,ij->i", dx, dx))
        delta = r[a] + r[b] - d
        on = delta > 0
        a, b, dx, d, delta = a[on], b[on], dx[on], d[on], delta[on]
        P = nh_pair(self.E, self.nu, r[a], r[b]) * delta ** 1.5
        f = np.zeros((n, 3))
        fp = (P / d)[:, None] * dx                    # force on a
        for c in range(3):
            f[:, c] += np.bincount(a, fp[:, c], minlength=n) - np.bincount(b, fp[:, c], minlength=n)
        # walls: bottom (normal +z), top (normal -z), die (inward radial), flat Hertz law
        db = r - (x[:, 2] - self.die.bottom)
        dt = r - (top - x[:, 2])
        rho = np.hypot(x[:, 0], x[:, 1])
        dc = r - (self.die.radius - rho)
        Pb = self.nhw * np.maximum(db, 0) ** 1.5
        Pt = self.nhw * np.maximum(dt, 0) ** 1.5
        Pc = self.nhw * np.maximum(dc, 0) ** 1.5
        f[:, 2] += Pb - Pt
        rs = np.maximum(rho, 1e-300)
        f[:, 0] -= Pc * x[:, 0] / rs
        f[:, 1] -= Pc * x[:, 1] / rs
        forces = np.concatenate([P, Pb[Pb > 0], Pt[Pt > 0], Pc[Pc > 0]])
        f_mean = forces.mean() if len(forces) else 0.0
        g_max = float(np.sqrt((f * f).sum(1)).max())
        # coordination over bulk particles
        hit = delta / (r[a] + r[b]) > self.eps_tol
        z = np.bincount(a[hit], minlength=n) + np.bincount(b[hit], minlength=n)
        bulk = ((x[:, 2] - self.die.bottom > self.gap) & (top - x[:, 2] > self.gap)
                & (self.die.radius - rho > self.gap))
        h = top - self.die.bottom
        return {
            "residual": (0.0 if g_max <= self.f_floor else
                         g_max / f_mean if f_mean > 0 else math.inf),
            "f_mean": f_mean, "g_max": g_max,
            "p_top": Pt.sum() / self.die.area, "p_bottom": Pb.sum() / self.die.area,
            "p_wall": Pc.sum() / (2.0 * math.pi * self.die.radius * h),
            "z_mean": float(z[bulk].mean()) if bulk.any() else math.nan,
            "n_pp": int(len(P)), "n_pw": int((Pb > 0).sum() + (Pt > 0).sum() + (Pc > 0).sum()),
            "k_max": float(self._kmax(a, b, delta, db, dt, dc)),
        }

    def _kmax(self, a, b, delta, db, dt, dc):
        """Largest per-particle sum of contact stiffnesses dP/d delta (for the time step)."""
        r, n = self.r, len(self.r)
        k = 1.5 * nh_pair(self.E, self.nu, r[a], r[b]) * np.sqrt(delta)
        ks = np.zeros(n)
        ks += np.bincount(a, k, minlength=n) + np.bincount(b, k, minlength=n)
        for dw in (db, dt, dc):
            ks += 1.5 * self.nhw * np.sqrt(np.maximum(dw, 0))
        return ks.max()


def load_bed(path):
    d = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return d[:, :3].copy(), d[:, 3].copy()


# ------------------------------------------------------------------------------------------
# Backends: LAMMPS (python3-lammps) and LIGGGHTS (libliggghts.so via ctypes)
# ------------------------------------------------------------------------------------------
def comm_world():
    try:
        from mpi4py import MPI
        return MPI.COMM_WORLD
    except ImportError:  # pragma: no cover
        return None


def write_data(path, x, r, die, top, ntypes):
    lo = die.radius + 2.0 * r.max()
    with open(path, "w") as fh:
        fh.write("gran-petsc peer bench bed\n\n")
        fh.write(f"{len(r)} atoms\n{ntypes} atom types\n\n")
        fh.write(f"{-lo:.10g} {lo:.10g} xlo xhi\n{-lo:.10g} {lo:.10g} ylo yhi\n")
        fh.write(f"{die.bottom - 2 * r.max():.10g} {top + 2 * r.max():.10g} zlo zhi\n\n")
        fh.write("Atoms\n\n")
        for i in range(len(r)):
            fh.write(f"{i + 1} 1 {2 * r[i]:.17g} {DENSITY:.17g} "
                     f"{x[i, 0]:.17g} {x[i, 1]:.17g} {x[i, 2]:.17g}\n")


class Backend:
    name = "?"

    def command(self, s):
        raise NotImplementedError

    def run(self, n, pre=True):
        self.command(f"run {n} pre {'yes' if pre else 'no'} post no")

    def zero_v(self):
        self.command("velocity all set 0.0 0.0 0.0")

    def relax(self, n, pre, ftol_abs, seconds=None):
        """Advance the relaxation by n iterations (damped MD here; the chunk is short, so the
        driver's time cap between chunks is enough)."""
        self.run(n, pre=pre)


class LammpsBackend(Backend):
    name = "lammps"

    def __init__(self, logfile):
        from lammps import lammps
        self.lmp = lammps(cmdargs=["-log", str(logfile), "-screen", "none", "-nocite"])

    def command(self, s):
        self.lmp.command(s)

    def ntimestep(self):
        return int(self.lmp.extract_global("ntimestep"))

    def gather(self, name, count=3):
        c = self.lmp.gather_atoms(name, 1, count)
        return np.ctypeslib.as_array(c).reshape(-1, count).copy()

    def scatter_x(self, x):
        buf = (ctypes.c_double * x.size)(*np.ascontiguousarray(x).ravel())
        self.lmp.scatter_atoms("x", 1, 3, buf)

    def setup(self, data, E, nu, R, die, top, dt, gamma, skin):
        kp, kw, kc = lammps_kn(E, nu, R, die.radius)
        self.kn = (kp, kw, kc)
        wall = "granular hertz {:.17g} 0.0 tangential linear_nohistory 0.0 0.0"
        for c in ["units lj", "atom_style sphere", "atom_modify map array", "boundary f f f",
                  "newton off", "comm_modify vel yes", "dimension 3",
                  f"read_data {data}",
                  "pair_style granular",
                  f"pair_coeff * * hertz {kp:.17g} 0.0 tangential linear_nohistory 0.0 0.0",
                  f"neighbor {skin:.10g} bin", "neigh_modify delay 0 every 1 check yes",
                  f"fix wb all wall/gran {wall.format(kw)} zplane {die.bottom:.17g} NULL",
                  f"fix wc all wall/gran {wall.format(kc)} zcylinder {die.radius:.17g}",
                  "fix integ all nve/sphere",
                  f"fix damp all viscous {gamma:.10g}",
                  f"timestep {dt:.10g}", "thermo 0", "thermo_modify lost error"]:
            self.command(c)
        self.set_top(top)

    def set_top(self, top):
        if getattr(self, "_top", None) is not None:
            self.command("unfix wt")
        kw = self.kn[1]
        self.command(f"fix wt all wall/gran granular hertz {kw:.17g} 0.0 tangential "
                     f"linear_nohistory 0.0 0.0 zplane NULL {top:.17g}")
        self._top = top

    def close(self):
        self.lmp.close()


class LammpsFireBackend(LammpsBackend):
    """LAMMPS `min_style fire` (Guenole et al. 2020); walls via `fix external` callback.

    fix wall/gran has no min_post_force, so it is ignored by minimizers; the three walls are
    computed here in numpy with the flat Hertz law (identical to gran-petsc) and handed to
    LAMMPS through fix external (pf/callback), which does act during minimization.
    """
    name = "lammps-fire"

    def setup(self, data, E, nu, R, die, top, dt, gamma, skin):
        kp = lammps_kn(E, nu, R, die.radius)[0]
        self.E, self.nu, self.die, self.top = E, nu, die, top
        for c in ["units lj", "atom_style sphere", "atom_modify map array", "boundary f f f",
                  "newton off", "comm_modify vel yes", "dimension 3",
                  f"read_data {data}",
                  "pair_style granular",
                  f"pair_coeff * * hertz {kp:.17g} 0.0 tangential linear_nohistory 0.0 0.0",
                  f"neighbor {skin:.10g} bin", "neigh_modify delay 0 every 1 check yes",
                  "fix walls all external pf/callback 1 1",
                  f"timestep {dt:.10g}", "thermo 0", "thermo_modify lost error",
                  "min_style fire", "min_modify norm max"]:
            self.command(c)
        self.lmp.set_fix_external_callback("walls", self._walls, None)

    def _walls(self, _caller, _step, nlocal, _tag, x, f):
        if nlocal == 0:
            return
        r = self.lmp.numpy.extract_atom("radius")[:nlocal]
        nhw = nh_wall(self.E, self.nu, r)
        die = self.die
        db = np.maximum(r - (x[:, 2] - die.bottom), 0.0)
        dt = np.maximum(r - (self.top - x[:, 2]), 0.0)
        rho = np.hypot(x[:, 0], x[:, 1])
        dc = np.maximum(r - (die.radius - rho), 0.0)
        pc = nhw * dc ** 1.5 / np.maximum(rho, 1e-300)
        f[:, 0] = -pc * x[:, 0]
        f[:, 1] = -pc * x[:, 1]
        f[:, 2] = nhw * (db ** 1.5 - dt ** 1.5)

    def set_top(self, top):
        self.top = top

    def zero_v(self):
        pass  # every minimize starts FIRE from rest

    def relax(self, n, pre, ftol_abs, seconds=None):
        # one minimize is one chunk (FIRE restarts from rest at each): LAMMPS's own timer
        # holds it to the step's time cap
        if seconds is not None:
            self.command(f"timer timeout {max(seconds, 1.0):.0f}")
        self.command(f"minimize 0.0 {ftol_abs:.10g} {n} {10 * n}")


class LiggghtsBackend(Backend):
    name = "liggghts"

    def __init__(self, logfile):
        comm = comm_world()
        self.lib = ctypes.CDLL("libliggghts.so", mode=ctypes.RTLD_GLOBAL)
        self.lib.lammps_command.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        self.lib.lammps_command.restype = ctypes.c_char_p
        self.lib.lammps_gather_atoms.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int,
                                                 ctypes.c_int, ctypes.c_void_p]
        self.lib.lammps_scatter_atoms.argtypes = self.lib.lammps_gather_atoms.argtypes
        self.lib.lammps_get_natoms.argtypes = [ctypes.c_void_p]
        self.lib.lammps_close.argtypes = [ctypes.c_void_p]
        args = [b"liggghts", b"-log", str(logfile).encode(), b"-screen", b"none"]
        argv = (ctypes.c_char_p * len(args))(*args)
        self.ptr = ctypes.c_void_p()
        if comm is not None:
            from mpi4py import MPI
            ctype = ctypes.c_int if MPI._sizeof(MPI.Comm) == ctypes.sizeof(ctypes.c_int) \
                else ctypes.c_void_p
            handle = ctype.from_address(MPI._addressof(comm))
            self.lib.lammps_open.argtypes = [ctypes.c_int, ctypes.c_void_p, ctype,
                                             ctypes.POINTER(ctypes.c_void_p)]
            self.lib.lammps_open(len(args), argv, handle, ctypes.byref(self.ptr))
        else:
            self.lib.lammps_open_no_mpi(len(args), argv, ctypes.byref(self.ptr))

    def command(self, s):
        self.lib.lammps_command(self.ptr, s.encode())

    def ntimestep(self):
        self.lib.lammps_extract_global.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        self.lib.lammps_extract_global.restype = ctypes.c_void_p
        p = self.lib.lammps_extract_global(self.ptr, b"ntimestep")
        return ctypes.c_int64.from_address(p).value if p else 0

    def gather(self, name, count=3):
        n = self.lib.lammps_get_natoms(self.ptr)
        buf = (ctypes.c_double * (n * count))()
        self.lib.lammps_gather_atoms(self.ptr, name.encode(), 1, count, buf)
        return np.ctypeslib.as_array(buf).reshape(-1, count).copy()

    def scatter_x(self, x):
        buf = (ctypes.c_double * x.size)(*np.ascontiguousarray(x).ravel())
        self.lib.lammps_scatter_atoms(self.ptr, b"x", 1, 3, buf)

    def setup(self, data, E, nu, R, die, top, dt, gamma, skin):
        for c in ["units lj", "atom_style granular", "atom_modify map array",
                  "boundary f f f", "newton off", "communicate single vel yes",
                  f"read_data {data}",
                  f"fix m1 all property/global youngsModulus peratomtype {E:.17g} "
                  f"{E_WALL_LIGGGHTS:.17g}",
                  f"fix m2 all property/global poissonsRatio peratomtype {nu:.17g} {nu:.17g}",
                  "fix m3 all property/global coefficientRestitution peratomtypepair 2 "
                  "1.0 1.0 1.0 1.0",
                  "fix m4 all property/global coefficientFriction peratomtypepair 2 "
                  "0.0 0.0 0.0 0.0",
                  "pair_style gran model hertz tangential no_history",
                  "pair_coeff * *",
                  f"neighbor {skin:.10g} bin", "neigh_modify delay 0",
                  "fix wb all wall/gran model hertz tangential no_history primitive type 2 "
                  f"zplane {die.bottom:.17g}",
                  "fix wc all wall/gran model hertz tangential no_history primitive type 2 "
                  f"zcylinder {die.radius:.17g} 0.0 0.0",
                  "fix integ all nve/sphere",
                  f"fix damp all viscous {gamma:.10g}",
                  f"timestep {dt:.10g}", "thermo 0"]:
            self.command(c)
        self.set_top(top)

    def set_top(self, top):
        if getattr(self, "_top", None) is not None:
            self.command("unfix wt")
        self.command("fix wt all wall/gran model hertz tangential no_history primitive type 2 "
                     f"zplane {top:.17g}")
        self._top = top

    def close(self):
        self.lib.lammps_close(self.ptr)


BACKENDS = {"lammps": LammpsBackend, "lammps-fire": LammpsFireBackend,
            "liggghts": LiggghtsBackend}


# ------------------------------------------------------------------------------------------
# hertz-check: one contact of each kind, forces read back from each code
# ------------------------------------------------------------------------------------------
def hertz_check(args):
    E, nu, R, Rc, zb, top = args.E, args.nu, 0.125, 1.0, 0.0, 2.0
    rows = []
    for delta in (1e-4, 1e-3, 5e-3, 1e-2):
        # A: bottom plane; B: top plane; C: die cylinder; D-E: pair (overlap delta)
        x = np.array([[0.0, 0.0, zb + R - delta],
                      [0.0, 0.3, top - R + delta],
                      [Rc - R + delta, 0.0, 1.0],
                      [-0.5, 0.0, 1.0],
                      [-0.5 + 2 * R - delta, 0.0, 1.0]])
        r = np.full(5, R)
        expect = {"bottom": nh_wall(E, nu, R) * delta ** 1.5,
                  "top": nh_wall(E, nu, R) * delta ** 1.5,
                  "cylinder": nh_wall(E, nu, R) * delta ** 1.5,
                  "pair": nh_pair(E, nu, R, R) * delta ** 1.5}
        for code in args.codes:
            WORK.mkdir(parents=True, exist_ok=True)
            data = WORK / f"hertz_{code}.data"
            write_data(data, x, r, Die(Rc, zb), top, 2 if code == "liggghts" else 1)
            out = subprocess.run([sys.executable, __file__, "_hertz_one", code, str(data),
                                  str(E), str(nu), str(delta)], capture_output=True, text=True,
                                 timeout=120)
            if out.returncode:
                print(out.stdout, out.stderr)
                raise SystemExit(f"{code} hertz check failed")
            f = np.array([float(v) for v in out.stdout.split()[-15:]]).reshape(5, 3)
            got = {"bottom": f[0, 2], "top": -f[1, 2], "cylinder": -f[2, 0],
                   "pair": -f[3, 0]}
            for kind, want in expect.items():
                rows.append({"code": code, "contact": kind, "delta": delta,
                             "expected_N": f"{want:.12g}", "code_N": f"{got[kind]:.12g}",
                             "rel_error": f"{abs(got[kind] / want - 1):.3e}"})
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "hertz_check.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    worst = max(float(r["rel_error"]) for r in rows)
    for r_ in rows:
        print(",".join(str(v) for v in r_.values()))
    print(f"wrote {path}; worst relative error {worst:.2e}")
    return 0 if worst < 1e-6 else 1


def _hertz_one(code, data, E, nu, delta):
    be = BACKENDS[code](WORK / f"hertz_{code}.log")
    be.setup(data, float(E), float(nu), 0.125, Die(1.0, 0.0), 2.0, 1e-6, 0.0, 0.01)
    be.run(0)
    f = be.gather("f")
    print(" ".join(f"{v:.17g}" for v in f.ravel()))


# ------------------------------------------------------------------------------------------
# run: quasi-static compaction
# ------------------------------------------------------------------------------------------
def targets(args, vs, area):
    h0 = args.height
    if args.gaps:
        return [float(g) for g in args.gaps.split(",")]
    if args.increment:
        return [h0 - args.increment * k for k in range(1, args.steps + 1)]
    rho0 = vs / (area * h0)
    return [vs / (area * (rho0 + (args.final_density - rho0) * k / args.steps))
            for k in range(1, args.steps + 1)]


def run(args):
    comm = comm_world()
    rank, size = (comm.Get_rank(), comm.Get_size()) if comm is not None else (0, 1)
    x, r = load_bed(args.bed)
    die = Die(args.die_radius, args.bottom)
    ev = Evaluator(r, args.E, args.nu, die)
    vs = float(np.sum(4.0 / 3.0 * math.pi * r ** 3))
    gaps = targets(args, vs, die.area)
    WORK.mkdir(parents=True, exist_ok=True)
    tag = f"{args.code}_n{len(r)}_np{size}{args.tag}"
    data = WORK / f"{tag}.data"
    if rank == 0:
        write_data(data, x, r, die, die.bottom + args.height, 2 if args.code == "liggghts" else 1)
    if comm is not None:
        comm.Barrier()
    m = DENSITY * 4.0 / 3.0 * math.pi * float(r.min()) ** 3
    e0 = ev.evaluate(x, die.bottom + args.height)
    # time step from the stiffest particle at the start, with head room for the step load
    dt = args.dt_factor * math.sqrt(m / (4.0 * e0["k_max"])) if args.dt is None else args.dt
    gamma = args.gamma_factor * m / dt if args.gamma is None else args.gamma
    be = BACKENDS[args.code](WORK / f"{tag}.log")
    be.setup(data, args.E, args.nu, float(r.mean()), die, die.bottom + args.height, dt, gamma,
             args.skin * float(r.mean()))
    rows = []

    def record(step, gap, e, secs, md, chk, conv, cpu=0.0):
        rho = vs / (die.area * (gap - 0.0))
        row = {"code": args.code, "n": len(r), "np": size, "step": step, "gap": gap,
               "rho": rho, "p_top": e["p_top"], "p_bottom": e["p_bottom"],
               "p_wall": e["p_wall"], "z_mean": e["z_mean"], "residual": e["residual"],
               "seconds": secs, "md_steps": md, "check_seconds": chk, "converged": int(conv),
               "n_pp": e["n_pp"], "n_pw": e["n_pw"], "cpu_seconds": cpu,
               "load1": os.getloadavg()[0]}
        rows.append(row)
        if rank == 0:
            print(f"{args.code} np{size} step {step} gap {gap:.6f} rho {rho:.4f} "
                  f"p_top {e['p_top']:.4f} p_bot {e['p_bottom']:.4f} p_wall {e['p_wall']:.4f} "
                  f"Z {e['z_mean']:.3f} res {e['residual']:.2e} {secs:.2f} s ({md} steps, "
                  f"check {chk:.2f} s, cpu {cpu:.2f} s, load {row['load1']:.2f})"
                  f"{'' if conv else ' NOT CONVERGED'}", flush=True)

    if rank == 0:
        print(f"{args.code}: n {len(r)} np {size} dt {dt:.4g} ms gamma {gamma:.4g} g/ms "
              f"(m {m:.4g} g, k_max {e0['k_max']:.4g} N/mm) tol {args.tol:g}", flush=True)
    gap_prev = args.height
    record(0, gap_prev, e0, 0.0, 0, 0.0, e0["residual"] < args.tol)
    for k, gap in enumerate(gaps, 1):
        top = die.bottom + gap
        tol = args.tol if (k == len(gaps) or args.tol_mid is None) else args.tol_mid
        cap = args.max_seconds if (k == len(gaps) or args.max_seconds_mid is None) \
            else args.max_seconds_mid
        t_run = t_chk = 0.0
        c0 = time.process_time()
        t0 = time.perf_counter()
        xk = be.gather("x")
        if args.predictor == "affine":
            s = gap / gap_prev
            xk[:, 2] = die.bottom + (xk[:, 2] - die.bottom) * s
            be.scatter_x(xk)
        be.set_top(top)
        be.zero_v()
        t_run += time.perf_counter() - t0
        cpu = time.process_time() - c0
        md, pre, conv = 0, True, False
        f_ref = e0["f_mean"] if k == 1 else e["f_mean"]
        while True:
            c1 = time.process_time()
            t0 = time.perf_counter()
            n0 = be.ntimestep()
            be.relax(args.chunk, pre, 0.5 * tol * f_ref, cap - t_run)
            t_run += time.perf_counter() - t0
            cpu += time.process_time() - c1
            md += be.ntimestep() - n0
            pre = False
            t0 = time.perf_counter()
            e = ev.evaluate(be.gather("x"), top)
            f_ref = e["f_mean"]
            t_chk += time.perf_counter() - t0
            conv = e["residual"] < tol
            stop = conv or md >= args.max_steps or t_run >= cap
            if comm is not None and size > 1:
                stop = comm.bcast(stop, root=0)   # wall clocks differ: rank 0 decides
            if stop:
                break
        record(k, gap, e, t_run, md, t_chk, conv, cpu)
        gap_prev = gap
    if args.save and rank == 0:
        xs = be.gather("x")
        with open(args.save, "w") as fh:
            fh.write("x,y,z,r\n")
            for p_, rr in zip(xs, r):
                fh.write(f"{p_[0]:.17g},{p_[1]:.17g},{p_[2]:.17g},{rr:.17g}\n")
        print(f"saved final positions to {args.save} (gap {gaps[-1]:.17g})")
    elif args.save:
        be.gather("x")
    be.close()
    if rank == 0:
        RESULTS.mkdir(parents=True, exist_ok=True)
        out = Path(args.out) if args.out else RESULTS / f"{tag}.csv"
        with open(out, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=COLUMNS)
            w.writeheader()
            for row in rows:
                w.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v)
                            for k, v in row.items()})
        print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------------------------------
def gran_petsc(args):
    """Run gran-petsc on the same bed/steps and convert its summary.csv to COLUMNS."""
    x, r = load_bed(args.bed)
    vs = float(np.sum(4.0 / 3.0 * math.pi * r ** 3))
    n = len(r)
    tag = f"gran-petsc_n{n}_np{args.np}{args.tag}"
    WORK.mkdir(parents=True, exist_ok=True)
    scene = WORK / f"{tag}.toml"
    # the beds are equilibria of compactions: near rho = 1 a pair overlaps by half a radius
    # (the 40,000 study's step 100, rows_1222: 0.51), so the unit-mistake guard sits above that
    scene.write_text(f"""[material]\nE = {args.E}\nnu = {args.nu}\n[particles]
file = "{Path(args.bed).resolve()}"\nmax_overlap = 0.75\n[die]\nradius = {args.die_radius}
bottom = {args.bottom}\nheight = {args.height!r}\nfinal_density = {args.final_density}
[load]\nsteps = {args.steps}\n""")
    out = WORK / tag
    exe = str(ROOT / ".venv" / "bin" / "gran-petsc")
    cmd = [exe, "run", str(scene), "--out", str(out), "--overwrite", "-gran_max_it",
           str(args.max_it)] + args.extra
    if args.np > 1:
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", str(args.np)] + cmd
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    import resource
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    if args.convert_only:
        proc = subprocess.CompletedProcess(cmd, -1, "", "(convert only)")
    else:
        try:
            proc = subprocess.run(cmd, env=env, timeout=args.timeout, capture_output=True,
                                  text=True)
        except subprocess.TimeoutExpired as exc:
            proc = subprocess.CompletedProcess(cmd, 124, exc.stdout or "", (exc.stderr or "")
                                               + f"\n(timed out after {args.timeout} s)")
            if isinstance(proc.stdout, bytes):
                proc.stdout, proc.stderr = proc.stdout.decode(), str(proc.stderr)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_total = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    if not args.convert_only:
        (WORK / f"{tag}.log").write_text(str(proc.stdout) + str(proc.stderr))
    print(proc.stdout[-3000:], proc.stderr[-2000:])
    rows = list(csv.DictReader(open(out / "summary.csv")))
    area = math.pi * args.die_radius ** 2
    RESULTS.mkdir(parents=True, exist_ok=True)
    dest = Path(args.out) if args.out else RESULTS / f"{tag}.csv"
    with open(dest, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for row in rows:
            rho = float(row["rho"])
            w.writerow({"code": "gran-petsc", "n": n, "np": args.np, "step": row["step"],
                        "gap": f"{vs / (area * rho):.10g}", "rho": row["rho"],
                        "p_top": row["p_top"], "p_bottom": row["p_bottom"],
                        "p_wall": row["p_wall"], "z_mean": row["z_mean"],
                        "residual": row["residual"], "seconds": row["seconds"],
                        "md_steps": row["newton_its"], "check_seconds": "",
                        "converged": int(float(row["residual"] or "inf") < 1e-6),
                        "n_pp": row["n_pp"], "n_pw": row["n_pw"], "cpu_seconds": "",
                        "load1": f"{load0:.2f}"})
    print(f"wrote {dest} (gran-petsc rc {proc.returncode}, {wall:.1f} s wall incl. start-up, "
          f"{cpu_total:.1f} s CPU all ranks, load at start {load0:.2f})")
    with open(WORK / "gran_petsc_totals.txt", "a") as fh:
        fh.write(f"{tag} wall {wall:.2f} cpu_all_ranks {cpu_total:.2f} load0 {load0:.2f} "
                 f"rc {proc.returncode}\n")
    return proc.returncode


def make_bed(args):
    sys.path.insert(0, str(ROOT))
    from gran_petsc.deposition import ballistic_deposition
    radii = np.full(args.n, args.radius)
    out = ballistic_deposition(radii, args.die_radius, args.bottom, rng=args.seed)
    x = out[0] if isinstance(out, tuple) else out
    x = np.asarray(x)[:, :3]
    with open(args.out, "w") as fh:
        fh.write("x,y,z,r\n")
        for p, rr in zip(x, radii):
            fh.write(f"{p[0]:.17g},{p[1]:.17g},{p[2]:.17g},{rr:.17g}\n")
    print(f"wrote {args.out}: {args.n} spheres, top {x[:, 2].max() + args.radius:.6f}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_hertz_one":
        _hertz_one(*argv[1:])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hertz-check")
    h.add_argument("--codes", nargs="+", default=["lammps", "liggghts"])
    h.add_argument("--E", type=float, default=7000.0)
    h.add_argument("--nu", type=float, default=0.35)
    q = sub.add_parser("run")
    q.add_argument("--code", choices=list(BACKENDS), required=True)
    q.add_argument("--bed", required=True)
    q.add_argument("--die-radius", type=float, default=1.0)
    q.add_argument("--bottom", type=float, default=0.0)
    q.add_argument("--height", type=float, required=True, help="initial punch gap")
    q.add_argument("--E", type=float, default=7000.0)
    q.add_argument("--nu", type=float, default=0.35)
    q.add_argument("--final-density", type=float, default=0.64)
    q.add_argument("--steps", type=int, default=6)
    q.add_argument("--gaps", help="comma-separated punch gaps (overrides the density steps)")
    q.add_argument("--increment", type=float, help="constant punch increment (mm)")
    q.add_argument("--tol", type=float, default=1e-6)
    q.add_argument("--tol-mid", type=float, help="tolerance for all but the last step (jamming)")
    q.add_argument("--max-seconds-mid", type=float, help="per-step cap for all but the last")
    q.add_argument("--dt", type=float, help="time step (ms); default from the stiffest contact")
    q.add_argument("--save", help="write the final positions as a bed CSV")
    q.add_argument("--chunk", type=int, default=500, help="MD steps between residual checks")
    q.add_argument("--max-steps", type=int, default=2_000_000)
    q.add_argument("--max-seconds", type=float, default=300.0, help="per load step")
    q.add_argument("--dt-factor", type=float, default=0.5)
    q.add_argument("--gamma-factor", type=float, default=0.01,
                   help="viscous damping gamma = factor * m / dt")
    q.add_argument("--gamma", type=float, help="viscous damping (g/ms), overrides factor")
    q.add_argument("--skin", type=float, default=0.1, help="neighbor skin / R_mean")
    q.add_argument("--predictor", choices=["affine", "none"], default="affine")
    q.add_argument("--tag", default="")
    q.add_argument("--out")
    g = sub.add_parser("gran-petsc", help="reference run of gran-petsc on the same bed")
    g.add_argument("--bed", required=True)
    g.add_argument("--die-radius", type=float, default=1.0)
    g.add_argument("--bottom", type=float, default=0.0)
    g.add_argument("--height", type=float, required=True)
    g.add_argument("--E", type=float, default=7000.0)
    g.add_argument("--nu", type=float, default=0.35)
    g.add_argument("--final-density", type=float, default=0.64)
    g.add_argument("--steps", type=int, default=6)
    g.add_argument("--np", type=int, default=1)
    g.add_argument("--max-it", type=int, default=1000)
    g.add_argument("--timeout", type=float, default=600)
    g.add_argument("--tag", default="")
    g.add_argument("--out")
    g.add_argument("--convert-only", action="store_true",
                   help="only convert an existing summary.csv (e.g. after a timeout)")
    g.add_argument("extra", nargs="*", help="extra PETSc options (after --)")
    b = sub.add_parser("make-bed")
    b.add_argument("--n", type=int, required=True)
    b.add_argument("--radius", type=float, default=0.125)
    b.add_argument("--die-radius", type=float, required=True)
    b.add_argument("--bottom", type=float, default=0.0)
    b.add_argument("--seed", type=int, default=1)
    b.add_argument("--out", required=True)
    a = p.parse_args(argv)
    return {"hertz-check": hertz_check, "run": run, "gran-petsc": gran_petsc,
            "make-bed": make_bed}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
