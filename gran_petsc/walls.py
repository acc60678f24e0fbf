"""Rigid frictionless walls: planes and the inside of cylinders (vectorized geometry).

Each wall gives, for particles at ``x`` [n,3] with radii ``r`` [n]:
  gamma [n]  overlap (> 0 in contact),
  normal [n,3]  direction of the wall's force on the particle (= -grad gamma),
  curv [n]   with grad grad gamma = curv * (I - n n - a a), a = ``axis`` (zero for a plane).
A wall is rigid: its Hertz constant uses E_w, R_w -> infinity (physics.md).
The cylinder is treated as flat in the contact law (choice, physics.md) but its curvature
enters the stiffness exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from gran_petsc.errors import UserError
from gran_petsc.rows import norms, spread


def _unit(v, what):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    if not n > 0:
        raise UserError(f"{what}: direction must be non-zero")
    return v / n


@dataclass(frozen=True)
class Plane:
    name: str
    point: np.ndarray
    normal: np.ndarray
    kind: str = "plane"

    @property
    def axis(self):
        return self.normal  # unused: curv is 0

    def distance(self, x):
        """Signed distance of centres from the plane, positive on the particle side."""
        return (x - self.point) @ self.normal

    def contact(self, x, r):
        gamma = r - self.distance(x)
        normal = np.broadcast_to(self.normal, x.shape)
        return gamma, normal, np.zeros(len(r))

    def moved(self, offset):
        return replace(self, point=self.point + np.asarray(offset, float))


@dataclass(frozen=True)
class Cylinder:
    name: str
    point: np.ndarray
    axis: np.ndarray
    radius: float
    kind: str = "cylinder"

    def _radial(self, x):
        v = x - self.point
        vp = v - np.outer(v @ self.axis, self.axis)
        rp = norms(vp)
        return vp, rp

    def distance(self, x):
        """Distance of centres from the cylinder surface, positive inside."""
        return self.radius - self._radial(x)[1]

    def contact(self, x, r):
        vp, rp = self._radial(x)
        rp = np.maximum(rp, 1e-300)
        gamma = r - (self.radius - rp)
        normal = -vp / spread(rp)
        return gamma, normal, 1.0 / rp

    def moved(self, offset):
        return replace(self, point=self.point + np.asarray(offset, float))


def make_wall(spec):
    """Build a wall from a validated scene WallSpec."""
    where = f"wall {spec.name!r}"
    if spec.type == "plane":
        return Plane(spec.name, np.asarray(spec.point, float), _unit(spec.normal, where))
    return Cylinder(spec.name, np.asarray(spec.point, float), _unit(spec.axis, where),
                    float(spec.radius))


@dataclass(frozen=True)
class Die:
    """Cylindrical die along z with a fixed lower and a moving upper punch."""
    radius: float
    center: tuple
    bottom: float
    height0: float

    def walls(self, height):
        c = np.array([self.center[0], self.center[1], 0.0])
        return [
            Plane("bottom", c + [0, 0, self.bottom], np.array([0.0, 0.0, 1.0])),
            Plane("top", c + [0, 0, self.bottom + height], np.array([0.0, 0.0, -1.0])),
            Cylinder("die", c, np.array([0.0, 0.0, 1.0]), self.radius),
        ]

    @property
    def area(self):
        return math.pi * self.radius**2

    def density(self, solid_volume, height):
        return solid_volume / (self.area * height)

    def compress(self, x, height_from, height_to):
        """Scale the heights above the lower punch with the punch gap (the affine predictor);
        x: (n, 3) positions, changed in place."""
        x[:, 2] = self.bottom + (x[:, 2] - self.bottom) * (height_to / height_from)

    def height_for(self, solid_volume, rho):
        return solid_volume / (self.area * rho)
