"""Projection of sampled spherical functions and equirectangular images onto the SH basis.

Conventions as in :mod:`basis` (order n = bands l < n, K = n*n, index l*l + l + m, Z up).
"""
from math import pi

import numpy as np

from ..errors import SHInputError

from .basis import check_order, eval_basis


def project_samples(dirs, values, order, weights=None):
    """Project samples ``values`` taken at unit ``dirs`` onto SH.

    dirs ``(N, 3)``; values ``(N,)`` or ``(N, C)``; weights ``(N,)`` quadrature weights in steradians
    (default ``4 pi / N`` each, i.e. a uniform full-sphere set). Returns ``(K,)`` or ``(K, C)`` float64:
    ``c_i = sum_s w_s y_i(d_s) v_s``.
    """
    order = check_order(order)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(values, dtype=np.float64)
    if v.shape[0] != d.shape[0]:
        raise SHInputError("values have %d rows but there are %d directions" % (v.shape[0], d.shape[0]))
    if weights is None:
        w = np.full(d.shape[0], 4.0 * pi / max(1, d.shape[0]))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != d.shape[0]:
            raise SHInputError("weights have %d entries but there are %d directions" % (w.shape[0], d.shape[0]))
    y = eval_basis(d, order) * w[:, None]
    return y.T @ v


def equirect_angles(height, width):
    """Polar angle ``theta (H,)`` of each pixel-row centre and azimuth ``phi (W,)`` of each column centre.

    Blender/Cycles Environment Texture, equirectangular projection (Cycles
    ``direction_to_equirectangular`` with range ``(-2 pi, pi, -pi, pi)``):
    ``u = (pi - atan2(y, x)) / (2 pi)``, ``v = 1 - acos(z) / pi``, with (u, v) in [0, 1]^2 the image
    coordinate, v = 0 at the BOTTOM row. So the image centre looks along +x, u grows towards -y
    (phi = pi - 2 pi u), the top row is the zenith +z. Row ``r`` of ``image.pixels`` (row 0 = bottom)
    has centre ``v = (r + 0.5) / H`` and ``theta = pi (1 - v)``; column ``c``: ``u = (c + 0.5) / W``.
    """
    v = (np.arange(height, dtype=np.float64) + 0.5) / height
    u = (np.arange(width, dtype=np.float64) + 0.5) / width
    return pi * (1.0 - v), pi - 2.0 * pi * u


def equirect_directions(height, width):
    """Unit direction ``(H, W, 3)`` of every pixel centre of a Blender equirectangular image.

    Row 0 is the bottom of the picture (as ``image.pixels``); see :func:`equirect_angles` for the mapping.
    """
    theta, phi = equirect_angles(height, width)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(np.broadcast_arrays(st * np.cos(phi)[None, :], st * np.sin(phi)[None, :], ct), axis=-1)


def equirect_solid_angles(height, width):
    """Exact solid angle ``(H,)`` in steradians of one pixel in each row (same for every column).

    Row r spans theta in [pi (1 - (r+1)/H), pi (1 - r/H)], phi over 2 pi / W, so
    ``omega_r = (2 pi / W) (cos theta_top - cos theta_bottom)``; the rows sum to 4 pi / W.
    """
    edges = pi * (1.0 - np.arange(height + 1, dtype=np.float64) / height)  # theta at row edges
    return (2.0 * pi / width) * (np.cos(edges[1:]) - np.cos(edges[:-1]))


def project_equirect(image, order):
    """Project an equirectangular environment image onto SH.

    image: ``(H, W, C)`` float (``image.pixels`` reshaped, row 0 = bottom, as Blender stores it; C = 3
    or 4, every channel is projected). Each pixel is a constant over its exact solid angle
    (:func:`equirect_solid_angles`) evaluated at its centre direction (:func:`equirect_directions`).
    Returns ``(K, C)`` float64 (radiance SH when the pixels are radiance).
    """
    order = check_order(order)
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise SHInputError("equirectangular image must have shape (H, W, C), got %r" % (np.shape(image),))
    if not np.all(np.isfinite(img)):
        raise SHInputError("equirectangular image contains NaN or infinite pixels")
    h, w, c = img.shape
    dirs = equirect_directions(h, w).reshape(-1, 3)
    weights = np.repeat(equirect_solid_angles(h, w), w)
    out = np.zeros((order * order, c))
    rows_per_chunk = max(1, 65536 // w)  # bound memory for large HDRIs
    for r0 in range(0, h, rows_per_chunk):
        sl = slice(r0 * w, min(h, r0 + rows_per_chunk) * w)
        y = eval_basis(dirs[sl], order) * weights[sl, None]
        out += y.T @ img.reshape(-1, c)[sl]
    return out
