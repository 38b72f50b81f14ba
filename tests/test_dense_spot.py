"""Issue "Dense reconstruction": the quality targets on the synthetic Spot capture (4 phones, 960x540, stills).

Scored as `scripts/bench_dense.py` and `sfm-face evaluate` score it (similarity of camera centres, crop to
the subject box): accuracy (90%) under 0.3% of the GT diagonal, completeness at 0.6% of the diagonal over
the GT surface seen by >= 2 phones at least 90%. Measured (docs/dense.md): GT cameras 0.270% / 91.4%, our
sparse model 0.253% / 90.7% (the same in fresh runs); ~20 s each on 2 cores.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sfm_face import dense
from sfm_face.workspace import Workspace
from tests.conftest import load_script, shared_dataset


@pytest.mark.parametrize("gt_poses", [True, False], ids=["gt_cameras", "our_sparse_model"])
def test_spot_accuracy_and_completeness(tmp_path: Path, gt_poses: bool) -> None:
    mesh = shared_dataset("spot_cow") / "cow.obj"
    bench = load_script("bench_dense")
    ws = Workspace(tmp_path / "ws")
    cap = bench.render_capture(mesh, ws, "960x540", 4, gt_poses=gt_poses)
    bench.write_gt_masks(ws, cap)  # subject masks, as a segmentation stage would give
    ply = dense.run(ws, dense.DenseConfig())
    sc = bench.score(ws, cap, ply)
    assert sc["accuracy_rel"] < 0.003, sc
    assert sc["completeness"] >= 0.90, sc
    if not gt_poses:
        assert sc["rotation_error_median_deg"] < 0.1, sc
