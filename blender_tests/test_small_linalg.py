"""``small_linalg``: closed-form 3x3 / 4x4 determinants and inverses, held to numpy's LAPACK routines (the
reference) on random, ill-scaled and transform-like matrices; singular input raises LinAlgError."""
import numpy as np
import pytest

from shlight_addon import small_linalg as sl


def _matrices(n, size, seed):
    rng = np.random.default_rng(seed)
    out = [rng.normal(size=(size, size)) for _ in range(n)]
    out += [rng.normal(size=(size, size)) * 10.0 ** rng.uniform(-3, 3, size=(size, 1)) for _ in range(n)]
    return out


def test_inverse_and_determinant_of_3x3_match_lapack():
    for m in _matrices(200, 3, 1):
        ref = np.linalg.inv(m)
        np.testing.assert_allclose(sl.inv3(m), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
        assert sl.det3(m) == pytest.approx(np.linalg.det(m), rel=1e-9, abs=1e-12 * np.abs(m).max() ** 3)
        det, adj = sl.det_cofactors3(m)
        np.testing.assert_allclose(adj, np.linalg.det(m) * ref, rtol=1e-8, atol=1e-12 * np.abs(adj).max())


def test_stacked_3x3_determinants_match_lapack():
    ms = np.array(_matrices(200, 3, 3))
    ms[7] = np.diag([1.0, -1.0, 1.0])                     # a mirror: negative
    ms[8, 2] = ms[8, 0] + ms[8, 1]                        # singular: zero
    got = sl.dets3(ms)
    ref = np.linalg.det(ms)
    scale = np.abs(ms).reshape(len(ms), -1).max(axis=1) ** 3
    assert np.all(np.abs(got - ref) <= 1e-9 * np.abs(ref) + 1e-12 * scale)
    assert got[7] == -1.0 and abs(got[8]) <= 1e-12 * scale[8]


def test_inverse_of_4x4_matches_lapack_and_inverts_transforms():
    for m in _matrices(200, 4, 2):
        ref = np.linalg.inv(m)
        np.testing.assert_allclose(sl.inv4(m), ref, rtol=1e-8, atol=1e-11 * np.abs(ref).max())
    # a camera-like rigid transform with scale: the product with its inverse is the identity
    c, s = np.cos(0.7), np.sin(0.7)
    m = np.array([[c, -s, 0, 3.0], [s, c, 0, -13.0], [0, 0, 1, 11.0], [0, 0, 0, 1]]) @ np.diag([2, 2, 2, 1.0])
    np.testing.assert_allclose(sl.inv4(m) @ m, np.eye(4), atol=1e-12)
    # a perspective projection (w row (0, 0, -1, 0))
    p = np.array([[1.5, 0, 0, 0], [0, 2.1, 0, 0], [0, 0, -1.002, -0.2002], [0, 0, -1, 0]])
    np.testing.assert_allclose(sl.inv4(p), np.linalg.inv(p), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("fn,m", [(sl.inv3, np.diag([1.0, 0.0, 2.0])), (sl.inv4, np.diag([1.0, 1.0, 0.0, 1.0])),
                                  (sl.inv3, np.full((3, 3), np.nan)), (sl.inv4, np.ones((4, 4)))])
def test_singular_or_non_finite_matrices_raise(fn, m):
    with pytest.raises(np.linalg.LinAlgError):
        fn(m)
