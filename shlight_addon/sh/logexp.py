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
  :func:`sh_log` and :func:`exp_exact` live in :mod:`exact_logexp` (the tables are fitted with them).
* :func:`exp_ol`: optimal linear ``exp*(f^) ~ a(|f^|) 1 + b(|f^|) f^`` from :func:`tables.ol_table`.
* :func:`exp_hde`: scaling and squaring: ``k = ceil(log2(|f^|/tau))`` halvings, OL at the small
  argument, then k projected squarings (triple products).
All functions take ``(..., K)`` arrays, coefficients on the last axis.
"""
import numpy as np

from ..errors import SHInputError

from .basis import SQRT_4PI
from .exact_logexp import LOG_EPS_REL, exp_exact, sh_log
from .products import square, _coeff_count
from .tables import ol_table

__all__ = ["HDE_MAX_SQUARINGS", "HDE_TAU", "LOG_EPS_REL", "SQRT_4PI", "exp_exact", "exp_hde", "exp_ol",
           "hde_squarings", "sh_log", "split_dc"]

#: HDE threshold on |f^| before OL (peer GLSL value)
HDE_TAU = 0.25
#: most squarings HDE performs (the GLSL loop bound); |f^| up to tau * 2^16 is covered
HDE_MAX_SQUARINGS = 16


def split_dc(f):
    """``(dc_scale (...,), f_hat (..., K))`` with ``dc_scale = exp(f_0 / sqrt(4 pi))`` and f_hat's DC set to 0."""
    f = np.asarray(f, dtype=np.float64)
    f_hat = f.copy()
    f_hat[..., 0] = 0.0
    return np.exp(f[..., 0] / SQRT_4PI), f_hat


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
