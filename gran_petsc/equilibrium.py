"""Static equilibrium of the particle system at fixed walls: SNES or TAO on K s = -g.

Methods (option -gran_method):
  newtontr    SNES Newton trust region (PETSc 3.18: CG stops at the radius, then scales)
  newtontrdc  SNES trust region with dogleg + Cauchy fallback
  newtonls    SNES Newton with backtracking line search
  ntr, nls    TAO Newton trust region / line search on the energy U, Steihaug CG (stcg)
  lmvm, bncg  TAO quasi-Newton / nonlinear CG on U (no Hessian; for unjammed beds)
  lm          Levenberg-Marquardt trust region on U with Marquardt scaling: steps solve
              (K + lambda diag K) s = -g by KSP (CG + pbjacobi); lambda adapts to the energy
              reduction ratio (Nielsen's rule).  Scale-invariant, so rattler-like particles
              with tiny stiffness do not shrink the steps of the rest.
  fire        FIRE 2.0 damped dynamics (Guenole et al. 2020), masses = contact stiffness
              (preconditioned by diag K): cheap iterations that follow
              rearrangements; used by the jamming protocol to approach the jammed state.
  lbfgs       L-BFGS on U, FIRE's masses as preconditioner, Verlet list rebuilt as it goes
The residual is the energy gradient g = -(net contact force); its Jacobian is K.  Convergence
is force balance (-gran_ftol): max_i |g_i| < ftol * mean contact force, checked by our own
test for every method, so all methods stop at the same accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from gran_petsc import options as gopt
from gran_petsc.parallel import log
from gran_petsc.rows import norms, spread

METHODS = {
    "newtontr": ("snes", {"snes_type": "newtontr", "ksp_type": "cg", "pc_type": "jacobi"}),
    "newtontrdc": ("snes", {"snes_type": "newtontrdc", "ksp_type": "cg", "pc_type": "jacobi"}),
    "newtonls": ("snes", {"snes_type": "newtonls", "snes_linesearch_type": "bt",
                          "ksp_type": "cg", "pc_type": "jacobi"}),
    "ntr": ("tao", {"tao_type": "ntr", "tao_ntr_ksp_type": "stcg", "tao_ntr_pc_type": "jacobi"}),
    "nls": ("tao", {"tao_type": "nls", "tao_nls_ksp_type": "stcg", "tao_nls_pc_type": "jacobi"}),
    "lmvm": ("tao", {"tao_type": "lmvm"}),
    "bncg": ("tao", {"tao_type": "bncg", "tao_ls_type": "armijo"}),
    # point-block Jacobi (each particle's 3x3 diagonal block inverted): fewer CG iterations
    # than Jacobi and, unlike SOR (local sweeps), the same preconditioner on any rank count,
    # so np 1 and np 2 take the same path (bench/matrix_pc.py)
    "lm": ("lm", {"ksp_type": "cg", "pc_type": "pbjacobi"}),
    "fire": ("fire", {}),
    "lbfgs": ("lbfgs", {}),
}
NEEDS_HESSIAN = {"newtontr", "newtontrdc", "newtonls", "ntr", "nls", "lm"}
COMMON = {"ksp_max_it": "2000", "tao_ntr_ksp_rtol": "1e-8",
          "tao_nls_ksp_rtol": "1e-8", "tao_ntr_ksp_max_it": "2000", "tao_nls_ksp_max_it": "2000"}

# our own solvers' reasons for the codes of Equilibrium._reason
STOP_REASON = {1: "CONVERGED_FORCE_BALANCE", -1: "DIVERGED_NAN", -2: "DIVERGED_MAX_IT"}
SNES_DIVERGED = {v: k for k, v in vars(PETSc.SNES.ConvergedReason).items()
                 if not k.startswith("_")}
TAO_REASON = {v: k for k, v in vars(PETSc.TAO.Reason).items() if not k.startswith("_")}


@dataclass
class SolveResult:
    converged: bool
    reason: str
    iterations: int
    linear_iterations: int
    residual: float


class Equilibrium:
    def __init__(self, system, method=None, prefix=""):
        self.system = system
        self.prefix = prefix
        self.method = method or gopt.get_str("gran_method")
        if self.method not in METHODS:
            from gran_petsc.errors import UserError
            raise UserError(f"-gran_method {self.method!r}: expected one of {', '.join(METHODS)}")
        self.kind, defaults = METHODS[self.method]
        self.rebuilds_itself = getattr(OWN_SOLVERS.get(self.kind), "rebuilds_itself", False)
        for k, v in {**defaults, **COMMON}.items():
            gopt.set_default(prefix + k, v)
        self.nl_eq = None
        self.ftol = gopt.get_real("gran_ftol")
        # > 0 (jamming protocol only): a state whose mean contact force is below this counts
        # as unloaded (an unjammed bed), and the solve stops there.
        self.f_unloaded = 0.0
        self.max_outer = gopt.get_int("gran_nl_max_outer")
        # nonlocal: "outer" = fixed point on gamma_NL around frozen x-solves; "full" = the
        # method on the coupled residual (use with -snes_mf_operator for Newton-Krylov)
        self.coupling = "full" if prefix else "outer"
        self.max_it = gopt.get_int("gran_max_it")
        self.shift = gopt.get_real("gran_shift")
        self.pc_shift = gopt.get_real("gran_jfnk_pc_shift")
        self.monitor = gopt.get_bool("gran_monitor")
        self.solver = None
        self._lin_its = 0
        self._snes_norms = None   # the last SNES iteration's (|x|, |F|) (_snes_test)

    # callbacks ----------------------------------------------------------------------
    def _residual(self, _snes, X, G):
        ev = self.system.evaluate(X)
        if ev.valid:
            G.setArray(ev.grad.ravel())
        else:  # outside the neighbor list's reach: a huge residual makes SNES step back
            G.set(1e150)

    def _jacobian(self, _solver, X, J, P):
        # as the preconditioner of a matrix-free Jacobian, the positive semi-definite K
        # (no geometric term) is the robust choice; the Jacobian itself stays exact
        mf = self.prefix and PETSc.Options().getBool(self.prefix + "snes_mf_operator", False)
        # shifted: a particle with fewer than three contacts has a singular 3x3 block, on
        # which ILU stopped at once (zero pivot), so every Newton-Krylov solve failed
        shift = max(self.shift, self.pc_shift) if mf else self.shift
        self.system.assemble(X, shift, mat=P, geometric=False if mf else None)
        if J != P:
            J.assemble()

    def _objgrad(self, _tao, X, G):
        ev = self.system.evaluate(X)
        G.setArray(ev.grad.ravel())
        e = self.system.part.sum(self.system.contacts.energy(ev.state))
        return e if ev.finite and ev.valid else np.inf

    def _reason(self, it):
        return self._check(it)[0]

    def _check(self, it):
        """(1 converged, 0 go on, -1 not finite, -2 out of iterations; the force residual;
        the evaluation) at the solver's current solution."""
        ev = self.system.evaluate(self.solver.getSolution())
        res = ev.residual
        if self.monitor:
            lam = getattr(self.solver, "lam", None)
            log(f"    it {it:3d}  force residual {res:.3e}  "
                            f"mean force {ev.f_mean:.3e} N  max net force {ev.g_max:.3e} N"
                            + (f"  lambda {lam:.1e}" if lam is not None else ""))
        if not np.isfinite(res):
            return -1, res, ev
        if res < self.ftol or (ev.valid and ev.f_mean < self.f_unloaded):
            return 1, res, ev
        if it >= self.max_it:
            return -2, res, ev
        return 0, res, ev

    def _snes_test(self, snes, it, norms):
        r = self._reason(it)
        reasons = PETSc.SNES.ConvergedReason
        xnorm, ynorm, fnorm = norms
        if (r == 0 and it > 0 and (xnorm, fnorm) == self._snes_norms
                and ynorm < snes.getTolerances()[2] * xnorm):
            # the step shrank below stol and x stayed where it was (|x| and |F| to the last
            # bit): PETSc's own test stops here, as converged on the step; ours went on at
            # the same x for the rest of the budget (a 1,000-sphere nonlocal step: 43
            # Newton-Krylov iterations, a GMRES solve each), so it stops, as a failure
            return (reasons.DIVERGED_TR_DELTA if snes.getType().startswith("newtontr")
                    else reasons.DIVERGED_LINE_SEARCH)
        self._snes_norms = (xnorm, fnorm) if it > 0 else None
        return {0: 0, 1: reasons.CONVERGED_FNORM_ABS, -1: reasons.DIVERGED_FNORM_NAN,
                -2: reasons.DIVERGED_MAX_IT}[r]

    def _tao_test(self, tao):
        r = self._reason(tao.getIterationNumber())
        if r == 1:
            tao.setConvergedReason(PETSc.TAO.Reason.CONVERGED_GATOL)
        elif r == -1:
            tao.setConvergedReason(PETSc.TAO.Reason.DIVERGED_NAN)
        elif r == -2:
            tao.setConvergedReason(PETSc.TAO.Reason.DIVERGED_MAXITS)

    # setup ----------------------------------------------------------------------------
    def _create(self):
        comm = self.system.comm
        if self.kind in OWN_SOLVERS:
            self.solver = OWN_SOLVERS[self.kind](self)
            return
        if self.kind == "snes":
            s = PETSc.SNES().create(comm=comm)
            s.setOptionsPrefix(self.prefix)
            s.setFunction(self._residual, self.system.X.duplicate())
            s.setConvergenceTest(self._snes_test)
            s.setTolerances(max_it=self.max_it + 1)
            s.setFromOptions()
            # A failed inner solve is reported, not fatal: newtontr/ls cope with it.
            s.setMaxLinearSolveFailures(10**6)
        else:
            s = PETSc.TAO().create(comm=comm)
            s.setOptionsPrefix(self.prefix)
            s.setObjectiveGradient(self._objgrad, self.system.X.duplicate())
            s.setConvergenceTest(self._tao_test)
            s.setMaximumIterations(self.max_it + 1)
            # petsc4py runs TAO's default test before ours: neutralize its gradient tolerances
            s.setTolerances(gatol=0.0, grtol=0.0, gttol=0.0)
            s.setFromOptions()
        self.solver = s

    @property
    def fire(self):
        """This solver's FIRE (made on first use), or None when the method is not FIRE."""
        if self.kind != "fire":
            return None
        if self.solver is None:
            self._create()
        return self.solver

    def set_operators(self):
        """Attach the current stiffness matrix (after a neighbor-list rebuild)."""
        if self.solver is None:
            self._create()
        if self.method not in NEEDS_HESSIAN or self.kind in ("lm", "fire", "lbfgs"):
            # LM builds K itself when it assembles; FIRE and L-BFGS never need it (a build
            # here cost each of their solves 0.19 s at 40,000 spheres, np 1)
            return
        K = self.system.K.mat
        if self.kind == "snes":
            # with -snes_mf_operator keep PETSc's matrix-free J; K preconditions it
            mf = PETSc.Options().getBool(self.prefix + "snes_mf_operator", False)
            self.solver.setJacobian(self._jacobian, None if mf else K, K)
        else:
            self.solver.setHessian(self._jacobian, K, K)

    def _route(self) -> str:
        """How solve() solves: "once" (the method), "outer" (fixed point on gamma_NL around
        frozen solves) or "jfnk" (Newton-Krylov on the coupled residual)."""
        nl = self.system.nonlocal_model
        if nl is None or not nl.active or self.coupling == "full" or self.kind == "fire":
            return "once"
        mode = gopt.get_str("gran_nl_solver")
        return {"outer": "outer", "method": "once"}.get(mode, "jfnk")

    @property
    def label(self) -> str:
        """What solve() runs, for logs: the method, or jfnk."""
        return "jfnk" if self._route() == "jfnk" else self.method

    def solve(self) -> SolveResult:
        route = self._route()
        if route == "once":
            return self._solve_once()
        if route == "outer":
            return self._solve_coupled(self.system.nonlocal_model)
        if self.nl_eq is None:   # jfnk: Newton-Krylov on the coupled residual, K as PC
            for k, v in {"snes_type": "newtonls", "snes_mf_operator": "",
                         "snes_linesearch_type": "bt", "ksp_type": "gmres",
                         "pc_type": "bjacobi", "sub_pc_type": "ilu", "ksp_rtol": "1e-4",
                         "ksp_max_it": "500", "snes_max_funcs": "100000000"}.items():
                gopt.set_default("gran_nl_x_" + k, v if v else "true")
            self.nl_eq = Equilibrium(self.system, method="newtonls", prefix="gran_nl_x_")
        self.nl_eq.ftol, self.nl_eq.f_unloaded = self.ftol, self.f_unloaded
        # Newton converges in a few iterations or not at all (a rearrangement): hand over
        # to the FIRE fallback early
        self.nl_eq.max_it = min(gopt.get_int("gran_nl_max_it"), self.max_it)   # (a polish caps it)
        return self.nl_eq.solve()

    def _solve_coupled(self, nl) -> SolveResult:
        """Nonlocal: outer fixed point on gamma_NL (paper Algorithm 1), each x-problem solved
        with gamma_NL frozen, where the forces derive from a potential; converged when the
        force balance holds with gamma_NL solved at the final x."""
        sysm = self.system
        its = lin = 0
        res = None
        for outer in range(self.max_outer):
            ev = sysm.evaluate()                 # gamma_NL solved here (warm start)
            if self.monitor:
                log(f"  outer {outer:3d}  force residual {ev.residual:.3e}  "
                                f"sweeps {nl.sweeps_last}")
            if not ev.finite:
                return SolveResult(False, "DIVERGED_NONLOCAL_FOLD", its, lin, float("nan"))
            if ev.residual < self.ftol or (ev.valid and ev.f_mean < self.f_unloaded):
                reason = res.reason if res else "CONVERGED_FORCE_BALANCE"
                return SolveResult(True, reason, its, lin, ev.residual)
            sysm.nl_frozen = "frozen"
            try:
                res = self._solve_once()
            finally:
                sysm.nl_frozen = False
            its += res.iterations
            lin += res.linear_iterations
            if not res.converged:
                return SolveResult(False, res.reason, its, lin, sysm.evaluate().residual)
        ev = sysm.evaluate()     # the last round's gamma_NL solve may have balanced it
        ok = ev.finite and ev.residual < self.ftol
        return SolveResult(ok, res.reason if ok else "DIVERGED_NONLOCAL_OUTER", its, lin,
                           ev.residual)

    def _solve_once(self) -> SolveResult:
        self.set_operators()
        X = self.system.X
        if self.kind in ("lm", "fire", "lbfgs"):
            ok, reason, its, lin = self.solver.solve()
        elif self.kind == "snes":
            self.solver.solve(None, X)
            code = self.solver.getConvergedReason()
            its = self.solver.getIterationNumber()
            lin = self.solver.getLinearSolveIterations()
            reason = SNES_DIVERGED.get(code, str(code))
            ok = code > 0
        else:
            self.solver.setSolution(X)
            self.solver.solve()
            code = self.solver.getConvergedReason()
            its = self.solver.getIterationNumber()
            lin = self.solver.getKSP().getTotalIterations() if hasattr(
                self.solver.getKSP(), "getTotalIterations") else 0
            reason = TAO_REASON.get(code, str(code))
            ok = code > 0 and code == PETSc.TAO.Reason.CONVERGED_GATOL
        ev = self.system.evaluate(X)
        ok = ok and (ev.residual < self.ftol or (ev.valid and ev.f_mean < self.f_unloaded))
        return SolveResult(bool(ok), reason, int(its), int(lin), ev.residual)

    def reset(self):
        """Forget adaptive state (LM damping) so a solve depends only on its start."""
        for eq in (self, self.nl_eq):
            if eq is not None and isinstance(eq.solver, LevenbergMarquardt):
                eq.solver.lam = eq.solver.lam0

    def destroy(self):
        if self.solver is not None:
            self.solver.destroy()
            self.solver = None


class LevenbergMarquardt:
    """Levenberg-Marquardt trust region on the energy, with PETSc KSP for the steps.

    Model m(s) = g.s + 1/2 s.K s; step (K + lam D) s = -g, D = diag K (Marquardt scaling);
    accept when the energy drop is at least 1e-4 of the predicted one, then
    lam *= max(1/3, 1 - (2 r - 1)^3) (Nielsen 1999); on rejection lam *= nu, nu *= 2.
    Options: -gran_lm_lambda0 (1e-3), -gran_lm_lambda_min (1e-12).
    """

    def __init__(self, eq):
        self.eq = eq
        sysm = eq.system
        self.ksp = PETSc.KSP().create(comm=sysm.comm)
        self.ksp.setFromOptions()
        opts = PETSc.Options()
        self.lam0 = gopt.get_real("gran_lm_lambda0")
        self.lam_min = gopt.get_real("gran_lm_lambda_min")
        self.lam = self.lam0
        self._X = None
        self._debug = gopt.get_bool("gran_lm_debug")
        # -ksp_rtol given by the user wins over the adaptive tolerance
        self.adaptive_rtol = not opts.hasName("ksp_rtol")

    def getSolution(self):
        return self.eq.system.X

    def _extend(self, Xt, s, U_t, tries=4):
        """The energy fell faster than the model predicted (sliding along a soft valley,
        e.g. a rearrangement): keep going along s while the energy keeps falling."""
        sysm = self.eq.system
        W = Xt.duplicate()
        try:
            for _ in range(tries):
                Xt.copy(W)
                W.axpy(1.0, s)
                if sysm.list_drift() > 0.25 * sysm.margin:
                    break
                ev = sysm.evaluate(W, frozen="frozen")
                if not (ev.valid and ev.finite):
                    break
                U_w = sysm.energy(W, frozen="frozen")
                if U_w >= U_t:
                    break
                W.copy(Xt)
                U_t = U_w
                s.scale(2.0)
        finally:
            W.destroy()

    def _clip(self, s, rmax):
        """Per-particle trust region: no particle moves more than rmax in one step.

        Floppy particles (tiny stiffness) get huge Newton components; clipping them keeps
        the stiff part of the step instead of shrinking every particle's step with lambda,
        and keeps every trial point inside the Verlet skin."""
        a = s.getArray().reshape(-1, 3)
        n = norms(a)
        big = n > rmax
        if big.any():
            a[big] *= (rmax / n[big])[:, None]
        return self.eq.system.part.any(big.any())

    def destroy(self):
        self.ksp.destroy()

    def solve(self):
        eq, sysm = self.eq, self.eq.system
        X = sysm.X
        g, s, Ks, D, Xt, W = (X.duplicate() for _ in range(6))
        lin = 0
        if not (self.lam0 <= self.lam < 1e10):
            self.lam = self.lam0
        nu = 2.0
        # merit: the energy, with gamma_NL frozen during the step (Algorithm 1), or the sum of
        # squared net forces with gamma_NL solved at the trial point (-gran_lm_merit residual)
        residual_merit = gopt.get_str("gran_lm_merit") == "residual"
        try:
            it = 0
            while True:
                r, _, ev = eq._check(it)     # at X: this iteration's evaluation
                if r != 0:
                    return r == 1, STOP_REASON[r], it, lin
                g.setArray(ev.grad.ravel())
                U = sysm.energy(X, frozen="frozen")
                K = sysm.assemble(X, eq.shift)
                K.getDiagonal(D)
                d = np.abs(D.getArray())
                dmax = sysm.part.max(float(d.max(initial=0.0)))
                D.setArray(np.maximum(d, 1e-12 * max(dmax, 1e-300)))
                lam_on = 0.0
                for _try in range(60):
                    Dl = D.copy()
                    Dl.scale(self.lam - lam_on)
                    K.setDiagonal(Dl, addv=PETSc.InsertMode.ADD_VALUES)
                    Dl.destroy()
                    lam_on = self.lam
                    self.ksp.setOperators(K)
                    if self.adaptive_rtol:
                        # inexact steps far from equilibrium (Eisenstat-Walker-like)
                        self.ksp.setTolerances(rtol=min(1e-2, max(1e-10, 0.1 * ev.residual)))
                    g.scale(-1.0)
                    self.ksp.solve(g, s)
                    g.scale(-1.0)
                    lin += self.ksp.getIterationNumber()
                    ok_lin = self.ksp.getConvergedReason() > 0 or \
                        self.ksp.getConvergedReason() == PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT
                    accept = False
                    ratio, pred, clipped = float("nan"), 0.0, False
                    if ok_lin:
                        clipped = self._clip(s, 0.25 * sysm.margin)
                        K.mult(s, Ks)
                        # K s without the damping term: m(s) = g.s + 1/2 s.K s
                        W.pointwiseMult(s, D)
                        Ks.axpy(-self.lam, W)
                        pred = g.dot(s) + 0.5 * s.dot(Ks)
                        X.copy(Xt)
                        Xt.axpy(1.0, s)
                        if residual_merit:
                            # nonlocal: no potential; least-squares merit |g|^2 with gamma_NL
                            # solved at the trial point, linear model g + K s
                            evt = sysm.evaluate(Xt)
                            Ks.axpy(1.0, g)
                            pred_r = ev.g_norm ** 2 - Ks.dot(Ks)
                            ratio = ((ev.g_norm ** 2 - evt.g_norm ** 2) / pred_r
                                     if evt.valid and evt.finite and pred_r > 0 else -1.0)
                            accept = ratio > 1e-4
                        else:
                            evt = sysm.evaluate(Xt, frozen="frozen")
                        if not residual_merit and evt.valid and evt.finite and pred < 0:
                            dU = sysm.energy(Xt, frozen="frozen") - U
                            ratio = dU / pred
                            if -pred < 1e-11 * U:
                                # energy change near the round-off of U (overlap precision
                                # ~1e-12): judge the step by the net forces instead
                                ratio = 0.8 if evt.g_norm < ev.g_norm else 0.0
                            if ratio > 1e-4:
                                accept = True
                    if self._debug:
                        log(f"      try lam {self.lam:.2e} clipped {ok_lin and clipped} "
                                        f"pred {pred if ok_lin else 0:.3e} ratio "
                                        f"{ratio if ok_lin else float('nan'):.3f} accept {accept}")
                    if accept:
                        if ratio > 1.25 and not clipped and not residual_merit:
                            self._extend(Xt, s, sysm.energy(Xt, frozen="frozen"))
                        Xt.copy(X)
                        if sysm.list_drift() > 0.25 * sysm.margin:
                            sysm.rebuild()   # keep the Verlet list valid as particles move
                        if clipped and ratio > 0.25:
                            f = 1.0 / 3.0   # the clip, not lambda, bounded this step
                        else:
                            f = max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
                        self.lam = max(self.lam * f, self.lam_min)
                        nu = 2.0
                        break
                    self.lam *= nu
                    nu *= 2.0
                else:
                    return False, "DIVERGED_LM_LAMBDA", it, lin
                it += 1
        finally:
            for v in (g, s, Ks, D, Xt, W):
                v.destroy()


class HoldWatch:
    """When the coupled FIRE's gamma_NL hold should halve, from the coupled residual at each
    re-solve.

    The held gamma_NL is a delayed feedback: where the nonlocal forces are large it can grow
    an oscillation FIRE does not damp (5,000 spheres, rho 0.86-0.88, held 10 iterations: the
    envelope of the coupled residual from 1e-3 to 3e-2, x1.4-2.5 per 500 iterations, until
    each restart; held 5, 2 or 1 it converged).  "rising": the envelope (the largest residual
    of each WINDOW iterations) rose three windows in a row, by 2x in all; FIRE's own
    transients near jamming jump, then decay.  "stuck": grown fast, it stays 10x above its
    best for STUCK iterations (5,000 spheres, step 92: 0.3-0.5 for 40,000 iterations).  Each
    halving starts the watch anew.  The residual is global, so every rank decides alike.
    """

    WINDOW, STUCK = 500, 5000

    def __init__(self):
        self._restart(0)

    def _restart(self, it):
        self.env, self.it_env, self.best, self.it_best = [0.0], it, np.inf, it

    def update(self, it, residual):
        """'rising' or 'stuck' when the hold should halve (and the watch restarts), else ''."""
        if residual < self.best:
            self.best, self.it_best = residual, it
        env = self.env
        if (it - self.it_env) // self.WINDOW >= len(env):
            env.append(0.0)   # env[-2]: the window just completed
            why = ("rising" if len(env) >= 5 and env[-2] > env[-3] > env[-4] > env[-5]
                   and env[-2] > 2 * env[-5] else
                   "stuck" if env[-2] > 10 * self.best and it - self.it_best >= self.STUCK
                   else "")
            if why:
                self._restart(it)
                return why
        env[-1] = max(env[-1], residual)
        return ""


class BlockMass:
    """Symmetric 3x3 masses per particle from [n, 6] (xx, yy, zz, xy, xz, yz): M v and
    M^-1 f by cofactors, vectorized over the particles (the six entries kept as contiguous
    rows)."""

    def __init__(self, B):
        a, d, f, b, c, e = self.S = np.ascontiguousarray(B.T)
        A, Bc, C = d * f - e * e, c * e - b * f, b * e - c * d
        D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * A + b * Bc + c * C
        self.inv = np.stack([A, D, F, Bc, C, E])
        self.inv /= det

    @staticmethod
    def _apply(S, v):
        xx, yy, zz, xy, xz, yz = S
        v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
        out = np.empty_like(v)
        out[:, 0] = xx * v0 + xy * v1 + xz * v2
        out[:, 1] = xy * v0 + yy * v1 + yz * v2
        out[:, 2] = xz * v0 + yz * v1 + zz * v2
        return out

    def times(self, v):
        return self._apply(self.S, v)

    def solve(self, f):
        return self._apply(self.inv, f)


class Fire:
    """FIRE 2.0 (Guenole et al., Comput. Mater. Sci. 175 (2020) 109584) on the energy.

    Masses (-gran_fire_mass): "stiffness" gives each particle the sum of its contact
    stiffnesses (at least the force-weighted mean one), at every iteration; this is FIRE
    preconditioned by diag K, so a soft region relaxes at the pace of a stiff one instead of
    the time step of the stiffest contact setting the pace for all (near jamming the
    stiffnesses span decades).  dt starts at 0.2 and is at most -gran_fire_dt_max, 1 (M^-1 K
    has eigenvalues of order 1, at most 2).  "block": each particle's mass is its 3x3 block
    sum dP n n^T (plus a third of the force-weighted mean stiffness on its diagonal),
    rebuilt every BLOCK_EVERY iterations: FIRE preconditioned by block-diag K, so a particle
    held stiffly along some directions and softly along others moves fast along the soft
    ones (M^-1 K still has eigenvalues of at most 2; 5,000-sphere study: 16 % fewer
    iterations, 8 % less time; not the default).  "unit": unit masses, dt0 =
    0.2/sqrt(k_max), at most 10 dt0.  No particle moves more than 0.02 mean radii per
    iteration (only the fast ones are shortened, or the whole step: -gran_fire_clip).
    Every -gran_fire_restart iterations FIRE starts again from rest.  Nonlocal, on the
    coupled forces: gamma_NL is
    re-solved every -gran_fire_nl_every iterations and held in between (the hold halves when
    the coupled residual grows: HoldWatch; the next solve starts at it,
    -gran_fire_nl_hold_start), or swept once per iteration in between (-gran_fire_nl_held
    sweep), or solved at every iteration with the angles (the sweep matrix) held in between
    (-gran_fire_nl_held angles); each solve stops at max(TOL2, -gran_fire_nl_rtol x the
    coupled residual) mean radii; convergence is accepted only with gamma_NL solved to TOL2
    at the final x.
    """

    N_DELAY, F_INC, F_DEC, F_ALPHA = 5, 1.1, 0.5, 0.99
    # block masses are rebuilt every BLOCK_EVERY iterations: a build costs half a contact
    # evaluation (1.1 against 2.0 ms at 5,000 spheres; bench/fire_block_cost.py)
    BLOCK_EVERY = 10
    rebuilds_itself = True   # the Verlet list, as it goes (the SNES/TAO solvers stall at its edge)

    def __init__(self, eq):
        self.eq = eq
        self.mass = gopt.get_str("gran_fire_mass")
        self.restart = gopt.get_int("gran_fire_restart")
        self.dt_max = gopt.get_real("gran_fire_dt_max")
        self.alpha0 = gopt.get_real("gran_fire_alpha0")
        self.clip_particle = gopt.get_str("gran_fire_clip") == "particle"
        self.nl_every = self.lag_start = gopt.get_int("gran_fire_nl_every")
        self.hold_cap = 0   # > 0: no solve starts at a longer hold (the cascade's compacted rule)
        self.hold_reset = gopt.get_str("gran_fire_nl_hold_start") == "reset"
        self.nl_held = gopt.get_str("gran_fire_nl_held")   # one of gopt.HELD_MODES
        self.nl_rtol = gopt.get_real("gran_fire_nl_rtol")
        self.log_stages = gopt.get_bool("gran_log_stages")
        # since creation: iterations in which the dmax clip shortened a step, downhill stops
        # (P <= 0: v zeroed, dt cut) (the stage log reports them, and the system's rebuilds)
        self.counts = np.zeros(2, int)

    def getSolution(self):
        return self.eq.system.X

    def destroy(self):
        pass

    def _masses(self, ev, kbar):
        if self.mass == "block":
            B = self.eq.system.contacts.particle_stiffness_blocks(ev.state)
            B[:, :3] += kbar / 3.0   # the floor: a rattler weighs what an isotropic mean one does
            return BlockMass(B)
        return self.stiffness_masses(ev, kbar)

    def stiffness_masses(self, ev, kbar):
        """[n_owned, 3]: each particle's contact stiffness, at least kbar, in its three
        columns (rows.spread: the products with [n, 3] arrays are contiguous)."""
        k = self.eq.system.contacts.particle_stiffness(ev.state)
        return spread(np.maximum(k, kbar))

    def _kbar_terms(self, ev):
        """(sum P dP, sum P) of this rank: the force-weighted mean stiffness, which (unlike a
        mean over contacts) is continuous as contacts open and close, so the masses do not
        jump with contacts at round-off overlap and the run is the same on any rank count."""
        if self.mass == "unit":
            return 0.0, 0.0
        c, s = self.eq.system.contacts, ev.state
        return (float(np.dot(c.weight * s.P, s.dP) + np.dot(s.Pw, s.dPw)),
                float(np.dot(c.weight, s.P) + s.Pw.sum()))

    def _at_rest(self, n, dt0):
        """FIRE's start state (velocities, dt, alpha, positive-power count): at the start and
        at each restart."""
        return np.zeros((n, 3)), dt0, self.alpha0, 0

    def solve(self):
        eq, sysm = self.eq, self.eq.system
        part = sysm.part
        dmax = 0.02 * sysm.r_mean
        ev = sysm.evaluate()
        if self.mass in ("stiffness", "block"):
            ksum, kcnt = part.sum_array(self._kbar_terms(ev))
            kbar = ksum / kcnt if kcnt > 0 else 1.0
            dt0, dt_max = 0.2, self.dt_max
        else:
            m = 1.0
            s = ev.state
            kmax = part.max(float(max(s.dP.max(initial=0.0), s.dPw.max(initial=0.0))))
            dt0 = 0.2 / np.sqrt(kmax) if kmax > 0 else dmax
            dt_max = 10 * dt0
        dt_min = 0.02 * dt0
        v, dt, alpha, n_pos = self._at_rest(sysm.n_owned, dt0)
        nlm = sysm.nonlocal_model
        coupled = nlm is not None and nlm.active and not sysm.nl_frozen
        # coupled nonlocal: gamma_NL re-solved every lag-th iteration, held in between
        lag = min(self.lag_start, self.hold_cap or self.lag_start) if coupled else 1
        held, watch = lag > 1, HoldWatch()
        # far from the balance gamma_NL need not be solved to TOL2 (-gran_fire_nl_rtol):
        # a factor on TOL2 per unit of coupled residual
        rtol = self.nl_rtol * sysm.r_mean / nlm.tol if coupled else 0.0
        res = ev.residual
        try:
            it = 0
            while True:
                if held:
                    sysm.nl_frozen = self.nl_held if it % lag else False
                if rtol and it:
                    nlm.loose = max(1.0, rtol * res)   # the last iteration's residual
                # the check's evaluation is this iteration's: x does not move before the
                # step (a second evaluate() was a cache hit that still cost a halo gather
                # and a reduction)
                r, res, ev = eq._check(it)
                if r == 1 and ((held and sysm.nl_frozen) or (rtol and nlm.loose > 1.0)):
                    # the balance counts with gamma_NL solved at x, to TOL2 (not when the
                    # caller froze it: an outer round, or -gran_fallback_nonlocal frozen)
                    sysm.nl_frozen = False
                    if rtol:
                        nlm.tighten()
                    r, res, ev = eq._check(it)
                if r != 0:
                    return r == 1, STOP_REASON[r], it, 0
                if lag > 1 and not sysm.nl_frozen:
                    why = watch.update(it, res)
                    if why:
                        lag //= 2
                        if self.log_stages:
                            log(f"  fire: gamma_NL held {lag} iterations from iteration {it}"
                                f" ({why})")
                if self.restart and it and it % self.restart == 0:
                    # from rest: where FIRE crawls through a rearrangement with a small dt it
                    # often converges fast after a restart (40,000 spheres, one step: 11,069
                    # iterations against 22,961; bench/README.md "FIRE restarted from rest")
                    v, dt, alpha, n_pos = self._at_rest(sysm.n_owned, dt0)
                if self.mass == "stiffness" or (self.mass == "block"
                                                 and it % self.BLOCK_EVERY == 0):
                    m = self._masses(ev, kbar)
                f = -ev.grad
                x = sysm.X.getArray()            # owned rows, writable view
                # one reduction for the three dot products (mixing in the mass metric), one for
                # the two maxima
                if isinstance(m, BlockMass):
                    a = m.solve(f)
                    vmv, ama = np.vdot(m.times(v), v), np.vdot(f, a)
                else:
                    a = f / m
                    vmv, ama = np.vdot(v * m, v), np.vdot(a * m, a)
                P, vv, aa, ksum, kcnt = part.sum_array([np.vdot(f, v), vmv, ama,
                                                        *self._kbar_terms(ev)])
                if kcnt > 0:
                    kbar = ksum / kcnt   # one iteration late: no extra reduction
                if P > 0:
                    n_pos += 1
                    if n_pos > self.N_DELAY:
                        dt = min(dt * self.F_INC, dt_max)
                        alpha *= self.F_ALPHA
                    v *= 1 - alpha   # in place: the same values, two temporaries fewer
                    v += alpha * (np.sqrt(vv / aa) if aa > 0 else 0.0) * a
                else:
                    n_pos = 0
                    dt = max(dt * self.F_DEC, dt_min)
                    alpha = self.alpha0
                    x -= 0.5 * dt * v.ravel()     # half step back (FIRE 2.0)
                    v[:] = 0.0
                    self.counts[1] += 1
                v += dt * a
                step = dt * v
                # the list holds while its drift is below margin/2 (neighbors.py): rebuild
                # only when the next evaluation would be past it.  Global clip: the step clipped
                # by the global maximum is shorter than the one clipped by this rank's, so each
                # particle's larger displacement before and after the latter bounds it (particle
                # clip: the step is the one taken), and one reduction serves the clip and the
                # bound (the former test, displacement before the step + 2 dmax, rebuilt a
                # 40,000 bed at rho 0.68 194 times in 2,000 iterations, this one 131)
                nl = sysm.contacts.nl
                xo = x.reshape(-1, 3)
                if self.clip_particle:
                    # only the particles that would move too far: one fast particle in a
                    # rearrangement does not slow the whole bed (a 40,000 bed at rho 0.78:
                    # 23 % of the iterations clipped globally); the row maximum by columns,
                    # max(axis=1) took 11x as long (5,000 x 3: 115 against 10 us)
                    mag = np.abs(step)
                    rowmax = np.maximum(np.maximum(mag[:, 0], mag[:, 1]), mag[:, 2])
                    big = rowmax.max(initial=0.0)
                    if big > dmax:
                        over = rowmax > dmax
                        step[over] *= (dmax / rowmax[over])[:, None]
                    clipped = xo + step
                else:
                    big = np.abs(step).max(initial=0.0)
                    clipped = xo + step * min(1.0, dmax / big) if big > 0 else xo
                # before the step: the evaluation's, unless FIRE just stepped back
                after = nl.displacements(clipped)
                u = np.maximum(ev.disp if P > 0 else nl.displacements(xo), after)
                moved, big = sysm.drift(u, big)
                if big > dmax:
                    if not self.clip_particle:
                        step *= dmax / big
                    self.counts[0] += 1
                x += step.ravel()
                del x, xo
                if moved > 0.5 * sysm.margin:
                    sysm.rebuild()
                elif self.clip_particle:
                    # x is clipped to the last bit (the same sum): the next evaluation's
                    # displacements are these (the particle clip's step is the one taken)
                    sysm.hint_displacements(after)
                it += 1
        finally:
            if rtol:
                nlm.tighten()
            if held:
                sysm.nl_frozen = False
                # the next solves (the next load steps) hold as long as this one ended with:
                # a compacted bed stays compacted (5,000 spheres, rho 0.88-0.89: doubled
                # back for each step, the hold halved again after 7,000-17,500 iterations);
                # reset where a solve costs many held iterations (40,000 spheres, step 45:
                # 1,155 s carried at 1, 291 s from 10, halved to 5 at iteration 6,000)
                self.take_hold(lag)

    def take_hold(self, hold):
        """The hold the next solve starts at: the last one's (or a checkpoint's), unless
        -gran_fire_nl_hold_start reset starts every solve at -gran_fire_nl_every."""
        self.lag_start = self.nl_every if self.hold_reset else int(hold)


class Lbfgs:
    """L-BFGS on the energy (Nocedal 1980, two-loop recursion; Nocedal & Wright, Numerical
    Optimization, 2006, Alg. 7.4) with a backtracking Armijo line search.

    H0 = gamma diag(M)^-1 with the FIRE masses M (each particle's contact stiffness, at least
    the force-weighted mean one) and gamma = s.y / y.M^-1 y: the same preconditioner as FIRE,
    so rattler-like particles do not set the scale.  Unlike TAO's lmvm it rebuilds the Verlet
    list as particles move (the memory lives on the owned rows, which a rebuild keeps), and
    no particle moves more than 0.05 mean radii per step (the direction is scaled as a
    whole, so it stays a descent direction).  Memory: -gran_lbfgs_m pairs.
    """

    MAX_MOVE, C1, BACKTRACKS = 0.05, 1e-4, 12
    rebuilds_itself = True

    def __init__(self, eq):
        self.eq = eq
        self.m = gopt.get_int("gran_lbfgs_m")
        self._fire = Fire(eq)

    def getSolution(self):
        return self.eq.system.X

    def destroy(self):
        pass

    def _masses(self, ev):
        ksum, kcnt = self.eq.system.part.sum_array(self._fire._kbar_terms(ev))
        kbar = ksum / kcnt if kcnt > 0 else 1.0
        # H0 is diagonal: the stiffness masses whatever FIRE's (a block's trace)
        return self._fire.stiffness_masses(ev, kbar)

    def solve(self):
        eq, sysm = self.eq, self.eq.system
        part = sysm.part
        dot = lambda a, b: part.sum(float(np.vdot(a, b)))  # noqa: E731
        dmax = self.MAX_MOVE * sysm.r_mean
        mem = []          # (s, y, 1 / s.y), oldest first
        U = None          # energy at X, carried over from the accepted trial point
        it = 0
        while True:
            r, _, ev = eq._check(it)     # its evaluation is this iteration's (as in FIRE)
            if r != 0:
                return r == 1, STOP_REASON[r], it, 0
            g = ev.grad.copy()
            if U is None:
                U = sysm.energy()
            minv = 1.0 / self._masses(ev)
            for attempt in (0, 1):
                q = g.copy()
                alphas = []
                for s, y, rho in reversed(mem):
                    a = rho * dot(s, q)
                    q -= a * y
                    alphas.append(a)
                gamma = 1.0
                if mem:
                    s, y, rho = mem[-1]
                    gamma = (1.0 / rho) / dot(y, minv * y)
                d = gamma * minv * q
                for (s, y, rho), a in zip(mem, reversed(alphas)):
                    d += s * (a - rho * dot(y, d))
                d = -d
                gd = dot(g, d)
                if gd < 0 or not mem:
                    break
                mem = []   # not a descent direction: forget the curvature pairs
            x0 = sysm.X.getArray().copy()
            xo = x0.reshape(-1, 3)
            big = part.max(float(norms(d).max(initial=0.0)))
            alpha = min(1.0, dmax / big) if big > 0 else 1.0
            # the trial points x0 + a d, a <= alpha, stay within the larger of the
            # displacements since the build at a = 0 and a = alpha (convex in a): rebuild
            # only when that passes the skin (before: whenever the displacement passed
            # margin/2 - dmax, which a rearrangement does every few iterations)
            nl = sysm.contacts.nl
            # at a = 0 the evaluation's (X unchanged and the list not rebuilt since)
            if sysm.drift(np.maximum(ev.disp, nl.displacements(xo + alpha * d))) \
                    > 0.5 * sysm.margin:
                sysm.rebuild()
            accepted = False
            for _ in range(self.BACKTRACKS):
                sysm.X.setArray(x0 + alpha * d.ravel())
                evt = sysm.evaluate()
                if evt.valid and evt.finite:
                    U_t = sysm.energy()
                    dU = U_t - U
                    if dU <= self.C1 * alpha * gd:
                        accepted = True
                    elif -alpha * gd < 1e-11 * abs(U) and evt.g_norm < ev.g_norm:
                        # the energy change is at the round-off of U: judge by the forces
                        accepted = True
                if accepted:
                    break
                alpha *= 0.5
            if not accepted:
                sysm.X.setArray(x0)
                if not mem:
                    return False, "DIVERGED_LINE_SEARCH", it, 0
                mem = []
                it += 1
                continue
            U = U_t
            s = alpha * d
            y = evt.grad - g
            sy = dot(s, y)
            if sy > 0:
                mem.append((s, y, 1.0 / sy))
                del mem[:-self.m]
            it += 1


# the solvers written here (not PETSc's), by Equilibrium kind
OWN_SOLVERS = {"lm": LevenbergMarquardt, "fire": Fire, "lbfgs": Lbfgs}
