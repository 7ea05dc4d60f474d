"""The extension zip: built by tools/build_extension.py, accepted by Blender's validator, installable.

The build downloads the linux-x64 wheels from PyPI on the first run (then reuses ``build/wheels/``).
The install goes into the throw-away BLENDER_USER_* folders set up in conftest.py, never ~/.config.
The repo copy of the add-on (registered by conftest) is unregistered while the installed copy is
enabled, since both register the same class names, and re-registered afterwards.
"""
import os
import re
import subprocess
import sys
import tomllib
import zipfile

import bpy
import pytest

import shlight_addon
from helpers import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import build_extension  # noqa: E402

EXT_MODULE = "bl_ext.user_default.shlight_addon"


@pytest.fixture(scope="module")
def linux_zip(tmp_path_factory):
    """Build the linux-x64 zip with the real tool (subprocess, as `make extension` runs it)."""
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "build_extension.py"),
                           "--out", str(out), "--platforms", "linux-x64"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        version = tomllib.load(fh)["version"]
    path = out / ("shlight_addon-%s-linux_x64.zip" % version)
    assert path.exists(), proc.stdout
    return str(path)


def _validate(path):
    script, tags = build_extension.blender_ext_script()
    return subprocess.run([sys.executable, script, "validate", "--valid-tags", tags, path],
                          capture_output=True, text=True, timeout=120)


# --------------------------------------------------------------------------- pure helpers

def test_wheel_tags_match_blender_platforms():
    fits = build_extension.wheel_fits
    lin = "embreex-4.4.0.post1-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"
    assert fits(lin, "3.11", "linux-x64")
    assert not fits(lin, "3.13", "linux-x64")
    assert not fits(lin, "3.11", "windows-x64")
    assert fits("embreex-4.4.0.post1-cp313-cp313-macosx_13_0_arm64.whl", "3.13", "macos-arm64")
    assert not fits("embreex-4.4.0.post1-cp313-cp313-macosx_13_0_arm64.whl", "3.13", "macos-x64")
    assert fits("x-1.0-cp38-abi3-win_amd64.whl", "3.11", "windows-x64")
    assert not fits("x-1.0-cp312-abi3-win_amd64.whl", "3.11", "windows-x64")
    for platform in build_extension.PLATFORM_TAGS:
        assert fits("trimesh-5.2.4-py3-none-any.whl", "3.13", platform)


def test_manifest_fill_keeps_everything_else():
    with open(os.path.join(ROOT, "blender_manifest.toml")) as fh:
        text = fh.read()
    original = tomllib.loads(text)
    filled = tomllib.loads(build_extension.manifest_with(text, ["b-1-py3-none-any.whl", "a-1-py3-none-any.whl"],
                                                        ["linux-x64"]))
    assert filled["wheels"] == ["./wheels/a-1-py3-none-any.whl", "./wheels/b-1-py3-none-any.whl"]
    assert filled["platforms"] == ["linux-x64"]
    for key in set(original) - {"wheels", "platforms"}:
        assert filled[key] == original[key], key


def test_manifest_declares_the_issue_contract():
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        m = tomllib.load(fh)
    assert (m["schema_version"], m["id"], m["blender_version_min"]) == ("1.0.0", "shlight_addon", "4.2.0")
    assert m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(m["platforms"]) == {"linux-x64", "windows-x64", "macos-arm64", "macos-x64"}
    assert set(m["permissions"]) == {"files"}  # preview renders only: no bake reports, no reading, no network
    assert "preview render" in m["permissions"]["files"] and "report" not in m["permissions"]["files"]
    assert re.fullmatch(r"[^<>]+ <[^@<>\s]+@[^@<>\s]+\.[a-z]+>", m["maintainer"]), m["maintainer"]
    assert re.fullmatch(r"https://[^\s]+", m["website"]), m["website"]
    assert m["wheels"] == []  # filled only in the staged copy, never committed


def _imported_top_modules(package_dir):
    """Top-level names of every absolute ``import`` / ``from ... import`` in the package's sources (ast)."""
    import ast
    names = set()
    for d, _, files in os.walk(package_dir):
        for f in files:
            if f.endswith(".py"):
                with open(os.path.join(d, f)) as fh:
                    tree = ast.parse(fh.read())
                for node in ast.walk(tree):
                    if isinstance(node, ast.Import):
                        names.update(a.name.split(".")[0] for a in node.names)
                    elif isinstance(node, ast.ImportFrom) and node.level == 0:
                        names.add(node.module.split(".")[0])
    return names


def test_bundled_wheels_are_what_the_add_on_imports():
    # third-party = neither the standard library nor Blender's own Python (bpy, gpu, mathutils, numpy...)
    blender_own = {"bpy", "gpu", "mathutils", "bl_ui", "bl_operators", "addon_utils", "numpy", "bpy_extras",
                   "gpu_extras", "bmesh", "idprop", "bl_math", "bl_app_override"}
    imported = _imported_top_modules(os.path.join(ROOT, "shlight_addon"))
    third_party = imported - set(sys.stdlib_module_names) - blender_own
    assert third_party == set(build_extension.BUNDLED), sorted(third_party)
    assert "trimesh" not in build_extension.BUNDLED


# --------------------------------------------------------------------------- the built zip

def test_zip_contents(linux_zip):
    with zipfile.ZipFile(linux_zip) as zf:
        names = set(zf.namelist())
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    assert not any("__pycache__" in n or n.endswith(".pyc") or "/tests/" in n for n in names)
    pkg = os.path.join(ROOT, "shlight_addon")
    expected = {os.path.relpath(os.path.join(d, f), pkg).replace(os.sep, "/")
                for d, dirs, files in os.walk(pkg) if "__pycache__" not in d
                for f in files if f.endswith((".py", ".glsl"))}
    assert expected and expected <= names, sorted(expected - names)
    wheels = sorted(n for n in names if n.startswith("wheels/"))
    assert any(w.startswith("wheels/embreex-4.4.0.post1-cp311-cp311-manylinux") for w in wheels), wheels
    assert any(w.startswith("wheels/embreex-4.4.0.post1-cp313-cp313-manylinux") for w in wheels), wheels
    assert not any("trimesh" in w for w in wheels), wheels  # only tests and benchmarks import it
    assert not any("win_amd64" in w or "macosx" in w for w in wheels), wheels
    assert sorted("./" + w for w in wheels) == sorted(manifest["wheels"])
    assert manifest["build"]["generated"]["platforms"] == ["linux-x64"]


def test_zip_passes_blenders_validator(linux_zip):
    proc = _validate(linux_zip)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_validator_rejects_a_broken_manifest(linux_zip, tmp_path):
    # proves the validator call above can fail: same zip, tagline ending in punctuation
    bad = str(tmp_path / "bad.zip")
    with zipfile.ZipFile(linux_zip) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "blender_manifest.toml":
                text, n = re.subn(r'(?m)^tagline = "(.*)"$', r'tagline = "\1."', data.decode())
                assert n == 1
                data = text.encode()
            dst.writestr(item, data)
    proc = _validate(bad)
    assert proc.returncode != 0
    assert "tagline" in (proc.stdout + proc.stderr)


# --------------------------------------------------------------------------- install into bpy

def _user_repo_index():
    repos = bpy.context.preferences.extensions.repos
    return [i for i, r in enumerate(repos) if r.module == "user_default"][0]


def _bundled_embreex_check(ext_site, repo_dir):
    """In a clean interpreter (no site, venv only for numpy): the *installed* add-on's RayScene on the
    *bundled* embreex hits a triangle at the analytic distance."""
    import numpy
    numpy_site = os.path.dirname(os.path.dirname(numpy.__file__))
    code = (
        "import sys; sys.path[:0] = [%r, %r, %r]\n"
        "import numpy as np, embreex\n"
        "from shlight_addon.bake import ray_engine\n"
        "assert ray_engine.embree_status()[0], ray_engine.embree_status()\n"
        "s = ray_engine.RayScene([[0, 0, 2.5], [1, 0, 2.5], [0, 1, 2.5]], [[0, 1, 2]])\n"
        "prim, t, back = s.intersect(np.array([[0.2, 0.2, 0.0]]), np.array([[0.0, 0.0, 1.0]]))\n"
        "print(embreex.__file__); print(ray_engine.__file__); print(int(prim[0]), float(t[0]))\n"
    ) % (repo_dir, ext_site, numpy_site)
    proc = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=os.path.dirname(ext_site))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    emb_file, engine_file, hit = proc.stdout.strip().splitlines()[-3:]
    assert emb_file.startswith(ext_site), emb_file
    assert engine_file.startswith(repo_dir), engine_file
    prim, t = hit.split()
    assert int(prim) == 0 and abs(float(t) - 2.5) < 1e-5


def _operator_idnames(modules):
    return sorted(cls.bl_idname for mod in modules for cls in getattr(mod, "classes", ())
                  if issubclass(cls, bpy.types.Operator))


def test_wrong_platform_zip_finishes_but_is_not_enabled(linux_zip, tmp_path):
    # why the install test checks preferences.addons: the operator says FINISHED regardless
    bad = str(tmp_path / "shlight_addon-windows_only.zip")
    with zipfile.ZipFile(linux_zip) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "blender_manifest.toml":
                text, n = re.subn(r'(?m)^platforms = \[.*\]$', 'platforms = ["windows-x64"]', data.decode())
                assert n == 2  # the manifest's list and the generated one
                data = text.encode()
            dst.writestr(item, data)
    shlight_addon.unregister()
    try:
        result = bpy.ops.extensions.package_install_files(
            filepath=bad, repo="user_default", enable_on_install=True, overwrite=True)
        assert result == {"FINISHED"}
        assert EXT_MODULE not in bpy.context.preferences.addons
        assert not hasattr(bpy.types, "SHLIGHT_PT_main")
        assert not os.path.exists(os.path.join(bpy.utils.user_resource("EXTENSIONS"), "user_default",
                                               "shlight_addon"))
    finally:
        shlight_addon.register()


def test_install_zip_like_blender(linux_zip):
    from shlight_addon import blender as repo_glue
    repo_ops = _operator_idnames(repo_glue._modules())
    ext_dir = bpy.utils.user_resource("EXTENSIONS")
    assert not os.path.realpath(ext_dir).startswith(os.path.realpath(os.path.expanduser("~/.config"))), \
        "conftest should point BLENDER_USER_EXTENSIONS at a temporary folder"
    shlight_addon.unregister()
    assert not hasattr(bpy.types, "SHLIGHT_PT_main")
    installed = False
    try:
        result = bpy.ops.extensions.package_install_files(
            filepath=linux_zip, repo="user_default", enable_on_install=True, overwrite=True)
        installed = True
        assert result == {"FINISHED"}
        # FINISHED is returned even for a wrong platform: check the add-on is really enabled
        assert EXT_MODULE in bpy.context.preferences.addons
        mod = sys.modules[EXT_MODULE]
        repo_dir = os.path.join(ext_dir, "user_default")
        assert os.path.realpath(mod.__file__).startswith(os.path.realpath(repo_dir))
        assert bpy.types.SHLIGHT_PT_main.__module__.startswith(EXT_MODULE)
        assert bpy.types.SHLIGHT_PT_main.bl_category == "SH Light"
        glue = sys.modules[EXT_MODULE + ".blender"]
        classes = [c for m in glue._modules() for c in getattr(m, "classes", ())]
        assert classes and all(c.is_registered for c in classes)
        assert _operator_idnames(glue._modules()) == repo_ops
        for idname in repo_ops:
            category, name = idname.split(".")
            assert getattr(getattr(bpy.ops, category), name).get_rna_type() is not None
        obj = bpy.data.objects.new("shlight_ext_probe", None)
        try:
            assert obj.shlight.role == "AUTO"
            obj.shlight.role = "DYNAMIC"
            assert obj.shlight.role == "DYNAMIC"
        finally:
            bpy.data.objects.remove(obj)
        assert sys.modules[EXT_MODULE + ".bake.ray_engine"].embree_status()[0]
        ext_site = os.path.join(ext_dir, ".local", "lib", "python%d.%d" % sys.version_info[:2], "site-packages")
        assert os.path.isdir(os.path.join(ext_site, "embreex")), os.listdir(ext_dir)
        _bundled_embreex_check(ext_site, repo_dir)

        result = bpy.ops.extensions.package_uninstall(repo_index=_user_repo_index(), pkg_id="shlight_addon")
        installed = False
        assert result == {"FINISHED"}
        assert EXT_MODULE not in bpy.context.preferences.addons
        assert not hasattr(bpy.types, "SHLIGHT_PT_main")
        assert not hasattr(bpy.types.Object, "shlight")
        assert not os.path.exists(os.path.join(repo_dir, "shlight_addon"))
        assert not os.path.exists(os.path.join(ext_site, "embreex"))
        leftover = [f for n in dir(bpy.app.handlers) if isinstance(getattr(bpy.app.handlers, n), list)
                    for f in getattr(bpy.app.handlers, n)
                    if getattr(f, "__module__", "").startswith(EXT_MODULE)]
        assert not leftover, leftover
    finally:
        if installed:  # a failed assertion above: still leave no installed copy behind
            import addon_utils
            import shutil
            addon_utils.disable(EXT_MODULE, default_set=True)
            shutil.rmtree(os.path.join(ext_dir, "user_default", "shlight_addon"), ignore_errors=True)
        shlight_addon.register()
    # the repo copy works again
    assert bpy.types.SHLIGHT_PT_main.__module__ == "shlight_addon.blender.panel"
    obj = bpy.data.objects.new("shlight_repo_probe", None)
    try:
        obj.shlight.role = "IGNORE"
        assert obj.shlight.role == "IGNORE"
    finally:
        bpy.data.objects.remove(obj)
