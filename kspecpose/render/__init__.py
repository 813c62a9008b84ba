"""Rendering for kspecpose: mask, depth and sharp-edge images, specular-metal RGB, optical-flow targets.

``Renderer(backend='gl')`` uses moderngl with a headless EGL context (created
lazily per process and torn down before ``fork``, so DataLoader workers are
safe); ``backend='torch'`` is a pure-PyTorch z-buffer rasteriser that runs on
the poses' device. Nothing is created at import time.
"""

from kspecpose.render.flow import optical_flow
from kspecpose.render.gl_context import gl_available
from kspecpose.render.mesh_data import RenderInputError
from kspecpose.render.output import FlowOutput, RenderOutput, RGBRender
from kspecpose.render.renderer import Renderer
from kspecpose.render.rgb import render_rgb
from kspecpose.render.shading import Light, Material

__all__ = [
    "FlowOutput",
    "gl_available",
    "Light",
    "Material",
    "RGBRender",
    "RenderInputError",
    "RenderOutput",
    "Renderer",
    "optical_flow",
    "render_rgb",
]

