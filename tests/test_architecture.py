"""The package's layers (docs/architecture.md): no import circle, production stages never import evaluation or
test-data code, the geometry floor imports nothing above it, tests never load benchmark scripts."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "sfm_face"
STAGES = ("capture", "features", "sfm", "subject", "dense", "surface", "texture", "stereo", "scale", "geometry", "images", "sparse",
          "config", "workspace", "errors", "progress")  # what a reconstruction runs; cli, demo, pipeline, report, viz, batch, measure, fit sit on top
TOOLS = ("evaluate", "synthetic")  # ground truth and test data: they may use the stages, never the other way round


def _module(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Module -> the sfm_face modules it imports (module level and inside functions; ``from pkg import mod`` -> pkg.mod)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for path in sorted(PKG.rglob("*.py")):
        mod = _module(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sfm_face"):
                for alias in node.names:
                    sub = Path(REPO, *f"{node.module}.{alias.name}".split("."))
                    is_mod = sub.with_suffix(".py").exists() or (sub / "__init__.py").exists()
                    edges[mod].add(f"{node.module}.{alias.name}" if is_mod else node.module)
            elif isinstance(node, ast.Import):
                edges[mod].update(a.name for a in node.names if a.name.startswith("sfm_face"))
    return edges


def _layer(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_circle() -> None:
    edges = _imports()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(set(edges) | {w for ws in edges.values() for w in ws}):
        if v not in index:
            visit(v)
    assert not circles, circles


def test_stages_import_no_evaluation_or_test_data_code_and_geometry_is_the_floor() -> None:
    bad = sorted((a, b) for a, bs in _imports().items() for b in bs if _layer(a) in STAGES and _layer(b) in TOOLS + ("cli", "demo", "pipeline"))
    assert not bad, bad
    above = sorted((a, b) for a, bs in _imports().items() for b in bs if _layer(a) == "geometry" and _layer(b) not in ("geometry", "errors"))
    assert not above, above


def test_tests_do_not_load_benchmark_scripts() -> None:
    hits = [p.name for p in sorted((REPO / "tests").glob("*.py")) if "spec_from_file_location" in p.read_text(encoding="utf-8")
            and p.name != Path(__file__).name]
    assert not hits, hits
