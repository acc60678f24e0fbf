"""Scene files (TOML): parse, validate, and describe every key.

A scene is pure data.  Every key is declared once in ``SCHEMA`` with its type, default and
meaning; the README's key reference is generated from the same table (``scene_reference``),
so documentation and validation cannot drift apart.  Unknown keys are rejected with the
closest valid spelling.
"""

from __future__ import annotations

import difflib
import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from gran_petsc.errors import UserError

# equilibrium methods (gran_petsc.equilibrium.METHODS), named here for scenes and options
METHODS = ("lm", "newtontr", "newtontrdc", "newtonls", "ntr", "nls", "lmvm", "bncg", "fire",
           "lbfgs")

# ---------------------------------------------------------------------------------------------
# Value checkers: each returns the normalized value or raises ValueError("what is allowed").


def _finite(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("a number")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError("a finite number")
    return v


def positive(v):
    v = _finite(v)
    if v <= 0:
        raise ValueError("a number > 0")
    return v


def nonnegative(v):
    v = _finite(v)
    if v < 0:
        raise ValueError("a number >= 0")
    return v


def number(v):
    return _finite(v)


def poisson(v):
    v = _finite(v)
    if not -1.0 < v < 0.5:
        raise ValueError("a Poisson ratio in (-1, 0.5)")
    return v


def fraction(v):
    v = _finite(v)
    if not 0.0 < v <= 1.0:
        raise ValueError("a number in (0, 1]")
    return v


def pos_int(v):
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise ValueError("an integer > 0")
    return v


MAX_PARTICLES = 20_000_000  # replicated per-particle data must fit in memory on every rank


def particle_count(v):
    if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= MAX_PARTICLES:
        raise ValueError(f"an integer in 1..{MAX_PARTICLES}")
    return v


def nonneg_int(v):
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError("an integer >= 0")
    return v


def boolean(v):
    if not isinstance(v, bool):
        raise ValueError("true or false")
    return v


def string(v):
    if not isinstance(v, str) or not v:
        raise ValueError("a non-empty string")
    return v


def choice(*options):
    def check(v):
        if v not in options:
            raise ValueError("one of " + ", ".join(repr(o) for o in options))
        return v

    check.options = options
    return check


def vec(n, nonzero=False):
    def check(v):
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"a list of {n} numbers")
        out = [_finite(c) for c in v]
        if nonzero and not any(out):
            raise ValueError(f"a list of {n} numbers, not all zero")
        return out

    return check


def fractions(v):
    if not isinstance(v, list) or not v:
        raise ValueError("a non-empty list of numbers >= 0")
    out = [nonnegative(c) for c in v]
    if sum(out) <= 0:
        raise ValueError("a list of numbers >= 0 with a positive sum")
    return out


def petsc_table(v):
    if not isinstance(v, dict):
        raise ValueError("a table of PETSc options, e.g. { ksp_type = \"cg\" }")
    out = {}
    for k, x in v.items():
        if isinstance(x, bool):
            x = "true" if x else "false"
        elif isinstance(x, (int, float)):
            x = repr(x)
        elif not isinstance(x, str):
            raise ValueError(f"option {k!r}: a string, number or boolean")
        out[k.lstrip("-")] = x
    return out


REQUIRED = object()

# (key, checker, default, doc) per table.  Tables marked "[[...]]" are arrays of tables.
SCHEMA: dict[str, list[tuple[str, object, object, str]]] = {
    "material": [
        ("E", positive, REQUIRED, "Young's modulus (MPa) of all particles."),
        ("nu", poisson, REQUIRED, "Poisson's ratio, -1 < nu < 0.5."),
    ],
    "[[species]]": [
        ("name", string, None, "Label (default: its index)."),
        ("E", positive, REQUIRED, "Young's modulus (MPa)."),
        ("nu", poisson, REQUIRED, "Poisson's ratio."),
    ],
    "particles": [
        ("file", string, None, "Bed file: CSV with header x,y,z,r[,species] (mm; species = "
         "0-based index into [[species]]) or an HDF5 bed written by `gran-petsc bed`. "
         "Relative to the scene file."),
        ("generator", choice("ballistic"), None, "Generate the bed instead of reading a file: "
         "ballistic deposition with restructuring (needs [die])."),
        ("count", particle_count, None, "generator: number of spheres."),
        ("radius", positive, None, "generator: (median) sphere radius (mm)."),
        ("distribution", choice("mono", "uniform", "lognormal"), "mono",
         "generator: radius distribution."),
        ("spread", nonnegative, 0.0, "generator: relative half-width (uniform) or log-std "
         "(lognormal) of the radii."),
        ("species_fractions", fractions, None, "generator: number fractions of each "
         "[[species]] (default: all species 0)."),
        ("seed", nonneg_int, 0, "generator: random seed; same seed, same bed on any rank count."),
        ("max_overlap", nonnegative, 0.05, "Refuse a bed whose overlaps (pair or wall) exceed "
         "this fraction of the smaller radius (catches unit mistakes)."),
        ("jam", boolean, True, "generator: lower the punch until the bed jams before "
         "compaction; the jammed state is step 0."),
    ],
    "[[walls]]": [
        ("type", choice("plane", "cylinder"), REQUIRED, "Rigid frictionless wall."),
        ("name", string, None, "Label used in output (default: wall<index>)."),
        ("point", vec(3), REQUIRED, "plane: a point on it; cylinder: a point on its axis (mm)."),
        ("normal", vec(3, nonzero=True), None, "plane: normal pointing into the particles."),
        ("axis", vec(3, nonzero=True), None, "cylinder: axis direction."),
        ("radius", positive, None, "cylinder: inner radius (mm); particles stay inside."),
        ("displacement", vec(3), [0.0, 0.0, 0.0], "Total rigid translation (mm), applied "
         "in equal increments over the load steps."),
    ],
    "die": [
        ("radius", positive, REQUIRED, "Die (cylinder) radius (mm); axis along z."),
        ("center", vec(2), [0.0, 0.0], "x, y of the die axis (mm)."),
        ("bottom", number, None, "z of the fixed lower punch (default: lowest particle bottom)."),
        ("height", positive, None, "Initial punch gap (default: just above the bed)."),
        ("final_density", fraction, REQUIRED, "Relative density reached at the last load step; "
         "the upper punch moves down in equal steps of relative density."),
    ],
    "jamming": [
        ("pressure", positive, None, "Jammed when the upper-punch pressure reaches this (MPa; "
         "default 1e-6 E)."),
        ("increment", positive, 0.02, "Punch increment per jamming step, in units of the mean "
         "radius; halved near the jamming point."),
        ("max_steps", pos_int, 400, "Give up (error) after this many jamming steps."),
    ],
    "load": [
        ("steps", pos_int, REQUIRED, "Number of quasi-static load steps."),
    ],
    "model": [
        ("contact", choice("hertz", "nonlocal", "auto"), "hertz",
         "Contact model: Hertz; nonlocal (Gonzalez & Cuitino 2012); auto (Hertz until the "
         "nonlocal correction matters, then nonlocal)."),
        ("nonlocal_tol", positive, 1e-10, "TOL2: max change of gamma_NL per sweep, relative to "
         "the mean radius."),
        ("auto_threshold", positive, 0.01, "auto: switch to nonlocal once one gamma_NL sweep "
         "would change the total contact force by more than this fraction."),
        ("nonlocal_scale", nonnegative, 1.0, "Multiplies the nonlocal compliance c(theta) "
         "(1 = the published law; 0 = Hertz through the nonlocal code path)."),
    ],
    "solver": [
        ("method", choice(*METHODS), None,
         "Equilibrium solver (PETSc option -gran_method, default lm): lm (Levenberg-Marquardt "
         "trust region), SNES newtontr/newtontrdc/newtonls, TAO ntr/nls (Steihaug CG), "
         "lmvm/bncg (gradient only), fire, lbfgs."),
        ("tolerance", positive, None, "Force balance: max |net force| on a particle / mean "
         "contact force (option -gran_ftol, default 1e-6)."),
        ("max_iterations", pos_int, None, "Newton iterations per attempt (-gran_max_it)."),
        ("max_cuts", nonneg_int, None, "Halvings of a failing load increment (-gran_max_cuts)."),
        ("petsc", petsc_table, {}, "Any PETSc options, e.g. { ksp_type = \"cg\", pc_type = "
         "\"gamg\" }; the command line overrides them."),
    ],
    "output": [
        ("every", pos_int, 1, "Write particles/contacts of every k-th load step to results.h5 "
         "(summary.csv always has all steps; the last step is always written)."),
        ("contacts", boolean, True, "Write per-contact data."),
        ("eps_tol", nonnegative, 5e-5, "Coordination: a contact counts if overlap/(R_i+R_j) > "
         "eps_tol (paper: 0.005 % = 5e-5)."),
        ("gap", nonnegative, 4.0, "Coordination: bulk = particles farther than gap x mean "
         "radius from every wall (paper: 4R)."),
    ],
}

ARRAY_TABLES = {"species", "walls"}


@dataclass
class Material:
    E: float
    nu: float
    name: str = "0"


@dataclass
class WallSpec:
    type: str
    name: str
    point: list
    normal: list | None = None
    axis: list | None = None
    radius: float | None = None
    displacement: list = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class Scene:
    path: Path | None
    text: str
    hash: str
    materials: list
    particles: dict
    walls: list
    die: dict | None
    jamming: dict
    load: dict
    model: dict
    solver: dict
    output: dict

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path else Path.cwd()


def _suggest(key, allowed):
    close = difflib.get_close_matches(key, allowed, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _check_table(where, data, spec):
    if not isinstance(data, dict):
        raise UserError(f"{where}: must be a table")
    allowed = [k for k, *_ in spec]
    out = {}
    for key in data:
        if key not in allowed:
            raise UserError(f"{where}: unknown key {key!r}{_suggest(key, allowed)}; "
                            f"allowed: {', '.join(allowed)}")
    for key, check, default, _doc in spec:
        if key in data:
            try:
                out[key] = check(data[key])
            except ValueError as e:
                raise UserError(
                    f"{where}: {key} = {data[key]!r} is invalid; expected {e}") from None
        elif default is REQUIRED:
            raise UserError(f"{where}: missing required key {key!r}")
        else:
            out[key] = default
    return out


def parse_scene(text: str, path: Path | None = None) -> Scene:
    """Parse and validate a scene from TOML text; raise UserError on any problem."""
    name = str(path) if path else "scene"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{name}: not valid TOML: {e}") from None
    tables = [k.strip("[]") for k in SCHEMA]
    for key in raw:
        if key not in tables:
            raise UserError(f"{name}: unknown table [{key}]{_suggest(key, tables)}; "
                            f"allowed: {', '.join(tables)}")

    def table(key):
        return _check_table(f"{name} [{key}]", raw.get(key, {}), SCHEMA[key])

    def array(key):
        items = raw.get(key, [])
        if not isinstance(items, list):
            raise UserError(f"{name}: [[{key}]] must be an array of tables ([[{key}]] headers)")
        return [_check_table(f"{name} [[{key}]] #{i + 1}", it, SCHEMA[f"[[{key}]]"])
                for i, it in enumerate(items)]

    if "material" in raw and "species" in raw:
        raise UserError(f"{name}: give either [material] or [[species]], not both")
    if "species" in raw:
        materials = [Material(s["E"], s["nu"], s["name"] or str(i))
                     for i, s in enumerate(array("species"))]
    elif "material" in raw:
        m = table("material")
        materials = [Material(m["E"], m["nu"])]
    else:
        raise UserError(f"{name}: missing [material] (E, nu) or [[species]]")

    particles = table("particles")
    if (particles["file"] is None) == (particles["generator"] is None):
        raise UserError(f"{name} [particles]: give exactly one of 'file' or 'generator'")
    if particles["generator"]:
        for key in ("count", "radius"):
            if particles[key] is None:
                raise UserError(f"{name} [particles]: generator needs {key!r}")
        sf = particles["species_fractions"]
        if sf is not None and len(sf) != len(materials):
            raise UserError(f"{name} [particles]: species_fractions has {len(sf)} entries but "
                            f"there are {len(materials)} species")
    else:
        gen_keys = ("count", "radius", "species_fractions")
        used = [k for k in gen_keys if particles[k] is not None]
        if used:
            raise UserError(f"{name} [particles]: {', '.join(used)} only apply with 'generator'")

    walls = []
    for i, w in enumerate(array("walls")):
        where = f"{name} [[walls]] #{i + 1}"
        need = {"plane": ("normal",), "cylinder": ("axis", "radius")}[w["type"]]
        bad = {"plane": ("axis", "radius"), "cylinder": ("normal",)}[w["type"]]
        for k in need:
            if w[k] is None:
                raise UserError(f"{where}: a {w['type']} wall needs {k!r}")
        for k in bad:
            if w[k] is not None:
                raise UserError(f"{where}: {k!r} does not apply to a {w['type']} wall")
        walls.append(WallSpec(name=w["name"] or f"wall{i}", **{k: v for k, v in w.items()
                                                              if k != "name"}))
    die = table("die") if "die" in raw else None
    if particles["generator"] and die is None:
        raise UserError(f"{name}: the ballistic generator needs a [die] to fill")
    if die is None and not walls:
        raise UserError(f"{name}: no walls: give a [die] or [[walls]]")
    if die is None and "jamming" in raw:
        raise UserError(f"{name}: [jamming] needs a [die]")
    names = [w.name for w in walls] + (["bottom", "top", "die"] if die else [])
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise UserError(f"{name}: wall names must be unique; repeated: {', '.join(sorted(dup))}"
                        + (" (bottom, top and die are taken by [die])" if die else ""))
    if "load" not in raw:
        raise UserError(f"{name}: missing [load] (steps = N)")
    return Scene(path=path, text=text, hash=hashlib.sha256(text.encode()).hexdigest()[:16],
                 materials=materials, particles=particles, walls=walls, die=die,
                 jamming=table("jamming"), load=table("load"), model=table("model"),
                 solver=table("solver"), output=table("output"))


def load_scene(path) -> Scene:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"scene file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read scene file {path}: {e}") from None
    return parse_scene(text, path.resolve())


def scene_reference() -> str:
    """Markdown reference of every scene key (pasted into README)."""
    lines = []
    for table, spec in SCHEMA.items():
        head = table if table.startswith("[[") else f"[{table}]"
        lines.append(f"\n**`{head}`**\n\n| key | default | meaning |\n|---|---|---|")
        for key, check, default, doc in spec:
            d = "required" if default is REQUIRED else ("—" if default is None else repr(default))
            opts = getattr(check, "options", None)
            extra = f" One of {', '.join(map(repr, opts))}." if opts else ""
            lines.append(f"| `{key}` | {d} | {doc}{extra} |")
    return "\n".join(lines) + "\n"
