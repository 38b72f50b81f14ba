"""Texturing: visibility by ray casting, cosine/resolution view quality (seed 001), one view per face by a labelling
that trades quality against seams, charts packed into the atlas, colour levelling across seams.

Entry point :func:`run` (``sfm-face texture WS``) writes ``WS/texture/model.{obj,mtl,png,glb,ply}``; see docs/surface.md.
"""

from sfm_face.texture.config import BlendMode, PhotoSampling, TextureConfig
from sfm_face.texture.render import psnr, render_textured
from sfm_face.texture.stage import TexturedModel, run, texture_dir, texture_mesh
from sfm_face.texture.views import TexView, load_views

__all__ = ["BlendMode", "PhotoSampling", "TexView", "TextureConfig", "TexturedModel", "load_views", "psnr", "render_textured", "run", "texture_dir", "texture_mesh"]
