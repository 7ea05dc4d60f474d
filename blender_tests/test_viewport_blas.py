"""The viewport's per-frame path wakes no BLAS / LAPACK worker thread (four tile-culled crowd frames, as the
draw handler draws them, in a fresh process)."""
import os

import pytest


_BLAS_PROBE = r'''
import glob, json, os, sys, time
def tids():
    return {int(p.rsplit("/", 1)[1]) for p in glob.glob("/proc/self/task/*")}
before = tids()
import numpy as np
blas = sorted(tids() - before)          # the only threads numpy's import starts: its BLAS pool's workers
sys.path[:0] = [sys.argv[1], os.path.join(sys.argv[1], "blender_tests")]
import os

import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon
shlight_addon.register()
import gpu
from helpers import require_gpu
require_gpu()
from shlight_addon.blender import viewport
from test_viewport_handler import crowd_scene
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
crowd_scene([(-1.5, 0.0), (1.5, 0.0)], 24, 4.0)
view = np.array([[1, 0, 0, 0], [0, 0.6, 0.8, -1.0], [0, -0.8, 0.6, -11.0], [0, 0, 0, 1.0]])
proj = np.array([[2.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, -1.002, -0.2002], [0, 0, -1, 0]])
off = gpu.types.GPUOffScreen(128, 128, format="RGBA32F")
def frame(f):
    scene.frame_set(f)
    with off.bind():
        fb = gpu.state.active_framebuffer_get()
        fb.clear(color=(0, 0, 0, 0), depth=1.0)
        viewport.draw_view(scene, bpy.context.evaluated_depsgraph_get(), view, proj)
        fb.read_color(64, 64, 1, 1, 4, 0, "FLOAT")
def ticks():
    out = {}
    for t in blas:
        with open("/proc/self/task/%d/stat" % t) as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        out[t] = int(f[11]) + int(f[12])
    return out
frame(1)
time.sleep(0.6)                         # a worker woken by the set-up spins a while, then sleeps
a = ticks()
for f in (3, 5, 7, 9):
    frame(f)
b = ticks()
print(json.dumps({"blas_threads": blas, "ticks": {str(t): b[t] - a[t] for t in blas},
                  "hz": os.sysconf("SC_CLK_TCK")}))
from shlight_addon.blender import compat
compat.end_process(0)  # bpy 4.2 / 4.5 modules crash in Python's finalisation
'''


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc thread stats")
def test_viewport_frames_do_not_wake_the_blas_thread_pool(tmp_path):
    """No LAPACK / threaded BLAS call on the per-frame path: one ``numpy.linalg.inv`` of the view matrix woke
    OpenBLAS's worker, which then spun for tens of milliseconds per frame on the cores llvmpipe rasterises
    on. In a fresh process (numpy imported first, so its pool's threads are known), four culled crowd frames
    must leave those threads' CPU time (clock ticks from /proc) unchanged."""
    import json
    import subprocess
    import sys
    script = tmp_path / "blas_probe.py"
    script.write_text(_BLAS_PROBE)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, str(script), root], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if not out["blas_threads"]:
        pytest.skip("numpy's BLAS starts no worker threads here")
    spent = {t: v / out["hz"] for t, v in out["ticks"].items()}
    assert max(spent.values()) <= 0.02, "BLAS workers ran during the frames: %s s" % spent
