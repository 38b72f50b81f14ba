"""`sfm-face batch`: a herd in one go, many captures as one batch on Dask distributed (docs/batch.md).

    from sfm_face import batch
    captures = batch.read_captures("herd/")                 # one subfolder per animal, or a CSV id,path[,options...]
    result = batch.run(captures, "herd_out", batch.BatchConfig(workers=2))
    result.done, result.failed                              # OUT/<id>/ workspaces, OUT/batch.csv, OUT/index.html

Modules: :mod:`~sfm_face.batch.captures` (what a capture is, its options), :mod:`~sfm_face.batch.worker`
(the task that runs one capture), :mod:`~sfm_face.batch.records` (OUT's layout, batch.csv, index.html),
:mod:`~sfm_face.batch.engine` (the Dask cluster, retries, progress).
"""

from __future__ import annotations

from sfm_face.batch.captures import (
    RUN_OPTIONS,
    Capture,
    pipeline_config,
    read_captures,
    read_config_file,
)
from sfm_face.batch.engine import (
    RESOURCE,
    BatchConfig,
    BatchResult,
    default_workers,
    run,
    run_inline,
)
from sfm_face.batch.records import COLUMNS, BatchFolder
from sfm_face.batch.worker import run_capture

__all__ = [
    "COLUMNS", "RESOURCE", "RUN_OPTIONS", "BatchConfig", "BatchFolder", "BatchResult", "Capture", "default_workers",
    "pipeline_config", "read_captures", "read_config_file", "run", "run_capture", "run_inline",
]
