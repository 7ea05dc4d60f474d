"""shlight_addon/blender/compat.py: each difference between Blender 4.2 LTS, 4.5 LTS and 5.x, checked for what it
must do on the Blender running the suite (``make test-all`` runs it on all three)."""
import os
import subprocess
import sys

import bpy
import numpy as np
import pytest

from helpers import ROOT
from shlight_addon.blender import compat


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


def test_shader_nodes_follow_what_blender_renders_without_deprecated_reads():
    """A material's albedo and a world's light come from the node tree Blender renders: on 5.x always the
    tree (``use_nodes`` is deprecated there: reading it warns, so the add-on must not), on 4.x the tree only
    while ``use_nodes`` is on, else the plain colours."""
    import warnings
    from shlight_addon.blender import lighting_arrays
    mat = bpy.data.materials.new("shlight_compat_nodes")
    world = compat.new_world("shlight_compat_nodes_world")
    try:
        tree = compat.enable_nodes(mat)
        bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
        bsdf.inputs["Base Color"].default_value = (0.1, 0.6, 0.3, 1.0)
        mat.diffuse_color = (0.9, 0.2, 0.2, 1.0)
        world.color = (0.7, 0.2, 0.1)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            albedo = lighting_arrays.material_albedo(mat)
            sh = lighting_arrays.world_sh(world, 2)
        assert not [w for w in seen if "use_nodes" in str(w.message)], [str(w.message) for w in seen]
        np.testing.assert_allclose(albedo.color, (0.1, 0.6, 0.3), rtol=1e-6)
        np.testing.assert_allclose(sh[0], 0.05 * np.sqrt(4 * np.pi), rtol=1e-5)   # the tree's grey
        if bpy.app.version < (5, 0, 0):
            mat.use_nodes = False
            world.use_nodes = False
            assert compat.shader_nodes(mat) is None and compat.shader_nodes(world) is None
            np.testing.assert_allclose(lighting_arrays.material_albedo(mat).color, (0.9, 0.2, 0.2), rtol=1e-6)
            np.testing.assert_allclose(lighting_arrays.world_sh(world, 2)[0],
                                       np.array((0.7, 0.2, 0.1)) * np.sqrt(4 * np.pi), rtol=1e-5)
        else:
            assert compat.shader_nodes(mat) is tree
    finally:
        bpy.data.materials.remove(mat)
        bpy.data.worlds.remove(world)
