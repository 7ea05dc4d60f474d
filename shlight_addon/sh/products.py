"""SH products: the triple-product (real Gaunt) tensor, projected products, product matrices.

``Gamma_ijk = int y_i y_j y_k dw`` over the unit sphere (real orthonormal basis of :mod:`basis`).
The projected (order-truncated) product of f and g is ``(f*g)_i = sum_jk Gamma_ijk f_j g_k``; the
product matrix of f is ``(M_f)_ik = sum_j Gamma_ijk f_j`` (symmetric, ``f*g = M_f g``, ``M_1 = I``).

Gamma is computed exactly in closed form: complex Gaunt coefficients from Wigner 3j symbols
(Racah's factorial formula in exact rational arithmetic), then the unitary change to the real basis
(Condon-Shortley phase on both sides). :func:`gaunt_quadrature` is an independent dense reference
(Gauss-Legendre in cos(theta) x uniform phi, exact for the polynomial degree involved).
"""
from fractions import Fraction
from functools import lru_cache
from math import factorial, pi, sqrt

import numpy as np

from ..errors import SHInputError

from .basis import check_order, eval_basis, sh_index

#: entries of |Gamma| below this are structural zeros (the closed form gives them at rounding level)
GAUNT_ZERO = 1e-12
#: rows processed at once by the batched products (bounds temporary memory)
CHUNK_ROWS = 8192


@lru_cache(maxsize=None)
def wigner_3j(j1, j2, j3, m1, m2, m3):
    """Wigner 3j symbol for integer arguments, exact (Racah formula), returned as float."""
    if m1 + m2 + m3 != 0 or abs(m1) > j1 or abs(m2) > j2 or abs(m3) > j3:
        return 0.0
    if j3 < abs(j1 - j2) or j3 > j1 + j2:
        return 0.0
    f = factorial
    delta = Fraction(f(j1 + j2 - j3) * f(j1 - j2 + j3) * f(-j1 + j2 + j3), f(j1 + j2 + j3 + 1))
    pref = delta * f(j1 + m1) * f(j1 - m1) * f(j2 + m2) * f(j2 - m2) * f(j3 + m3) * f(j3 - m3)
    kmin = max(0, j2 - j3 - m1, j1 - j3 + m2)
    kmax = min(j1 + j2 - j3, j1 - m1, j2 + m2)
    s = Fraction(0)
    for k in range(kmin, kmax + 1):
        den = (f(k) * f(j3 - j2 + k + m1) * f(j3 - j1 + k - m2) * f(j1 + j2 - j3 - k)
               * f(j1 - k - m1) * f(j2 - k + m2))
        s += Fraction((-1) ** k, den)
    sign = -1.0 if (j1 - j2 - m3) % 2 else 1.0
    return sign * float(s) * sqrt(float(pref))


def complex_to_real_matrix(order):
    """Unitary ``U (K, K)`` with ``y = U Y``: real SH from complex ``Y_l^m`` (both with Condon-Shortley phase).

    m > 0: ``y_lm = (Y^m + (-1)^m Y^-m)/sqrt2``; m < 0: ``y_l-|m| = (Y^|m| - (-1)^|m| Y^-|m|)/(i sqrt2)``.
    """
    k = order * order
    u = np.zeros((k, k), dtype=np.complex128)
    r2 = 1.0 / sqrt(2.0)
    for l in range(order):
        u[sh_index(l, 0), sh_index(l, 0)] = 1.0
        for m in range(1, l + 1):
            s = (-1.0) ** m
            u[sh_index(l, m), sh_index(l, m)] = r2
            u[sh_index(l, m), sh_index(l, -m)] = s * r2
            u[sh_index(l, -m), sh_index(l, m)] = -1j * r2
            u[sh_index(l, -m), sh_index(l, -m)] = 1j * s * r2
    return u


def gaunt_dense_closed_form(order):
    """Dense real Gaunt tensor ``(K, K, K)`` from the exact closed form."""
    order = check_order(order)
    k = order * order
    g = np.zeros((k, k, k), dtype=np.complex128)
    for l1 in range(order):
        for l2 in range(order):
            for l3 in range(abs(l1 - l2), min(order - 1, l1 + l2) + 1):
                if (l1 + l2 + l3) % 2:
                    continue
                w0 = wigner_3j(l1, l2, l3, 0, 0, 0)
                norm = sqrt((2 * l1 + 1) * (2 * l2 + 1) * (2 * l3 + 1) / (4.0 * pi)) * w0
                for m1 in range(-l1, l1 + 1):
                    for m2 in range(-l2, l2 + 1):
                        m3 = -m1 - m2
                        if abs(m3) > l3:
                            continue
                        g[sh_index(l1, m1), sh_index(l2, m2), sh_index(l3, m3)] = \
                            norm * wigner_3j(l1, l2, l3, m1, m2, m3)
    u = complex_to_real_matrix(order)
    real = np.einsum("ap,bq,cr,pqr->abc", u, u, u, g, optimize=True)
    if np.abs(real.imag).max() > 1e-10:
        raise ArithmeticError("real Gaunt tensor has an imaginary part: basis change is inconsistent")
    return real.real


def gaunt_quadrature(order):
    """Dense real Gaunt tensor ``(K, K, K)`` by quadrature (independent reference for tests).

    Gauss-Legendre in t = cos(theta) with n_t nodes (exact to degree 2 n_t - 1 >= 3(order-1)) times
    n_phi = 3 order uniform azimuths (exact for trigonometric degree < n_phi).
    """
    order = check_order(order)
    deg = 3 * (order - 1)
    nt = deg // 2 + 2
    nphi = 3 * order + 1
    t, wt = np.polynomial.legendre.leggauss(nt)
    phi = 2.0 * pi * np.arange(nphi) / nphi
    st = np.sqrt(1.0 - t * t)
    dirs = np.stack(np.broadcast_arrays(st[:, None] * np.cos(phi)[None], st[:, None] * np.sin(phi)[None],
                                        t[:, None]), -1).reshape(-1, 3)
    w = np.repeat(wt, nphi) * (2.0 * pi / nphi)
    y = eval_basis(dirs, order)
    return np.einsum("n,ni,nj,nk->ijk", w, y, y, y, optimize=True)


class GauntTensor:
    """Sparse real Gaunt tensor of one order: all ordered non-zero entries ``(i, j, k, value)``.

    Entries are sorted by (i, j, k). ``.dense`` is the ``(K, K, K)`` array; ``.sq_*`` is the symmetric
    fold used by :func:`square` (entries with j <= k, off-diagonal weights doubled).
    """

    def __init__(self, order):
        self.order = check_order(order)
        self.K = self.order * self.order
        dense = gaunt_dense_closed_form(self.order)
        dense[np.abs(dense) < GAUNT_ZERO] = 0.0
        self.dense = dense
        i, j, k = np.nonzero(dense)  # C order: sorted by (i, j, k)
        self.i, self.j, self.k = i.astype(np.int64), j.astype(np.int64), k.astype(np.int64)
        self.value = dense[i, j, k]
        self.nnz = int(self.value.size)
        fold = self.j <= self.k
        self.sq_i, self.sq_j, self.sq_k = self.i[fold], self.j[fold], self.k[fold]
        self.sq_value = np.where(self.sq_j == self.sq_k, 1.0, 2.0) * self.value[fold]
        self.sq_nnz = int(self.sq_value.size)
        # dense fold: pair (j <= k) index p, fold_matrix[p, i] = w_ijk
        self.pair_j, self.pair_k = np.triu_indices(self.K)
        pair_index = np.full((self.K, self.K), -1, dtype=np.int64)
        pair_index[self.pair_j, self.pair_k] = np.arange(self.pair_j.size)
        self.fold_matrix = np.zeros((self.pair_j.size, self.K))
        self.fold_matrix[pair_index[self.sq_j, self.sq_k], self.sq_i] = self.sq_value
        # (j, i*K + k) layout for product matrices: M_f = (f @ pm).reshape(K, K)
        self._pm = np.ascontiguousarray(dense.transpose(1, 0, 2).reshape(self.K, self.K * self.K))

    def unordered(self):
        """Entries with i <= j <= k (each distinct coefficient once): arrays (i, j, k, value)."""
        keep = (self.i <= self.j) & (self.j <= self.k)
        return self.i[keep], self.j[keep], self.k[keep], self.value[keep]


@lru_cache(maxsize=None)
def gaunt_tensor(order):
    """Cached :class:`GauntTensor` for ``order`` (nnz: 10, 83, 353, 1158, 2907 for orders 2..6)."""
    return GauntTensor(order)


def _coeff_count(f):
    k = f.shape[-1]
    order = int(round(sqrt(k)))
    if order * order != k:
        raise SHInputError("coefficient count %d is not a square" % k)
    return order


def _batched(fn, *arrays):
    """Apply ``fn`` to row chunks of the flattened leading axes (bounds temporary memory)."""
    lead = arrays[0].shape[:-1]
    flat = [a.reshape(-1, a.shape[-1]) for a in arrays]
    n = flat[0].shape[0]
    if n <= CHUNK_ROWS:
        return fn(*flat).reshape(lead + (-1,))
    out = np.empty((n, arrays[0].shape[-1]))
    for r0 in range(0, n, CHUNK_ROWS):
        out[r0:r0 + CHUNK_ROWS] = fn(*[a[r0:r0 + CHUNK_ROWS] for a in flat])
    return out.reshape(lead + (-1,))


def triple_product(f, g):
    """Projected product ``(f*g)_i = sum_jk Gamma_ijk f_j g_k``; f, g ``(..., K)`` broadcast on leading axes.

    Evaluated as ``(M_f g)`` with the product matrices formed by one BLAS matmul against Gamma
    (faster in numpy than gathering the sparse entries; the GLSL uses the sparse unrolled form).
    """
    f = np.asarray(f, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    if f.shape[-1] != g.shape[-1]:
        raise SHInputError("SH vectors have different lengths %d and %d" % (f.shape[-1], g.shape[-1]))
    t = gaunt_tensor(_coeff_count(f))
    f, g = np.broadcast_arrays(f, g)

    def run(a, b):
        m = (a @ t._pm).reshape(-1, t.K, t.K)
        return np.einsum("nik,nk->ni", m, b)
    return _batched(run, f, g)


def square(f):
    """Projected square ``f*f`` ``(..., K)``.

    The symmetric fold (pairs j <= k, off-diagonal weights doubled: ``GauntTensor.sq_*``, about half the
    terms) is what the unrolled GLSL ``shl_square`` uses. In numpy a fancy-index gather of the pairs costs
    more than it saves (measured 1.7x-2.2x slower at orders 4-6), so here the square is
    ``M_f f`` through BLAS, like :func:`triple_product`; :func:`square_folded` is the folded form.
    """
    return triple_product(f, f)


def square_folded(f):
    """``f*f`` ``(..., K)`` from the symmetric fold: pair products ``f_j f_k`` (j <= k) times the fold matrix."""
    f = np.asarray(f, dtype=np.float64)
    t = gaunt_tensor(_coeff_count(f))

    def run(a):
        return (a[:, t.pair_j] * a[:, t.pair_k]) @ t.fold_matrix
    return _batched(run, f)


def product_matrix(f):
    """Product matrix ``(..., K, K)`` of ``f (..., K)``: ``(M_f)_ik = sum_j Gamma_ijk f_j`` (symmetric)."""
    f = np.asarray(f, dtype=np.float64)
    t = gaunt_tensor(_coeff_count(f))
    return (f @ t._pm).reshape(f.shape[:-1] + (t.K, t.K))


def double_product(f, g):
    """Integral of the product ``int f g dw = sum_i f_i g_i`` over the last axis (orthonormal basis)."""
    return np.sum(np.asarray(f, dtype=np.float64) * np.asarray(g, dtype=np.float64), axis=-1)
