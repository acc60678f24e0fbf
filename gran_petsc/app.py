"""Wire a scene into a run: scene -> bed -> walls -> system -> solver -> load path -> output."""

from __future__ import annotations

import os
import signal
from importlib import resources
from pathlib import Path

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from gran_petsc import options as gopt
from gran_petsc.bed import Bed, read_bed
from gran_petsc.errors import UserError
from gran_petsc.scene import load_scene, parse_scene
from gran_petsc.walls import Die, make_wall
from gran_petsc.parallel import log

BUILTIN = ("default",)


def scene_from_arg(arg: str):
    """A scene path, or the name of a built-in scene (gran_petsc/scenes/<name>.toml)."""
    if arg in BUILTIN and not Path(arg).exists():
        ref = resources.files("gran_petsc") / "scenes" / f"{arg}.toml"
        path = Path(str(ref))
        return parse_scene(path.read_text(), path)
    return load_scene(arg)


def load_bed(scene, comm) -> Bed:
    p = scene.particles
    if p["file"]:
        path = Path(p["file"])
        if not path.is_absolute():
            path = scene.base_dir / path
        return read_bed(path, len(scene.materials))
    from gran_petsc.generate import generate_bed

    return generate_bed(scene, comm)


def make_die(scene, bed):
    d = scene.die
    if d is None:
        return None
    R = d["radius"]
    if R <= bed.r.max():
        raise UserError(f"[die] radius = {R} is not larger than the largest particle radius "
                        f"{bed.r.max():.6g}")
    bottom = d["bottom"] if d["bottom"] is not None else float((bed.x[:, 2] - bed.r).min())
    height = d["height"] if d["height"] is not None else float((bed.x[:, 2] + bed.r).max()
                                                               - bottom)
    return Die(R, tuple(d["center"]), bottom, height)


def make_walls(scene, die):
    walls = die.walls(die.height0) if die else []
    disp = [[0.0, 0.0, 0.0]] * len(walls)
    names = [w.name for w in walls]
    for spec in scene.walls:
        walls.append(make_wall(spec))
        disp.append(spec.displacement)
        names.append(spec.name)
    return walls, disp, names


def check_geometry(bed, walls, max_overlap, line_offset=2):
    """Refuse particles outside a wall or overlapping beyond ``max_overlap`` of a radius."""
    for w in walls:
        dist = w.distance(bed.x)
        bad = dist < 0
        if bad.any():
            k = int(np.argmax(bad))
            raise UserError(f"particle {k} (bed row {k + line_offset}) at {bed.x[k].tolist()} "
                            f"is outside wall {w.name!r}")
        gamma = bed.r - dist
        bad = gamma > max_overlap * bed.r
        if bad.any():
            k = int(np.argmax(bad))
            raise UserError(f"particle {k} (bed row {k + line_offset}) overlaps wall {w.name!r} "
                            f"by {gamma[k] / bed.r[k]:.3g} of its radius (limit max_overlap = "
                            f"{max_overlap})")
    from scipy.spatial import cKDTree

    pairs = cKDTree(bed.x).query_pairs(2 * bed.r.max(), output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = np.linalg.norm(bed.x[i] - bed.x[j], axis=1)
        gamma = bed.r[i] + bed.r[j] - d
        rel = gamma / np.minimum(bed.r[i], bed.r[j])
        if rel.max() > max_overlap:
            k = int(np.argmax(rel))
            raise UserError(f"particles {i[k]} and {j[k]} (bed rows {i[k] + line_offset}, "
                            f"{j[k] + line_offset}) overlap by {rel[k]:.3g} of the smaller "
                            f"radius (limit max_overlap = {max_overlap}); is the bed in mm?")


def build_path(scene, bed, walls, disp, die):
    from gran_petsc.loading import LoadPath

    path = LoadPath(walls, disp, scene.load["steps"], die=die, solid_volume=bed.solid_volume())
    if die is not None:
        path.rho0 = die.density(path.solid_volume, die.height0)
        path.rho_final = scene.die["final_density"]
        if path.rho_final <= path.rho0:
            raise UserError(f"[die] final_density = {path.rho_final} must exceed the initial "
                            f"relative density {path.rho0:.4f} (die radius {die.radius}, gap "
                            f"{die.height0:.6g})")
        if path.rho0 > 1.0 + 1e-9:
            raise UserError(f"initial relative density {path.rho0:.4f} > 1: the die is smaller "
                            "than the particles' volume")
    return path


def make_system(scene, bed, walls, comm):
    """The scene's particles and walls with the -gran_ options then in effect (skin, matrix
    type, overlap floor, stiffness; values checked by gopt.validate())."""
    from gran_petsc.system import ParticleSystem

    return ParticleSystem(comm, bed, scene.materials, walls, skin=gopt.get_real("gran_skin"),
                          mat_type=gopt.get_str("gran_mat_type"),
                          overlap_floor=gopt.get_real("gran_overlap_floor"),
                          stiffness=gopt.get_str("gran_stiffness"))


def run(scene_arg, out, resume=False, overwrite=False):
    """Run a scene; returns the summary rows (all ranks)."""
    from gran_petsc.equilibrium import Equilibrium
    from gran_petsc.loading import Compaction
    from gran_petsc.output import ResultWriter, prepare_dir

    comm = MPI.COMM_WORLD
    scene = scene_from_arg(scene_arg)
    gopt.apply_scene(scene.solver)
    gopt.apply_builtin()
    gopt.validate()
    out = Path(out).resolve()
    bed = load_bed(scene, comm)
    die = make_die(scene, bed)
    walls, disp, names = make_walls(scene, die)
    check_geometry(bed, walls, scene.particles["max_overlap"])
    build_path(scene, bed, walls, disp, die)   # validates final_density before any work
    first = prepare_dir(out, scene, comm, resume=resume, overwrite=overwrite)
    system = make_system(scene, bed, walls, comm)
    if scene.model["contact"] != "hertz":
        from gran_petsc.nonlocal_model import attach

        attach(system, scene)
    solver = Equilibrium(system)
    ckpt = None
    if resume:
        from gran_petsc.output import read_checkpoint

        ckpt = read_checkpoint(out)
        if ckpt is None:
            if not (out / "jamming.h5").exists():
                log(f"gran-petsc: --resume: no complete step in {out}; starting over")
            first = 0
        else:
            attrs, x = ckpt
            first = int(attrs["step"]) + 1
            system.X.setArray(x[system.part.owned_gid].ravel())
            if die is not None and np.isfinite(attrs.get("die_height", np.nan)):
                die = Die(die.radius, die.center, die.bottom, float(attrs["die_height"]))
                walls, disp, names = make_walls(scene, die)
                system.set_walls(walls)
            if system.nonlocal_model is not None and attrs.get("nonlocal_active"):
                from gran_petsc.output import read_warm_start

                system.nonlocal_model.active = True
                warm = read_warm_start(out)
                if warm is not None:
                    system.nonlocal_model.seed(system, *warm)
    writer = ResultWriter(out, system, scene, names, comm, die=die)
    # run.json ends complete, interrupted (Ctrl-C, SIGTERM) or failed, jamming included
    with writer.finishing():
        if resume and ckpt is None:
            # killed before the first checkpoint: drop whatever step 0 left (summary row, files)
            writer.restore(-1)
        if scene.particles["generator"] and scene.particles["jam"] and first <= 0:
            from gran_petsc.jamming import jam
            from gran_petsc.output import read_jam_state

            start = read_jam_state(out) if resume else None
            if start is not None:
                gids = system.part.owned_gid
                start = (start[0], start[1][gids], start[2][gids])
            else:
                log(f"gran-petsc: jamming the generated bed of {bed.n} particles")
            kill_at = os.environ.get("GRAN_PETSC_KILL_JAM")   # testing hook: SIGKILL itself

            def checkpoint(state, X, X_loose):
                writer.write_jam_state(state, X, X_loose)
                if kill_at and int(kill_at) == state["punch_step"]:
                    os.kill(os.getpid(), signal.SIGKILL)

            res = jam(system, solver, die, scene.jamming, bed.solid_volume(),
                      checkpoint=checkpoint, start=start)
            die = Die(die.radius, die.center, die.bottom, res.height)
            walls, disp, names = make_walls(scene, die)
            system.set_walls(walls)
            writer.die = die
        path = build_path(scene, bed, walls, disp, die)
        if ckpt is not None:
            from gran_petsc.output import read_initial_positions

            writer.restore(first - 1)
            x0 = read_initial_positions(out)
            if x0 is not None:
                writer.x0 = x0[system.part.owned_gid]
            if first > path.steps:
                log(f"gran-petsc: --resume: {out} is already complete "
                                f"({path.steps} steps)")
                return []
            log(f"gran-petsc: resuming {out} at step {first} "
                            f"(steps 0-{first - 1} complete)")
        log(f"gran-petsc: {bed.n} particles on {comm.size} rank(s), "
                        f"{len(walls)} walls, model {scene.model['contact']}, "
                        f"solver {solver.label}; results in {out}")
        if die is not None:
            log(f"  die radius {die.radius} mm, rho {path.rho0:.4f} -> "
                            f"{path.rho_final:.4f} in {path.steps} steps")
        comp = Compaction(system, solver, path, writer, scene)
        if ckpt is not None:
            system.set_walls(path.walls(first - 1))
            # a hold halved with gamma_NL frozen in between says nothing of one swept or
            # solved at held angles (checkpoints before -gran_fire_nl_held froze it)
            code = comp.cascade.nl_held_code
            if ("fire_nl_hold" in ckpt[0] and code is not None
                    and int(ckpt[0].get("fire_nl_sweep", 0)) == code):
                comp.cascade.nl_hold = ckpt[0]["fire_nl_hold"]
        return comp.run(first_step=max(first, 0))


def make_bed(scene_arg, out, jam=False, overwrite=False):
    """gran-petsc bed: generate (and optionally jam) the scene's bed and write it alone."""
    from gran_petsc.bed import write_bed
    from gran_petsc.packing import bed_summary

    comm = MPI.COMM_WORLD
    scene = scene_from_arg(scene_arg)
    if not scene.particles["generator"]:
        raise UserError("gran-petsc bed: the scene has no [particles] generator")
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists; use --overwrite to replace it")
    if out.suffix.lower() not in (".csv", ".h5", ".hdf5"):
        raise UserError(f"{out}: the bed file must end in .csv or .h5")
    gopt.apply_scene(scene.solver)
    gopt.apply_builtin()
    gopt.validate()
    bed = load_bed(scene, comm)
    die = make_die(scene, bed)
    attrs = {"die_radius": die.radius, "die_bottom": die.bottom, "die_height": die.height0,
             "seed": scene.particles["seed"], "jammed": 0}
    if jam:
        from gran_petsc.equilibrium import Equilibrium
        from gran_petsc.jamming import jam as run_jam

        walls, _, _ = make_walls(scene, die)
        system = make_system(scene, bed, walls, comm)
        res = run_jam(system, Equilibrium(system), die, scene.jamming, bed.solid_volume())
        x = system.part.allgather_owned(system.x_owned())[system.part.petsc_of_gid]
        bed = Bed(x=x, r=bed.r, species=bed.species)
        attrs.update(die_height=res.height, jammed=1, rho=res.rho, p_top=res.p_top)
    if comm.rank == 0:
        s = bed_summary(bed.x, bed.r, die.radius, floor_z=die.bottom, center=die.center)
        write_bed(bed, out, attrs)
        lines = [f"bed: {out}", f"  particles                {s['count']}",
                 f"  bed height               {s['bed_height']:.4f} mm",
                 f"  bulk packing fraction    {s['packing_fraction_bulk']:.4f} "
                 f"(gap 4R from walls, floor and top)",
                 f"  contacts per particle    {s['contacts_per_particle']:.3f}"]
        if jam:
            lines += [f"  jammed: rho {attrs['rho']:.4f}, punch gap {attrs['die_height']:.10g} mm, "
                      f"p_top {attrs['p_top']:.3e} MPa",
                      "  use it with: [particles] file = ... ; [die] bottom = "
                      f"{die.bottom:.10g}, height = {attrs['die_height']:.16g}"]
        print("\n".join(lines))
    return bed
