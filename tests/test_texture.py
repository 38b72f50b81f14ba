"""Texture stage: PSNR of the re-rendered GT mesh, exposure balance, atlas sizing and simplification, bad input,
end-to-end on the demo."""

from __future__ import annotations

import logging
import shutil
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
from sfm_face.texture.atlas import atlas_capacity, make_atlas, plan_atlas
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


@pytest.mark.parametrize("mode", [BlendMode.CHART, BlendMode.BLEND, BlendMode.BEST])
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
    cfg = TextureConfig(texture_size=1024, fill_rgb=(0.5, 0.5, 0.5), fill_unseen=False)
    model = texture_mesh(mesh.vertices, mesh.triangles, views[:1], cfg)
    seen = model.figures["faces_seen"]
    assert 0 < seen < len(mesh.triangles) and model.figures["faces_filled"] == 0
    # the back of the head, never seen by phone 1, is exactly the fill colour
    back = np.flatnonzero(mesh.vertices[mesh.triangles].mean(1)[:, 2] < mesh.vertices[:, 2].min() * 0.8)
    from sfm_face.synthetic.mesh import sample_texture

    uv = model.corner_uvs[back].mean(1)
    assert np.allclose(sample_texture(model.texture, uv), 0.5, atol=1e-3)


def test_unseen_faces_take_the_colour_around_them(gt_capture: Path) -> None:
    """By default no face stays grey: the seen surface's colour spreads over the faces no phone sees, and the seen
    faces keep exactly the colours they had."""
    from sfm_face.synthetic.mesh import sample_texture

    views, mesh = _views_and_mesh(gt_capture)
    grey = texture_mesh(mesh.vertices, mesh.triangles, views[:1], TextureConfig(texture_size=1024, fill_unseen=False))
    model = texture_mesh(mesh.vertices, mesh.triangles, views[:1], TextureConfig(texture_size=1024))
    unseen = len(mesh.triangles) - model.figures["faces_seen"]
    assert unseen > 0 and model.figures["faces_filled"] == unseen and model.figures["fill_rings"] > 0
    centre = lambda m: sample_texture(m.texture, m.corner_uvs.mean(1))  # noqa: E731 - (F, 3) colour at each face's centre
    c_grey, c_fill = centre(grey), centre(model)
    seen = ~np.all(np.isclose(c_grey, 0.5, atol=1e-3), axis=1)
    np.testing.assert_allclose(c_fill[seen], c_grey[seen], atol=1e-6)
    back = np.flatnonzero(mesh.vertices[mesh.triangles].mean(1)[:, 2] < mesh.vertices[:, 2].min() * 0.8)
    assert not np.all(np.isclose(c_fill[back], 0.5, atol=1e-3), axis=1).all()
    lo, hi = c_grey[seen].min(0) - 1e-6, c_grey[seen].max(0) + 1e-6  # a mean of seen colours stays in their range
    assert ((c_fill[back] >= lo) & (c_fill[back] <= hi)).all()


def test_masks_that_miss_a_part_the_mesh_kept_leave_it_coloured(gt_capture: Path, tmp_path: Path) -> None:
    """The subject stage's own masks can miss a part the dense and mesh stages kept (Spot's horns, coloured like the
    wall). With such masks (``subject.json`` ``masks_source`` auto) the texture stage or's each mask with the wide parts
    of the mesh's footprint beyond it, so the part takes the photos' colour, not its neighbours' (Spot seed 0: 28.2 ->
    31.0 dB); masks the user gave are taken as they are. Here the masks miss the top quarter of the head in every view."""
    import cv2
    import pycolmap

    from sfm_face.evaluate.masks import gt_silhouettes
    from sfm_face.texture.stage import workspace_views
    from sfm_face.workspace import Workspace

    ws = Workspace(tmp_path / "ws").create()
    shutil.copytree(gt_capture / "images", ws.images_dir)
    ws.masks_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction(str(gt_capture / "gt"))
    mesh = read_mesh_ply(gt_capture / "gt" / "mesh_world.ply")
    sil = gt_silhouettes(gt_capture / "gt")
    missed, given_masks = {}, {}
    for name, s in sil.items():
        rows = np.flatnonzero(s.any(1))
        m = s.copy()
        m[: rows[0] + (rows[-1] - rows[0]) // 4] = False
        cv2.imwrite(str(ws.masks_dir / f"{name}.png"), m.astype(np.uint8) * 255)
        missed[name], given_masks[name] = s & ~m, m

    def missed_psnr(views: list) -> float:
        model = texture_mesh(mesh.vertices, mesh.triangles, views, TextureConfig(texture_size=1024))
        out = []
        for v in views:
            img, hit = render_textured(model.vertices, model.triangles, model.corner_uvs, model.texture, v)
            out.append(psnr(img, v.rgb, hit & missed[v.name]))
        return min(out)

    ws.write_json(ws.subject_path, {"masks_source": "given"})
    given = workspace_views(ws, rec, mesh.vertices, TextureConfig())
    assert all(np.array_equal(v.mask, given_masks[v.name]) for v in given)
    ws.write_json(ws.subject_path, {"masks_source": "auto"})
    auto = workspace_views(ws, rec, mesh.vertices, TextureConfig())
    grown = {n: cv2.dilate(s.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0 for n, s in sil.items()}
    for v in auto:
        assert v.mask[missed[v.name]].mean() > 0.97, v.mask[missed[v.name]].mean()  # the part the mask missed is back
        assert not (v.mask & ~grown[v.name]).any()  # and nothing beyond the subject's outline
    a, g = missed_psnr(auto), missed_psnr(given)
    assert a > 24.0 and a > g + 10.0, (a, g)  # measured: 25.7 and 9.7 dB (the missed part took its neighbours' colour)


def test_bicubic_photo_reads_are_closer_between_pixels_and_do_not_overshoot() -> None:
    """`sample_image(cubic=True)` (the blend's photo reads, `photo_sampling` cubic): on a smooth image (sines of 7 and 9
    px periods) read between pixel centres it is closer to the continuous function than bilinear; across a step edge
    (a silhouette against the backdrop) it stays within the 2x2 pixels around the point, where OpenCV's cubic alone
    rings past them."""
    import cv2

    from sfm_face.texture.views import sample_image

    h, w = 64, 64
    yy, xx = np.mgrid[0:h, 0:w] + 0.5  # pixel centres in COLMAP coordinates
    f = lambda x, y: 0.5 + 0.2 * np.sin(2 * np.pi * x / 9) + 0.2 * np.cos(2 * np.pi * y / 7)  # noqa: E731
    img = f(xx, yy).astype(np.float32)[..., None]
    uv = np.random.default_rng(0).uniform(8, 56, (2000, 2))
    truth = f(uv[:, 0], uv[:, 1])
    e_lin = np.abs(sample_image(img, uv)[:, 0] - truth).mean()
    e_cub = np.abs(sample_image(img, uv, cubic=True)[:, 0] - truth).mean()
    assert e_cub < 0.6 * e_lin, (e_cub, e_lin)  # measured: 0.0044 against 0.0099
    step = np.zeros((h, w, 1), np.float32)
    step[:, 32:] = 1.0
    near = np.stack([np.random.default_rng(1).uniform(29.5, 34.5, 500), np.full(500, 20.3)], 1)
    s = sample_image(step, near, cubic=True)
    assert s.min() >= 0.0 and s.max() <= 1.0
    raw = cv2.remap(step[..., 0], (near[:, :1] - 0.5).astype(np.float32), (near[:, 1:] - 0.5).astype(np.float32), cv2.INTER_CUBIC)
    assert raw.min() < -0.01 and raw.max() > 1.01  # what the clamp takes out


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
    for bad in ({"seam_cost": -1.0}, {"chart_padding": 100}, {"label_iterations": 2.5}, {"min_texel_scale": 0.0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            TextureConfig(**bad)  # type: ignore[arg-type]


def test_atlas_plan_grows_then_simplifies() -> None:
    # the meshes: 2048 px holds (2048 // 3)^2 = 465,124 faces, 4096 px 1,863,225
    assert atlas_capacity(2048, 3) == 465_124 and atlas_capacity(4096, 3) == 1_863_225
    for faces in (537_893, 639_186):
        plan = plan_atlas(faces, 2048, max_size=4096)
        assert (plan.size, plan.faces, plan.simplify) == (4096, faces, False)
    assert plan_atlas(465_124, 2048, max_size=4096).size == 2048  # fits: textured exactly as before
    assert plan_atlas(465_125, 2048, max_size=4096).size == 4096
    plan = plan_atlas(2_000_000, 2048, max_size=4096)
    assert (plan.size, plan.capacity, plan.faces, plan.simplify) == (4096, 1_863_225, 1_863_225, True)
    plan = plan_atlas(2_000_000, 2048, max_size=1024)  # a ceiling below the size: no growth
    assert (plan.size, plan.faces) == (2048, 465_124)
    assert plan_atlas(20_000, 100, max_size=4096).size == 800  # doublings of a size that is no power of two
    with pytest.raises(ConfigError, match="texture size 32"):
        plan_atlas(10, 32, max_size=4096)
    with pytest.raises(ConfigError, match="max_texture_size 20000"):
        plan_atlas(10, 2048, max_size=20000)
    with pytest.raises(ConfigError, match="min_cell_texels 1"):
        plan_atlas(10, 2048, max_size=4096, min_cell=1)


def _sphere_colour(p: np.ndarray) -> np.ndarray:
    """(N, 3) smooth RGB field on the unit sphere (a few radians per unit: varies across every face)."""
    x, y, z = p.T
    return np.stack([0.5 + 0.3 * np.sin(3.0 * x + 2.0 * y), 0.5 + 0.3 * np.cos(2.0 * y - 3.0 * z),
                     0.5 + 0.25 * np.sin(2.5 * z + x)], 1)


@pytest.fixture(scope="module")
def sphere_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four 160x120 pinhole views of the unit sphere coloured by ``_sphere_colour``, rendered exactly
    (ray-sphere intersection), laid out as a workspace: ``images/phoneK.png`` and a COLMAP text model in
    ``sparse/0``."""
    import cv2

    from sfm_face.geometry.camera import Camera
    from sfm_face.synthetic.camera import look_at, write_colmap_model

    out = tmp_path_factory.mktemp("spherecap")
    (out / "images").mkdir()
    w, h, f = 160, 120, 150.0
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u.ravel() - w / 2) / f, (v.ravel() - h / 2) / f, np.ones(u.size)], 1)
    cams, names = [], []
    for k, az in enumerate(np.radians([-60.0, -20.0, 20.0, 60.0])):
        centre = 3.0 * np.array([np.sin(az), 0.3, np.cos(az)]) / np.linalg.norm([np.sin(az), 0.3, np.cos(az)])
        cam_from_world = look_at(centre, np.zeros(3))
        d = d_cam @ cam_from_world[:3, :3]  # world_from_cam rotation applied to row vectors
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        b = d @ centre
        disc = b * b - (centre @ centre - 1.0)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        rgb = np.where((disc > 0)[:, None], _sphere_colour(centre + t[:, None] * d), 0.0).reshape(h, w, 3)
        names.append(f"phone{k + 1}.png")
        cv2.imwrite(str(out / "images" / names[-1]), (rgb[:, :, ::-1] * 255.0 + 0.5).astype(np.uint8))
        K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
        cams.append(Camera(K=K, R=cam_from_world[:3, :3], t=cam_from_world[:3, 3], width=w, height=h, name=names[-1]))
    write_colmap_model(cams, names, out / "sparse" / "0")
    return out


def _fine_sphere() -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of 20,480 faces (5 midpoint subdivisions), vertices on the unit sphere."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(5)
    v = np.asarray(m.vertices, np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(m.triangles, np.int64)


def _sphere_views(cap: Path) -> list:
    import pycolmap

    return load_views(cap / "images", pycolmap.Reconstruction(str(cap / "sparse" / "0")))


def _min_psnr(model: object, views: list) -> float:
    out = []
    for v in views:
        img, hit = render_textured(model.vertices, model.triangles, model.corner_uvs, model.texture, v)  # type: ignore[attr-defined]
        assert hit.sum() > 5000
        out.append(psnr(img, v.rgb, hit))
    return min(out)


def test_coverage_is_the_share_of_the_silhouette_the_mesh_shows_from_the_front(sphere_capture: Path) -> None:
    """A cap of 30 deg cut from the sphere where the second view looks: that view sees the inside of the far side
    through it (and the views beside it, obliquely); its coverage is 1 - the hole's share of the silhouette disc, (tan(cap) / tan(silhouette))^2 on the
    axis (0.439 at distance 3), and it gets the warning; the whole sphere covers every silhouette."""
    from sfm_face.texture.stage import rerender_psnr, subject_window

    views = []
    for v in _sphere_views(sphere_capture):  # masks: the exact silhouettes of the unit sphere
        d = v.pixel_rays_in_cam() @ v.R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        b = d @ v.centre
        views.append(replace(v, mask=(b * b - (v.centre @ v.centre - 1.0) > 0).reshape(v.height, v.width)))
    vertices, triangles = _fine_sphere()
    uvs, grey = np.full((len(triangles), 3, 2), 0.5), np.full((4, 4, 3), 0.5, np.float32)
    whole, maps = rerender_psnr(vertices, triangles, uvs, grey, views, 4, min_coverage=0.8)
    assert set(whole["coverage"]) == {v.name for v in views} and whole["coverage_min"] > 0.99
    assert "coverage_warnings" not in whole
    axis = views[1].centre / np.linalg.norm(views[1].centre)
    dist = float(np.linalg.norm(views[1].centre))
    cap = np.radians(30.0)
    holed = triangles[vertices[triangles].mean(1) @ axis < np.cos(cap)]
    fig, maps = rerender_psnr(vertices, holed, uvs[: len(holed)], grey, views, 4, min_coverage=0.8)
    share = (np.sin(cap) / (dist - np.cos(cap))) ** 2 * (dist**2 - 1.0)
    assert abs(fig["coverage"][views[1].name] - (1.0 - share)) < 0.01  # measured 0.5598 against 0.5608
    # 40 deg away the hole is seen obliquely (0.753, 0.755); 80 deg away, at the far view's rim (0.975)
    assert [w.split(":")[0] for w in fig["coverage_warnings"]] == [v.name for v in views[:3]]
    assert 0.95 < fig["coverage"][views[3].name] < 1.0
    # the map: inside the subject, the pixels it tints (the photo under 70% yellow or red) are the uncovered ones
    rows, cols = subject_window(views[1].mask[::2, ::2])
    subject, img = views[1].mask[::2, ::2][rows, cols], maps[views[1].name]
    photo = np.round(np.clip(views[1].rgb[::2, ::2][rows, cols] * 255.0, 0, 255)).astype(np.uint8)
    assert img.shape == photo.shape and img.dtype == np.uint8
    tinted = np.any(img != photo, axis=-1) & subject
    assert abs(tinted.sum() / subject.sum() - (1.0 - fig["coverage"][views[1].name])) < 0.005
    assert np.all(img[tinted][:, 0] >= 0.7 * 230)  # red or yellow


def test_atlas_grows_when_that_suffices(sphere_capture: Path) -> None:
    views = _sphere_views(sphere_capture)
    vertices, triangles = _fine_sphere()
    # the charts get fewer texels than photo pixels up to 256 px (0.94 at 256), 2.14 at 512: three doublings; the
    # 20,480 faces fit 4096 px as cells (1,863,225), so no simplification
    model = texture_mesh(vertices, triangles, views, TextureConfig(texture_size=64))
    fig = model.figures
    assert (fig["texture_size"], fig["texture_size_requested"], fig["simplified"]) == (512, 64, False)
    assert fig["texels_per_pixel"] >= 1.0
    assert fig["faces"] == fig["faces_in"] == 20_480 and model.texture.shape == (512, 512, 3)
    assert model.triangles is triangles and fig["cell_texels"] == 3
    assert _min_psnr(model, views) > 38.0  # measured 41.2-49.2 dB per view (the per-face atlas: 36.6-41.4)


def test_too_many_faces_are_simplified_to_fit(sphere_capture: Path, caplog: pytest.LogCaptureFixture) -> None:
    views = _sphere_views(sphere_capture)
    vertices, triangles = _fine_sphere()
    before = vertices.copy(), triangles.copy()
    cfg = TextureConfig(texture_size=128, max_texture_size=128)  # holds (128 // 3)^2 = 1,764 faces
    with caplog.at_level(logging.WARNING, logger="sfm_face.texture.stage"):
        model = texture_mesh(vertices, triangles, views, cfg)
    fig = model.figures
    assert fig["simplified"] and fig["faces_in"] == 20_480 and fig["faces"] == len(model.triangles)
    assert 0.9 * 1764 <= fig["faces"] <= fig["atlas_capacity_faces"] == 1764
    assert fig["texture_size"] == 128 and model.texture.shape == (128, 128, 3) and model.corner_uvs.shape == (fig["faces"], 3, 2)
    assert "simplified copy" in caplog.text
    assert np.array_equal(vertices, before[0]) and np.array_equal(triangles, before[1])  # the input is left alone
    # the coarse sphere still reproduces the views (a neutral grey texture gives 13.5-14.2 dB)
    assert _min_psnr(model, views) > 28.0  # measured 31.9-36.6 dB per view (the per-face atlas: 31.5-35.4)
    with pytest.raises(ConfigError, match="simplify_to_fit is off"):
        texture_mesh(vertices, triangles, views, replace(cfg, simplify_to_fit=False))


def test_stage_textures_a_simplified_copy(sphere_capture: Path, tmp_path: Path) -> None:
    """`run` on a mesh too large for the atlas: WS/mesh untouched, WS/texture the simplified model, resumable."""
    from sfm_face.surface import Mesh, write_mesh_ply
    from sfm_face.texture import run
    from sfm_face.workspace import Workspace

    ws = Workspace(tmp_path / "ws").create()
    shutil.copytree(sphere_capture / "images", ws.images_dir)
    shutil.copytree(sphere_capture / "sparse", ws.sparse_dir)
    vertices, triangles = _fine_sphere()
    mesh_file = write_mesh_ply(ws.root / "mesh" / "poisson_d8.ply", Mesh(vertices=vertices, triangles=triangles))
    mesh_bytes = mesh_file.read_bytes()
    cfg = TextureConfig(texture_size=128, max_texture_size=128)
    obj = run(ws, cfg).path
    assert mesh_file.read_bytes() == mesh_bytes
    fig = ws.read_report()["stages"]["texture"]
    assert fig["simplified"] is True and fig["faces_in"] == 20_480 and fig["faces"] <= 1764 and fig["texture_size"] == 128
    text = obj.read_text()
    assert text.count("\nf ") == fig["faces"] and text.count("\nv ") == fig["vertices"]
    assert read_mesh_ply(obj.parent / "model.ply").triangles.shape == (fig["faces"], 3)
    stamp = obj.stat().st_mtime_ns
    again = run(ws, cfg)
    assert again.path == obj and not again.ran and obj.stat().st_mtime_ns == stamp  # current: skipped
    with pytest.raises(ConfigError, match="texture size 32"):
        run(ws, replace(cfg, texture_size=32), overwrite=True)
    assert obj.stat().st_mtime_ns == stamp


def test_exposure_gains_exact() -> None:
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.2, 0.8, (500, 1, 3))
    true = np.array([[1.0, 1.0, 1.0], [1.2, 1.1, 0.9], [0.8, 0.8, 0.8]])
    colours = albedo * true[None]
    g = exposure_gains(colours, np.ones((500, 3), bool), max_gain=2.0)
    # g_c * true_c is one constant (the gauge fixes the product of the gains)
    prod = g * true
    assert np.allclose(prod / prod[0], 1.0, atol=1e-6)


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat n x n grid of unit squares in z = 0, two triangles each (2 n^2 faces, counter-clockwise seen from +z)."""
    x, y = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    i = np.arange((n + 1) * (n + 1)).reshape(n + 1, n + 1)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([d, c, b], 1)]).astype(np.int64)


def test_labelling_trades_view_quality_against_seams() -> None:
    """A 40 x 40 grid seen by two views, view 0 the better one on the left half, view 1 on the right; 15% of the faces
    (random) prefer the other view by 5%, and a 4 x 4 patch is seen by no view. Without the seam term the labels copy
    that noise; with it they are the two halves, one chart each, and belief propagation ends lower than ICM alone."""
    from sfm_face.texture.charts import chart_ids
    from sfm_face.texture.labels import UNSEEN, candidates, edge_faces, label_faces, seam_weights

    vertices, triangles = _grid(40)
    centroid = vertices[triangles].mean(1)
    left = centroid[:, 0] < 20.0
    weight = np.where(left[:, None], [[1.0, 0.8]], [[0.8, 1.0]])
    noise = np.random.default_rng(0).random(len(triangles)) < 0.15
    weight[noise] = np.where(left[noise, None], [[0.95, 1.0]], [[1.0, 0.95]])
    visible = np.ones_like(weight, bool)
    hole = (np.abs(centroid[:, 0] - 8.0) < 2.0) & (np.abs(centroid[:, 1] - 30.0) < 2.0)
    visible[hole] = False
    weight[hole] = 0.0
    cand = candidates(weight, visible, np.full(len(triangles), 0.5))
    edges, adj, _ = edge_faces(triangles)
    truth = np.where(hole, UNSEEN, np.where(left, 0, 1))
    greedy = label_faces(cand, adj, seam_weights(vertices, edges, 0.0))
    assert np.array_equal(greedy.labels == truth, ~noise | hole)  # the best view of every face, noise included
    lab = label_faces(cand, adj, seam_weights(vertices, edges, 1.0))
    assert np.array_equal(lab.labels, truth)  # measured: every face
    assert chart_ids(lab.labels, adj)[1] == 2
    icm = label_faces(cand, adj, seam_weights(vertices, edges, 1.0), iterations=0)
    assert lab.energy <= icm.energy and lab.bp_rounds > 0
    assert np.array_equal(label_faces(cand, adj, seam_weights(vertices, edges, 1.0)).labels, lab.labels)  # deterministic


def test_levelling_makes_both_sides_of_a_seam_meet() -> None:
    """Two charts on a grid, the right one brighter by 0.1 + 0.004 y along the seam: the global levelling takes out most of
    the jump (all of a constant offset), the seam blending the rest at the seam vertices, and fades to 0 inside."""
    from sfm_face.texture.level import global_levelling, make_nodes, seam_blending

    vertices, triangles = _grid(20)
    labels = np.where(vertices[triangles].mean(1)[:, 0] < 10.0, 0, 1)
    nodes = make_nodes(triangles, labels, 2)
    p = vertices[nodes.vertex]
    base = np.stack([0.3 + 0.01 * p[:, 0], 0.5 - 0.01 * p[:, 1], np.full(len(p), 0.4)], 1)
    a, b = nodes.seam_pairs.T
    assert len(a) == 21 and (nodes.label[a] != nodes.label[b]).all() and (nodes.vertex[a] == nodes.vertex[b]).all()
    flat = base + 0.1 * (nodes.label == 1)[:, None]
    g = global_levelling(nodes, flat, smoothness=10.0)
    np.testing.assert_allclose((flat + g)[a], (flat + g)[b], atol=1e-3)  # a constant offset: gone (measured 5.6e-5 left)
    sloped = base + ((0.1 + 0.004 * p[:, 1]) * (nodes.label == 1))[:, None]
    g = global_levelling(nodes, sloped, smoothness=10.0)
    before = np.abs(sloped[a] - sloped[b]).max()
    after_global = np.abs((sloped + g)[a] - (sloped + g)[b]).max()
    assert after_global < 0.2 * before  # measured 0.180 -> 0.023
    h = seam_blending(nodes, sloped + g, band=4)
    np.testing.assert_allclose((sloped + g + h)[a], (sloped + g + h)[b], atol=1e-12)
    far = np.abs(p[:, 0] - 10.0) > 5.0  # beyond the 4-ring band
    assert np.all(h[far] == 0.0) and np.abs(h).max() > 0


def test_rasterise_uvs_exact() -> None:
    """Two triangles making a 6.4 x 6.4 texel square: its 36 texel centres, each once, with barycentrics that give the
    centre back."""
    from sfm_face.texture.atlas import rasterise_uvs

    uv = np.array([[[0.1, 0.9], [0.5, 0.9], [0.1, 0.5]], [[0.5, 0.9], [0.5, 0.5], [0.1, 0.5]]])
    texel, face, bary = rasterise_uvs(uv, 16)
    assert len(texel) == 36 and len(np.unique(texel)) == 36 and set(face.tolist()) == {0, 1}
    xy = np.stack([uv[..., 0] * 16, (1 - uv[..., 1]) * 16], -1)
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", bary, xy[face]), np.stack([texel % 16 + 0.5, texel // 16 + 0.5], 1), atol=1e-6)


def test_chart_atlas_on_the_sphere(sphere_capture: Path) -> None:
    """Four analytic views of the sphere: a few charts fill the atlas without overlapping (their bilinear footprints
    included), the texture reproduces the views, and with one view 25% darker and no exposure balance the colour
    levelling hides the seams that view makes."""
    import cv2

    from sfm_face.texture.atlas import rasterise_uvs
    from sfm_face.texture.bake import bake, keep_best_views, view_weights

    views = _sphere_views(sphere_capture)
    vertices, triangles = _fine_sphere()
    cfg = TextureConfig(texture_size=512, mode=BlendMode.CHART)  # the labelling's mode (the default is blend)
    model = texture_mesh(vertices, triangles, views, cfg)
    fig = model.figures
    assert fig["mode"] == "chart" and fig["texture_size"] == 512
    assert 2 <= fig["charts"] <= 8 and fig["atlas_fill"] >= 0.7 and fig["faces_grey_share"] == 0.0  # measured 4 charts, 78%
    assert _min_psnr(model, views) > 38.0  # measured 41.3-48.3 dB per view (the per-face atlas: 36.6-41.4)
    assert min(fig["psnr_db"].values()) > 38.0 and set(fig["psnr_db"]) == {v.name for v in views}
    again = texture_mesh(vertices, triangles, views, cfg)
    assert np.array_equal(again.texture, model.texture) and np.array_equal(again.corner_uvs, model.corner_uvs)
    # no two pieces (tiles of the charts) read each other's texels: their 3 x 3 grown coverages are disjoint
    w = keep_best_views(view_weights(vertices, triangles, views, cfg), cfg.max_views_per_face)
    baked = bake(vertices, triangles, views, w, cfg, size=512)
    assert np.array_equal(baked.texture, model.texture) and baked.layout.turned.any()
    owners = np.full(512 * 512, -1)
    for k in range(baked.pieces.max() + 1):  # a few dozen pieces
        mask = np.zeros(512 * 512, np.uint8)
        mask[rasterise_uvs(baked.corner_uvs[baked.pieces == k], 512)[0]] = 1
        grown = np.flatnonzero(cv2.dilate(mask.reshape(512, 512), np.ones((3, 3), np.uint8)).ravel())
        assert (owners[grown] == -1).all(), k
        owners[grown] = k
    # one view darker, no exposure balance: seams where its charts meet the others, levelled away
    dark = list(views)
    dark[2] = replace(views[2], rgb=(views[2].rgb * 0.75).astype(np.float32))
    level = texture_mesh(vertices, triangles, dark, replace(cfg, balance_exposure=False))
    raw = texture_mesh(vertices, triangles, dark, replace(cfg, balance_exposure=False, level_colours=False))
    assert level.figures["seam_jump_before"] == raw.figures["seam_jump_after"] > 30.0  # measured 46.8 (8-bit RGB)
    assert level.figures["seam_jump_after"] < 5.0  # measured 2.6
    for k in (1, 3):  # the untouched views see the darkened charts levelled towards them
        assert level.figures["psnr_db"][views[k].name] > raw.figures["psnr_db"][views[k].name] + 5.0  # measured 22.3 -> 31.0, 21.9 -> 28.7


def test_texture_stage_errors_keep_outputs(tmp_path: Path) -> None:
    from sfm_face.texture import run
    from sfm_face.workspace import Workspace

    with pytest.raises(InputError, match="no such workspace"):
        run(Workspace(tmp_path / "nope"), TextureConfig())
    ws = Workspace(tmp_path / "ws").create()
    with pytest.raises(InputError, match="no mesh"):
        run(ws, TextureConfig())


def test_end_to_end_demo(demo_sparse: Path, tmp_path: Path) -> None:
    """Demo capture -> sparse (the session's `sfm-face demo --until sparse`, copied) -> mesh (sparse cloud unless dense
    exists) -> texture, then the CLI resumes both."""
    from typer.testing import CliRunner

    from sfm_face import surface as surface_stage
    from sfm_face import texture as texture_stage
    from sfm_face.cli import app
    from sfm_face.workspace import Workspace

    shutil.copytree(demo_sparse / "ws", tmp_path / "demo", symlinks=True)
    ws = Workspace(tmp_path / "demo")
    mesh_file = surface_stage.run(ws, surface_stage.MeshConfig(octree_depth=8)).path
    assert mesh_file.name == "poisson_d8.ply"
    obj = texture_stage.run(ws, TextureConfig(texture_size=1024)).path
    for ext in ("obj", "mtl", "png", "ply"):
        assert (obj.parent / f"model.{ext}").stat().st_size > 0
    fig = ws.read_report()["stages"]["texture"]
    assert fig["faces_seen"] > 0.5 * fig["faces"]
    # the default (blend on the labelling's charts) on the real pipeline's mesh (depth 8): no grey face, most texels used
    assert fig["mode"] == "blend" and fig["faces_grey_share"] == 0.0 and fig["charts"] > 1
    assert fig["atlas_fill"] > 0.6  # measured 65.7%, 13 charts
    assert fig["psnr_mean_db"] > 17.0  # inside the auto masks; measured 21.5 dB on this mesh of 508 sparse points (chart: 20.1)
    # the coverage of the 4 phones (960x540, every other pixel) and their maps, 2 x 2 tiles
    assert len(fig["coverage"]) == 4 and 0.0 < fig["coverage_min"] == min(fig["coverage"].values()) <= 1.0
    assert [w.split(":")[0] for w in fig["warnings"] if "covers" in w] == [k for k, c in fig["coverage"].items() if c < 0.8]
    import cv2

    sheet = cv2.imread(str(obj.parent / "coverage.png"))  # the windows about the subject, 300 px high under a label
    assert sheet.shape[0] in (322, 2 * 322 + 6) and 400 < sheet.shape[1] <= 1000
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


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(v (V, 3), vt (T, 2), vn (N, 3), f (F, 3, 3) 0-based v/vt/vn indices) of an OBJ of triangles."""
    rows: dict[str, list[list[str]]] = {"v": [], "vt": [], "vn": [], "f": []}
    for line in path.read_text(encoding="ascii").splitlines():
        key, _, rest = line.partition(" ")
        if key in rows:
            rows[key].append(rest.replace("/", " ").split())
    f = np.array(rows["f"], np.int64).reshape(-1, 3, 3) - 1
    return (np.array(rows["v"], np.float64), np.array(rows["vt"], np.float64), np.array(rows["vn"], np.float64), f)


def test_stage_writes_normals_a_glb_and_the_model_frame(sphere_capture: Path, tmp_path: Path) -> None:
    """WS/texture in the model frame of orientation.json (a mesh the mesh stage wrote in it): the OBJ has a unit, outward
    ``vn`` per vertex and is edge-manifold; model.glb, read back by pygltflib (and Open3D), holds the same triangles, UVs and
    atlas; re-rendered from the cameras (the vertices brought back to COLMAP's frame) the texture scores what texturing
    the mesh in COLMAP's frame scores."""
    import open3d as o3d
    import pygltflib

    from sfm_face.geometry.frame import Similarity
    from sfm_face.surface import Mesh, write_mesh_ply
    from sfm_face.texture import run
    from sfm_face.workspace import Workspace

    ws = Workspace(tmp_path / "ws").create()
    shutil.copytree(sphere_capture / "images", ws.images_dir)
    shutil.copytree(sphere_capture / "sparse", ws.sparse_dir)
    vertices, triangles = _fine_sphere()
    # a power-of-two scale, an axis permutation and no shift: the mesh comes back to COLMAP's frame bit for bit, so the
    # stage textures exactly the mesh textured directly below (any rounding could flip a face's label)
    model_from_colmap = Similarity(s=32.0, R=np.array([[0.0, 0, 1], [0, -1, 0], [1, 0, 0]]), t=np.zeros(3))
    ws.write_json(ws.orientation_path, {"format_version": 1, **model_from_colmap.as_dict()})
    write_mesh_ply(ws.root / "mesh" / "poisson_d8.ply", Mesh(vertices=model_from_colmap.apply(vertices), triangles=triangles))
    cfg = TextureConfig(texture_size=512)
    obj = run(ws, cfg).path
    v, vt, vn, f = _read_obj(obj)
    assert len(vn) == len(v) and np.array_equal(f[:, :, 2], f[:, :, 0]) and np.array_equal(f[:, :, 1], np.arange(3 * len(f)).reshape(-1, 3))
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1.0, atol=2e-6)
    outward = np.einsum("ij,ij->i", vn, v - model_from_colmap.t)  # the sphere's centre is the model's t
    assert (outward > 0).all()
    np.testing.assert_allclose(model_from_colmap.inverse().apply(v), vertices, atol=1e-6)  # %.7g of 32-unit coordinates
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f[:, :, 0].astype(np.int32)))
    assert mesh.is_edge_manifold(allow_boundary_edges=True)
    # the GLB, through an independent reader
    glb = pygltflib.GLTF2().load(str(obj.parent / "model.glb"))
    assert glb.asset.version == "2.0" and len(glb.meshes) == 1 and len(glb.meshes[0].primitives) == 1
    prim = glb.meshes[0].primitives[0]
    blob = glb.binary_blob()

    def accessor(i: int, dtype: type, width: int) -> np.ndarray:
        a = glb.accessors[i]
        view = glb.bufferViews[a.bufferView]
        return np.frombuffer(blob, dtype, count=a.count * width, offset=view.byteOffset + (a.byteOffset or 0)).reshape(a.count, width)

    pos, nrm, uv = accessor(prim.attributes.POSITION, np.float32, 3), accessor(prim.attributes.NORMAL, np.float32, 3), \
        accessor(prim.attributes.TEXCOORD_0, np.float32, 2)
    idx = accessor(prim.indices, np.uint32, 1).reshape(-1, 3)
    assert prim.mode == 4 and idx.shape == f.shape[:2] and len(pos) <= 3 * len(f)
    np.testing.assert_allclose(pos[idx], v[f[:, :, 0]], rtol=1e-6, atol=1e-5)  # the same triangles, float32
    np.testing.assert_allclose(uv[idx], np.stack([vt[:, 0], 1.0 - vt[:, 1]], 1)[f[:, :, 1]], atol=1e-6)  # glTF's v points down
    np.testing.assert_allclose(nrm[idx], vn[f[:, :, 2]], atol=1e-5)
    np.testing.assert_allclose(glb.accessors[prim.attributes.POSITION].min, pos.min(0))
    material = glb.materials[prim.material]
    image = glb.images[glb.textures[material.pbrMetallicRoughness.baseColorTexture.index].source]
    view = glb.bufferViews[image.bufferView]
    assert image.mimeType == "image/png"
    assert blob[view.byteOffset: view.byteOffset + view.byteLength] == (obj.parent / "model.png").read_bytes()  # the atlas itself
    assert glb.nodes[glb.scenes[glb.scene].nodes[0]].scale is None  # an unscaled model: no metres to convert to
    from sfm_face.texture.export import write_glb

    mm = write_glb(tmp_path / "mm.glb", v[:3], np.array([[0, 1, 2]]), vt[:3][None], np.zeros((4, 4, 3), np.float32), metres_per_unit=0.001)
    assert pygltflib.GLTF2().load(str(mm)).nodes[0].scale == [0.001] * 3  # a model in mm: its node scales it to glTF's metres
    model = o3d.io.read_triangle_model(str(obj.parent / "model.glb"))
    assert len(model.meshes) == 1 and np.asarray(model.materials[0].albedo_img).shape == (512, 512, 3)
    # the texture, brought back to COLMAP's frame, is that of the same mesh textured there (both in 8 bits, as the PNG)
    import cv2

    views = _sphere_views(sphere_capture)
    png = cv2.imread(str(obj.parent / "model.png"))[:, :, ::-1].astype(np.float32) / 255.0
    direct = texture_mesh(vertices, triangles, views, cfg)
    eight_bit = (np.clip(direct.texture, 0, 1) * 255.0 + 0.5).astype(np.uint8).astype(np.float32) / 255.0
    back = model_from_colmap.inverse().apply(v)  # the OBJ's %.7g vertices: within 1e-6 of the mesh's
    for view_ in views:
        a, hit_a = render_textured(back, f[:, :, 0], vt[f[:, :, 1]], png, view_)
        b, hit_b = render_textured(direct.vertices, direct.triangles, direct.corner_uvs, eight_bit, view_)
        assert abs(psnr(a, view_.rgb, hit_a) - psnr(b, view_.rgb, hit_b)) < 0.05, view_.name  # measured within 0.0002 dB (the OBJ's printed digits)
