"""pytest set-up for the bpy wheel: one Blender per process, the add-on registered from the repo.

* ``read_factory_settings`` runs once, *before* registering (it would unregister add-ons);
  tests reset data with the ``blank`` fixture (``read_homefile(use_empty=True)``), which keeps them.
* GPU tests call :func:`helpers.require_gpu` (a tiny Workbench render initialises the GPU on Mesa
  llvmpipe through EGL). With ``CI`` set, a missing GPU fails the test instead of skipping it.
"""
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
TESTS = os.path.dirname(os.path.abspath(__file__))
if TESTS not in sys.path:
    sys.path.insert(0, TESTS)

# Blender's user folders (prefs, extensions and their wheels) go to a throw-away directory, so tests
# (test_extension.py installs the zip) never touch ~/.config/blender; must happen before `import bpy`.
if not os.environ.get("BLENDER_USER_RESOURCES"):
    import atexit
    import shutil
    import tempfile
    _user_dir = tempfile.mkdtemp(prefix="shlight-blender-user-")
    for _kind in ("RESOURCES", "CONFIG", "EXTENSIONS", "SCRIPTS", "DATAFILES"):
        os.environ["BLENDER_USER_" + _kind] = os.path.join(_user_dir, _kind.lower())
    atexit.register(shutil.rmtree, _user_dir, True)

import bpy  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)

import shlight_addon  # noqa: E402

shlight_addon.register()


def pytest_sessionfinish(session, exitstatus):
    session.config._shlight_exitstatus = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    # the bpy 4.2 / 4.5 modules crash in Python's finalisation (see compat.finalisation_crashes): end here,
    # after every report is written, with pytest's status
    from shlight_addon.blender import compat
    if compat.finalisation_crashes() and hasattr(config, "_shlight_exitstatus"):
        compat.end_process(config._shlight_exitstatus)


@pytest.fixture
def blank():
    """An empty scene with the add-on registered."""
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy.context.scene
