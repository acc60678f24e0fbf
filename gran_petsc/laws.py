"""Contact laws: pure, vectorized kernels chosen from a registry by name.

A normal law maps the Hertz constant ``nH`` [m] and effective overlap ``delta`` [m]
(= gamma + gamma_NL) to the force magnitude P and its derivative dP/d(delta).
References: Hertz (1882); Gonzalez & Cuitino, JMPS 60 (2012) 333, doi:10.1016/j.jmps.2011.10.004.
"""

from __future__ import annotations

import math

import numpy as np

from gran_petsc.errors import UserError


def hertz_constant(E1, nu1, R1, E2=np.inf, nu2=0.0, R2=np.inf):
    """n^H = 4/3 [(1-nu1^2)/E1 + (1-nu2^2)/E2]^-1 (1/R1 + 1/R2)^-1/2; E2 = R2 = inf: rigid wall."""
    c = (1.0 - np.square(nu1)) / E1 + (1.0 - np.square(nu2)) / E2
    return 4.0 / 3.0 / c / np.sqrt(1.0 / R1 + 1.0 / R2)


def hertz(nH, delta):
    """P = nH delta_+^(3/2), dP/ddelta = 3/2 nH delta_+^(1/2)."""
    pos = np.maximum(delta, 0.0)
    root = np.sqrt(pos)
    return nH * pos * root, 1.5 * nH * root


def contact_radius(r_star, delta):
    """Hertz contact radius a = sqrt(R* delta_+)."""
    return np.sqrt(r_star * np.maximum(delta, 0.0))


def nonlocal_coefficients(E, nu, R):
    """(k0, a0, a1, a2) of c(theta) = k0 (a0 + a1 s + a2 s^2) / s: fixed per particle, so a
    sweep over many angles evaluates only the polynomial."""
    return ((1.0 + nu) / (4.0 * math.pi * R * E), -2.0 * (1.0 - nu), -2.0 * (1.0 - 2.0 * nu),
            7.0 - 8.0 * nu)


def nonlocal_compliance_at(s, k0, a0, a1, a2):
    return k0 * (a0 + (a1 + a2 * s) * s) / s


def nonlocal_compliance(s, E, nu, R):
    """c(theta) = 1/n^NL for s = sin(theta/2) > 0 (physics.md; paper Eq. 2 inverted).

    Finite wherever n^NL passes through infinity, so sums over contacts stay smooth.
    """
    return nonlocal_compliance_at(s, *nonlocal_coefficients(E, nu, R))


NORMAL_LAWS = {"hertz": hertz}


def get_law(name):
    try:
        return NORMAL_LAWS[name]
    except KeyError:
        raise UserError(f"unknown contact law {name!r}; valid: {', '.join(NORMAL_LAWS)}") from None
