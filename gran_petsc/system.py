"""The distributed particle system: partition + halo + candidate list + contacts + stiffness.

Holds the global position Vec X (PETSc order, 3 dofs per particle) and evaluates, for any X,
the contact state, the energy gradient on owned particles and the global force statistics.
The evaluation is cached by position so residual, Jacobian and convergence test at the same
iterate share one contact computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from gran_petsc import neighbors
from gran_petsc import options as gopt
from gran_petsc.assembly import Stiffness
from gran_petsc.contacts import Contacts, ContactState
from gran_petsc.laws import get_law, hertz_constant
from gran_petsc.parallel import Halo, Partition
from gran_petsc.rows import sq_norms

EV_DETECT = PETSc.Log.Event("GranContactDetect")
EV_CONTACT = PETSc.Log.Event("GranContactEval")
EV_ASSEMBLY = PETSc.Log.Event("GranAssembly")


def _same(x0, x):
    """x0 == x, all rows: a few rows first, since FIRE moves every particle at every
    iteration and a full comparison of each cached state cost ~5 % of an evaluation."""
    return (x0.shape == x.shape and np.array_equal(x0[:8], x[:8])
            and np.array_equal(x0, x))


@dataclass
class Evaluation:
    x: np.ndarray          # [n_local, 3]
    state: ContactState
    grad: np.ndarray       # [n_owned, 3]
    f_mean: float          # mean force over force-carrying contacts (global)
    n_active: float        # number of force-carrying contacts (global)
    g_max: float           # max |net force| on a particle (global)
    g_norm: float          # 2-norm of the net forces (global)
    finite: bool
    valid: bool            # False: the list's drift passed half the skin; it may miss contacts
    f_floor: float         # force of an overlap of -gran_overlap_floor x R: counts as zero
    disp: np.ndarray       # [n_owned] displacements since the list build (FIRE reuses them)

    @property
    def residual(self) -> float:
        """Force balance: max |net force on a particle| / mean contact force.

        Net forces below f_floor count as zero, so a loose (force-free) bed with touching
        particles is an equilibrium rather than an endless solve.
        """
        if not (self.finite and self.valid):
            return float("nan")
        if self.g_max <= self.f_floor:
            return 0.0
        return self.g_max / self.f_mean if self.f_mean > 0 else float("inf")


class ParticleSystem:
    def __init__(self, comm, bed, materials, walls, law="hertz", skin=0.2, mat_type="auto",
                 overlap_floor=1e-9, stiffness="auto"):
        self.stiffness = stiffness
        self.comm = comm
        self.part = part = Partition(comm, bed.x)
        p = part.gid_of_petsc
        self.r = bed.r[p]
        self.species = bed.species[p]
        self.materials = materials
        self.walls = list(walls)
        self.law = get_law(law)
        self.r_mean = float(np.mean(bed.r))
        self.margin = skin * self.r_mean
        self.mat_type = mat_type
        E = np.mean([m.E for m in materials])
        nu = np.mean([m.nu for m in materials])
        nh = hertz_constant(E, nu, self.r_mean, E, nu, self.r_mean)
        self.f_floor = float(nh * (overlap_floor * self.r_mean) ** 1.5)
        self.X = part.create_vec()
        self.X.setArray(bed.x[part.owned_gid].ravel())
        self.nonlocal_model = None   # set by the nonlocal formulation
        # False (gamma_NL solved at each x) or one of gopt.HELD_MODES (inner x-problems, the
        # coupled FIRE's held iterations)
        self.nl_frozen = False
        self.halo = self.contacts = self._K = None
        self._cache = []
        self._disp_hint = None   # the next evaluation's displacements (hint_displacements)
        self.rebuilds = 0   # list builds so far (the stage log reports them per solver)

    # layout ---------------------------------------------------------------------------
    @property
    def n_owned(self):
        return self.part.n_owned

    def x_owned(self, X=None) -> np.ndarray:
        return (self.X if X is None else X).getArray(readonly=True).reshape(-1, 3)

    def set_walls(self, walls):
        self.walls = list(walls)
        self._cache = []
        self._disp_hint = None

    def rebuild(self):
        """New halo, candidate list, contacts and matrix pattern at the current X."""
        EV_DETECT.begin()
        self.rebuilds += 1
        self._disp_hint = None   # displacements from the last list's build
        if self.halo is not None:
            self.halo.destroy()
        if self._K is not None:
            self._K.destroy()
            self._K = None
        width = 2.0 * float(self.r.max()) + self.margin
        self.halo = Halo(self.part, self.x_owned(), width)
        x = self.halo.gather(self.X)
        rl = self.r[self.halo.petsc]
        nl = neighbors.build(x, rl, self.halo.petsc, self.n_owned, self.walls, self.margin)
        self.contacts = Contacts(nl, rl, self.species[self.halo.petsc], self.materials,
                                 self.n_owned, self.law)
        self._cache = []
        if self.nonlocal_model is not None:
            self.nonlocal_model.rebuild(self)
        self.part.release()      # what the last list's objects left behind
        EV_DETECT.end()

    @property
    def K(self) -> Stiffness:
        """The stiffness matrix on the current candidate list, built on first use after a
        rebuild: FIRE (jamming, fallback) rebuilds often and never needs it."""
        if self._K is None:
            # auto is resolved here, once the solvers have set their preconditioner defaults
            mat_type = gopt.matrix_type() if self.mat_type == "auto" else self.mat_type
            self._K = Stiffness(self.contacts, self.halo.petsc, self.part.start,
                                self.part.n_total, self.comm, mat_type)
        return self._K

    # evaluation -------------------------------------------------------------------------
    def evaluate(self, X=None, frozen=None) -> Evaluation:
        """Contact state at X.  With the nonlocal model, gamma_NL is solved at X (warm
        start), or with frozen="frozen" kept at its last solved value (the paper's Algorithm 1
        freezes it during an x-step), or with frozen="sweep" swept once from it, or with
        frozen="angles" solved at the last solve's angles (the coupled FIRE's held
        iterations, -gran_fire_nl_held)."""
        hint, self._disp_hint = self._disp_hint, None   # for this call only
        X = self.X if X is None else X
        frozen = self.nl_frozen if frozen is None else frozen
        assert frozen is False or frozen in gopt.HELD_MODES, frozen
        x = self.halo.gather(X)
        nl = self.nonlocal_model
        tag = (frozen, nl.version) if nl is not None and nl.active else None
        hit = next((k for k, (ev, t) in enumerate(self._cache)
                    if t == tag and _same(ev.x, x)), -1)
        # a hit must be the same on every rank (a rank whose particles did not move would
        # otherwise skip the collectives below while the others enter them)
        hi, neg_lo = self.part.max_array([hit, -hit])
        if hi >= 0 and hi == -neg_lo:
            return self._cache[int(hi)][0]
        EV_CONTACT.begin()
        c = self.contacts
        geom = c.geometry(x, self.walls)
        fold = False
        if nl is not None and nl.active:
            from gran_petsc.nonlocal_model import NonlocalFold

            try:
                gnl, gnl_w = ((nl.gamma_nl, nl.gamma_nl_w) if frozen == "frozen"
                              else nl.sweep(self, x, geom) if frozen == "sweep"
                              else nl.solve(self, x, geom, frozen == "angles"))
            except NonlocalFold:
                fold = True
                gnl, gnl_w = nl.gamma_nl, nl.gamma_nl_w
            state = c.forces(*geom, gnl, gnl_w)
            if frozen != "frozen" and not fold:
                tag = (frozen, nl.version)   # what a second call at this x looks up
        else:
            state = c.forces(*geom)
        grad = c.gradient(state)
        fsum, cnt = c.force_sums(state)
        g2 = sq_norms(grad)
        gmax = float(np.sqrt(g2.max())) if len(grad) else 0.0
        finite = bool(np.isfinite(gmax) and np.isfinite(fsum)) and not fold
        disp = (hint if hint is not None and X is self.X
                else c.nl.displacements(x[:self.n_owned]))
        # one collective for the sums, the maximum and the list's drift (neighbors.py)
        rows = self.part.gather_rows([fsum, cnt, 0.0 if finite else 1.0, g2.sum(),
                                      gmax if np.isfinite(gmax) else np.inf,
                                      *neighbors.top_two(disp)])
        sums, gmax = rows[:, :4].sum(axis=0), float(rows[:, 4].max())
        held = not neighbors.drift(rows[:, 5:]) > 0.5 * self.margin   # nan: finite says so
        ev = Evaluation(x, state, grad, sums[0] / sums[1] if sums[1] else 0.0, sums[1], gmax,
                        float(np.sqrt(sums[3])), sums[2] == 0, held, self.f_floor, disp)
        self._cache = ([(ev, tag)] + self._cache)[:3]
        EV_CONTACT.end()
        return ev

    def hint_displacements(self, disp: np.ndarray):
        """The owned displacements since the list build at X as it is now, computed by the
        caller (FIRE, at the position it stepped to): the next evaluate() of X uses them
        instead of computing them again, if nothing else is evaluated first."""
        self._disp_hint = disp

    def mean_stiffness(self, ev: Evaluation) -> float:
        s = ev.state
        act, actw = s.P > 0, s.Pw > 0
        tot = self.part.sum_array([np.dot(self.contacts.weight[act], s.dP[act])
                                   + s.dPw[actw].sum(), ev.n_active])
        return tot[0] / tot[1] if tot[1] else 1.0

    def assemble(self, X, shift=0.0, mat=None, geometric=None):
        """K at X: exact, spd (no geometric term), or auto = spd until the force residual
        drops below 1e-2, then exact (fast global phase, quadratic final phase)."""
        ev = self.evaluate(X)
        EV_ASSEMBLY.begin()
        k = self.mean_stiffness(ev)
        if geometric is None:
            geometric = {"exact": True, "spd": False}.get(self.stiffness, ev.residual < 1e-2)
        m = self.K.assemble(ev.state, rattler_k=k, shift=shift, mat=mat, geometric=geometric)
        EV_ASSEMBLY.end()
        return m

    def energy(self, X=None, frozen=None) -> float:
        return self.part.sum(self.contacts.energy(self.evaluate(X, frozen).state))

    def wall_forces(self, ev: Evaluation) -> np.ndarray:
        return self.part.sum_array(self.contacts.wall_forces(ev.state, len(self.walls)))

    def list_drift(self) -> float:
        """The list's drift at X (neighbors.py; the list holds below margin/2)."""
        return self.drift(self.contacts.nl.displacements(self.x_owned()))

    def drift(self, disp: np.ndarray, *maxima):
        """The list's drift over all ranks from this rank's displacements disp (owned), and
        the global maxima of the given local values in the same collective."""
        rows = self.part.gather_rows([*neighbors.top_two(disp), *maxima])
        d = neighbors.drift(rows[:, :2])
        return (d, *rows[:, 2:].max(axis=0)) if maxima else d
