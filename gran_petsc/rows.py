"""Row-wise kernels on [n, 3] arrays (positions, pair vectors, forces).

np.einsum("ij,ij->i") loops over the three columns per row: 3-4x slower than squaring the
whole array and adding its columns (40,000 x 3: 0.26 against 0.07 ms).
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
