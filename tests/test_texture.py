"""Texture stage: PSNR of the re-rendered GT mesh, exposure balance, atlas, bad input, end-to-end on the demo."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import sfm_face  # noqa: F401 - before pycolmap (zlib / PNG writer clash)
from sfm_face.errors import ConfigError, InputError, ReconstructionError
from sfm_face.surface import read_mesh_ply
from sfm_face.texture import (
    BlendMode,
    TextureConfig,
    load_views,
    psnr,
    render_textured,
    texture_mesh,
)
from sfm_face.texture.atlas import make_atlas
from sfm_face.texture.bake import exposure_gains


@pytest.fixture(scope="module")
def gt_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small 3-phone still capture of the procedural head with exact cameras (COLMAP text in gt/)."""
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.render import RenderConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import StillsConfig, render_stills

    out = tmp_path_factory.mktemp("texcap")
    mesh = make_sample_head(out / "subject")
    cfg = StillsConfig(rig=PhoneRigConfig(num_phones=3, width=480, height=270, arc_deg=90.0, height_jitter=0.05),
                       render=RenderConfig(backdrop_texture_px=256), num_surface_samples=1000)
    return render_stills(mesh, out, cfg)


def _views_and_mesh(cap: Path) -> tuple[list, object]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(cap / "gt"))
    return load_views(cap / "images", rec), read_mesh_ply(cap / "gt" / "mesh_world.ply")


@pytest.mark.parametrize("mode", [BlendMode.BLEND, BlendMode.BEST])
def test_gt_mesh_rerender_psnr(gt_capture: Path, mode: BlendMode) -> None:
    views, mesh = _views_and_mesh(gt_capture)
    model = texture_mesh(mesh.vertices, mesh.triangles, views, TextureConfig(mode=mode, texture_size=1024))
    assert model.figures["faces_seen"] > 0.4 * len(mesh.triangles)
    for v in views:
        img, hit = render_textured(model.vertices, model.triangles, model.corner_uvs, model.texture, v)
        assert hit.sum() > 5000
        assert psnr(img, v.rgb, hit) >= 25.0, v.name
    # gains of a capture with one exposure are ~1
    assert all(abs(g - 1.0) < 0.02 for gs in model.figures["gains"].values() for g in gs)


def test_exposure_balance_recovers_gain(gt_capture: Path) -> None:
    views, mesh = _views_and_mesh(gt_capture)
    views[1] = replace(views[1], rgb=np.clip(views[1].rgb * 0.7, 0, 1).astype(np.float32))
    model = texture_mesh(mesh.vertices, mesh.triangles, views, TextureConfig(texture_size=1024))
    g = np.array(list(model.figures["gains"].values()))
    ratio = g[1] / g[[0, 2]].mean(0)
    assert np.all(np.abs(ratio - 1 / 0.7) < 0.08), ratio
    # balanced: the texture matches the two untouched views up to one global gain, no seam of the dark one
    for k in (0, 2):
        v = views[k]
        img, hit = render_textured(model.vertices, model.triangles, model.corner_uvs, model.texture, v)
        scale = np.median(v.rgb[hit] / np.maximum(img[hit], 1e-3))
        assert psnr(img * scale, v.rgb, hit) > 25.0


def test_unseen_faces_get_neutral_fill(gt_capture: Path) -> None:
    views, mesh = _views_and_mesh(gt_capture)
    model = texture_mesh(mesh.vertices, mesh.triangles, views[:1], TextureConfig(texture_size=1024, fill_rgb=(0.5, 0.5, 0.5)))
    seen = model.figures["faces_seen"]
    assert 0 < seen < len(mesh.triangles)
    # the back of the head, never seen by phone 1, is exactly the fill colour
    back = np.flatnonzero(mesh.vertices[mesh.triangles].mean(1)[:, 2] < mesh.vertices[:, 2].min() * 0.8)
    from sfm_face.synthetic.mesh import sample_texture

    uv = model.corner_uvs[back].mean(1)
    assert np.allclose(sample_texture(model.texture, uv), 0.5, atol=1e-3)


def test_mesh_nobody_sees(gt_capture: Path) -> None:
    views, mesh = _views_and_mesh(gt_capture)
    far = mesh.vertices + views[0].R[2] * -100.0  # behind every phone
    with pytest.raises(ReconstructionError, match="no camera sees"):
        texture_mesh(far, mesh.triangles, views, TextureConfig(texture_size=512))


def test_atlas_layout_and_limits() -> None:
    a = make_atlas(10, 64)
    assert a.cell == 16 and a.per_row == 4
    assert a.corner_uvs.shape == (10, 3, 2) and np.all((a.corner_uvs > 0) & (a.corner_uvs < 1))
    assert np.allclose(a.template_bary.sum(1), 1.0) and a.template_bary.min() >= 0
    with pytest.raises(ConfigError, match="target-faces"):
        make_atlas(1_000_000, 512)
    with pytest.raises(ConfigError, match="texture size"):
        make_atlas(10, 4)


def test_exposure_gains_exact() -> None:
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.2, 0.8, (500, 1, 3))
    true = np.array([[1.0, 1.0, 1.0], [1.2, 1.1, 0.9], [0.8, 0.8, 0.8]])
    colours = albedo * true[None]
    g = exposure_gains(colours, np.ones((500, 3), bool), max_gain=2.0)
    # g_c * true_c is one constant (the gauge fixes the product of the gains)
    prod = g * true
    assert np.allclose(prod / prod[0], 1.0, atol=1e-6)


def test_texture_stage_errors_keep_outputs(tmp_path: Path) -> None:
    from sfm_face.texture import run
    from sfm_face.workspace import Workspace

    with pytest.raises(InputError, match="no such workspace"):
        run(Workspace(tmp_path / "nope"), TextureConfig())
    ws = Workspace(tmp_path / "ws").create()
    with pytest.raises(InputError, match="no mesh"):
        run(ws, TextureConfig())


def test_end_to_end_demo(tmp_path: Path) -> None:
    """Demo capture -> sparse -> mesh (sparse cloud unless dense exists) -> texture, then the CLI resumes both."""
    from typer.testing import CliRunner

    from sfm_face import demo, sparse
    from sfm_face import surface as surface_stage
    from sfm_face import texture as texture_stage
    from sfm_face.cli import app
    from sfm_face.workspace import Workspace

    ws = Workspace(tmp_path / "demo").create()
    cfg = demo.DemoConfig()
    cap = demo.capture(ws, cfg)
    sparse.run(cap / "images", ws, cfg.pipeline.sparse)
    mesh_file = surface_stage.run(ws, surface_stage.MeshConfig(octree_depth=8))
    assert mesh_file.name == "poisson_d8.ply"
    obj = texture_stage.run(ws, TextureConfig(texture_size=1024))
    for ext in ("obj", "mtl", "png", "ply"):
        assert (obj.parent / f"model.{ext}").stat().st_size > 0
    fig = ws.read_report()["stages"]["texture"]
    assert fig["faces_seen"] > 0.5 * fig["faces"]
    before = obj.read_bytes()
    runner = CliRunner()
    res = runner.invoke(app, ["mesh", str(ws.root), "--octree-depth", "8"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["texture", str(ws.root), "--texture-size", "1024"])
    assert res.exit_code == 0, res.output
    assert obj.read_bytes() == before  # resumed, not redone
    res = runner.invoke(app, ["texture", str(ws.root), "--texture-size", "4", "--overwrite"])
    assert res.exit_code == 3 and "texture size" in res.output
    assert obj.read_bytes() == before  # a failed run leaves the previous model
    res = runner.invoke(app, ["mesh", str(ws.root), "--octree-depth", "0"])
    assert res.exit_code == 3
