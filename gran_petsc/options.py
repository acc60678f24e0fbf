"""The PETSc options database is the one configuration path for solver knobs.

Precedence: command line > scene [solver] > built-in defaults.  Both scene values and our
defaults are inserted only where the user did not set the option, before setFromOptions().
"""

from __future__ import annotations

from petsc4py import PETSc

from gran_petsc.scene import METHODS

# Our own options (prefix gran_), with built-in defaults and meaning.
GRAN_OPTIONS = {
    "gran_method": ("lm", "equilibrium solver: lm (Levenberg-Marquardt trust region), "
                    "newtontr, newtontrdc, newtonls (SNES), ntr, nls (TAO, Steihaug CG), lmvm, "
                    "bncg (TAO, gradient only), fire, lbfgs"),
    "gran_ftol": ("1e-6", "converged when the largest net force on a particle < ftol x mean "
                  "contact force"),
    "gran_max_it": ("1000", "Newton iterations per solve attempt"),
    "gran_max_cuts": ("6", "halvings of a failing load increment before the run stops"),
    "gran_overlap_floor": ("1e-9", "net forces below the Hertz force of this overlap (in mean "
                           "radii) count as zero: a loose bed is force-free"),
    "gran_predictor": ("affine", "start of each load step: affine (scale positions with the "
                       "punch), secant (extrapolate the last increment) or none (previous "
                       "equilibrium)"),
    "gran_fallback": ("fire", "when the method fails on a step: fire (FIRE follows the "
                      "rearrangement, then the method polishes) or none"),
    "gran_step_start": ("auto", "how a load step starts: fire (Hertz: FIRE to "
                        "-gran_fallback_ftol, then the method polishes: -gran_polish_max_it; "
                        "nonlocal: as -gran_fallback_nonlocal says, by default the Hertz "
                        "equilibrium, then FIRE on the coupled forces to -gran_ftol; the "
                        "method checks), method (the "
                        "method first, FIRE only when it fails) or auto (fire, but a Hertz "
                        "step, or a nonlocal step's Hertz-first stage, whose start has "
                        "-gran_lbfgs_z contacts per particle starts with L-BFGS, skin "
                        "-gran_lbfgs_skin, to -gran_ftol; FIRE as fire if it fails; the "
                        "method checks)"),
    "gran_lbfgs_z": ("8", "-gran_step_start auto: a Hertz load step (or hertz-first stage) "
                     "starts with L-BFGS when its start (after the predictor) has at least "
                     "this many force-carrying particle contacts per particle (2 x pairs / "
                     "particles); below, near jamming, L-BFGS stalls"),
    "gran_lbfgs_skin": ("0.4", "-gran_step_start auto: the Verlet skin (mean radii) while "
                        "L-BFGS starts a step (it moves particles up to 0.05 R per iteration; "
                        "with 0.2 it rebuilds the list every few iterations)"),
    "gran_lbfgs_max_it": ("5000", "-gran_step_start auto: L-BFGS iterations before FIRE takes "
                          "the step over"),
    "gran_fire_nl_every_compacted": ("5", "nonlocal, -gran_step_start auto: the coupled FIRE "
                                     "of a step whose start has at least -gran_lbfgs_z "
                                     "contacts per particle starts at a hold of at most this "
                                     "many iterations (0: -gran_fire_nl_every, as near jamming)"),
    "gran_polish_max_it": ("0", "once FIRE reached -gran_fallback_ftol (Hertz, nonlocal "
                           "coupled): the method polishes with at most this many iterations; "
                           "if that is not enough (a crawl through a rearrangement), or with "
                           "0, FIRE from rest goes on to -gran_ftol and the method checks"),
    "gran_fallback_ftol": ("1e-3", "force residual FIRE aims for before handing back"),
    "gran_fallback_max_it": ("20000", "FIRE iterations per fallback (3x when FIRE goes on to "
                             "-gran_ftol: after a failed polish, or when it stopped short)"),
    "gran_fallback_nonlocal": ("hertz-first", "nonlocal, the FIRE stage (a step's start, or "
                               "when the method fails): hertz-first (the Hertz equilibrium "
                               "first, solved as a Hertz step is, then coupled FIRE from it), "
                               "coupled (FIRE on the coupled forces from the step's start: "
                               "gamma_NL solved every -gran_fire_nl_every iterations, FIRE "
                               "converges to -gran_ftol, 3x -gran_fallback_max_it iterations), "
                               "outer (FIRE with gamma_NL frozen to -gran_ftol, then gamma_NL "
                               "solved, repeated: at most -gran_nl_max_outer rounds) or frozen "
                               "(gamma_NL fixed, to -gran_fallback_ftol)"),
    "gran_jam_fire_max_it": ("20000", "jamming: FIRE iterations per relaxation of the "
                             "approach; a relaxation that needs more is decided by its "
                             "pressure (README, Jamming); the jammed state is solved as a "
                             "load step is"),
    "gran_jam_predictor": ("affine", "jamming: start of each punch step: affine (scale "
                           "positions with the punch gap) or none (the punch pushes the top "
                           "layer, the bed follows by relaxing)"),
    "gran_fire_mass": ("stiffness", "FIRE masses: stiffness (each particle's contact "
                       "stiffness: FIRE preconditioned by diag K), block (each particle's "
                       "3x3 block of K without the geometric term: block-diag K) or unit"),
    "gran_fire_restart": ("5000", "FIRE starts again from rest (v = 0, dt and alpha reset) "
                          "every this many iterations; 0: never"),
    "gran_fire_clip": ("particle", "FIRE: a step that would move a particle more than 0.02 "
                       "mean radii is shortened: particle (only the particles that would move "
                       "too far) or global (the whole step, every particle; 40,000 spheres at "
                       "rho 0.78-0.79: 21 % more time over 6 load steps)"),
    "gran_fire_alpha0": ("0.25", "FIRE: the velocity mixing alpha at the start, after each "
                         "downhill stop (P <= 0) and each restart (FIRE 2.0: 0.25; FIRE 1.0: "
                         "0.1, on the 5,000-sphere study 4 % less time, within the spread of "
                         "paths)"),
    "gran_fire_dt_max": ("1.0", "FIRE, stiffness masses: largest time step (the "
                         "preconditioned system's eigenvalues are at most 2: stable below "
                         "1.41; near jamming, 500 spheres, 1.2 took as many iterations, "
                         "1.4 1.85x more)"),
    "gran_fire_nl_every": ("10", "nonlocal, coupled FIRE: gamma_NL re-solved every this many "
                           "iterations, held in between (Hertz-cheap); the hold halves, for "
                           "the rest of the run, when the coupled residual grows (its "
                           "envelope per 500 iterations rose three times in a row, 2x in "
                           "all) or stays 10x above its best for 5,000 iterations; the force "
                           "balance is always checked with gamma_NL solved at x"),
    "gran_fire_nl_hold_start": ("carried", "nonlocal, coupled FIRE: each solve's hold: "
                                "carried (as the last solve ended, halvings included, and "
                                "kept by the checkpoint) or reset (-gran_fire_nl_every at "
                                "every solve: at 40,000 spheres a hold of 1 costs 89 ms per "
                                "iteration against 26 ms at 10)"),
    "gran_fire_nl_held": ("frozen", "nonlocal, coupled FIRE: gamma_NL between its solves: "
                          "frozen (as last solved), sweep (one sweep per iteration from the "
                          "last gamma_NL, at the current overlaps and the last solve's angles) "
                          "or angles (solved at every iteration, at the last solve's angles: "
                          "only the sweep matrix is held)"),
    "gran_fire_nl_rtol": ("1e-4", "nonlocal, coupled FIRE: its gamma_NL solves stop at "
                          "max(TOL2, this x the coupled force residual) (in mean radii); the "
                          "balance is checked at TOL2; 0: always TOL2"),
    "gran_lbfgs_m": ("10", "lbfgs: curvature pairs kept"),
    "gran_skin": ("0.2", "Verlet skin, in mean radii"),
    "gran_shift": ("0", "diagonal shift of K, in mean contact stiffness (Levenberg-like)"),
    "gran_stiffness": ("auto", "K of the Newton model: exact (paper's K, indefinite under "
                       "compression), spd (drops the negative geometric term), auto (spd "
                       "until the force residual < 1e-2, then exact)"),
    "gran_mat_type": ("auto", "stiffness matrix: baij (3x3 blocks: half the assembly "
                      "time, faster products), aij (block size 3; GAMG and hypre need it), or auto "
                      "(baij unless a -*pc_type asks for a preconditioner BAIJ lacks)"),
    "gran_monitor": (None, "print the force-balance residual at every Newton iteration"),
    "gran_log_stages": (None, "print, after each full solve (load step, jammed state), the "
                        "iterations, seconds and Verlet list rebuilds of each stage (FIRE, "
                        "the method); for FIRE also its steps shortened by the 0.02 R clip "
                        "and its downhill stops"),
    "gran_lm_lambda0": ("1e-3", "lm: initial damping lambda"),
    "gran_lm_lambda_min": ("1e-12", "lm: smallest damping"),
    "gran_lm_merit": ("energy", "lm: acceptance merit, energy (with gamma_NL frozen) or "
                      "residual (sum of squared net forces)"),
    "gran_lm_debug": (None, "lm: print every trial step (lambda, ratio)"),
    "gran_nl_max_outer": ("50", "nonlocal, -gran_nl_solver outer and -gran_fallback_nonlocal "
                          "outer: max gamma_NL updates"),
    "gran_nl_max_it": ("50", "nonlocal, -gran_nl_solver jfnk: Newton iterations per attempt"),
    "gran_jfnk_pc_shift": ("1e-2", "nonlocal, -gran_nl_solver jfnk: diagonal shift of its "
                           "preconditioner K, in mean contact stiffness (keeps ILU defined "
                           "where particles have fewer than three contacts)"),
    "gran_nl_max_sweeps": ("200", "max gamma_NL fixed-point sweeps per evaluation"),
    "gran_nl_solver": ("jfnk", "nonlocal x-solve: jfnk (SNES newtonls, matrix-free Jacobian "
                       "of the coupled residual, K as preconditioner; options -gran_nl_x_*), "
                       "outer (fixed point on gamma_NL around frozen x-solves), method "
                       "(-gran_method on the coupled residual, gamma_NL frozen in its model)"),
    "gran_nl_method": ("anderson", "gamma_NL fixed point (SNES prefix gran_nl_): picard "
                       "(nrichardson), anderson or ngmres"),
    "gran_nl_anderson_m": ("5", "Anderson history length"),
}

# Allowed values: ("int"|"real", lowest, lowest is exclusive) or a tuple of choices.
POSITIVE, NONNEG = (0, True), (0, False)
# gamma_NL held between the coupled FIRE's solves; the checkpoint records the index
HELD_MODES = ("frozen", "sweep", "angles")
CHECKS = {
    "gran_method": METHODS,
    "gran_ftol": ("real", *POSITIVE), "gran_max_it": ("int", 1, False),
    "gran_max_cuts": ("int", *NONNEG), "gran_overlap_floor": ("real", *NONNEG),
    "gran_predictor": ("affine", "secant", "none"),
    "gran_jam_predictor": ("affine", "none"), "gran_fallback": ("fire", "none"),
    "gran_fallback_ftol": ("real", *POSITIVE), "gran_fallback_max_it": ("int", 1, False),
    "gran_step_start": ("fire", "method", "auto"), "gran_polish_max_it": ("int", *NONNEG),
    "gran_lbfgs_z": ("real", *NONNEG), "gran_lbfgs_skin": ("real", *POSITIVE),
    "gran_lbfgs_max_it": ("int", 1, False), "gran_fire_nl_every_compacted": ("int", *NONNEG),
    "gran_fallback_nonlocal": ("hertz-first", "coupled", "frozen", "outer"),
    "gran_jam_fire_max_it": ("int", 1, False), "gran_fire_mass": ("stiffness", "block", "unit"),
    "gran_fire_restart": ("int", *NONNEG), "gran_fire_nl_every": ("int", 1, False),
    "gran_fire_dt_max": ("real", *POSITIVE), "gran_fire_clip": ("particle", "global"),
    "gran_fire_alpha0": ("real", *POSITIVE),
    "gran_fire_nl_held": HELD_MODES,
    "gran_fire_nl_hold_start": ("carried", "reset"), "gran_fire_nl_rtol": ("real", *NONNEG),
    "gran_skin": ("real", *POSITIVE), "gran_lbfgs_m": ("int", 1, False),
    "gran_shift": ("real", *NONNEG), "gran_stiffness": ("exact", "spd", "auto"),
    "gran_mat_type": ("auto", "aij", "baij"), "gran_monitor": "bool",
    "gran_log_stages": "bool",
    "gran_lm_lambda0": ("real", *POSITIVE), "gran_lm_lambda_min": ("real", *POSITIVE),
    "gran_lm_merit": ("energy", "residual"), "gran_lm_debug": "bool",
    "gran_nl_max_outer": ("int", 1, False), "gran_nl_max_it": ("int", 1, False),
    "gran_nl_max_sweeps": ("int", 1, False), "gran_jfnk_pc_shift": ("real", *NONNEG),
    "gran_nl_solver": ("jfnk", "outer", "method"),
    "gran_nl_method": ("picard", "anderson", "ngmres"), "gran_nl_anderson_m": ("int", 1, False),
}
# options of our sub-solvers (PETSc objects with these prefixes), passed through to PETSc
SUB_PREFIXES = ("gran_nl_x_", "gran_nl_snes_", "gran_nl_ksp_", "gran_nl_pc_")
BOOL_WORDS = ("", "1", "0", "true", "false", "yes", "no", "on", "off")


def _check(name, value):
    rule = CHECKS[name]
    if rule == "bool":
        if value.lower() not in BOOL_WORDS:
            return "expected true or false"
        return None
    if rule[0] in ("int", "real"):
        kind, low, exclusive = rule
        try:
            v = int(value) if kind == "int" else float(value)
        except ValueError:
            return f"expected {'an integer' if kind == 'int' else 'a number'}"
        if v != v or v in (float("inf"), float("-inf")) or v < low or (exclusive and v == low):
            return f"expected {'an integer' if kind == 'int' else 'a finite number'} " \
                   f"{'>' if exclusive else '>='} {low}"
        return None
    return None if value in rule else f"expected one of {', '.join(rule)}"


def validate() -> None:
    """Refuse bad values of our options and unknown -gran_ options (typos), as UserError."""
    import difflib

    from gran_petsc.errors import UserError

    given = PETSc.Options().getAll()
    for name in sorted(given):
        if not name.startswith("gran_") or name.startswith(SUB_PREFIXES):
            continue
        if name not in GRAN_OPTIONS:
            near = difflib.get_close_matches(name, GRAN_OPTIONS, n=1)
            hint = f"; did you mean -{near[0]}?" if near else ""
            raise UserError(f"unknown option -{name}{hint} (list: gran-petsc options)")
        value = "" if given[name] is None else str(given[name])
        why = _check(name, value)
        if why:
            raise UserError(f"-{name} {value!r}: {why}")


# preconditioners PETSc 3.18 runs on BAIJ (checked: gamg and eisenstat refuse it)
BAIJ_PCS = {"none", "jacobi", "pbjacobi", "sor", "bjacobi", "asm", "ilu", "icc", "lu",
            "cholesky"}


def matrix_type() -> str:
    """-gran_mat_type, with auto resolved against every *pc_type option then in effect
    (-pc_type, -sub_pc_type, -tao_ntr_pc_type, -gran_nl_x_pc_type, ...)."""
    kind = get_str("gran_mat_type")
    if kind != "auto":
        return kind
    pcs = {str(v) for k, v in PETSc.Options().getAll().items() if k.endswith("pc_type")}
    return "baij" if pcs <= BAIJ_PCS else "aij"


SCENE_TO_OPTION = {"method": "gran_method", "tolerance": "gran_ftol",
                   "max_iterations": "gran_max_it", "max_cuts": "gran_max_cuts"}


def set_default(name: str, value) -> None:
    opts = PETSc.Options()
    if value is not None and not opts.hasName(name):
        opts.setValue(name, str(value))


def apply_scene(solver: dict) -> None:
    """Scene [solver] keys and its raw petsc table become option defaults."""
    for key, name in SCENE_TO_OPTION.items():
        set_default(name, solver.get(key))
    for name, value in solver.get("petsc", {}).items():
        set_default(name, value)


def apply_builtin() -> None:
    for name, (value, _doc) in GRAN_OPTIONS.items():
        set_default(name, value)


def get_str(name):
    return PETSc.Options().getString(name, GRAN_OPTIONS[name][0])


def get_real(name):
    return PETSc.Options().getReal(name, float(GRAN_OPTIONS[name][0]))


def get_int(name):
    return PETSc.Options().getInt(name, int(GRAN_OPTIONS[name][0]))


def get_bool(name):
    return PETSc.Options().getBool(name, False)


def reference() -> str:
    lines = ["| option | default | meaning |", "|---|---|---|"]
    for name, (value, doc) in GRAN_OPTIONS.items():
        lines.append(f"| `-{name}` | {value if value is not None else '(off)'} | {doc} |")
    return "\n".join(lines)
