"""Faults a real run meets, each once (issue "One owner for the workspace"): the command says what went wrong in one
line, exits non-zero, and loses nothing; a run killed at any point resumes to the outputs of an uninterrupted one.

Every case runs the installed ``sfm-face`` command in a subprocess on a small capture (the demo's sample head at
480x270, 4 phones, rendered once per session: tests/conftest.py ``head_stills_480``; octree depth 6, dense at half size:
``CHEAP``), as a user would; the refused options go through the command's entry point in one process for all of them
(``sfm_each``), checked against the installed command on one of each list. ``scripts/fault_campaign.py`` runs the larger
kill -9 campaign (5 seeded points per stage) whose figures are in docs/workspace.md.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sfm_face.workspace import Workspace

EXE = str(Path(sys.executable).with_name("sfm-face"))
MESH = ["--octree-depth", "6"]
#: The runs' --config: every stage runs (the camera refinement too), on less work (dense at half size, a smaller atlas):
#: these tests are about what a run leaves and says, not its quality.
CHEAP = {"dense": {"level": 1}, "texture": {"texture_size": 512}}


def run_args(tiny: dict[str, object]) -> list[str]:
    """`sfm-face run`'s options in these tests (the config file is written by the ``tiny`` fixture)."""
    return [*MESH, "--config", str(Path(tiny["root"]) / "cheap.json")]  # type: ignore[arg-type]


def sfm(*args: str, timeout: float = 600, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=timeout, **kw)  # type: ignore[call-overload, no-any-return]


def one_line_error(r: subprocess.CompletedProcess[str], code: int, fragment: str) -> None:
    """The fault's contract: exit ``code``, ``error: ...`` naming ``fragment``, no traceback, no native stack."""
    text = (r.stdout + r.stderr).replace("\n", " ")
    assert r.returncode == code, f"exit {r.returncode} (want {code}): {text[-1500:]}"
    assert "Traceback" not in text and "@     0x" not in text, text[-1500:]
    assert "error:" in text and fragment in text, text[-1500:]


def fingerprint(ws: Path, depth: int = 6) -> dict[str, str | None]:
    """What a run leaves, bit for bit: the sparse model, the dense cloud, the mesh (octree ``depth``) and the textured model."""
    w = Workspace(ws)
    keys = ("sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin", "dense/points.ply", f"mesh/poisson_d{depth}.ply",
            "texture/model.obj", "texture/model.png", "texture/model.ply")
    return {k: w.digest(ws / k) for k in keys}


def same(a: dict[str, str | None], b: dict[str, str | None]) -> bool:
    return a == b


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory, head_stills_480: Path) -> dict[str, object]:
    """The capture (the session's, tests/conftest.py), one uninterrupted run of it (its workspace is read, never written,
    by the tests) and its stage times."""
    root = tmp_path_factory.mktemp("faults")
    cap = head_stills_480
    ws = root / "ref"
    (root / "cheap.json").write_text(json.dumps(CHEAP))
    t0 = time.perf_counter()
    r = sfm("run", str(cap / "images"), "-o", str(ws), *MESH, "--config", str(root / "cheap.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    return {"root": root, "images": cap / "images", "ws": ws, "seconds": time.perf_counter() - t0, "fingerprint": fingerprint(ws)}


def copy_ws(tiny: dict[str, object], name: str) -> Path:
    dst = Path(tiny["root"]) / name  # type: ignore[arg-type]
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(tiny["ws"], dst, symlinks=True)  # type: ignore[arg-type]
    return dst


def test_kill_9_anywhere_then_rerun_gives_the_same_outputs(tiny: dict[str, object]) -> None:
    """Two seeded kill points over the run (scripts/fault_campaign.py does 5 per stage); each rerun resumes and ends bit-equal."""
    rng = random.Random(15)
    total = float(tiny["seconds"])  # type: ignore[arg-type]
    for trial in range(2):
        ws = Path(tiny["root"]) / f"kill{trial}"  # type: ignore[arg-type]
        at = rng.uniform(0.15, 0.9) * total
        p = subprocess.Popen([EXE, "run", str(tiny["images"]), "-o", str(ws), *run_args(tiny)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            p.wait(timeout=at)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            p.wait()
        r = sfm("run", str(tiny["images"]), "-o", str(ws), *run_args(tiny))
        assert r.returncode == 0, f"rerun after kill -9 at {at:.1f} s: {r.stdout + r.stderr}"
        assert same(fingerprint(ws), tiny["fingerprint"]), f"kill -9 at {at:.1f} s of {total:.1f} s: the rerun differs"  # type: ignore[arg-type]
        assert not [q for q in ws.rglob(".*") if q.name != ".sfm-face.lock"], "leftovers of the killed run"


def test_stale_lineage_is_named_and_run_redoes_it(tiny: dict[str, object]) -> None:
    """Defect 1: new photos into a finished workspace; mesh and texture refuse the old cloud, `run` redoes what is stale."""
    ws = copy_ws(tiny, "stale")
    three = Path(tiny["root"]) / "three"  # type: ignore[arg-type]
    three.mkdir(exist_ok=True)
    for p in sorted(Path(tiny["images"]).iterdir())[:3]:  # type: ignore[arg-type]
        shutil.copy2(p, three / p.name)
    assert sfm("sparse", str(three), "-o", str(ws)).returncode == 0
    one_line_error(sfm("mesh", str(ws), *MESH), 2, "`mesh` needs `dense`, but sparse/0/")
    one_line_error(sfm("texture", str(ws)), 2, "`texture` needs `mesh`")
    r = sfm("run", str(three), "-o", str(ws), *run_args(tiny))
    assert r.returncode == 0, r.stdout + r.stderr
    report = Workspace(ws).read_report()["stages"]
    assert not any(report[s]["up_to_date"] for s in ("dense", "mesh", "texture")), "stale stages were not redone"
    assert sfm("texture", str(ws)).returncode == 0


def test_two_photos_skip_the_camera_refinement_and_finish_sparse(tiny: dict[str, object]) -> None:
    """Two registered images: the refinement needs 3 camera centres to go back to the mapped frame, so it is skipped
    with its reason (it stopped `sparse` and `run` with an umeyama shape error before)."""
    two = Path(tiny["root"]) / "two"  # type: ignore[arg-type]
    two.mkdir(exist_ok=True)
    for p in sorted(Path(tiny["images"]).iterdir())[1:3]:  # type: ignore[arg-type]
        shutil.copy2(p, two / p.name)
    ws = Path(tiny["root"]) / "two_ws"  # type: ignore[arg-type]
    r = sfm("sparse", str(two), "-o", str(ws))
    assert r.returncode == 0, r.stdout + r.stderr
    report = Workspace(ws).read_report()["stages"]
    assert report["mapping"]["registered_images"] == 2, report["mapping"]
    assert "2 registered images" in report["refine"]["skipped"], report["refine"]


def test_truncated_outputs_are_never_used(tiny: dict[str, object]) -> None:
    """Defect 2: half a cloud is not meshed; a mesh cut to 90% is not textured; the truncated files are named."""
    ws = copy_ws(tiny, "trunc")
    cloud = ws / "dense" / "points.ply"
    mesh = ws / "mesh" / "poisson_d6.ply"
    before = mesh.read_bytes()
    with open(cloud, "r+b") as f:
        f.truncate(cloud.stat().st_size // 2)
    one_line_error(sfm("mesh", str(ws), *MESH), 2, "dense/points.ply is not the file `dense` wrote")
    assert mesh.read_bytes() == before
    one_line_error(sfm("mesh", str(ws), *MESH, "--overwrite"), 2, "dense/points.ply")
    assert mesh.read_bytes() == before
    with open(mesh, "r+b") as f:
        f.truncate(int(mesh.stat().st_size * 0.9))
    one_line_error(sfm("texture", str(ws), "--overwrite"), 2, "mesh/poisson_d6.ply")


def test_a_copied_workspace_reads_its_own_files(tiny: dict[str, object]) -> None:
    """Defect 3: cp -a ws other, remove ws: other textures its own mesh; no manifest names the old folder."""
    a = copy_ws(tiny, "orig")
    b = Path(tiny["root"]) / "copy"  # type: ignore[arg-type]
    shutil.rmtree(b, ignore_errors=True)
    subprocess.run(["cp", "-a", str(a), str(b)], check=True)
    shutil.rmtree(a)
    r = sfm("texture", str(b), "--overwrite")
    assert r.returncode == 0, r.stdout + r.stderr
    assert not [m for m in (b / "manifests").glob("*.json") if str(a) in m.read_text()]
    assert Workspace(b).read_report()["stages"]["texture"]["mesh"] == "mesh/poisson_d6.ply"


def test_a_busy_workspace_is_refused_in_one_line(tiny: dict[str, object]) -> None:
    """Defect 4: while a run holds the workspace, a second command says so (exit 6) and changes nothing."""
    ws = copy_ws(tiny, "busy")
    hold = subprocess.Popen([sys.executable, "-c", f"import time\nfrom sfm_face.workspace import Workspace\nWorkspace({str(ws)!r}).acquire()\n"
                             "print('held', flush=True)\ntime.sleep(120)\n"], stdout=subprocess.PIPE, text=True)
    try:
        assert hold.stdout is not None and hold.stdout.readline().strip() == "held"
        before = sorted(str(p) for p in ws.rglob("*") if "logs" not in p.parts)
        one_line_error(sfm("sparse", str(tiny["images"]), "-o", str(ws)), 6, "is in use by sfm-face (pid")
        one_line_error(sfm("mesh", str(ws), *MESH, "--overwrite"), 6, "is in use")
        assert sorted(str(p) for p in ws.rglob("*") if "logs" not in p.parts) == before
    finally:
        hold.kill()
        hold.wait()
    assert sfm("mesh", str(ws), *MESH).returncode == 0


def _limited_folder(root: Path, size_bytes: int) -> tuple[Path, bool]:
    """A folder on a tmpfs of ``size_bytes`` (True), else a plain folder (False: the caller limits the file size instead)."""
    mnt = root / "small"
    mnt.mkdir(exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(mnt)], capture_output=True)
    return mnt, r.returncode == 0


def test_a_full_disk_gives_one_line_and_keeps_the_old_outputs(tiny: dict[str, object]) -> None:
    """Defect 5, ENOSPC: a tmpfs just large enough for the workspace (or, without mount rights, RLIMIT_FSIZE: EFBIG)."""
    import resource

    root = Path(tiny["root"])  # type: ignore[arg-type]
    files = list(Path(tiny["ws"]).rglob("*"))  # type: ignore[arg-type]
    used = sum(-(-p.stat().st_size // 4096) * 4096 if p.is_file() and not p.is_symlink() else 4096 for p in files)  # tmpfs pages
    mnt, mounted = _limited_folder(root, used + 150_000)  # room for the logs and records, not for a new cloud or mesh
    try:
        ws = mnt / "ws"
        shutil.copytree(tiny["ws"], ws, symlinks=True)  # type: ignore[arg-type]
        limit = None if mounted else (lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000)))
        good = {k: Workspace(ws).digest(ws / k) for k in ("mesh/poisson_d6.ply", "dense/points.ply")}
        for args, fragment in ((["mesh", str(ws), *MESH, "--overwrite"], "mesh"), (["dense", str(ws), "--overwrite"], "dense")):
            r = sfm(*args, preexec_fn=limit)
            want = "disk is full" if mounted else "larger than the system allows"
            one_line_error(r, 6, want)
            assert fragment in r.stderr
        assert {k: Workspace(ws).digest(ws / k) for k in good} == good, "a failed write replaced an output"
        assert not [q for q in ws.rglob(".*") if q.name != ".sfm-face.lock" and q.name.endswith(".tmp")]
    finally:
        if mounted:
            subprocess.run(["umount", str(mnt)], check=False)


def test_read_only_workspace_reads_and_refuses_writes_in_one_line(tiny: dict[str, object]) -> None:
    """Defect 5: a workspace on a read-only file system (or without write permission): `report -o` elsewhere works,
    a stage says the folder is not writable."""
    root = Path(tiny["root"])  # type: ignore[arg-type]
    if os.geteuid() == 0:
        (root / "ro").mkdir(exist_ok=True)
        mnt, mounted = _limited_folder(root / "ro", 64 << 20)
        if not mounted:
            pytest.skip("root without mount rights: no way to make a folder read-only")
        ws = mnt / "ws"
        shutil.copytree(tiny["ws"], ws, symlinks=True)  # type: ignore[arg-type]
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
    else:
        mnt, ws = None, copy_ws(tiny, "ro_ws")
        subprocess.run(["chmod", "-R", "a-w", str(ws)], check=True)
    try:
        r = sfm("report", str(ws), "-o", str(root / "ro_report.html"))
        assert r.returncode == 0, r.stdout + r.stderr
        one_line_error(sfm("mesh", str(ws), *MESH, "--overwrite"), 6, "give a writable")
    finally:
        if mnt is not None:
            subprocess.run(["umount", str(mnt)], check=False)
        else:
            subprocess.run(["chmod", "-R", "u+w", str(ws)], check=False)


def test_brackets_in_a_path_are_printed_as_they_are(tmp_path: Path) -> None:
    """Defect 5: rich markup in a path (`[bold red]`) is text, not style, in the one-line error."""
    odd = tmp_path / "a[bold red]b"
    one_line_error(sfm("mesh", str(odd)), 2, f"{odd}: no such workspace")


def test_sigterm_is_an_interruption_not_a_stack_dump(tiny: dict[str, object]) -> None:
    """Defect 5: SIGTERM during mapping-or-later ends like Ctrl-C (exit 130, one line) and releases the workspace."""
    ws = Path(tiny["root"]) / "term"  # type: ignore[arg-type]
    shutil.rmtree(ws, ignore_errors=True)
    p = subprocess.Popen([EXE, "run", str(tiny["images"]), "-o", str(ws), *run_args(tiny)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not (ws / "manifests" / "matching.json").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=300)
    text = out + err
    assert p.returncode == 130, text[-2000:]
    assert "interrupted" in text and "Traceback" not in text and "@     0x" not in text, text[-2000:]
    assert not (ws / ".sfm-face.lock").exists() or sfm("mesh", str(ws), "-d", "6").returncode != 6  # the lock went with it


BAD_OPTIONS = [
    (["run", "{images}", "-o", "{ws}", "--octree-depth", "0"], "--octree-depth 0"),
    (["run", "{images}", "-o", "{ws}", "--octree-depth", "abc"], "--octree-depth"),
    (["run", "{images}", "-o", "{ws}", "--threads", "0"], "--threads 0"),
    (["sparse", "{images}", "-o", "{ws}", "--camera-params", "1,2"], "--camera-params '1,2'"),
    (["sparse", "{images}", "-o", "{ws}", "--max-image-size", "-1"], "--max-image-size -1"),
    (["sparse", "{images}", "-o", "{ws}", "--init-min-inliers", "-1"], "--init-min-inliers -1"),
    (["sparse", "{images}", "-o", "{ws}", "--init-min-tri-angle", "nan"], "--init-min-tri-angle nan"),
    (["sparse", "{images}", "-o", "{ws}", "--max-sift", "0"], "--max-sift 0"),
    (["sparse", "{images}", "-o", "{ws}", "--threads", "0"], "--threads 0"),
    (["sparse", "{images}", "-o", "{ws}", "--affine-tilt", "-2"], "--affine-tilt -2"),
    (["sparse", "{images}", "-o", "{ws}", "--affine-tilt", "100"], "--affine-tilt 100"),
    (["sparse", "{images}", "-o", "{ws}", "--pair-mode", "foo"], "--pair-mode"),
]

#: Options of the commands on a finished workspace: exit 3 and the workspace unchanged.
BAD_STAGE_OPTIONS = [
    (["mesh", "{ws}", "--density-quantile", "2"], "--density-quantile 2"),
    (["mesh", "{ws}", "--density-quantile", "-0.5"], "--density-quantile -0.5"),
    (["mesh", "{ws}", "--density-quantile", "nan"], "--density-quantile nan"),
    (["mesh", "{ws}", "--target-faces", "-1"], "--target-faces -1"),
    (["mesh", "{ws}", "-d", "abc"], "--octree-depth"),
    (["mesh", "{ws}", "-d", "17"], "--octree-depth 17"),
    (["texture", "{ws}", "--mode", "foo"], "--mode 'foo'"),
    (["dense", "{ws}", "--min-images", "1"], "--min-images 1"),
    (["dense", "{ws}", "--level", "9"], "--level 9"),
]


#: ``sfm_face.cli:main`` (what the installed ``sfm-face`` runs) called once per command line of stdin's JSON list, in one
#: process: each call's exit code and output as a JSON line. One interpreter start (1-2 s of CPU, most of a refused
#: command's cost) for a list of commands; a native crash ends the process and leaves the list short.
MAIN_EACH = """
import contextlib, io, json, sys, traceback
from sfm_face.cli import main
for argv in json.loads(sys.stdin.read()):
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        sys.argv = ["sfm-face", *argv]
        try:
            main()
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
        except BaseException:
            traceback.print_exc()
            code = 1
    print(json.dumps({"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue()}), flush=True)
"""


def sfm_each(commands: list[list[str]]) -> list[subprocess.CompletedProcess[str]]:
    """``sfm-face ARGS`` for each ARGS of ``commands``, in one process (``MAIN_EACH``), as ``sfm``'s results."""
    r = subprocess.run([sys.executable, "-c", MAIN_EACH], input=json.dumps(commands), capture_output=True, text=True, timeout=600)
    results = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert r.returncode == 0 and len(results) == len(commands), f"exit {r.returncode} after {len(results)} of {len(commands)}: {r.stderr[-3000:]}"
    return [subprocess.CompletedProcess(["sfm-face", *args], d["returncode"], d["stdout"], d["stderr"])
            for args, d in zip(commands, results, strict=True)]


def test_every_bad_option_fails_first_with_exit_3_and_writes_nothing(tiny: dict[str, object], tmp_path: Path) -> None:
    """Defect 6: each option is checked before any stage runs; the exit code is 3 for every option error. The first
    command of each list runs as the installed ``sfm-face`` and must say what its call of ``main`` in ``sfm_each`` says."""
    runs = [[a.format(images=tiny["images"], ws=tmp_path / f"never{k}") for a in args] for k, (args, _) in enumerate(BAD_OPTIONS)]
    ws = copy_ws(tiny, "badopt")
    before = {str(p): p.stat().st_mtime_ns for p in ws.rglob("*") if "logs" not in p.parts}
    stages = [[a.format(ws=ws) for a in args] for args, _ in BAD_STAGE_OPTIONS]
    results = sfm_each(runs + stages)
    for args, r in ((runs[0], results[0]), (stages[0], results[len(runs)])):
        installed = sfm(*args)
        said = [[line for line in (c.stdout + c.stderr).splitlines() if "error:" in line] for c in (installed, r)]
        assert installed.returncode == r.returncode and said[0] == said[1], (args, installed, r)
    for k, ((args, fragment), r) in enumerate(zip(BAD_OPTIONS, results, strict=False)):
        one_line_error(r, 3, fragment)
        assert not (tmp_path / f"never{k}").exists(), f"{args}: wrote {sorted((tmp_path / f'never{k}').rglob('*'))[:5]}"
    for (_, fragment), r in zip(BAD_STAGE_OPTIONS, results[len(runs):], strict=True):
        one_line_error(r, 3, fragment)
    assert {str(p): p.stat().st_mtime_ns for p in ws.rglob("*") if "logs" not in p.parts} == before


def test_modes_leftovers_and_up_to_date(tiny: dict[str, object]) -> None:
    """Defect 7: files follow the umask (0644 under 022), a killed run's temporaries are cleared by the next, a skipped
    stage says "up to date" instead of its old time, and a failed stage's bar is not drawn complete."""
    ws = copy_ws(tiny, "modes")
    (ws / ".sparse.zz9.tmp").mkdir()
    (ws / "dense" / ".points.ply.q1.tmp.ply").write_bytes(b"half")
    r = sfm("mesh", str(ws), *MESH, "--overwrite", preexec_fn=lambda: os.umask(0o022))
    assert r.returncode == 0, r.stdout + r.stderr
    assert not (ws / ".sparse.zz9.tmp").exists() and not (ws / "dense" / ".points.ply.q1.tmp.ply").exists()
    assert oct((ws / "mesh" / "poisson_d6.ply").stat().st_mode & 0o777) == oct(0o644)
    assert oct((ws / "manifests" / "mesh.json").stat().st_mode & 0o777) == oct(0o644)
    outputs = [p for d in ("sparse", "dense", "mesh", "texture") for p in sorted((ws / d).rglob("*"))]
    before = {str(p): p.stat().st_mtime_ns for p in outputs}
    r = sfm("run", str(tiny["images"]), "-o", str(ws), *run_args(tiny))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "nothing to redo" in r.stderr.replace("\n", " "), r.stderr
    # Nothing was redone: no stage output was written again, and every stage says it is up to date (this asserted a
    # time, under 0.6 of a full run, before: it failed on a loaded machine, where a process's start-up alone took that).
    assert {str(p): p.stat().st_mtime_ns for p in outputs} == before
    stages = Workspace(ws).read_report()["stages"]
    assert all(stages[s]["up_to_date"] for s in ("features", "matching", "mapping", "dense", "mesh", "texture")), stages
    with open(ws / "dense" / "points.ply", "r+b") as f:
        f.truncate(1000)
    r = sfm("mesh", str(ws), *MESH, "--overwrite")
    assert r.returncode == 2 and "3/3" not in r.stderr, r.stderr


def test_oserror_codes_have_a_fix() -> None:
    from sfm_face.cli import _OS_FIXES

    assert {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EFBIG} <= set(_OS_FIXES)
