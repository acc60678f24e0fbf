"""Quasi-static load stepping: move the walls, predict, solve, cut failing increments, write.

The load parameter lam runs from 0 (initial walls) to ``steps``.  With a [die], the upper
punch is placed so that the relative density grows in equal increments from rho_0 (initial
gap) to final_density; other walls move by lam/steps of their displacement.  Each step starts
from the previous equilibrium scaled affinely with the punch (predictor).  A step that does
not converge is retried from the last converged state with half the increment, up to
-gran_max_cuts times; only converged states are ever written.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from gran_petsc import observables
from gran_petsc import options as gopt
from gran_petsc.cascade import Cascade
from gran_petsc.errors import SolverFailure
from gran_petsc.parallel import log

STAGE_SOLVE = PETSc.Log.Stage("GranSolve")
STAGE_OUTPUT = PETSc.Log.Stage("GranOutput")


def _fault_injection():
    """Testing hook: GRAN_PETSC_FAULT="rank,step" raises on that rank at that step."""
    spec = os.environ.get("GRAN_PETSC_FAULT")
    if not spec:
        return None
    rank, step = (int(v) for v in spec.split(","))
    return rank, step


@dataclass
class LoadPath:
    """Wall positions as a function of the load parameter."""
    walls0: list            # walls at lam = 0
    displacement: list      # [n_walls] total displacement (generic walls)
    steps: int
    die: object = None      # walls.Die or None
    solid_volume: float = 0.0
    rho0: float = float("nan")
    rho_final: float = float("nan")

    def rho(self, lam):
        if self.die is None:
            return float("nan")
        return self.rho0 + (self.rho_final - self.rho0) * lam / self.steps

    def height(self, lam):
        if self.die is None:
            return float("nan")
        return self.die.height_for(self.solid_volume, self.rho(lam))

    def walls(self, lam):
        out = [w.moved(np.asarray(d) * (lam / self.steps))
               for w, d in zip(self.walls0, self.displacement)]
        if self.die is not None:
            out[1] = self.walls0[1].moved([0.0, 0.0, self.height(lam) - self.die.height0])
        return out


class Compaction:
    def __init__(self, system, solver, path: LoadPath, writer, scene, log=log):
        self.system, self.solver, self.path = system, solver, path
        self.writer, self.scene, self.log = writer, scene, log
        self.max_cuts = gopt.get_int("gran_max_cuts")
        self.eps_tol = scene.output["eps_tol"]
        self.gap = scene.output["gap"] * system.r_mean
        self.every = scene.output["every"]
        self.predictor = gopt.get_str("gran_predictor")
        self._x_prev = system.X.duplicate()
        self._lam_prev = None
        self.switched_at = None
        self.cascade = Cascade(system, solver)

    def _place(self, lam_from, lam_to):
        """Move walls to lam_to and predict positions: affine with the punch, secant
        (extrapolate the last converged increment), or none (previous equilibrium)."""
        sysm = self.system
        if (self.predictor == "secant" and self._lam_prev is not None
                and self._lam_prev < lam_from < lam_to):
            t = (lam_to - lam_from) / (lam_from - self._lam_prev)
            X = sysm.X
            X.scale(1.0 + t)
            X.axpy(-t, self._x_prev)
        if self.predictor == "affine" and self.path.die is not None and lam_to != lam_from:
            self.path.die.compress(sysm.X.getArray().reshape(-1, 3),
                                   self.path.height(lam_from), self.path.height(lam_to))
        sysm.set_walls(self.path.walls(lam_to))
        sysm.rebuild()

    def advance(self, step, lam_from, lam_to):
        """Converge at lam_to starting from the converged state at lam_from."""
        lam, inc, cuts, its = lam_from, lam_to - lam_from, 0, 0
        self.solver.reset()   # each step depends only on its start: --resume is exact
        saved = self.system.X.duplicate()
        nl = self.system.nonlocal_model
        nl_saved, retry = None, False
        while True:
            trial = lam_to if inc == 0 else min(lam + inc, lam_to)
            self.system.X.copy(saved)
            if nl is not None:   # a retry restarts gamma_NL too, not only the positions
                if retry:
                    nl.restore(nl_saved)
                else:
                    nl_saved = nl.snapshot()
            self._place(lam, trial)
            res = self.cascade.solve()
            its += res.iterations
            if res.converged and trial >= lam_to:
                res, its = self._maybe_switch(step, res, its)
            retry = not res.converged
            if res.converged:
                if trial > lam:
                    saved.copy(self._x_prev)   # converged state at lam, for the secant
                    self._lam_prev = lam
                lam = trial
                if lam >= lam_to:
                    saved.destroy()
                    return res, its, cuts
                continue
            saved.copy(self.system.X)
            cuts += 1
            if cuts > self.max_cuts or inc == 0:
                self.system.set_walls(self.path.walls(lam))
                self.system.rebuild()
                saved.destroy()
                nl = self.system.nonlocal_model
                if nl is not None and nl.failed:
                    rho = self.path.rho if self.path.die else None
                    where = f" (rho {rho(trial):.6g})" if rho else ""
                    last = f" (rho {rho(lam_from):.6g})" if rho else ""
                    # cut increments that converged inside this step are not a step: say so
                    part = (f"; its cut increments converged up to rho {rho(lam):.6g}, not "
                            "written" if rho and lam > lam_from else "")
                    raise SolverFailure(
                        f"load step {step}{where}: {nl.failed}. The run stops at the last "
                        f"converged step {step - 1}{last}{part}; all converged steps are kept")
                raise SolverFailure(
                    f"load step {step} did not converge after {cuts - 1} increment cuts "
                    f"(rho {self.path.rho(trial):.6g}, force residual {res.residual:.3e} > "
                    f"tolerance, {self.solver.label}: {res.reason}); converged steps are "
                    f"kept, last complete step {step - 1}")
            inc *= 0.5
            self.log(f"  step {step}: {self.solver.label} {res.reason} (residual "
                     f"{res.residual:.2e}); retrying with increment 1/{2**cuts}")

    def _maybe_switch(self, step, res, its):
        """contact = auto: switch to nonlocal once it would change contact forces by more
        than [model] auto_threshold; the step is then re-solved with it."""
        nl = self.system.nonlocal_model
        if nl is None or nl.active or self.scene.model["contact"] != "auto":
            return res, its
        est = nl.estimate(self.system, self.system.evaluate())
        if est <= nl.threshold:
            return res, its
        self.log(f"  step {step}: auto -> nonlocal: one gamma_NL sweep would change the total "
                 f"contact force by {100 * est:.2f} % (> {100 * nl.threshold:.2f} %); "
                 "re-solving this step with the nonlocal model")
        nl.active = True
        self.switched_at = step
        self.system.rebuild()
        res2 = self.cascade.solve()
        return res2, its + res2.iterations

    # measurement and output ---------------------------------------------------------------
    def measure(self, step, lam, res, its, seconds):
        sysm = self.system
        ev = sysm.evaluate()
        wf = sysm.wall_forces(ev)
        z_mean, _ = observables.coordination(sysm, ev, self.eps_tol, self.gap)
        n_pp, n_pw = observables.contact_counts(sysm, ev)
        row = {"step": step, "rho": self.path.rho(lam), "z_mean": z_mean, "n_pp": n_pp,
               "n_pw": n_pw, "newton_its": its, "residual": res.residual, "seconds": seconds}
        nl = sysm.nonlocal_model
        if nl is not None:
            row["model"] = "nonlocal" if nl.active else "hertz"
            row["nl_sweeps"] = nl.sweeps_total - self._sweeps0
            row["gamma_nl_max"] = self._gnl_ratio(ev) if nl.active else 0.0
        if self.path.die is not None:
            row["p_top"], row["p_bottom"], row["p_wall"] = observables.die_pressures(
                sysm, ev, wf, self.path.die, self.path.height(lam))
        return ev, wf, row

    def _gnl_ratio(self, ev):
        """max gamma_NL / R over force-carrying contacts (how nonlocal the state is)."""
        nl, s = self.system.nonlocal_model, ev.state
        act, actw = s.P > 0, s.Pw > 0
        m = max(np.abs(nl.gamma_nl[act]).max(initial=0.0),
                np.abs(nl.gamma_nl_w[actw]).max(initial=0.0))
        return self.system.part.max(float(m)) / self.system.r_mean

    def progress(self, row, cuts):
        def f(key, fmt):
            v = row.get(key)
            return "—" if v is None or v != v else format(v, fmt)
        self.log(f"step {row['step']:4d}/{self.path.steps}  rho {f('rho', '.4f')}  "
                 f"p_top {f('p_top', '.4g')}  p_bot {f('p_bottom', '.4g')}  "
                 f"p_wall {f('p_wall', '.4g')} MPa  Z {f('z_mean', '.3f')}  "
                 f"contacts {row['n_pp']}+{row['n_pw']}  its {row['newton_its']}"
                 + (f" ({cuts} cuts)" if cuts else "")
                 + (f"  sweeps {row['nl_sweeps']}" if row.get("model") == "nonlocal" else "")
                 + f"  res {row['residual']:.1e}  {row['seconds']:.1f} s")

    def record(self, step, lam, res, its, cuts, seconds):
        ev, wf, row = self.measure(step, lam, res, its, seconds)
        STAGE_OUTPUT.push()
        keep = step % self.every == 0 or step == self.path.steps
        points = np.array([w.point for w in self.system.walls])
        nl = self.system.nonlocal_model
        gnl = (nl.gamma_nl, nl.gamma_nl_w) if nl is not None else (None, None)
        state = {"die_height": self.path.die.height0 if self.path.die else float("nan"),
                 "nonlocal_active": int(bool(nl is not None and nl.active))}
        hold = self.cascade.nl_hold
        if hold is not None:
            state["fire_nl_hold"] = hold
            state["fire_nl_sweep"] = self.cascade.nl_held_code
        self.writer.write_step(step, {"rho": row["rho"], "lam": lam}, ev, wf, points, row,
                               *gnl, keep=keep, state=state)
        STAGE_OUTPUT.pop()
        self.progress(row, cuts)
        return row

    def run(self, first_step=0):
        rows = []
        fault = _fault_injection()
        for step in range(first_step, self.path.steps + 1):
            if fault and fault == (self.system.part.rank, step):
                raise RuntimeError(f"injected fault (GRAN_PETSC_FAULT) at step {step}")
            t0 = time.perf_counter()
            nl = self.system.nonlocal_model
            self._sweeps0 = nl.sweeps_total if nl is not None else 0
            STAGE_SOLVE.push()
            try:
                lam_from = max(step - 1, 0)
                res, its, cuts = self.advance(step, lam_from, step)
            finally:
                STAGE_SOLVE.pop()
            rows.append(self.record(step, step, res, its, cuts, time.perf_counter() - t0))
        return rows
