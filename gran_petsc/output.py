"""Result directory: summary.csv, results.h5 (+ one HDF5 file per step), checkpoint.

Layout (README "Output"):
  scene.toml        copy of the scene that produced the run
  run.json          scene hash, version, ranks, status
  summary.csv       one row per converged load step (fsync'd after each row)
  results.h5        static data + /steps/<k> -> external link to steps/step_<k>.h5:/
  steps/step_<k>.h5 /particles/x, /walls/{force,point}, /contacts/{i,j,force,overlap,gamma_nl,
                    radius}; attrs step, rho, complete
  checkpoint.h5     the last converged state for --resume: positions, step 0's positions
                    (the displacements' origin) and, nonlocal, gamma_NL of the neighbor list
  jamming.h5        while the punch jams a generated bed: the state before the last punch
                    step or push (punch gap, increment, positions, pushes done, critical
                    zone), so --resume continues an interrupted jamming; removed when the
                    run completes
  results.xdmf      ParaView index over the step files (gran_petsc.xdmf), with side files
                    steps/step_<k>_xdmf.h5 holding derived arrays (lines, wall geometry)

Crash safety: every file is written under a temporary name and renamed into place only when
complete, so a kill at any moment leaves only complete steps readable.  Each rank writes its
own slab of a step file (h5py "mpio" under mpirun); particle rows are first moved to the rank
whose gid block holds them, so nothing is gathered on one rank.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from gran_petsc import __version__, observables
from gran_petsc.errors import UserError

SUMMARY_COLUMNS = ["step", "rho", "p_top", "p_bottom", "p_wall", "z_mean", "n_pp", "n_pw",
                   "newton_its", "residual", "seconds", "model", "nl_sweeps", "gamma_nl_max"]
OUR_FILES = ["scene.toml", "run.json", "summary.csv", "results.h5", "results.xdmf",
             "checkpoint.h5", "jamming.h5", "steps", "figures", "log.txt"]


class OutputError(UserError):
    """Writing results failed (disk full, permissions): nothing half-written is left."""


def _h5():
    import h5py

    return h5py


def _fsync_dir(path: Path):
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def _fmt(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.10g}"
    return str(v)


def prepare_dir(out: Path, scene, comm, resume=False, overwrite=False) -> int:
    """Check/create the output directory on rank 0; returns the first step to compute.

    A directory holding another run is refused (never touched) unless --overwrite.
    """
    msg, first = None, 0
    if comm.rank == 0:
        try:
            first = _prepare(out, scene, resume, overwrite)
        except UserError as e:
            msg = str(e)
    msg, first = comm.bcast((msg, first), root=0)
    if msg:
        raise UserError(msg)
    return first


def _remove(p: Path):
    if p.is_dir():
        shutil.rmtree(p)
    else:
        p.unlink()


def read_run_meta(out) -> dict:
    """run.json of a result directory (scene_hash, version, status: running, complete,
    interrupted or failed); {} without one.  UserError if it is there but unreadable."""
    p = Path(out) / "run.json"
    if not p.exists():
        return {}
    try:
        meta = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{p}: unreadable ({e})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{p}: unreadable (not a JSON object)")
    return meta


def _prepare(out: Path, scene, resume, overwrite) -> int:
    run_json = out / "run.json"
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if resume and not run_json.exists():
        # killed before run.json (during start-up): nothing to resume, so start; a job script
        # may then always pass --resume
        if not _nothing_written(out):
            raise UserError(f"--resume: {out} holds no run (no run.json)")
        for p in out.iterdir() if out.exists() else []:
            _remove(p)
        resume = False
    if resume:
        meta = read_run_meta(out)
        if meta.get("scene_hash") != scene.hash:
            raise UserError(f"--resume: {out} was produced by a different scene "
                            f"(hash {meta.get('scene_hash')} != {scene.hash}); "
                            "use the original scene or a new --out")
        (out / "steps").mkdir(exist_ok=True)   # may have been deleted to save disk
        return -1  # decided by the caller from the checkpoint
    if out.exists() and any(out.iterdir()):
        ours = [p for p in out.iterdir() if p.name in OUR_FILES]
        if not overwrite:
            raise UserError(f"--out {out}: directory already holds "
                            + ("a run" if ours else "other files")
                            + "; use --overwrite to replace it, --resume to continue it, or "
                              "another --out")
        if not run_json.exists() and not ours:
            raise UserError(f"--out {out}: not a gran-petsc result directory; refusing to "
                            "overwrite other files")
        for p in ours:
            _remove(p)
        for p in out.glob(".*.tmp"):
            p.unlink()
    try:
        (out / "steps").mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test.tmp"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise UserError(f"--out {out}: cannot write there: {e.strerror}") from None
    (out / "scene.toml").write_text(scene.text)
    run_json.write_text(json.dumps({"scene_hash": scene.hash, "version": __version__,
                                    "status": "running"}, indent=1))
    return 0


def _nothing_written(out: Path) -> bool:
    """Only what a start-up leaves before run.json: an empty steps/, scene.toml, *.tmp."""
    if not out.exists():
        return True
    return all(p.name == "scene.toml" or p.name.endswith(".tmp")
               or (p.name == "steps" and p.is_dir() and not any(p.iterdir()))
               for p in out.iterdir())


class ResultWriter:
    def __init__(self, out: Path, system, scene, wall_names, comm, die=None):
        self.out, self.system, self.comm = out, system, comm
        self.die = die
        self.scene = scene
        self.wall_names = wall_names
        self.every = scene.output["every"]
        self.write_contacts = scene.output["contacts"]
        self.written = []       # steps with a step file
        self.x0 = None          # owned positions at the first written state (displacement)
        h5py = _h5()
        if comm.size == 1:
            self.mode = "serial"
        elif h5py.get_config().mpi:
            self.mode = "mpio"
        else:
            self.mode = "gather"
        if comm.rank == 0 and not (out / "summary.csv").exists():
            with open(out / "summary.csv", "w", newline="") as fh:
                csv.writer(fh).writerow(SUMMARY_COLUMNS)

    # summary --------------------------------------------------------------------------
    def append_summary(self, row: dict):
        if self.comm.rank != 0:
            return
        try:
            with open(self.out / "summary.csv", "a", newline="") as fh:
                csv.writer(fh).writerow([_fmt(row.get(c)) for c in SUMMARY_COLUMNS])
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as e:
            raise OutputError(f"cannot write {self.out / 'summary.csv'}: {e.strerror}; "
                              f"the last complete step is {row['step'] - 1}") from None

    # frames -----------------------------------------------------------------------------
    def _open(self, path):
        h5py = _h5()
        if self.mode == "mpio":
            return h5py.File(path, "w", driver="mpio", comm=self.comm)
        return h5py.File(path, "w") if self.comm.rank == 0 else None

    def _write_frame(self, path: Path, attrs: dict, blocked: dict, segments: dict, small: dict):
        """Write one HDF5 file collectively.

        blocked: name -> this rank's gid-block rows (global rows = n particles);
        segments: name -> this rank's rows, concatenated over ranks in rank order;
        small: name -> identical array on every rank (written once).
        """
        comm = self.comm
        if self.mode == "gather":
            blocked = {k: _gather_cat(comm, v) for k, v in blocked.items()}
            segments = {k: _gather_cat(comm, v) for k, v in segments.items()}
        tmp = path.with_name("." + path.name + ".tmp")
        # step files also get an XDMF side file (line geometry, ~as large as the contacts)
        self._check_space(path, blocked, segments, small,
                          factor=2.5 if path.parent.name == "steps" else 1.25)
        try:
            self._write_frame_to(tmp, path, attrs, blocked, segments, small)
        except (OSError, RuntimeError) as e:
            if comm.rank == 0 and tmp.exists():
                tmp.unlink()
            raise OutputError(f"cannot write {path} ({e}); disk full or not writable? The "
                              "files already written are complete; fix the disk and use "
                              "--resume") from None
        comm.Barrier()
        if comm.rank == 0:
            os.replace(tmp, path)
            _fsync_dir(path.parent)
        comm.Barrier()

    def _check_space(self, path, *groups, factor=1.25):
        """Refuse to start a file that cannot fit: a clean error instead of a torn write."""
        local = sum(v.nbytes for g in groups for v in g.values())
        need = self.comm.allreduce(local) * factor + (64 << 10)
        msg = None
        if self.comm.rank == 0:
            free = shutil.disk_usage(path.parent).free
            if free < need:
                msg = (f"disk full: writing {path.name} needs ~{need / 1e6:.1f} MB, "
                       f"{free / 1e6:.1f} MB free in {path.parent}; the files already written "
                       "are complete; free space and use --resume")
        msg = self.comm.bcast(msg, root=0)
        if msg:
            raise OutputError(msg)

    def _write_frame_to(self, tmp, path, attrs, blocked, segments, small):
        comm = self.comm
        f = self._open(tmp)
        lo_b = self.system.part.gid_block()[0] if self.mode == "mpio" else 0
        for name, v in blocked.items():
            n = self.system.part.n_total
            if f is not None:
                d = f.create_dataset(name, (n,) + v.shape[1:], v.dtype)
                if len(v):
                    d[lo_b:lo_b + len(v)] = v
        for name, v in segments.items():
            if self.mode == "mpio":
                counts = comm.allgather(len(v))
                off, tot = sum(counts[:comm.rank]), sum(counts)
            else:
                off, tot = 0, len(v)
            if f is not None:
                d = f.create_dataset(name, (tot,) + v.shape[1:], v.dtype)
                if len(v):
                    d[off:off + len(v)] = v
        if f is not None:
            for name, v in small.items():
                f.create_dataset(name, data=v)
            for k, v in attrs.items():
                f.attrs[k] = v
            f.attrs["complete"] = 1
            f.close()

    def step_data(self, ev, gnl_pp=None, gnl_pw=None):
        """Per-rank arrays of one state: particle rows moved to their gid block, contacts
        of this rank (a pair is written by the owner of its lower-PETSc endpoint, once)."""
        sysm = self.system
        s, c = ev.state, sysm.contacts
        part, no = sysm.part, sysm.n_owned
        gid = sysm.halo.gid
        x = ev.x[:no]
        if self.x0 is None:
            self.x0 = x.copy()
        # per-particle: force-carrying contacts and the sum of their force magnitudes
        act, actw = s.P > 0, s.Pw > 0
        oa, ob = c.owned_a & act, c.owned_b & act
        ncon = (np.bincount(c.a[oa], minlength=no) + np.bincount(c.b[ob], minlength=no)
                + np.bincount(c.wp[actw], minlength=no))[:no]
        fsum = (np.bincount(c.a[oa], s.P[oa], minlength=no)
                + np.bincount(c.b[ob], s.P[ob], minlength=no)
                + np.bincount(c.wp[actw], s.Pw[actw], minlength=no))[:no]
        per = np.column_stack([x, x - self.x0, ncon, fsum])
        block = part.to_gid_blocks(per)
        particles = {"particles/x": block[:, 0:3], "particles/displacement": block[:, 3:6],
                     "particles/contacts": block[:, 6].astype(np.int32),
                     "particles/force_sum": block[:, 7],
                     "particles/rattler":
                         (block[:, 6] < observables.RATTLER_CONTACTS).astype(np.uint8)}
        pp = act & c.owned_a
        pw = actw
        a_pp, a_pw = c.radius(s)
        gnl = np.zeros(c.m) if gnl_pp is None else gnl_pp
        gnlw = np.zeros(len(c.wp)) if gnl_pw is None else gnl_pw
        r = c.r
        n_pp, n_pw = s.n[pp], s.nw[pw]
        rb = r[c.b[pp]]
        point_pp = ev.x[c.b[pp]] + n_pp * (s.d[pp] * rb / (r[c.a[pp]] + rb))[:, None]
        point_pw = ev.x[c.wp[pw]] - n_pw * (r[c.wp[pw]] - s.gamma_w[pw])[:, None]
        sums = part.sum_array([s.P[pp].sum(), pp.sum(), s.Pw[pw].sum(), pw.sum()])
        mean_pp = sums[0] / sums[1] if sums[1] else 1.0
        mean_pw = sums[2] / sums[3] if sums[3] else 1.0
        contacts = {
            "contacts/i": np.concatenate([gid[c.a[pp]], gid[c.wp[pw]]]).astype(np.int64),
            "contacts/j": np.concatenate([gid[c.b[pp]], -1 - c.ww[pw]]).astype(np.int64),
            "contacts/force": np.concatenate([s.P[pp], s.Pw[pw]]),
            "contacts/fbar": np.concatenate([s.P[pp] / mean_pp, s.Pw[pw] / mean_pw]),
            "contacts/overlap": np.concatenate([s.gamma[pp], s.gamma_w[pw]]),
            "contacts/gamma_nl": np.concatenate([gnl[pp], gnlw[pw]]),
            "contacts/radius": np.concatenate([a_pp[pp], a_pw[pw]]),
            "contacts/normal": np.concatenate([n_pp, n_pw]),
            "contacts/point": np.concatenate([point_pp, point_pw]),
        }
        return particles, contacts

    def write_step(self, step: int, attrs: dict, ev, wall_forces, wall_points, row: dict,
                   gnl_pp=None, gnl_pw=None, keep=True, state: dict | None = None):
        """Write one converged step: step file (if kept), index files, summary row, and
        last the checkpoint, whose step number defines the last complete step for --resume."""
        particles, contacts = self.step_data(ev, gnl_pp, gnl_pw)
        small = {"walls/force": wall_forces, "walls/point": wall_points}
        attrs = {**attrs, "step": step, "scene_hash": self.scene.hash}
        if keep:
            step_contacts = contacts if self.write_contacts else {}
            name = f"step_{step:06d}.h5"
            self._write_frame(self.out / "steps" / name, attrs, particles, step_contacts, small)
            self.written.append(step)
            self._write_master()
            if self.comm.rank == 0:
                from gran_petsc.xdmf import write_xdmf

                try:
                    write_xdmf(self.out, self.written)
                except (OSError, RuntimeError) as e:
                    raise OutputError(f"cannot write {self.out / 'results.xdmf'} ({e}); disk "
                                      "full? the step files are complete; use --resume "
                                      "once fixed") from None
        self.append_summary(row)
        # x0 too: a folder resumed without its step files keeps the displacements' origin
        x0 = self.system.part.to_gid_blocks(self.x0)
        self._write_frame(self.out / "checkpoint.h5", {**attrs, **(state or {})},
                          {"particles/x": particles["particles/x"], "particles/x0": x0},
                          self._warm_start(gnl_pp, gnl_pw), {})

    def _warm_start(self, gnl_pp, gnl_pw):
        """The checkpoint's gamma_NL: every nonzero entry of the neighbor list (touching or
        not), keyed by gid pair (j = -1 - wall for a wall), which is what the next step
        starts from, so a resumed nonlocal run repeats the uninterrupted one exactly."""
        if gnl_pp is None:
            return {}
        c, gid = self.system.contacts, self.system.halo.gid
        pp = np.flatnonzero(c.owned_a & (gnl_pp != 0))
        pw = np.flatnonzero(gnl_pw != 0)
        return {"gamma_nl/i": np.concatenate([gid[c.a[pp]], gid[c.wp[pw]]]).astype(np.int64),
                "gamma_nl/j": np.concatenate([gid[c.b[pp]], -1 - c.ww[pw]]).astype(np.int64),
                "gamma_nl/value": np.concatenate([gnl_pp[pp], gnl_pw[pw]])}

    def write_jam_state(self, state: dict, X, X_loose):
        """jamming.jam's checkpoint (before a punch step or a push): scalars and the
        current and last unloaded positions, in bed order like checkpoint.h5."""
        part = self.system.part
        blocks = part.to_gid_blocks(np.column_stack([X.getArray().reshape(-1, 3),
                                                     X_loose.getArray().reshape(-1, 3)]))
        self._write_frame(self.out / "jamming.h5", {**state, "scene_hash": self.scene.hash},
                          {"particles/x": blocks[:, :3], "particles/x_loose": blocks[:, 3:]},
                          {}, {})

    # resume ---------------------------------------------------------------------------------
    def restore(self, last: int):
        """After a crash: keep steps <= last (the checkpoint's), drop anything later or
        half-written, and rebuild the index files."""
        if self.comm.rank == 0:
            for p in self.out.glob("steps/.*.tmp"):
                p.unlink()
            for p in self.out.glob(".*.tmp"):
                p.unlink()
            kept = []
            for p in sorted(self.out.glob("steps/step_*.h5")):
                if p.name.endswith("_xdmf.h5"):
                    continue
                k = int(p.stem.split("_")[1])
                if k > last:
                    p.unlink()
                    side = p.with_name(p.stem + "_xdmf.h5")
                    if side.exists():
                        side.unlink()
                else:
                    kept.append(k)
            self.written = kept
            rows = []
            with open(self.out / "summary.csv", newline="") as fh:
                rd = csv.reader(fh)
                header = next(rd, SUMMARY_COLUMNS)
                rows = [r for r in rd if r and r[0].isdigit() and int(r[0]) <= last]
            tmp = self.out / ".summary.csv.tmp"
            with open(tmp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(header)
                w.writerows(rows)
            os.replace(tmp, self.out / "summary.csv")
            self._write_master()
            from gran_petsc.xdmf import write_xdmf

            write_xdmf(self.out, self.written)
        self.written = self.comm.bcast(self.written, root=0)


    def _write_master(self):
        if self.comm.rank != 0:
            return
        try:
            self._write_master_file()
        except OSError as e:
            raise OutputError(f"cannot write {self.out / 'results.h5'} ({e}); disk full or not "
                              "writable? use --resume once fixed") from None

    def _write_master_file(self):
        h5py = _h5()
        path = self.out / "results.h5"
        tmp = self.out / ".results.h5.tmp"
        sysm = self.system
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = "gran-petsc results"
            f.attrs["version"] = __version__
            f.attrs["scene_hash"] = self.scene.hash
            f.attrs["scene"] = self.scene.text
            f.attrs["n_particles"] = sysm.part.n_total
            g = f.create_group("particles")
            g["radius"] = sysm.r[sysm.part.petsc_of_gid]
            g["species"] = sysm.species[sysm.part.petsc_of_gid]
            m = f.create_group("materials")
            m["E"] = [mat.E for mat in sysm.materials]
            m["nu"] = [mat.nu for mat in sysm.materials]
            w = f.create_group("walls")
            w.attrs["names"] = self.wall_names
            w.attrs["types"] = [wl.kind for wl in sysm.walls]
            w["direction"] = np.array([wl.axis for wl in sysm.walls])
            w["radius"] = np.array([getattr(wl, "radius", np.nan) for wl in sysm.walls])
            if self.die is not None:
                d = f.create_group("die")
                d.attrs["radius"] = self.die.radius
                d.attrs["center"] = list(self.die.center)
                d.attrs["bottom"] = self.die.bottom
            steps = f.create_group("steps")
            for k in self.written:
                steps[str(k)] = h5py.ExternalLink(f"steps/step_{k:06d}.h5", "/")
        os.replace(tmp, path)
        _fsync_dir(self.out)

    @contextmanager
    def finishing(self):
        """run.json's final status for the block: complete, interrupted or failed."""
        status = "failed"
        try:
            yield
            status = "complete"
        except KeyboardInterrupt:
            status = "interrupted"
            raise
        finally:
            self.finish(status)

    def finish(self, status: str):
        if self.comm.rank == 0:
            if status == "complete" and (self.out / "jamming.h5").exists():
                (self.out / "jamming.h5").unlink()
            p = self.out / "run.json"
            try:
                meta = read_run_meta(self.out)
            except UserError:
                meta = {}  # the status matters more than an unreadable old file
            meta["status"] = status
            tmp = self.out / ".run.json.tmp"
            tmp.write_text(json.dumps(meta, indent=1))
            os.replace(tmp, p)


def _gather_cat(comm, v):
    parts = comm.gather(v, root=0)
    if comm.rank == 0:
        return np.concatenate(parts) if parts else v
    return v[:0]


def _read_complete(path: Path, names, hint):
    """attrs and the named datasets of a complete file, or None when there is none."""
    h5py = _h5()
    if not path.exists():
        return None
    try:
        with h5py.File(path, "r") as f:
            if not f.attrs.get("complete"):
                return None
            return (dict(f.attrs), *(f[k][...] for k in names))
    except (OSError, KeyError) as e:
        raise UserError(f"--resume: {path} is unreadable ({e}); {hint}") from None


def read_checkpoint(out: Path):
    """The last complete state of a run, or None: attrs and positions in bed order."""
    return _read_complete(Path(out) / "checkpoint.h5", ["particles/x"],
                          "start again without --resume")


def read_warm_start(out: Path):
    """The checkpoint's gamma_NL as (i, j, value) by gid pair (see ResultWriter._warm_start),
    or None: checkpoints before 2026-12-17 kept touching contacts only, under contacts/."""
    h5py = _h5()
    with h5py.File(Path(out) / "checkpoint.h5", "r") as f:
        if "gamma_nl/i" not in f:
            return None
        return tuple(f[f"gamma_nl/{k}"][...] for k in ("i", "j", "value"))


def read_jam_state(out: Path):
    """An interrupted jamming's last state: (attrs, x, x_loose) in bed order, or None."""
    return _read_complete(Path(out) / "jamming.h5", ["particles/x", "particles/x_loose"],
                          "delete it to jam the bed again from the start")


def read_initial_positions(out: Path):
    """The displacements' origin in bed order: step 0's positions, from its step file or
    else the checkpoint (which keeps them since 2026-12-16); None when neither has them."""
    h5py = _h5()
    p = Path(out) / "steps" / "step_000000.h5"
    if p.exists():
        with h5py.File(p, "r") as f:
            return f["particles/x"][...]
    p = Path(out) / "checkpoint.h5"
    if p.exists():
        with h5py.File(p, "r") as f:
            if "particles/x0" in f:
                return f["particles/x0"][...]
    return None
