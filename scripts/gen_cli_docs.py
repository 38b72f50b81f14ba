#!/usr/bin/env python
"""Write docs/cli.md from the typer app itself, so the CLI reference cannot drift.

    python scripts/gen_cli_docs.py          # rewrite docs/cli.md
    python scripts/gen_cli_docs.py --check  # exit 1 when docs/cli.md is out of date (the tests do this)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import typer
from typer.testing import CliRunner

from sfm_face.cli import app

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
ENV = {"COLUMNS": "100", "TERMINAL_WIDTH": "100", "NO_COLOR": "1", "TERM": "dumb"}


def _help(*args: str) -> str:
    result = CliRunner().invoke(app, [*args, "--help"], env=ENV, prog_name="sfm-face")
    return "\n".join(line.rstrip() for line in result.output.strip("\n").splitlines())


def render() -> str:
    root = typer.main.get_command(app)
    names = sorted(getattr(root, "commands", {}))
    out = [
        "# Command reference",
        "",
        "Generated from the typer app by `scripts/gen_cli_docs.py`; do not edit by hand.",
        "Global options go before the command name (`sfm-face -v sparse ...`).",
        "",
        "```text",
        _help(),
        "```",
        "",
    ]
    for name in names:
        out += [f"## `sfm-face {name}`", "", "```text", _help(name), "```", ""]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true", help="fail when docs/cli.md differs from the app")
    args = ap.parse_args()
    text = render()
    if args.check:
        if not DOC.exists() or DOC.read_text(encoding="utf-8") != text:
            print(f"{DOC} is out of date: run python scripts/gen_cli_docs.py", file=sys.stderr)
            sys.exit(1)
        return
    DOC.write_text(text, encoding="utf-8")
    print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
