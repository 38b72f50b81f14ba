"""Documentation cannot drift: every error message the tool can raise is in docs/troubleshooting.md,
and every doc is linked from docs/index.md."""

from __future__ import annotations

import ast
import html
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ERRORS = {"InputError", "ConfigError", "ReconstructionError", "StorageError", "WorkspaceBusyError"}
PLACEHOLDER = "{…}"


def _pattern(node: ast.expr) -> str:
    """The message with every interpolated value replaced by ``{…}``."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        return "".join(v.value if isinstance(v, ast.Constant) else PLACEHOLDER for v in node.values)  # type: ignore[misc]
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        return _pattern(node.left) + _pattern(node.right)
    return PLACEHOLDER


def raised_messages() -> list[tuple[str, int, str, str]]:
    """(file, line, error class, message pattern) of every ``raise InputError|ConfigError|ReconstructionError(...)``."""
    rows = []
    for f in sorted((REPO / "sfm_face").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call) and node.exc.args:
                fn = node.exc.func
                name = fn.id if isinstance(fn, ast.Name) else getattr(fn, "attr", "")
                if name in ERRORS:
                    rows.append((f.relative_to(REPO).as_posix(), node.lineno, name, _pattern(node.exc.args[0])))
    return rows


def leading_words(pattern: str, n: int = 4) -> str:
    """The first ``n`` words of the first literal run of the message's problem part (before the
    first ``;``, after which the fix follows) that holds two words or more."""
    for chunk in pattern.split(";")[0].split(PLACEHOLDER):
        words = chunk.strip(" :,.()[]/'\"").split()
        if sum(any(c.isalpha() for c in w) for w in words) >= 2:
            return " ".join(words[:n])
    return ""


def _normalise(text: str) -> str:
    text = html.unescape(text)
    text = re.sub(r"\\([\\`*_{}\[\]()#+\-.!|<>])", r"\1", text)  # markdown escapes
    return re.sub(r"\s+", " ", text).lower()


def test_every_error_message_is_in_troubleshooting() -> None:
    doc = _normalise((REPO / "docs" / "troubleshooting.md").read_text(encoding="utf-8"))
    rows = raised_messages()
    assert len(rows) > 50, "the grep found suspiciously few raises"
    missing = sorted({f"{f}:{line} {leading_words(p)!r}" for f, line, _, p in rows
                      if leading_words(p) and _normalise(leading_words(p)) not in doc})
    assert not missing, "add these messages (cause and fix) to docs/troubleshooting.md:\n" + "\n".join(missing)


def test_troubleshooting_mentions_the_import_order_crash() -> None:
    doc = (REPO / "docs" / "troubleshooting.md").read_text(encoding="utf-8")
    assert "free(): invalid pointer" in doc
    assert "import sfm_face" in doc


@pytest.mark.parametrize("page", ["index.md", "capture.md", "troubleshooting.md"])
def test_user_docs_exist(page: str) -> None:
    assert len((REPO / "docs" / page).read_text(encoding="utf-8")) > 1000


def test_index_links_every_doc() -> None:
    index = (REPO / "docs" / "index.md").read_text(encoding="utf-8")
    linked = set(re.findall(r"\]\(([^)#]+\.md)", index))
    docs = {p.name for p in (REPO / "docs").glob("*.md") if p.name != "index.md"}
    assert docs <= {Path(x).name for x in linked}, f"docs/index.md does not link {sorted(docs - {Path(x).name for x in linked})}"
    for target in linked:
        assert (REPO / "docs" / target).exists(), f"docs/index.md links a missing page {target}"


def test_cli_reference_is_generated_from_the_app() -> None:
    import subprocess
    import sys

    result = subprocess.run([sys.executable, str(REPO / "scripts" / "gen_cli_docs.py"), "--check"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
