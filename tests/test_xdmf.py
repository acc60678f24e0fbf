"""results.xdmf (XDMF for ParaView), the Fig. 8 render and the VTU export.

One small run (the committed 500-sphere bed, 3 load steps) is shared by all tests.  The
ParaView tests need pvbatch and xvfb-run (apt-get install paraview python3-paraview xvfb
xauth); they are skipped, with that reason, when those are missing.
"""

import json
import shutil
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import bed500_scene, gran
from gran_petsc.xdmf import BLOCKS, read_steps, side_file, step_file, write_xdmf

SCENE = bed500_scene(0.64, 3)

HAVE_PARAVIEW = shutil.which("pvbatch") is not None and shutil.which("xvfb-run") is not None
needs_paraview = pytest.mark.skipif(
    not HAVE_PARAVIEW, reason="ParaView not installed (no pvbatch / xvfb-run): "
                              "apt-get install paraview python3-paraview xvfb xauth")


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    d = tmp_path_factory.mktemp("xdmf")
    (d / "scene.toml").write_text(SCENE)
    gran("run", d / "scene.toml", "--out", d / "out", "--overwrite", "-gran_max_it", "1000")
    out = d / "out"
    write_xdmf(out, read_steps(out))
    return out


def load(out, k):
    with h5py.File(step_file(out, k), "r") as f:
        s = {name: f[name][()] for name in
             ("particles/x", "contacts/i", "contacts/j", "contacts/fbar", "contacts/point",
              "walls/point")}
        s["rho"] = float(f.attrs["rho"])
    with h5py.File(side_file(out, k), "r") as g:
        s.update({"side/" + name: g[name][()] for name in
                  ("contacts/points", "contacts/cells", "contacts/type", "particles/fbar_max",
                   "particles/vertex", "walls/points", "walls/lines", "walls/quads",
                   "walls/quad_wall")})
    return s


def grids(out):
    """{block: [(time, step, grid element)]} of results.xdmf."""
    dom = ET.parse(out / "results.xdmf").getroot().find("Domain")
    res = {}
    for coll in dom.findall("Grid"):
        assert coll.get("GridType") == "Collection" and coll.get("CollectionType") == "Temporal"
        res[coll.get("Name")] = [
            (float(g.find("Time").get("Value")),
             int(next(i.get("Value") for i in g.findall("Information")
                      if i.get("Name") == "step")), g)
            for g in coll.findall("Grid")]
    return res


# ---------------------------------------------------------------------------- XDMF file
@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_xdmf_layout_and_references(result):
    steps = read_steps(result)
    assert steps == [0, 1, 2, 3]
    g = grids(result)
    assert list(g) == list(BLOCKS)
    rhos = [load(result, k)["rho"] for k in steps]
    for block, entries in g.items():
        assert [s for _, s, _ in entries] == steps
        assert [t for t, _, _ in entries] == pytest.approx(rhos)        # time = rho
    # every HDF reference resolves, relative to the directory, with the declared shape
    n_items = 0
    for entries in g.values():
        for _, _, grid in entries:
            for item in grid.iter("DataItem"):
                if item.get("Format") != "HDF":
                    continue
                fname, dset = item.text.strip().split(":")
                assert not Path(fname).is_absolute()
                with h5py.File(result / fname, "r") as f:
                    shape = f[dset].shape
                assert " ".join(map(str, shape)) == item.get("Dimensions"), item.text
                n_items += 1
    assert n_items > 4 * 20
    # particle and contact counts
    for k, (_, _, grid) in zip(steps, g["contacts"]):
        s = load(result, k)
        assert int(grid.find("Topology").get("NumberOfElements")) == len(s["contacts/i"])
    pgrid = g["particles"][0][2]
    assert pgrid.find("Topology").get("TopologyType") == "Polyvertex"
    assert int(pgrid.find("Topology").get("NumberOfElements")) == 500
    names = {a.get("Name") for a in pgrid.findall("Attribute")}
    assert names == {"radius", "species", "coordination", "force_sum", "rattler",
                     "displacement", "fbar_max"}
    cnames = {a.get("Name") for a in g["contacts"][0][2].findall("Attribute")}
    assert {"force", "fbar", "radius", "overlap", "gamma_nl", "type"} <= cnames


@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_side_file_contents(result):
    for k in read_steps(result):
        s = load(result, k)
        x, i, j = s["particles/x"], s["contacts/i"], s["contacts/j"]
        m = len(i)
        seg = s["side/contacts/points"].reshape(m, 2, 3)
        pp = j >= 0
        assert pp.any() and (~pp).any()
        np.testing.assert_array_equal(seg[:, 0], x[i])
        np.testing.assert_array_equal(seg[pp, 1], x[j[pp]])
        np.testing.assert_array_equal(seg[~pp, 1], s["contacts/point"][~pp])
        np.testing.assert_array_equal(s["side/contacts/type"], (~pp).astype(np.uint8))
        np.testing.assert_array_equal(s["side/contacts/cells"].ravel(), np.arange(2 * m))
        np.testing.assert_array_equal(s["side/particles/vertex"], np.arange(len(x)))
        fmax = np.zeros(len(x))
        for c in range(m):
            fmax[i[c]] = max(fmax[i[c]], s["contacts/fbar"][c])
            if j[c] >= 0:
                fmax[j[c]] = max(fmax[j[c]], s["contacts/fbar"][c])
        np.testing.assert_allclose(s["side/particles/fbar_max"], fmax)


@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_wall_geometry_die_and_punches(result):
    h0 = load(result, 0)["walls/point"][1, 2]          # initial top punch = die height
    for k in read_steps(result):
        s = load(result, k)
        p, lines = s["side/walls/points"], s["side/walls/lines"]
        used = p[np.unique(lines)]
        np.testing.assert_allclose(np.hypot(used[:, 0], used[:, 1]), 1.0)   # die radius
        assert used[:, 2].min() == pytest.approx(0.0)
        assert used[:, 2].max() == pytest.approx(h0)
        top = s["walls/point"][1, 2]
        for w, z in ((0, 0.0), (1, top)):                                    # punch discs
            q = p[np.unique(s["side/walls/quads"][s["side/walls/quad_wall"] == w])]
            np.testing.assert_allclose(q[:, 2], z)
            assert np.hypot(q[:, 0], q[:, 1]).max() == pytest.approx(1.0)
    assert load(result, 3)["walls/point"][1, 2] < h0                          # it moved


@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_rewrite_is_atomic_incremental_and_leaves_steps_alone(result, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(result, out)
    digest = {k: step_file(out, k).read_bytes() for k in read_steps(out)}
    mtimes = {k: side_file(out, k).stat().st_mtime_ns for k in read_steps(out)}
    write_xdmf(out, [0, 1])
    assert [s for _, s, _ in grids(out)["particles"]] == [0, 1]
    write_xdmf(out, read_steps(out))
    assert {k: side_file(out, k).stat().st_mtime_ns for k in read_steps(out)} == mtimes
    assert {k: step_file(out, k).read_bytes() for k in read_steps(out)} == digest
    assert not list(out.glob(".*.tmp")) and not list((out / "steps").glob(".*.tmp"))
    # a rewritten step file gets a new side file
    with h5py.File(step_file(out, 2), "a") as f:
        f["particles/x"][0] += 0.01
    write_xdmf(out, read_steps(out))
    with h5py.File(side_file(out, 2), "r") as g, h5py.File(step_file(out, 2), "r") as f:
        np.testing.assert_array_equal(g["contacts/points"][0], f["particles/x"][f["contacts/i"][0]])
    # a step without a file is left out, with a warning
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        write_xdmf(out, [0, 1, 99])
    assert any("step 99" in str(x.message) for x in w)
    assert [s for _, s, _ in grids(out)["contacts"]] == [0, 1]


@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_time_falls_back_to_step_number(result, tmp_path):
    out = tmp_path / "nan"
    shutil.copytree(result, out)
    with h5py.File(step_file(out, 1), "a") as f:
        f.attrs["rho"] = float("nan")
    write_xdmf(out, read_steps(out))
    assert [t for t, _, _ in grids(out)["particles"]] == [0.0, 1.0, 2.0, 3.0]


# ---------------------------------------------------------------------------- meshio
@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_vtu_export_read_by_meshio(result, tmp_path):
    from gran_petsc.export import export_vtu, read_step_meshio

    files = export_vtu(result, tmp_path / "vtu", steps=[0, 3])
    assert {p.name for p in files} >= {"particles_000003.vtu", "contacts_000003.vtu",
                                        "particles.pvd", "contacts.pvd"}
    s = load(result, 3)
    pm = read_step_meshio(tmp_path / "vtu", 3)
    np.testing.assert_allclose(pm.points, s["particles/x"])
    assert pm.cells[0].type == "vertex" and len(pm.cells[0].data) == 500
    assert set(pm.point_data) >= {"radius", "coordination", "force_sum", "displacement"}
    cm = read_step_meshio(tmp_path / "vtu", 3, "contacts")
    assert cm.cells[0].type == "line" and len(cm.cells[0].data) == len(s["contacts/i"])
    np.testing.assert_allclose(cm.cell_data["fbar"][0], s["contacts/fbar"])
    np.testing.assert_array_equal(cm.cell_data["type"][0], (s["contacts/j"] < 0))


# ---------------------------------------------------------------------------- ParaView
PROBE = r"""
import json, sys
from paraview import simple as ps
r = ps.XDMFReader(FileNames=[sys.argv[1]])
res = {"times": list(r.TimestepValues), "steps": {}}
for idx in map(int, sys.argv[2:]):
    t = r.TimestepValues[idx]
    row = {}
    for b in ("particles", "contacts", "walls_lines", "walls_planes"):
        e = ps.ExtractBlock(Input=r, Selectors=["/Root/" + b])
        e.UpdatePipeline(t)
        di = e.GetDataInformation()
        row[b] = [di.GetNumberOfPoints(), di.GetNumberOfCells(),
                  sorted(e.PointData.keys()), sorted(e.CellData.keys())]
    res["steps"][str(idx)] = row
print("PROBE " + json.dumps(res))
"""


@needs_paraview
@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_paraview_reads_xdmf(result, tmp_path):
    from gran_petsc.view import run_pvbatch

    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    p = run_pvbatch(script, [(result / "results.xdmf").resolve(), 0, 3], timeout=120)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("PROBE ")]
    assert p.returncode == 0 and line, p.stdout + p.stderr
    res = json.loads(line[0][6:])
    assert res["times"] == pytest.approx([load(result, k)["rho"] for k in range(4)])
    ms = []
    for k in (0, 3):
        row = res["steps"][str(k)]
        m = len(load(result, k)["contacts/i"])
        ms.append(m)
        assert row["particles"][:2] == [500, 500]
        assert row["contacts"][:2] == [2 * m, m]
        assert {"radius", "fbar_max", "displacement", "coordination"} <= set(row["particles"][2])
        assert {"force", "fbar", "type", "overlap"} <= set(row["contacts"][3])
        assert row["walls_lines"][1] == 2 * 64 + 8
        assert row["walls_planes"][1] == 2 * 16
    assert ms[0] != ms[1]


@needs_paraview
@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_fig8_png_not_blank(result, tmp_path):
    from gran_petsc.view import view

    png = tmp_path / "fig8.png"
    assert view(result, png, step=3, threshold=2.0, size="640x480", quiet=True) == 0
    from matplotlib.image import imread

    img = imread(str(png))[:, :, :3]
    assert img.shape[:2] == (480, 640)
    differs = np.abs(img - img[0, 0]).sum(2) > 0.02
    assert differs.mean() > 0.02
    # tubes are coloured (not only the grey spheres / bluish die): some saturated pixels
    sat = img.max(2) - img.min(2)
    assert (sat > 0.3).mean() > 1e-3


@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_view_errors(result, tmp_path, monkeypatch):
    from gran_petsc import view as view_mod
    from gran_petsc.errors import UserError

    if HAVE_PARAVIEW:
        with pytest.raises(UserError, match="step 9 is not stored"):
            view_mod.view(result, tmp_path / "x.png", step=9)
    monkeypatch.setattr(view_mod.shutil, "which", lambda name: None)
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(UserError, match="ParaView not installed: apt-get install paraview "
                                        "python3-paraview xvfb xauth"):
        view_mod.view(result, tmp_path / "x.png")


def test_pvbatch_retried_after_crash(monkeypatch):
    """A render killed by a signal (CI saw one SIGABRT) is run again, up to the retries
    (what view() then reports: the next test)."""
    import subprocess

    from gran_petsc import view as view_mod

    calls = []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        rc = 0 if len(calls) == budget else 134
        return subprocess.CompletedProcess(cmd, rc, "", "terminate called: X\nAborted\n")

    monkeypatch.setattr(view_mod, "pvbatch_command", lambda script, args: ["pvbatch", script])
    monkeypatch.setattr(view_mod.subprocess, "run", fake_run)
    budget = 2
    assert view_mod.run_pvbatch("s.py").returncode == 0 and len(calls) == 2
    calls.clear()
    budget = 99
    p = view_mod.run_pvbatch("s.py", retries=2)
    assert p.returncode == 134 and len(calls) == 3


@pytest.mark.xdist_group("test_xdmf")   # shares the module fixture's run
def test_view_reports_paraview_crash(result, tmp_path, monkeypatch):
    import subprocess

    from gran_petsc import view as view_mod
    from gran_petsc.errors import UserError

    crashed = subprocess.CompletedProcess([], 134, "", "Loguru caught a signal: SIGABRT\nAborted\n")
    monkeypatch.setattr(view_mod, "find_paraview", lambda: ("pvbatch", None))
    monkeypatch.setattr(view_mod, "run_pvbatch", lambda script, args: crashed)
    with pytest.raises(UserError, match=r"exit 134\): Loguru caught a signal: SIGABRT \| Aborted"):
        view_mod.view(result, tmp_path / "x.png", step=3)
    assert not (tmp_path / "x.png").exists()


def test_pvbatch_without_mpi():
    from gran_petsc.view import pvbatch_command

    cmd = pvbatch_command("fig8.py", ["a"], pvbatch="/usr/bin/pvbatch", xvfb=None)
    assert cmd == ["/usr/bin/pvbatch", "--no-mpi", "fig8.py", "a"]
