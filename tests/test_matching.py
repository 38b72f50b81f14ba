"""Matching on a real pair with ground-truth cameras (templeSparseRing views 1 and 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sfm_face.config import FeatureConfig, MatchConfig, VerifyConfig
from sfm_face.evaluate.poses import read_middlebury_par
from sfm_face.features.extract import detect
from sfm_face.features.match import (
    DescriptorIndex,
    dedupe_fused,
    match_pair,
    ratio_mutual_matches,
    verify_pair,
)
from sfm_face.images import read_image


def _gt_fundamental(par: Path, a: str, b: str) -> np.ndarray:
    gt = read_middlebury_par(par)
    p1, p2 = gt[a], gt[b]
    R = p2.R @ p1.R.T
    t = p2.t - R @ p1.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(p2.K).T @ tx @ R @ np.linalg.inv(p1.K)


def _epipolar_px(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    l2 = (F @ np.c_[x1, np.ones(len(x1))].T).T
    return np.abs(np.sum(l2 * np.c_[x2, np.ones(len(x2))], axis=1)) / np.linalg.norm(l2[:, :2], axis=1)


def test_ratio_mutual_exact() -> None:
    idx12 = np.array([[0, 1], [1, 0], [2, 0], [-1, -1]])
    d12 = np.array([[1.0, 10.0], [1.0, 1.1], [1.0, 9.0], [np.inf, np.inf]])
    idx21 = np.array([0, 1, 0])  # image-2 point 2's nearest is image-1 point 0: not mutual for (2, 2)
    m = ratio_mutual_matches(idx12, d12, idx21, ratio_sq=0.64, mutual=True)
    assert m.tolist() == [[0, 0]]
    m = ratio_mutual_matches(idx12, d12, idx21, ratio_sq=0.64, mutual=False)
    assert m.tolist() == [[0, 0], [2, 2]]


def test_real_pair_matches_agree_with_ground_truth_epipolar_geometry(temple_sparse_ring: Path) -> None:
    a, b = "templeSR0001.png", "templeSR0002.png"
    fcfg, mcfg = FeatureConfig(), MatchConfig()
    f1 = detect(read_image(temple_sparse_ring / a, grayscale=True), fcfg)
    f2 = detect(read_image(temple_sparse_ring / b, grayscale=True), fcfg)
    assert f1.num_sift > 500 and f1.num_orb > 500
    i1, i2 = DescriptorIndex(f1, mcfg, use_root_sift=True), DescriptorIndex(f2, mcfg, use_root_sift=True)
    putative, n_sift = match_pair(i1, i2, f1.num_sift, f2.num_sift, mcfg)
    keep = dedupe_fused(putative, f1.keypoints, f2.keypoints, n_sift)
    putative = putative[keep]
    n_sift_kept = int(keep[:n_sift].sum())
    inliers, ok, _, F, _, thr = verify_pair(f1.keypoints, f2.keypoints, f1.image_size, f2.image_size, putative, VerifyConfig())
    assert ok
    assert len(inliers) >= 150
    # Fusion adds matches: ORB contributes a real share of the verified set.
    from_orb = int((inliers[:, 0] >= f1.num_sift).sum())
    assert from_orb >= 0.1 * len(inliers), (from_orb, len(inliers), n_sift_kept)
    assert 0.3 < thr < 6.0
    F_gt = _gt_fundamental(temple_sparse_ring / "templeSR_par.txt", a, b)
    x1 = f1.keypoints[inliers[:, 0], :2].astype(np.float64)
    x2 = f2.keypoints[inliers[:, 1], :2].astype(np.float64)
    err_gt = _epipolar_px(F_gt, x1, x2)
    # Inliers lie on the true epipolar lines (Middlebury calibration is good to ~0.5 px).
    assert np.median(err_gt) < 1.5, np.median(err_gt)
    assert np.mean(err_gt < 4.0) > 0.95
    # Putative matches off the true geometry are mostly rejected.
    xp1 = f1.keypoints[putative[:, 0], :2].astype(np.float64)
    xp2 = f2.keypoints[putative[:, 1], :2].astype(np.float64)
    bad = _epipolar_px(F_gt, xp1, xp2) > 10
    in_set = {tuple(r) for r in inliers.tolist()}
    bad_kept = sum(1 for k in np.nonzero(bad)[0] if tuple(putative[k].tolist()) in in_set)
    assert bad_kept <= 0.02 * max(1, bad.sum()) + 2
