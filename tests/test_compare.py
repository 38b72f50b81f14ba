"""`sfm_face.evaluate.compare`: exact figures on a plane with a known offset and noise, I/O, errors, CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm
from typer.testing import CliRunner

from sfm_face.errors import InputError
from sfm_face.evaluate import compare as cmp
from sfm_face.stereo import write_cloud

D, SIGMA = 0.01, 0.005


def grid_mesh(n: int = 60) -> cmp.Geometry:
    """The plane z = 0 over [0, 1]^2 as an (n x n)-vertex triangle mesh."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])]).astype(np.int32)
    return cmp.Geometry(points=verts, triangles=tris)


def shifted_noisy_plane(n: int = 20000, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0.05, 0.95, (n, 2))
    return np.column_stack([uv, D + rng.normal(0, SIGMA, n)])


def folded_normal_mean(mu: float, s: float) -> float:
    return s * math.sqrt(2 / math.pi) * math.exp(-(mu**2) / (2 * s * s)) + mu * (1 - 2 * norm.cdf(-mu / s))


def test_distance_figures_exact_on_shifted_plane() -> None:
    ref = grid_mesh()
    pts = shifted_noisy_plane()
    fig = cmp.distance_figures(pts, ref)
    assert fig.rmse == pytest.approx(math.hypot(D, SIGMA), rel=0.02)
    assert fig.mae == pytest.approx(folded_normal_mean(D, SIGMA), rel=0.02)
    assert fig.scores.threshold == pytest.approx(0.006 * math.sqrt(2))
    # accuracy = 90% quantile of |D + n|
    assert fig.scores.accuracy == pytest.approx(D + norm.ppf(0.9) * SIGMA, rel=0.05)


def test_grid_rmse_nearest_is_sqrt_d2_sigma2() -> None:
    ref = grid_mesh(80).points
    pts = shifted_noisy_plane()
    g = cmp.grid_comparison(pts, ref, cmp.CompareConfig(interpolation=cmp.Interpolation.NEAREST))
    assert g.rmse == pytest.approx(math.hypot(D, SIGMA), rel=0.04)
    assert abs(g.bias) == pytest.approx(D, rel=0.05)
    assert g.cells > 0.4 * 200 * 200  # PCA axes of a square are its diagonals: about half the box is inside


def test_interpolation_check_prefers_smooth_methods_on_smooth_surface() -> None:
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 1, (3000, 2))
    h = 0.1 * np.sin(3 * uv[:, 0]) * np.cos(2 * uv[:, 1])
    mae = cmp.interpolation_check(uv, h)
    assert mae["linear"] < 0.3 * mae["nearest"] and mae["cubic"] < mae["linear"]


def test_icp_recovers_small_shift() -> None:
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 1, (4000, 2))
    ref = np.column_stack([uv, 0.15 * np.sin(4 * uv[:, 0]) * np.cos(3 * uv[:, 1])])
    moved = ref + np.array([0.01, -0.008, 0.005])
    rep = cmp.compare_points(moved, ref, cmp.CompareConfig(align=cmp.AlignMode.ICP, interpolation=cmp.Interpolation.LINEAR))
    assert rep.distances.scores.accuracy < 0.002
    assert rep.distances.scores.completeness > 0.95


def test_align_by_cameras_umeyama() -> None:
    from scipy.spatial.transform import Rotation

    from sfm_face.geometry.camera import Camera

    rng = np.random.default_rng(3)
    Rg = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    s, tg = 2.0, np.array([0.3, 0.1, -0.2])
    ref_cams, est_cams, = {}, {}
    for i in range(5):
        R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        c_est = rng.normal(0, 1, 3)
        est_cams[f"{i}.png"] = Camera(K=np.eye(3), R=R, t=-R @ c_est, width=0, height=0)  # only the poses count
        c_ref = s * Rg @ c_est + tg
        ref_cams[f"{i}.png"] = Camera(K=np.eye(3), R=R @ Rg.T, t=-(R @ Rg.T) @ c_ref, width=0, height=0)
    pts = rng.uniform(0, 1, (2000, 3))
    ref = s * pts @ Rg.T + tg
    # The grid protocol is not what this test is about (a cube is no height field): nearest on a 20 x 20 grid, not the
    # default 200 x 200 with the interpolation check (14 of this test's 15 s, all in griddata).
    cfg = cmp.CompareConfig(align=cmp.AlignMode.CAMERAS, interpolation=cmp.Interpolation.NEAREST, grid_size=20)
    rep = cmp.compare_points(pts, ref, cfg, cloud_cameras=est_cams, reference_cameras=ref_cams)
    assert rep.distances.rmse < 1e-9


def test_reads_ply_and_pcd_and_writes_report(tmp_path: Path) -> None:
    ref = grid_mesh(80).points
    pts = shifted_noisy_plane(5000)
    write_cloud(ref, None, tmp_path / "ref.pcd")
    write_cloud(pts, np.full_like(pts, 0.5), tmp_path / "cloud.ply")
    assert np.allclose(cmp.read_geometry(tmp_path / "ref.pcd").points, ref)
    g = cmp.read_geometry(tmp_path / "cloud.ply")
    assert g.colors is not None and np.allclose(g.points, pts)
    # a 50 x 50 grid: the files and the interpolation check (on the points, not the grid) are what this test reads; a
    # 200 x 200 grid (the default) is test_grid_rmse_nearest_is_sqrt_d2_sigma2's
    rep = cmp.run(tmp_path / "cloud.ply", tmp_path / "ref.pcd", cmp.CompareConfig(grid_size=50), output=tmp_path / "out")
    assert (tmp_path / "out" / "compare.json").is_file() and (tmp_path / "out" / "profile.png").stat().st_size > 1000
    assert rep.grid.method_cloud in ("linear", "cubic")  # noisy cloud: smoothing methods beat nearest


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("missing.ply", None, "no such"),
        ("empty.ply", b"", "no points"),
        ("garbage.pcd", b"this is not a point cloud\n", "no points"),
        ("cloud.txt", b"1 2 3\n", "unknown format"),
    ],
)
def test_bad_files_give_input_errors(tmp_path: Path, name: str, content: bytes | None, message: str) -> None:
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        cmp.read_geometry(path)


def test_cli_compare(tmp_path: Path) -> None:
    from sfm_face.cli import app

    ref = grid_mesh(50).points
    write_cloud(ref, None, tmp_path / "ref.ply")
    write_cloud(shifted_noisy_plane(3000), None, tmp_path / "cloud.pcd")
    runner = CliRunner()
    ok = runner.invoke(app, ["compare", str(tmp_path / "cloud.pcd"), str(tmp_path / "ref.ply"), "-o", str(tmp_path / "o")])
    assert ok.exit_code == 0, ok.output
    assert "grid RMSE" in ok.output
    bad = runner.invoke(app, ["compare", str(tmp_path / "nope.ply"), str(tmp_path / "ref.ply")])
    assert bad.exit_code == 2
    assert "no such cloud/mesh file" in bad.output
