"""Rig mode on synthetic videos of Spot turning in front of 4 static phones, against ground truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sfm_face import pipeline
from sfm_face.capture.config import KeyframeConfig, MaskConfig, MaskMode
from sfm_face.dense.ply import read_points_ply
from sfm_face.evaluate.rig import evaluate, load_rig_ground_truth
from sfm_face.workspace import Workspace
from tests.conftest import shared_dataset

KEYFRAMES = KeyframeConfig(num_keyframes=8)  # 6 instants leave the rig weaker (phone4 0.5-0.7 deg, docs/rig.md)


def _render(out: Path, *, turn: float, nod: float, size: tuple[int, int], duration: float) -> Path:
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.video import VideoConfig, render_videos

    mesh = shared_dataset("spot_cow") / "cow.obj"
    cfg = VideoConfig(
        rig=PhoneRigConfig(num_phones=4, width=size[0], height=size[1]),
        duration_s=duration,
        fps=15.0,
        max_offset_s=0.5,
        turn_deg=turn,
        nod_deg=nod,
        seed=2,
    )
    return render_videos(mesh, out, cfg)


@pytest.fixture(scope="module")
def spot_turning(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 phones at 960x540 (the Spot benchmark's size), 3 s at 15 fps, the head turning 40 degrees and nodding."""
    return _render(tmp_path_factory.mktemp("rig") / "capture", turn=40.0, nod=8.0, size=(960, 540), duration=3.0)


def _videos(capture: Path) -> list[str]:
    return [str(p) for p in sorted((capture / "videos").glob("phone*.mp4"))]


def _scores(ws: Workspace, capture: Path, *, instants: list[str] | None, icp: bool) -> dict:
    kf = json.loads((ws.root / "keyframes.json").read_text())
    gt = load_rig_ground_truth(capture, kf)
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    pts = read_points_ply(ws.root / "dense" / "points.ply")
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    return evaluate(rec, xyz, gt, instants=instants, icp=icp)


@pytest.fixture(scope="module")
def rig_run(spot_turning: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Workspace, dict]:
    ws = Workspace(tmp_path_factory.mktemp("rig_ws") / "ws")
    cfg = pipeline.PipelineConfig(keyframes=KEYFRAMES, until=pipeline.Stage.DENSE)  # mode auto
    pipeline.run(_videos(spot_turning), ws, cfg)
    return ws, _scores(ws, spot_turning, instants=None, icp=False)


def test_auto_mode_picks_rig_and_registers_every_instant(rig_run: tuple[Workspace, dict]) -> None:
    ws, figs = rig_run
    stages = ws.read_report()["stages"]
    assert stages["pipeline"]["mode"] == "rig" and stages["pipeline"]["mask_mode"] == "motion"
    rig = stages["mapping"]["rig"]
    assert rig["registered_instants"] >= 0.9 * len(rig["instants"])
    assert figs["registered_instants"] >= 0.9 * figs["instants"]
    assert all(v["reprojection_error_px"] < 1.0 for v in rig["instants"].values())
    assert rig["subject_motion_deg"] > 10.0
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    assert rec.num_rigs() == 1 and rec.num_frames() == len(rig["instants"])


def test_rig_relative_poses_match_the_static_phones(rig_run: tuple[Workspace, dict]) -> None:
    _, figs = rig_run
    rel = figs["relative_poses"]
    assert sorted(rel) == ["phone2", "phone3", "phone4"]
    # Measured: 0.03-0.16 deg, 0.04-0.16% of the baseline over runs (960x540, 8 instants; docs/rig.md).
    assert max(v["rotation_deg"] for v in rel.values()) < 0.5, rel
    assert max(v["translation_share"] for v in rel.values()) < 0.01, rel


def test_rig_mode_beats_the_single_instant(rig_run: tuple[Workspace, dict], spot_turning: Path, tmp_path: Path) -> None:
    """Completeness over the surface seen by 2+ phones at any instant, rig vs the best instant."""
    rig_ws, rig = rig_run
    # The rig run's sync, keyframes and motion masks are this run's too (same options): start from a copy of its
    # workspace, as a user rerunning with --mode static would; the stages after them are redone for one instant.
    shutil.copytree(rig_ws.root, tmp_path / "static", symlinks=True)
    ws = Workspace(tmp_path / "static")
    cfg = pipeline.PipelineConfig(
        keyframes=KEYFRAMES,
        until=pipeline.Stage.DENSE,
        video_mode=pipeline.VideoMode.STATIC,
        masks=MaskConfig(mode=MaskMode.MOTION, margin_px=pipeline.RIG_MASK_MARGIN_PX),
    )
    results = pipeline.run(_videos(spot_turning), ws, cfg)
    assert {"sync", "keyframes"} <= {name for name, r in results.items() if not r.ran}, {n: r.ran for n, r in results.items()}
    best = Path(pipeline.best_instant_images(ws)[0]).name
    single = _scores(ws, spot_turning, instants=[best], icp=True)
    c_rig, c_one = rig["surface"]["completeness"], single["surface"]["completeness"]
    # The margin was 15 points (measured 22-25: rig 92.9-93.7%, the best instant 68.3-71.0%). The dense
    # stage's rescue of removed patches (docs/dense.md) lifts the 4-image instant, two phones per flank, to 78.5%
    # while the rig stays at 92.6% (its 32 images leave little for it to rescue): 14.1 points. The margin asserted is
    # 10 points, below the spread of both figures over runs; what rig mode adds is also bounded absolutely below.
    assert c_rig >= c_one + 0.10, (c_rig, c_one)
    # Measured at 960x540 (scripts/bench_rig.py --size 960x540, three runs): 0.208-0.260% at 93-94%
    # completeness, against the 0.3%; the single best instant 68-71% (0.27-0.37%). Those
    # runs moved because the synthetic videos did (libx264's AVX-512 assembly, fixed: docs/rig.md
    # "Limits"); a render still depends on the CPU's instruction sets (shared focal length 0.8% long
    # in one run), so the test allows 0.33%. At 640x360: 0.32-0.38% (the pixel is 0.25% of the
    # diagonal there, 0.17% here); docs/rig.md.
    assert rig["surface"]["accuracy_rel"] < 0.0033, rig["surface"]
    assert c_rig > 0.85, rig["surface"]


def test_still_head_says_rig_mode_adds_nothing(tmp_path: Path) -> None:
    capture = _render(tmp_path / "still", turn=0.0, nod=0.0, size=(480, 270), duration=1.5)
    ws = Workspace(tmp_path / "ws")
    cfg = pipeline.PipelineConfig(keyframes=KeyframeConfig(num_keyframes=4), until=pipeline.Stage.SPARSE, video_mode=pipeline.VideoMode.RIG)
    pipeline.run(_videos(capture), ws, cfg)
    stages = ws.read_report()["stages"]
    assert stages["pipeline"]["mode"] == "static"
    assert "did not move" in stages["pipeline"]["why"] and "rig mode adds nothing" in stages["pipeline"]["why"]
    assert stages["mapping"]["registered_images"] == 4


def test_rig_dense_config_applies_the_rig_overrides() -> None:
    from sfm_face.dense.config import DenseConfig

    cfg = pipeline.rig_dense_config(pipeline.PipelineConfig(), 640)
    assert (cfg.level, cfg.min_images, cfg.ncc_after, cfg.max_optimise_views) == (0, 5, 0.85, 8)
    assert (cfg.max_references, cfg.max_views, cfg.cell_size) == (12, 12, 2)
    big = pipeline.rig_dense_config(pipeline.PipelineConfig(), 4000)
    assert big.level is None  # large images keep the automatic level
    given = DenseConfig(level=1, min_images=3, ncc_after=0.7, max_optimise_views=4)
    off = pipeline.PipelineConfig(dense=given, rig_dense_min_images=0, rig_dense_ncc_after=0.0, rig_dense_max_optimise_views=-1,
                                 rig_dense_max_references=0, rig_dense_max_views=0, rig_dense_cell_size=0)
    assert pipeline.rig_dense_config(off, 640) == given


def test_robust_rig_loss_needs_a_positive_scale(tmp_path: Path) -> None:
    from sfm_face.config import MapperConfig
    from sfm_face.errors import ConfigError
    from sfm_face.sfm.rig import apply_rig

    with pytest.raises(ConfigError, match="rig_loss_scale_px"):
        apply_rig(tmp_path / "database.db", pycolmap.Reconstruction(), MapperConfig(rig=True, rig_loss_scale_px=0.0))
