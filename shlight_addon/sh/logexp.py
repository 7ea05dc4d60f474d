"""SH logarithm and exponential (Ren et al. 2006, "Real-time soft shadows in dynamic scenes using
spherical harmonic exponentiation", SIGGRAPH 2006).

Functions of the product matrix ``M_g`` (:func:`products.product_matrix`) acting on **1** =
``(sqrt(4 pi), 0, ...)``: ``log*(g) = ln(M_g) 1``, ``exp*(f) = exp(M_f) 1``.

* :func:`sh_log`: eigen-decomposition ``M_g = R D R^T``, eigenvalues clamped ``D <- max(D, eps)`` with
  ``eps = eps_rel * max(D)``, then ``f = R q(D) R^T (g - 1)`` with ``q(x) = ln(x)/(x-1)`` (q(1) = 1).
  Without clamping this is exactly ``ln(M_g) 1`` (since ``M_g 1 = g``); with clamping it is the
  regularised form whose single-sphere values match the public SHEXP tables.
* DC isolation: ``exp*(f) = exp(f_0 / sqrt(4 pi)) exp*(f^)`` with ``f^`` = f without its DC term.
* :func:`exp_exact`: eigen-decomposition of ``M_f`` (reference, offline).
* :func:`exp_ol`: optimal linear ``exp*(f^) ~ a(|f^|) 1 + b(|f^|) f^`` from :func:`tables.ol_table`.
* :func:`exp_hde`: scaling and squaring: ``k = ceil(log2(|f^|/tau))`` halvings, OL at the small
  argument, then k projected squarings (triple products).
All functions take ``(..., K)`` arrays, coefficients on the last axis.
"""
from math import pi, sqrt

import numpy as np

from ..errors import SHInputError

from .products import product_matrix, square, _coeff_count

SQRT_4PI = sqrt(4.0 * pi)
#: relative eigenvalue clamp of the regularised log (peer SHEXP value)
LOG_EPS_REL = 0.02
#: HDE threshold on |f^| before OL (peer GLSL value)
HDE_TAU = 0.25
#: most squarings HDE performs (the GLSL loop bound); |f^| up to tau * 2^16 is covered
HDE_MAX_SQUARINGS = 16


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


def split_dc(f):
    """``(dc_scale (...,), f_hat (..., K))`` with ``dc_scale = exp(f_0 / sqrt(4 pi))`` and f_hat's DC set to 0."""
    f = np.asarray(f, dtype=np.float64)
    f_hat = f.copy()
    f_hat[..., 0] = 0.0
    return np.exp(f[..., 0] / SQRT_4PI), f_hat


def exp_exact(f):
    """``exp*(f) = exp(M_f) 1`` by eigen-decomposition of the product matrix; ``(..., K)`` -> ``(..., K)``."""
    f = np.asarray(f, dtype=np.float64)
    _coeff_count(f)
    d, r = np.linalg.eigh(product_matrix(f))
    # exp(M) 1 = R exp(D) R^T 1 and R^T 1 = sqrt(4 pi) * (first row of R)
    return np.einsum("...ij,...j->...i", r, np.exp(d) * r[..., 0, :] * SQRT_4PI)


def _ol_apply(f_hat, table):
    norm = np.sqrt(np.sum(f_hat * f_hat, axis=-1))
    a, b = table.lookup(norm)
    g = f_hat * b[..., None]
    g[..., 0] = a * SQRT_4PI
    return g


def exp_ol(f, table=None):
    """Optimal-linear exponential with DC isolation: ``exp(f_0/sqrt(4pi)) (a(|f^|) 1 + b(|f^|) f^)``.

    table: an :func:`tables.ol_table` of the same order (default: the cached one).
    """
    f = np.asarray(f, dtype=np.float64)
    order = _coeff_count(f)
    if table is None:
        from .tables import ol_table
        table = ol_table(order)
    scale, f_hat = split_dc(f)
    return _ol_apply(f_hat, table) * scale[..., None]


def hde_squarings(norm, tau=HDE_TAU):
    """Number of squarings HDE uses for ``|f^|`` = norm: ``clip(ceil(log2(norm/tau)), 0, HDE_MAX_SQUARINGS)``."""
    norm = np.asarray(norm, dtype=np.float64)
    with np.errstate(divide="ignore"):
        k = np.ceil(np.log2(np.maximum(norm, 1e-300) / tau))
    return np.clip(np.where(norm > tau, k, 0), 0, HDE_MAX_SQUARINGS).astype(np.int64)


def exp_hde(f, tau=HDE_TAU, table=None):
    """Hybrid exponential (scaling and squaring + OL) of ``f (..., K)``; see the module docstring.

    ``f^`` is scaled by ``2^-k`` so that ``|f^| 2^-k <= tau``, exponentiated by OL (DC exact), then squared
    k times with projected triple products; the DC factor ``exp(f_0/sqrt(4 pi))`` is applied last.
    """
    f = np.asarray(f, dtype=np.float64)
    order = _coeff_count(f)
    if tau <= 0.0:
        raise SHInputError("HDE threshold tau must be positive")
    if table is None:
        from .tables import ol_table
        table = ol_table(order)
    scale, f_hat = split_dc(f)
    lead = f.shape[:-1]
    f_hat = f_hat.reshape(-1, f.shape[-1])
    k = hde_squarings(np.sqrt(np.sum(f_hat * f_hat, axis=-1)), tau)
    g = _ol_apply(f_hat * np.exp2(-k.astype(np.float64))[:, None], table)
    for it in range(int(k.max(initial=0))):
        rows = np.nonzero(k > it)[0]
        g[rows] = square(g[rows])
    return g.reshape(lead + (f.shape[-1],)) * scale[..., None]
