"""Macroscopic measurements of an equilibrium state (physics.md definitions).

Pressures: punch = total normal force / (pi R_c^2); die wall = total radial force /
(2 pi R_c h).  Mechanical coordination Z: pair contacts with delta_+/(R_i+R_j) > eps_tol,
averaged over bulk particles (centre farther than gap from every wall surface).
"""

from __future__ import annotations

import math

import numpy as np

# a rattler: fewer force-carrying contacts than d + 1 = 4, so it cannot be force-bearing in 3-D
RATTLER_CONTACTS = 4


def coordination(system, ev, eps_tol, gap):
    """Mean Z over bulk particles (NaN if there are none) and the per-owned-particle Z."""
    c, s = system.contacts, ev.state
    no = system.n_owned
    hit = np.maximum(s.delta, 0.0) / (c.r[c.a] + c.r[c.b]) > eps_tol
    z = (np.bincount(c.a[hit & c.owned_a], minlength=no)[:no]
         + np.bincount(c.b[hit & c.owned_b], minlength=no)[:no])
    x = ev.x[:no]
    bulk = np.ones(no, bool)
    for wall in system.walls:
        bulk &= wall.distance(x) > gap
    tot = system.part.sum_array([z[bulk].sum(), bulk.sum()])
    return (tot[0] / tot[1] if tot[1] else float("nan")), z


def contact_counts(system, ev):
    """Global numbers of force-carrying particle-particle and particle-wall contacts."""
    c, s = system.contacts, ev.state
    n = system.part.sum_array([c.weight[s.P > 0].sum(), (s.Pw > 0).sum()])
    return int(round(n[0])), int(round(n[1]))


def die_pressures(system, ev, wall_forces, die, height):
    """(p_top, p_bottom, p_wall) in MPa; walls 0, 1, 2 are bottom, top, die."""
    c, s = system.contacts, ev.state
    radial = system.part.sum(float(s.Pw[c.ww == 2].sum()))
    return (wall_forces[1, 2] / die.area, -wall_forces[0, 2] / die.area,
            radial / (2.0 * math.pi * die.radius * height))
