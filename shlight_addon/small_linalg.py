"""Closed-form determinants and inverses of single 3x3 and 4x4 float64 matrices (and of stacks of affine 4x4
ones: ``affine_inverses``), without LAPACK.

Why: numpy's ``linalg.inv`` / ``det`` go through OpenBLAS's LAPACK, and one such call (even on a 4x4) wakes
OpenBLAS's worker thread, which then spins for tens of milliseconds. Next to Mesa's llvmpipe, which
rasterises the viewport on the same few cores, that stole ~50 ms of CPU per crowd frame (measured:
``docs/architecture.md``, "BLAS"). Per-frame code (frame plan, draw) uses these instead. Pure numpy, no
``bpy``. Row-major numpy matrices (``m[row, col]``); results are float64.
"""
import numpy as np


class SingularMatrixError(np.linalg.LinAlgError):
    """The matrix has a zero (or non-finite) determinant: no inverse."""


def det_cofactors3(m):
    """``(det, C)`` of a 3x3 matrix with ``inv(m) = C / det`` (``C`` the adjugate, i.e. the transposed
    cofactor matrix)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(m, np.float64).reshape(3, 3).tolist()
    adj = np.array([[e * i - f * h, c * h - b * i, b * f - c * e],
                    [f * g - d * i, a * i - c * g, c * d - a * f],
                    [d * h - e * g, b * g - a * h, a * e - b * d]])
    return a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0], adj


def det3(m):
    """Determinant of a 3x3 matrix (float)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(m, np.float64).reshape(3, 3).tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def dets3(m):
    """``(N,)`` determinants of stacked 3x3 matrices ``m (N, 3, 3)`` (the triple product of their rows)."""
    m = np.asarray(m, np.float64).reshape(-1, 3, 3)
    return np.einsum("nj,nj->n", m[:, 0], np.cross(m[:, 1], m[:, 2]))


def inv3(m):
    """Inverse of a 3x3 matrix; raises ``SingularMatrixError`` (a ``numpy.linalg.LinAlgError``) when its
    determinant is zero or not finite."""
    det, adj = det_cofactors3(m)
    if not (det != 0.0 and np.isfinite(det)):
        raise SingularMatrixError("singular 3x3 matrix")
    return adj / det


def inv4(m):
    """Inverse of a 4x4 matrix by the Laplace expansion in 2x2 minors of the top and bottom row pairs
    (Eberly, "The Laplace expansion theorem"); raises ``SingularMatrixError`` when the determinant is zero
    or not finite."""
    a = np.asarray(m, np.float64).reshape(4, 4).tolist()
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = a
    s0 = a00 * a11 - a10 * a01
    s1 = a00 * a12 - a10 * a02
    s2 = a00 * a13 - a10 * a03
    s3 = a01 * a12 - a11 * a02
    s4 = a01 * a13 - a11 * a03
    s5 = a02 * a13 - a12 * a03
    c5 = a22 * a33 - a32 * a23
    c4 = a21 * a33 - a31 * a23
    c3 = a21 * a32 - a31 * a22
    c2 = a20 * a33 - a30 * a23
    c1 = a20 * a32 - a30 * a22
    c0 = a20 * a31 - a30 * a21
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    if not (det != 0.0 and np.isfinite(det)):
        raise SingularMatrixError("singular 4x4 matrix")
    adj = np.array([
        [a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3,
         a31 * s5 - a32 * s4 + a33 * s3, -a21 * s5 + a22 * s4 - a23 * s3],
        [-a10 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1,
         -a30 * s5 + a32 * s2 - a33 * s1, a20 * s5 - a22 * s2 + a23 * s1],
        [a10 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0,
         a30 * s4 - a31 * s2 + a33 * s0, -a20 * s4 + a21 * s2 - a23 * s0],
        [-a10 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0,
         -a30 * s3 + a31 * s1 - a32 * s0, a20 * s3 - a21 * s1 + a22 * s0]])
    return adj / det


_NEXT, _LAST = [1, 2, 0], [2, 0, 1]


def affine_inverses(m):
    """``(N, 4, 4)`` float64 inverses of affine matrices ``m (N, 4, 4)`` (last row ``0 0 0 1``: object and
    armature world matrices), closed form and vectorised (no LAPACK); a singular one gives the identity."""
    m = np.asarray(m, np.float64).reshape(-1, 4, 4)
    a = m[:, :3, :3]
    u, v = a[:, _NEXT], a[:, _LAST]                      # rows (r1, r2, r0) and (r2, r0, r1)
    cols = u[:, :, _NEXT] * v[:, :, _LAST] - u[:, :, _LAST] * v[:, :, _NEXT]   # r1 x r2, r2 x r0, r0 x r1
    det = np.einsum("nj,nj->n", a[:, 0], cols[:, 0])
    ok = (det != 0.0) & np.isfinite(det)
    inv3 = cols.transpose(0, 2, 1) / np.where(ok, det, 1.0)[:, None, None]    # adjugate / det
    out = np.zeros_like(m)
    out[:, :3, :3] = inv3
    out[:, :3, 3] = -np.einsum("nij,nj->ni", inv3, m[:, :3, 3])
    out[:, 3, 3] = 1.0
    out[~ok] = np.eye(4)
    return out
