"""Generated beds: radii, species and ballistic deposition into the scene's die.

Deposition is sequential, so rank 0 builds the bed and broadcasts it: the same seed gives
the same bed, bit for bit, on any number of ranks.
"""

from __future__ import annotations

import numpy as np

from gran_petsc.bed import Bed
from gran_petsc.deposition import ballistic_deposition, sample_radii


def deposit(scene) -> Bed:
    p, d = scene.particles, scene.die
    rng = np.random.default_rng(p["seed"])
    r = sample_radii(p["count"], p["radius"], p["distribution"], p["spread"], rng=rng)
    species = np.zeros(len(r), np.int64)
    if p["species_fractions"] is not None:
        f = np.asarray(p["species_fractions"], float)
        species = rng.choice(len(f), size=len(r), p=f / f.sum()).astype(np.int64)
    floor = d["bottom"] if d["bottom"] is not None else 0.0
    max_height = d["height"]
    x = ballistic_deposition(r, d["radius"], floor_z=floor, center=tuple(d["center"]),
                             rng=rng, max_height=max_height)
    return Bed(x=x, r=r, species=species)


def generate_bed(scene, comm) -> Bed:
    bed, err = None, None
    if comm.rank == 0:
        try:
            bed = deposit(scene)
        except Exception as e:  # re-raised on every rank below
            err = e
    bed, err = comm.bcast((bed, err), root=0)
    if err is not None:
        raise err
    return bed
