"""Exact SH log and exp by eigen-decomposition of the product matrix (see :mod:`logexp` for the maths).

:func:`sh_log` and :func:`exp_exact` are what the precomputed tables (:mod:`tables`) are fitted with, so
they live below both :mod:`tables` and the fast exponentials of :mod:`logexp` (which re-exports them).
"""
import numpy as np

from ..errors import SHInputError

from .basis import SQRT_4PI
from .products import product_matrix, _coeff_count

#: relative eigenvalue clamp of the regularised log (peer SHEXP value)
LOG_EPS_REL = 0.02


def _q(x):
    """ln(x) / (x - 1), continuous at x = 1."""
    d = x - 1.0
    small = np.abs(d) < 1e-6
    safe = np.where(small, 2.0, x)
    return np.where(small, 1.0 - 0.5 * d + d * d / 3.0, np.log(safe) / np.where(small, 1.0, safe - 1.0))


def sh_log(g, eps_rel=LOG_EPS_REL):
    """Regularised SH log of ``g (..., K)`` (a visibility-like vector). Returns ``(..., K)``.

    Eigenvalues of ``M_g`` below ``eps_rel * max eigenvalue`` are raised to it (visibility vectors have
    near-zero or negative eigenvalues where ln is undefined). Raises ValueError for non-finite input
    or a vector whose product matrix has no positive eigenvalue.
    """
    g = np.asarray(g, dtype=np.float64)
    if not np.all(np.isfinite(g)):
        raise SHInputError("SH vector contains NaN or infinite values")
    _coeff_count(g)
    d, r = np.linalg.eigh(product_matrix(g))
    top = d[..., -1:]
    if np.any(top <= 0.0):
        raise SHInputError("product matrix has no positive eigenvalue: the log of this SH vector is undefined")
    dc = np.maximum(d, eps_rel * top)
    h = g.copy()
    h[..., 0] -= SQRT_4PI
    proj = np.einsum("...ji,...j->...i", r, h)
    return np.einsum("...ij,...j->...i", r, _q(dc) * proj)


def exp_exact(f):
    """``exp*(f) = exp(M_f) 1`` by eigen-decomposition of the product matrix; ``(..., K)`` -> ``(..., K)``."""
    f = np.asarray(f, dtype=np.float64)
    _coeff_count(f)
    d, r = np.linalg.eigh(product_matrix(f))
    # exp(M) 1 = R exp(D) R^T 1 and R^T 1 = sqrt(4 pi) * (first row of R)
    return np.einsum("...ij,...j->...i", r, np.exp(d) * r[..., 0, :] * SQRT_4PI)
