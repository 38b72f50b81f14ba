"""Phone videos in: streaming decoding with timestamps, time sync, synchronised keyframes.

Stages: :func:`sfm_face.capture.sync.run` (``WS/sync.json``) and
:func:`sfm_face.capture.keyframes.run` (``WS/images/phoneK/frame_NNNN.png``,
``WS/keyframes.json``). See docs/capture_sync.md.
"""

from sfm_face.capture.config import KeyframeConfig, SyncConfig, SyncMethod

__all__ = ["KeyframeConfig", "SyncConfig", "SyncMethod"]
