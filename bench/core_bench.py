#!/usr/bin/env python3
"""Core benchmark: per-Newton-iteration cost by phase, size scaling, memory, KSP vs bandwidth,
and the time of one real load step from `-log_view`.

Driver (serial; spawns one `mpirun -n P` worker per (N, P)):

    .venv/bin/python bench/core_bench.py --quick                # N = 1k, 5k; np 1, 2
    .venv/bin/python bench/core_bench.py --sizes 1000,5000,20000,40000 --np 1,2
    .venv/bin/python bench/core_bench.py --logview-sizes 1000,5000 --no-phases

Worker (what the driver runs; may be run by hand):

    mpirun -n 2 .venv/bin/python bench/core_bench.py --worker --n 40000 --json out.json

Bed: N spheres of R = 0.125 mm, ballistic deposition (gran_petsc.deposition) in a die of
radius 5 mm (N/40000)^(1/3) (the paper's 40,000 fill a 10 mm die), compressed affinely
along z to rho = 0.65 (--rho): a compressed, non-equilibrium state.  Phases timed in-process
with the package API: contact detection (ParticleSystem.rebuild, with its sub-phases halo /
Verlet list / contact constants / matrix pattern), contact evaluation (evaluate, cache
cleared), assembly (assemble), and one KSP solve K s = -g (CG + Jacobi, rtol 1e-6).

Outputs in bench/results/core/: phases.csv (one row per N, np), scaling.csv + scaling.png
(cost vs N at np 2, fitted exponent), logview.csv (load step time by PETSc stage/event).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

OUT = common.RESULTS / "core"
R = common.R_PAPER
E, NU = 7000.0, 0.35
RHO_125 = (1.0 - 0.59) / 125      # one load step of the paper's 125 (jamming ~0.59 -> 1)


def vm_hwm_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM"):
            return int(line.split()[1])
    return -1


def vm_rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1])
    return -1


# ------------------------------------------------------------------------------------------
# worker
def worker(args, petsc_argv):
    import petsc4py

    petsc4py.init([sys.argv[0]] + petsc_argv)
    import numpy as np
    from mpi4py import MPI
    from petsc4py import PETSc

    from gran_petsc import neighbors
    from gran_petsc import options as gopt
    from gran_petsc.assembly import Stiffness
    from gran_petsc.bed import Bed
    from gran_petsc.contacts import Contacts
    from gran_petsc.parallel import Halo
    from gran_petsc.scene import Material
    from gran_petsc.system import ParticleSystem
    from gran_petsc.walls import Die

    comm = MPI.COMM_WORLD
    rank, size = comm.rank, comm.size
    gopt.apply_builtin()
    hwm_import = vm_hwm_kib()
    rss_import = vm_rss_kib()
    data = None
    if rank == 0:
        x, r, rc = common.deposited_bed(args.n, seed=args.seed)
        x, rc, h = common.compress(x, r, rc, args.rho, mode=args.compress)
        data = (x, r, rc, h)
    x, r, rc, h = comm.bcast(data, root=0)
    n = len(r)
    bed = Bed(x=x, r=r, species=np.zeros(n, np.int64))
    die = Die(rc, (0.0, 0.0), 0.0, h)
    rss_bed = vm_rss_kib()

    def timed(fn, reps):
        ts = []
        for _ in range(reps):
            comm.Barrier()
            t0 = time.perf_counter()
            fn()
            comm.Barrier()
            ts.append(time.perf_counter() - t0)
        return ts

    system = ParticleSystem(comm, bed, [Material(E, NU)], die.walls(h),
                            skin=gopt.get_real("gran_skin"),
                            mat_type=gopt.get_str("gran_mat_type"),
                            stiffness=gopt.get_str("gran_stiffness"))
    res = {"n": n, "np": size, "rho": args.rho, "compress": args.compress, "die_radius": rc,
           "height": h, "reps": args.reps}
    # memory of the working state alone: one rebuild + evaluation + assembly (+ KSP below)
    comm.Barrier()
    t0 = time.perf_counter()
    system.rebuild()
    comm.Barrier()
    t_first = time.perf_counter() - t0
    system.assemble(system.X)
    hwm_state = vm_hwm_kib()
    t_rebuild = [t_first] + timed(system.rebuild, args.reps - 1)

    # sub-phases of rebuild (same calls as ParticleSystem.rebuild, timed one by one)
    sub = {"halo": [], "verlet": [], "contacts": [], "pattern": []}
    for _ in range(args.reps):
        comm.Barrier()
        t0 = time.perf_counter()
        width = 2.0 * float(system.r.max()) + system.margin
        halo = Halo(system.part, system.x_owned(), width)
        xl = halo.gather(system.X)
        t1 = time.perf_counter()
        rl = system.r[halo.petsc]
        nl = neighbors.build(xl, rl, halo.petsc, system.n_owned, system.walls, system.margin)
        t2 = time.perf_counter()
        con = Contacts(nl, rl, system.species[halo.petsc], system.materials, system.n_owned,
                       system.law)
        t3 = time.perf_counter()
        K = Stiffness(con, halo.petsc, system.part.start, system.part.n_total, comm,
                      system.mat_type)
        t4 = time.perf_counter()
        comm.Barrier()
        sub["halo"].append(t1 - t0)
        sub["verlet"].append(t2 - t1)
        sub["contacts"].append(t3 - t2)
        sub["pattern"].append(t4 - t3)
        K.destroy()
        halo.destroy()

    def ev_fresh():
        system._cache = []
        return system.evaluate()

    t_eval = timed(ev_fresh, args.reps)
    ev = system.evaluate()
    t_asm = timed(lambda: system.assemble(system.X), args.reps)
    Kmat = system.assemble(system.X)
    info = Kmat.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)
    nnz = float(info["nz_used"])
    rows = 3 * n
    c, s = system.contacts, ev.state
    stats = system.part.sum_array([np.dot(c.weight, np.ones(c.m)),
                                   np.dot(c.weight[s.P > 0], np.ones(int((s.P > 0).sum()))),
                                   float(len(c.wp)), float((s.Pw > 0).sum())])
    res.update(candidates_pp=stats[0], active_pp=stats[1], candidates_pw=stats[2],
               active_pw=stats[3], residual=ev.residual, nnz=nnz, rows=rows,
               stiffness_geometric=bool(system.stiffness == "exact" or
                                        (system.stiffness == "auto" and ev.residual < 1e-2)))

    # KSP solve K s = -g
    ksp = PETSc.KSP().create(comm=comm)
    ksp.setType("cg")
    ksp.getPC().setType("jacobi")
    ksp.setTolerances(rtol=args.ksp_rtol, max_it=args.ksp_max_it)
    ksp.setOptionsPrefix("bench_")
    ksp.setFromOptions()
    ksp.setOperators(Kmat)
    b = system.X.duplicate()
    sol = system.X.duplicate()
    b.setArray(-ev.grad.ravel())
    ksp.setUp()
    t_ksp, its = [], []
    for _ in range(args.ksp_reps):
        sol.set(0.0)
        comm.Barrier()
        t0 = time.perf_counter()
        ksp.solve(b, sol)
        comm.Barrier()
        t_ksp.append(time.perf_counter() - t0)
        its.append(ksp.getIterationNumber())
    reason = int(ksp.getConvergedReason())
    # MatMult alone (the bandwidth-bound kernel)
    y = b.duplicate()
    nmult = max(5, min(200, int(2e8 / max(nnz, 1))))
    comm.Barrier()
    t0 = time.perf_counter()
    for _ in range(nmult):
        Kmat.mult(b, y)
    comm.Barrier()
    t_mult = (time.perf_counter() - t0) / nmult

    hwm_end = vm_hwm_kib()
    # STREAM-like copy bandwidth, all ranks at once (aggregate = sum over ranks)
    m = args.stream_mb * 2**20 // 8
    a1 = np.ones(m)
    a2 = np.empty(m)
    best = np.inf
    for _ in range(5):
        comm.Barrier()
        t0 = time.perf_counter()
        np.copyto(a2, a1)
        comm.Barrier()
        best = min(best, time.perf_counter() - t0)
    bw_rank = 2 * 8 * m / best     # bytes read + written
    del a1, a2
    bw = comm.allreduce(bw_rank, op=MPI.SUM)

    hw = comm.gather(hwm_end, root=0)
    hws = comm.gather(hwm_state, root=0)
    hwi = comm.gather(hwm_import, root=0)
    rssi = comm.gather(rss_import, root=0)
    rssb = comm.gather(rss_bed, root=0)
    owned = comm.gather(system.n_owned, root=0)
    ghosts = comm.gather(system.halo.n_ghost, root=0)
    med = lambda v: float(np.median(v))   # noqa: E731
    if rank == 0:
        bytes_mat = nnz * (8 + 4) + rows * 4
        res.update(
            rebuild_s=med(t_rebuild), rebuild_min_s=min(t_rebuild),
            rebuild_halo_s=med(sub["halo"]), rebuild_verlet_s=med(sub["verlet"]),
            rebuild_contacts_s=med(sub["contacts"]), rebuild_pattern_s=med(sub["pattern"]),
            evaluate_s=med(t_eval), evaluate_min_s=min(t_eval),
            assemble_s=med(t_asm), assemble_min_s=min(t_asm),
            ksp_s=med(t_ksp), ksp_its=int(np.median(its)), ksp_reason=reason,
            ksp_per_it_s=med(t_ksp) / max(1, int(np.median(its))),
            matmult_s=t_mult, matrix_bytes=bytes_mat, stream_copy_GBps=bw / 1e9,
            matmult_bound_s=bytes_mat / bw,
            ksp_it_over_bound=(med(t_ksp) / max(1, int(np.median(its)))) / (bytes_mat / bw),
            matmult_over_bound=t_mult / (bytes_mat / bw),
            vmhwm_kib_ranks=";".join(map(str, hw)), vmhwm_import_kib_ranks=";".join(map(str, hwi)),
            vmhwm_max_kib=max(hw), vmhwm_sum_kib=sum(hw),
            mem_per_particle_B=(sum(hw) - sum(rssi)) * 1024 / n,
            vmhwm_state_kib_ranks=";".join(map(str, hws)),
            mem_per_particle_state_B=(sum(hws) - sum(rssi)) * 1024 / n,
            rss_bed_kib_rank0=rssb[0],
            n_owned_ranks=";".join(map(str, owned)), n_ghost_ranks=";".join(map(str, ghosts)),
            load1=common.load1())
        res["iteration_s"] = res["evaluate_s"] + res["assemble_s"] + res["ksp_s"]
        res["detect_plus_assembly_s"] = res["rebuild_s"] + res["assemble_s"]
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
        print(json.dumps({k: res[k] for k in ("n", "np", "rebuild_s", "evaluate_s",
                                              "assemble_s", "ksp_s", "ksp_its", "load1")}))
    ksp.destroy()


# ------------------------------------------------------------------------------------------
# -log_view of a real CLI run
def parse_log_view(text):
    """Stage times and per-stage event (count, max time) from PETSc -log_view output."""
    stages, events, stage = {}, {}, None
    in_stages = False
    for line in text.splitlines():
        if line.startswith("Summary of Stages"):
            in_stages = True
            continue
        if in_stages:
            m = re.match(r"\s*(\d+):\s+([\w ]+?):\s+([0-9.eE+-]+)\s+([0-9.]+)%", line)
            if m:
                stages[m.group(2).strip()] = float(m.group(3))
                continue
            if line.strip().startswith("---") or line.startswith("----"):
                in_stages = False
        m = re.match(r"--- Event Stage \d+: (.+)", line)
        if m:
            stage = m.group(1).strip()
            continue
        if stage:
            parts = line.split()
            if len(parts) >= 5 and re.match(r"^[A-Za-z]\w*$", parts[0]):
                try:
                    cnt, tmax = int(parts[1]), float(parts[3])
                except ValueError:
                    continue
                events[(stage, parts[0])] = (cnt, tmax)
    return stages, events


def prepare_equilibrium(n, rho, np_, timeout, tag=""):
    """Equilibrium at rho (CLI run from the affinely compressed bed: its step 0), cached."""
    wd = common.WORK / "core" / f"eq_n{n}{tag}"
    bed_eq = wd / "bed_eq.csv"
    meta = wd / "eq.json"
    if bed_eq.exists() and meta.exists():
        return bed_eq, json.loads(meta.read_text())
    x, r, rc = common.deposited_bed(n)
    x, rc, h = common.compress(x, r, rc, rho, mode="uniaxial")
    bed0 = common.write_bed_csv(wd / "bed_affine.csv", x, r)
    # step 0 = equilibrium at the compressed state; a tiny step 1 keeps final_density > rho0
    vs = float((4 / 3 * 3.141592653589793 * r ** 3).sum())
    rho0 = vs / (3.141592653589793 * rc ** 2 * h)
    sc = common.write_scene(wd / "scene_eq.toml", bed_file=bed0, die_radius=rc, height=h,
                            final_density=rho0 * (1 + 1e-7), steps=1, max_overlap=0.9,
                            contacts=False)
    res = common.run_cli(sc, wd / "run_eq", np_=np_, timeout=timeout, log=wd / "run_eq.log")
    rows = common.read_summary(wd / "run_eq")
    if not rows:
        raise RuntimeError(f"equilibrium run failed (rc {res['rc']}): see {wd / 'run_eq.log'}")
    xs, rs, rho_s = common.state_from_run(wd / "run_eq", 0)
    common.write_bed_csv(bed_eq, xs, rs)
    info = {"n": n, "die_radius": rc, "height": h, "rho": rho_s,
            "step0_seconds": rows[0]["seconds"], "step0_its": rows[0]["newton_its"],
            "np": np_, "rc": res["rc"], "wall": res["wall"], "load1": res["load1_after"]}
    meta.write_text(json.dumps(info, indent=1))
    return bed_eq, info


def logview_run(n, np_, timeout, rho=0.65, extra=()):
    bed_eq, info = prepare_equilibrium(n, rho, 2, timeout)
    wd = common.WORK / "core" / f"eq_n{n}"
    sc = common.write_scene(wd / "scene_step.toml", bed_file=bed_eq, die_radius=info["die_radius"],
                            height=info["height"], final_density=info["rho"] + RHO_125, steps=1,
                            max_overlap=0.9, contacts=False)
    out = wd / f"run_step_np{np_}"
    res = common.run_cli(sc, out, petsc=["-log_view", *extra], np_=np_, timeout=timeout,
                         log=wd / f"run_step_np{np_}.log")
    rows = common.read_summary(out)
    stages, events = parse_log_view(res["out"])
    row = {"n": n, "np": np_, "rho0": info["rho"], "d_rho": RHO_125, "rc": res["rc"],
           "status": common.classify(res), "wall_s": res["wall"],
           "load1_before": res["load1_before"], "load1_after": res["load1_after"],
           "prep_step0_seconds": info["step0_seconds"], "prep_step0_its": info["step0_its"]}
    for r_ in rows:
        k = int(r_["step"])
        row[f"step{k}_seconds"] = r_["seconds"]
        row[f"step{k}_its"] = r_["newton_its"]
    for st in ("Main Stage", "GranSolve", "GranOutput"):
        row[f"stage_{st.replace(' ', '')}_s"] = stages.get(st, float("nan"))
    for ev in ("GranContactDetect", "GranContactEval", "GranAssembly", "GranNonlocal",
               "KSPSolve", "MatMult", "SNESSolve", "TaoSolve"):
        row[f"{ev}_count"] = events.get(("GranSolve", ev), (0, 0.0))[0]
        row[f"{ev}_s"] = events.get(("GranSolve", ev), (0, 0.0))[1]
    row["command"] = res["cmd"]
    return row


# ------------------------------------------------------------------------------------------
# driver
def run_worker(n, np_, args):
    js = common.WORK / "core" / f"phases_n{n}_np{np_}.json"
    cmd = [common.PY, str(HERE / "core_bench.py"), "--worker", "--n", str(n), "--json", str(js),
           "--rho", str(args.rho), "--reps", str(args.reps), "--compress", args.compress,
           "--stream-mb", str(args.stream_mb), "--ksp-reps", str(args.ksp_reps),
           "--ksp-max-it", str(args.ksp_max_it), "--ksp-rtol", str(args.ksp_rtol)]
    if np_ > 1:
        cmd = ["mpirun", "-n", str(np_)] + cmd
    cmd = ["timeout", "-k", "10", str(args.timeout)] + cmd
    env = dict(os.environ, **common.MPI_ENV)
    if js.exists():
        js.unlink()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    print(f"[core] n={n} np={np_}: rc {p.returncode}, {time.perf_counter() - t0:.1f} s, "
          f"load {common.load1():.2f}", flush=True)
    if p.returncode != 0 or not js.exists():
        print(p.stdout[-2000:], p.stderr[-3000:])
        return {"n": n, "np": np_, "error": f"rc {p.returncode}"}
    r = json.loads(js.read_text())
    r["command"] = " ".join(shlex.quote(c) for c in cmd)
    return r


def fit_scaling(rows, out_png):
    import numpy as np
    from scipy.optimize import curve_fit

    fits = []
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for key, lab in (("rebuild_s", "contact detection (rebuild)"),
                     ("evaluate_s", "contact evaluation"), ("assemble_s", "assembly"),
                     ("ksp_s", "KSP solve (CG+Jacobi, 1e-6)"),
                     ("ksp_per_it_s", "per KSP iteration"),
                     ("iteration_s", "eval+assembly+KSP")):
        pts = [(r["n"], r[key]) for r in rows if key in r and r[key] == r[key]]
        if len(pts) < 2:
            continue
        N, T = map(np.array, zip(*sorted(pts)))
        f = lambda n, a, b: a * (n / 1e4) ** b   # noqa: E731
        try:
            # relative errors (sigma = T): every size weighs the same
            (a, b), cov = curve_fit(f, N, T, p0=(T[-1] / (N[-1] / 1e4), 1.0), sigma=T,
                                    maxfev=20000)
            sb = float(np.sqrt(cov[1, 1])) if np.all(np.isfinite(cov)) else float("nan")
        except Exception:   # noqa: BLE001
            a = b = sb = float("nan")
        fits.append({"phase": key, "np": rows[0]["np"], "sizes": ";".join(map(str, N)),
                     "a_s_at_1e4": a, "exponent": b, "exponent_stderr": sb,
                     "model": "t = a (N/1e4)^b, scipy.optimize.curve_fit, sigma = t",
                "load1_range": f"{min(r['load1'] for r in rows):.2f}-"
                               f"{max(r['load1'] for r in rows):.2f}"})
        ax.loglog(N, T, "o-", label=f"{lab}: N^{b:.2f}")
    ax.set_xlabel("particles N")
    ax.set_ylabel("seconds (median)")
    ax.set_title(f"gran-petsc phase cost vs N, np={rows[0]['np']}, rho=0.65 (affine)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fits


def driver(args):
    sizes = [int(s) for s in args.sizes.split(",") if s]
    nps = [int(s) for s in args.np.split(",") if s]
    OUT.mkdir(parents=True, exist_ok=True)
    cmd = " ".join(shlex.quote(a) for a in [common.PY] + sys.argv)
    rows = []
    if not args.no_phases:
        for n in sizes:
            common.deposited_bed(n)     # serial deposition, cached for the workers
            for p in nps:
                rows.append(run_worker(n, p, args))
        if args.merge and (OUT / "phases.csv").exists():
            # keep earlier rows of other (N, np); numeric fields back to numbers
            new_keys = {(r["n"], r["np"]) for r in rows}
            for old in common.read_csv_rows(OUT / "phases.csv"):
                for k, v in old.items():
                    try:
                        old[k] = int(v) if k in ("n", "np", "ksp_its", "reps") else float(v)
                    except (TypeError, ValueError):
                        pass
                if (old["n"], old["np"]) not in new_keys:
                    rows.append(old)
            rows.sort(key=lambda r: (r["n"], r["np"]))
        # speed-up np1 -> np2
        by = {(r["n"], r["np"]): r for r in rows if "error" not in r}
        for r in rows:
            base = by.get((r["n"], 1))
            if base and "error" not in r:
                for k in ("rebuild_s", "evaluate_s", "assemble_s", "ksp_s", "iteration_s"):
                    r[f"speedup_{k}"] = base[k] / r[k] if r[k] > 0 else float("nan")
        common.write_csv(OUT / "phases.csv", rows, command=cmd,
                         extra={"bed": "ballistic deposition R=0.125 mm, die radius "
                                "5 mm (N/40000)^(1/3), affine z-compression to rho=0.65",
                                "targets": "detect+assembly <= 0.5 s/iteration at np1 40k; "
                                "np2 speed-up >= 1.7x; load step <= 30 s at np2 40k"})
        for p in nps:
            rp = [r for r in rows if r.get("np") == p and "error" not in r]
            if len(rp) >= 2:
                fits = fit_scaling(rp, OUT / f"scaling_np{p}.png")
                common.write_csv(OUT / f"scaling_np{p}.csv", fits, command=cmd)
    lv = []
    for n in [int(s) for s in args.logview_sizes.split(",") if s]:
        for p in [int(s) for s in args.logview_np.split(",") if s]:
            try:
                lv.append(logview_run(n, p, args.step_timeout))
            except Exception as e:   # noqa: BLE001
                lv.append({"n": n, "np": p, "status": "error", "error": str(e)[:300]})
            print(f"[core] log_view n={n} np={p}: {lv[-1].get('status')} "
                  f"step1 {lv[-1].get('step1_seconds')} s", flush=True)
    if lv:
        common.write_csv(OUT / "logview.csv", lv, command=cmd,
                         extra={"what": "one Hertz load step of d_rho=(1-0.59)/125 from an "
                                "equilibrium at rho~0.65 (step 0 of a previous run from the "
                                "affine bed), `gran-petsc run SCENE -log_view`; times are the "
                                "max over ranks in stage GranSolve"})
    print(f"[core] wrote {OUT}")


def main():
    petsc_argv, mine = common.split_petsc_argv(sys.argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--quick", action="store_true", help="N = 1000, 5000; np 1, 2; log_view 1000")
    ap.add_argument("--size", "--sizes", dest="sizes", default=None,
                    help="comma list of N (default 1000,5000,20000,40000)")
    ap.add_argument("--np", default="1,2")
    ap.add_argument("--n", type=int, default=1000, help="worker: particles")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rho", type=float, default=0.65)
    ap.add_argument("--compress", default="uniaxial", choices=["uniaxial", "isotropic"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--ksp-reps", type=int, default=2)
    ap.add_argument("--ksp-rtol", type=float, default=1e-6)
    ap.add_argument("--ksp-max-it", type=int, default=20000)
    ap.add_argument("--stream-mb", type=int, default=256)
    ap.add_argument("--json", default=str(common.WORK / "core" / "phases.json"))
    ap.add_argument("--timeout", type=int, default=900, help="per worker run (s)")
    ap.add_argument("--no-phases", action="store_true", help="only the -log_view part")
    ap.add_argument("--merge", action="store_true",
                    help="keep rows of other (N, np) already in results/core/phases.csv")
    ap.add_argument("--logview-sizes", default=None, help="N for the CLI -log_view load step")
    ap.add_argument("--logview-np", default="1,2")
    ap.add_argument("--step-timeout", type=int, default=900)
    args = ap.parse_args(mine)
    if args.worker:
        return worker(args, petsc_argv)
    if args.sizes is None:
        args.sizes = "1000,5000" if args.quick else "1000,5000,20000,40000"
    if args.logview_sizes is None:
        args.logview_sizes = "1000" if args.quick else "1000,5000"
    driver(args)


if __name__ == "__main__":
    main()
