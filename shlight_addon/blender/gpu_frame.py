"""The viewport's GPU-first frame: the scene drawn with the GPU tile cull (``DrawSettings.culling``).

``draw_frame(scene, depsgraph, view_matrix, projection_matrix, options)`` draws into the bound framebuffer
through ``draw.draw_scene`` with the scene's settings and the options' culling, and returns a
:class:`FrameReport`. Which spheres shade which pixels is decided on the GPU (``gpu_cull``): no frame plan,
no per-cluster work on the CPU.
"""
import time
from dataclasses import dataclass, field

from ..shading import tile_cull
from . import draw, frame_cache


@dataclass
class FrameOptions:
    """``culling`` 'TILES' (the GPU tile cull) or 'NONE' (every sphere at every pixel, the exact picture);
    ``theta_min`` the influence threshold of the cull (radians)."""

    culling: str = "TILES"
    theta_min: float = tile_cull.DEFAULT_THETA_MIN


@dataclass
class FrameReport:
    """What one frame drew: ``culling``, spheres, receivers, shading draws, the draw's warnings, the main
    thread's wall time of the frame (``frame_ms``; the GPU may still be working) and the frame's
    ``gpu_cull.TileCull`` (None when unculled)."""

    culling: str
    spheres: int = 0
    objects: int = 0
    draws: int = 0
    frame_ms: float = 0.0
    warnings: list = field(default_factory=list)
    tile_lists: object = None


def draw_frame(scene, depsgraph, view_matrix, projection_matrix, options=None):
    """Draw one frame of the scene's receivers into the bound framebuffer; returns a :class:`FrameReport`."""
    options = options or FrameOptions()
    if options.culling not in ("TILES", "NONE"):
        raise ValueError("culling must be 'TILES' or 'NONE', got %r" % (options.culling,))
    t0 = time.perf_counter()
    settings = draw.DrawSettings.from_scene(scene)
    settings.culling = options.culling
    settings.theta_min = float(options.theta_min)
    report = draw.draw_scene(depsgraph, view_matrix, projection_matrix, settings,
                             cache=frame_cache.for_scene(scene, depsgraph.view_layer))
    return FrameReport(options.culling, report.spheres, report.objects, report.draws,
                       1e3 * (time.perf_counter() - t0), list(report.warnings), report.tile_lists)
