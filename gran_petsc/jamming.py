"""Jamming by the punch: lower the upper punch from the bed top until the bed carries load.

Protocol (paper Sec. 1: "progressively moving the upper punch until particle rearrangement
and small deformations lead to a jammed configuration"):
  * move the punch down by an increment (start: [jamming] increment x mean radius), scale
    the positions with the gap (-gran_jam_predictor affine: the compression need not travel
    down from the punch by relaxation: faster below the jamming point, bench/README), relax;
    a relaxed state whose mean contact force is below 1 % of the jamming force scale
    f_jam = p_jam (2R)^2 is unloaded (the bed rearranged without carrying load);
  * the increment grows x1.5 after an easy relaxation and halves after a failed one;
    relaxation slows down critically near the jamming point (10^4+ FIRE iterations at 1,000
    spheres), so a relaxation that fails within its budget (-gran_jam_fire_max_it) still
    decides: p_top < 0.1 p_jam counts as unloaded (relaxing further only lowers it),
    p_top >= p_jam as jammed (the final polish below then solves it in full); only in
    between is the increment halved, down to 1/32 R: there the state is taken as critical
    and solved in full (halving further only creeps along the jamming point);
  * a critical state that, solved in full, carries less than p_jam puts the approach in the
    critical zone: the increment goes back to R/4 and an unrelaxed in-between state is
    solved in full at once (at 40,000 spheres creeping by R/32 cost 10-15 min per
    Delta rho 4e-4, each floor state relaxing to no load; bench/README);
  * once a relaxed state carries p_top >= p_jam (default 1e-6 E) the bed is jammed; if the
    pressure overshot 10 p_jam, bisect the punch gap between the last unloaded and the
    jammed state (at most 6 times) to land in [p_jam, 10 p_jam];
  * the jammed state is then solved to the full force-balance tolerance: it is step 0; a
    jammed state taken at the critical point that does not converge is compressed by R/4
    more (at most 6 times) until one does.
During the approach the force-balance tolerance is 1e-4 (the intermediate states are not
results); only the jammed state is held to -gran_ftol.

Before each punch step and each push the state (gap, increment, pressure, positions, pushes
done) goes to ``checkpoint`` (the run's jamming.h5); ``start`` is such a state, read back by
--resume: at 40,000 spheres the jamming alone takes hours, so a killed run goes on from there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from petsc4py import PETSc

from gran_petsc import observables
from gran_petsc import options as gopt
from gran_petsc.errors import SolverFailure
from gran_petsc.parallel import log

APPROACH_FTOL = 1e-4
MAX_PUSH = 6            # extra increments when the critical jammed state does not converge


@dataclass
class JamResult:
    height: float
    rho: float
    p_top: float
    steps: int
    seconds: float


def jam(system, solver, die, jam_spec, solid_volume, log=log, checkpoint=None,
        start=None) -> JamResult:
    """Jam the bed; ``solver`` (the run's method) polishes the jammed state, FIRE approaches.
    checkpoint(state, X, X_loose) is called before each punch step; start = (state, x,
    x_loose) (owned rows) resumes the approach where such a call left it."""
    from gran_petsc.cascade import Cascade
    from gran_petsc.equilibrium import Equilibrium

    t0 = time.perf_counter()
    final_solver = solver
    cascade = Cascade(system, solver, fallback="fire")
    fire = Equilibrium(system, method="fire")
    fire.max_it = gopt.get_int("gran_jam_fire_max_it")
    E = sum(m.E for m in system.materials) / len(system.materials)
    p_jam = jam_spec["pressure"] or 1e-6 * E
    f_jam = p_jam * (2.0 * system.r_mean) ** 2
    fire.ftol, fire.f_unloaded = max(fire.ftol, APPROACH_FTOL), 0.01 * f_jam
    inc = jam_spec["increment"] * system.r_mean
    inc_max = 0.25 * system.r_mean
    inc_critical = inc_max / 8
    h = die.height0
    saved = system.X.duplicate()

    affine = gopt.get_str("gran_jam_predictor") == "affine"

    def relax(height, eq=fire, height_from=None):
        """Relax at punch gap `height`; from `height_from` the positions are first scaled
        with the gap (affine), so the compression need not travel down from the punch."""
        if affine and height_from is not None:
            die.compress(system.X.getArray().reshape(-1, 3), height_from, height)
        system.set_walls(die.walls(height))
        system.rebuild()
        res = eq.solve()
        ev = system.evaluate()
        p_top = observables.die_pressures(system, ev, system.wall_forces(ev), die, height)[0]
        return res, p_top

    def polish(height):
        """The jammed state to the full tolerance, solved as a load step is (cascade.Cascade:
        Hertz FIRE first, the method polishes, FIRE on to the tolerance when needed).
        Unconverged, it leaves the lower residual of FIRE's and the method's states (a push
        starts from it)."""
        final_solver.reset()   # depends only on its start: a resumed jamming is the same
        return relax(height, cascade)

    def solve_jammed(height, critical, pushed=0):
        """polish(); a critical jammed state that does not converge goes R/4 further
        (affine from the unconverged state), where the network is stiffer.  Each push is
        checkpointed; pushed > 0 resumes after that many pushes (X is the pushed state)."""
        nonlocal k
        res, p = polish(height)
        for i in range(pushed, MAX_PUSH if critical else 0):
            if res.converged:
                break
            status(k, height, p, res, f"jammed state not converged ({res.reason}, residual "
                   f"{res.residual:.1e}); one more increment")
            k += 1
            die.compress(system.X.getArray().reshape(-1, 3), height, height - inc_max)
            height -= inc_max
            system.X.copy(saved)
            save(height, p, pushes=i + 1)
            res, p = polish(height)
        if not res.converged:
            raise SolverFailure(f"the jammed state (rho {die.density(solid_volume, height):.4f}) "
                                f"did not converge to the force tolerance: {res.reason}")
        return height, res, p

    def save(height, p, pushes=0):
        """The checkpoint: enough to go on from here (the approach, or push `pushes`)."""
        if checkpoint is not None:
            checkpoint({"height": height, "p_top": p, "increment": inc, "punch_step": k,
                        "height_loose": h_loose, "pushes": pushes, "critical_zone": int(zone)},
                       system.X, x_loose)

    t_last = t0

    def status(k, height, p, res, note):
        """One progress line per punch step, with the seconds since the previous line."""
        nonlocal t_last
        now = time.perf_counter()
        log(f"jam {k:4d}  rho {die.density(solid_volume, height):.4f}  p_top {p:.3e} MPa  "
            f"its {res.iterations}  {now - t_last:.1f} s  {note}")
        t_last = now

    x_loose = system.X.duplicate()   # last unloaded state (at gap h_loose)
    k, pushed, h_loose, zone = 0, 0, h, False
    try:
        if start is None:
            res, p = relax(h)
            system.X.copy(x_loose)
        else:
            st, x, xl = start
            h, p, inc, k, h_loose = (float(st["height"]), float(st["p_top"]),
                                     float(st["increment"]), int(st["punch_step"]),
                                     float(st["height_loose"]))
            pushed = int(st.get("pushes", 0))   # > 0: stopped in solve_jammed's pushes
            zone = bool(st.get("critical_zone", 0))
            system.X.setArray(x.ravel())
            x_loose.setArray(xl.ravel())
            what = f"the push {pushed} of" if pushed else "the approach after"
            log(f"jam: resuming {what} punch step {k} (rho "
                f"{die.density(solid_volume, h):.4f}, p_top {p:.3e} MPa)")
        system.X.copy(saved)
        while True:
            critical = pushed > 0
            while p < p_jam and not pushed:
                save(h, p)
                k += 1
                if k > jam_spec["max_steps"]:
                    raise SolverFailure(
                        f"the bed did not jam within {jam_spec['max_steps']} punch steps "
                        f"(rho {die.density(solid_volume, h):.4f}, p_top {p:.2e} MPa < "
                        f"{p_jam:.2e}); raise [jamming] max_steps or increment")
                saved.copy(system.X)
                res, p_try = relax(h - inc, height_from=h)
                if not res.converged and p_try < 0.1 * p_jam:
                    h, p = h - inc, p_try
                    system.X.copy(saved)
                    h_loose = h
                    system.X.copy(x_loose)
                    status(k, h, p, res, f"unloaded (p_top < 0.1 p_jam; not relaxed: "
                           f"{res.reason})")
                    continue        # near the jamming point: the increment does not grow
                # at the increment floor, smaller increments only creep along the jamming
                # point (each relaxation failing its budget again): solve this state in full
                if not res.converged and (p_try >= p_jam or inc <= inc_critical or zone):
                    h, p = h - inc, p_try
                    system.X.copy(saved)
                    critical = True
                    what = ("jammed? (not relaxed: " if p_try >= p_jam else
                            "critical (not relaxed: ")
                    extra = ("" if p_try >= p_jam else ", critical zone" if zone else
                             ", increment at its floor")
                    status(k, h, p, res, f"{what}{res.reason}{extra}; solved in full below)")
                    break
                if not res.converged:
                    saved.copy(system.X)
                    status(k, h - inc, p_try, res, f"not relaxed ({res.reason}); increment "
                           "halved")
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
                if p <= 10 * p_jam or critical:   # bisection cannot relax at the critical point
                    break
                k += 1
                x_loose.copy(system.X)
                h_mid = 0.5 * (h + h_loose)
                res_m, p_m = relax(h_mid, height_from=h_loose)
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
            h, res, p = solve_jammed(h, critical, pushed)
            pushed = 0
            if p >= p_jam:
                break
            # the unrelaxed state only looked jammed: relaxed in full it carries less than
            # p_jam (at 40,000 spheres: no load, the bed rearranged); creeping on at the
            # floor would cost a full solve per R/32
            status(k, h, p, res, "below p_jam (relaxed in full); approach goes on by R/4 "
                   "(critical zone)")
            zone, inc = True, inc_max
            h_loose = h
            system.X.copy(x_loose)
            system.X.copy(saved)    # the approach goes on from the relaxed state
    finally:
        saved.destroy()
        x_loose.destroy()
    out = JamResult(h, die.density(solid_volume, h), p, k, time.perf_counter() - t0)
    log(f"jammed: rho {out.rho:.4f}, p_top {out.p_top:.3e} MPa after {k} punch steps "
        f"({out.seconds:.1f} s)")
    return out
