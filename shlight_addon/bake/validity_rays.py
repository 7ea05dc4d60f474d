"""The buried-side test's first-hit rays (:func:`.two_sided.side_validity`), generated and classified lean.

For vertices ``idx`` of ``points``/``axes (V, 3)`` and one side (``sign`` +1 along the axis, -1 against it):

* directions: the ``R`` Fibonacci directions of the hemisphere about +Z (``local (R, 3)``,
  :func:`..sh.sampling.hemisphere_local`), turned about Z by the golden-angle twist ``GOLDEN_ANGLE * idx``
  (neighbours do not share directions), then by the vertex's frame (:func:`..sh.sampling.frame_from_normal` of
  its axis), times ``sign``. The twist and the frame are one
  ``3 x 3`` matrix per vertex, applied to the fixed set by one stacked matmul: float64, then float32 for Embree
  (bit-identical to turning every direction by the twist, then by the frame);
* origins: ``p + sign * eps * a``, repeated per direction as 16-byte float32 records (the fast copy path of
  :mod:`.visibility_bake`);
* classification from Embree's own output (:meth:`.ray_engine.RayScene.first_hits_batch`: face ids, float32
  distance and geometric normal): a back-face hit is ``dot(Ng, d) > 0`` in float32, only faces of
  ``closed_faces`` (over Embree's faces) count; ``near`` the share of first hits nearer than ``reach``.

Pure numpy (no bpy); runs inside the shared ray workers.
"""
import numpy as np

from ..sh.sampling import GOLDEN_ANGLE, frame_from_normal
from .visibility_bake import _records, _xyz


def side_rays(points, axes, idx, sign, local, eps):
    """``(origins (C R, 3), dirs (C R, 3))`` float32 (origins a 16-byte-stride view) of vertices ``idx`` (C,)."""
    idx = np.asarray(idx, dtype=np.int64)
    a = axes[idx]
    frames = frame_from_normal(a)                                           # (C, 3, 3)
    twist = GOLDEN_ANGLE * idx
    c, s = np.cos(twist), np.sin(twist)
    turn = np.zeros((len(idx), 3, 3))
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1], turn[:, 2, 2] = c, -s, s, c, 1.0
    m = np.matmul(frames, turn)                                             # frame after the twist
    if sign < 0:
        m = -m
    dirs = np.matmul(local[None], m.transpose(0, 2, 1))                    # (C, R, 3): local @ m^T
    origins = _xyz(np.repeat(_records(points[idx] + (sign * eps) * a), len(local)))
    return origins, dirs.reshape(-1, 3).astype(np.float32)


def side_fractions(ray_scene, points, axes, idx, sign, local, closed_faces=None, reach=None):
    """``(back (C,), near (C,) or None)``: per vertex of ``idx``, the share of its side's rays whose first hit
    is a back face (of ``closed_faces (F',) bool`` over the scene's Embree faces, None: any face), and with
    ``reach (V,)`` the share whose first hit is nearer than ``reach[idx]``."""
    origins, dirs = side_rays(points, axes, idx, sign, local, ray_scene.ray_epsilon())
    prim, tfar, back = ray_scene.first_hits_batch(origins, dirs)
    n = len(local)
    if closed_faces is not None:
        back &= closed_faces[np.maximum(prim, 0)]
    back_share = np.count_nonzero(back.reshape(-1, n), axis=1) / n
    near = None
    if reach is not None:
        near = np.count_nonzero(tfar.reshape(-1, n) < np.asarray(reach, np.float64)[idx, None], axis=1) / n
    return back_share, near
