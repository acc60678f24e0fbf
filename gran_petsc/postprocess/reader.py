"""Read a gran-petsc result directory (summary.csv + results.h5), one step at a time.

Nothing here depends on the number of ranks that wrote the result: particle arrays are in
global (gid) order and contacts are used as an unordered set.  Steps are opened lazily
(``Run.iter_steps``) so only one step's arrays are in memory at a time.
"""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gran_petsc.errors import UserError


class PostprocessError(UserError):
    """A problem with the input of the postprocessor: printed as one line."""


SUMMARY_FLOATS = ["rho", "p_top", "p_bottom", "p_wall", "z_mean", "n_pp", "n_pw",
                  "newton_its", "residual", "seconds"]


@dataclass
class Wall:
    name: str
    kind: str            # "plane" | "cylinder"
    direction: np.ndarray  # plane: inward normal; cylinder: unit axis
    radius: float        # cylinder radius (NaN for planes)


@dataclass
class Step:
    """Arrays of one load step (contacts as an unordered set)."""

    step: int
    rho: float
    x: np.ndarray
    rattler: np.ndarray | None
    wall_point: np.ndarray
    wall_force: np.ndarray
    contacts: dict | None  # i, j, force, overlap, gamma_nl, radius, normal (None if absent)


@dataclass
class Run:
    path: Path
    label: str
    scene_text: str
    scene: dict
    model: str
    summary: dict
    n: int = 0
    radius: np.ndarray | None = None
    species: np.ndarray | None = None
    E: np.ndarray | None = None
    nu: np.ndarray | None = None
    walls: list = field(default_factory=list)
    die: dict | None = None
    step_keys: list = field(default_factory=list)  # sorted step numbers present in results.h5
    notes: list = field(default_factory=list)

    @property
    def h5_path(self):
        return self.path / "results.h5"

    @property
    def has_steps(self):
        return bool(self.step_keys)

    @property
    def mean_radius(self):
        return float(np.mean(self.radius)) if self.radius is not None and len(self.radius) \
            else float("nan")

    @property
    def E0(self):
        return float(self.E[0]) if self.E is not None and len(self.E) else float("nan")

    @property
    def nu0(self):
        return float(self.nu[0]) if self.nu is not None and len(self.nu) else float("nan")

    def rho_of_step(self, k):
        st = self.summary.get("step")
        if st is not None:
            hit = np.nonzero(st == k)[0]
            if len(hit):
                return float(self.summary["rho"][hit[0]])
        return float("nan")

    def step_rhos(self):
        """rho of every stored step (from summary.csv, else from the step attributes)."""
        out = []
        for k in self.step_keys:
            r = self.rho_of_step(k)
            if not math.isfinite(r):
                r = self._attr_rho(k)
            out.append(r)
        return np.array(out, float)

    def _attr_rho(self, k):
        import h5py

        try:
            with h5py.File(self.h5_path, "r") as f:
                return float(f["steps"][str(k)].attrs.get("rho", np.nan))
        except (OSError, KeyError):
            return float("nan")

    def iter_steps(self, keys=None, contacts=True):
        """Yield :class:`Step` objects for the given (default: all) step numbers, one at a
        time; unreadable or incomplete steps are skipped with a note."""
        import h5py

        keys = self.step_keys if keys is None else keys
        if not keys:
            return
        with h5py.File(self.h5_path, "r") as f:
            g = f["steps"]
            for k in keys:
                try:
                    s = g[str(k)]
                    if not int(s.attrs.get("complete", 1)):
                        self.notes.append(f"step {k}: incomplete, skipped")
                        continue
                    yield self._read_step(k, s, contacts)
                except (KeyError, OSError) as e:
                    self.notes.append(f"step {k}: unreadable ({_short(e)}), skipped")
                    continue

    def _read_step(self, k, s, contacts):
        rho = self.rho_of_step(k)
        if not math.isfinite(rho):
            rho = float(s.attrs.get("rho", np.nan))
        x = s["particles/x"][...]
        ratt = s["particles/rattler"][...] if "particles/rattler" in s else None
        wp = s["walls/point"][...] if "walls/point" in s else np.zeros((len(self.walls), 3))
        wf = s["walls/force"][...] if "walls/force" in s else np.zeros((len(self.walls), 3))
        con = None
        if contacts and "contacts" in s and "i" in s["contacts"]:
            c = s["contacts"]
            con = {name: c[name][...] for name in
                   ("i", "j", "force", "overlap", "gamma_nl", "radius", "normal")
                   if name in c}
            if "gamma_nl" not in con:
                con["gamma_nl"] = np.zeros(len(con["i"]))
        return Step(step=int(k), rho=rho, x=x, rattler=ratt, wall_point=wp, wall_force=wf,
                    contacts=con)


def _short(e):
    s = str(e).strip().splitlines()
    return s[0] if s else type(e).__name__


def read_summary(path: Path) -> dict:
    """summary.csv as a dict of float arrays (NaN for empty cells)."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as e:
        raise PostprocessError(f"{path}: cannot read ({e.strerror})") from None
    except csv.Error as e:
        raise PostprocessError(f"{path}: not a valid CSV file ({e})") from None
    if rows and ("step" not in rows[0] or "rho" not in rows[0]):
        raise PostprocessError(f"{path}: not a gran-petsc summary (needs columns step, rho)")

    def val(v):
        try:
            return float(v) if v not in (None, "") else math.nan
        except ValueError:
            return math.nan

    out = {"step": np.array([val(r.get("step")) for r in rows])}
    for c in SUMMARY_FLOATS:
        out[c] = np.array([val(r.get(c)) for r in rows])
    return out


def _model_of(scene: dict) -> str:
    m = scene.get("model", {}) if isinstance(scene, dict) else {}
    c = m.get("contact", "hertz") if isinstance(m, dict) else "hertz"
    return c if c in ("hertz", "nonlocal", "auto") else "hertz"


def open_run(path, label=None) -> Run:
    """Open and validate a result directory; raises PostprocessError with a one-line reason."""
    import h5py

    p = Path(path)
    if not p.exists():
        raise PostprocessError(f"{p}: no such directory")
    if not p.is_dir():
        raise PostprocessError(f"{p}: not a directory (give a gran-petsc result directory)")
    summ_p, h5_p = p / "summary.csv", p / "results.h5"
    if not summ_p.exists() and not h5_p.exists():
        raise PostprocessError(f"{p}: not a gran-petsc result directory "
                               "(no summary.csv or results.h5)")
    summary = read_summary(summ_p) if summ_p.exists() else {"step": np.array([]),
                                                             **{c: np.array([])
                                                                for c in SUMMARY_FLOATS}}
    scene_text = ""
    run = Run(path=p, label=label or p.name, scene_text="", scene={}, model="hertz",
              summary=summary)
    if h5_p.exists():
        try:
            f = h5py.File(h5_p, "r")
        except OSError as e:
            raise PostprocessError(f"{h5_p}: cannot open as HDF5 ({_short(e)})") from None
        with f:
            if "gran-petsc" not in str(f.attrs.get("format", "")):
                raise PostprocessError(f"{h5_p}: not a gran-petsc results file "
                                       "(missing format attribute)")
            try:
                scene_text = str(f.attrs.get("scene", ""))
                run.n = int(f.attrs.get("n_particles", 0))
                run.radius = f["particles/radius"][...].astype(float)
                run.species = (f["particles/species"][...].astype(int)
                               if "particles/species" in f else np.zeros(run.n, int))
                run.E = np.atleast_1d(f["materials/E"][...]).astype(float)
                run.nu = np.atleast_1d(f["materials/nu"][...]).astype(float)
                wg = f["walls"]
                names = [str(v) for v in wg.attrs.get("names", [])]
                types = [str(v) for v in wg.attrs.get("types", [])]
                direc = wg["direction"][...].reshape(-1, 3) if "direction" in wg \
                    else np.zeros((0, 3))
                wrad = wg["radius"][...] if "radius" in wg else np.full(len(types), np.nan)
                for k, t in enumerate(types):
                    d = np.asarray(direc[k], float)
                    nrm = np.linalg.norm(d)
                    run.walls.append(Wall(names[k] if k < len(names) else f"wall{k}", t,
                                          d / nrm if nrm > 0 else d, float(wrad[k])))
                if "die" in f:
                    da = f["die"].attrs
                    run.die = {"radius": float(da.get("radius", np.nan)),
                               "center": np.asarray(da.get("center", [0.0, 0.0]), float),
                               "bottom": float(da.get("bottom", np.nan))}
                keys = []
                if "steps" in f:
                    for k in f["steps"].keys():
                        try:
                            keys.append(int(k))
                        except ValueError:
                            pass
                run.step_keys = sorted(keys)
            except KeyError as e:
                raise PostprocessError(f"{h5_p}: missing dataset ({_short(e)})") from None
    else:
        run.notes.append("no results.h5: only the pressures (summary.csv) are analysed")
        sp = p / "scene.toml"
        if sp.exists():
            scene_text = sp.read_text(errors="replace")
    run.scene_text = scene_text
    try:
        run.scene = tomllib.loads(scene_text) if scene_text else {}
    except tomllib.TOMLDecodeError:
        run.scene = {}
        run.notes.append("scene text is not valid TOML: model assumed hertz")
    run.model = _model_of(run.scene)
    if run.E is None:
        mat = run.scene.get("material", {})
        if "E" in mat and "nu" in mat:
            run.E, run.nu = np.array([float(mat["E"])]), np.array([float(mat["nu"])])
    if len(run.summary["rho"]) == 0 and not run.step_keys:
        raise PostprocessError(f"{p}: the run holds no load step yet (empty summary.csv, "
                               "no steps in results.h5)")
    return run


def describe(run: Run) -> str:
    nu = run.nu0
    return f"{run.label} ({run.model}, nu={nu:.3g})" if math.isfinite(nu) else \
        f"{run.label} ({run.model})"
