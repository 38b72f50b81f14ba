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
    # no network: no external sources, every image embedded
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page)
    assert len(re.findall(r'src="data:image/png;base64,', page)) >= 8


def test_missing_stages_say_not_run(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    ws.update_report("mapping", {"seconds": 1.0, "images": 3, "registered_images": 2, "unregistered": "c.png (12 inliers with a.png)"})
    page = write_report(ws).read_text(encoding="utf-8")
    assert page.count("not run") >= 5
    assert "unregistered images: c.png (12 inliers with a.png)" in page
    with pytest.raises(InputError, match="no such workspace"):
        write_report(tmp_path / "nowhere")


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
    cmd = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,2000", demo_report.as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=90, check=False)
    img = cv2.imread(str(shot))
    assert img is not None, "chromium wrote no screenshot"
    assert img.shape[:2] == (2000, 1200)
    assert img.std() > 20  # not a blank page
    colours = np.unique((img[::4, ::4] // 32).reshape(-1, 3), axis=0)
    assert len(colours) > 20  # text, plots and thumbnails, not one flat colour
