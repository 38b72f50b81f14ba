"""The on-disk workspace: every artifact path of every stage comes from here.

The sparse part is a plain COLMAP workspace (``images/``, ``database.db``, ``sparse/N/``) so that
COLMAP opens it directly (gaussian-splatting and nerfstudio read the undistorted copy of `sfm-face export`). The layout is documented in
``docs/workspace.md``. Stage bookkeeping lives in ``manifests/<stage>.json`` (config hash, format
version, outputs) and the per-stage figures in ``report.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sfm_face.config import config_hash
from sfm_face.errors import InputError, WorkspaceBusyError

logger = logging.getLogger(__name__)

#: Bumped when the layout or a file format changes; a mismatch reruns the stage.
FORMAT_VERSION = 2


class Workspace:
    """A reconstruction workspace rooted at ``root``.

    Layout (see docs/workspace.md)::

        root/
          images/            the images used (symlinks to the inputs, or copies; upright PNGs of rotated/HEIF photos)
          images.json        the upright PNG copies in images/ and their sources (EXIF orientation applied, HEIF)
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
          fit/               fitted.obj (+ .mtl, .png): the template fitted to the mesh; fit.json (`fit`, docs/fit.md)
          dense/instants/    frame_NNNN.ply (+ .json): each rig instant's own dense cloud, its phones only (`fit --frames`)
          fit/frames/        frame_NNNN.obj: the fit tracked to each instant, one topology; frames.json; fit/animation.glb
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser().absolute()

    # -- paths ---------------------------------------------------------------------------------
    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def images_record_path(self) -> Path:
        """``images.json``: which files of images/ are upright PNG copies, of which photo, with what orientation (stage `images`)."""
        return self.root / "images.json"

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

    @property
    def sync_path(self) -> Path:
        """``sync.json``: the videos' time offsets (`sync`)."""
        return self.root / "sync.json"

    @property
    def keyframes_path(self) -> Path:
        """``keyframes.json``: the chosen instants and each phone's frames (`keyframes`)."""
        return self.root / "keyframes.json"

    @property
    def dense_points_path(self) -> Path:
        """``dense/points.ply``: the oriented coloured cloud (`dense`)."""
        return self.root / "dense" / "points.ply"

    @property
    def mesh_dir(self) -> Path:
        return self.root / "mesh"

    def mesh_path(self, depth: int) -> Path:
        """``mesh/poisson_d{depth}.ply`` (`mesh`)."""
        return self.mesh_dir / f"poisson_d{depth}.ply"

    @property
    def texture_dir(self) -> Path:
        """``texture/``: model.obj + .mtl + .png, model.glb and model.ply (`texture`)."""
        return self.root / "texture"

    @property
    def fit_dir(self) -> Path:
        """``fit/``: fitted.obj (+ .mtl + .png when textured) and fit.json (`fit`; docs/fit.md)."""
        return self.root / "fit"

    @property
    def fitted_mesh_path(self) -> Path:
        """``fit/fitted.obj``: the template fitted to the mesh, the template's topology (`fit`)."""
        return self.fit_dir / "fitted.obj"

    @property
    def fit_json_path(self) -> Path:
        """``fit/fit.json``: per-vertex distance to the scan, landmark residuals, the fit's figures (`fit`)."""
        return self.fit_dir / "fit.json"

    @property
    def instant_clouds_dir(self) -> Path:
        """``dense/instants/``: one dense cloud per rig instant, from that instant's phones only (`fit --frames`; docs/fit.md)."""
        return self.root / "dense" / "instants"

    def instant_cloud_path(self, instant: str) -> Path:
        """``dense/instants/frame_NNNN.ply``: the cloud of the instant ``frame_NNNN.png`` (COLMAP's frame, like dense/points.ply)."""
        return self.instant_clouds_dir / f"{Path(instant).stem}.ply"

    @property
    def fit_frames_dir(self) -> Path:
        """``fit/frames/``: frame_NNNN.obj per instant (the fitted template tracked, one topology) and frames.json (`fit --frames`)."""
        return self.fit_dir / "frames"

    def fit_frame_path(self, instant: str) -> Path:
        """``fit/frames/frame_NNNN.obj``: the fitted template at the instant ``frame_NNNN.png`` (model frame)."""
        return self.fit_frames_dir / f"{Path(instant).stem}.obj"

    @property
    def fit_animation_path(self) -> Path:
        """``fit/animation.glb``: the tracked frames as one glTF 2.0 mesh with a morph target per frame (`fit --frames`)."""
        return self.fit_dir / "animation.glb"

    @property
    def orientation_path(self) -> Path:
        """``orientation.json``: the similarity ``model_from_colmap`` of mesh/ and texture/ (`mesh`; sfm_face.geometry.frame)."""
        return self.root / "orientation.json"

    @property
    def scale_path(self) -> Path:
        """``scale.json``: millimetres per COLMAP unit, its source and uncertainty (``--scale``; read by `mesh`)."""
        return self.root / "scale.json"

    @staticmethod
    def phone_name(index: int) -> str:
        """The folder of the ``index``-th video (0-based) in the rig layout: ``phone1``, ``phone2``, ..."""
        return f"phone{index + 1}"

    def read_sparse_model(self, index: int = 0, *, min_registered: int = 0, needed_by: str = "") -> Any:
        """``sparse/<index>`` as a ``pycolmap.Reconstruction``: the one reader of the workspace's model.

        Raises:
            InputError: no workspace, no model, an unreadable model.
            ReconstructionError: fewer than ``min_registered`` registered images (``needed_by`` names who needs them).
        """
        import pycolmap

        from sfm_face.errors import ReconstructionError

        self.require()
        model_dir = self.sparse_model_dir(index)
        if not all((model_dir / f).exists() for f in ("cameras.bin", "images.bin", "points3D.bin")) and not (model_dir / "images.txt").exists():
            raise InputError(f"{model_dir}: no sparse model; run `sfm-face sparse IMAGES -o {self.root}` first")
        try:
            rec = pycolmap.Reconstruction(str(model_dir))
        except Exception as exc:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
            raise InputError(f"{model_dir}: unreadable sparse model ({exc}); rerun `sfm-face sparse --overwrite`") from None
        registered = sum(1 for im in rec.images.values() if im.has_pose)
        if registered < min_registered:
            raise ReconstructionError(
                f"{model_dir}: {registered} registered image(s), {needed_by or 'this stage'} needs at least {min_registered}; "
                "add overlapping photos and rerun sparse"
            )
        return rec

    def features_path(self, image_name: str) -> Path:
        return self.features_dir / f"{image_name}.npz"

    def mask_path(self, image_name: str) -> Path:
        return self.masks_dir / f"{image_name}.png"

    def manifest_path(self, stage: str) -> Path:
        return self.manifests_dir / f"{stage}.json"

    # -- one run at a time ----------------------------------------------------------------------
    @property
    def lock_path(self) -> Path:
        return self.root / ".sfm-face.lock"

    def acquire(self) -> Workspace:
        """Hold the workspace for this process (re-entrant) until :meth:`release` or the process ends.

        Then removes what an interrupted run left: hidden ``.*.tmp*`` files and folders of
        :func:`atomic_path` / :func:`atomic_dir` (nobody else can be writing them now).

        Raises:
            WorkspaceBusyError: another process holds it.
        """
        key = str(self.root)
        held = _LOCKS.get(key)
        if held is not None:
            _LOCKS[key] = (held[0], held[1] + 1)
            return self
        self.create()
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        if not try_lock(fd):
            try:
                other = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            finally:
                os.close(fd)
            raise WorkspaceBusyError(f"{self.root}: the workspace is in use by {other}; wait for it to finish, or give another folder")
        os.ftruncate(fd, 0)
        os.write(fd, f"sfm-face (pid {os.getpid()})".encode())
        _LOCKS[key] = (fd, 1)
        self.remove_leftovers()
        return self

    def release(self) -> None:
        key = str(self.root)
        held = _LOCKS.get(key)
        if held is None:
            return
        if held[1] > 1:
            _LOCKS[key] = (held[0], held[1] - 1)
            return
        del _LOCKS[key]
        os.close(held[0])  # closing the descriptor drops the lock

    @contextlib.contextmanager
    def lock(self) -> Iterator[Workspace]:
        """``with workspace.lock():`` hold the workspace for the block (see :meth:`acquire`)."""
        self.acquire()
        try:
            yield self
        finally:
            self.release()

    def remove_leftovers(self) -> list[Path]:
        """Delete the temporaries an interrupted run left in the workspace (hidden ``.*.tmp*`` and ``.*.old``); returns them."""
        gone: list[Path] = []
        for dirpath, dirnames, filenames in os.walk(self.root):
            for name in list(dirnames) + filenames:
                if not (name.startswith(".") and (".tmp" in name or name.endswith(".old"))):
                    continue
                p = Path(dirpath) / name
                if name in dirnames and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                    dirnames.remove(name)  # not walked into
                else:
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
                gone.append(p)
        if gone:
            logger.info("removed %d leftover(s) of an interrupted run: %s", len(gone), ", ".join(self.rel(p) for p in gone[:5]))
        return gone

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

    # -- stages: lineage, resume, records -------------------------------------------------------
    def rel(self, path: Path) -> str:
        """``path`` relative to the workspace (POSIX) when inside it, else its absolute path: the key of a manifest entry."""
        path = Path(path).absolute()
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def resolve(self, key: str) -> Path:
        """The path of a manifest key (the inverse of :meth:`rel`)."""
        p = Path(key)
        return p if p.is_absolute() else self.root / p

    def read_manifest(self, stage: str) -> dict[str, Any]:
        """``manifests/<stage>.json`` ({} when absent or of another format version)."""
        data = self.read_json(self.manifest_path(stage)) or {}
        return data if data.get("format_version") == FORMAT_VERSION else {}

    def stage(self, name: str, *config: Any, inputs: Sequence[Path] = (), after: Sequence[str] = (), outputs: Sequence[Path] = (),
              updates: Sequence[Path] = (), overwrite: bool = False) -> StageRun:
        """Open a run of stage ``name``: is it current, and the record it leaves when it finishes (docs/workspace.md).

        The stage is current, and its body can be skipped, when its manifest holds the same config hash
        (of ``config``: configs, format numbers, anything that changes the result), every output is
        the file it wrote (content digest) and its lineage holds: every path in ``inputs`` has the
        content it had, and every stage in ``after`` is itself current in lineage and produced the
        outputs this stage was made from.

        Args:
            inputs: files or folders whose content the stage reads (inside or outside the workspace).
            after: upstream stages whose outputs it reads; a stage of them that never ran is recorded
                as absent; one whose own inputs changed since raises (run it first).
            outputs: what it writes.
            updates: paths of an upstream stage that it rewrites in place (refine: ``sparse/0``); the
                upstream stays current while the rewrite is this stage's.
        Raises:
            InputError: an upstream stage in ``after`` is out of date or its outputs were changed.
        """
        for up in after:
            problem = self.lineage_problem(up) if self.read_manifest(up) else None
            if problem is not None:
                raise InputError(f"{self.root}: `{name}` needs `{up}`, but {problem}; run `{stage_command(up, self.root)}` first "
                                 f"(or `sfm-face run`, which reruns what is out of date)")
        record = {
            "inputs": {self.rel(p): self.digest(p) for p in inputs},
            "after": {up: self.read_manifest(up).get("outputs") for up in after},
        }
        digest = _hash_parts(config)
        manifest = self.read_manifest(name)
        before: dict[str, str | None] = {}
        for p in updates:  # a rerun rewrites what it rewrote before: the chain keeps its first link
            key, now = self.rel(p), self.digest(p)
            previous = manifest.get("updates", {}).get(key)
            before[key] = previous[0] if previous and previous[1] == now else now
        current = False
        if not overwrite:
            current = (manifest.get("config_hash") == digest and manifest.get("inputs") == record["inputs"]
                       and manifest.get("after") == record["after"] and self.lineage_problem(name) is None
                       and all(self.rel(p) in manifest.get("outputs", {}) for p in outputs))
        run = StageRun(workspace=self, name=name, config_hash=digest, record=record, outputs=list(outputs),
                       updates=before, current=current)
        if current:
            logger.info("%s: up to date, skipped", name)
            report = self.read_report()
            if name in report.get("stages", {}):
                report["stages"][name]["up_to_date"] = True
                self.write_json(self.report_path, report)
        return run

    def lineage_problem(self, stage: str, _seen: frozenset[str] = frozenset()) -> str | None:
        """Why ``stage``'s outputs cannot be trusted (never ran, changed, made from inputs since replaced), or None."""
        manifest = self.read_manifest(stage)
        if not manifest:
            return f"`{stage}` has not run in this workspace"
        for key, recorded in manifest.get("outputs", {}).items():
            if not self._output_intact(key, recorded):
                return f"{key} is not the file `{stage}` wrote (missing, truncated or replaced)"
        for key, recorded in manifest.get("inputs", {}).items():
            if self.digest(self.resolve(key)) != recorded:
                return f"{key} changed since `{stage}` ran"
        for up, outs in manifest.get("after", {}).items():
            if up in _seen:
                continue
            if outs is None:
                if self.read_manifest(up):
                    return f"`{up}` ran after `{stage}`"
                continue
            if self.read_manifest(up).get("outputs") != outs:
                return f"`{up}` was run again after `{stage}`"
            problem = self.lineage_problem(up, _seen | {stage})
            if problem is not None:
                return problem
        return None

    def _output_intact(self, key: str, recorded: str | None) -> bool:
        """``key`` holds what was recorded, or what a later stage that rewrote it in place (``updates``) left there."""
        current = self.digest(self.resolve(key))
        if current is None:
            return False
        seen = {recorded}
        while current not in seen:
            nxt = None
            for m in self.manifests_dir.glob("*.json"):
                before_after = (self.read_json(m) or {}).get("updates", {}).get(key)
                if before_after and before_after[0] in seen and before_after[1] not in seen:
                    nxt = before_after[1]
                    break
            if nxt is None:
                return False
            seen.add(nxt)
        return True

    def digest(self, path: Path) -> str | None:
        """Content digest (SHA-256) of a file, or of a folder's files (hidden temporaries left out); None when absent."""
        path = Path(path)
        if path.is_file():
            return _file_digest(path)
        if not path.is_dir():
            return None
        h = hashlib.sha256()
        for p in sorted(path.rglob("*")):
            rel = p.relative_to(path)
            if any(part.startswith(".") for part in rel.parts) or not p.is_file():
                continue
            h.update(rel.as_posix().encode() + b"\0" + _file_digest(p).encode() + b"\0")
        return h.hexdigest()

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


#: Workspaces this process holds: root -> (lock file descriptor, depth).
_LOCKS: dict[str, tuple[int, int]] = {}


def try_lock(fd: int) -> bool:
    """An exclusive, non-blocking lock on an open file (flock; msvcrt on Windows).

    Public: the workspace lock and batch's ``OUT/batch.lock`` both take it; False when another process holds it.
    """
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)  # type: ignore[attr-defined]
        except OSError:
            return False
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


#: The process's umask: our temporaries (mkstemp: 0600, mkdtemp: 0700) get the modes a plain open would.
_UMASK = os.umask(0)
os.umask(_UMASK)


#: The command that (re)makes a stage's outputs, for the messages of :meth:`Workspace.stage`.
_STAGE_COMMANDS = {
    "sync": "sfm-face sync VIDEOS -o WS", "keyframes": "sfm-face keyframes VIDEOS -o WS", "masks": "sfm-face masks WS",
    "features": "sfm-face sparse IMAGES -o WS", "matching": "sfm-face sparse IMAGES -o WS", "mapping": "sfm-face sparse IMAGES -o WS",
    "subject": "sfm-face sparse IMAGES -o WS", "refine": "sfm-face sparse IMAGES -o WS", "dense": "sfm-face dense WS",
    "mesh": "sfm-face mesh WS", "texture": "sfm-face texture WS", "scale": "sfm-face scale WS SPEC",
    "instants": "sfm-face fit WS --frames", "frames": "sfm-face fit WS --frames",
}


def stage_command(stage: str, root: Path | None = None) -> str:
    """The command a user runs to redo ``stage`` (IMAGES, VIDEOS are placeholders; WS is ``root`` when given)."""
    command = _STAGE_COMMANDS.get(stage, f"sfm-face {stage} WS")
    return command.replace("WS", str(root)) if root is not None else command


def _hash_parts(parts: Sequence[Any]) -> str:
    return config_hash(*parts)


#: (path, size, mtime_ns, inode) -> SHA-256 of the content: a file is read once per process while unchanged.
_DIGESTS: dict[tuple[str, int, int, int], str] = {}


def _file_digest(path: Path) -> str:
    st = path.stat()
    key = (str(path.absolute()), st.st_size, st.st_mtime_ns, st.st_ino)
    cached = _DIGESTS.get(key)
    if cached is None:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        cached = _DIGESTS[key] = h.hexdigest()
    return cached


@dataclasses.dataclass(frozen=True, kw_only=True)
class StageResult:
    """What a stage gives back to its caller: its main output, its figures, and whether it ran.

    The figures are the ones the run recorded in report.json (report.json is the record; this is
    how the next stage, the pipeline and the CLI get them). An up-to-date stage returns the figures
    of the run that made its outputs, with ``ran`` False.
    """

    stage: str  # the stage's name (report.json's key, manifests/<stage>.json)
    path: Path  # its main output (dense/points.ply, sparse/0, texture/model.obj, ...)
    figures: dict[str, Any]  # its figures: seconds, counts, warnings (those of report.json's stage entry)
    ran: bool  # True: the stage did its work now; False: its outputs were current and it did nothing
    parts: dict[str, StageResult] = dataclasses.field(default_factory=dict)  # stages run inside it (sparse: features, matching)

    @property
    def seconds(self) -> float | None:
        """Seconds of the run (of the recorded run when up to date), or None when not recorded."""
        v = self.figures.get("seconds")
        return float(v) if isinstance(v, int | float) else None

    @property
    def warnings(self) -> list[str]:
        """The run's warning lines (report.json's Warnings box)."""
        return [str(w) for w in self.figures.get("warnings", [])]

    def runs(self) -> list[StageResult]:
        """The stages run inside this one (``parts``), then this one: every result it stands for."""
        return [*self.parts.values(), self]


@dataclasses.dataclass(kw_only=True)
class StageRun:
    """One run of a stage, from :meth:`Workspace.stage`: ``current`` says to skip; :meth:`done` records a finished run."""

    workspace: Workspace  # the workspace the stage writes
    name: str  # the stage's name (manifests/<name>.json, report.json's key)
    config_hash: str  # hash of the config and format numbers the stage runs with
    record: dict[str, Any]  # the lineage: digests of the inputs and the upstream stages' outputs
    outputs: list[Path]  # what the stage writes
    updates: dict[str, str | None]  # upstream outputs it rewrites in place: key -> digest before the run
    current: bool  # outputs are current: the caller skips its work
    started: float = dataclasses.field(default_factory=time.perf_counter)  # perf_counter at the start

    def skipped(self, path: Path | None = None) -> StageResult:
        """The result of a current stage that did nothing: ``path`` (default: its main output) and the recorded figures."""
        figures = self.workspace.read_report().get("stages", {}).get(self.name, {})
        return StageResult(stage=self.name, path=self._main_path(path), figures=dict(figures), ran=False)

    def done(self, figures: dict[str, Any] | None = None, *, path: Path | None = None, extra: dict[str, Any] | None = None) -> StageResult:
        """Record the finished run: figures (``seconds`` added when absent) into report.json, then the manifest.

        Returns:
            The stage's result: ``path`` (default: its first output, else what it rewrites in place) and the figures recorded.
        Raises:
            InputError: an output is missing (a write that failed without saying so).
        """
        ws = self.workspace
        outputs: dict[str, str | None] = {}
        for p in self.outputs:
            d = ws.digest(p)
            if d is None:
                raise InputError(f"{p}: `{self.name}` finished but its output is missing; check free disk space and rerun")
            outputs[ws.rel(p)] = d
        if figures is not None:
            figures = {"seconds": round(time.perf_counter() - self.started, 3), **figures, "up_to_date": False}
            ws.update_report(self.name, figures)
        manifest: dict[str, Any] = {
            "stage": self.name,
            "config_hash": self.config_hash,
            "format_version": FORMAT_VERSION,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **self.record,
            "outputs": outputs,
            "updates": {k: [before, ws.digest(ws.resolve(k))] for k, before in self.updates.items()},
        }
        if extra:
            manifest.update(extra)
        ws.write_json(ws.manifest_path(self.name), manifest)
        return StageResult(stage=self.name, path=self._main_path(path), figures=dict(figures or {}), ran=True)

    def _main_path(self, path: Path | None) -> Path:
        """``path``, else the first output, else the first path rewritten in place, else the workspace."""
        if path is not None:
            return path
        if self.outputs:
            return self.outputs[0]
        return self.workspace.resolve(next(iter(self.updates))) if self.updates else self.workspace.root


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
        try:
            yield tmp
        except OSError as exc:  # name the file the user knows, not our temporary
            if exc.filename is None or str(exc.filename) == str(tmp):
                raise OSError(exc.errno, exc.strerror, str(path)) from None
            raise
        if not tmp.exists():
            raise InputError(f"{path}: the write left no file; check free disk space and rerun")
        os.chmod(tmp, 0o666 & ~_UMASK)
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
        os.chmod(tmp, 0o777 & ~_UMASK)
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
