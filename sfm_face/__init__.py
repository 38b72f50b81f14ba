"""sfm-face: a few synchronized phone videos (or photos) of a face to a textured 3D mesh."""

# OpenCV must be loaded before pycolmap: pycolmap's wheel brings its own zlib, and when it is
# loaded first OpenCV's PNG writer binds to it and crashes ("free(): invalid pointer"). Importing
# sfm_face (or cv2) before pycolmap avoids it; docs/troubleshooting.md says so too.
import cv2  # noqa: F401  (import order matters, see above)

__version__ = "0.1.0"
