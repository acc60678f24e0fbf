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
    # (nH pos) root and (1.5 nH) root, in place: the same values to the last bit (a
    # Newton-Krylov step of tests/test_nonlocal.py sits on round-off) with fewer temporaries
    P = np.multiply(nH, pos)
    P *= root
    dP = np.multiply(1.5, nH)
    dP *= root
    return P, dP


def contact_radius(r_star, delta):
    """Hertz contact radius a = sqrt(R* delta_+)."""
    return np.sqrt(r_star * np.maximum(delta, 0.0))


def nonlocal_coefficients(E, nu, R):
    """(b0, b1, b2) of c(theta) = b0 / s + b1 + b2 s, s = sin(theta/2): fixed per particle,
    so a sweep over many angles evaluates only these three terms."""
    k0 = (1.0 + nu) / (4.0 * math.pi * R * E)
    return -2.0 * (1.0 - nu) * k0, -2.0 * (1.0 - 2.0 * nu) * k0, (7.0 - 8.0 * nu) * k0


def nonlocal_compliance_at(s, b0, b1, b2, out=None):
    """c(theta) from the terms of nonlocal_coefficients (into out if given)."""
    c = np.divide(b0, s, out=out)
    c += b1
    c += b2 * s
    return c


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
