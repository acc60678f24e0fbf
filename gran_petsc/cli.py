"""Command line: ``gran-petsc <command> ... [PETSc options]`` (also ``python -m gran_petsc``).

Our options are double-dash (--out); single-dash options (-snes_monitor, -ksp_type cg,
-log_view, -gran_method ntr) go to the PETSc options database.
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback

EXIT_USER, EXIT_SOLVER, EXIT_INTERNAL, EXIT_INTERRUPT = 2, 3, 4, 130

EPILOG = """\
PETSc options (single dash) are passed to PETSc, e.g.
  -gran_method ntr   -gran_ftol 1e-8   -ksp_type cg -pc_type gamg   -snes_monitor   -log_view
Run under MPI with: mpirun -n 2 gran-petsc run SCENE --out DIR
Our own options: see README "Solver options" (or gran-petsc options)."""


def split_argv(argv):
    """Separate our arguments from PETSc's (single-dash options and their values)."""
    ours, petsc = [], []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("-") and not a.startswith("--") and a not in ("-h",) and len(a) > 1 \
                and not _is_number(a):
            petsc.append(a)
            if i + 1 < len(argv) and (not argv[i + 1].startswith("-") or _is_number(argv[i + 1])):
                petsc.append(argv[i + 1])
                i += 1
        else:
            ours.append(a)
        i += 1
    return ours, petsc


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


def make_parser():
    p = argparse.ArgumentParser(
        prog="gran-petsc", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Static die compaction of elastic spheres (Hertz / nonlocal contact) "
                    "on PETSc/MPI.")
    p.add_argument("--debug", action="store_true", help="show tracebacks for every error")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("run", help="run a scene: load steps to the final state",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("scene", help="scene TOML file, or 'default' for the built-in scene")
    r.add_argument("--out", required=True, help="result directory")
    r.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last complete step")
    r.add_argument("--overwrite", action="store_true",
                   help="replace a previous result in --out")
    r.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    b = sub.add_parser("bed", help="generate the scene's bed (ballistic deposition) and write it")
    b.add_argument("scene", help="scene TOML with a [particles] generator")
    b.add_argument("--out", required=True, help="bed file: .csv (x,y,z,r,species) or .h5")
    b.add_argument("--jam", action="store_true",
                   help="also jam it with the punch (as a run's step 0) before writing")
    b.add_argument("--overwrite", action="store_true", help="replace an existing file")
    v = sub.add_parser("view", help="render the paper's Fig. 8 force-network view (ParaView)")
    v.add_argument("dir", help="result directory")
    v.add_argument("--png", required=True, help="output image")
    v.add_argument("--step", type=int, default=None,
                   help="load step number (as in summary.csv; default: last written)")
    v.add_argument("--threshold", type=float, default=2.5,
                   help="show contacts with normalized force above this (default 2.5)")
    v.add_argument("--size", default="1200x900", help="image size WxH")
    e = sub.add_parser("export", help="export steps as VTU files (meshio / VTK tools)")
    e.add_argument("dir", help="result directory")
    e.add_argument("--vtu", required=True, metavar="OUTDIR", help="where to write the VTU files")
    e.add_argument("--steps", default=None, help="comma-separated step numbers (default: all)")
    sub.add_parser("options", help="list gran-petsc's own PETSc options")
    sub.add_parser("scene-keys", help="print the scene key reference (markdown)")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ours, petsc_args = split_argv(argv)
    parser = make_parser()
    args = parser.parse_args(ours)
    if args.command is None:
        parser.print_help()
        return EXIT_USER
    if args.command == "scene-keys":
        from gran_petsc.scene import scene_reference

        print(scene_reference())
        return 0
    if args.command in ("view", "export"):
        return _serial_command(args)

    import petsc4py

    # Python handles the signals (below); PETSc restoring defaults at finalize would let a
    # second SIGTERM kill the exiting run
    petsc4py.init([sys.argv[0], "-no_signal_handler"] + petsc_args)
    from mpi4py import MPI

    from gran_petsc.errors import SolverFailure, UserError

    err_comm = MPI.COMM_WORLD.Dup()
    import signal

    def _stop(signum, frame):
        """SIGTERM behaves like Ctrl-C: stop, keep complete steps.  Later signals (mpirun
        forwards one to each rank, users press Ctrl-C twice) must not break the clean-up."""
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:   # a background job keeps it off
        signal.signal(signal.SIGINT, _stop)
    try:
        if args.command == "options":
            from gran_petsc.options import reference

            if MPI.COMM_WORLD.rank == 0:
                print(reference())
            return 0
        if args.command == "run":
            from gran_petsc import app

            app.run(args.scene, args.out, resume=args.resume, overwrite=args.overwrite)
            return 0
        if args.command == "bed":
            from gran_petsc import app

            app.make_bed(args.scene, args.out, jam=args.jam, overwrite=args.overwrite)
            return 0
    except UserError as e:
        return _collective_exit(err_comm, f"gran-petsc: error: {e}", EXIT_USER, args.debug)
    except SolverFailure as e:
        return _collective_exit(err_comm, f"gran-petsc: solver failure: {e}", EXIT_SOLVER,
                                args.debug)
    except KeyboardInterrupt:
        return _collective_exit(err_comm, "gran-petsc: interrupted; results hold the last "
                                "complete step", EXIT_INTERRUPT, args.debug)
    except Exception as e:  # a bug or an environment failure: never hang the other ranks
        rank = MPI.COMM_WORLD.rank
        sys.stderr.write(f"gran-petsc: internal error on rank {rank}: "
                         f"{type(e).__name__}: {e}\n")
        traceback.print_exc()
        sys.stderr.flush()
        if MPI.COMM_WORLD.size > 1:
            MPI.COMM_WORLD.Abort(EXIT_INTERNAL)
        return EXIT_INTERNAL
    return 0


def _serial_command(args) -> int:
    """Commands that only read a result directory: no PETSc, no MPI."""
    from gran_petsc.errors import UserError

    try:
        if args.command == "view":
            from gran_petsc.view import view

            return view(args.dir, args.png, step=args.step, threshold=args.threshold,
                        size=args.size)
        from gran_petsc.export import export_vtu

        steps = None
        if args.steps:
            try:
                steps = [int(s) for s in args.steps.split(",")]
            except ValueError:
                raise UserError(f"--steps {args.steps!r}: expected comma-separated integers")
        export_vtu(args.dir, args.vtu, steps=steps)
        return 0
    except UserError as e:
        sys.stderr.write(f"gran-petsc: error: {e}\n")
        return EXIT_USER


def _collective_exit(comm, msg, code, debug, wait=5.0):
    """Exit cleanly if every rank hit the same error; otherwise abort the whole job."""
    from mpi4py import MPI

    if debug:
        traceback.print_exc()
    if comm.size > 1:
        req = comm.Ibarrier()
        t0 = time.monotonic()
        while not req.Test():
            if time.monotonic() - t0 > wait:
                sys.stderr.write(f"{msg} (rank {comm.rank})\n")
                sys.stderr.flush()
                MPI.COMM_WORLD.Abort(code)
            time.sleep(0.01)
    if comm.rank == 0:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()
    return code
