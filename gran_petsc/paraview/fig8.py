"""Fig. 8 view of a gran-petsc result: the strong-force network inside the die.

Run with ParaView's Python (5.11, paraview.simple), headless:

    xvfb-run -a pvbatch fig8.py /abs/path/results.xdmf --png fig8.png [--step K | --index I]
        [--threshold 2.5] [--size 1200x900] [--color fbar|force] [--elevation 12]

Shows, at one load step:
  * contacts with normalised force fbar = f / <f> above --threshold as tubes whose radius is
    proportional to fbar (the thickest tube has 0.35 x the mean particle radius), coloured
    by fbar (or force);
  * the particles touching such a contact (particle array fbar_max > threshold) as
    semi-transparent grey spheres of their own radius;
  * the die outline (walls_lines) and the punch planes (walls_planes) as light geometry;
  * a camera looking at the die from the side (+y direction, z up), raised by --elevation
    degrees.

--step K selects the solver's load step K (the k of steps/step_<k>.h5 and of summary.csv);
--index I selects the I-th stored step of the time series (0 = first, -1 = last).  Default:
the last stored step.  Exit status 0 when the PNG was written and is not blank.
"""

import argparse
import math
import os
import sys
import xml.etree.ElementTree as ET


def parse_args(argv):
    p = argparse.ArgumentParser(prog="fig8.py", description=__doc__.split("\n")[0])
    p.add_argument("xdmf", help="results.xdmf of a result directory")
    p.add_argument("--png", default="fig8.png", help="output PNG (default fig8.png)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--step", type=int, help="solver load step number K (step_<K>.h5)")
    g.add_argument("--index", type=int, help="index into the stored time series (-1 = last)")
    p.add_argument("--threshold", type=float, default=2.5,
                   help="show contacts with fbar above this (default 2.5)")
    p.add_argument("--size", default="1200x900", help="image size WxH (default 1200x900)")
    p.add_argument("--color", default="fbar", choices=("fbar", "force"),
                   help="contact array the tubes are coloured by (default fbar)")
    p.add_argument("--elevation", type=float, default=12.0,
                   help="camera elevation above the horizontal, degrees (default 12)")
    a = p.parse_args(argv)
    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
        assert w > 0 and h > 0
    except (ValueError, AssertionError):
        p.error(f"--size {a.size!r}: expected WxH, e.g. 1200x900")
    a.width, a.height = w, h
    return a


def xdmf_steps(path):
    """(step numbers, time values, time kind) listed in a gran-petsc results.xdmf."""
    root = ET.parse(path).getroot()
    dom = root.find("Domain")
    info = {i.get("Name"): i.get("Value") for i in dom.findall("Information")}
    steps, times = [], []
    for grid in dom.findall("Grid"):
        if grid.get("Name") == "particles":
            for g in grid.findall("Grid"):
                times.append(float(g.find("Time").get("Value")))
                st = [i.get("Value") for i in g.findall("Information") if i.get("Name") == "step"]
                steps.append(int(st[0]) if st else len(steps))
    return steps, times, info.get("time", "rho")


def choose(steps, args):
    if not steps:
        sys.exit(f"fig8: {args.xdmf}: no step in the file")
    if args.step is not None:
        if args.step not in steps:
            sys.exit(f"fig8: --step {args.step}: not stored; stored steps: "
                     + _ranges(steps))
        return steps.index(args.step)
    i = -1 if args.index is None else args.index
    if not -len(steps) <= i < len(steps):
        sys.exit(f"fig8: --index {i}: the file holds {len(steps)} steps")
    return i % len(steps)


def _ranges(ks):
    """'0..70' for contiguous step numbers, else the list."""
    if ks == list(range(ks[0], ks[-1] + 1)):
        return f"{ks[0]}..{ks[-1]}"
    return " ".join(map(str, ks))


def blank_fraction(png):
    """Fraction of pixels differing from the corner (background) colour."""
    from vtkmodules.vtkIOImage import vtkPNGReader
    from vtkmodules.util.numpy_support import vtk_to_numpy

    r = vtkPNGReader()
    r.SetFileName(png)
    r.Update()
    img = r.GetOutput()
    arr = vtk_to_numpy(img.GetPointData().GetScalars())
    arr = arr.reshape(-1, arr.shape[1] if arr.ndim > 1 else 1)[:, :3].astype(int)
    bg = arr[0]
    return float((abs(arr - bg).sum(1) > 6).mean())


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    xdmf = os.path.abspath(args.xdmf)
    if not os.path.exists(xdmf):
        sys.exit(f"fig8: {xdmf}: no such file")
    steps, times, kind = xdmf_steps(xdmf)
    idx = choose(steps, args)

    from paraview import simple as ps

    reader = ps.XDMFReader(registrationName="results", FileNames=[xdmf])
    tvals = list(reader.TimestepValues) if reader.TimestepValues else [times[idx]]
    t = tvals[idx] if len(tvals) == len(steps) else times[idx]
    reader.UpdatePipeline(t)

    view = ps.CreateView("RenderView")
    view.ViewSize = [args.width, args.height]
    view.Background = [1.0, 1.0, 1.0]
    try:                                   # 5.11: the palette overrides Background
        view.UseColorPaletteForBackground = 0
    except AttributeError:
        pass
    view.OrientationAxesVisibility = 0
    view.ViewTime = t

    def block(name):
        b = ps.ExtractBlock(registrationName=name, Input=reader, Selectors=[f"/Root/{name}"])
        m = ps.MergeBlocks(registrationName=name + "_merged", Input=b)
        m.UpdatePipeline(t)
        return m

    def n_cells(src):
        return src.GetDataInformation().GetNumberOfCells()

    particles = block("particles")
    contacts = block("contacts")
    wall_lines = block("walls_lines")
    wall_planes = block("walls_planes")

    # mean particle radius (tube scale)
    from paraview import servermanager as sm
    from vtkmodules.util.numpy_support import vtk_to_numpy

    rad = sm.Fetch(particles).GetPointData().GetArray("radius")
    rmean = float(vtk_to_numpy(rad).mean()) if rad is not None else 0.05

    # strong contacts -> tubes
    n_strong = 0
    if n_cells(contacts):
        strong = ps.Threshold(registrationName="strong", Input=contacts,
                              Scalars=["CELLS", "fbar"])
        try:
            strong.ThresholdMethod = "Above Upper Threshold"
            strong.UpperThreshold = args.threshold
        except AttributeError:             # ParaView < 5.10
            strong.ThresholdRange = [args.threshold, 1e300]
        strong.UpdatePipeline(t)
        n_strong = n_cells(strong)
    if n_strong:
        pts = ps.CellDatatoPointData(registrationName="strong_points", Input=strong)
        pts.UpdatePipeline(t)
        lo, hi = pts.PointData["fbar"].GetRange()
        lo = max(lo, 1e-12)
        scale = 0.35 * rmean / max(hi, 1e-12)        # tube radius = scale * fbar
        surf = ps.ExtractSurface(registrationName="strong_lines", Input=pts)  # Tube: polydata
        tubes = ps.Tube(registrationName="tubes", Input=surf)
        tubes.Scalars = ["POINTS", "fbar"]
        tubes.VaryRadius = "By Scalar" if hi > lo * (1 + 1e-9) else "Off"
        tubes.Radius = scale * lo
        tubes.RadiusFactor = max(hi / lo, 1.0)
        tubes.NumberofSides = 12
        tubes.Capping = 1
        td = ps.Show(tubes, view)
        ps.ColorBy(td, ("POINTS", args.color))
        lut = ps.GetColorTransferFunction(args.color)
        try:
            lut.ApplyPreset("Inferno (matplotlib)", True)
            lut.InvertTransferFunction()     # dark = strong on a white background
        except Exception:
            pass
        crange = pts.PointData[args.color].GetRange()
        if crange[1] - crange[0] <= 1e-6 * max(abs(crange[1]), 1e-30):   # all equal
            crange = (0.99 * crange[0], 1.01 * crange[1] + 1e-30)
        lut.RescaleTransferFunction(crange[0], crange[1])
        td.SetScalarBarVisibility(view, True)
        bar = ps.GetScalarBar(lut, view)
        bar.Title = "f / <f>" if args.color == "fbar" else "contact force"
        bar.ComponentTitle = ""
        bar.TitleColor = bar.LabelColor = [0.1, 0.1, 0.1]
        bar.WindowLocation = "Any Location"
        bar.Position = [0.86, 0.12]
        bar.HorizontalTitle = 1
        bar.ScalarBarLength = 0.4
        bar.RangeLabelFormat = "%-#6.3g"

        # the particles involved: fbar_max > threshold
        inv = ps.Threshold(registrationName="involved", Input=particles,
                           Scalars=["POINTS", "fbar_max"])
        try:
            inv.ThresholdMethod = "Above Upper Threshold"
            inv.UpperThreshold = args.threshold
        except AttributeError:
            inv.ThresholdRange = [args.threshold, 1e300]
        inv.UpdatePipeline(t)
        if inv.GetDataInformation().GetNumberOfPoints():
            gl = ps.Glyph(registrationName="spheres", Input=inv, GlyphType="Sphere")
            gl.ScaleArray = ["POINTS", "radius"]
            gl.ScaleFactor = 2.0            # the sphere source has radius 0.5
            gl.GlyphMode = "All Points"
            gl.OrientationArray = ["POINTS", "No orientation array"]
            gl.GlyphType.ThetaResolution = 24
            gl.GlyphType.PhiResolution = 16
            gd = ps.Show(gl, view)
            ps.ColorBy(gd, None)
            gd.AmbientColor = gd.DiffuseColor = [0.6, 0.6, 0.6]
            gd.Opacity = 0.22
            gd.Specular = 0.2
    n_involved = 0
    if n_strong:
        n_involved = ps.FindSource("involved").GetDataInformation().GetNumberOfPoints()

    # die and punches
    if n_cells(wall_lines):
        ld = ps.Show(wall_lines, view)
        ps.ColorBy(ld, None)
        ld.AmbientColor = ld.DiffuseColor = [0.55, 0.6, 0.7]
        ld.LineWidth = 1.5
        ld.Opacity = 0.8
    if n_cells(wall_planes):
        qd = ps.Show(wall_planes, view)
        ps.ColorBy(qd, None)
        qd.AmbientColor = qd.DiffuseColor = [0.7, 0.75, 0.85]
        qd.Opacity = 0.25
    if not n_cells(wall_lines) and not n_cells(wall_planes) and not n_strong:
        pd = ps.Show(particles, view)       # nothing else to frame
        pd.Opacity = 0.1

    # caption
    tlabel = (f"rho = {times[idx]:.4f}   (step {steps[idx]})" if kind == "rho"
              else f"step {steps[idx]}")
    txt = ps.Text(registrationName="caption")
    txt.Text = (f"{tlabel}   f/<f> > {args.threshold:g}: "
                f"{n_strong} contacts, {n_involved} particles")
    xd = ps.Show(txt, view)
    xd.Color = [0.1, 0.1, 0.1]
    xd.FontSize = max(10, args.height // 50)
    xd.WindowLocation = "Upper Left Corner"

    # camera: side view of the die (or of whatever is shown)
    frame = wall_lines if n_cells(wall_lines) else (wall_planes if n_cells(wall_planes)
                                                     else particles)
    b = frame.GetDataInformation().GetBounds()
    c = [(b[0] + b[1]) / 2, (b[2] + b[3]) / 2, (b[4] + b[5]) / 2]
    el = math.radians(args.elevation)
    view.CameraFocalPoint = c
    view.CameraPosition = [c[0], c[1] - 10 * math.cos(el), c[2] + 10 * math.sin(el)]
    view.CameraViewUp = [0.0, 0.0, 1.0]
    view.CameraViewAngle = 30
    ps.ResetCamera(view)
    view.CameraParallelProjection = 0
    view.GetActiveCamera().Dolly(1.1)

    ps.Render(view)
    png = os.path.abspath(args.png)
    os.makedirs(os.path.dirname(png) or ".", exist_ok=True)
    ps.SaveScreenshot(png, view, ImageResolution=[args.width, args.height],
                      TransparentBackground=0)
    if not os.path.exists(png):
        sys.exit(f"fig8: {png} was not written")
    frac = blank_fraction(png)
    print(f"fig8: wrote {png} ({args.width}x{args.height}, step {steps[idx]}, "
          f"{n_strong} contacts above {args.threshold:g}, {n_involved} particles, "
          f"{100 * frac:.1f}% non-background pixels)")
    if frac <= 0.0:
        sys.exit(f"fig8: {png} is blank")
    return 0


if __name__ == "__main__":
    # no sys.exit(0) on success: under pvbatch + Xvfb a SystemExit makes the shutdown fail
    # with "X Error ... GLXBadContext" and exit status 1
    if main():
        sys.exit(1)
