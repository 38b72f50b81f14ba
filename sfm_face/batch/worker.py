"""One capture of a batch, where it runs (a Dask worker, or this process): `sfm-face run`'s pipeline into its workspace.

:func:`run_capture` is the task the batch submits: it takes plain data (the capture's inputs, options
and paths) and returns a JSON-able dict, so nothing of ours is pickled but the reference to this
function. It holds the capture's workspace (its lock: a worker killed mid-capture drops it with its
process, and the retry takes it again and resumes), runs :func:`sfm_face.pipeline.run` as `sfm-face
run` does, writes the workspace's report.html and the batch's thumbnail of the textured mesh, and
returns the figures of its report.json. Every error of the capture is caught here and returned as
one line: one bad capture never stops the batch. Only the death of its process escapes (the
client retries those).

While it runs it tells the client what it does through Dask's structured events
(``Worker.log_event`` on :data:`TOPIC`): ``start`` (with the key of its task, to count attempts) and
``step`` (the progress task a stage opened).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

from sfm_face.errors import SfmFaceError
from sfm_face.progress import Progress, Task
from sfm_face.workspace import Workspace, atomic_path

logger = logging.getLogger(__name__)

#: The Dask event topic of the capture tasks.
TOPIC = "sfm-face-batch"

#: Side in pixels of the textured mesh's thumbnail in OUT/index.html.
THUMBNAIL_PX = 160

#: The stages of report.json, in pipeline order: the ``seconds_<stage>`` columns of batch.csv.
STAGES = ("images", "sync", "keyframes", "masks", "features", "matching", "mapping", "subject", "refine", "scale", "dense", "mesh",
          "texture")


def run_capture(spec: dict[str, Any]) -> dict[str, Any]:
    """Reconstruct one capture into its workspace; never raises for the capture's own faults.

    Args:
        spec: plain data: ``id``; ``inputs`` (paths, as `sfm-face run` takes them); ``workspace`` (its
            folder, OUT/<id>); ``thumbnail`` (the PNG to write, OUT/thumbs/<id>.png); ``options``
            (run options, :data:`~sfm_face.batch.captures.RUN_OPTIONS`); ``config`` (PipelineConfig
            sections); ``source`` (where the capture was read, for messages); ``threads`` (OpenCV
            and numba threads; 0: the Dask worker's thread count, else all cores); ``report_render_size``
            (side of report.html's renders, `sfm-face report --render-size`; default 420).

    Returns:
        JSON-able: ``id``, ``status`` ("done" or "failed"), ``error`` (one line, "" when done),
        ``ran`` (the stages that ran now; [] when every stage was current), ``seconds`` (wall time
        of this attempt), ``peak_rss_mb`` (peak resident memory of this process during the capture),
        ``peak_rss_mb_by_step`` (that peak as each progress step ended), ``host``, ``pid``, and
        ``figures`` (:func:`capture_figures` of its report.json).
    """
    from sfm_face import pipeline
    from sfm_face.batch.captures import pipeline_config
    from sfm_face.report import write_report

    t0 = time.perf_counter()
    cid = str(spec["id"])
    ws = Workspace(spec["workspace"])
    _reset_peak_rss()
    _emit({"event": "start", "id": cid, "key": _task_key(), "pid": os.getpid(), "host": socket.gethostname()})
    progress = _EventProgress(cid)
    render_size = int(spec.get("report_render_size") or 420)
    out: dict[str, Any] = {"id": cid, "status": "failed", "error": "", "ran": [], "host": socket.gethostname(), "pid": os.getpid()}
    try:
        _set_threads(int(spec.get("threads") or 0))
        cfg = pipeline_config(spec.get("options", {}), spec.get("config") or None, where=str(spec.get("source") or cid))
        with ws.lock(), _capture_log(ws):
            try:
                results = pipeline.run(list(spec["inputs"]), ws, cfg, progress=progress)
            except Exception:
                logger.exception("batch: capture %s failed", cid)
                with contextlib.suppress(Exception):  # what ran so far, for the index's link; the error is the capture's
                    write_report(ws, render_size=render_size)
                raise
            out["ran"] = [r.stage for res in results.values() for r in res.runs() if r.ran]
            if out["ran"] or not (ws.root / "report.html").exists():
                write_report(ws, render_size=render_size)
            thumb = spec.get("thumbnail")
            if thumb:
                write_thumbnail(ws, Path(thumb))
        out["status"] = "done"
    except SfmFaceError as exc:
        out["error"] = _one_line(exc)
    except MemoryError:
        out["error"] = "out of memory; give each worker more memory (fewer --workers) or lower the capture's image size"
    except OSError as exc:
        out["error"] = f"{exc.filename or ws.root}: {exc.strerror or exc}; check the path and the free disk space, then run the batch again"
    except Exception as exc:  # noqa: BLE001 - a library's own error must not stop the batch; the traceback is in the workspace's log
        out["error"] = f"{type(exc).__name__}: {_one_line(exc)} (traceback in {ws.logs_dir / 'sfm-face.log'})"
    out["seconds"] = round(time.perf_counter() - t0, 3)
    out["peak_rss_mb"] = _peak_rss_mb()
    out["peak_rss_mb_by_step"] = progress.peaks
    out["figures"] = capture_figures(ws) if ws.root.is_dir() else {}
    return out


def capture_figures(workspace: Workspace) -> dict[str, Any]:
    """The accuracy-free figures of a workspace's report.json that batch.csv shows (None where a stage has not run).

    Returns:
        ``kind`` (videos or photos), ``mode`` (the video mode), ``images``, ``registered_images``,
        ``sparse_points``, ``reprojection_px`` (mean, the model's own), ``dense_points``,
        ``mesh_vertices``, ``mesh_faces``, ``mesh_diagonal`` (model units), ``faces_seen_share``
        (of the textured mesh), ``mm_per_unit`` (millimetres per unit of sparse/0 when the capture's
        scale is known: `run --scale`, docs/scale.md; else None), ``warnings`` (their count), and
        ``seconds_<stage>`` for :data:`STAGES` (the run that made the stage's outputs).
    """
    stages = workspace.read_report().get("stages", {})

    def get(stage: str, key: str) -> Any:
        v = stages.get(stage, {})
        return v.get(key) if isinstance(v, dict) else None

    faces, seen = get("texture", "faces"), get("texture", "faces_seen")
    figures: dict[str, Any] = {
        "kind": "videos" if "sync" in stages else ("photos" if stages else None),
        "mode": get("pipeline", "mode"),
        "images": get("mapping", "images"),
        "registered_images": get("mapping", "registered_images"),
        "sparse_points": get("mapping", "points"),
        "reprojection_px": _round(get("mapping", "mean_reprojection_error_px"), 4),
        "dense_points": get("dense", "points"),
        "mesh_vertices": get("mesh", "vertices"),
        "mesh_faces": get("mesh", "triangles"),
        "mesh_diagonal": _round(get("mesh", "diagonal"), 4),
        "faces_seen_share": _round(seen / faces, 4) if isinstance(faces, int) and faces and isinstance(seen, int) else None,
        "mm_per_unit": _round(get("scale", "mm_per_unit"), 6),
        "warnings": sum(len(v["warnings"]) for v in stages.values() if isinstance(v, dict) and isinstance(v.get("warnings"), list)),
    }
    for s in STAGES:
        figures[f"seconds_{s}"] = get(s, "seconds")
    return figures


def write_thumbnail(workspace: Workspace, path: Path, *, size: int = THUMBNAIL_PX) -> Path | None:
    """A ``size`` px render of the textured mesh from between the phones, at ``path`` (PNG); None without a textured mesh.

    The view of report.html's first render of it (the mesh taken back from the model frame of
    orientation.json to sparse/0's, where the phones are). Rendered again only when the textured
    mesh is newer than ``path``.
    """

    from sfm_face import viz

    art = viz.find_artifacts(workspace)
    if art.textured is None:
        return None
    if path.exists() and path.stat().st_mtime_ns >= art.textured.stat().st_mtime_ns:
        return path
    mesh = viz.load_mesh(art.textured, workspace)  # in sparse/0's frame, where the cameras it is rendered from are
    if mesh is None:
        return None
    scene = viz.load_sparse(art.sparse) if art.sparse is not None else None
    _, image = viz.mesh_renders(mesh, scene, size=size, use_colours=True)[0]
    with atomic_path(path, suffix=".png") as tmp:
        tmp.write_bytes(viz.image_to_png(image))
    return path


#: What a worker imports in its main thread when it starts (:class:`MainThreadImports`): the libraries of `sfm-face run`.
MAIN_THREAD_IMPORTS = ("sfm_face.pipeline", "sfm_face.capture.sync", "sfm_face.capture.keyframes", "sfm_face.capture.masks",
                       "sfm_face.sparse", "sfm_face.subject", "sfm_face.dense", "sfm_face.surface.stage", "sfm_face.texture.stage",
                       "sfm_face.report", "sfm_face.viz", "pycolmap", "open3d", "pymeshlab")


class MainThreadImports(WorkerPlugin):  # type: ignore[misc]
    """A Dask worker plugin: the libraries of the pipeline imported in the worker's main thread as it starts.

    Tasks run in the worker's thread pool, and a library first loaded there can break the process at
    exit: pymeshlab imported first in another thread aborts the worker when it exits (glibc's
    ``malloc_consolidate(): unaligned fastbin chunk detected`` in the destructor of its static
    colour-map table), and pycolmap's failure handler then hangs it, so every LocalCluster shut down
    with a native stack and waited for its nannies to kill the workers. `sfm-face run` loads them in
    its main thread; so does a worker with this plugin (the client registers it; workers that join
    or restart later run it too).
    """

    name = "sfm-face-main-thread-imports"

    def setup(self, worker: Any) -> None:
        import importlib

        import sfm_face  # noqa: F401  (OpenCV before pycolmap, see sfm_face/__init__.py)

        for module in MAIN_THREAD_IMPORTS:
            importlib.import_module(module)



class _EventProgress(Progress):
    """The pipeline's progress as Dask events (one per step), and the peak memory as each step ends."""

    def __init__(self, capture_id: str) -> None:
        self.capture_id = capture_id
        self.peaks: dict[str, float | None] = {}  # step description -> peak RSS (MB) of the process when it ended

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
        _emit({"event": "step", "id": self.capture_id, "key": _task_key(), "step": description})
        yield Task()
        self.peaks[description] = _peak_rss_mb()


@contextlib.contextmanager
def _capture_log(workspace: Workspace) -> Iterator[None]:
    """The capture's log into WS/logs/sfm-face.log, as `sfm-face run` writes it, and nowhere else while it runs.

    The task is the capture's entry point, as the CLI is a run's: it is the one that routes the
    ``sfm_face`` logger (to the workspace, not to the worker's stderr, which is the batch's terminal).
    """
    log = logging.getLogger("sfm_face")
    workspace.logs_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(workspace.logs_dir / "sfm-face.log", encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    level, propagate = log.level, log.propagate
    log.setLevel(logging.DEBUG)
    log.propagate = False
    log.addHandler(handler)
    try:
        yield
    finally:
        log.removeHandler(handler)
        handler.close()
        log.setLevel(level)
        log.propagate = propagate


def _set_threads(threads: int) -> None:
    """OpenCV's and numba's thread counts for this capture: ``threads``, else the Dask worker's, else every core.

    No config changes (the stages' hashes hold FeatureConfig.num_threads: a batch rerun with another
    worker count must find the stages current); results do not depend on these counts.
    """
    if threads <= 0:
        try:
            from distributed import get_worker

            threads = int(get_worker().state.nthreads)
        except (ImportError, ValueError):
            threads = os.cpu_count() or 1
    import cv2
    import numba

    cv2.setNumThreads(threads)
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def _emit(msg: dict[str, Any]) -> None:
    """A structured event to the batch's client (nothing outside a Dask worker)."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return
    worker.log_event(TOPIC, msg)


def _task_key() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().get_current_task())
    except (ImportError, ValueError):
        return ""


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:500] if text else type(exc).__name__


def _round(value: Any, digits: int) -> Any:
    return round(float(value), digits) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _reset_peak_rss() -> bool:
    """Start this process's peak-memory count afresh (Linux: ``/proc/self/clear_refs`` 5 resets VmHWM); False where it cannot."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process in MB: VmHWM (since :func:`_reset_peak_rss`), else getrusage's maximum."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    try:
        import resource
    except ImportError:  # Windows
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)
