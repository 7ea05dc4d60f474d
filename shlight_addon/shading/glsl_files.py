"""The GLSL files shipped under ``shading/glsl/`` (read once, cached): ``source(name)``."""
import os

_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "glsl")
_cache = {}


def source(name):
    """Text of ``shading/glsl/<name>`` (e.g. ``"tile_cull.glsl"``); a missing file raises ``FileNotFoundError``
    naming it (an extension build that left the GLSL files out)."""
    text = _cache.get(name)
    if text is None:
        with open(os.path.join(_DIR, name), encoding="utf-8") as fh:
            text = _cache[name] = fh.read()
    return text


def names():
    """The shipped GLSL files' names."""
    return sorted(f for f in os.listdir(_DIR) if f.endswith(".glsl"))
