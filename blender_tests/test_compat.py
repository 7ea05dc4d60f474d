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
