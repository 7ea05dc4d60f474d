"""Real orthonormal spherical-harmonics basis.

Conventions (used everywhere in shlight, numpy and GLSL alike):

* **Order** ``n`` means the bands ``l = 0 .. n-1``; there are ``K = n*n`` coefficients
  (Sloan / Ren et al. convention: order 4 = 16 coefficients).
* **Index** of coefficient (l, m), ``-l <= m <= l``: ``i = l*l + l + m``.
* **Normalisation**: orthonormal on the unit sphere, ``integral y_i y_j dw = delta_ij``.
  The constant function 1 projects to ``(sqrt(4 pi), 0, ..., 0)``.
* **Phase**: Condon-Shortley phase included (as Blender's EEVEE), so
  ``y_1,-1 = -0.4886 y``, ``y_1,0 = 0.4886 z``, ``y_1,1 = -0.4886 x``.
* Real form: ``y_lm = sqrt(2) K_lm P_l^m(cos t) cos(m p)`` for m > 0,
  ``sqrt(2) K_l|m| P_l^|m|(cos t) sin(|m| p)`` for m < 0, ``K_l0 P_l(cos t)`` for m = 0,
  ``K_lm = sqrt((2l+1)/(4 pi) (l-|m|)!/(l+|m|)!)``; t is the polar angle from +z, p the azimuth from +x
  towards +y (Blender's Z-up world, right handed).
* Directions are unit vectors, shape ``(N, 3)``, in whatever space the caller states (world space
  unless a function says otherwise).
"""
from math import factorial, pi, sqrt

import numpy as np

from ..errors import SHInputError

MAX_ORDER = 8

#: sqrt(4 pi): the DC coefficient of the constant function 1.
SQRT_4PI = sqrt(4.0 * pi)
#: y_00 = 1 / sqrt(4 pi).
Y00 = 1.0 / SQRT_4PI


def sh_count(order):
    """Number of coefficients ``K = order**2`` for bands ``l < order``."""
    return int(order) * int(order)


def sh_index(l, m):
    """Flat index of coefficient (l, m): ``l*l + l + m``."""
    return l * l + l + m


def band_of_index(order):
    """Array ``(K,)`` giving the band l of every flat index."""
    return np.concatenate([np.full(2 * l + 1, l) for l in range(order)]).astype(np.int64)


def m_of_index(order):
    """Array ``(K,)`` giving m of every flat index."""
    return np.concatenate([np.arange(-l, l + 1) for l in range(order)]).astype(np.int64)


def check_order(order, lo=1, hi=MAX_ORDER):
    if int(order) != order or not (lo <= order <= hi):
        raise SHInputError("SH order must be an integer in [%d, %d], got %r" % (lo, hi, order))
    return int(order)


def _k_lm(l, m):
    m = abs(m)
    return sqrt((2 * l + 1) / (4.0 * pi) * factorial(l - m) / factorial(l + m))


def eval_basis(dirs, order):
    """Evaluate all basis functions at unit directions.

    dirs: ``(N, 3)`` unit vectors (not re-normalised). Returns ``(N, order**2)`` float64 (the transpose
    of :func:`eval_basis_rows`).
    """
    rows = eval_basis_rows(dirs, order)
    out = np.empty(rows.shape[::-1])
    out[...] = rows.T
    return out


def eval_basis_rows(dirs, order):
    """All basis functions at unit directions ``dirs (N, 3)`` as rows: ``(order**2, N)`` float64 (each row
    contiguous; ~4x faster than filling the columns of an ``(N, K)`` array for large N).

    Uses the associated-Legendre recurrence on ``Q_l^m = P_l^m / sin^m(t)`` (a polynomial in z)
    times ``Re/Im (x + i y)^m``, so no trigonometric functions and no pole singularities.
    """
    order = check_order(order)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    x, y, z = (np.ascontiguousarray(d[:, i]) for i in range(3))
    n = d.shape[0]
    out = np.empty((order * order, n), dtype=np.float64)
    # (x + i y)^m as real and imaginary parts, by repeated complex multiplication.
    cos_m = [np.ones(n)]
    sin_m = [np.zeros(n)]
    for m in range(1, order):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(c * x - s * y)
        sin_m.append(c * y + s * x)
    q_mm = 1.0  # Q_m^m = (-1)^m (2m-1)!!, Condon-Shortley phase included
    for m in range(order):
        if m > 0:
            q_mm = -q_mm * (2 * m - 1)
        q_prev2 = None
        q_prev = q_mm                     # Q_l^m for l = m is the constant q_mm
        for l in range(m, order):
            if l == m:
                q = q_mm
            elif l == m + 1:
                q = z * ((2 * m + 1) * q_mm)
            else:
                q = ((2 * l - 1) * z * q_prev - (l + m - 1) * q_prev2) / (l - m)
            if l > m:
                q_prev2, q_prev = q_prev, q
            k = _k_lm(l, m)
            if m == 0:
                out[sh_index(l, 0)] = k * q
            else:
                kq = (sqrt(2.0) * k) * q
                np.multiply(cos_m[m], kq, out=out[sh_index(l, m)])
                np.multiply(sin_m[m], kq, out=out[sh_index(l, -m)])
    return out


def eval_function(coeffs, dirs):
    """Evaluate SH vectors at directions.

    coeffs: ``(K,)`` or ``(K, C)``; dirs ``(N, 3)``. Returns ``(N,)`` or ``(N, C)``.
    """
    coeffs = np.asarray(coeffs, dtype=np.float64)
    order = int(round(sqrt(coeffs.shape[0])))
    if order * order != coeffs.shape[0]:
        raise SHInputError("coefficient count %d is not a square" % coeffs.shape[0])
    return eval_basis(dirs, order) @ coeffs
