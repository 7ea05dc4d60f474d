#!/usr/bin/env python3
"""Build shlight's Blender extension: one validated zip per platform, with its Python wheels.

Usage: ``python tools/build_extension.py [--out dist] [--platforms linux-x64 ...] [--offline]``

1. ``pip download --no-deps --only-binary=:all:`` the wheels pinned in ``requirements.txt`` of what the
   add-on imports at run time beyond Blender's own Python (``BUNDLED``: embreex) for every platform in ``PLATFORM_TAGS`` and every Python in ``PYTHON_VERSIONS`` (3.11:
   Blender 4.2 to 5.0; 3.13: Blender 5.1+) where PyPI has one. They are cached in ``build/wheels/``
   (git-ignored; ``index.json`` there remembers what was found and what does not exist), so later runs
   need no network.
2. Stage the package in a temporary folder: ``shlight_addon/`` contents (no ``__pycache__``, no
   tests), ``wheels/`` and ``blender_manifest.toml`` with its ``wheels`` list filled in.
3. Run Blender's own ``bl_pkg`` command-line tool (``blender_ext.py``, shipped in the bpy wheel, plain
   Python >= 3.11): ``validate`` the stage, ``build --split-platforms`` into ``--out``, then ``validate``
   every zip. Tags are checked against Blender's ``tags.py`` as ``blender --command extension build``
   does.

Result: ``<out>/shlight_addon-<version>-<platform>.zip`` (Blender writes the platform with ``_``, e.g.
``linux_x64``). Exit status 0 on success, 1 with a message on failure.
"""
import argparse
import glob
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE_DIR = os.path.join(ROOT, "shlight_addon")
MANIFEST = os.path.join(ROOT, "blender_manifest.toml")
REQUIREMENTS = os.path.join(ROOT, "requirements.txt")
DEFAULT_CACHE = os.path.join(ROOT, "build", "wheels")

#: Blender platform -> the pip ``--platform`` tag to ask for (the newest OS baseline embreex 4.4 ships)
PLATFORM_TAGS = {
    "linux-x64": "manylinux_2_28_x86_64",
    "windows-x64": "win_amd64",
    "macos-arm64": "macosx_14_0_arm64",
    "macos-x64": "macosx_13_0_x86_64",
}
#: Python versions of the Blender releases we support (4.2-5.0: 3.11, 5.1+: 3.13)
PYTHON_VERSIONS = ("3.11", "3.13")
#: distributions bundled as wheels (pinned versions are read from requirements.txt): the third-party modules
#: ``shlight_addon`` imports that Blender does not ship (numpy comes with Blender; trimesh is used by the tests and
#: benchmarks only)
BUNDLED = ("embreex",)
#: never copied into the package
EXCLUDE_DIRS = {"__pycache__", "tests", "test", ".pytest_cache"}


class BuildError(Exception):
    """A build step failed; the message says which and why."""


def log(msg):
    print("[extension] " + msg, flush=True)


def pinned_requirements(path=REQUIREMENTS, names=BUNDLED):
    """``{name: version}`` for ``names`` from ``name==version`` lines of a requirements file."""
    found = {}
    with open(path) as fh:
        for line in fh:
            m = re.match(r"^\s*([A-Za-z0-9_.\-]+)\s*==\s*([^\s;#]+)", line)
            if m and m.group(1).lower() in names:
                found[m.group(1).lower()] = m.group(2)
    missing = [n for n in names if n not in found]
    if missing:
        raise BuildError("requirements.txt has no '==' pin for: %s" % ", ".join(missing))
    return found


def blender_ext_script():
    """Path of Blender's ``bl_pkg/cli/blender_ext.py`` and of its ``tags.py`` inside the installed bpy wheel."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy module is not installed in this Python (%s); run 'make setup'" % sys.executable)
    bpy_dir = list(spec.submodule_search_locations)[0]
    scripts = sorted(glob.glob(os.path.join(bpy_dir, "*", "scripts", "addons_core", "bl_pkg", "cli",
                                            "blender_ext.py")))
    if not scripts:
        raise BuildError("Blender's extension tool blender_ext.py not found under %s" % bpy_dir)
    script = scripts[-1]
    version_dir = script.split(os.sep + "scripts" + os.sep)[0]
    tags = os.path.join(version_dir, "scripts", "modules", "_bpy_internal", "extensions", "tags.py")
    return script, (tags if os.path.exists(tags) else "")


# --------------------------------------------------------------------------- wheel tags

def wheel_tags(filename):
    """``(name, version, python_tags, abi_tags, platform_tags)`` of a wheel file name (PEP 427)."""
    parts = os.path.basename(filename)[:-len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise BuildError("not a wheel file name: %s" % filename)
    return (parts[0].lower().replace("_", "-"), parts[1], parts[-3].split("."), parts[-2].split("."),
            parts[-1].split("."))


def blender_platforms_of_tag(tag):
    """Blender platforms a wheel platform tag runs on (``any`` -> all of ``PLATFORM_TAGS``)."""
    if tag == "any":
        return set(PLATFORM_TAGS)
    if re.match(r"^(many|musl)?linux.*_x86_64$", tag):
        return {"linux-x64"}
    if tag == "win_amd64":
        return {"windows-x64"}
    if tag.startswith("macosx_"):
        if tag.endswith("_arm64"):
            return {"macos-arm64"}
        if tag.endswith("_x86_64"):
            return {"macos-x64"}
        if tag.endswith("_universal2"):
            return {"macos-arm64", "macos-x64"}
    return set()


def wheel_fits(filename, python_version, platform):
    """Whether a wheel can be used by CPython ``python_version`` ("3.11") on Blender ``platform``."""
    _, _, py_tags, abi_tags, plat_tags = wheel_tags(filename)
    major, minor = python_version.split(".")
    cp = "cp%s%s" % (major, minor)
    py_ok = any(t in (cp, "py%s" % major, "py%s%s" % (major, minor)) for t in py_tags)
    if not py_ok and "abi3" in abi_tags:  # stable ABI built for an older CPython 3
        py_ok = any(t.startswith("cp%s" % major) and int(t[3:] or 0) <= int(minor) for t in py_tags)
    return py_ok and any(platform in blender_platforms_of_tag(t) for t in plat_tags)


# --------------------------------------------------------------------------- download / cache

def _load_index(cache):
    path = os.path.join(cache, "index.json")
    if os.path.exists(path):
        with open(path) as fh:
            return json.load(fh)
    return {}


def _save_index(cache, index):
    with open(os.path.join(cache, "index.json"), "w") as fh:
        json.dump(index, fh, indent=1, sort_keys=True)


def _cached_fit(cache, name, version, python_version, platform):
    for path in sorted(glob.glob(os.path.join(cache, "*.whl"))):
        n, v = wheel_tags(path)[:2]
        if n == name and v == version and wheel_fits(path, python_version, platform):
            return os.path.basename(path)
    return None


def fetch_wheels(pins, platforms, cache=DEFAULT_CACHE, offline=False, refresh=False):
    """Download (or reuse) the wheels; returns ``(wheel file names, [(name, python, platform) missing])``.

    A pip result of "no matching distribution" is recorded as missing (PyPI has no such wheel); any other
    pip failure (network, bad pin) raises :class:`BuildError`.
    """
    os.makedirs(cache, exist_ok=True)
    index = {} if refresh else _load_index(cache)
    chosen, missing = [], []
    for name, version in sorted(pins.items()):
        for platform in platforms:
            for py in PYTHON_VERSIONS:
                key = "%s==%s cp%s %s" % (name, version, py.replace(".", ""), platform)
                wheel = _cached_fit(cache, name, version, py, platform)
                if wheel is None and key in index and index[key] is None:
                    missing.append((name, py, platform))  # known not to exist on PyPI
                    continue
                if wheel is None:
                    if offline:
                        raise BuildError("--offline: no cached wheel for %s in %s" % (key, cache))
                    wheel = _pip_download(name, version, py, platform, cache)
                    if wheel is None:
                        log("no wheel on PyPI for %s (skipped)" % key)
                        index[key] = None
                        missing.append((name, py, platform))
                        continue
                    log("downloaded %s" % wheel)
                index[key] = wheel
                if wheel not in chosen:
                    chosen.append(wheel)
    _save_index(cache, index)
    return chosen, missing


def _pip_download(name, version, python_version, platform, cache):
    before = set(os.listdir(cache))
    with tempfile.TemporaryDirectory(dir=cache, prefix=".dl-") as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
               "--disable-pip-version-check", "--python-version", python_version,
               "--platform", PLATFORM_TAGS[platform], "-d", tmp, "%s==%s" % (name, version)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            text = proc.stdout + proc.stderr
            if "No matching distribution found" in text:
                return None
            raise BuildError("pip download failed for %s==%s (Python %s, %s):\n%s"
                             % (name, version, python_version, platform, text.strip()[-2000:]))
        wheels = [f for f in os.listdir(tmp) if f.endswith(".whl")]
        if len(wheels) != 1:
            raise BuildError("pip download of %s==%s gave %r, expected one wheel" % (name, version, wheels))
        if wheels[0] not in before:
            shutil.move(os.path.join(tmp, wheels[0]), os.path.join(cache, wheels[0]))
    return wheels[0]


# --------------------------------------------------------------------------- stage / build

def manifest_with(manifest_text, wheels, platforms):
    """The manifest text with ``wheels = [...]`` filled and ``platforms`` set (other lines untouched)."""
    wheel_lines = "".join('  "./wheels/%s",\n' % w for w in sorted(wheels))
    text, n = re.subn(r"(?ms)^wheels\s*=\s*\[.*?\]", "wheels = [\n%s]" % wheel_lines, manifest_text, count=1)
    if n != 1:
        raise BuildError("blender_manifest.toml has no 'wheels = [...]' list to fill in")
    plat = "platforms = [%s]" % ", ".join('"%s"' % p for p in platforms)
    text, n = re.subn(r"(?m)^platforms\s*=\s*\[.*?\]", plat, text, count=1)
    if n != 1:
        raise BuildError("blender_manifest.toml has no one-line 'platforms = [...]' list")
    return text


def stage_package(stage, wheels, platforms, cache=DEFAULT_CACHE):
    """Fill ``stage`` with the package files, ``wheels/`` and the completed manifest."""
    def ignore(directory, names):
        return [n for n in names if n in EXCLUDE_DIRS or n.endswith((".pyc", ".pyo"))
                or (n.startswith("test_") and n.endswith(".py"))]
    shutil.copytree(PACKAGE_DIR, stage, ignore=ignore, dirs_exist_ok=True)
    os.makedirs(os.path.join(stage, "wheels"), exist_ok=True)
    for w in wheels:
        shutil.copy2(os.path.join(cache, w), os.path.join(stage, "wheels", w))
    with open(MANIFEST) as fh:
        text = manifest_with(fh.read(), wheels, platforms)
    with open(os.path.join(stage, "blender_manifest.toml"), "w") as fh:
        fh.write(text)
    tomllib.loads(text)  # a malformed manifest fails here with a TOML error, before Blender's tool


def run_blender_ext(script, args):
    """Run Blender's ``blender_ext.py`` with this Python; raises :class:`BuildError` on failure."""
    cmd = [sys.executable, script] + args
    proc = subprocess.run(cmd, capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise BuildError("Blender's extension tool failed (%s):\n%s" % (" ".join(args[:1]), out))
    return out


def build(out_dir, platforms=tuple(PLATFORM_TAGS), cache=DEFAULT_CACHE, offline=False, refresh=False):
    """Build and validate the zips; returns ``{platform: zip path}``."""
    unknown = [p for p in platforms if p not in PLATFORM_TAGS]
    if unknown:
        raise BuildError("unknown platform(s) %s; choose from %s" % (unknown, ", ".join(PLATFORM_TAGS)))
    with open(MANIFEST, "rb") as fh:
        manifest = tomllib.load(fh)
    pkg_id, version = manifest["id"], manifest["version"]
    script, tags = blender_ext_script()
    tag_args = ["--valid-tags", tags]
    pins = pinned_requirements()
    log("%s %s for %s; bundling %s" % (pkg_id, version, ", ".join(platforms),
                                       ", ".join("%s==%s" % kv for kv in sorted(pins.items()))))
    wheels, missing = fetch_wheels(pins, platforms, cache, offline=offline, refresh=refresh)
    for name, py, platform in missing:
        log("note: no %s wheel for Python %s on %s; there the add-on runs without it" % (name, py, platform))
    os.makedirs(out_dir, exist_ok=True)
    results = {}
    with tempfile.TemporaryDirectory(prefix="shlight-stage-") as tmp:
        stage = os.path.join(tmp, pkg_id)
        stage_package(stage, wheels, platforms, cache)
        log("staged %d files in %s" % (sum(len(f) for _, _, f in os.walk(stage)), stage))
        run_blender_ext(script, ["validate"] + tag_args + [stage])
        log("manifest and package validated by Blender's bl_pkg")
        for platform in platforms:  # a stale zip must never pass for a fresh one
            path = os.path.join(out_dir, "%s-%s-%s.zip" % (pkg_id, version, platform.replace("-", "_")))
            if os.path.exists(path):
                os.remove(path)
        run_blender_ext(script, ["build", "--source-dir", stage, "--output-dir", out_dir,
                                 "--split-platforms"] + tag_args)
    for platform in platforms:
        path = os.path.join(out_dir, "%s-%s-%s.zip" % (pkg_id, version, platform.replace("-", "_")))
        if not os.path.exists(path):
            raise BuildError("Blender's builder did not write %s" % path)
        run_blender_ext(script, ["validate"] + tag_args + [path])
        n_wheels = sum(1 for w in wheels if any(wheel_fits(w, py, platform) for py in PYTHON_VERSIONS))
        shown = os.path.relpath(path) if not os.path.relpath(path).startswith("..") else path
        log("%s: %.1f MB, %d wheels, validated" % (shown, os.path.getsize(path) / 1e6, n_wheels))
        results[platform] = path
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=os.path.join(ROOT, "dist"), help="output folder for the zips")
    parser.add_argument("--platforms", nargs="+", default=list(PLATFORM_TAGS), choices=list(PLATFORM_TAGS))
    parser.add_argument("--cache", default=DEFAULT_CACHE, help="wheel cache folder (default build/wheels)")
    parser.add_argument("--offline", action="store_true", help="use cached wheels only; fail if one is missing")
    parser.add_argument("--refresh", action="store_true", help="ignore the cache index and ask PyPI again")
    args = parser.parse_args(argv)
    try:
        results = build(args.out, tuple(args.platforms), args.cache, args.offline, args.refresh)
    except BuildError as exc:
        log("FAILED: %s" % exc)
        return 1
    log("done: %d zip(s) in %s" % (len(results), args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
