"""The notebooks in docs/notebooks run top to bottom on a small demo workspace (so they cannot
rot) and are committed without outputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.test_viz import make_demo_workspace

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "docs" / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_committed_without_outputs(path: Path) -> None:
    nb = json.loads(path.read_text(encoding="utf-8"))
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [] and cell.get("execution_count") is None, f"{path.name}: strip the outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path: Path, tmp_path_factory: pytest.TempPathFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    ws = make_demo_workspace(tmp_path_factory)
    csv = tmp_path / "octree.csv"
    csv.write_text("depth,seconds,triangles\n5,0.2,800\n7,0.6,5000\n9,2.1,40000\n")
    monkeypatch.setenv("SFM_FACE_WORKSPACE", str(ws))
    monkeypatch.setenv("SFM_FACE_OCTREE_CSV", str(csv))  # plot a table; the benchmark itself is tested elsewhere
    monkeypatch.setenv("SFM_FACE_STATIC", "1")  # PNG fallbacks: no widget frontend here
    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    pngs = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert pngs, f"{path.name} displayed no figure"
