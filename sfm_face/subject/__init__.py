"""Subject isolation: the subject's box and masks from the cameras and the sparse points (docs/subject.md).

Entry point :func:`run` (run by `sfm-face sparse`, `dense` and `run` with ``--subject``) writes
``WS/masks/`` and ``WS/subject.json``.
"""

from sfm_face.subject.config import SubjectConfig, SubjectMode, parse_subject
from sfm_face.subject.stage import run

__all__ = ["SubjectConfig", "SubjectMode", "parse_subject", "run"]
