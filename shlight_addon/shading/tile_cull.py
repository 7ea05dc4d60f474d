"""GPU tile culling, the GPU-free part: tile grid and texture layouts, the compute shader's source and the
shading's access to the lists (``glsl/tile_cull.glsl``, ``glsl/tile_lists.glsl``), and the cone test in numpy.

The frame is split into ``TILE`` x ``TILE`` pixel tiles. A pre-pass writes each pixel's world position
(receiver id + 2 in w) and shading normal; the compute pass (one invocation per tile) splits the tile's pixels
into ``LAYERS`` receiver layers (the tile's lowest receiver id, the others: a floor seen around a walker gets
the floor's own bounds, not the walker's), bounds each layer's points by a ball (q, rho) and its normals by a
cone, then sorts every sphere of the frame into

* dropped: opacity 0, or below every tangent plane of the tile (the shader skips it at each pixel);
* listed: its angular radius can reach ``theta_min`` from some point of the tile (``d - rho <= r / sin
  theta_min``), or it may overlap a cap light (a cap sun, a point or area light) from the tile
  (:func:`cone_meets`), or the tile is too wide for one direction to stand for it (``rho > parallax d``), or
  it may belong to a receiver in the tile (the shader excludes a receiver's own spheres per pixel), or the layer
  is curved (normal cone wider than ``FOLD_MAX_HALF``) and wider than ``shader_source.TILE_CURVED_PARALLAX`` of
  its distance; the spheres that may overlap a cap sun come first (the shader's sun loop tests only those);
* grouped (curved layers): the spheres that would fold but that some tangent plane of the layer's cone may cut,
  in runs of one source within a cone of ``TILE_GROUP_MAX_HALF`` (at most ``TILE_GROUPS``, the rest listed):
  the shading adds a group's fold where the group lies wholly above the pixel's tangent plane, skips it where it
  lies wholly below and shades its spheres one by one where the plane cuts it;
* folded: the rest; their log-SH seen from the tile's centre q (``shl_blocker_zonal_row`` rotated to the
  sphere's direction, as the shader does per pixel) is summed per tile, with its gradient in the receiver point
  (forward differences at q + rho/2 along each axis, where rho / d >= ``TILE_GRAD_MIN``); the shading starts
  each pixel's log sum with F(q) + (p - q) . dF (first-order parallax: the error of a sphere's cap over the tile falls from O(rho / d)
  to O((rho / d)^2)).

``reach`` (every sphere listed, nothing folded) gives the unculled picture through the same lists.
"""
from math import radians

import numpy as np

from ..sh.basis import check_order
from . import glsl_files
from .shader_source import MAX_SPHERES, TILE_GROUPS, TILE_SIZE, cell_vec4s, fold_stride, tile_defines

TILE = TILE_SIZE
#: texels per tile in the list texture: a header (count, sun count) and four sphere indices per texel
LIST_STRIDE = 1 + MAX_SPHERES // 4
#: a tile folds a sphere only where its radius is at most this fraction of the sphere's distance
PARALLAX = 0.25
#: a layer whose normal cone is wider than this is curved: it folds only the spheres above every tangent plane of
#: its cone and groups the others, each group tested against the pixel's own tangent plane in the shading (a
#: flat layer folds every sphere that passes, whichever side of a pixel's plane: on a ball's 5-20 degree tiles
#: that was 1.06% of the unoccluded value under SH, on pixels facing down where that value is a small difference
#: of SH terms)
FOLD_MAX_HALF = radians(5.0)
DEFAULT_THETA_MIN = radians(5.0)
LOCAL_SIZE = 8
#: receiver layers per tile: the pixels of the tile's lowest receiver id, and the rest (each its own bounds,
#: list and fold)
LAYERS = 2


def grid(width, height):
    """``(tiles_x, tiles_y)`` of a ``width`` x ``height`` frame."""
    w, h = int(width), int(height)
    if w <= 0 or h <= 0:
        raise ValueError("frame size must be positive, got %d x %d" % (w, h))
    return -(-w // TILE), -(-h // TILE)


def fold_vec4s(order):
    """vec4 texels per tile in the fold texture (``ceil(K / 4)``)."""
    return cell_vec4s(order)


def list_texture_size(width, height):
    """``(width, height)`` of the list texture (RGBA32F) of a frame: row ``LAYERS ty + k`` holds layer ``k`` of
    the tiles of tile row ``ty``."""
    tx, ty = grid(width, height)
    return tx * LIST_STRIDE, LAYERS * ty


def fold_texture_size(width, height, order):
    """``(width, height)`` of the fold texture (RGBA32F): tile (tx, ty), layer k, record j (0: the layer's fold,
    1 + g: group g) at texels ``tx * fold_stride ..`` of row ``(LAYERS ty + k) (1 + TILE_GROUPS) + j``."""
    tx, ty = grid(width, height)
    return tx * fold_stride(order), LAYERS * ty * (1 + TILE_GROUPS)


def dispatch_groups(width, height):
    """Work groups of the compute pass (``LOCAL_SIZE`` x ``LOCAL_SIZE`` tiles each)."""
    tx, ty = grid(width, height)
    return -(-tx // LOCAL_SIZE), -(-ty // LOCAL_SIZE)


def defines(order):
    """Defines the compute pass and the SHD_TILES shading variant share."""
    order = check_order(order, 2, 4)
    return tile_defines(order)


def compute_main():
    """``main`` of the compute pass (``glsl/tile_cull.glsl``)."""
    return glsl_files.source("tile_cull.glsl")


def list_access():
    """The shading's list access (``shd_tile_begin``, ``shd_sphere_at``, ``shd_sphere_count``,
    ``shd_sun_sphere_count``, ``shd_far_log``), for SHD_TILES and for the frame's full sphere block."""
    return glsl_files.source("tile_lists.glsl")


def cone_meets(v, r, rho, direction, half_angle):
    """numpy twin of the compute pass's ``shd_cone_meets``: ``(N,) bool``, whether some ray from a point of
    the ball of radius ``rho`` (centre at the origin) in a direction within ``half_angle`` of the unit
    ``direction`` may meet the sphere at ``v (N, 3)`` of radius ``r (N,)`` (conservative)."""
    v = np.asarray(v, float).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(r, float), (len(v),))
    d = np.asarray(direction, float).reshape(3)
    a = float(half_angle)
    if a >= 1.0:
        return np.ones(len(v), bool)
    k = 2.0 * np.sin(0.5 * a)
    t = v @ d
    h = np.linalg.norm(v - t[:, None] * d, axis=1)
    c = np.sqrt(max(1.0 - k * k, 0.0))
    big = r + float(rho)
    ahead = t + k * h / max(c, 1e-6) >= 0.0
    return np.where(ahead, h * c - k * t <= big * (1 + 1e-4) + 1e-6,
                    np.linalg.norm(v, axis=1) <= big * (1 + 1e-4) + 1e-6)
