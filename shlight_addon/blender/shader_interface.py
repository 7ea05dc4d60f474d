"""What every receiver vertex shader declares, shared by the draw's variants (``shader_variants``) and the tile
cull's pre-pass (``gpu_cull``): the two matrices, the ``ShdObject`` block, the vertex inputs and the stage
interface (``shading/glsl`` vertex source: ``shd_world_pos``, ``shd_world_nor``, ``shd_uv``, ``shd_vis*``).
"""
import gpu

from ..shading import shader_source as src

#: uniform block slot of ``ShdObject``
OBJECT_UBO_SLOT = 2


def declare_receiver(info):
    """The receiver's matrices (push constants), its ``ShdObject`` block and the vertex inputs ``pos``, ``nor``,
    ``uv`` on a ``GPUShaderCreateInfo``."""
    info.push_constant("MAT4", "shd_view_projection")
    info.push_constant("MAT4", "shd_model")
    info.uniform_buf(OBJECT_UBO_SLOT, "ShdObject", "shd_object")
    info.vertex_in(0, "VEC3", "pos")
    info.vertex_in(1, "VEC3", "nor")
    info.vertex_in(2, "VEC2", "uv")


def receiver_interface(name, vis=False):
    """The vertex -> fragment interface ``name``: world position, normal, UV (``vis``: and the PRT slots)."""
    iface = gpu.types.GPUStageInterfaceInfo(name)
    iface.smooth("VEC3", "shd_world_pos")
    iface.smooth("VEC3", "shd_world_nor")
    iface.smooth("VEC2", "shd_uv")
    for a in range(src.VERTEX_VIS_SLOTS if vis else 0):
        iface.smooth("VEC4", "shd_vis%d" % a)
    return iface
