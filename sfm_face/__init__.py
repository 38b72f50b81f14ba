"""sfm-face: a few synchronized phone videos (or photos) of a face to a textured 3D mesh."""

__version__ = "0.1.0"
