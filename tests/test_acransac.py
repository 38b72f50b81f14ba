"""Tests of sfm_face.features.acransac on seeded synthetic two-view scenes.

Two pinhole cameras (f = 1000 px, 1280 x 960 images) look at random 3D points (or a plane for
H); true correspondences get Gaussian noise, outliers are uniform in both images. Tolerances
were set from measured values (see the comments) with margin.
"""

from __future__ import annotations

import numpy as np
import pytest

from sfm_face.errors import ConfigError
from sfm_face.features.acransac import (
    AcRansacConfig,
    AcRansacResult,
    estimate_essential,
    estimate_fundamental,
    estimate_homography,
    relative_pose_from_essential,
)

W, H = 1280, 960
SIZE = (W, H)
K = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 480.0], [0.0, 0.0, 1.0]])
N_INLIERS = 300
SIGMAS = (0.5, 1.0, 2.0)
OUTLIER_RATIOS = (0.1, 0.3, 0.5, 0.7)


def _rot(axis: list[float], deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a /= np.linalg.norm(a)
    th = np.deg2rad(deg)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


R_TRUE = _rot([0.2, 1.0, 0.1], 12.0)
T_TRUE = np.array([-1.0, 0.1, 0.2])


def _project(x: np.ndarray) -> np.ndarray:
    p = x @ K.T
    return p[:, :2] / p[:, 2:]


def _scene(
    out_ratio: float, sigma: float, seed: int, planar: bool = False, n_in: int = N_INLIERS
) -> dict[str, np.ndarray]:
    """Noisy correspondences of a two-camera scene, shuffled with uniform outliers."""
    rng = np.random.default_rng(seed)
    m = 6 * n_in
    if planar:
        xs = np.c_[rng.uniform(-3, 3, m), rng.uniform(-2, 2, m), np.zeros(m)]
        xs = xs @ _rot([1.0, 0.0, 0.0], 30.0).T + np.array([0.0, 0.0, 6.0])
    else:
        xs = np.c_[rng.uniform(-3, 3, m), rng.uniform(-2, 2, m), rng.uniform(4, 9, m)]
    x2c = xs @ R_TRUE.T + T_TRUE
    p1, p2 = _project(xs), _project(x2c)
    ok = (x2c[:, 2] > 0) & np.all((p1 >= 0) & (p1 < SIZE) & (p2 >= 0) & (p2 < SIZE), axis=1)
    c1, c2 = p1[ok][:n_in], p2[ok][:n_in]
    assert c1.shape[0] == n_in
    n_out = int(round(n_in * out_ratio / (1.0 - out_ratio)))
    x1 = np.vstack([c1 + rng.normal(0, sigma, c1.shape), rng.uniform(0, 1, (n_out, 2)) * SIZE])
    x2 = np.vstack([c2 + rng.normal(0, sigma, c2.shape), rng.uniform(0, 1, (n_out, 2)) * SIZE])
    truth = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)]
    perm = rng.permutation(x1.shape[0])
    return {"x1": x1[perm], "x2": x2[perm], "truth": truth[perm], "c1": c1, "c2": c2}


def _precision_recall(result: AcRansacResult, truth: np.ndarray) -> tuple[float, float]:
    tp = np.count_nonzero(result.inliers & truth)
    return tp / max(result.num_inliers, 1), tp / np.count_nonzero(truth)


def _symmetric_epipolar_px(f: np.ndarray, c1: np.ndarray, c2: np.ndarray) -> float:
    """Mean of the two point-to-epipolar-line distances of noiseless correspondences."""
    h1 = np.c_[c1, np.ones(len(c1))]
    h2 = np.c_[c2, np.ones(len(c2))]
    l2 = h1 @ f.T
    l1 = h2 @ f
    num = np.abs(np.sum(h2 * l2, axis=1))
    d2 = num / np.hypot(l2[:, 0], l2[:, 1])
    d1 = num / np.hypot(l1[:, 0], l1[:, 1])
    return float(np.mean(0.5 * (d1 + d2)))


def _f_from_e(e: np.ndarray) -> np.ndarray:
    k_inv = np.linalg.inv(K)
    return k_inv.T @ e @ k_inv


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# Measured over this grid for seeds 1-5 (300 inliers): precision >= 0.959 (F and E, sigma 2,
# 70 % outliers), recall >= 0.920 (E, sigma 2, 70 %); threshold / sigma in [2.53, 6.09]; mean
# symmetric epipolar error of noiseless points <= 0.85 px (F), <= 0.68 px (E); H transfer error
# <= 0.57 px. The tests use seed 1.
MIN_PRECISION = 0.95
MIN_RECALL = 0.9
THRESHOLD_BAND = (1.5, 6.5)  # threshold_px / sigma


def _check_common(result: AcRansacResult | None, scene: dict[str, np.ndarray], sigma: float):
    assert result is not None
    assert result.model.shape == (3, 3)
    assert result.inliers.shape == scene["truth"].shape
    assert result.meaningful
    assert result.log10_nfa < 0.0
    prec, rec = _precision_recall(result, scene["truth"])
    assert prec >= MIN_PRECISION, (prec, rec)
    assert rec >= MIN_RECALL, (prec, rec)
    lo, hi = THRESHOLD_BAND
    assert lo * sigma <= result.threshold_px <= hi * sigma, result.threshold_px
    assert 1 <= result.iterations <= AcRansacConfig().max_iterations


@pytest.mark.parametrize("out_ratio", OUTLIER_RATIOS)
@pytest.mark.parametrize("sigma", SIGMAS)
def test_fundamental(sigma: float, out_ratio: float) -> None:
    scene = _scene(out_ratio, sigma, seed=1)
    result = estimate_fundamental(scene["x1"], scene["x2"], SIZE, SIZE)
    _check_common(result, scene, sigma)
    assert result is not None
    assert abs(np.linalg.det(result.model)) < 1e-8
    assert _symmetric_epipolar_px(result.model, scene["c1"], scene["c2"]) < 1.0


@pytest.mark.parametrize("out_ratio", OUTLIER_RATIOS)
@pytest.mark.parametrize("sigma", SIGMAS)
def test_homography(sigma: float, out_ratio: float) -> None:
    scene = _scene(out_ratio, sigma, seed=1, planar=True)
    result = estimate_homography(scene["x1"], scene["x2"], SIZE, SIZE)
    _check_common(result, scene, sigma)
    assert result is not None
    p = np.c_[scene["c1"], np.ones(len(scene["c1"]))] @ result.model.T
    err = np.linalg.norm(p[:, :2] / p[:, 2:] - scene["c2"], axis=1)
    assert float(np.mean(err)) < 1.0


@pytest.mark.parametrize("out_ratio", OUTLIER_RATIOS)
@pytest.mark.parametrize("sigma", SIGMAS)
def test_essential(sigma: float, out_ratio: float) -> None:
    scene = _scene(out_ratio, sigma, seed=1)
    result = estimate_essential(scene["x1"], scene["x2"], K, K, SIZE, SIZE)
    _check_common(result, scene, sigma)
    assert result is not None
    sv = np.linalg.svd(result.model, compute_uv=False)
    assert sv[2] < 1e-8 and abs(sv[0] - sv[1]) < 1e-8
    assert _symmetric_epipolar_px(_f_from_e(result.model), scene["c1"], scene["c2"]) < 1.0
    inl = result.inliers
    r, t, front = relative_pose_from_essential(
        result.model, scene["x1"][inl], scene["x2"][inl], K, K
    )
    assert r.shape == (3, 3) and t.shape == (3,) and front.shape == (int(inl.sum()),)
    assert abs(np.linalg.det(r) - 1.0) < 1e-9
    cos = (np.trace(r.T @ R_TRUE) - 1.0) / 2.0
    rot_err = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    assert rot_err < 1.0
    assert _angle_deg(t, T_TRUE) < 2.0
    assert np.mean(front) > 0.95


def test_threshold_grows_with_sigma() -> None:
    for kind in ("F", "H", "E"):
        thresholds = []
        for sigma in SIGMAS:
            scene = _scene(0.3, sigma, seed=2, planar=kind == "H")
            if kind == "F":
                res = estimate_fundamental(scene["x1"], scene["x2"], SIZE, SIZE)
            elif kind == "H":
                res = estimate_homography(scene["x1"], scene["x2"], SIZE, SIZE)
            else:
                res = estimate_essential(scene["x1"], scene["x2"], K, K, SIZE, SIZE)
            assert res is not None
            thresholds.append(res.threshold_px)
        assert thresholds[0] < thresholds[1] < thresholds[2], (kind, thresholds)


def test_pose_from_true_essential_noiseless() -> None:
    scene = _scene(0.0, 0.0, seed=3)
    t = T_TRUE
    e = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ R_TRUE
    r, t_hat, front = relative_pose_from_essential(e, scene["c1"], scene["c2"], K, K)
    assert np.allclose(r, R_TRUE, atol=1e-9)
    assert np.allclose(t_hat, T_TRUE / np.linalg.norm(T_TRUE), atol=1e-9)
    assert front.all()


def test_noiseless_is_exact() -> None:
    scene = _scene(0.5, 0.0, seed=4)
    result = estimate_essential(scene["x1"], scene["x2"], K, K, SIZE, SIZE)
    assert result is not None and result.meaningful
    assert _symmetric_epipolar_px(_f_from_e(result.model), scene["c1"], scene["c2"]) < 1e-6
    assert np.array_equal(result.inliers, scene["truth"])
    result_f = estimate_fundamental(scene["x1"], scene["x2"], SIZE, SIZE)
    assert result_f is not None
    assert _symmetric_epipolar_px(result_f.model, scene["c1"], scene["c2"]) < 1e-6


@pytest.mark.parametrize("kind", ["F", "H", "E"])
def test_pure_outliers_not_meaningful(kind: str) -> None:
    rng = np.random.default_rng(5)
    x1 = rng.uniform(0, 1, (400, 2)) * SIZE
    x2 = rng.uniform(0, 1, (400, 2)) * SIZE
    if kind == "F":
        res = estimate_fundamental(x1, x2, SIZE, SIZE)
    elif kind == "H":
        res = estimate_homography(x1, x2, SIZE, SIZE)
    else:
        res = estimate_essential(x1, x2, K, K, SIZE, SIZE)
    assert res is None or not res.meaningful
    if res is not None:
        assert res.iterations == AcRansacConfig().max_iterations


def test_deterministic_and_seed() -> None:
    scene = _scene(0.5, 1.0, seed=6)
    a = estimate_fundamental(scene["x1"], scene["x2"], SIZE, SIZE, AcRansacConfig(seed=3))
    b = estimate_fundamental(scene["x1"], scene["x2"], SIZE, SIZE, AcRansacConfig(seed=3))
    assert a is not None and b is not None
    assert np.array_equal(a.model, b.model) and np.array_equal(a.inliers, b.inliers)
    assert a.threshold_px == b.threshold_px and a.iterations == b.iterations


def test_early_exit_and_threshold_cap() -> None:
    scene = _scene(0.3, 2.0, seed=7)
    res = estimate_fundamental(scene["x1"], scene["x2"], SIZE, SIZE)
    assert res is not None and res.iterations < AcRansacConfig().max_iterations
    capped = estimate_fundamental(
        scene["x1"], scene["x2"], SIZE, SIZE, AcRansacConfig(max_threshold_px=2.0)
    )
    assert capped is not None and capped.threshold_px <= 2.0
    assert capped.num_inliers < res.num_inliers


def test_min_inliers_and_too_few_points() -> None:
    scene = _scene(0.0, 0.5, seed=8, n_in=12)
    res = estimate_homography(scene["x1"], scene["x2"], SIZE, SIZE, AcRansacConfig())
    assert res is not None and res.log10_nfa < 0 and not res.meaningful  # 12 < 15 inliers
    assert estimate_fundamental(scene["x1"][:7], scene["x2"][:7], SIZE, SIZE) is None
    assert estimate_homography(scene["x1"][:4], scene["x2"][:4], SIZE, SIZE) is None
    assert estimate_essential(scene["x1"][:5], scene["x2"][:5], K, K, SIZE, SIZE) is None


def test_shape_errors() -> None:
    good = np.zeros((20, 2))
    with pytest.raises(ConfigError, match=r"\(20, 3\)"):
        estimate_fundamental(np.zeros((20, 3)), good, SIZE, SIZE)
    with pytest.raises(ConfigError, match=r"\(19, 2\)"):
        estimate_homography(good, np.zeros((19, 2)), SIZE, SIZE)
    with pytest.raises(ConfigError, match=r"\(2, 3\)"):
        estimate_essential(good, good, np.eye(3)[:2], K, SIZE, SIZE)
    with pytest.raises(ConfigError, match=r"\(20,\)"):
        estimate_fundamental(np.zeros(20), good, SIZE, SIZE)
    with pytest.raises(ConfigError):
        estimate_fundamental(good, good, (0, 10), SIZE)
    with pytest.raises(ConfigError, match=r"\(4, 4\)"):
        relative_pose_from_essential(np.eye(4), good, good, K, K)
    with pytest.raises(ConfigError):
        AcRansacConfig(max_iterations=0)
    with pytest.raises(ConfigError):
        AcRansacConfig(reserve_fraction=1.0)


def _wall_and_subject(seed: int, n_wall: int = 800, n_subject: int = 80, sigma: float = 0.3, out_ratio: float = 0.2) -> dict[str, np.ndarray]:
    """A barn-like scene: a textured wall far behind (most matches) and a small subject in front of it.

    Camera 2 turns 25 deg about the subject, as phones on an arc do; the wall's matches all obey one
    homography, the subject's do not.
    """
    rng = np.random.default_rng(seed)
    r2 = _rot([0.0, 1.0, 0.0], -25.0)
    c2 = np.array([-2.2, 0.0, 0.5])  # on a circle of radius ~5 around the subject at z = 5
    t2 = -r2 @ c2
    wall = np.c_[rng.uniform(-6, 6, 4 * n_wall), rng.uniform(-3, 3, 4 * n_wall), np.full(4 * n_wall, 14.0)]
    subject = rng.normal(0.0, 0.35, (4 * n_subject, 3)) + np.array([0.0, 0.0, 5.0])
    pts, labels = [], []
    for xs, n, lab in ((wall, n_wall, 0), (subject, n_subject, 1)):
        p1, p2 = _project(xs), _project(xs @ r2.T + t2)
        ok = np.all((p1 >= 0) & (p1 < SIZE) & (p2 >= 0) & (p2 < SIZE), axis=1) & ((xs @ r2.T + t2)[:, 2] > 0)
        idx = np.nonzero(ok)[0][:n]
        pts.append((p1[idx], p2[idx]))
        labels.append(np.full(len(idx), lab))
    x1 = np.concatenate([p[0] for p in pts]) + rng.normal(0, sigma, (sum(len(p[0]) for p in pts), 2))
    x2 = np.concatenate([p[1] for p in pts]) + rng.normal(0, sigma, x1.shape)
    lab = np.concatenate(labels)
    n_out = int(out_ratio / (1 - out_ratio) * len(x1))
    x1 = np.vstack([x1, rng.uniform(0, 1, (n_out, 2)) * SIZE])
    x2 = np.vstack([x2, rng.uniform(0, 1, (n_out, 2)) * SIZE])
    lab = np.concatenate([lab, np.full(n_out, -1)])
    tx = np.array([[0, -t2[2], t2[1]], [t2[2], 0, -t2[0]], [-t2[1], t2[0], 0]])
    f_true = np.linalg.inv(K).T @ tx @ r2 @ np.linalg.inv(K)
    return {"x1": x1, "x2": x2, "label": lab, "F": f_true}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_plane_and_parallax_keeps_the_subject_in_front_of_a_wall(seed: int) -> None:
    """A dominant plane (the wall) must not cost the subject's matches (DEGENSAC's plane-and-parallax step).

    Measured (seeds 0-5): with the step 96-100% of the subject's matches are inliers, without it 0-1%
    (the F of the wall alone is free where the wall cannot fix it).
    """
    sc = _wall_and_subject(seed)
    subject = sc["label"] == 1
    without = estimate_fundamental(sc["x1"], sc["x2"], SIZE, SIZE, AcRansacConfig(seed=seed, plane_parallax=False))
    assert without is not None and without.inliers[subject].mean() < 0.2  # the degeneracy the step is for
    with_pp = estimate_fundamental(sc["x1"], sc["x2"], SIZE, SIZE, AcRansacConfig(seed=seed))
    assert with_pp is not None and with_pp.meaningful
    assert with_pp.inliers[subject].mean() > 0.9
    err = np.sqrt(np.einsum("ij,ij->i", np.c_[sc["x2"], np.ones(len(sc["x2"]))], np.c_[sc["x1"], np.ones(len(sc["x1"]))] @ with_pp.model.T) ** 2
                  / np.sum((np.c_[sc["x1"], np.ones(len(sc["x1"]))] @ with_pp.model.T)[:, :2] ** 2, axis=1))
    # The epipolar lines of the estimated F pass through the true subject matches (noise 0.3 px).
    assert np.median(err[subject]) < 0.5
    assert with_pp.inliers[sc["label"] == -1].mean() < 0.05
