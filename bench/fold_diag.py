#!/usr/bin/env python3
"""Fold or solver?  The coupled tangent stiffness along a nonlocal compaction, near where it stops.

    .venv/bin/python bench/fold_diag.py --run bench/work/paper_study/n1000_nonlocal_nu0.45 \
        --steps 90,100,105,110
    .venv/bin/python bench/fold_diag.py --run bench/work/paper_study/n1000_nonlocal_nu0.45 \
        --steps checkpoint --refine 0.5:32

A load step of the nonlocal model can fail because the equilibrium path has no continuation
(a limit point: the law's fold, collectively) or because the solver does not find one that
exists.  At a limit point the tangent J = dF/dx of the force residual, with gamma_NL solved at
every x (the coupled problem the run solves), becomes singular.  For each written step of a
CLI run (and `checkpoint`: the last complete step in checkpoint.h5) this builds J by central
differences of the coupled residual over the dofs of the particles with 4 or more contacts
(rattlers left out, as in the output's rattler flag: their dofs are nearly free), at np 1, and
reports, scaled by the mean contact stiffness k (so Hertz beds of any E compare), after
deflating the rigid rotation about the die axis (a zero mode of frictionless spheres in a round
die; |J u| is reported):
sigma_min(J)/k, the smallest real part of an eigenvalue of J / k, and the smallest eigenvalue
of its symmetric part / k.  One row per step to --csv (default
bench/results/paper_study/fold_diag.csv, appended) with command, machine and date.
--refine then follows the path from the last state in small substeps with Newton alone, to
where it stops, and analyzes substeps on the way (3 x ~3 min at 1,000 spheres).
A smallest eigenvalue heading for 0 as rho approaches the failed step says: limit point; the
softest mode of the symmetric part tells whether it spans the bed or a few particles
(participation ratio, largest share of one particle).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import petsc4py

petsc4py.init(sys.argv[:1])

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402
from gran_petsc import observables  # noqa: E402
from gran_petsc import options as gopt  # noqa: E402
from gran_petsc.app import load_bed, make_die, make_system, make_walls, scene_from_arg  # noqa: E402
from gran_petsc.walls import Die  # noqa: E402


def read_state(run, step):
    """(x in bed order, rho, step number) of a written step or of the checkpoint."""
    if step == "checkpoint":
        with h5py.File(run / "checkpoint.h5", "r") as f:
            return f["particles/x"][()], float(f.attrs["rho"]), int(f.attrs["step"])
    with h5py.File(run / "results.h5", "r") as f:
        if str(step) not in f["steps"]:
            sys.exit(f"fold_diag: step {step} was not written in {run} (written: "
                     f"{', '.join(sorted(f['steps'].keys(), key=int))})")
        g = f["steps"][str(step)]
        return g["particles/x"][()], float(g.attrs["rho"]), int(step)


def tangent(system, dofs, h):
    """Central-difference dF/dx (F = net contact force per particle, coupled: gamma_NL solved
    at each x from the same start) on the given flat dof indices."""
    nl = system.nonlocal_model
    X = system.X
    x0 = X.getArray().copy()
    g0 = (nl.gamma_nl.copy(), nl.gamma_nl_w.copy()) if nl is not None else None
    J = np.empty((len(dofs), len(dofs)))

    def grad_at(xv):
        if nl is not None:
            nl.gamma_nl[:], nl.gamma_nl_w[:] = g0
        X.setArray(xv)
        return system.evaluate(X, frozen=False).grad.ravel()[dofs]

    for col, d in enumerate(dofs):
        xp, xm = x0.copy(), x0.copy()
        xp[d] += h
        xm[d] -= h
        J[:, col] = (grad_at(xp) - grad_at(xm)) / (2 * h)
    X.setArray(x0)
    if nl is not None:
        nl.gamma_nl[:], nl.gamma_nl_w[:] = g0
    return J


def _householder(u):
    """v with H = I - 2 v v^T taking the unit vector u to -+e_1."""
    v = u.copy()
    v[0] += np.copysign(1.0, u[0])
    return v / np.linalg.norm(v)


def deflate(J, u):
    """J on the complement of the unit vector u: (H J H)[1:, 1:], H the Householder
    reflection taking u to e_1 (u a null vector of J: the rest of the spectrum is kept)."""
    v = _householder(u)
    HJ = J - 2.0 * np.outer(v, v @ J)
    HJH = HJ - 2.0 * np.outer(HJ @ v, v)
    return HJH[1:, 1:]


def deflated_to_full(y, u):
    """A vector of the deflated space back in full coordinates: H [0, y]."""
    v = _householder(u)
    z = np.concatenate([[0.0], y])
    return z - 2.0 * v * (v @ z)


def analyze(scene_path, run, steps, h_rel, label):
    """One row per state: the deflated coupled tangent's smallest eigenvalues / k."""
    comm = MPI.COMM_WORLD
    scene = scene_from_arg(str(scene_path))
    scene.model["nonlocal_tol"] = 1e-13       # differences need the fixed point tight
    gopt.apply_scene(scene.solver)
    gopt.apply_builtin()
    bed = load_bed(scene, comm)
    die0 = make_die(scene, bed)
    rows = []
    for spec in steps:
        t0 = time.perf_counter()
        x, rho, step = read_state(run, spec)
        h = die0.height_for(bed.solid_volume(), rho)
        die = Die(die0.radius, die0.center, die0.bottom, h)
        walls, _, _ = make_walls(scene, die)
        system = make_system(scene, bed, walls, comm)
        if scene.model["contact"] != "hertz":
            from gran_petsc.nonlocal_model import attach

            attach(system, scene)
        gid = system.part.owned_gid
        system.X.setArray(x[gid].ravel())
        system.rebuild()
        ev = system.evaluate(frozen=False)
        k = system.mean_stiffness(ev)
        cnt = system.contacts.contact_counts(ev.state)
        keep = cnt >= observables.RATTLER_CONTACTS   # rattlers left out, as in the output
        dofs = (3 * np.flatnonzero(keep)[:, None] + np.arange(3)).ravel()
        J = tangent(system, dofs, h_rel * system.r_mean) / k
        # frictionless spheres in a round die: rotation about the die axis costs nothing
        xo = system.x_owned()[keep] - np.array([*die.center, 0.0])
        u = np.cross([0.0, 0.0, 1.0], xo).ravel()
        u /= np.linalg.norm(u)
        rot = float(np.linalg.norm(J @ u))
        J = deflate(J, u)
        sym = 0.5 * (J + J.T)
        eig = np.linalg.eigvals(J)
        w, V = np.linalg.eigh(sym)
        # the softest mode's spread over particles: participation ratio 1/(n sum a^2),
        # 1 = all particles alike, 1/n = one particle (a local event, not the bed)
        v = deflated_to_full(V[:, 0], u)
        a = (v.reshape(-1, 3) ** 2).sum(axis=1)
        a /= a.sum()
        row = {"date": time.strftime("%Y-%m-%dT%H:%M:%S"), "run": label,
               "step": step, "rho": rho, "residual": ev.residual, "mean_stiffness": k,
               "particles_kept": int(keep.sum()), "dofs": len(dofs),
               "rotation_mode_norm": rot,
               "sigma_min": float(np.linalg.svd(J, compute_uv=False).min()),
               "eig_min_real": float(eig.real.min()),
               "eig_max_abs_imag": float(np.abs(eig.imag).max()),
               "sym_eig_min": float(w[0]),
               "mode_participation": float(1.0 / (len(a) * np.sum(a ** 2))),
               "mode_max_particle_share": float(a.max()),
               "asymmetry": float(np.linalg.norm(J - J.T) / np.linalg.norm(J)),
               "seconds": time.perf_counter() - t0}
        print(" ".join(f"{k_}={v:.6g}" if isinstance(v, float) else f"{k_}={v}"
                       for k_, v in row.items()), flush=True)
        rows.append(row)
    return rows


def refine(tag_dir, spec, fraction, substeps, timeout):
    """From a state of a run, the CLI with Newton alone (no fallback, 3 cuts) over
    `fraction` of the run's load increment in `substeps` steps: where does it stop?
    Returns (scene, run dir, written substeps)."""
    run = tag_dir / "run"
    x, rho, step = read_state(run, spec)
    scene = scene_from_arg(str(tag_dir / "scene.toml"))
    rows = common.read_summary(run)
    rho0 = float(rows[0]["rho"])
    d_rho = (scene.die["final_density"] - rho0) / scene.load["steps"]
    with h5py.File(run / "results.h5", "r") as f:
        r = f["particles/radius"][()]
    wd = tag_dir / f"refine_step{step}"
    bed = common.write_bed_csv(wd / "bed.csv", x, r)
    rc = float(scene.die["radius"])
    mat = scene.materials[0]
    sc = common.write_scene(wd / "scene.toml", bed_file=bed, die_radius=rc,
                            height=common.height_for(r, rc, rho),
                            final_density=rho + fraction * d_rho, steps=substeps, E=mat.E,
                            nu=mat.nu, contact=scene.model["contact"], max_overlap=1.0)
    res = common.run_cli(sc, wd / "run", petsc=["-gran_fallback", "none", "-gran_max_cuts", "3"],
                         timeout=timeout, log=wd / "run.log")
    print("\n".join(res["out"].splitlines()[-8:]), flush=True)
    done = [int(r_["step"]) for r_ in common.read_summary(wd / "run")]
    return sc, wd / "run", done


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="paper-study tag directory "
                    "(holds scene.toml and run/)")
    ap.add_argument("--steps", required=True, help="written steps and/or 'checkpoint'")
    ap.add_argument("--refine", metavar="FRACTION:SUBSTEPS",
                    help="then, from the last of --steps: Newton alone over FRACTION of the "
                    "run's load increment in SUBSTEPS steps (into <run>/refine_step<k>/), and "
                    "the tangent at its first, middle and last converged substeps")
    ap.add_argument("--h", type=float, default=1e-6, help="difference step / mean radius")
    ap.add_argument("--timeout", type=int, default=1800, help="--refine's CLI run (s)")
    ap.add_argument("--csv", type=Path, default=common.RESULTS / "paper_study" / "fold_diag.csv")
    args = ap.parse_args()
    if MPI.COMM_WORLD.size != 1:
        sys.exit("fold_diag.py runs at np 1 (a dense tangent)")
    steps = [s if s == "checkpoint" else int(s) for s in args.steps.split(",")]
    rows = analyze(args.run / "scene.toml", args.run / "run", steps, args.h, args.run.name)
    if args.refine:
        frac, n = args.refine.split(":")
        sc, rdir, done = refine(args.run, steps[-1], float(frac), int(n), args.timeout)
        pick = sorted({done[0], done[len(done) // 2], done[-1]})
        rows += analyze(sc, rdir, pick, args.h, f"{args.run.name}/{rdir.parent.name}")
    cmd = " ".join(shlex.quote(a) for a in [common.PY] + sys.argv)
    old = common.read_csv_rows(args.csv) if args.csv.exists() else []
    for row in rows:
        row["command"] = cmd
    common.write_csv(args.csv, old + rows, command=cmd)


if __name__ == "__main__":
    main()
