"""The on-disk workspace: every artifact path of every stage comes from here.

The sparse part is a plain COLMAP workspace (``images/``, ``database.db``, ``sparse/N/``) so that
COLMAP, nerfstudio and gaussian-splatting tools open it directly. The layout is documented in
``docs/workspace.md``. Stage bookkeeping lives in ``manifests/<stage>.json`` (config hash, format
version, outputs) and the per-stage figures in ``report.json``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)

#: Bumped when the layout or a file format changes; a mismatch reruns the stage.
FORMAT_VERSION = 1


class Workspace:
    """A reconstruction workspace rooted at ``root``.

    Layout (see docs/workspace.md)::

        root/
          images/            the images used (symlinks to the inputs, or copies)
          image_list.txt     optional: only these images of images/ are used (one name per line)
          masks/             optional per-image masks, COLMAP layout (images/a.png -> masks/a.png.png)
          subject.json       the subject's box in the sparse model's frame, how it was found (`subject` stage)
          features/          <image name>.npz: keypoints and descriptors of each image
          matches.npz        putative and verified matches of every pair
          database.db        COLMAP database: cameras, images, keypoints, matches, two-view geometries
          sparse/0/          the largest model, COLMAP binary (cameras.bin, images.bin, points3D.bin)
          sparse/1/ ...      further models, by decreasing size
          logs/              pycolmap's log and our own
          manifests/         <stage>.json: config hash, format version, timestamps of each stage
          report.json        per stage: wall seconds and the stage's figures
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser().absolute()

    # -- paths ---------------------------------------------------------------------------------
    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def masks_dir(self) -> Path:
        return self.root / "masks"

    @property
    def features_dir(self) -> Path:
        return self.root / "features"

    @property
    def matches_path(self) -> Path:
        return self.root / "matches.npz"

    @property
    def database_path(self) -> Path:
        return self.root / "database.db"

    @property
    def sparse_dir(self) -> Path:
        return self.root / "sparse"

    def sparse_model_dir(self, index: int = 0) -> Path:
        return self.sparse_dir / str(index)

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    @property
    def manifests_dir(self) -> Path:
        return self.root / "manifests"

    @property
    def report_path(self) -> Path:
        return self.root / "report.json"

    @property
    def subject_path(self) -> Path:
        """``subject.json``: the subject's box, how it was found, where its masks came from."""
        return self.root / "subject.json"

    def read_subject(self) -> dict[str, Any]:
        """``subject.json`` ({} when absent)."""
        return self.read_json(self.subject_path) or {}

    def feature_mask_path(self, image_name: str) -> Path | None:
        """The mask that restricts ``image_name``'s features, or None.

        Masks the user gave or the motion masks of videos restrict the features (COLMAP's
        convention); the masks the subject stage made itself do not: the background's features
        register the phones (restricted to the subject, 4-phone Spot came out 0.43 deg off).
        """
        path = self.mask_path(image_name)
        if not path.exists() or self.read_subject().get("masks_source") == "auto":
            return None
        return path

    def features_path(self, image_name: str) -> Path:
        return self.features_dir / f"{image_name}.npz"

    def mask_path(self, image_name: str) -> Path:
        return self.masks_dir / f"{image_name}.png"

    def manifest_path(self, stage: str) -> Path:
        return self.manifests_dir / f"{stage}.json"

    # -- creation ------------------------------------------------------------------------------
    def create(self) -> Workspace:
        """Create the root folder (and parents); refuse a path that is a file."""
        if self.root.exists() and not self.root.is_dir():
            raise InputError(
                f"{self.root}: the workspace path is a file; choose a folder with -o (e.g. {self.root}_ws)"
            )
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            self.logs_dir.mkdir(exist_ok=True)
            self.manifests_dir.mkdir(exist_ok=True)
        except OSError as exc:
            raise InputError(f"{self.root}: cannot create the workspace ({exc.strerror}); choose a writable folder") from None
        return self

    def require(self) -> Workspace:
        """Check that the workspace exists (for stages that read an earlier stage's output)."""
        if not self.root.is_dir():
            raise InputError(f"{self.root}: no such workspace; run `sfm-face sparse IMAGES -o {self.root}` first")
        return self

    @property
    def image_list_path(self) -> Path:
        return self.root / "image_list.txt"

    def image_names(self) -> list[str]:
        """Names (relative POSIX paths) of the images the stages use, sorted.

        All images in ``images/``, or, when ``image_list.txt`` exists (COLMAP's image-list
        convention, one name per line), only those listed.
        """
        if not self.images_dir.is_dir():
            return []
        names = []
        for p in self.images_dir.rglob("*"):
            if (p.is_file() or (p.is_symlink() and p.exists())) and not p.name.startswith("."):
                names.append(p.relative_to(self.images_dir).as_posix())
        if self.image_list_path.exists():
            listed = [ln.strip() for ln in self.image_list_path.read_text(encoding="utf-8").splitlines() if ln.strip()]
            missing = sorted(set(listed) - set(names))
            if missing:
                raise InputError(f"{self.image_list_path}: lists {missing[0]}, which is not in {self.images_dir}; fix or delete the list")
            names = [n for n in names if n in set(listed)]
        return sorted(names)

    def write_image_list(self, names: list[str]) -> None:
        """Restrict the stages to ``names`` (written atomically)."""
        with atomic_path(self.image_list_path) as tmp:
            tmp.write_text("".join(f"{n}\n" for n in sorted(names)), encoding="utf-8")

    def clear_image_list(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.image_list_path.unlink()

    # -- stage manifests -----------------------------------------------------------------------
    def stage_is_current(self, stage: str, config_digest: str, outputs: list[Path]) -> bool:
        """True when ``stage`` ran with the same config hash and format version and its outputs exist."""
        manifest = self.read_json(self.manifest_path(stage))
        if not manifest:
            return False
        if manifest.get("config_hash") != config_digest or manifest.get("format_version") != FORMAT_VERSION:
            return False
        return all(p.exists() for p in outputs)

    def mark_stage_done(self, stage: str, config_digest: str, extra: dict[str, Any] | None = None) -> None:
        manifest = {
            "stage": stage,
            "config_hash": config_digest,
            "format_version": FORMAT_VERSION,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        if extra:
            manifest.update(extra)
        self.write_json(self.manifest_path(stage), manifest)

    def invalidate_stage(self, stage: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.manifest_path(stage).unlink()

    # -- report ----------------------------------------------------------------------------------
    def read_report(self) -> dict[str, Any]:
        return self.read_json(self.report_path) or {}

    def update_report(self, stage: str, figures: dict[str, Any]) -> None:
        """Replace the figures of one stage in ``report.json`` (other stages are kept)."""
        report = self.read_report()
        report.setdefault("stages", {})[stage] = figures
        report["format_version"] = FORMAT_VERSION
        self.write_json(self.report_path, report)

    # -- atomic I/O ------------------------------------------------------------------------------
    @staticmethod
    def read_json(path: Path) -> dict[str, Any] | None:
        try:
            with open(path, encoding="utf-8") as f:
                data = json.load(f)
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError) as exc:
            logger.warning("%s: unreadable (%s); treating as absent", path, exc)
            return None
        return data if isinstance(data, dict) else None

    @staticmethod
    def write_json(path: Path, data: dict[str, Any]) -> None:
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n", encoding="utf-8")

    @staticmethod
    def write_npz(path: Path, **arrays: np.ndarray) -> None:
        """Write arrays to ``path`` atomically (npz, never pickled)."""
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, **arrays)

    @staticmethod
    def read_npz(path: Path) -> dict[str, np.ndarray]:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


@contextlib.contextmanager
def atomic_path(path: Path, *, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    An interrupted or failed write leaves ``path`` as it was (never half-written).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
