"""GPU tile culling (``shading/tile_cull.py``): the pre-pass targets, the compute pass and its textures.

``TileCull.run(items, ...)`` draws the frame's receivers into its own position / normal targets (the shading
pass's vertex shader, unit-V_s variant: only positions matter here), dispatches the compute pass over the
tiles and leaves the list and fold textures for the shading variants with ``tiles`` (``bind``). The textures
and the framebuffer are kept per frame size and re-used frame after frame (``tile_cull_for``).
"""
import atexit

import gpu
import numpy as np

from ..sh.glsl import glsl_library
from ..shading import shader_source as src
from ..shading import tile_cull
from . import gpu_resources, gpu_skinning, receiver_items, shader_interface

_shaders = {}
_targets = {}
_MAX_SIZES = 4

PREPASS_FRAGMENT = """
void main() {
  vec3 n = normalize(shd_world_nor);
  if (!gl_FrontFacing) { n = -n; }
  shd_g0 = vec4(shd_world_pos, shd_object.flags.z + 2.0);
  shd_g1 = vec4(n, 1.0);
}
"""


def _create(info, what):
    try:
        return gpu.shader.create_from_info(info)
    except Exception as exc:  # Blender raises a bare Exception; the GLSL log goes to stderr
        raise src.ShaderBuildError("tile cull %s shader failed to compile: %s (GLSL log on the console)"
                                   % (what, exc)) from exc


def prepass_shader(order, skinned=False):
    """Positions (receiver id + 2 in w) and shading normals of the nearest surface (cached per order);
    ``skinned``: the vertex shader skins the receiver as its shading pass does (``gpu_skinning``)."""
    key = ("prepass", order, bool(skinned))
    if key not in _shaders:
        info = gpu.types.GPUShaderCreateInfo()
        info.define("SHD_UNIT_VS", "1")
        info.typedef_source(src.typedefs(order) + (gpu_skinning.typedef() if skinned else ""))
        if skinned:
            gpu_skinning.declare(info)
        shader_interface.declare_receiver(info)
        info.vertex_out(shader_interface.receiver_interface("shd_cull_iface"))
        info.fragment_out(0, "VEC4", "shd_g0")
        info.fragment_out(1, "VEC4", "shd_g1")
        info.vertex_source((gpu_skinning.vertex_source() if skinned else "") + src.vertex_source())
        info.fragment_source(PREPASS_FRAGMENT)
        _shaders[key] = _create(info, "pre-pass")
    return _shaders[key]


def compute_shader(order, caps):
    """The tile cull compute pass of ``order`` (``caps``: the cap model's suns come first in the lists)."""
    key = ("compute", order, bool(caps))
    if key not in _shaders:
        info = gpu.types.GPUShaderCreateInfo()
        defs = dict(tile_cull.defines(order))
        d = src.defines(order)
        defs.update({"SHD_PI": d["SHD_PI"], "SHD_MIN_CAP": d["SHD_MIN_CAP"]})
        if caps:
            defs["SHD_CAPS"] = "1"
        for name, value in defs.items():
            info.define(name, value)
        info.typedef_source(src.typedefs(order, caps=caps))
        info.uniform_buf(0, "ShdScene", "shd_scene")
        info.uniform_buf(1, "ShdSpheres", "shd_spheres")
        if caps:
            info.uniform_buf(src.CAPS_UBO_SLOT, "ShdCaps", "shd_caps")
        info.sampler(0, "FLOAT_2D", "shd_gpos")
        info.sampler(1, "FLOAT_2D", "shd_gnor")
        info.sampler(2, "FLOAT_2D", "shd_blocker_table")
        info.image(0, "RGBA32F", "FLOAT_2D", "shd_list_out", qualifiers={"WRITE"})
        info.image(1, "RGBA32F", "FLOAT_2D", "shd_fold_out", qualifiers={"WRITE"})
        info.push_constant("VEC4", "shd_cull")
        info.push_constant("VEC4", "shd_cull_grid")
        info.local_group_size(tile_cull.LOCAL_SIZE, tile_cull.LOCAL_SIZE)
        info.compute_source(glsl_library(order) + "\n" + tile_cull.compute_main())
        _shaders[key] = _create(info, "compute")
    return _shaders[key]


def declare_lists(info):
    """The SHD_TILES shading variant's two samplers."""
    info.sampler(src.TILE_LIST_SAMPLER_SLOT, "FLOAT_2D", "shd_tile_list")
    info.sampler(src.TILE_FOLD_SAMPLER_SLOT, "FLOAT_2D", "shd_tile_fold")


class _Prepass(dict):
    """The pre-pass shader of each draw kind ((rotate, unit V_s[, skinned]): only skinning matters here)."""

    def __init__(self, order):
        super().__init__()
        self.order = order

    def __missing__(self, kind):
        value = self[kind] = prepass_shader(self.order, skinned=len(kind) > 2)
        return value


class TileCull:
    """The GPU resources of one frame size: pre-pass targets (RGBA32F position, normal, depth), the list and
    fold textures (``tile_cull`` layouts); kept across frames (the pre-pass framebuffer is made per frame)."""

    def __init__(self, width, height, order):
        self.width, self.height, self.order = int(width), int(height), int(order)
        w, h = self.width, self.height
        self.pos = gpu.types.GPUTexture((w, h), format="RGBA32F")
        self.nor = gpu.types.GPUTexture((w, h), format="RGBA32F")
        self.depth = gpu.types.GPUTexture((w, h), format="DEPTH_COMPONENT32F")
        self.lists = gpu.types.GPUTexture(tile_cull.list_texture_size(w, h), format="RGBA32F")
        self.fold = gpu.types.GPUTexture(tile_cull.fold_texture_size(w, h, order), format="RGBA32F")

    def run(self, items, vp, scene_ubo, sph_ubo, caps_ubo, table_tex, theta_min, list_all=False):
        """Pre-pass of ``items`` (``receiver_items.Item``) under the view-projection ``vp``, then the compute pass
        with the frame's blocks and blocker table."""
        vp_matrix = gpu_resources.gpu_matrix(vp)

        def bind(shader):
            shader.bind()
            shader.uniform_float("shd_view_projection", vp_matrix)
        comp = compute_shader(self.order, caps_ubo is not None)
        viewport = gpu.state.viewport_get()
        # (a framebuffer belongs to the GPU context that made it, a render engine has its own: one per frame)
        fb = gpu.types.GPUFrameBuffer(depth_slot=self.depth, color_slots=(self.pos, self.nor))
        with fb.bind():
            gpu.state.viewport_set(0, 0, self.width, self.height)
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS_EQUAL")
            gpu.state.depth_mask_set(True)
            gpu.state.color_mask_set(True, True, True, True)
            # skinned receivers (kind (rotate, unit V_s, True)) through the skinning variant: the tiles bound
            # the surface the shading pass draws
            receiver_items.draw_pass(items, _Prepass(self.order), bind)
        gpu.state.viewport_set(*viewport)
        gpu_resources.set_facing(False, False)
        tx, ty = tile_cull.grid(self.width, self.height)
        comp.bind()
        comp.uniform_block("shd_scene", scene_ubo)
        comp.uniform_block("shd_spheres", sph_ubo)
        if caps_ubo is not None:
            comp.uniform_block("shd_caps", caps_ubo)
        comp.uniform_sampler("shd_gpos", self.pos)
        comp.uniform_sampler("shd_gnor", self.nor)
        comp.uniform_sampler("shd_blocker_table", table_tex)
        comp.image("shd_list_out", self.lists)
        comp.image("shd_fold_out", self.fold)
        comp.uniform_float("shd_cull", (1.0 / float(np.sin(theta_min)), tile_cull.PARALLAX,
                                        1.0 if list_all else 0.0, float(np.cos(tile_cull.FOLD_MAX_HALF))))
        comp.uniform_float("shd_cull_grid", (float(tx), float(ty), 0.0, 0.0))
        gx, gy = tile_cull.dispatch_groups(self.width, self.height)
        gpu.compute.dispatch(comp, gx, gy, 1)

    def bind(self, shader):
        """The lists and folded logs for a shading variant with ``tiles``."""
        shader.uniform_sampler("shd_tile_list", self.lists)
        shader.uniform_sampler("shd_tile_fold", self.fold)

    def read_lists(self):
        """``(counts (ty, tx, LAYERS), sun counts (ty, tx, LAYERS), indices (ty, tx, LAYERS, MAX_SPHERES))`` read
        back (tests, benchmarks); layer 0 = the pixels of the tile's lowest receiver id, 1 = the others."""
        data = self._list_data()
        ty, tx, nl = data.shape[:3]
        return (data[..., 0, 0].astype(int), data[..., 0, 1].astype(int),
                data[..., 1:, :].reshape(ty, tx, nl, -1).astype(int))

    def _list_data(self):
        tx, ty = tile_cull.grid(self.width, self.height)
        data = np.array(self.lists.read().to_list(), np.float32)
        return data.reshape(ty, tile_cull.LAYERS, tx, tile_cull.LIST_STRIDE, 4).transpose(0, 2, 1, 3, 4)

    def pixel_list_lengths(self):
        """``(listed, groups)``, each ``(height, width)``: the spheres listed and the sphere groups of each pixel's
        tile layer (-1 where the pre-pass saw no receiver): the per-pixel work of the shading's sphere loop
        (benchmarks)."""
        head = self._list_data()[..., 0, :]
        pos = np.array(self.pos.read().to_list(), np.float32).reshape(self.height, self.width, 4)
        seen = pos[..., 3] > 0.5
        rows, cols = np.indices((self.height, self.width))
        t = tile_cull.TILE
        id0 = head[rows // t, cols // t, 0, 2]
        layer = (np.abs(pos[..., 3] - 2.0 - id0) >= 0.5).astype(int)
        cell = head[rows // t, cols // t, layer]
        return (np.where(seen, cell[..., 0].astype(int), -1), np.where(seen, cell[..., 3].astype(int), -1))


def tile_cull_for(width, height, order):
    """The cached ``TileCull`` of a frame size and order (the last ``_MAX_SIZES`` kept)."""
    key = (int(width), int(height), int(order))
    tc = _targets.get(key)
    if tc is None:
        while len(_targets) >= _MAX_SIZES:
            _targets.pop(next(iter(_targets)))
        tc = _targets[key] = TileCull(*key)
    return tc


def forget(width, height):
    """Drop the cached ``TileCull`` of a frame size, every order (a one-off render size)."""
    for key in [k for k in _targets if k[:2] == (int(width), int(height))]:
        del _targets[key]


def clear_caches():
    """Drop the cached targets and shaders (with the draw module's caches: file load, unregister, Blender's exit,
    which must free them while the GPU is still up)."""
    _targets.clear()
    _shaders.clear()


# the compute and pre-pass shaders must go before Blender's own exit handler (registered before this module
# was imported, so it runs after this one) shuts the GPU down: freed in Python's finalisation they crash it
atexit.register(clear_caches)
