"""The draw's GPU resources that outlive a frame: the blocker log table textures, the probe volumes' 3D
textures and the white albedo texture, cached by content (module-level cache, dropped by ``clear_caches``);
and the two GPU-state helpers every pass uses (``gpu_matrix``, ``set_facing``).
"""
import gpu
import numpy as np

from ..sh.glsl import blocker_table_texture
from ..shading import volume_glsl
from . import volume_gpu, volume_storage

_textures = {}


def texture(key, data):
    """Cached RGBA32F 2D texture of ``data (H, W, 4)`` under ``key``."""
    tex = _textures.get(key)
    if tex is None:
        h, w = data.shape[:2]
        buf = gpu.types.Buffer("FLOAT", data.size, np.ascontiguousarray(data, np.float32).ravel())
        tex = gpu.types.GPUTexture((w, h), format="RGBA32F", data=buf)
        _textures[key] = tex
    return tex


def blocker_texture(order, opacities=(1.0,)):
    """``(texture, distinct (R,) float32)``: the blocker log table read by ``shl_blocker_zonal_row``, one
    row set per distinct value of ``opacities`` (clipped to [0, 1]; ``sh.glsl.blocker_table_texture``);
    a sphere's row is the position of its opacity in ``distinct`` (``opacity_rows``). The last four row
    sets stay cached (a scene's opacities rarely change)."""
    distinct = np.unique(np.clip(np.asarray(opacities, np.float32).reshape(-1), 0.0, 1.0))
    if distinct.size == 0:
        distinct = np.ones(1, np.float32)
    key = ("blocker", order, distinct.tobytes())
    if key in _textures:                     # (the table is made only when it is not cached)
        return _textures[key], distinct
    for k in [k for k in _textures if k[0] == "blocker"][:-3]:
        del _textures[k]
    return texture(key, blocker_table_texture(order, distinct)), distinct


def opacity_rows(distinct, opacities):
    """``(N,) float32`` row of each opacity in the row sets of ``blocker_texture`` (``distinct``)."""
    o = np.clip(np.asarray(opacities, np.float32).reshape(-1), 0.0, 1.0)
    if o.size == 0:
        return np.zeros(0, np.float32)
    return np.minimum(np.searchsorted(distinct, o), len(distinct) - 1).astype(np.float32)


def volume_textures(grids, order):
    """Cached ``volume_gpu.VolumeTextures`` of ``grids`` (list of ProbeGrid) at ``order``, or None if none usable."""
    usable = volume_glsl.ordered_grids(grids)
    if not usable:
        return None
    key = ("volumes", order) + tuple((g.name, g.matrix.tobytes(), tuple(g.resolution),
                                      float(np.sum(g.coeffs, dtype=np.float64)), int(g.valid.sum()))
                                     for g in usable)
    tex = _textures.get(key)
    if tex is None:
        for k in [k for k in _textures if k[0] == "volumes"]:
            del _textures[k]  # one set at a time: a re-bake frees the old textures
        tex = volume_gpu.VolumeTextures(usable, order)
        _textures[key] = tex
    return tex


def scene_volume_grids(scene, order, report):
    """Usable probe grids of the scene (``volume_storage.scene_grids``); unusable volumes are reported into
    ``report.warnings``."""
    grids = []
    for ob in volume_storage.volume_objects(scene):
        ok, msg = volume_storage.grid_status(ob, order)
        if ok:
            grid = volume_storage.read_grid(ob)
            if grid is not None and grid.valid.any():
                grids.append(grid)
            else:
                report.warnings.append("%s: every probe is inside geometry (volume ignored)" % ob.name)
        else:
            report.warnings.append("%s: %s (volume ignored)" % (ob.name, msg))
    return grids


def white():
    """The 1 x 1 white albedo texture of receivers without an image."""
    return texture(("white",), np.ones((1, 1, 4), np.float32))


def clear_caches():
    """Drop every cached texture (file load, add-on reload)."""
    _textures.clear()


def gpu_matrix(m):
    """(4, 4) array -> mathutils.Matrix (the gpu module's matrix argument type)."""
    from mathutils import Matrix
    return Matrix(np.asarray(m, dtype=np.float64).tolist())


def set_facing(mirrored, cull_back):
    """GPU face state of one receiver: a mirrored model matrix (negative determinant) turns its front faces
    clockwise on screen (the shader's ``gl_FrontFacing`` two-sided normal flip must still see them as
    front), and ``cull_back`` skips the faces pointing away (the material's Backface Culling)."""
    gpu.state.front_facing_set(bool(mirrored))
    gpu.state.face_culling_set("BACK" if cull_back else "NONE")
