"""results.xdmf: an XDMF 3 description of a result directory, for ParaView / VisIt.

``write_xdmf(out_dir, steps)`` writes ``out_dir/results.xdmf`` (atomically: temporary file +
``os.replace``).  Every array is referenced by relative path
(``steps/step_000012.h5:/particles/x``), so the directory can be moved as a whole.

Layout: the Domain holds one temporal collection per block (GridType="Collection"
CollectionType="Temporal"), each with one Uniform grid per step carrying its <Time>.  (A
single temporal collection of per-step spatial collections is also valid XDMF, but
ParaView 5.11's "XDMF Reader" then names the blocks "particles[4]" etc. - the name changes
with time, so block selections break - and the Xdmf3 readers merge a spatial collection into
one unnamed multi-piece dataset.)  With this layout "XDMF Reader" gives four named blocks
and "Xdmf3ReaderT" four blocks in the same order.

Time value = the step's relative density ``rho`` when every listed step has a finite rho
and they strictly increase, else the step number (for all steps, so that the time axis stays
monotonic).  <Information Name="time"> says which; each grid carries
<Information Name="step" Value="k"/>.

Blocks (each step has a grid in each, except contacts when the step file has none):

  particles     N points (Polyvertex cells), point data: radius, species, coordination,
                force_sum, rattler, fbar_max, displacement (vector)
  contacts      one 2-point line per contact row of the step file (row k = cell k), cell
                data: force, fbar, radius, overlap, gamma_nl, type (0 = particle-particle,
                1 = particle-wall), i, j.  A particle-particle line joins the centres of i
                and j, a particle-wall line joins the centre of i to its contact point.
  walls_lines   outline of cylindrical walls (circles at both ends + 8 generators),
                cell data: wall (index into /walls of results.h5)
  walls_planes  plane walls as quads (a disc of quads for a plane perpendicular to a
                cylinder axis, e.g. a punch; a rectangle covering the bed otherwise),
                cell data: wall, wall_force (vector: total force of the particles on the
                wall)

The solver's step files stay untouched: derived arrays (contact line geometry, Polyvertex
connectivity, wall geometry, fbar_max) go to a side file ``steps/step_<k>_xdmf.h5`` written
atomically next to each step file.  A side file is rebuilt when its step file changed
(size / mtime) or the reference step (the first listed; it fixes the axial extent drawn for
a cylinder, i.e. the die height) differs, so ``write_xdmf`` can be re-run at any time, e.g.
``write_xdmf(d, read_steps(d))`` for an old result directory.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

SIDE_VERSION = 1
XDMF_NAME = "results.xdmf"
_STEP_RE = re.compile(r"^step_(\d+)\.h5$")
_CIRCLE = 64          # segments of a cylinder's end circles
_GENERATORS = 8       # straight lines along a cylinder
_DISC = 32            # segments of a punch disc (even)

# in-process cache: step file path -> (stat key, ref step, meta)
_META: dict[str, tuple] = {}


def _h5():
    import h5py

    return h5py


def step_file(out_dir: Path, k: int) -> Path:
    return Path(out_dir) / "steps" / f"step_{k:06d}.h5"


def side_file(out_dir: Path, k: int) -> Path:
    return Path(out_dir) / "steps" / f"step_{k:06d}_xdmf.h5"


def read_steps(out_dir) -> list[int]:
    """Step numbers with a complete step file, ascending (from results.h5 /steps, or the
    steps/ folder when results.h5 is missing)."""
    out_dir = Path(out_dir)
    ks = set()
    master = out_dir / "results.h5"
    if master.exists():
        h5py = _h5()
        with h5py.File(master, "r") as f:
            if "steps" in f:
                ks = {int(k) for k in f["steps"].keys()}
    else:
        for p in (out_dir / "steps").glob("step_*.h5"):
            m = _STEP_RE.match(p.name)
            if m:
                ks.add(int(m.group(1)))
    return sorted(k for k in ks if _complete(step_file(out_dir, k)))


def _complete(path: Path) -> bool:
    if not path.exists():
        return False
    try:
        with _h5().File(path, "r") as f:
            return int(f.attrs.get("complete", 0)) == 1
    except OSError:
        return False


def _stat_key(path: Path):
    st = path.stat()
    return (st.st_size, st.st_mtime_ns)


# ---------------------------------------------------------------------------- master
def _read_master(out_dir: Path) -> dict:
    h5py = _h5()
    m = {"radius": None, "species": None, "walls": [], "die": None}
    path = out_dir / "results.h5"
    if not path.exists():
        return m
    with h5py.File(path, "r") as f:
        if "particles/radius" in f:
            m["radius"] = f["particles/radius"].dtype
            m["n"] = f["particles/radius"].shape[0]
        if "particles/species" in f:
            m["species"] = f["particles/species"].dtype
        if "walls" in f and "direction" in f["walls"]:
            w = f["walls"]
            types = [t.decode() if isinstance(t, bytes) else str(t) for t in w.attrs["types"]]
            names = [t.decode() if isinstance(t, bytes) else str(t) for t in w.attrs["names"]]
            d = w["direction"][()]
            r = w["radius"][()]
            m["walls"] = [dict(name=names[k], type=types[k], direction=np.asarray(d[k], float),
                               radius=float(r[k])) for k in range(len(types))]
        if "die" in f:
            m["die"] = {k: np.asarray(v) for k, v in f["die"].attrs.items()}
    return m


# ---------------------------------------------------------------------------- geometry
def _basis(n):
    n = n / np.linalg.norm(n)
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _axial_range(axis, origin, x, r, walls, points):
    """Extent along a cylinder axis: between the planes perpendicular to it (punches) when
    there are two or more, else the particles' extent (joined with any such plane)."""
    ts = [float((p - origin) @ axis) for w, p in zip(walls, points)
          if w["type"] == "plane" and abs(abs(w["direction"] @ axis) - 1) < 1e-6]
    if len(ts) >= 2:
        return min(ts), max(ts)
    t = (x - origin) @ axis
    return min([float(np.min(t - r))] + ts), max([float(np.max(t + r))] + ts)


def wall_geometry(walls, points, x, r, ref=None):
    """Points, outline segments and quads for the walls of one step.

    walls: master wall records; points: /walls/point of the step; x, r: particles.
    ref: (points, x) of the reference step; the cylinder extent is the union of both.
    Returns dict of arrays (points [P,3], lines [L,2], line_wall [L], quads [Q,4],
    quad_wall [Q]); the walls' force per quad goes to quad_force.
    """
    pts, lines, lwall, quads, qwall = [], [], [], [], []

    def add(p):
        pts.append(np.asarray(p, float))
        return len(pts) - 1

    cyl = [(k, w) for k, w in enumerate(walls) if w["type"] == "cylinder"]
    for k, w in enumerate(walls):
        p0 = np.asarray(points[k], float)
        if w["type"] == "cylinder":
            a = w["direction"] / np.linalg.norm(w["direction"])
            lo, hi = _axial_range(a, p0, x, r, walls, points)
            if ref is not None:
                rlo, rhi = _axial_range(a, p0, ref[1], r, walls, ref[0])
                lo, hi = min(lo, rlo), max(hi, rhi)
            u, v = _basis(a)
            R = w["radius"]
            th = 2 * np.pi * np.arange(_CIRCLE) / _CIRCLE
            ring = [[add(p0 + t * a + R * (math.cos(q) * u + math.sin(q) * v)) for q in th]
                    for t in (lo, hi)]
            for rg in ring:
                for s in range(_CIRCLE):
                    lines.append((rg[s], rg[(s + 1) % _CIRCLE]))
                    lwall.append(k)
            for g in range(_GENERATORS):
                s = g * _CIRCLE // _GENERATORS
                lines.append((ring[0][s], ring[1][s]))
                lwall.append(k)
        else:
            n = w["direction"] / np.linalg.norm(w["direction"])
            u, v = _basis(n)
            disc = None
            for kc, wc in cyl:
                ac = wc["direction"] / np.linalg.norm(wc["direction"])
                if abs(abs(ac @ n) - 1) < 1e-6:
                    pc = np.asarray(points[kc], float)
                    centre = pc + ((p0 - pc) @ ac) * ac       # axis meets the plane
                    disc = (centre, wc["radius"])
                    break
            if disc is not None:
                centre, R = disc
                c = add(centre)
                th = 2 * np.pi * np.arange(_DISC) / _DISC
                rim = [add(centre + R * (math.cos(q) * u + math.sin(q) * v)) for q in th]
                for s in range(0, _DISC, 2):
                    quads.append((c, rim[s], rim[s + 1], rim[(s + 2) % _DISC]))
                    qwall.append(k)
            else:
                lo, hi = np.min(x - r[:, None], 0), np.max(x + r[:, None], 0)
                corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1])
                                    for c in (lo[2], hi[2])])
                cu, cv = (corners - p0) @ u, (corners - p0) @ v
                mu, mv = 0.05 * (cu.max() - cu.min()), 0.05 * (cv.max() - cv.min())
                q = [add(p0 + a_ * u + b_ * v) for a_, b_ in
                     ((cu.min() - mu, cv.min() - mv), (cu.max() + mu, cv.min() - mv),
                      (cu.max() + mu, cv.max() + mv), (cu.min() - mu, cv.max() + mv))]
                quads.append(tuple(q))
                qwall.append(k)
    return {"points": np.array(pts, float).reshape(-1, 3),
            "lines": np.array(lines, np.int32).reshape(-1, 2),
            "line_wall": np.array(lwall, np.int32),
            "quads": np.array(quads, np.int32).reshape(-1, 4),
            "quad_wall": np.array(qwall, np.int32)}


def contact_segments(x, ci, cj, cpoint):
    """[M,2,3] end points of the contact lines: particle-particle (cj >= 0) from x[i] to
    x[j], particle-wall (cj = -1 - w) from x[i] to the contact point on the wall."""
    pp = cj >= 0
    b = np.where(pp[:, None], x[np.where(pp, cj, 0)], cpoint)
    return np.stack([x[ci], b], 1)


# ---------------------------------------------------------------------------- side files
def _build_side(out_dir: Path, k: int, ref_k: int, master: dict):
    """Write steps/step_<k>_xdmf.h5 (atomically) from the step file."""
    h5py = _h5()
    src = step_file(out_dir, k)
    key = _stat_key(src)
    with h5py.File(src, "r") as f:
        x = f["particles/x"][()]
        wpoints = f["walls/point"][()] if "walls/point" in f else np.zeros((0, 3))
        wforce = f["walls/force"][()] if "walls/force" in f else None
        has_c = "contacts/i" in f
        if has_c:
            ci, cj = f["contacts/i"][()], f["contacts/j"][()]
            cpoint = f["contacts/point"][()]
            fbar = f["contacts/fbar"][()] if "contacts/fbar" in f else np.zeros(len(ci))
    n = len(x)
    r = np.zeros(n)
    with h5py.File(out_dir / "results.h5", "r") as f:
        if "particles/radius" in f:
            r = f["particles/radius"][()]
    ref = None
    if ref_k != k and _complete(step_file(out_dir, ref_k)):
        with h5py.File(step_file(out_dir, ref_k), "r") as f:
            ref = (f["walls/point"][()] if "walls/point" in f else np.zeros((0, 3)),
                   f["particles/x"][()])
    walls = master["walls"] if len(master["walls"]) == len(wpoints) else []
    wg = wall_geometry(walls, wpoints, x, r, ref)

    side = side_file(out_dir, k)
    tmp = side.with_name("." + side.name + ".tmp")
    with h5py.File(tmp, "w") as g:

        def put(name, v):
            v = np.asarray(v)
            big = v.size >= 1024            # compress (cheap; the index arrays shrink ~20x)
            g.create_dataset(name, data=v, **({"compression": "gzip", "compression_opts": 1,
                                              "shuffle": True} if big else {}))

        g.attrs["version"] = SIDE_VERSION
        g.attrs["source_size"], g.attrs["source_mtime_ns"] = key
        g.attrs["ref_step"] = ref_k
        put("particles/vertex", np.arange(n, dtype=np.int32))
        fmax = np.zeros(n)
        if has_c:
            m = len(ci)
            pp = cj >= 0
            put("contacts/points", contact_segments(x, ci, cj, cpoint).reshape(-1, 3))
            put("contacts/cells", np.arange(2 * m, dtype=np.int32).reshape(m, 2))
            put("contacts/type", (~pp).astype(np.uint8))
            np.maximum.at(fmax, ci, fbar)
            np.maximum.at(fmax, cj[pp], fbar[pp])
        put("particles/fbar_max", fmax)
        for name, v in wg.items():
            put("walls/" + name, v)
        if wforce is not None and len(wg["quad_wall"]):
            put("walls/quad_force", wforce[wg["quad_wall"]])
    os.replace(tmp, side)
    return key


def _side_ok(side: Path, key, ref_k) -> bool:
    if not side.exists():
        return False
    try:
        with _h5().File(side, "r") as g:
            a = g.attrs
            return (int(a.get("version", -1)) == SIDE_VERSION
                    and (int(a["source_size"]), int(a["source_mtime_ns"])) == key
                    and int(a["ref_step"]) == ref_k)
    except (OSError, KeyError):
        return False


def _step_meta(out_dir: Path, k: int, ref_k: int, master: dict) -> dict | None:
    """Shapes / dtypes / attrs of one step (building its side file when needed)."""
    src = step_file(out_dir, k)
    if not src.exists():
        return None
    key = _stat_key(src)
    side = side_file(out_dir, k)
    cached = _META.get(str(src))
    if cached and cached[0] == key and cached[1] == ref_k and side.exists():
        return cached[2]
    h5py = _h5()
    with h5py.File(src, "r") as f:
        if int(f.attrs.get("complete", 0)) != 1:
            return None
        meta = {"step": k, "rho": float(f.attrs.get("rho", float("nan"))), "datasets": {}}
        for grp in ("particles", "contacts", "walls"):
            if grp in f:
                for name, d in f[grp].items():
                    meta["datasets"][f"{grp}/{name}"] = (d.shape, d.dtype)
    if not _side_ok(side, key, ref_k):
        _build_side(out_dir, k, ref_k, master)
    with h5py.File(side, "r") as g:
        meta["side"] = {}

        def visit(name, d):
            if isinstance(d, h5py.Dataset):
                meta["side"][name] = (d.shape, d.dtype)
        g.visititems(visit)
    _META[str(src)] = (key, ref_k, meta)
    return meta


# ---------------------------------------------------------------------------- XML
def _ntype(dtype):
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return "Float", dtype.itemsize
    if dtype.kind == "u":
        return ("UChar" if dtype.itemsize == 1 else "UInt"), dtype.itemsize
    if dtype.kind == "b":
        return "UChar", 1
    return ("Char" if dtype.itemsize == 1 else "Int"), dtype.itemsize


def _item(path, shape, dtype, ind):
    nt, prec = _ntype(dtype)
    dims = " ".join(str(s) for s in shape)
    return (f'{ind}<DataItem Dimensions="{dims}" NumberType="{nt}" Precision="{prec}" '
            f'Format="HDF">{path}</DataItem>\n')


def _attr(name, center, path, shape, dtype, ind):
    kind = "Vector" if len(shape) == 2 and shape[1] == 3 else "Scalar"
    return (f'{ind}<Attribute Name={quoteattr(name)} AttributeType="{kind}" '
            f'Center="{center}">\n' + _item(path, shape, dtype, ind + "  ")
            + f"{ind}</Attribute>\n")


BLOCKS = ("particles", "contacts", "walls_lines", "walls_planes")


def _grids_xml(meta: dict, master: dict, time: float) -> dict:
    """block name -> the Uniform grid XML of this step (blocks absent from it left out)."""
    k = meta["step"]
    ds, sd = meta["datasets"], meta["side"]
    sf, xf = f"steps/step_{k:06d}.h5", f"steps/step_{k:06d}_xdmf.h5"
    I1, I2, I3 = " " * 6, " " * 8, " " * 10
    grids = {}

    def open_grid(block):
        return [f'{I1}<Grid Name="{block}_{k:06d}" GridType="Uniform">\n',
                f'{I2}<Time Value="{time!r}"/>\n',
                f'{I2}<Information Name="step" Value="{k}"/>\n']

    def topo_geom(out, topo, ncell, per, cells, npts, points, pdtype=np.float64):
        npe = f' NodesPerElement="{per}"' if topo != "Quadrilateral" else ""
        out.append(f'{I2}<Topology TopologyType="{topo}" NumberOfElements="{ncell}"{npe}>\n')
        out.append(_item(cells, (ncell, per) if per > 1 and topo != "Polyvertex" else (ncell,),
                         np.int32, I3))
        out.append(f'{I2}</Topology>\n{I2}<Geometry GeometryType="XYZ">\n')
        out.append(_item(points, (npts, 3), pdtype, I3))
        out.append(f"{I2}</Geometry>\n")

    # particles
    n = ds["particles/x"][0][0]
    out = open_grid("particles")
    topo_geom(out, "Polyvertex", n, 1, f"{xf}:/particles/vertex", n, f"{sf}:/particles/x",
              ds["particles/x"][1])
    if master.get("radius") is not None and master.get("n") == n:
        out.append(_attr("radius", "Node", "results.h5:/particles/radius", (n,),
                         master["radius"], I2))
        if master.get("species") is not None:
            out.append(_attr("species", "Node", "results.h5:/particles/species", (n,),
                             master["species"], I2))
    for src, name in (("contacts", "coordination"), ("force_sum", "force_sum"),
                      ("rattler", "rattler"), ("displacement", "displacement")):
        if f"particles/{src}" in ds:
            sh, dt = ds[f"particles/{src}"]
            out.append(_attr(name, "Node", f"{sf}:/particles/{src}", sh, dt, I2))
    out.append(_attr("fbar_max", "Node", f"{xf}:/particles/fbar_max", (n,), np.float64, I2))
    grids["particles"] = out
    # contacts
    if "contacts/cells" in sd:
        m = sd["contacts/cells"][0][0]
        out = open_grid("contacts")
        if m == 0:
            # no contact at this step: a grid with no cell (on the particle centres), so
            # that ParaView does not keep showing the previous step's contacts
            out.append(f'{I2}<Topology TopologyType="Polyline" NumberOfElements="0" '
                       f'NodesPerElement="2"/>\n')
            out.append(f'{I2}<Geometry GeometryType="XYZ">\n')
            out.append(_item(f"{sf}:/particles/x", (n, 3), ds["particles/x"][1], I3))
            out.append(f"{I2}</Geometry>\n")
        else:
            topo_geom(out, "Polyline", m, 2, f"{xf}:/contacts/cells", 2 * m,
                      f"{xf}:/contacts/points")
            for name in ("force", "fbar", "radius", "overlap", "gamma_nl", "i", "j", "normal"):
                if f"contacts/{name}" in ds:
                    sh, dt = ds[f"contacts/{name}"]
                    out.append(_attr(name, "Cell", f"{sf}:/contacts/{name}", sh, dt, I2))
            out.append(_attr("type", "Cell", f"{xf}:/contacts/type", (m,), np.uint8, I2))
        grids["contacts"] = out
    # walls
    npts = sd.get("walls/points", ((0,),))[0][0]
    for block, cells, topo, per in (("walls_lines", "lines", "Polyline", 2),
                                    ("walls_planes", "quads", "Quadrilateral", 4)):
        nc = sd.get(f"walls/{cells}", ((0,),))[0][0]
        if nc == 0 or npts == 0:
            continue
        out = open_grid(block)
        topo_geom(out, topo, nc, per, f"{xf}:/walls/{cells}", npts, f"{xf}:/walls/points")
        wname = "line_wall" if cells == "lines" else "quad_wall"
        out.append(_attr("wall", "Cell", f"{xf}:/walls/{wname}", (nc,), np.int32, I2))
        if cells == "quads" and "walls/quad_force" in sd:
            out.append(_attr("wall_force", "Cell", f"{xf}:/walls/quad_force", (nc, 3),
                             np.float64, I2))
        grids[block] = out
    return {b: "".join(v) + f"{I1}</Grid>\n" for b, v in grids.items()}


def write_xdmf(out_dir: Path, steps: list[int]) -> None:
    """Write out_dir/results.xdmf describing the listed steps (missing or incomplete step
    files are left out).  Builds/refreshes the side files steps/step_<k>_xdmf.h5."""
    out_dir = Path(out_dir)
    master = _read_master(out_dir)
    steps = sorted({int(k) for k in steps})
    metas = []
    ref_k = steps[0] if steps else 0
    for k in steps:
        meta = _step_meta(out_dir, k, ref_k, master)
        if meta is None:
            warnings.warn(f"write_xdmf: step {k} has no complete step file; left out")
            continue
        metas.append(meta)
    rhos = [m["rho"] for m in metas]
    use_rho = (all(math.isfinite(r_) for r_ in rhos)
               and all(b > a for a, b in zip(rhos, rhos[1:])))
    per_block = {b: [] for b in BLOCKS}
    for m in metas:
        for b, xml in _grids_xml(m, master, m["rho"] if use_rho else float(m["step"])).items():
            per_block[b].append(xml)
    parts = ['<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
             '<Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">\n  <Domain>\n'
             f'    <Information Name="time" Value="{"rho" if use_rho else "step"}"/>\n'
             f'    <Information Name="steps" Value="{" ".join(str(m["step"]) for m in metas)}"/>\n']
    for b in BLOCKS:
        if per_block[b]:
            parts.append(f'    <Grid Name="{b}" GridType="Collection" '
                         'CollectionType="Temporal">\n')
            parts.extend(per_block[b])
            parts.append("    </Grid>\n")
    parts.append("  </Domain>\n</Xdmf>\n")
    text = "".join(parts)
    path = out_dir / XDMF_NAME
    tmp = out_dir / ("." + XDMF_NAME + ".tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
