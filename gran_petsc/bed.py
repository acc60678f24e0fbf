"""The particle bed: positions, radii, species; read, validated and written.

Global particle order (the ``gid``) is the order of the bed file; every output uses it.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gran_petsc.errors import UserError
from gran_petsc.scene import MAX_PARTICLES



@dataclass
class Bed:
    x: np.ndarray        # [n, 3] centres (mm)
    r: np.ndarray        # [n] radii (mm)
    species: np.ndarray  # [n] int, index into Scene.materials

    @property
    def n(self) -> int:
        return len(self.r)

    def solid_volume(self) -> float:
        return float(np.sum(4.0 / 3.0 * math.pi * self.r**3))


def _fail(path, line, msg):
    raise UserError(f"{path}:{line}: {msg}")


def _parse_rows(path: Path, ncol: int, lines: list[str]) -> np.ndarray:
    """Slow, line-by-line parse: only used to locate the error np.loadtxt hit."""
    data = np.empty((len(lines), ncol))
    for k, (lineno, line) in enumerate(lines):
        row = next(csv.reader([line]))
        if len(row) != ncol:
            _fail(path, lineno, f"expected {ncol} columns, got {len(row)}")
        try:
            data[k] = [float(c) for c in row]
        except ValueError:
            _fail(path, lineno, f"non-numeric value in {line.strip()!r}")
    return data


def read_csv(path: Path, n_species: int) -> Bed:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"bed file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read bed file {path}: {e}") from None
    lines = [(k, ln) for k, ln in enumerate(text.splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise UserError(f"{path}: empty bed file; expected a header x,y,z,r[,species] and rows")
    hline, head = lines[0]
    header = [h.strip().lower() for h in head.split(",")]
    if header[:4] != ["x", "y", "z", "r"] or header[4:] not in ([], ["species"]):
        _fail(path, hline, f"header must be x,y,z,r or x,y,z,r,species; got {head.strip()!r}")
    body = lines[1:]
    if not body:
        raise UserError(f"{path}: no particles (only a header)")
    if len(body) > MAX_PARTICLES:
        raise UserError(f"{path}: {len(body)} particles exceed the limit {MAX_PARTICLES}")
    ncol = len(header)
    try:
        data = np.loadtxt([ln for _, ln in body], delimiter=",", ndmin=2)
        if data.shape[1] != ncol:
            raise ValueError
    except ValueError:
        data = _parse_rows(path, ncol, body)
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        _fail(path, body[int(np.argmax(bad))][0], "NaN or infinite value")
    species = np.zeros(len(data), dtype=np.int64)
    if ncol == 5:
        s = data[:, 4]
        badsp = (s != np.round(s)) | (s < 0) | (s >= n_species)
        if badsp.any():
            _fail(path, body[int(np.argmax(badsp))][0],
                  f"species must be an integer in 0..{n_species - 1} (index into [[species]])")
        species = s.astype(np.int64)
    bed = Bed(x=np.ascontiguousarray(data[:, :3]), r=data[:, 3].copy(), species=species)
    bad = bed.r <= 0
    if bad.any():
        _fail(path, body[int(np.argmax(bad))][0], f"radius must be > 0, got {bed.r[bad][0]}")
    return bed


def read_h5(path: Path, n_species: int) -> Bed:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            x, r = f["bed/x"][...], f["bed/r"][...]
            species = f["bed/species"][...] if "bed/species" in f else np.zeros(len(r), int)
    except (OSError, KeyError) as e:
        raise UserError(f"{path}: not a gran-petsc bed file (needs /bed/x, /bed/r): {e}") from None
    if x.ndim != 2 or x.shape[1] != 3 or r.shape != (len(x),) or species.shape != r.shape:
        raise UserError(f"{path}: /bed/x must be [n,3] and /bed/r, /bed/species [n]")
    if not (np.isfinite(x).all() and np.isfinite(r).all()) or (r <= 0).any():
        raise UserError(f"{path}: positions must be finite and radii > 0")
    if ((species < 0) | (species >= n_species)).any():
        raise UserError(f"{path}: species must be in 0..{n_species - 1}")
    return Bed(x=np.asarray(x, float), r=np.asarray(r, float), species=species.astype(np.int64))


def read_bed(path, n_species: int = 1) -> Bed:
    path = Path(path)
    if path.suffix.lower() in (".h5", ".hdf5"):
        return read_h5(path, n_species)
    return read_csv(path, n_species)


def write_csv(bed: Bed, path, attrs: dict | None = None) -> None:
    """Write atomically (temp file + rename): a bed file is never half-written.
    attrs become '# key = value' comment lines (ignored when the file is read)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    data = np.column_stack([bed.x, bed.r, bed.species])
    with open(tmp, "w") as fh:
        for k, v in (attrs or {}).items():
            fh.write(f"# {k} = {v!r}\n")
        fh.write("x,y,z,r,species\n")
        np.savetxt(fh, data, delimiter=",", fmt=["%.17g"] * 4 + ["%d"])
    tmp.replace(path)


def write_h5(bed: Bed, path, attrs: dict | None = None) -> None:
    import h5py

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        g = f.create_group("bed")
        g["x"], g["r"], g["species"] = bed.x, bed.r, bed.species
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
    tmp.replace(path)


def write_bed(bed: Bed, path, attrs: dict | None = None) -> None:
    if Path(path).suffix.lower() in (".h5", ".hdf5"):
        write_h5(bed, path, attrs)
    else:
        write_csv(bed, path, attrs)
