"""``gran-petsc view DIR --png out.png``: render the Fig. 8 view of a result with ParaView.

Runs ``gran_petsc/paraview/fig8.py`` under ParaView's ``pvbatch`` (inside ``xvfb-run -a``
when available, so it works headless), after (re)writing ``DIR/results.xdmf`` when it is
missing or older than ``DIR/results.h5``.  The PNG is checked: it must exist and not be a
single colour.
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

from gran_petsc.errors import UserError

FIG8 = Path(__file__).resolve().parent / "paraview" / "fig8.py"
INSTALL_HINT = "ParaView not installed: apt-get install paraview python3-paraview xvfb xauth"
XVFB_SCREEN = "-screen 0 1920x1440x24"


def find_paraview():
    """(pvbatch, xvfb-run or None); raises UserError with the install hint when pvbatch is
    missing, or when neither xvfb-run nor a $DISPLAY is there."""
    pvbatch = shutil.which("pvbatch")
    xvfb = shutil.which("xvfb-run")
    if pvbatch is None or (xvfb is None and not os.environ.get("DISPLAY")):
        raise UserError(INSTALL_HINT)
    return pvbatch, xvfb


def pvbatch_command(script, args=(), pvbatch=None, xvfb=None) -> list[str]:
    """Command line running a ParaView Python script headless."""
    if pvbatch is None:
        pvbatch, xvfb = find_paraview()
    # --no-mpi: pvbatch would otherwise start an Open MPI singleton (its own orted) for a
    # one-process render, one more thing that can fail on a loaded machine
    cmd = [pvbatch, "--no-mpi", str(script), *map(str, args)]
    if xvfb:
        # -a searches a free display from -n on; a random start avoids racing other
        # xvfb-run -a calls (which all start at :99) for the same display
        cmd = [xvfb, "-a", "-n", str(random.randint(100, 30000)), "-s", XVFB_SCREEN] + cmd
    return cmd


def _crashed(returncode) -> bool:
    """Killed by a signal: negative from subprocess, or 128 + signal through xvfb-run's shell."""
    return returncode < 0 or returncode > 128


def run_pvbatch(script, args=(), timeout=600, retries=2) -> subprocess.CompletedProcess:
    """Run a ParaView Python script headless; retried when the X server went away under it
    (xvfb-run -a can race another Xvfb starting at the same moment) or pvbatch died of a
    signal (a CI run's render once aborted, SIGABRT, where every rerun passed)."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)        # pvbatch has its own Python; do not mix in the venv's
    for attempt in range(retries + 1):
        cmd = pvbatch_command(script, args)
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        out = p.stdout + p.stderr
        if p.returncode == 0 or not (_crashed(p.returncode)
                                     or "bad X server connection" in out
                                     or "Xvfb failed to start" in out
                                     or "Cannot open display" in out):
            return p
    return p


def png_nonblank(path) -> bool:
    """True when the PNG has at least two distinct colours."""
    import numpy as np

    try:
        from matplotlib.image import imread
        img = imread(str(path))
    except Exception:
        from PIL import Image
        img = np.asarray(Image.open(path))
    img = np.asarray(img)
    flat = img.reshape(-1, img.shape[-1] if img.ndim == 3 else 1)[:, :3]
    return bool((flat != flat[0]).any())


def _ensure_xdmf(result_dir: Path) -> Path:
    from gran_petsc.xdmf import read_steps, write_xdmf

    xdmf = result_dir / "results.xdmf"
    master = result_dir / "results.h5"
    if not master.exists():
        raise UserError(f"{result_dir}: not a gran-petsc result directory (no results.h5)")
    stale = not xdmf.exists() or xdmf.stat().st_mtime_ns < master.stat().st_mtime_ns
    if stale:
        steps = read_steps(result_dir)
        if not steps:
            raise UserError(f"{result_dir}: no complete load step to show")
        try:
            write_xdmf(result_dir, steps)
        except OSError as e:
            raise UserError(f"{result_dir}: cannot write results.xdmf: {e}") from None
    return xdmf


def view(result_dir, png, step=None, threshold=2.5, size="1200x900", index=None,
         quiet=False) -> int:
    """Render the Fig. 8 view of result_dir at load step ``step`` (the solver's step
    number; default: the last stored step; or ``index`` into the stored steps) to ``png``.
    Returns 0 on success; raises UserError on a user-facing problem."""
    result_dir = Path(result_dir).resolve()
    png = Path(png).resolve()
    if not result_dir.is_dir():
        raise UserError(f"{result_dir}: no such result directory")
    find_paraview()
    xdmf = _ensure_xdmf(result_dir)
    from gran_petsc.xdmf import read_steps

    stored = read_steps(result_dir)
    if step is not None and int(step) not in stored:
        raise UserError(f"view: {result_dir}: step {step} is not stored (stored steps: "
                        f"{stored[0]}..{stored[-1]}, {len(stored)} of them)")
    if index is not None and not -len(stored) <= int(index) < len(stored):
        raise UserError(f"view: {result_dir}: --index {index}: {len(stored)} steps stored")
    png.parent.mkdir(parents=True, exist_ok=True)
    if png.exists():
        png.unlink()
    args = [xdmf, "--png", png, "--threshold", repr(float(threshold)), "--size", size]
    if step is not None:
        args += ["--step", int(step)]
    elif index is not None:
        args += ["--index", int(index)]
    p = run_pvbatch(FIG8, args)
    lines = [ln for ln in (p.stdout + "\n" + p.stderr).splitlines() if ln.startswith("fig8:")]
    if p.returncode != 0:
        # our script's own message, else the last lines of ParaView's (a bare "Aborted"
        # alone says nothing of why)
        msg = (lines[-1] if lines
               else " | ".join(p.stderr.strip().splitlines()[-4:]) or "(no output)")
        raise UserError(f"view: ParaView failed (exit {p.returncode}): {msg}")
    if not png.exists() or png.stat().st_size == 0:
        raise UserError(f"view: ParaView wrote no image {png}")
    if not png_nonblank(png):
        raise UserError(f"view: {png} is blank (a single colour)")
    if not quiet and lines:
        print(lines[-1], file=sys.stderr)
    return 0
