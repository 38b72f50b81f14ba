"""The run report: contents, "not run" sections, the CLI command, and a real headless-Chromium render."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfm_face.cli import app
from sfm_face.errors import InputError
from sfm_face.report import write_report
from sfm_face.workspace import Workspace
from tests.test_viz import make_demo_workspace


@pytest.fixture(scope="session")
def demo_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_report(make_demo_workspace(tmp_path_factory), render_size=200)


def test_report_is_self_contained_and_complete(demo_report: Path) -> None:
    page = demo_report.read_text(encoding="utf-8")
    assert demo_report.name == "report.html"
    for title in ("Inputs and sync offsets", "Keyframes / images used", "Matches per pair", "Registered images and reprojection error",
                  "Camera layout", "Dense cloud", "Mesh and textured mesh", "Time per stage", "Warnings"):
        assert title in page
    assert "phone3: low confidence" in page  # sync warning surfaced
    assert "not run" not in page.split("Dense cloud")[1].split("Time per stage")[0]  # dense, mesh and texture are there
    # no network: no external sources, every image embedded, every script inline (plotly.js's own text holds link
    # strings, e.g. its logo's href; they are not fetched)
    html_only = re.sub(r"<script\b[^>]*>.*?</script>", "", page, flags=re.S)
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", html_only)
    assert not re.search(r"<(script|link|iframe)\b[^>]*\b(src|href)=", page)
    assert len(re.findall(r'src="data:image/png;base64,', page)) >= 8
    # the 3D view: plotly.js inlined once, a Mesh3d of the textured mesh, right below the summary and the warnings
    view = page.split('<section id="view3d">')[1].split("</section>")[0]
    assert page.count("<section") > 10 and page.index('id="view3d"') < page.index("Inputs and sync offsets")
    assert page.count("plotly.js v") == 1 and '"type":"mesh3d"' in view and "Plotly.newPlot" in view
    assert "model.ply: 3480 triangles, 3480 drawn" in view  # the fixture's sphere (resolution 30: 3,480 faces)
    assert demo_report.stat().st_size < 15e6  # measured 5.8 MB (plotly.js 4.8 MB of it); the demo's report 6.8 MB (with texture/coverage.png, 0.5 MB)


def test_missing_stages_say_not_run(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    ws.update_report("mapping", {"seconds": 1.0, "images": 3, "registered_images": 2, "unregistered": "c.png (12 inliers with a.png)"})
    page = write_report(ws).read_text(encoding="utf-8")
    assert page.count("not run") >= 5
    assert "unregistered images: c.png (12 inliers with a.png)" in page
    with pytest.raises(InputError, match="no such workspace"):
        write_report(tmp_path / "nowhere")


def test_texture_psnr_and_coverage_per_view(tmp_path: Path) -> None:
    """The texture stage's per-view PSNR and coverage are a table under the textured mesh, with its coverage map, and its coverage
    warning a warning."""
    import open3d as o3d

    ws = Workspace(tmp_path / "ws").create()
    (ws.root / "texture").mkdir()
    o3d.io.write_triangle_mesh(str(ws.root / "texture" / "model.ply"), o3d.geometry.TriangleMesh.create_sphere(resolution=8))
    warning = "phone1.png: the model covers 70% of the subject this view films (under 80%); ..."
    ws.update_report("texture", {"seconds": 1.0, "psnr_db": {"phone1.png": 29.5, "phone2.png": 31.25},
                                 "coverage": {"phone1.png": 0.7, "phone2.png": 0.995}, "warnings": [warning]})
    import cv2

    cv2.imwrite(str(ws.root / "texture" / "coverage.png"), np.full((20, 40, 3), 200, np.uint8))
    page = write_report(ws, render_size=64).read_text(encoding="utf-8")
    assert page.split("Mesh and textured mesh")[1].count('<img alt="coverage"') == 1
    table = page.split("Mesh and textured mesh")[1].split("</table>")[0]
    assert "<td>phone1.png</td>" in table and ">29.50<" in table and ">70.0%<" in table and ">99.5%<" in table
    assert f"texture: {warning}" in page.split("Warnings (")[1]


def test_cli_report(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    out = tmp_path / "r.html"
    result = CliRunner().invoke(app, ["report", str(ws.root), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert out.exists() and "sfm-face report" in out.read_text(encoding="utf-8")
    assert CliRunner().invoke(app, ["report", str(tmp_path / "nowhere")]).exit_code == 2


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed (apt-get install chromium)")
def test_report_renders_in_headless_chromium(demo_report: Path, tmp_path: Path) -> None:
    import cv2

    shot = tmp_path / "report.png"
    # WebGL through Chromium's software renderer (SwiftShader): its implicit fallback is deprecated, so ask for it
    # (with --use-angle=swiftshader as well the compositing runs through it too: 15 s instead of 7 s at load 16)
    cmd = ["chromium", "--headless", "--no-sandbox", "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
           f"--screenshot={shot}", "--window-size=1200,2000", demo_report.as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=90, check=False)
    img = cv2.imread(str(shot))
    assert img is not None, "chromium wrote no screenshot"
    assert img.shape[:2] == (2000, 1200)
    assert img.std() > 20  # not a blank page
    colours = np.unique((img[::4, ::4] // 32).reshape(-1, 3), axis=0)
    assert len(colours) > 20  # text, plots and thumbnails, not one flat colour
    # The 3D view, below the summary and the warnings (rows ~250-900): WebGL drew the fixture's sphere, coloured by its
    # normal (0.5 + 0.5 n), so the canvas holds vivid pixels of many hues; around it the page has the header's blue
    # and the warnings' orange. Measured: 64,331 vivid pixels in 18 hue bins; with --disable-webgl (plotly's "WebGL
    # is not supported" box instead of the mesh) 8,579 in 2 bins.
    hsv = cv2.cvtColor(np.ascontiguousarray(img[120:1100]), cv2.COLOR_BGR2HSV)
    vivid = (hsv[..., 1] > 80) & (hsv[..., 2] > 60)
    hues = np.bincount(hsv[..., 0][vivid] // 10, minlength=18)
    assert vivid.sum() > 20000 and (hues > 200).sum() >= 6, (int(vivid.sum()), hues.tolist())
