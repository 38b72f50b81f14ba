from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sfm_face.errors import InputError
from sfm_face.workspace import Workspace, atomic_dir, atomic_path


def test_workspace_that_is_a_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "ws"
    f.write_text("not a folder")
    with pytest.raises(InputError, match="is a file"):
        Workspace(f).create()
    assert f.read_text() == "not a folder"


def test_atomic_path_keeps_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_atomic_dir_replaces_whole_folder_only_on_success(tmp_path: Path) -> None:
    target = tmp_path / "sparse"
    (target / "0").mkdir(parents=True)
    (target / "0" / "old.txt").write_text("x")
    with pytest.raises(RuntimeError), atomic_dir(target) as tmp:
        (tmp / "0").mkdir()
        raise RuntimeError("interrupted")
    assert (target / "0" / "old.txt").exists()
    with atomic_dir(target) as tmp:
        (tmp / "0").mkdir()
        (tmp / "0" / "new.txt").write_text("y")
    assert (target / "0" / "new.txt").exists() and not (target / "0" / "old.txt").exists()


def test_manifest_and_report_round_trip(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    out = ws.root / "x.npz"
    ws.write_npz(out, a=np.arange(3))
    assert not ws.stage_is_current("x", "h1", [out])
    ws.mark_stage_done("x", "h1")
    assert ws.stage_is_current("x", "h1", [out])
    assert not ws.stage_is_current("x", "h2", [out])
    out.unlink()
    assert not ws.stage_is_current("x", "h1", [out])
    ws.update_report("x", {"seconds": 1.5})
    ws.update_report("y", {"seconds": 2})
    assert ws.read_report()["stages"] == {"x": {"seconds": 1.5}, "y": {"seconds": 2}}
