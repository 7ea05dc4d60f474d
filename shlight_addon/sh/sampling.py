"""Direction sets on the unit sphere (all ``(N, 3)`` float64 unit vectors, Z up).

Quadrature convention: a set of N directions spread uniformly over the full sphere carries the equal
weight ``4 pi / N`` per direction; over a hemisphere ``2 pi / N``.
"""
from math import pi

import numpy as np

GOLDEN_ANGLE = pi * (3.0 - np.sqrt(5.0))


def fibonacci_sphere(n):
    """Spherical Fibonacci points: ``n`` nearly uniform directions over the full sphere (z from +1 to -1)."""
    n = int(n)
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = GOLDEN_ANGLE * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def stratified_sphere(n, rng):
    """Stratified random directions: ``n`` strata equal in area (z x phi grid), one jittered sample each."""
    n = int(n)
    rows = max(1, int(np.sqrt(n / 2.0)))
    cols = int(np.ceil(n / rows))
    k = np.arange(rows * cols)
    u = (k // cols + rng.random(k.size)) / rows
    v = (k % cols + rng.random(k.size)) / cols
    pick = rng.permutation(k.size)[:n] if k.size > n else np.arange(k.size)
    z = 1.0 - 2.0 * u[pick]
    phi = 2.0 * pi * v[pick]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def random_rotations(n, rng):
    """``(n, 3, 3)`` uniformly random rotation matrices (from random unit quaternions)."""
    q = rng.normal(size=(int(n), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def frame_from_normal(normals):
    """Orthonormal frames ``(N, 3, 3)`` whose third column is the given unit normal (Frisvad/Duff)."""
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] * n[:, 0] * a, sign * b, -sign * n[:, 0]], axis=1)
    bt = np.stack([b, sign + n[:, 1] * n[:, 1] * a, -n[:, 1]], axis=1)
    return np.stack([t, bt, n], axis=2)


def hemisphere_local(n):
    """``(n, 3)`` Fibonacci directions over the hemisphere about +Z (z from 1 - 1/2n down to 1/2n)."""
    i = np.arange(int(n), dtype=np.float64)
    z = 1.0 - (i + 0.5) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = GOLDEN_ANGLE * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def hemisphere_fibonacci(normal, n):
    """``n`` Fibonacci directions over the hemisphere about one unit ``normal`` (weight 2 pi / n each)."""
    frame = frame_from_normal(np.asarray(normal, dtype=np.float64).reshape(1, 3))[0]
    return hemisphere_local(n) @ frame.T
