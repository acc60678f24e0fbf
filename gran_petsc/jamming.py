"""Jamming by the punch: lower the upper punch from the bed top until the bed carries load.

Protocol (paper Sec. 1: "progressively moving the upper punch until particle rearrangement
and small deformations lead to a jammed configuration"):
  * move the punch down by an increment (start: [jamming] increment x mean radius), relax;
    a relaxed state whose mean contact force is below 1 % of the jamming force scale
    f_jam = p_jam (2R)^2 is unloaded (the bed rearranged without carrying load);
  * the increment grows x1.5 after an easy relaxation and halves after a failed one;
  * once a relaxed state carries p_top >= p_jam (default 1e-6 E) the bed is jammed; if the
    pressure overshot 10 p_jam, bisect the punch gap between the last unloaded and the
    jammed state (at most 6 times) to land in [p_jam, 10 p_jam];
  * the jammed state is then solved to the full force-balance tolerance: it is step 0.
During the approach the force-balance tolerance is 1e-4 (the intermediate states are not
results); only the jammed state is held to -gran_ftol.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from petsc4py import PETSc

from gran_petsc import observables
from gran_petsc.errors import SolverFailure
from gran_petsc.parallel import log

APPROACH_FTOL = 1e-4


@dataclass
class JamResult:
    height: float
    rho: float
    p_top: float
    steps: int
    seconds: float


def jam(system, solver, die, jam_spec, solid_volume, log=log) -> JamResult:
    """Jam the bed; ``solver`` (the run's method) polishes the jammed state, FIRE approaches."""
    from gran_petsc.equilibrium import Equilibrium

    t0 = time.perf_counter()
    final_solver = solver
    solver = Equilibrium(system, method="fire")
    solver.max_it = 20000
    E = sum(m.E for m in system.materials) / len(system.materials)
    p_jam = jam_spec["pressure"] or 1e-6 * E
    f_jam = p_jam * (2.0 * system.r_mean) ** 2
    inc = jam_spec["increment"] * system.r_mean
    inc_max = 0.25 * system.r_mean
    h = die.height0
    saved = system.X.duplicate()
    ftol, unloaded = solver.ftol, solver.f_unloaded
    solver.ftol, solver.f_unloaded = max(ftol, APPROACH_FTOL), 0.01 * f_jam

    def relax(height):
        system.set_walls(die.walls(height))
        system.rebuild()
        res = solver.solve()
        ev = system.evaluate()
        p_top = observables.die_pressures(system, ev, system.wall_forces(ev), die, height)[0]
        return res, p_top

    def status(k, height, p, res, note):
        log(f"jam {k:4d}  rho {die.density(solid_volume, height):.4f}  p_top {p:.3e} MPa  "
            f"its {res.iterations}  {note}")

    x_loose = system.X.duplicate()   # last unloaded state (at gap h_loose)
    k = 0
    try:
        res, p = relax(h)
        system.X.copy(saved)
        system.X.copy(x_loose)
        h_loose = h
        while p < p_jam:
            k += 1
            if k > jam_spec["max_steps"]:
                raise SolverFailure(
                    f"the bed did not jam within {jam_spec['max_steps']} punch steps "
                    f"(rho {die.density(solid_volume, h):.4f}, p_top {p:.2e} MPa < "
                    f"{p_jam:.2e}); raise [jamming] max_steps or increment")
            saved.copy(system.X)
            res, p_try = relax(h - inc)
            if not res.converged:
                saved.copy(system.X)
                status(k, h - inc, p_try, res, f"not relaxed ({res.reason}); increment halved")
                inc *= 0.5
                if inc < 1e-6 * system.r_mean:
                    raise SolverFailure(f"jamming stalled at rho "
                                        f"{die.density(solid_volume, h):.4f}: {res.reason}")
                continue
            h, p = h - inc, p_try
            system.X.copy(saved)
            if p < p_jam:
                h_loose = h
                system.X.copy(x_loose)
            status(k, h, p, res, "jammed" if p >= p_jam else "unloaded")
            if res.iterations < 1000:
                inc = min(1.5 * inc, inc_max)
        for _ in range(6):  # bisect back toward the jamming point when we overshot
            if p <= 10 * p_jam:
                break
            k += 1
            x_loose.copy(system.X)
            h_mid = 0.5 * (h + h_loose)
            res_m, p_m = relax(h_mid)
            if not res_m.converged:
                break
            if p_m >= p_jam:
                h, p = h_mid, p_m
                system.X.copy(saved)
            else:
                h_loose = h_mid
                system.X.copy(x_loose)
            status(k, h_mid, p_m, res_m, "jammed (bisection)" if p_m >= p_jam
                   else "unloaded (bisection)")
        saved.copy(system.X)
        solver = final_solver
        res, p = relax(h)
        if not res.converged:
            # as in a load step (loading.Compaction): FIRE all the way to the tolerance, then
            # the method checks (the nonlocal Newton-Krylov polish fails from FIRE's 1e-3)
            saved.copy(system.X)
            solver = Equilibrium(system, method="fire")
            solver.ftol, solver.max_it = final_solver.ftol, 60000
            relax(h)
            solver = final_solver
            res, p = relax(h)
        if not res.converged:
            raise SolverFailure(f"the jammed state (rho {die.density(solid_volume, h):.4f}) did "
                                f"not converge to the force tolerance: {res.reason}")
    finally:
        solver.ftol, solver.f_unloaded = ftol, unloaded
        saved.destroy()
        x_loose.destroy()
    out = JamResult(h, die.density(solid_volume, h), p, k, time.perf_counter() - t0)
    log(f"jammed: rho {out.rho:.4f}, p_top {out.p_top:.3e} MPa after {k} punch steps "
        f"({out.seconds:.1f} s)")
    return out
