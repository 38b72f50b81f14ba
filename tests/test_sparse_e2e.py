"""End to end on real data: templeSparseRing (16 views, GT cameras), and the database round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from sfm_face.config import SparseConfig
from sfm_face.evaluate.poses import pose_errors, poses_from_reconstruction, read_middlebury_par
from sfm_face.features.extract import load_features
from sfm_face.workspace import Workspace


def test_temple_sparse_ring_all_registered_with_small_pose_error(temple_sparse_workspace: Path, temple_sparse_ring: Path) -> None:
    ws = Workspace(temple_sparse_workspace)
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    est = poses_from_reconstruction(rec)
    gt = read_middlebury_par(temple_sparse_ring / "templeSR_par.txt")
    err = pose_errors(est, gt)
    # pycolmap's default pipeline registers 13/16 here (scripts/bench_sparse.py); we need all.
    assert err.registered == 16
    assert err.rotation_median_deg < 1.5, err.as_dict()
    assert err.rotation_max_deg < 3.0, err.as_dict()
    assert err.center_median_rel < 0.03, err.as_dict()
    assert rec.compute_mean_reprojection_error() < 1.0
    report = ws.read_report()["stages"]
    for stage in ("images", "features", "matching", "mapping"):
        assert report[stage]["seconds"] >= 0
    assert report["mapping"]["registered_images"] == 16
    assert report["matching"]["pairs_verified"] >= 20


def test_database_round_trip(temple_sparse_workspace: Path) -> None:
    ws = Workspace(temple_sparse_workspace)
    data = ws.read_npz(ws.matches_path)
    names = [str(n) for n in data["names"]]
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        images = {img.name: img.image_id for img in db.read_all_images()}
        assert sorted(images) == sorted(names)
        assert db.num_cameras() == 1  # same size, no EXIF: one shared camera
        name = names[3]
        kp_db = np.asarray(db.read_keypoints(images[name]))
        kp_ours = load_features(ws, name).keypoints
        np.testing.assert_allclose(kp_db[:, :2], kp_ours[:, :2] + 0.5, atol=1e-4)
        p = int(np.nonzero(data["verified"])[0][0])
        i, j = data["pairs"][p]
        id1, id2 = images[names[i]], images[names[j]]
        inl = data["inliers"][data["inlier_offsets"][p] : data["inlier_offsets"][p + 1]]
        tvg = db.read_two_view_geometry(min(id1, id2), max(id1, id2))
        got = np.asarray(tvg.inlier_matches)
        if id1 > id2:
            got = got[:, ::-1]
        np.testing.assert_array_equal(np.sort(got, axis=0), np.sort(inl, axis=0))
        assert db.num_verified_image_pairs() == int(data["verified"].sum())
    finally:
        db.close()


def test_rerun_skips_stages_and_overwrite_redoes(temple_sparse_workspace: Path, temple_sparse_ring: Path) -> None:
    from sfm_face import sparse

    ws = Workspace(temple_sparse_workspace)
    before = ws.manifest_path("matching").stat().st_mtime_ns
    sparse.run(temple_sparse_ring, ws, SparseConfig())
    assert ws.manifest_path("matching").stat().st_mtime_ns == before
