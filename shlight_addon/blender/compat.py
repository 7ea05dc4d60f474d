"""Everything that differs between the supported Blender versions (4.2 LTS to 5.x), in one place.

Callers ask this module instead of testing ``bpy.app.version`` or ``hasattr`` themselves. Each function
names the version where the difference ends, so it can be deleted when that version is no longer supported.
"""
import bpy


def shader_depth_write(info, mode="ANY"):
    """Declare that a ``GPUShaderCreateInfo``'s fragment shader writes ``gl_FragDepth``.

    ``GPUShaderCreateInfo.depth_write`` exists from Blender 4.3. On 4.2 (OpenGL only; Vulkan is
    experimental there and Metal is macOS) ``gl_FragDepth`` is GLSL's built-in output and needs no
    declaration, so the shader writes it all the same.
    """
    declare = getattr(info, "depth_write", None)
    if declare is not None:
        declare(mode)

