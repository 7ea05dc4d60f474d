"""The draw shaders' uniform blocks: one :class:`.ubo_layout.Block` each, and their packing (numpy only).

Each block is described once here; ``shader_source`` declares the GLSL structs from these descriptions
(``Block.glsl()``) and the draw uploads what the ``pack_*`` functions return (``Block.pack``: std140 bytes
for ``gpu.types.GPUUniformBuf``). Every member is a ``vec4`` or a ``vec4`` array (no std140 padding rules
in play beyond 16-byte rows). The blocks, their shader instances and slots (``shader_source``):

* ``ShdScene shd_scene`` (0), sized by the order: ``light[K]`` RGB radiance SH of world + suns (``.w`` of
  row 0: the shadow strength), ``open_light[K]`` the same light without the culling's folded far spheres,
  point lights (position + radius, RGB power), area lights (position + area, normal, RGB power),
  ``counts`` (x spheres, y point lights, z area lights, w spheres the cap suns test), ``params`` (x sun
  irradiance, yzw sun direction of the PLAIN pass);
* ``ShdSpheres shd_spheres`` (1): ``sphere[i]`` centre + radius; ``info[i]`` opacity, source receiver id,
  opacity row of the blocker table, ``w`` the culling's per-pixel start of the log sum (coefficient i);
* ``ShdObject shd_object`` (2): ``albedo`` (rgb, w = use texture), ``flags`` (x PRT, y volume, z receiver id,
  w rotate PRT), ``rot`` the SH rotation blocks l = 1..3 of a self bake (9 + 25 + 49 floats, row-major),
  ``nmat`` the normal matrix's columns;
* ``ShdCaps shd_caps`` (4, cap model), sized by the order: ``counts`` (x suns, y cells); per sun the
  direction towards it + half-angle and RGB radiance + sharpening gain; per world cell the direction +
  solid angle, RGB radiance + gain, and ``cell_vec4s(order)`` rows of its basis values (coefficient i of
  cell j in ``cell_y[j * cell_vec4s + i / 4][i % 4]``);
* ``ShdTable shd_table`` (5): ``row[i]`` the blocker log table at the frame's one opacity, coefficient l
  of sample i in ``row[i][l]`` (orders <= 4: 1024 vec4 = 16 KiB).
"""
from functools import lru_cache
from math import pi

import numpy as np

from ..errors import ShaderBuildError
from ..sh.basis import check_order, eval_basis
from ..sh.glsl import blocker_table_texture
from ..sh.rotation import SHRotation
from ..sh.tables import N_ALPHA
from ..small_linalg import affine_inverses, inv3
from .lighting import sharpen_gain, sun_caps
from .ubo_layout import Block, Field

MAX_SPHERES = 256      # ShdSpheres: 2 vec4 per sphere -> 8 KiB (Vulkan guarantees 16 KiB UBOs)
MAX_POINT_LIGHTS = 16
MAX_AREA_LIGHTS = 8
MAX_SUNS = 4           # ShdCaps: suns lit as caps
MAX_CELLS = 128        # ShdCaps: world cells (128 x (2 + ceil(K/4)) vec4 = 12 KiB at order 4)
#: ``ShdObject.rot``: the SH rotation blocks of bands 1..3 (9 + 25 + 49 = 83 floats) in vec4 rows
ROTATION_VEC4S = 21
ROTATION_ORDER = 4


def cell_vec4s(order):
    """vec4 rows per world cell holding its basis values ``Y(w_j)`` in ``ShdCaps.cell_y`` (ceil(K/4))."""
    return -(-order * order // 4)


@lru_cache(maxsize=None)
def scene_block(order):
    """``ShdScene`` of ``order`` (``light`` and ``open_light`` hold K = order^2 rows)."""
    k = int(order) ** 2
    return Block("ShdScene", [
        Field("light", "vec4", k), Field("open_light", "vec4", k),
        Field("point_pos", "vec4", MAX_POINT_LIGHTS), Field("point_power", "vec4", MAX_POINT_LIGHTS),
        Field("area_pos", "vec4", MAX_AREA_LIGHTS), Field("area_nor", "vec4", MAX_AREA_LIGHTS),
        Field("area_power", "vec4", MAX_AREA_LIGHTS),
        Field("counts", "vec4"), Field("params", "vec4")])


SPHERES = Block("ShdSpheres", [Field("sphere", "vec4", MAX_SPHERES), Field("info", "vec4", MAX_SPHERES)])

OBJECT = Block("ShdObject", [Field("albedo", "vec4"), Field("flags", "vec4"),
                             Field("rot", "vec4", ROTATION_VEC4S), Field("nmat", "vec4", 3)])


@lru_cache(maxsize=None)
def caps_block(order):
    """``ShdCaps`` of ``order`` (``cell_y`` holds ``MAX_CELLS * cell_vec4s(order)`` rows)."""
    return Block("ShdCaps", [
        Field("counts", "vec4"), Field("sun_dir", "vec4", MAX_SUNS), Field("sun_rad", "vec4", MAX_SUNS),
        Field("cell_dir", "vec4", MAX_CELLS), Field("cell_rad", "vec4", MAX_CELLS),
        Field("cell_y", "vec4", MAX_CELLS * cell_vec4s(int(order)))])


TABLE = Block("ShdTable", [Field("row", "vec4", N_ALPHA)])


def plain_sun(lighting):
    """``(irradiance scale, unit direction (3,))`` of the band-1 gradient of the distant lighting's luminance
    (``f_1(w) = g.w``): the 'sun' of the PLAIN baseline pass."""
    lum = np.asarray(lighting.distant_full, np.float64)[:, :3] @ np.array([0.2126, 0.7152, 0.0722])
    if lum.shape[0] < 4:
        return 0.0, np.array([0.0, 0.0, 1.0])
    g = eval_basis(np.eye(3), 2)[:, 1:4] @ lum[1:4]
    n = float(np.linalg.norm(g))
    return (np.pi * n, g / n) if n > 0 else (0.0, np.array([0.0, 0.0, 1.0]))


def pack_scene(lighting, order, spheres_n, plain=False, strength=1.0):
    """``ShdScene`` bytes for a ``lighting.Lighting``: ``light`` rows = the SH part of the distant light (all
    of it, ``distant_full``, for the ``plain`` baseline pass), ``light[0].w`` the shadow ``strength`` clamped
    to [0, 1], ``open_light`` the same rows (without the strength); the first ``MAX_POINT_LIGHTS`` point and
    ``MAX_AREA_LIGHTS`` area lights; ``spheres_n`` spheres, all of them tested by the cap suns."""
    k = int(order) ** 2
    block = scene_block(order)
    buf = block.zeros()
    light = block.field(buf, "light")
    light[:, :3] = (lighting.distant_full if plain else lighting.distant)[:k]
    block.field(buf, "open_light")[:, :3] = light[:, :3]
    light[0, 3] = min(max(float(strength), 0.0), 1.0)
    pts = lighting.points[:MAX_POINT_LIGHTS]
    if len(pts):
        pos, power = block.field(buf, "point_pos"), block.field(buf, "point_power")
        pos[:len(pts), :3] = [p.position for p in pts]
        pos[:len(pts), 3] = [p.radius for p in pts]
        power[:len(pts), :3] = [p.power for p in pts]
    areas = lighting.areas[:MAX_AREA_LIGHTS]
    if len(areas):
        pos, nor, power = (block.field(buf, n) for n in ("area_pos", "area_nor", "area_power"))
        pos[:len(areas), :3] = [a.position for a in areas]
        pos[:len(areas), 3] = [a.area for a in areas]
        nor[:len(areas), :3] = [a.normal for a in areas]
        power[:len(areas), :3] = [a.power for a in areas]
    block.field(buf, "counts")[0] = (spheres_n, len(pts), len(areas), spheres_n)
    e, d = plain_sun(lighting)
    block.field(buf, "params")[0] = (e, d[0], d[1], d[2])
    return buf.tobytes()


def pack_spheres(spheres, source_ids, rows=None):
    """``ShdSpheres`` bytes of the first ``MAX_SPHERES`` of ``spheres`` (``centers (S, 3)``, ``radii``,
    ``opacity``, ``source`` names): centre + radius; opacity, the receiver id of its source
    (``source_ids``: name -> id, -1 for others), its blocker-table row (``rows (S,)``, default 0)."""
    n = min(len(spheres.radii), MAX_SPHERES)
    buf = SPHERES.zeros()
    sphere, info = SPHERES.field(buf, "sphere"), SPHERES.field(buf, "info")
    sphere[:n, :3] = spheres.centers[:n]
    sphere[:n, 3] = spheres.radii[:n]
    info[:n, 0] = spheres.opacity[:n]
    if n:                                  # one look-up per distinct source (spheres come in sets per source)
        names, inverse = np.unique(np.asarray(spheres.source[:n], object).astype(str), return_inverse=True)
        info[:n, 1] = np.array([source_ids.get(s, -1.0) for s in names.tolist()], np.float32)[inverse]
    if rows is not None:
        info[:n, 2] = np.asarray(rows, np.float32)[:n]
    return buf.tobytes()


def pack_object(albedo, use_tex, has_prt, receiver_id, rotation=None, use_volume=False, model=None):
    """``ShdObject`` bytes: RGB ``albedo`` (+ ``use_tex``), the flags, the SH rotation blocks of a self bake
    turned by the 3x3 ``rotation`` (None: not rotated), the normal matrix of ``model`` (4x4; identity when
    None or singular: a zero scale leaves no usable normals, the shader stays finite)."""
    m3 = np.eye(3) if model is None else np.asarray(model, np.float64)[:3, :3]
    try:
        nmat = inv3(m3).T
    except np.linalg.LinAlgError:
        nmat = np.eye(3)
    buf = OBJECT.zeros()
    OBJECT.field(buf, "nmat")[:, :3] = nmat.T                 # columns (GLSL mat3(c0, c1, c2))
    a = OBJECT.field(buf, "albedo")[0]
    a[:3] = albedo
    a[3] = 1.0 if use_tex else 0.0
    OBJECT.field(buf, "flags")[0] = (1.0 if has_prt else 0.0, 1.0 if use_volume else 0.0, receiver_id,
                                     1.0 if rotation is not None else 0.0)
    if rotation is not None:
        rot = SHRotation(rotation, ROTATION_ORDER)
        flat = np.concatenate([rot.band_matrices[l].ravel() for l in range(1, ROTATION_ORDER)])
        OBJECT.field(buf, "rot").reshape(-1)[:flat.size] = flat
    return buf.tobytes()


def pack_objects(albedo, use_tex, has_prt, receiver_id, models, use_volume, rotations=None):
    """``(N, OBJECT.size / 4) float32``: the ``ShdObject`` blocks of ``N`` receivers in one numpy pass, row i
    what :func:`pack_object` gives receiver i (``albedo (N, 3)``, ``use_tex``, ``has_prt``, ``receiver_id``,
    ``use_volume (N,)``, ``models (N, 4, 4)`` affine; ``rotations``: ``{i: 3x3}`` of the self-baked receivers
    whose bake is rotated)."""
    models = np.asarray(models, np.float64).reshape(-1, 4, 4)
    n = len(models)
    out = np.zeros((n, OBJECT.size // 4), np.float32)
    start = OBJECT.offsets["albedo"] // 4
    out[:, start:start + 3] = albedo
    out[:, start + 3] = use_tex
    start = OBJECT.offsets["flags"] // 4
    out[:, start] = has_prt
    out[:, start + 1] = use_volume
    out[:, start + 2] = receiver_id
    start = OBJECT.offsets["nmat"] // 4
    nm = out[:, start:start + 12].reshape(n, 3, 4)
    nm[:, :, :3] = affine_inverses(models)[:, :3, :3]   # rows of inv(M3) = columns of the normal matrix
    for i, rotation in (rotations or {}).items():
        out[i, OBJECT.offsets["flags"] // 4 + 3] = 1.0
        rot = SHRotation(rotation, ROTATION_ORDER)
        flat = np.concatenate([rot.band_matrices[l].ravel() for l in range(1, ROTATION_ORDER)])
        start = OBJECT.offsets["rot"] // 4
        out[i, start:start + flat.size] = flat
    return out


def pack_caps(lighting, order):
    """``ShdCaps`` bytes for a cap-model ``lighting.Lighting``.

    Suns beyond ``MAX_SUNS``, cells beyond ``MAX_CELLS`` or non-finite cells raise :class:`ShaderBuildError`
    (the caller reports it); the gains are ``lighting.sharpen_gain`` of each cap's half-angle (cells: from
    the solid angle), as in ``reference.static_cap_fraction``."""
    order = check_order(order, 2, 4)
    nv = cell_vec4s(order)
    caps = sun_caps(lighting.suns)
    if len(caps) > MAX_SUNS:
        raise ShaderBuildError("%d suns: the shader lights at most %d as caps" % (len(caps), MAX_SUNS))
    cells = lighting.world_cells
    m = 0 if cells is None else len(cells.dirs)
    if m > MAX_CELLS:
        raise ShaderBuildError("%d world cells: the shader takes at most %d" % (m, MAX_CELLS))
    block = caps_block(order)
    buf = block.zeros()
    pick = np.arange(m)
    block.field(buf, "counts")[0, :2] = (len(caps), len(pick))
    sun_dir, sun_rad = block.field(buf, "sun_dir"), block.field(buf, "sun_rad")
    for i, (d, half, radiance) in enumerate(caps):
        sun_dir[i, :3], sun_dir[i, 3] = d, half
        sun_rad[i, :3], sun_rad[i, 3] = radiance, sharpen_gain(half, order)
    m = len(pick)
    if m:
        dirs, solid, rad = (np.asarray(cells.dirs, float)[pick], np.asarray(cells.solid, float)[pick],
                            np.asarray(cells.radiance, float)[pick])
        if not (np.all(np.isfinite(dirs)) and np.all(np.isfinite(solid)) and np.all(np.isfinite(rad))):
            raise ShaderBuildError("world cells contain NaN or infinite values")
        alpha = np.arccos(np.clip(1.0 - solid / (2 * pi), -1.0, 1.0))
        cell_dir, cell_rad = block.field(buf, "cell_dir"), block.field(buf, "cell_rad")
        cell_dir[:m, :3], cell_dir[:m, 3] = dirs, solid
        cell_rad[:m, :3], cell_rad[:m, 3] = rad, sharpen_gain(alpha, order)
        y = np.zeros((m, 4 * nv))
        y[:, :order * order] = eval_basis(dirs, order)
        block.field(buf, "cell_y")[:m * nv] = y.reshape(m * nv, 4)
    return buf.tobytes()


def pack_table(order, opacity):
    """``ShdTable`` bytes: the blocker log table's row set at the one ``opacity`` (orders <= 4: one vec4 a
    sample; ``sh.glsl.blocker_table_texture``)."""
    data = blocker_table_texture(check_order(order, 2, 4), np.asarray(opacity, np.float32).reshape(1))
    buf = TABLE.zeros()
    TABLE.field(buf, "row")[:] = data.reshape(N_ALPHA, 4)
    return buf.tobytes()
