"""Rotation of full SH vectors by a 3x3 rotation matrix (one dense matrix per band, built once).

For a rotation R the rotated function is ``g(w) = f(R^T w)`` (f turned by R: a lobe at d moves to R d).
Each band l is invariant, so ``g_l = D_l f_l`` with a ``(2l+1, 2l+1)`` orthogonal matrix D_l.
D_l is found exactly (to rounding) from the band's basis at a fixed well-spread point set S:
``Y_l(R^T s) = Y_l(s) D_l`` (row vectors) holds for every s, so D_l is the least-squares solution over S.
"""
import numpy as np

from ..errors import SHInputError

from .basis import check_order, eval_basis, sh_count
from .sampling import fibonacci_sphere


class SHRotation:
    """Rotation of SH vectors of one order by ``R (3, 3)`` (proper rotation, det +1).

    ``.band_matrices`` holds the per-band matrices; ``.matrix`` the block-diagonal ``(K, K)``.
    """

    def __init__(self, R, order):
        self.order = check_order(order)
        R = np.asarray(R, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise SHInputError("rotation must be a finite 3x3 matrix")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
            raise SHInputError("matrix is not a proper rotation (orthonormal with determinant +1)")
        self.R = R
        pts = fibonacci_sphere(max(64, 4 * sh_count(self.order)))
        y = eval_basis(pts, self.order)
        y_rot = eval_basis(pts @ R, self.order)  # rows: y(R^T s)
        self.band_matrices = []
        k = self.order * self.order
        self.matrix = np.zeros((k, k))
        for l in range(self.order):
            sl = slice(l * l, (l + 1) * (l + 1))
            d, *_ = np.linalg.lstsq(y[:, sl], y_rot[:, sl], rcond=None)  # y(R^T s) = y(s) D
            self.band_matrices.append(d)
            self.matrix[sl, sl] = d

    def apply(self, coeffs):
        """Rotate ``(..., K)`` coefficient arrays (coefficients on the LAST axis). Returns the same shape."""
        c = np.asarray(coeffs, dtype=np.float64)
        self._check(c.shape[-1])
        out = np.empty_like(c)
        for l, d in enumerate(self.band_matrices):
            sl = slice(l * l, (l + 1) * (l + 1))
            out[..., sl] = c[..., sl] @ d.T
        return out

    def apply_channels(self, coeffs):
        """Rotate ``(K, C)`` coefficients (coefficients FIRST, channels last, e.g. RGB lighting)."""
        c = np.asarray(coeffs, dtype=np.float64)
        self._check(c.shape[0])
        return self.matrix @ c

    def _check(self, k):
        if k != self.order * self.order:
            raise SHInputError("expected %d coefficients for order %d, got %d" % (self.order ** 2, self.order, k))
