"""The shared focal length search of rig mode (sfm_face.sfm.rig.search_shared_focal), on a stand-in cost.

The rig adjustment's final cost is a smooth, nearly parabolic function of the shared focal length
(docs/rig.md); here the adjustment is replaced by such a function of the trial's focal length, so
the walk, the bracketing and the parabola steps are checked in milliseconds.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from sfm_face.sfm import rig


def _rec(f: float, sizes: tuple[tuple[int, int], ...] = ((640, 360), (640, 360), (640, 360))) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    for k, (w, h) in enumerate(sizes, start=1):
        rec.add_camera(pycolmap.Camera(camera_id=k, model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0]))
    return rec


@pytest.mark.parametrize(("start", "truth"), [(580.0, 554.0), (540.0, 554.0), (554.5, 554.0), (560.0, 551.0)])
def test_search_finds_the_minimum(monkeypatch: pytest.MonkeyPatch, start: float, truth: float) -> None:
    calls = []

    def cost(rec: pycolmap.Reconstruction, opts: object) -> float:
        fs = [float(c.params[0]) for c in rec.cameras.values()]
        assert len(set(fs)) == 1  # one focal length shared by the cameras of a size
        calls.append(fs[0])
        x = fs[0] / truth - 1.0
        return 1000.0 + 50.0 * x * x + 300.0 * x**3  # a parabola, slightly skewed

    monkeypatch.setattr(rig, "_adjustment_cost", cost)
    rec = _rec(start)
    out = rig.search_shared_focal(rec, pycolmap.BundleAdjustmentOptions())
    f = out["640x360"]["focal_px"]
    assert abs(f / truth - 1.0) < 0.002, out
    assert all(float(c.params[0]) == f for c in rec.cameras.values())  # set in the model
    assert out["640x360"]["start_px"] == start and len(calls) <= 12


def test_search_stops_at_its_range(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rig, "_adjustment_cost", lambda rec, opts: float(next(iter(rec.cameras.values())).params[0]))  # always shorter
    out = rig.search_shared_focal(_rec(600.0), pycolmap.BundleAdjustmentOptions())
    assert out["640x360"]["focal_px"] == pytest.approx(600.0 * (1 - rig.FOCAL_SEARCH_RANGE))


def test_each_image_size_is_searched(monkeypatch: pytest.MonkeyPatch) -> None:
    truth = {640: 554.0, 960: 831.0, 1280: 1000.0}

    def cost(rec: pycolmap.Reconstruction, opts: object) -> float:
        return float(sum((c.params[0] / truth[c.width] - 1.0) ** 2 for c in rec.cameras.values()))

    monkeypatch.setattr(rig, "_adjustment_cost", cost)
    rec = _rec(0.0, ((640, 360), (640, 360), (960, 540), (960, 540), (1280, 720)))
    for cid, f in zip(range(1, 6), (560.0, 560.0, 845.0, 845.0, 1000.0), strict=True):  # as share_focal_lengths left them
        c = rec.cameras[cid]
        c.params = np.array([f, c.width / 2, c.height / 2, 0.0])
    out = rig.search_shared_focal(rec, pycolmap.BundleAdjustmentOptions())
    assert sorted(out) == ["640x360", "960x540"]  # a size with one camera has nothing to share
    assert out["640x360"]["focal_px"] == pytest.approx(554.0, rel=1e-3)
    assert out["960x540"]["focal_px"] == pytest.approx(831.0, rel=1e-3)
    assert rec.cameras[5].params[0] == 1000.0
