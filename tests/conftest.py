"""Shared fixtures: paths to ../shared/data (skipped cleanly when absent) and tiny image folders."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

# Idle OpenMP threads sleep instead of spinning (GNU OpenMP, bundled by pycolmap and pymeshlab, spins at every barrier by
# default). The suite keeps both cores busy with its two processes, so a spinning thread burns the other process's core:
# test_surface.py took 13.3 s of CPU against 17-21 s (pymeshlab's 2-thread Poisson: 0.8-1.0 s against 3-12 s). The results
# do not change (only how idle threads wait); set before any library loads libgomp, here and in every subprocess.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# NumPy's OpenBLAS (its own pthreads, not OpenMP: the policy above does not reach them) on one thread, for the same
# reason: its idle threads spin too. The faults capture's `sfm-face run` (every stage, 480x270): 21.2-22.4 s of CPU
# against 19.0-19.3 s (alternated, load 5-7), its cloud, mesh and texture byte-identical. Set before numpy loads it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
#: Parameters of one camera of every COLMAP model with an OpenCV equivalent (640x480, distortion where the model has it).
COLMAP_MODELS = {
    "SIMPLE_PINHOLE": [520.0, 330.2, 241.7],
    "PINHOLE": [520.0, 515.0, 330.2, 241.7],
    "SIMPLE_RADIAL": [520.0, 330.2, 241.7, -0.08],
    "RADIAL": [520.0, 330.2, 241.7, -0.08, 0.02],
    "OPENCV": [520.0, 515.0, 330.2, 241.7, -0.08, 0.02, 0.001, -0.0015],
    "FULL_OPENCV": [520.0, 515.0, 330.2, 241.7, -0.08, 0.02, 0.001, -0.0015, 0.003, 0.01, -0.004, 0.002],
}


def shared_dataset(name: str) -> Path:
    """Path of a dataset in ../shared/data, or skip the test when it is not there."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} not available")
    return path


def shared_build(tmp_path_factory: pytest.TempPathFactory, name: str, build: Callable[[Path], object], done: str) -> Path:
    """``<basetemp>/name``, built once per test session by ``build(folder)`` (finished when ``folder/done`` exists).

    Under pytest-xdist (``make test`` runs ``-n 2``) every worker has its own basetemp: the build is then made
    once in their common parent, under a lock (flock) that makes the other worker wait for it, and each
    worker gets its own copy (tests may write into their workspace: the copies keep workers apart).
    """
    local = tmp_path_factory.getbasetemp() / name
    if (local / done).exists():
        return local
    try:
        import fcntl
    except ImportError:  # Windows: no flock; each xdist worker builds its own
        fcntl = None  # type: ignore[assignment]
    if fcntl is None or not os.environ.get("PYTEST_XDIST_WORKER"):
        build(local)
        return local
    shared = tmp_path_factory.getbasetemp().parent / name
    with open(shared.with_name(f"{name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (shared / done).exists():
            shutil.rmtree(shared, ignore_errors=True)
            build(shared)
    shutil.copytree(shared, local, symlinks=True)
    return local


@pytest.fixture(scope="session")
def temple_sparse_ring() -> Path:
    return shared_dataset("middlebury_templeSparseRing")


@pytest.fixture(scope="session")
def kermit() -> Path:
    return shared_dataset("bundler_kermit")


@pytest.fixture(scope="session")
def temple_sparse_workspace(temple_sparse_ring: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One sparse run on the 16 templeSparseRing views, shared by the tests that read its outputs."""
    from sfm_face import sparse
    from sfm_face.config import SparseConfig
    from sfm_face.workspace import Workspace

    return shared_build(tmp_path_factory, "temple_ws", lambda root: sparse.run(temple_sparse_ring, Workspace(root), SparseConfig()),
                        "sparse/0/points3D.bin")


#: The file of :func:`demo_sparse_build`'s folder with the CLI's exit code and output (written last: the build is whole).
DEMO_CLI_RESULT = "cli.json"


def demo_sparse_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``sfm-face demo -o WS --until sparse`` run once per test session (typer's CliRunner), shared by the tests that read
    the demo's sparse workspace or its capture (tests/test_sparse_synthetic.py, test_texture.py, test_inputs_phone.py,
    and test_viz.py's workspace, read by test_report, test_notebooks, test_fit and test_frame): ``FOLDER/ws`` is the
    workspace, ``FOLDER/cli.json`` the command's ``exit_code`` and ``output``. Tests that write into the workspace work
    on a copy of it."""
    import json

    def build(root: Path) -> None:
        from typer.testing import CliRunner

        from sfm_face.cli import app

        root.mkdir(parents=True, exist_ok=True)
        result = CliRunner().invoke(app, ["demo", "-o", str(root / "ws"), "--until", "sparse"])
        (root / DEMO_CLI_RESULT).write_text(json.dumps({"exit_code": result.exit_code, "output": result.output}))

    return shared_build(tmp_path_factory, "demo_sparse", build, DEMO_CLI_RESULT)


@pytest.fixture(scope="session")
def demo_sparse(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of :func:`demo_sparse_build` (``ws/``, ``cli.json``)."""
    return demo_sparse_build(tmp_path_factory)


@pytest.fixture(scope="session")
def head_stills_480(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's capture at 480x270 (the procedural head, 4 phones on a 90 degree arc), rendered once per test session:
    the small capture of tests/test_faults.py and tests/test_batch.py (``images/``, ``gt/``; read only: copy to write).
    2,000 ground-truth surface samples (``gt/visibility.npz``): the images do not depend on them, and no test scores
    against them."""
    import dataclasses

    from sfm_face.demo import DemoConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import render_stills

    def build(root: Path) -> None:
        cfg = DemoConfig().stills
        cfg = dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, width=480, height=270), num_surface_samples=2000)
        render_stills(make_sample_head(root / "head"), root / "capture", cfg)
        (root / "done").write_text("")

    return shared_build(tmp_path_factory, "head_stills_480", build, "done") / "capture"


def textured_image(seed: int, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """A random blob texture (uint8 BGR), full of features."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    noise = rng.integers(0, 40, (h, w, 3), dtype=np.uint8)
    return cv2.add(img, noise)


#: The longest test files (an idle 2-core machine: about 3, 2.5, 1.5 and 1 min; test_batch.py and test_dense_spot.py
#: about 1 min each beside the other process), scheduled first so that pytest-xdist's two workers (``--dist loadfile``:
#: a file stays on one worker) finish at about the same time.
HEAVY_FIRST = ("test_rig.py", "test_capture.py", "test_faults.py", "test_batch.py", "test_pose2sim_registration.py",
               "test_dense_spot.py", "test_pipeline.py")


def pytest_configure(config: pytest.Config) -> None:
    # pytest-xdist (3.x) reorders the files by their number of tests unless told not to (--no-loadscope-reorder): that
    # put the long files of one or two tests (test_pose2sim_registration.py, test_dense_spot.py) last, one process
    # running them while the other had finished. Keep HEAVY_FIRST's order.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return HEAVY_FIRST.index(name) if name in HEAVY_FIRST else len(HEAVY_FIRST)

    items.sort(key=rank)  # stable: the order inside a file, and of the other files, is kept
