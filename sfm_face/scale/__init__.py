"""Metric scale: millimetres per unit of the sparse model, from a printed board, two phones or two points (docs/scale.md).

Entry point :func:`run` (`sfm-face scale WS SPEC`, `sfm-face run --scale SPEC`) writes ``WS/scale.json``;
:func:`read_scale` reads it. :mod:`sfm_face.scale.spec` parses the `--scale` values and builds the ChArUco board
(the synthetic renderer's too).
"""

from sfm_face.scale.spec import BoardSpec, ScaleKind, ScaleSpec, parse_board, parse_scale
from sfm_face.scale.stage import ScaleConfig, read_scale, run

__all__ = ["BoardSpec", "ScaleConfig", "ScaleKind", "ScaleSpec", "parse_board", "parse_scale", "read_scale", "run"]
