"""The batch's folder OUT and its records: ``batch.csv`` (a row per capture) and ``index.html`` (a row per animal).

Layout (docs/batch.md)::

    OUT/
      batch.csv          a row per capture: id, status, error, figures of its report.json, seconds per stage
      index.html         a row per capture: thumbnail of its textured mesh, figures, link to its report
      thumbs/<id>.png    those thumbnails
      <id>/              the capture's workspace, an ordinary one (docs/workspace.md)
      .sfm-face-batch.lock  held by the batch running on OUT ("sfm-face batch (pid N)")

Rows of captures that an earlier batch ran into OUT and this one does not name are kept: OUT
can grow a herd over several batches. Both files are written whole (atomically) after every
finished capture, so they can be opened while the batch runs.
"""

from __future__ import annotations

import contextlib
import csv
import html
import io
import os
import time
import urllib.parse
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from sfm_face.batch.worker import STAGES
from sfm_face.errors import InputError, WorkspaceBusyError
from sfm_face.workspace import Workspace, atomic_path, try_lock

#: batch.csv's columns, in order (docs/batch.md says what each holds).
COLUMNS: tuple[str, ...] = (
    "id", "status", "error", "attempts", "seconds", "stages_run", "kind", "mode", "images", "registered_images", "sparse_points",
    "reprojection_px", "dense_points", "mesh_vertices", "mesh_faces", "mesh_diagonal", "faces_seen_share", "mm_per_unit", "warnings",
    "peak_rss_mb", "worker", *(f"seconds_{s}" for s in STAGES),
)

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0;background:#f4f5f7;color:#1d2330}
header{background:#23395d;color:#fff;padding:18px 28px} header h1{margin:0 0 4px 0;font-size:22px}
header p{margin:0;opacity:.85;font-size:13px} main{max-width:1280px;margin:0 auto;padding:12px 20px 40px}
table{border-collapse:collapse;font-size:13px;background:#fff;box-shadow:0 1px 3px rgba(0,0,0,.12)}
td,th{border-bottom:1px solid #e3e6eb;padding:4px 10px;text-align:left;vertical-align:middle} th{background:#eef1f5}
td.n{text-align:right;font-variant-numeric:tabular-nums} td.err{max-width:420px;font-size:12px;color:#8a1f1f}
img{display:block;width:120px;height:120px;object-fit:contain;background:#fafbfc}
.done{color:#2e9d57;font-weight:600} .failed{color:#c62828;font-weight:600} .pending,.interrupted{color:#8a8f99}
"""


class BatchFolder:
    """The batch's folder OUT: every path of the batch's own files, and a workspace per capture."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).expanduser().absolute()

    @property
    def csv_path(self) -> Path:
        """``batch.csv``: a row per capture (:data:`COLUMNS`)."""
        return self.root / "batch.csv"

    @property
    def index_path(self) -> Path:
        """``index.html``: a row per capture, its thumbnail, a link to its report."""
        return self.root / "index.html"

    @property
    def thumbs_dir(self) -> Path:
        return self.root / "thumbs"

    def thumbnail_path(self, capture_id: str) -> Path:
        """``thumbs/<id>.png``: the textured mesh of capture ``capture_id`` from between the phones."""
        return self.thumbs_dir / f"{capture_id}.png"

    def workspace(self, capture_id: str) -> Workspace:
        """``<id>/``: the capture's workspace."""
        return Workspace(self.root / capture_id)

    def check(self) -> None:
        """Refuse an OUT that is a file, or a workspace of its own (nothing is written).

        Raises:
            InputError: naming OUT and the fix.
        """
        if self.root.exists() and not self.root.is_dir():
            raise InputError(f"{self.root}: the batch folder is a file; give a folder with -o (e.g. {self.root}_batch)")
        if (self.root / "manifests").is_dir() or (self.root / "report.json").is_file():
            raise InputError(f"{self.root}: is a workspace of one capture, not a batch folder; give another folder with -o "
                             "(the batch makes a workspace per capture inside it)")

    @property
    def lock_path(self) -> Path:
        """``.sfm-face-batch.lock``: locked (flock) by the batch that writes OUT, its pid inside."""
        return self.root / ".sfm-face-batch.lock"

    def _hold(self) -> int:
        """The lock file's descriptor, locked by :func:`sfm_face.workspace.try_lock` (OUT exists).

        Raises:
            WorkspaceBusyError: another batch holds OUT.
        """
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        if not try_lock(fd):
            try:
                other = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            finally:
                os.close(fd)
            raise WorkspaceBusyError(f"{self.root}: the batch folder is in use by {other}; wait for it to finish, "
                                     "or give another folder with -o")
        return fd

    def check_free(self) -> None:
        """Refuse an OUT that another batch holds now, before anything is written (see :meth:`lock`).

        Raises:
            WorkspaceBusyError: naming OUT and the other batch's pid.
        """
        if self.lock_path.is_file():
            os.close(self._hold())

    @contextlib.contextmanager
    def lock(self) -> Iterator[BatchFolder]:
        """``with folder.lock():`` create OUT and hold it for the block: a second batch on OUT fails in one line.

        Two batches on one OUT would overwrite each other's batch.csv and index.html (each
        writes its own rows over the file it read at its start). The lock is released when the
        block ends or the process dies; the captures' workspaces have their own locks.

        Raises:
            InputError: OUT is a file, a workspace, or cannot be created.
            WorkspaceBusyError: another batch holds OUT.
        """
        self.create()
        fd = self._hold()
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"sfm-face batch (pid {os.getpid()})".encode())
            yield self
        finally:
            os.close(fd)  # closing the descriptor drops the lock

    def create(self) -> BatchFolder:
        """Create OUT (and its parents).

        Raises:
            InputError: OUT is a file, a workspace, or cannot be created.
        """
        self.check()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{self.root}: cannot create the batch folder ({exc.strerror}); choose a writable folder") from None
        return self

    def read_rows(self) -> dict[str, dict[str, str]]:
        """The rows of the batch.csv an earlier batch wrote, by id ({} when there is none or it is unreadable)."""
        try:
            text = self.csv_path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            return {}
        return {r["id"]: {k: (v or "") for k, v in r.items() if k in COLUMNS} for r in csv.DictReader(io.StringIO(text)) if r.get("id")}

    def write(self, rows: Mapping[str, Mapping[str, Any]], *, title: str = "") -> None:
        """batch.csv and index.html of ``rows`` (id -> row), sorted by id, each written whole."""
        ordered = [rows[k] for k in sorted(rows)]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(COLUMNS), extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for r in ordered:
            writer.writerow({k: _cell(r.get(k)) for k in COLUMNS})
        with atomic_path(self.csv_path, suffix=".csv") as tmp:
            tmp.write_text(buf.getvalue(), encoding="utf-8")
        page = self.index_html(ordered, title=title)
        with atomic_path(self.index_path, suffix=".html") as tmp:
            tmp.write_text(page, encoding="utf-8")

    def index_html(self, rows: list[Mapping[str, Any]], *, title: str = "") -> str:
        """The page: a row per capture (thumbnail, id linked to its report.html, status, error, figures, times)."""
        counts = {s: sum(1 for r in rows if r.get("status") == s) for s in ("done", "failed", "pending", "interrupted")}
        summary = ", ".join(f"{n} {s}" for s, n in counts.items() if n) or "no captures"
        head = ["", "capture", "status", "images registered", "dense points", "mesh faces", "faces seen", "seconds", "attempts", "error"]
        out = ["<table><tr>" + "".join(f"<th>{_esc(h)}</th>" for h in head) + "</tr>"]
        for r in rows:
            cid = str(r.get("id", ""))
            thumb = self.thumbnail_path(cid)
            img = f'<img alt="{_esc(cid)}" src="thumbs/{_href(cid)}.png">' if thumb.exists() else ""
            report = self.workspace(cid).root / "report.html"
            name = f'<a href="{_href(cid)}/report.html">{_esc(cid)}</a>' if report.exists() else _esc(cid)
            status = str(r.get("status", ""))
            reg = f"{_cell(r.get('registered_images'))}/{_cell(r.get('images'))}" if _cell(r.get("images")) else ""
            seen = r.get("faces_seen_share")
            seen_text = f"{100 * float(seen):.0f}%" if _cell(seen) else ""
            cells = [img, name, f'<span class="{_esc(status)}">{_esc(status)}</span>']
            cells += [f'<td class="n">{_esc(v)}</td>' for v in (reg, _cell(r.get("dense_points")), _cell(r.get("mesh_faces")), seen_text,
                                                               _cell(r.get("seconds")), _cell(r.get("attempts")))]
            row = "".join(f"<td>{c}</td>" for c in cells[:3]) + "".join(cells[3:]) + f'<td class="err">{_esc(_cell(r.get("error")))}</td>'
            out.append(f"<tr>{row}</tr>")
        out.append("</table>")
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        return (
            "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>sfm-face batch: {_esc(self.root.name)}</title><style>{_CSS}</style></head><body>"
            f"<header><h1>sfm-face batch: {_esc(self.root.name)}</h1><p>{_esc(self.root)} &middot; {len(rows)} captures: {_esc(summary)}"
            f"{(' &middot; ' + _esc(title)) if title else ''} &middot; {stamp} &middot; figures in batch.csv</p></header>"
            f"<main>{''.join(out)}</main></body></html>\n"
        )


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _href(capture_id: str) -> str:
    return urllib.parse.quote(capture_id)
