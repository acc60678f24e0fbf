"""One equilibrium at fixed walls: the run's method and the FIRE fallback, in which order.

Used by every full solve: each load step (loading.Compaction) and the jammed state
(jamming.jam).  -gran_step_start fire: FIRE first; method: the method first and FIRE when it
fails; auto (default): as fire, but a Hertz load step whose start is well above jamming
(-gran_lbfgs_z contacts per particle) starts with L-BFGS (skin -gran_lbfgs_skin), FIRE going
on only when it fails, and the method checks; so does the Hertz equilibrium that a nonlocal
step solves first (hertz-first).  Hertz: FIRE follows the rearrangement to
-gran_fallback_ftol, then the method polishes with at most -gran_polish_max_it iterations
(default 0: FIRE from rest goes on to -gran_ftol, the method checks).  Nonlocal: FIRE on
the coupled forces to -gran_ftol (-gran_fallback_nonlocal coupled; with -gran_polish_max_it
> 0 to -gran_fallback_ftol and the method polishes), or first the Hertz equilibrium, solved
as above (not LM's check where FIRE stopped short of it), and the coupled FIRE from it
(hertz-first), and the method checks (not when FIRE stopped short: the step fails).  If a
polish fails, FIRE converges to -gran_ftol (3x -gran_fallback_max_it) and the method checks.
"""

from __future__ import annotations

import time

from gran_petsc import observables
from gran_petsc import options as gopt
from gran_petsc.equilibrium import Equilibrium, SolveResult
from gran_petsc.parallel import log


def _not_checked(fb) -> SolveResult:
    """Nonlocal: a coupled FIRE short of -gran_ftol is not handed to Newton-Krylov."""
    return SolveResult(False, "not checked (FIRE short of its tolerance)", 0, 0, fb.residual)


class Cascade:
    def __init__(self, system, solver, fallback=None):
        """fallback: "fire" or "none"; default -gran_fallback (the jamming always has FIRE)."""
        self.system, self.solver = system, solver
        self.max_rebuilds = 50
        self.fallback = None
        start = gopt.get_str("gran_step_start")
        self.fire_first = start in ("fire", "auto")
        self.polish_max_it = gopt.get_int("gran_polish_max_it")
        fallback = fallback or gopt.get_str("gran_fallback")
        if fallback == "fire" and solver.method != "fire":
            self.fallback = Equilibrium(system, method="fire")
            self.fallback.ftol = max(solver.ftol, gopt.get_real("gran_fallback_ftol"))
            self.fallback.max_it = gopt.get_int("gran_fallback_max_it")
        # auto: compacted Hertz steps start with L-BFGS (40,000 spheres, steps 86-95 side by
        # side: 0.67x FIRE's time, half its iterations; bench/README.md "L-BFGS first")
        self.lbfgs = None
        if start == "auto" and self.fallback is not None and solver.method != "lbfgs":
            self.lbfgs = Equilibrium(system, method="lbfgs")
            self.lbfgs.max_it = gopt.get_int("gran_lbfgs_max_it")
            self.lbfgs_z = gopt.get_real("gran_lbfgs_z")
            self.lbfgs_skin = gopt.get_real("gran_lbfgs_skin")
        self.compacted_hold = (gopt.get_int("gran_fire_nl_every_compacted")
                               if self.lbfgs is not None else 0)
        self._compacted = False   # the last Hertz(-first) start's contacts >= -gran_lbfgs_z
        self.log_stages = gopt.get_bool("gran_log_stages")
        self.stages = []   # (method, ftol, iterations, seconds, converged) of the last solve

    def solve_with(self, solver, solve=None):
        """Solve (solver.solve, or the given solve of it); when the solver stalls at the edge
        of the Verlet skin, rebuild and go on.  A solver that rebuilds the list itself stops
        only at its budget: a retry would hand it another one (FIRE: up to 50x
        -gran_fallback_max_it)."""
        t, its = time.perf_counter(), 0
        retry = not solver.rebuilds_itself
        fire = solver.fire
        counts0 = fire.counts.copy() if fire is not None else None
        builds0 = self.system.rebuilds
        for _ in range(self.max_rebuilds):
            res = (solve or solver.solve)()
            its += res.iterations
            if (res.converged or not retry
                    or self.system.list_drift() < 0.25 * self.system.margin):
                break
            self.system.rebuild()
        built = self.system.rebuilds - builds0
        if fire is None:
            extra = f" (rebuilds {built})"
        else:
            c = fire.counts - counts0
            extra = f" (clipped {c[0]}, downhill {c[1]}, rebuilds {built})"
        self.stages.append((solver.label, solver.ftol, its, time.perf_counter() - t,
                            res.converged, extra))
        res.iterations = its
        return res

    def solve(self) -> SolveResult:
        self.stages = []
        res = self._solve()
        if self.log_stages:
            log("  stages: " + "; ".join(
                f"{m} to {f:g}: {n} its {s:.1f} s{extra}{'' if ok else ' (not converged)'}"
                for m, f, n, s, ok, extra in self.stages))
        return res

    def _solve(self, start_only=False) -> SolveResult:
        """start_only: hertz-first's Hertz equilibrium, only the coupled FIRE's start."""
        nl = self.system.nonlocal_model
        hertz = nl is None or not nl.active
        lb = None
        if self.lbfgs is not None and hertz:
            self._compacted = self._contacts_per_particle() >= self.lbfgs_z
            if self._compacted:
                lb = self._lbfgs_first()
                if lb.converged:
                    return lb
        if self.fire_first and self.fallback is not None:
            # Hertz: FIRE to -gran_fallback_ftol, then the method polishes: 1.4x faster than
            # the method first over a 5,000-sphere study's steps 1-44, 2.2x on a 40,000-sphere
            # step (bench/README.md); LM crawls through the rearrangements of most steps.
            # Nonlocal: Newton-Krylov first took 8-33x FIRE's time on a step, then failed
            # (1,000 spheres; bench/README.md, "Nonlocal steps start with FIRE")
            res = (SolveResult(False, "fire first", 0, 0, float("nan")) if lb is None else
                   SolveResult(False, f"lbfgs {lb.reason}", lb.iterations,
                               lb.linear_iterations, lb.residual))
        else:
            res = self.solve_with(self.solver)
        if res.converged or self.fallback is None:
            return res
        # FIRE follows the rearrangement on the coupled forces (gamma_NL re-solved, warm,
        # every -gran_fire_nl_every iterations): with gamma_NL frozen once it lands where the
        # coupled residual is still large and the method fails again (-gran_fallback_nonlocal
        # frozen); outer: frozen FIRE solves and gamma_NL solves in turn
        mode = "hertz" if hertz else gopt.get_str("gran_fallback_nonlocal")
        pre = None
        if mode == "hertz-first":
            # the Hertz equilibrium first, solved as a Hertz step is (FIRE, then the method);
            # the coupled FIRE then starts from it: near jamming the rearrangement is
            # Hertz's, and the nonlocal correction from it is mostly short (40,000 spheres,
            # steps 1-3: 2,461-8,279 coupled FIRE iterations; bench/README.md)
            nl = self.system.nonlocal_model
            nl.active = False
            try:
                pre = self._solve(start_only=True)
            finally:
                nl.active = True
            mode = "coupled"
        fire = self._fire_solver
        if not hertz and fire is not None:
            # a compacted bed: a hold of 10 grows the hold's oscillation from rho ~0.82 on (500
            # spheres to rho 0.88: 2-38x the iterations of a hold of 5 a step; 40,000 spheres
            # at rho 0.91: 138 s against 845-1,113 s a step; bench/README.md, "A hold of 5");
            # near jamming a hold of 5 failed (40,000 spheres, step 0)
            if self.compacted_hold and pre is None and mode == "coupled":
                self._compacted = self._contacts_per_particle() >= self.lbfgs_z
            fire.hold_cap = self.compacted_hold if self._compacted else 0
        self.system.nl_frozen = "frozen" if mode == "frozen" else False
        # -gran_polish_max_it > 0 (Hertz, nonlocal coupled): FIRE to -gran_fallback_ftol, the
        # method polishes with that budget; otherwise (coupled, outer) FIRE converges all the
        # way and the method only checks
        polish = self.polish_max_it > 0 and mode in ("hertz", "coupled")
        try:
            fb = self._fire(to_ftol=mode in ("coupled", "outer") and not polish,
                            outer=mode == "outer")
        finally:
            self.system.nl_frozen = False
        if polish and fb.converged:
            # LM polishes a settled state in a few iterations but crawls for hundreds through
            # a rearrangement; JFNK likewise (1,000-sphere study: 2-4 iterations on 55 of 82
            # solves, 17 not in 10); the budget tells them apart
            saved = self.solver.max_it
            self.solver.max_it = min(saved, self.polish_max_it)
            try:
                again = self.solve_with(self.solver)
            finally:
                self.solver.max_it = saved
        elif not hertz and not polish and (fb.converged or mode == "frozen"):
            again = self.solve_with(self.solver)
        elif not hertz and not polish:
            # coupled FIRE short of -gran_ftol: Newton-Krylov from there did not rescue the
            # step and cost more than FIRE (5,000 spheres, step 1: 100 iterations, 289 s, the
            # residual from 2.8e-4 to 8.6e-2); the increment is cut instead
            again = _not_checked(fb)
        else:
            # FIRE from rest goes on to the tolerance, the method checks: when FIRE stopped
            # short of -gran_fallback_ftol, still in the rearrangement, where LM crawls, and
            # by default (-gran_polish_max_it 0) also from 1e-3: the whole 5,000-sphere study
            # 7 % faster than LM polishing (with or without a budget of 50), 2x per polish at
            # 40,000 even where LM needs only ~30 iterations (bench/README.md, "The polish")
            again = SolveResult(False, "polish by FIRE" if fb.converged else
                                "not polished (FIRE short of its tolerance)", 0, 0, fb.residual)
        its = res.iterations + fb.iterations
        lin = res.linear_iterations + again.linear_iterations
        first = ""
        if pre is not None:
            its += pre.iterations
            lin += pre.linear_iterations
            first = f"hertz first {'converged' if pre.converged else pre.reason}; "
        reason = f"{res.reason}; {first}fire {fb.reason}; {again.reason}"
        if not again.converged and (hertz or polish):
            # right after jamming (5,000 spheres, rho 0.61) LM does not polish FIRE's 1e-3
            # state: each step sets off another rearrangement; FIRE goes all the way
            its += again.iterations
            fb2 = self._fire(to_ftol=True)
            its += fb2.iterations
            if start_only and not fb2.converged:
                # only a start for the coupled FIRE: LM from an unconverged FIRE did not help
                # it (40,000 spheres, step 2: 1,000 LM iterations, 180 s, then the coupled
                # FIRE converged from there in 23,954 iterations)
                again = SolveResult(False, "not checked (the coupled FIRE goes on from it)",
                                    0, 0, fb2.residual)
            else:
                again = self._check(fb2)
            lin += again.linear_iterations
            reason = f"{reason}; fire to ftol {fb2.reason}; {again.reason}"
        again.iterations += its
        again.linear_iterations = lin
        if not again.converged:
            again.reason = reason
        return again

    def _contacts_per_particle(self):
        """2 x force-carrying pairs / particles at the step's start (after the predictor):
        from the state, so a resumed run decides as the run did."""
        n_pp, _ = observables.contact_counts(self.system, self.system.evaluate())
        return 2.0 * n_pp / self.system.part.n_total

    def _lbfgs_first(self) -> SolveResult:
        """L-BFGS to -gran_ftol with its own skin, then the method checks; unconverged, the
        result says so and FIRE goes on from where L-BFGS stopped."""
        sysm = self.system
        margin = sysm.margin
        sysm.margin = self.lbfgs_skin * sysm.r_mean
        sysm.rebuild()
        try:
            res = self.solve_with(self.lbfgs)
        finally:
            sysm.margin = margin
            sysm.rebuild()
        if not res.converged:
            return res
        again = self.solve_with(self.solver)
        again.iterations += res.iterations
        again.linear_iterations += res.linear_iterations
        return again

    @property
    def nl_hold(self):
        """The coupled FIRE's gamma_NL hold, carried from solve to solve: run state, which
        the checkpoint keeps so that --resume goes on as the run would have."""
        fire = self._fire_solver
        return fire.lag_start if fire is not None else None

    @nl_hold.setter
    def nl_hold(self, hold):
        fire = self._fire_solver
        if fire is not None:
            fire.take_hold(hold)

    @property
    def nl_held_code(self):
        """What that FIRE does with gamma_NL between its solves (-gran_fire_nl_held), as the
        checkpoint records it: its index in gopt.HELD_MODES (0 frozen, 1 sweep, 2 angles);
        or None."""
        fire = self._fire_solver
        return gopt.HELD_MODES.index(fire.nl_held) if fire is not None else None

    @property
    def _fire_solver(self):
        """The FIRE this cascade runs (the fallback's, or the method's), or None."""
        return (self.fallback or self.solver).fire

    def _check(self, fb):
        """The method from FIRE's state; unconverged, the lower residual of the two stays
        (a jammed state pushed further starts from it: at 40,000 spheres LM can end far
        above FIRE's residual).  Nonlocal, unconverged: not Newton-Krylov (see _solve)."""
        if fb.converged:
            return self.solve_with(self.solver)
        nl = self.system.nonlocal_model
        if nl is not None and nl.active:
            return _not_checked(fb)
        x_fire = self.system.X.copy()
        try:
            res = self.solve_with(self.solver)
            if not res.converged and fb.residual < res.residual:
                x_fire.copy(self.system.X)
                self.system.rebuild()
                res.residual = fb.residual
        finally:
            x_fire.destroy()
        return res

    def _fire(self, to_ftol, outer=False):
        """The FIRE fallback: to -gran_fallback_ftol, or (to_ftol) all the way to the
        method's tolerance with 3x the iterations.  outer: the paper's Algorithm 1 with FIRE
        as the x-solver (Equilibrium._solve_coupled: FIRE with gamma_NL frozen, then gamma_NL
        solved, again until the coupled balance holds; at most -gran_nl_max_outer rounds)."""
        fb = self.fallback
        saved = fb.ftol, fb.max_it
        if to_ftol:
            fb.ftol, fb.max_it = self.solver.ftol, 3 * fb.max_it
        nl = self.system.nonlocal_model
        try:
            return self.solve_with(fb, (lambda: fb._solve_coupled(nl)) if outer else None)
        finally:
            fb.ftol, fb.max_it = saved
