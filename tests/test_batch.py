"""`sfm-face batch`: a herd on Dask distributed, a worker killed mid-capture, an explicit scheduler, resuming, bad input.

One batch carries the heavy assertions (module fixture ``killed``): 4 captures in a CSV (cowA and cowB, the same 4
photos of the sample head at 480x270 in two folders; an empty folder; two videos, one truncated) run by the
`sfm-face batch` command against a Dask scheduler and 2 worker processes (nannies) that the fixture starts on
127.0.0.1; when cowA's features are written, its worker process is killed with SIGKILL. cowB, the same capture
run without interruption in the same batch, is the reference its outputs must equal bit for bit. The second
batch reruns the same CSV into the same OUT on the default engine, a LocalCluster (of 1 worker): everything is current.

The pipeline is made cheap through the batch's --config (no camera refinement, dense at level 1, octree depth 6,
a 256 px atlas) and a small report (--render-size 96); `run`'s defaults are untouched.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfm_face import batch
from sfm_face.cli import app
from sfm_face.errors import ConfigError, InputError
from sfm_face.pipeline import PipelineConfig
from sfm_face.workspace import Workspace

BIN = Path(sys.executable).parent
CHEAP = {"refine": {"enabled": False}, "dense": {"level": 1}, "mesh": {"octree_depth": 6}, "texture": {"texture_size": 256}}
OUTPUTS = ("sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin", "dense/points.ply", "mesh/poisson_d6.ply",
           "texture/model.obj", "texture/model.png", "texture/model.ply")


def _tiny_video(path: Path, frames: int = 8) -> None:
    import av

    with av.open(str(path), mode="w") as c:
        vs = c.add_stream("libx264", rate=Fraction(10))
        vs.width, vs.height, vs.pix_fmt = 64, 48, "yuv420p"
        rng = np.random.default_rng(0)
        for _ in range(frames):
            for packet in vs.encode(av.VideoFrame.from_ndarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), format="rgb24")):
                c.mux(packet)
        for packet in vs.encode():
            c.mux(packet)


@pytest.fixture(scope="module")
def herd(tmp_path_factory: pytest.TempPathFactory, head_stills_480: Path) -> dict[str, Path]:
    """CAPTURES (a CSV and its folders; the photos are the session's capture, tests/conftest.py) and the batch's --config."""
    root = tmp_path_factory.mktemp("batch")
    images = head_stills_480 / "images"
    caps = root / "captures"
    for name in ("cowA", "cowB"):
        (caps / name).mkdir(parents=True)
        for p in sorted(images.glob("*.png")):
            (caps / name / p.name).write_bytes(p.read_bytes())
    (caps / "empty").mkdir()
    (caps / "broken").mkdir()
    _tiny_video(caps / "broken" / "phone1.mp4")
    data = (caps / "broken" / "phone1.mp4").read_bytes()
    (caps / "broken" / "phone2.mp4").write_bytes(data[: len(data) // 3])
    table = root / "captures.csv"
    table.write_text("id,path,octree_depth\ncowA,captures/cowA,6\ncowB,captures/cowB,6\nempty,captures/empty,\nbroken,captures/broken,\n")
    config = root / "cheap.json"
    config.write_text(json.dumps(CHEAP))
    return {"root": root, "csv": table, "config": config, "captures": caps}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rows(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "batch.csv", encoding="utf-8") as f:
        return {r["id"]: r for r in csv.DictReader(f)}


def _fingerprint(ws: Path) -> dict[str, str | None]:
    w = Workspace(ws)
    return {k: w.digest(ws / k) for k in OUTPUTS}


@pytest.fixture(scope="module")
def killed(herd: dict[str, Path]) -> dict[str, Any]:
    """The batch on a scheduler and 2 workers started here on 127.0.0.1, cowA's worker process killed during its capture."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    # allowed-failures 0, as on the batch's own LocalCluster: a worker's death fails its task at once and the batch's
    # client runs it again (a scheduler that retries by itself is held to --retries by the attempts count instead)
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}
    logs = herd["root"] / "dask_logs"
    logs.mkdir(exist_ok=True)
    scheduler = subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard", "--no-show"],
                                 env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "scheduler.log", "w"))  # noqa: SIM115
    workers = subprocess.Popen([str(BIN / "dask"), "worker", address, "--nworkers", "2", "--nthreads", "1", "--resources", "capture=1",
                                "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "workers.log", "w"))  # noqa: SIM115
    out = herd["root"] / "out"
    t0 = time.perf_counter()
    try:
        run = subprocess.Popen([str(BIN / "sfm-face"), "batch", str(herd["csv"]), "-o", str(out), "--scheduler", address, "--config",
                                str(herd["config"]), "--render-size", "96"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, "COLUMNS": "200"})
        victim = None
        while run.poll() is None and time.perf_counter() - t0 < 300:
            if victim is None and (out / "cowA" / "manifests" / "features.json").exists():
                m = re.search(r"pid (\d+)", (out / "cowA" / ".sfm-face.lock").read_text())
                if m:
                    victim = int(m.group(1))
                    os.kill(victim, signal.SIGKILL)
            time.sleep(0.05)
        text, _ = run.communicate(timeout=60)
        workers_alive = workers.poll() is None
    finally:
        for p in (workers, scheduler):
            p.terminate()
        for p in (workers, scheduler):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    return {"out": out, "rc": run.returncode, "text": text, "victim": victim, "seconds": time.perf_counter() - t0,
            "workers_alive": workers_alive, "workers_log": (logs / "workers.log").read_text(errors="replace")}


def test_a_killed_worker_is_retried_and_its_capture_resumes_to_the_outputs_of_an_uninterrupted_one(killed: dict[str, Any]) -> None:
    out, text = killed["out"], killed["text"]
    assert killed["victim"] is not None, text
    assert killed["workers_alive"], "the nannies must outlive the killed worker process"
    assert "Restarting worker" in killed["workers_log"]
    # the workers closed cleanly at the end (pymeshlab first loaded in a task's thread aborted them at exit, in
    # malloc_consolidate: batch.worker.MainThreadImports)
    assert "Aborted at" not in killed["workers_log"] and "malloc" not in killed["workers_log"], killed["workers_log"][-3000:]
    with pytest.raises(ProcessLookupError):
        os.kill(killed["victim"], 0)
    rows = _rows(out)
    assert rows["cowA"]["status"] == "done" and rows["cowB"]["status"] == "done", text
    assert rows["cowA"]["attempts"] == "2" and rows["cowB"]["attempts"] == "1", rows
    assert int(rows["cowA"]["worker"].rsplit(":", 1)[1]) != killed["victim"]
    # resumed, not restarted: the stages the killed attempt finished were current for the second one
    stages = Workspace(out / "cowA").read_report()["stages"]
    assert stages["features"]["up_to_date"] is True and stages["texture"]["up_to_date"] is False, stages
    assert int(rows["cowA"]["stages_run"]) < int(rows["cowB"]["stages_run"]), rows
    # the same inputs, run through and killed-then-resumed: bit-identical outputs
    a, b = _fingerprint(out / "cowA"), _fingerprint(out / "cowB")
    assert None not in a.values(), a
    assert a == b
    # ordinary workspaces: the whole lineage holds, nothing left locked
    for cid in ("cowA", "cowB"):
        assert Workspace(out / cid).lineage_problem("texture") is None
        assert int(rows[cid]["registered_images"]) == 4 and int(rows[cid]["mesh_faces"]) > 1000, rows[cid]  # measured 4/4, 6265 faces
        assert float(rows[cid]["seconds_dense"]) > 0 and float(rows[cid]["peak_rss_mb"]) > 100


def test_bad_captures_fail_alone_with_their_one_line_error_and_a_nonzero_exit(killed: dict[str, Any]) -> None:
    out, text = killed["out"], killed["text"]
    assert killed["rc"] == 1, text
    rows = _rows(out)
    assert rows["empty"]["status"] == "failed" and "no images found" in rows["empty"]["error"], rows["empty"]
    assert rows["broken"]["status"] == "failed" and "phone2.mp4: not a readable video" in rows["broken"]["error"], rows["broken"]
    assert "\n" not in rows["empty"]["error"] + rows["broken"]["error"]
    assert "failed empty:" in text and "failed broken:" in text and "2 done, 2 failed of 4" in text, text
    assert "Traceback" not in text


def test_index_shows_each_capture_with_its_thumbnail_and_report(killed: dict[str, Any]) -> None:
    out = killed["out"]
    page = (out / "index.html").read_text(encoding="utf-8")
    for cid in ("cowA", "cowB", "empty", "broken"):
        assert f'href="{cid}/report.html"' in page and (out / cid / "report.html").exists()
    for cid in ("cowA", "cowB"):
        assert f'src="thumbs/{cid}.png"' in page
        thumb = cv2.imread(str(out / "thumbs" / f"{cid}.png"))
        assert thumb is not None and thumb.shape == (160, 160, 3)
        mesh = (thumb < 250).any(axis=2)  # the render's background is white
        assert mesh.mean() > 0.2 and thumb[mesh].std() > 20  # the textured head, not a blank: measured 36% of the pixels, std 51
    assert not (out / "thumbs" / "empty.png").exists()


def test_a_rerun_on_the_local_cluster_finds_every_stage_current(killed: dict[str, Any], herd: dict[str, Path]) -> None:
    out = killed["out"]
    before = {cid: _fingerprint(out / cid) for cid in ("cowA", "cowB")}
    r = CliRunner().invoke(app, ["batch", str(herd["csv"]), "-o", str(out), "--workers", "1", "--config", str(herd["config"]),
                                 "--render-size", "96"])
    assert r.exit_code == 1, r.output
    rows = _rows(out)
    for cid in ("cowA", "cowB"):
        assert rows[cid]["status"] == "done" and rows[cid]["stages_run"] == "0" and rows[cid]["attempts"] == "1", rows[cid]
        assert _fingerprint(out / cid) == before[cid]
    assert rows["empty"]["status"] == "failed" and rows["broken"]["status"] == "failed"


def test_unreachable_scheduler_is_one_line_within_10_s_and_writes_nothing(herd: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "out"
    t0 = time.perf_counter()
    r = CliRunner().invoke(app, ["batch", str(herd["csv"]), "-o", str(out), "--scheduler", f"tcp://127.0.0.1:{_free_port()}"])
    assert time.perf_counter() - t0 < 10
    assert r.exit_code == 3, r.output
    assert "error: --scheduler tcp://127.0.0.1:" in r.output and "cannot connect" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    assert not out.exists()
    captures = batch.read_captures(herd["csv"])
    with pytest.raises(ConfigError, match="not a scheduler address"):
        batch.run(captures, out, batch.BatchConfig(scheduler="tcp://127.0.0.1:notaport"))
    # a server that accepts and stays silent (a proxy or firewall answering for the address), and one that is not Dask
    import threading

    with socket.socket() as silent, socket.socket() as other:
        for s in (silent, other):
            s.bind(("127.0.0.1", 0))
            s.listen()

        def answer() -> None:
            conn, _ = other.accept()
            with conn:
                conn.sendall(b"SSH-2.0-OpenSSH_9.2\r\n")
                time.sleep(1)

        threading.Thread(target=answer, daemon=True).start()
        for server, fragment in ((silent, "says nothing within 0.5 s, not a Dask scheduler"), (other, "something else answers there")):
            t0 = time.perf_counter()
            address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
            with pytest.raises(ConfigError, match=re.escape(fragment)):
                batch.run(captures, out, batch.BatchConfig(scheduler=address, connect_timeout_s=0.5))
            assert time.perf_counter() - t0 < 2
    assert not out.exists()


@pytest.mark.parametrize("case, code, fragment", [
    ("no capture", 2, "holds no capture"),
    ("missing column", 2, "no 'path' column"),
    ("unknown option", 3, "unknown option column 'octree'"),
    ("bad value", 3, "line 2: --octree-depth 0"),
    ("OUT is a file", 2, "the batch folder is a file"),
    ("OUT is a workspace", 2, "is a workspace of one capture"),
])
def test_bad_input_is_one_line_and_loses_nothing_of_the_earlier_batch(case: str, code: int, fragment: str, killed: dict[str, Any],
                                                                      herd: dict[str, Path], tmp_path: Path) -> None:
    out = killed["out"]
    kept = {p: p.read_bytes() for p in (out / "batch.csv", out / "index.html")}
    captures: Path = herd["csv"]
    if case == "no capture":
        captures = tmp_path / "nothing"
        captures.mkdir()
        (captures / "notes.txt").write_text("no subfolder")
    elif case == "missing column":
        captures = tmp_path / "c.csv"
        captures.write_text("id,folder\ncowA,captures/cowA\n")
    elif case == "unknown option":
        captures = tmp_path / "c.csv"
        captures.write_text("id,path,octree\ncowA,captures/cowA,6\n")
    elif case == "bad value":
        captures = tmp_path / "c.csv"
        captures.write_text(f"id,path,octree_depth\ncowA,{herd['captures'] / 'cowA'},0\n")
    elif case == "OUT is a file":
        out = tmp_path / "out.txt"
        out.write_text("precious")
        kept = {out: out.read_bytes()}
    elif case == "OUT is a workspace":
        out = Workspace(tmp_path / "ws").create().root
        Workspace(out).update_report("mapping", {"points": 1})
        kept = {out / "report.json": (out / "report.json").read_bytes()}
    r = CliRunner().invoke(app, ["batch", str(captures), "-o", str(out), "--workers", "1"])
    assert r.exit_code == code, r.output
    assert "error:" in r.output and fragment in r.output.replace("\n", " ") and "Traceback" not in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 or len(r.output) > 100, r.output  # one line (wrapped by the terminal width)
    for p, data in kept.items():
        assert p.read_bytes() == data, p


def test_captures_of_a_folder_and_of_a_csv(tmp_path: Path) -> None:
    herd = tmp_path / "herd"
    for name in ("b_photos", "a_videos", ".hidden", "out"):
        (herd / name).mkdir(parents=True)
    (herd / "a_videos" / "phone2.MOV").write_bytes(b"")
    (herd / "a_videos" / "phone1.mp4").write_bytes(b"")
    (herd / "a_videos" / "notes.txt").write_text("")
    (herd / "b_photos" / "x.jpg").write_bytes(b"")
    caps = batch.read_captures(herd, skip=herd / "out")
    assert [c.id for c in caps] == ["a_videos", "b_photos"]
    assert caps[0].inputs == (str(herd / "a_videos" / "phone1.mp4"), str(herd / "a_videos" / "phone2.MOV"))
    assert caps[1].inputs == (str(herd / "b_photos"),)
    table = tmp_path / "sub" / "herd.csv"
    table.parent.mkdir()
    table.write_text("# a comment\nID,Path,Octree-Depth,mask_folder,subject\n"
                     "cow 1,../herd/b_photos,8,,\n\ncow2,../herd/a_videos/phone1.mp4;/abs/v2.mp4,,m,masks:mdir\n")
    one, two = batch.read_captures(table)
    assert (one.id, one.inputs, one.options) == ("cow 1", (str(herd / "b_photos"),), {"octree_depth": "8"})
    assert two.inputs == (str(herd / "a_videos" / "phone1.mp4"), "/abs/v2.mp4")
    assert two.options == {"mask_folder": str(table.parent / "m"), "subject": f"masks:{table.parent / 'mdir'}"}
    assert one.source == f"{table} line 3"
    for text, error, fragment in [
        ("id,path\ncow1,a\nCOW1,b\n", InputError, "taken by"),
        ("id,path\n../x,a\n", InputError, "cannot name a capture"),
        ("id,path\nthumbs,a\n", InputError, "cannot name a capture"),
        ("id,path\ncow1,\n", InputError, "no path"),
        ("id,path\ncow1,a,b\n", InputError, "3 cells"),
        ("id,path,until,until\n", ConfigError, "appears twice"),
        ("id,path\n", InputError, "only the header"),
    ]:
        table.write_text(text)
        with pytest.raises(error, match=fragment):
            batch.read_captures(table)
    with pytest.raises(InputError, match="no such folder or CSV"):
        batch.read_captures(tmp_path / "nope.csv")


def test_run_options_build_the_config_run_builds() -> None:
    """No options is `run`'s default; each option changes what `run`'s option of that name changes; checked before anything runs."""
    import dataclasses

    from sfm_face.capture.config import MaskMode, SyncMethod
    from sfm_face.config import config_hash
    from sfm_face.pipeline import Stage, VideoMode

    assert config_hash(batch.pipeline_config({})) == config_hash(PipelineConfig())
    cfg = batch.pipeline_config({"until": "mesh", "mode": "static", "num_keyframes": "4", "octree_depth": "8", "offsets": "0,0.5",
                                 "mask_mode": "motion", "rig_instants": "6", "subject": "all"}, {"mesh": {"target_faces": 500}})
    base = PipelineConfig()
    assert cfg.until is Stage.MESH and cfg.video_mode is VideoMode.STATIC and cfg.rig_max_instants == 6
    assert cfg.keyframes == dataclasses.replace(base.keyframes, num_keyframes=4)
    assert cfg.mesh == dataclasses.replace(base.mesh, octree_depth=8, target_faces=500)
    assert cfg.sync.method is SyncMethod.MANUAL and cfg.sync.offsets_s == (0.0, 0.5)
    assert cfg.masks is not None and cfg.masks.mode is MaskMode.MOTION and str(cfg.subject.mode) == "all"
    for options, fragment in [({"until": "paint"}, "until 'paint'"), ({"octree_depth": "x"}, "give a whole number"),
                              ({"octree_depth": "40"}, "--octree-depth 40"), ({"nope": "1"}, "unknown option 'nope'")]:
        with pytest.raises(ConfigError, match=re.escape(fragment)):
            batch.pipeline_config(options, where="herd.csv line 2")


def test_default_workers_follow_cores_memory_and_captures() -> None:
    from dask.system import CPU_COUNT

    assert batch.default_workers(0.01) == CPU_COUNT
    assert batch.default_workers(0.01, captures=1) == 1
    assert batch.default_workers(1e6) == 1  # more memory per capture than the machine has: still one worker
    with pytest.raises(ConfigError, match="drop --workers"):
        batch.BatchConfig(scheduler="tcp://127.0.0.1:8786", workers=2)
    with pytest.raises(ConfigError, match="--retries -1"):
        batch.BatchConfig(retries=-1)


def test_a_second_batch_on_a_busy_out_is_one_line_with_the_pid_and_touches_nothing(tmp_path: Path) -> None:
    from sfm_face.batch.records import BatchFolder
    from sfm_face.errors import WorkspaceBusyError

    caps = tmp_path / "herd"
    (caps / "cow1").mkdir(parents=True)
    (caps / "cow1" / "x.jpg").write_bytes(b"")
    out = tmp_path / "out"
    out.mkdir()
    kept = {"batch.csv": b"id,status\ncow0,done\n", "index.html": b"<html>earlier batch</html>"}
    for name, data in kept.items():
        (out / name).write_bytes(data)
    with BatchFolder(out).lock():  # the first batch (this process) holds OUT
        assert (out / ".sfm-face-batch.lock").read_text() == f"sfm-face batch (pid {os.getpid()})"
        t0 = time.perf_counter()
        r = CliRunner().invoke(app, ["batch", str(caps), "-o", str(out), "--workers", "1"])
        assert time.perf_counter() - t0 < 2  # refused before a cluster is started
        assert r.exit_code == 6, r.output  # as for a busy workspace
        assert "error:" in r.output and str(out) in r.output.replace("\n", "") and f"pid {os.getpid()}" in r.output.replace("\n", " ")
        assert len(r.output.strip().splitlines()) == 1 or len(r.output) > 100, r.output  # one line (wrapped by the terminal width)
        assert "Traceback" not in r.output
        with pytest.raises(WorkspaceBusyError, match="in use by sfm-face batch"):
            batch.run_inline(batch.read_captures(caps), out, batch.BatchConfig())
        with pytest.raises(WorkspaceBusyError):  # the lock itself, past the early check (two batches starting at once)
            with BatchFolder(out).lock():
                pass
    for name, data in kept.items():
        assert (out / name).read_bytes() == data, name
    with BatchFolder(out).lock(), pytest.raises(WorkspaceBusyError):  # released at the end of the block: free again
        BatchFolder(out).check_free()
