"""The dense targets on the synthetic Spot capture in the barn (4 phones, 960x540, stills): accuracy (90%) under
0.3% of the GT diagonal, completeness at 0.6% of the diagonal over the GT surface seen by >= 2 phones.

Two rows, scored as `sfm-face evaluate` scores them (similarity of camera centres, crop to the subject):

- GT cameras and GT masks (the dense stage alone): completeness >= 90%. Measured 0.26-0.27% / 90.4-91.4% (before
  the rescue of removed patches; not re-measured with it, passes).
- nothing given (the product path: sparse -> subject auto -> camera refinement -> dense): mask IoU, share of
  the cloud on the subject, accuracy < 0.3%, completeness >= 90%. Measured (scripts/bench_subject.py spot --seeds
  0,...,8, with the rescue, the protrusion beyond the masks, expansion from the best-scoring parent and the island
  seeds): IoU 0.970-0.972, 99.0-99.6% on the subject, 0.232-0.266% / 91.8-93.2% over nine renders (7 and 8 never seen
  while tuning); this render is seed 0: 0.255% / 92.0% (before the island seeds 0.245% / 91.4%, and seed 6 89.0%;
  before the protrusion 0.276% / 89.3%: the auto masks miss the horns, docs/dense.md "Island seeds"). The bound
  below keeps 0.77 points of margin on this render.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from sfm_face import dense, sparse, subject
from sfm_face.config import SparseConfig
from sfm_face.dense.refine import RefineConfig
from sfm_face.dense.refine import run as refine
from sfm_face.evaluate.masks import gt_silhouettes, mask_ious
from sfm_face.evaluate.run import EvaluateConfig
from sfm_face.evaluate.run import run as evaluate
from sfm_face.synthetic.camera import PhoneRigConfig
from sfm_face.synthetic.stills import StillsConfig, render_stills
from sfm_face.workspace import Workspace
from tests.conftest import shared_dataset


@pytest.fixture(scope="module")
def spot_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    mesh = shared_dataset("spot_cow") / "cow.obj"
    return render_stills(mesh, tmp_path_factory.mktemp("spot") / "capture", StillsConfig(rig=PhoneRigConfig(width=960, height=540, num_phones=4)))


def test_spot_with_gt_cameras_and_masks(spot_capture: Path, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    ws.sparse_model_dir(0).mkdir(parents=True)
    pycolmap.Reconstruction(str(spot_capture / "gt")).write(str(ws.sparse_model_dir(0)))
    ws.images_dir.symlink_to(spot_capture / "images")
    for name, sil in gt_silhouettes(spot_capture / "gt").items():
        ws.mask_path(name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(ws.mask_path(name)), sil.astype(np.uint8) * 255)
    dense.run(ws, dense.DenseConfig())
    s = evaluate(ws, spot_capture / "gt", EvaluateConfig(geometry="dense"))["surface"]
    assert s["accuracy_rel"] < 0.003, s
    assert s["completeness"] >= 0.90, s


def test_spot_with_nothing_given(spot_capture: Path, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    sparse.run(spot_capture / "images", ws, SparseConfig())
    subject.run(ws, subject.SubjectConfig())
    refine(ws, RefineConfig(), dense.DenseConfig(), SparseConfig().mapper)
    dense.run(ws, dense.DenseConfig())
    ious = mask_ious(ws, spot_capture / "gt")
    assert np.median(list(ious.values())) >= 0.95, ious
    ev = evaluate(ws, spot_capture / "gt", EvaluateConfig(geometry="dense"))
    s = ev["surface"]
    points = ws.read_report()["stages"]["dense"]["points"]
    assert ev["points_outside_crop"] <= 0.05 * points, (ev["points_outside_crop"], points)  # >= 95% on the subject
    assert s["accuracy_rel"] < 0.003, s
    assert s["completeness"] >= 0.912, s
    assert ev["relative_rotation_median_deg"] < 0.05, ev
