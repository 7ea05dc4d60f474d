"""Upload SH probe volumes to the GPU and bind them to a shader (layout: :mod:`..shading.volume_glsl`).

Usage::

    info = gpu.types.GPUShaderCreateInfo()
    add_to_create_info(info, first_sampler_slot=2, ubo_slot=1)      # typedef, UBO, 4 samplers
    info.fragment_source(volume_glsl.library_source(order) + my_main)
    shader = gpu.shader.create_from_info(info)
    volumes = VolumeTextures(volume_storage.scene_grids(scene), order)
    shader.bind(); volumes.bind(shader); batch.draw(shader)

``add_to_create_info(..., with_typedef=False)`` when the caller concatenates
:func:`volume_glsl.typedef_source` into its own single ``typedef_source`` call.
"""
import gpu
import numpy as np

from ..shading import volume_glsl


def add_to_create_info(info, first_sampler_slot=0, ubo_slot=0, with_typedef=True):
    """Declare the volume uniform block and the ``MAX_VOLUMES`` 3D samplers on a ``GPUShaderCreateInfo``."""
    if with_typedef:
        info.typedef_source(volume_glsl.typedef_source())
    info.uniform_buf(ubo_slot, volume_glsl.UBO_TYPE, volume_glsl.UBO_NAME)
    for i, name in enumerate(volume_glsl.sampler_names()):
        info.sampler(first_sampler_slot + i, "FLOAT_3D", name)


def _texture_3d(data):
    """``(d, h, w, 4) float32`` array to an RGBA32F 3D texture of size ``(w, h, d)``."""
    d, h, w, _ = data.shape
    buf = gpu.types.Buffer("FLOAT", data.size, np.ascontiguousarray(data, dtype=np.float32).reshape(-1))
    return gpu.types.GPUTexture((w, h, d), format="RGBA32F", data=buf)


class VolumeTextures:
    """GPU resources of up to ``MAX_VOLUMES`` grids for one SH ``order``: 3D textures and the uniform block.

    grids: list of :class:`ProbeGrid` (e.g. ``volume_storage.scene_grids(scene)``); unusable ones (no valid
    probe) are skipped, the smallest boxes kept. ``self.grids`` is the lookup order the shader uses.
    """

    def __init__(self, grids, order):
        self.order = int(order)
        self.grids = volume_glsl.ordered_grids(list(grids))
        limit = gpu.capabilities.max_texture_size_get()
        self.textures = []
        for g in self.grids:
            w, h, d = volume_glsl.texture_size(g, self.order)
            if max(w, h, d) > limit:
                raise ValueError("volume %s needs a %dx%dx%d texture, over this GPU's limit of %d"
                                 % (g.name, w, h, d, limit))
            self.textures.append(_texture_3d(volume_glsl.volume_texture_data(g, self.order)))
        self._dummy = _texture_3d(np.zeros((1, 1, 1, 4), np.float32))
        self.ubo = gpu.types.GPUUniformBuf(volume_glsl.uniform_block_data(self.grids))

    def bind(self, shader):
        """Attach the uniform block and the samplers (call after ``shader.bind()``)."""
        shader.uniform_block(volume_glsl.UBO_NAME, self.ubo)
        for i, name in enumerate(volume_glsl.sampler_names()):
            shader.uniform_sampler(name, self.textures[i] if i < len(self.textures) else self._dummy)
