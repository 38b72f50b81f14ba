"""Dense reconstruction: PMVS-style patch densification (Furukawa & Ponce, PAMI 2010).

Entry point :func:`run` (``sfm-face dense WS``) writes ``WS/dense/points.ply``; see docs/dense.md.
"""

from sfm_face.dense.config import DenseConfig
from sfm_face.dense.stage import points_path, run

__all__ = ["DenseConfig", "points_path", "run"]
