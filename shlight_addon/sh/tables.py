"""Precomputed tables for log-space sphere blockers (SHEXP): single-sphere log table and OL a/b table.

Both are built in memory on first use and cached per order (a few seconds at order 6).

* :func:`blocker_log_table`: zonal log coefficients ``f_l0`` (l < order) of ONE sphere blocker about +z,
  visibility ``1 - opacity * cap(alpha)``, on a grid uniform in alpha over [0, pi/2] (1024 samples:
  eigenvalue clamping puts kinks in these curves) times a uniform opacity grid over [0, 1].
  Rotate a looked-up row to the sphere's direction with :func:`zonal.rotate_zonal` and sum over spheres.
* :func:`ol_table`: a(|f^|), b(|f^|) of the optimal linear exponential ``exp*(f^) ~ a 1 + b f^``, fitted
  over sums of random sphere blockers: for each sample the exact DC-isolated exponential ĝ is computed,
  then per |f^| (Gaussian-kernel bins): ``a = 1 + c |f^|^2`` with c the least-squares fit of
  ``ĝ_0/sqrt(4 pi) - 1`` (DC exact on average) and
  ``b = sum <ĝ, f^> / sum <f^, f^>`` (least squares along f^).
"""
from functools import lru_cache
from math import ceil, pi, sqrt

import numpy as np

from ..errors import SHInputError

from .basis import SQRT_4PI, check_order, sh_index
from .exact_logexp import LOG_EPS_REL, exp_exact, sh_log
from .sampling import fibonacci_sphere
from .zonal import rotate_zonal, sphere_visibility_zonal

N_ALPHA = 1024
N_OPACITY = 16
ALPHA_MAX = pi / 2.0


def zonal_indices(order):
    """Flat indices ``(order,)`` of the m = 0 coefficients ``l*l + l``."""
    return np.array([sh_index(l, 0) for l in range(order)], dtype=np.int64)


def zonal_to_full(z):
    """Place zonal coefficients ``(..., order)`` into full SH vectors ``(..., order**2)`` (m = 0 slots)."""
    z = np.asarray(z, dtype=np.float64)
    order = z.shape[-1]
    out = np.zeros(z.shape[:-1] + (order * order,))
    out[..., zonal_indices(order)] = z
    return out


def _uniform_lerp(x, n, x_max):
    """Index i0 (clamped to [0, n-2]) and weight t for linear interpolation on a uniform grid of n samples."""
    fx = np.clip(np.asarray(x, dtype=np.float64) / x_max, 0.0, 1.0) * (n - 1)
    i0 = np.minimum(np.floor(fx).astype(np.int64), n - 2)
    return i0, fx - i0


class BlockerLogTable:
    """Single-sphere log table of one order.

    ``.alpha (n_alpha,)`` radians uniform on [0, pi/2]; ``.opacity (n_op,)`` uniform on [0, 1];
    ``.values (n_op, n_alpha, order) float32`` = m = 0 log coefficients f_l0.
    """

    def __init__(self, order, n_alpha=N_ALPHA, n_opacity=N_OPACITY, eps_rel=LOG_EPS_REL):
        self.order = check_order(order, lo=2)
        if n_alpha < 2 or n_opacity < 2:
            raise SHInputError("blocker table needs at least 2 samples on each axis")
        self.alpha = np.linspace(0.0, ALPHA_MAX, int(n_alpha))
        self.opacity = np.linspace(0.0, 1.0, int(n_opacity))
        op, al = np.meshgrid(self.opacity, self.alpha, indexing="ij")
        vis = sphere_visibility_zonal(al.ravel(), self.order, op.ravel())
        f = sh_log(zonal_to_full(vis), eps_rel)
        self.values64 = f[:, zonal_indices(self.order)].reshape(op.shape + (self.order,))
        self.values = self.values64.astype(np.float32)
        self._rows64 = None      # float64 rows for lookup_rows, made on first use
        self._opacity_rows = {}  # lookup_rows at one opacity: {(opacity index, fraction): rows}

    def lookup(self, alpha, opacity=1.0):
        """Bilinear lookup: alpha ``(M,)`` radians (clamped to [0, pi/2]), opacity scalar or ``(M,)`` in [0, 1].

        Returns ``(M, order)`` float64 zonal log coefficients (from the float32 table, as the GPU sees it).
        Linear in alpha on the uniform grid with index ``alpha / (pi/2) * (n_alpha - 1)``, same in opacity.
        """
        rows = self.lookup_rows(alpha, opacity)
        out = np.empty(rows.shape[::-1])
        out[...] = rows.T
        return out

    def lookup_rows(self, alpha, opacity=1.0):
        """:meth:`lookup` as rows: ``(order, M)`` float64 (contiguous rows; what the frame culling sums)."""
        a = np.asarray(alpha, dtype=np.float64).reshape(-1)
        o = np.broadcast_to(np.asarray(opacity, dtype=np.float64).reshape(-1), a.shape)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(o))):
            raise SHInputError("blocker angle or opacity contains NaN or infinite values")
        n_a = self.alpha.size
        rows = self._rows64
        if rows is None:        # (order, n_op * n_alpha) float64 copy of the float32 table
            rows = self._rows64 = np.ascontiguousarray(self.values.astype(np.float64).reshape(-1, self.order).T)
        ia, ta = _uniform_lerp(a, n_a, ALPHA_MAX)
        if o.size and np.all(o == o[0]):                  # one opacity (the usual case): one row, made once
            io, to = _uniform_lerp(o[:1], self.opacity.size, 1.0)
            key = (int(io[0]), float(to[0]))
            cache = self._opacity_rows
            row = cache.get(key)
            if row is None:      # interpolated in opacity first, as the shader's rows (``opacity_rows``)
                i0 = key[0] * n_a
                row = cache[key] = np.ascontiguousarray(rows[:, i0:i0 + n_a] * (1.0 - key[1])
                                                        + rows[:, i0 + n_a:i0 + 2 * n_a] * key[1])
            return np.take(row, ia, axis=1) * (1.0 - ta) + np.take(row, ia + 1, axis=1) * ta
        else:
            io, to = _uniform_lerp(o, self.opacity.size, 1.0)
        i = io * n_a + ia
        lo = np.take(rows, i, axis=1) * (1.0 - ta) + np.take(rows, i + 1, axis=1) * ta
        hi = np.take(rows, i + n_a, axis=1) * (1.0 - ta) + np.take(rows, i + n_a + 1, axis=1) * ta
        return lo * (1.0 - to) + hi * to

    @property
    def rows_per_opacity(self):
        """Texture rows per opacity sample: ``ceil(order / 4)`` RGBA texels hold the order coefficients."""
        return int(ceil(self.order / 4.0))

    def opacity_rows(self, opacities):
        """``(R, n_alpha, order) float32``: the table interpolated in opacity (linearly, as :meth:`lookup`) at
        each of ``opacities (R,)``; what is left per pixel is the linear interpolation in alpha (two
        texels instead of four on the GPU, ``shl_blocker_zonal_row``)."""
        o = np.asarray(opacities, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(o)):
            raise SHInputError("blocker opacity contains NaN or infinite values")
        io, to = _uniform_lerp(o, self.opacity.size, 1.0)
        v = self.values.astype(np.float64)
        to = to[:, None, None]
        return (v[io] * (1.0 - to) + v[io + 1] * to).astype(np.float32)

    def texture_data(self, opacities=None):
        """RGBA32F texture array ``(height, width, 4) float32`` for the GPU: the table's own opacity samples,
        or with ``opacities (R,)`` one row set per given opacity (:meth:`opacity_rows`).

        Layout: ``width = n_alpha``, ``height = n_op * ceil(order/4)`` (n_op = R with ``opacities``); texel
        (x = alpha index, y = opacity_index * ceil(order/4) + q), channel c holds ``f_{l = 4q + c}`` (unused
        channels 0). Row y = 0 is the first row uploaded (texelFetch(ivec2(x, y))). Flatten C-order for
        gpu.types.Buffer.
        """
        rows = self.rows_per_opacity
        values = self.values if opacities is None else self.opacity_rows(opacities)
        n_op, n_a, order = values.shape
        padded = np.zeros((n_op, n_a, rows * 4), dtype=np.float32)
        padded[:, :, :order] = values
        tex = padded.reshape(n_op, n_a, rows, 4).transpose(0, 2, 1, 3).reshape(n_op * rows, n_a, 4)
        return np.ascontiguousarray(tex)


@lru_cache(maxsize=None)
def _blocker_log_table_cached(order, n_alpha, n_opacity):
    return BlockerLogTable(order, n_alpha, n_opacity)


def blocker_log_table(order, n_alpha=N_ALPHA, opacities=N_OPACITY):
    """Cached :class:`BlockerLogTable`; ``opacities`` = number of uniform opacity samples on [0, 1]
    (or a sequence of them, which must be uniform from 0 to 1 so the GPU can index it)."""
    if np.ndim(opacities) == 0:
        n_op = int(opacities)
    else:
        ops = np.asarray(opacities, dtype=np.float64)
        if ops.size < 2 or not np.allclose(ops, np.linspace(0.0, 1.0, ops.size), atol=1e-9):
            raise SHInputError("blocker table opacities must be uniformly spaced from 0 to 1")
        n_op = ops.size
    return _blocker_log_table_cached(check_order(order, lo=2), int(n_alpha), n_op)


def random_blocker_logs(order, n_sets, rng, table=None, max_blockers=64):
    """Log vectors ``(n_sets, K)`` of random sphere-blocker sets (the OL fitting distribution).

    Each set: blocker count log-uniform in [1, max_blockers]; directions uniform over the cap above 10 degrees
    elevation about +z (blockers above a receiver; the fit is rotation invariant); angular radius
    uniform in [3, 35] degrees (sets of more than 16 blockers: [3, 15] degrees); opacity 1 for 3/4 of
    the sets, else uniform in [0.2, 1] per blocker. Logs come from the blocker table.
    """
    table = table or blocker_log_table(order)
    counts = np.floor(np.exp(rng.uniform(0.0, np.log(max_blockers + 1), n_sets))).astype(np.int64)
    counts = np.clip(counts, 1, max_blockers)
    set_of = np.repeat(np.arange(n_sets), counts)
    total = set_of.size
    # above a receiver's tangent plane: z = sin(elevation) uniform in [sin 10 deg, 1]
    z = rng.uniform(np.sin(np.radians(10.0)), 1.0, total)
    phi = rng.uniform(0.0, 2.0 * pi, total)
    rxy = np.sqrt(1.0 - z * z)
    dirs = np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1)
    hi = np.where(counts[set_of] > 16, 15.0, 35.0)
    alpha = np.radians(3.0 + rng.uniform(0.0, 1.0, total) * (hi - 3.0))
    translucent = rng.random(n_sets) < 0.25
    opacity = np.where(translucent[set_of], rng.uniform(0.2, 1.0, total), 1.0)
    logs = rotate_zonal(table.lookup(alpha, opacity), dirs)
    out = np.zeros((n_sets, order * order))
    np.add.at(out, set_of, logs)
    return out


class OLTable:
    """Optimal-linear exponential coefficients on a uniform grid of ``|f^|``.

    ``.norms (n,)`` from 0 to ``.norm_max``; ``.a``, ``.b`` ``(n,)`` float64 (a(0) = b(0) = 1).
    """

    def __init__(self, order, n_norm=256, n_sets=6000, seed=20060731):
        self.order = check_order(order, lo=2)
        rng = np.random.default_rng(seed)
        f = random_blocker_logs(self.order, n_sets, rng)
        # scaled copies populate small norms (t f^ is the log of a fainter blocker set)
        f = np.concatenate([f, f * rng.uniform(0.0, 1.0, (n_sets, 1))])
        f[:, 0] = 0.0
        g = exp_exact(f)
        norm = np.sqrt(np.sum(f * f, axis=1))
        self.norm_max = float(np.quantile(norm, 0.99))
        self.norms = np.linspace(0.0, self.norm_max, int(n_norm))
        h = 2.0 * (self.norms[1] - self.norms[0])
        w = np.exp(-0.5 * ((norm[None, :] - self.norms[:, None]) / h) ** 2)  # (n_norm, samples)
        g_dot_f = np.sum(g[:, 1:] * f[:, 1:], axis=1)
        # a = 1 + c(n) n^2 with c fitted by kernel-weighted least squares (a - 1 grows like n^2 / (8 pi):
        # fitting c instead of a removes the bias of averaging a convex curve over a bin)
        n2 = norm * norm
        c = (w @ ((g[:, 0] / SQRT_4PI - 1.0) * n2)) / np.maximum(w @ (n2 * n2), 1e-300)
        self.a = 1.0 + c * self.norms ** 2
        self.b = (w @ g_dot_f) / np.maximum(w @ (norm * norm), 1e-300)
        self.a[0] = self.b[0] = 1.0
        self.samples = int(norm.size)

    def lookup(self, norm):
        """``(a, b)`` at ``norm`` (any shape), linear interpolation, clamped to the table range."""
        n = np.asarray(norm, dtype=np.float64)
        return np.interp(n, self.norms, self.a), np.interp(n, self.norms, self.b)

    def texture_data(self):
        """``(n, 2) float32``: column 0 = a, column 1 = b, row i at ``|f^| = i * norm_max / (n - 1)``."""
        return np.stack([self.a, self.b], axis=1).astype(np.float32)


@lru_cache(maxsize=None)
def ol_table(order):
    """Cached :class:`OLTable` of ``order``."""
    return OLTable(order)
