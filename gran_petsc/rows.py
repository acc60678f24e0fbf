"""Row-wise kernels on [n, 3] arrays (positions, pair vectors, forces).

np.einsum("ij,ij->i") loops over the three columns per row: 3-4x slower than squaring the
whole array and adding its columns (40,000 x 3: 0.26 against 0.07 ms).  Likewise a per-row
factor broadcast as v[:, None] against [n, 3] runs a 3-long inner loop: spread(v) (the three
columns filled, then one contiguous product or quotient) gives the same values 1.6-2.1x faster
(220,000 x 3: a product 0.86 against 1.80 ms, a quotient 0.66 against 1.04 ms).
"""

from __future__ import annotations

import numpy as np


def sq_norms(v: np.ndarray) -> np.ndarray:
    """|v_i|^2 for each row of v [n, 3]."""
    s = np.square(v)
    r = s[:, 0] + s[:, 1]
    r += s[:, 2]
    return r


def norms(v: np.ndarray) -> np.ndarray:
    """|v_i| for each row of v [n, 3]."""
    return np.sqrt(sq_norms(v))


def spread(v: np.ndarray) -> np.ndarray:
    """[n] -> [n, 3]: v_i in each column of row i, an operand for row-wise products and
    quotients with [n, 3] arrays (see the module's note)."""
    out = np.empty((len(v), 3))
    out[:, 0] = v
    out[:, 1] = v
    out[:, 2] = v
    return out
