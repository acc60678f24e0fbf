"""VTU export of a result directory with meshio (which cannot read our XDMF: it references
several HDF5 files and changes its mesh with time).

``export_vtu(result_dir, out_dir, steps=None)`` writes, per stored load step k,

  out_dir/particles_<k>.vtu   N vertex cells at the particle centres; point data radius,
                              species, coordination, force_sum, rattler, displacement [N,3]
  out_dir/contacts_<k>.vtu    one line cell per contact row of the step file (cell c = row c),
                              2 points per line (particle-particle: centre i -> centre j;
                              particle-wall: centre i -> contact point on the wall); cell
                              data force, fbar, radius, overlap, gamma_nl, type (0 = pp,
                              1 = pw), i, j, normal [M,3]

(k zero-padded to 6 digits) plus ``particles.pvd`` and ``contacts.pvd``, time series for
ParaView with the same time values as results.xdmf (rho, or the step number).  Files are
written under a temporary name and renamed into place.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from gran_petsc.xdmf import contact_segments, read_steps, step_file

PARTICLE_ARRAYS = {"contacts": "coordination", "force_sum": "force_sum",
                   "rattler": "rattler", "displacement": "displacement"}
CONTACT_ARRAYS = ("force", "fbar", "radius", "overlap", "gamma_nl", "i", "j", "normal")


def _meshio():
    import meshio

    return meshio


def _write(mesh, path: Path):
    tmp = path.with_name("." + path.name + ".tmp")
    _meshio().write(str(tmp), mesh, file_format="vtu")
    os.replace(tmp, path)


def step_meshes(result_dir, k):
    """(particles Mesh, contacts Mesh or None, rho) of stored step k."""
    import h5py

    meshio = _meshio()
    result_dir = Path(result_dir)
    with h5py.File(result_dir / "results.h5", "r") as f:
        radius = f["particles/radius"][()] if "particles/radius" in f else None
        species = f["particles/species"][()] if "particles/species" in f else None
    with h5py.File(step_file(result_dir, k), "r") as f:
        rho = float(f.attrs.get("rho", float("nan")))
        x = f["particles/x"][()]
        n = len(x)
        pdata = {}
        if radius is not None and len(radius) == n:
            pdata["radius"] = radius
            if species is not None:
                pdata["species"] = species
        for src, name in PARTICLE_ARRAYS.items():
            if f"particles/{src}" in f:
                pdata[name] = f[f"particles/{src}"][()]
        particles = meshio.Mesh(x, [("vertex", np.arange(n).reshape(-1, 1))], point_data=pdata)
        contacts = None
        if "contacts/i" in f:
            ci, cj = f["contacts/i"][()], f["contacts/j"][()]
            m = len(ci)
            seg = contact_segments(x, ci, cj, f["contacts/point"][()]).reshape(-1, 3)
            cdata = {name: [f[f"contacts/{name}"][()]] for name in CONTACT_ARRAYS
                     if f"contacts/{name}" in f}
            cdata["type"] = [(cj < 0).astype(np.uint8)]
            contacts = meshio.Mesh(seg, [("line", np.arange(2 * m).reshape(m, 2))],
                                   cell_data=cdata)
    return particles, contacts, rho


def _pvd(path: Path, entries):
    body = "".join(f'    <DataSet timestep="{t!r}" part="0" file="{name}"/>\n'
                   for t, name in entries)
    text = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
            f"  <Collection>\n{body}  </Collection>\n</VTKFile>\n")
    tmp = path.with_name("." + path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def export_vtu(result_dir, out_dir, steps=None) -> list[Path]:
    """Write particles_<k>.vtu / contacts_<k>.vtu for the given steps (default: all stored)
    and the .pvd time series; returns the files written."""
    result_dir, out_dir = Path(result_dir), Path(out_dir)
    all_steps = read_steps(result_dir)
    steps = all_steps if steps is None else sorted({int(k) for k in steps})
    missing = [k for k in steps if k not in all_steps]
    if missing:
        from gran_petsc.errors import UserError

        have = f"{all_steps[0]}..{all_steps[-1]}" if all_steps else "none"
        raise UserError(f"export: {result_dir}: no stored step {missing[0]}; stored: {have}")
    out_dir.mkdir(parents=True, exist_ok=True)
    written, series = [], {"particles": [], "contacts": []}
    rhos = []
    for k in steps:
        particles, contacts, rho = step_meshes(result_dir, k)
        rhos.append(rho)
        for what, mesh in (("particles", particles), ("contacts", contacts)):
            if mesh is None:
                continue
            path = out_dir / f"{what}_{k:06d}.vtu"
            _write(mesh, path)
            written.append(path)
            series[what].append((k, path.name))
    use_rho = (all(math.isfinite(r) for r in rhos)
               and all(b > a for a, b in zip(rhos, rhos[1:])))
    tval = dict(zip(steps, rhos if use_rho else [float(k) for k in steps]))
    for what, entries in series.items():
        if entries:
            path = out_dir / f"{what}.pvd"
            _pvd(path, [(tval[k], name) for k, name in entries])
            written.append(path)
    return written


def read_step_meshio(out_dir, k, what="particles"):
    """meshio.Mesh of an exported step (what = "particles" or "contacts")."""
    if what not in ("particles", "contacts"):
        raise ValueError(f"what={what!r}: expected 'particles' or 'contacts'")
    return _meshio().read(str(Path(out_dir) / f"{what}_{int(k):06d}.vtu"))
