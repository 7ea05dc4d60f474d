"""Zonal (axially symmetric about +z) functions: caps, sphere-blocker visibility, clamped cosine, rotation.

A zonal function is stored by its m = 0 coefficients ``z_l = <f, y_l0>`` for l < order, shape
``(..., order)``. Rotating it so its axis points along unit d gives the full SH vector
``f_lm = sqrt(4 pi / (2l+1)) z_l y_lm(d)`` (flat index l*l + l + m, see :mod:`basis`).
"""
from math import pi, sqrt

import numpy as np

from ..errors import SHInputError

from .basis import check_order, eval_basis, band_of_index


def legendre_table(x, order):
    """Legendre polynomials ``P_l(x)`` for l = 0 .. order, shape ``(M, order + 1)`` (Bonnet recurrence)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    out = np.empty((x.size, order + 1))
    out[:, 0] = 1.0
    if order >= 1:
        out[:, 1] = x
    for l in range(1, order):
        out[:, l + 1] = ((2 * l + 1) * x * out[:, l] - l * out[:, l - 1]) / (l + 1)
    return out


def cap_zonal(alpha, order):
    """Zonal coefficients ``(M, order)`` of the indicator of a cap of half-angle ``alpha`` (radians) about +z.

    Closed form with c = cos alpha: ``z_0 = sqrt(pi) (1 - c)``,
    ``z_l = sqrt(pi / (2l+1)) (P_{l-1}(c) - P_{l+1}(c))`` (from the integral of P_l over [c, 1]).
    """
    order = check_order(order)
    a = np.asarray(alpha, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise SHInputError("cap half-angle contains NaN or infinite values")
    c = np.cos(np.clip(a, 0.0, pi))
    p = legendre_table(c, order)
    z = np.empty((a.size, order))
    z[:, 0] = sqrt(pi) * (1.0 - c)
    for l in range(1, order):
        z[:, l] = sqrt(pi / (2 * l + 1)) * (p[:, l - 1] - p[:, l + 1])
    return z


def sphere_visibility_zonal(alpha, order, opacity=1.0):
    """Zonal coefficients ``(M, order)`` of one sphere blocker's visibility ``1 - opacity * cap(alpha)``.

    alpha ``(M,)`` angular radius in radians (``asin(min(1, r/d))``); opacity scalar or ``(M,)`` in [0, 1]
    (transmittance ``1 - opacity``).
    """
    z = cap_zonal(alpha, order)
    o = np.broadcast_to(np.asarray(opacity, dtype=np.float64).reshape(-1), (z.shape[0],))
    vis = -o[:, None] * z
    vis[:, 0] += sqrt(4.0 * pi)
    return vis


def clamped_cosine_zonal(order):
    """Zonal coefficients ``(order,)`` of ``max(0, cos theta)`` about +z.

    ``z_l = 2 pi sqrt((2l+1)/(4 pi)) int_0^1 P_l(t) t dt``, integrated exactly from the power-series
    coefficients of P_l (so ``z_0 = sqrt(pi)/2``, ``z_1 = sqrt(pi/3)``, odd l > 1 give 0).
    """
    order = check_order(order)
    from numpy.polynomial import legendre as npleg
    z = np.empty(order)
    for l in range(order):
        poly = npleg.leg2poly(np.eye(l + 1)[l])  # power-series coefficients of P_l
        integral = sum(cf / (k + 2) for k, cf in enumerate(poly))  # int_0^1 t^(k+1) dt
        z[l] = 2.0 * pi * sqrt((2 * l + 1) / (4.0 * pi)) * integral
    return z


def zonal_rotation_factors(order):
    """``(K,)`` factors ``sqrt(4 pi / (2l+1))`` per flat index (the band of each index)."""
    l = band_of_index(order)
    return np.sqrt(4.0 * pi / (2.0 * l + 1.0))


def rotate_zonal(z, dirs):
    """Rotate zonal functions to axes ``dirs``.

    z ``(M, order)`` or ``(order,)``; dirs ``(M, 3)`` unit vectors (one axis per zonal function; a single
    z row broadcasts over all dirs). Returns ``(M, K)``: ``f_lm = sqrt(4 pi/(2l+1)) z_l y_lm(d)``.
    """
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    order = z.shape[1]
    y = eval_basis(d, order)
    l = band_of_index(order)
    return y * (zonal_rotation_factors(order)[None, :] * z[:, l])
