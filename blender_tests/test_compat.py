"""shlight_addon/blender/compat.py: each difference between Blender 4.2 LTS, 4.5 LTS and 5.x, checked for what it
must do on the Blender running the suite (``make test-all`` runs it on all three)."""
import os
import subprocess
import sys

import bpy
import numpy as np
import pytest

from helpers import ROOT, require_gpu
from shlight_addon.blender import compat


def test_depth_written_by_the_fragment_shader_reaches_the_depth_buffer():
    # 4.2 has no GPUShaderCreateInfo.depth_write: the shader must still write gl_FragDepth. The quad's own
    # depth is 0.95 (z = 0.9); the shader writes 0.25 where x < 0 and leaves the rest to the rasteriser.
    require_gpu()
    import gpu
    from gpu_extras.batch import batch_for_shader
    info = gpu.types.GPUShaderCreateInfo()
    iface = gpu.types.GPUStageInterfaceInfo("shlight_compat_depth")
    iface.smooth("VEC2", "v_pos")
    info.vertex_in(0, "VEC2", "pos")
    info.vertex_out(iface)
    info.fragment_out(0, "VEC4", "frag_color")
    compat.shader_depth_write(info, "ANY")
    info.vertex_source("void main() { v_pos = pos; gl_Position = vec4(pos, 0.9, 1.0); }")
    info.fragment_source("void main() { frag_color = vec4(1.0); "
                         "gl_FragDepth = v_pos.x < 0.0 ? 0.25 : gl_FragCoord.z; }")
    shader = gpu.shader.create_from_info(info)
    batch = batch_for_shader(shader, "TRI_STRIP", {"pos": [(-1, -1), (1, -1), (-1, 1), (1, 1)]})
    off = gpu.types.GPUOffScreen(8, 8)
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0, 0, 0, 0), depth=1.0)
            gpu.state.depth_test_set("ALWAYS")
            gpu.state.depth_mask_set(True)
            batch.draw(shader)
            depth = np.array(fb.read_depth(0, 0, 8, 8).to_list(), dtype=np.float64).reshape(8, 8)
            gpu.state.depth_test_set("NONE")
            gpu.state.depth_mask_set(False)
    finally:
        off.free()
    np.testing.assert_allclose(depth[:, :4], 0.25, atol=1e-3)
    np.testing.assert_allclose(depth[:, 4:], 0.95, atol=1e-3)


def test_new_world_renders_the_default_background_everywhere():
    # constant radiance c projects to SH DC c * sqrt(4 pi); World.color must not leak in on 4.x
    from shlight_addon.blender import lighting_arrays
    world = compat.new_world("shlight_compat_world")
    try:
        world.color = (0.7, 0.2, 0.1)
        sh = lighting_arrays.world_sh(world, 2)
        np.testing.assert_allclose(sh[0], 0.05 * np.sqrt(4 * np.pi), rtol=1e-5)
        np.testing.assert_allclose(sh[1:], 0.0, atol=1e-9)
    finally:
        bpy.data.worlds.remove(world)


@pytest.mark.parametrize("status, code", [(3, 3), (None, 0)])
def test_end_process_exits_with_the_status_after_the_atexit_handlers(status, code):
    # with the add-on registered (update callbacks and the CLI command: what crashes the 4.x modules' exit)
    script = ("import atexit, sys\n"
            "sys.path.insert(0, %r)\n"
            "import bpy, shlight_addon\n"
            "shlight_addon.register()\n"
            "atexit.register(print, 'atexit ran')\n"
            "print('before', flush=False)\n"
            "from shlight_addon.blender import compat\n"
            "compat.end_process(%r)\n"
            "print('never')\n" % (ROOT, status))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, env=dict(os.environ))
    assert proc.returncode == code, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    lines = proc.stdout.splitlines()
    assert "before" in lines and "atexit ran" in lines and "never" not in lines, lines
