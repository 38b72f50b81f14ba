"""`sfm-face batch`: many captures, each into its own workspace OUT/<id>, on Dask distributed.

The engine is Dask's: a ``LocalCluster`` on this machine (worker processes under nannies, one
capture per worker: each worker offers one unit of the :data:`RESOURCE` every task asks for), or an
existing cluster (``scheduler``: its workers share OUT on a network file system and offer the
resource too: ``dask worker ADDRESS --nthreads 4 --resources capture=1``). Each capture is one task,
:func:`sfm_face.batch.worker.run_capture`, submitted with plain data and returning a JSON-able dict.

- Resumable: a task runs `sfm-face run`'s pipeline, so a batch run again skips what is current
  (the workspace's own stage records); a capture whose worker died is submitted again, up to
  ``retries`` times, and its workspace resumes (the lock died with the process).
- One bad capture never stops the batch: its task returns it as failed with its one-line error.
- Attempts are counted from the tasks' own ``start`` events, so a capture that was only queued on a
  worker that died is not charged for it, and a scheduler that reschedules by itself
  (``distributed.scheduler.allowed-failures``, 3 by default on a cluster of one's own) is held to
  ``retries`` too; the LocalCluster's scheduler leaves every retry to this module (allowed-failures 0).
- OUT/batch.csv and OUT/index.html (:mod:`sfm_face.batch.records`) are written after every finished capture.
- One batch at a time on OUT: a batch holds OUT's lock (:meth:`BatchFolder.lock`) for its lifetime; a
  second one is refused (WorkspaceBusyError naming OUT and the holder's pid) before it starts a cluster.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sfm_face.batch.captures import Capture, capture_config_data, pipeline_config
from sfm_face.batch.records import BatchFolder
from sfm_face.batch.worker import TOPIC, MainThreadImports, run_capture
from sfm_face.config import check_value
from sfm_face.errors import ConfigError
from sfm_face.progress import Progress, Task

logger = logging.getLogger(__name__)

#: The Dask worker resource a capture task needs one unit of: a worker offering 1 runs one capture at a time.
RESOURCE = "capture"


@dataclass(frozen=True, kw_only=True)
class BatchConfig:
    """How a batch runs (`sfm-face batch`); what each capture computes is its PipelineConfig (``config`` and the CSV's options)."""

    scheduler: str = ""  # address of a running Dask scheduler (tcp://host:8786) whose workers offer the `capture` resource;
    # "": a LocalCluster on this machine
    workers: int = 0  # LocalCluster worker processes, one capture each; 0: what the cores and memory allow (default_workers)
    retries: int = 2  # a capture whose worker died (killed, out of memory) runs again up to this many times, resuming its workspace
    config: dict[str, Any] = field(default_factory=dict)  # PipelineConfig sections for every capture (`--config`, `--until`);
    # a capture's own `config` file and CSV options go over them
    capture_memory_gb: float = 3.0  # peak memory of one capture, for the default worker count: a 960x540 4-phone video capture
    # in rig mode peaked at 2.26 GB (30 s) and 1.81 GB (120 s) of worker RSS, in its texture stage (docs/batch.md, "Memory")
    report_render_size: int = 420  # side in pixels of each render of the captures' report.html (`sfm-face report --render-size`;
    # 420 as `sfm-face run`)
    connect_timeout_s: float = 3.0  # a scheduler given with `scheduler` must answer within this many seconds (a scheduler
    # answers in milliseconds; the command's one line comes within 10 s with Python's start)
    worker_wait_s: float = 30.0  # ... and have a worker offering the `capture` resource within this many
    poll_s: float = 0.5  # seconds between two refreshes of the progress display

    def __post_init__(self) -> None:
        check_value(self, "workers", lo=0, integer=True, flag="--workers", why="0 = what the cores and memory allow")
        check_value(self, "retries", lo=0, integer=True, flag="--retries", why="0 = a capture whose worker dies fails at once")
        check_value(self, "capture_memory_gb", lo=0.01)
        check_value(self, "report_render_size", lo=64, integer=True, flag="--render-size")
        check_value(self, "connect_timeout_s", lo=0.1)
        check_value(self, "worker_wait_s", lo=0)
        check_value(self, "poll_s", lo=0.01)
        if self.scheduler and self.workers:
            raise ConfigError(f"--workers {self.workers} with --scheduler {self.scheduler}: the cluster's own workers run the batch; "
                              "drop --workers (or --scheduler, for a LocalCluster of that many workers)")


@dataclass(frozen=True, kw_only=True)
class BatchResult:
    """What a batch did."""

    out: Path  # the batch folder OUT
    rows: list[dict[str, Any]]  # batch.csv's row of each capture of this batch, in the order given
    results: dict[str, dict[str, Any]]  # run_capture's dict of each capture that ran to its end (by id)
    seconds: float  # wall time of the batch, the cluster's start included
    workers: int  # worker processes the batch ran on (at its start)

    @property
    def done(self) -> list[str]:
        return [r["id"] for r in self.rows if r.get("status") == "done"]

    @property
    def failed(self) -> list[str]:
        return [r["id"] for r in self.rows if r.get("status") != "done"]


def default_workers(capture_memory_gb: float, captures: int = 0) -> int:
    """LocalCluster workers: one per core, no more than the free memory holds (``capture_memory_gb`` each) or than ``captures``."""
    import psutil
    from dask.system import CPU_COUNT
    from distributed.system import MEMORY_LIMIT

    free = min(float(psutil.virtual_memory().available), float(MEMORY_LIMIT))
    n = min(int(CPU_COUNT), int(free // (capture_memory_gb * 1024**3)))
    if captures > 0:
        n = min(n, captures)
    return max(1, n)


def run(captures: list[Capture], out: str | Path, config: BatchConfig, *, progress: Progress | None = None,
        on_result: Callable[[dict[str, Any]], None] | None = None) -> BatchResult:
    """Reconstruct every capture into OUT/<id> on Dask; write OUT/batch.csv and OUT/index.html.

    Every option of every capture is checked, OUT is checked and the scheduler reached before
    anything is written.

    Args:
        captures: from :func:`sfm_face.batch.read_captures`.
        out: the batch folder OUT (created).
        config: the engine's options and the captures' common PipelineConfig sections.
        progress: shows the captures done / running / failed (silent by default).
        on_result: called with the batch.csv row of each capture as it finishes.

    Returns:
        The rows of this batch's captures and their results; failed captures are in it, not raised.

    Raises:
        InputError: OUT is a file or a workspace.
        WorkspaceBusyError: another batch runs on OUT (its pid in the message).
        ConfigError: a bad option of a capture; a scheduler that does not answer, or has no worker offering the resource.
    """
    t0 = time.perf_counter()
    folder = BatchFolder(out)
    folder.check()
    folder.check_free()
    specs = _specs(captures, folder, config)
    with _client(config, len(specs)) as (client, n_workers), folder.lock():
        records = _Records(folder, specs, f"{n_workers} workers" + (f" of {config.scheduler}" if config.scheduler else ""))
        with (progress or Progress()).task("captures", total=len(specs)) as task:
            _Driver(client, specs, config, records, task, on_result).run()
    return records.result(t0, n_workers)


def run_inline(captures: list[Capture], out: str | Path, config: BatchConfig, *, progress: Progress | None = None,
               on_result: Callable[[dict[str, Any]], None] | None = None) -> BatchResult:
    """The same captures one after another in this process, without Dask: the benchmark's baseline, and for debugging.

    Same checks, records and results as :func:`run` (``config.scheduler``, ``workers`` and ``retries`` unused).
    """
    t0 = time.perf_counter()
    folder = BatchFolder(out)
    folder.check()
    folder.check_free()
    specs = _specs(captures, folder, config)
    with folder.lock():
        records = _Records(folder, specs, "in one process")
        with (progress or Progress()).task("captures", total=len(specs)) as task:
            try:
                for spec in specs:
                    row = records.finish(run_capture(spec), attempts=1)
                    task.advance()
                    if on_result is not None:
                        on_result(row)
            finally:
                records.close()
    return records.result(t0, 1)


def _specs(captures: list[Capture], folder: BatchFolder, config: BatchConfig) -> list[dict[str, Any]]:
    """Each capture's task data; every PipelineConfig built once here, so a bad option fails before anything runs."""
    specs = []
    for c in captures:
        data = capture_config_data(c, config.config)
        pipeline_config(c.options, data or None, where=c.source or c.id)
        specs.append({
            "id": c.id, "inputs": list(c.inputs), "workspace": str(folder.workspace(c.id).root), "thumbnail": str(folder.thumbnail_path(c.id)),
            "options": {k: v for k, v in c.options.items() if k != "config"}, "config": data, "source": c.source or c.id, "threads": 0,
            "report_render_size": config.report_render_size,
        })
    return specs


@contextlib.contextmanager
def _client(config: BatchConfig, captures: int) -> Iterator[tuple[Any, int]]:
    """A client of the batch's cluster and its worker count: the given scheduler's, or a LocalCluster of our own."""
    import dask
    from dask.system import CPU_COUNT
    from distributed import Client, LocalCluster

    if config.scheduler:
        client = _connect(config.scheduler, config.connect_timeout_s)
        try:
            n = _wait_for_workers(client, config)
            _prepare_workers(client, config.scheduler)
            yield client, n
        finally:
            client.close()
        return
    n = config.workers or default_workers(config.capture_memory_gb, captures)
    # allowed-failures 0: a worker's death fails its tasks at once, and _Driver decides what runs again
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        # no dashboard, and the scheduler's HTTP endpoints (health, metrics) on a free port, not on 8787 (another cluster's)
        cluster = LocalCluster(n_workers=n, threads_per_worker=max(1, int(CPU_COUNT) // n), processes=True, resources={RESOURCE: 1},
                               host="127.0.0.1", dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.CRITICAL)
    try:
        with Client(cluster, set_as_default=False) as client:
            _prepare_workers(client, "the LocalCluster")
            yield client, n
    finally:
        cluster.close()


def _connect(address: str, timeout_s: float) -> Any:
    """A client of the scheduler at ``address``.

    Raises:
        ConfigError: nothing answers there within ``timeout_s`` (at once when the port refuses), or what answers is not
            a Dask scheduler.
    """
    from distributed import Client
    from distributed.comm.addressing import parse_address, parse_host_port

    fix = "start one there (`dask scheduler`) or check the address"
    try:
        scheme, location = parse_address(address)
        host, port = parse_host_port(location, 8786)
    except ValueError:
        raise ConfigError(f"--scheduler {address!r}: not a scheduler address; give tcp://HOST:PORT (e.g. tcp://10.0.0.5:8786)") from None
    if scheme == "tcp":
        _probe_scheduler(address, str(host), int(port), timeout_s, fix)
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - whatever the client meets there (OSError, TimeoutError, a garbled reply)
        text = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"--scheduler {address}: no Dask scheduler answers there ({text}); {fix}") from None


def _probe_scheduler(address: str, host: str, port: int, timeout_s: float, fix: str) -> None:
    """Check within ``timeout_s`` that a Dask scheduler listens at ``host:port``: it speaks first, an 8-byte frame length.

    The client alone waits past its timeout for a server that accepts and stays silent, and takes the
    reply of something else (an HTTP proxy) for a frame length; this says so at once.

    Raises:
        ConfigError: refused, no answer, or an answer that is not a Dask scheduler's.
    """
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except TimeoutError:
        raise ConfigError(f"--scheduler {address}: no answer within {timeout_s:g} s; {fix}") from None
    except OSError as exc:
        raise ConfigError(f"--scheduler {address}: cannot connect ({exc.strerror or exc}); {fix}") from None
    head = b""
    with sock:
        while len(head) < 8:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ConfigError(f"--scheduler {address}: something accepts connections there but says nothing within {timeout_s:g} s, "
                                  f"not a Dask scheduler; {fix}")
            sock.settimeout(left)
            try:
                chunk = sock.recv(8 - len(head))
            except TimeoutError:
                continue
            except OSError as exc:
                raise ConfigError(f"--scheduler {address}: cannot connect ({exc.strerror or exc}); {fix}") from None
            if not chunk:
                raise ConfigError(f"--scheduler {address}: something there closed the connection, not a Dask scheduler; {fix}")
            head += chunk
    if not 0 < int.from_bytes(head, "little") < 1 << 24:  # the size of the scheduler's handshake message (a few hundred bytes)
        raise ConfigError(f"--scheduler {address}: something else answers there ({head!r}...), not a Dask scheduler; {fix}")


def _prepare_workers(client: Any, where: str) -> None:
    """Register :class:`~sfm_face.batch.worker.MainThreadImports` on every worker, now and for those that join later.

    Raises:
        ConfigError: a worker cannot load sfm-face.
    """
    try:
        client.register_plugin(MainThreadImports())
    except Exception as exc:  # noqa: BLE001 - the worker's own exception, re-raised by the client
        text = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        raise ConfigError(f"{where}: a worker cannot load sfm-face ({type(exc).__name__}: {text}); install sfm-face (the same "
                          "version) on every worker") from None


def _wait_for_workers(client: Any, config: BatchConfig) -> int:
    """Workers of the cluster that offer :data:`RESOURCE`, once there is one.

    Raises:
        ConfigError: none within ``config.worker_wait_s``.
    """
    deadline = time.monotonic() + config.worker_wait_s
    while True:
        workers = client.scheduler_info(n_workers=-1).get("workers", {})
        able = [w for w in workers.values() if float((w.get("resources") or {}).get(RESOURCE, 0)) >= 1]
        if able:
            return len(able)
        if time.monotonic() >= deadline:
            raise ConfigError(
                f"--scheduler {config.scheduler}: no worker offers the resource `{RESOURCE}` after {config.worker_wait_s:g} s "
                f"({len(workers)} worker(s) connected); start workers with `dask worker {config.scheduler} --nthreads N "
                f"--resources {RESOURCE}=1` (one capture each, on N threads)"
            )
        time.sleep(0.25)


class _Records:
    """The rows of batch.csv (this batch's captures over an earlier batch's rows) and their writing."""

    def __init__(self, folder: BatchFolder, specs: list[dict[str, Any]], title: str) -> None:
        self.folder = folder
        self.title = title
        self.order = [s["id"] for s in specs]
        self.rows: dict[str, dict[str, Any]] = dict(folder.read_rows())
        self.results: dict[str, dict[str, Any]] = {}
        for cid in self.order:  # an earlier run's figures stay visible until this one's arrive
            self.rows[cid] = {**self.rows.get(cid, {}), "id": cid, "status": "pending", "error": ""}
        self.write()

    def finish(self, result: dict[str, Any], *, attempts: int) -> dict[str, Any]:
        """Record one capture's end (its run_capture dict); returns its row."""
        cid = result["id"]
        self.results[cid] = result
        row = {
            "id": cid, "status": result.get("status", "failed"), "error": result.get("error", ""), "attempts": attempts,
            "seconds": result.get("seconds"), "stages_run": len(result.get("ran", [])), "peak_rss_mb": result.get("peak_rss_mb"),
            "worker": f"{result.get('host', '')}:{result.get('pid', '')}" if result.get("host") else "", **result.get("figures", {}),
        }
        self.rows[cid] = row
        self.write()
        return row

    def write(self) -> None:
        self.folder.write(self.rows, title=self.title)

    def close(self) -> None:
        """Mark what did not finish as interrupted, and write."""
        for cid in self.order:
            if self.rows[cid].get("status") == "pending":
                self.rows[cid]["status"] = "interrupted"
        self.write()

    def result(self, t0: float, workers: int) -> BatchResult:
        return BatchResult(out=self.folder.root, rows=[self.rows[c] for c in self.order], results=dict(self.results),
                           seconds=round(time.perf_counter() - t0, 3), workers=workers)


@dataclass(kw_only=True)
class _Capture:
    """A capture while the batch runs."""

    spec: dict[str, Any]  # its task data
    future: Any = None  # its Dask future while submitted
    key: str = ""  # the key of that future's task
    submissions: int = 0  # times submitted
    starts: int = 0  # times its task started on a worker (events): the attempts
    started_now: bool = False  # its current submission has started
    step: str = ""  # the progress step it is in


class _Driver:
    """Submits the captures, follows their events, retries those whose worker died, records each end."""

    def __init__(self, client: Any, specs: list[dict[str, Any]], config: BatchConfig, records: _Records, task: Task,
                 on_result: Callable[[dict[str, Any]], None] | None) -> None:
        self.client = client
        self.config = config
        self.records = records
        self.task = task
        self.on_result = on_result
        self.captures = {s["id"]: _Capture(spec=s) for s in specs}
        self.events: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
        self.keys: dict[str, str] = {}  # task key -> capture id
        self.completed: Any = None  # distributed.as_completed of the submitted futures
        self.finished = 0
        self.failed = 0
        #: resubmissions of a capture that never started (queued on a worker that died) are free, up to this many
        self.max_submissions = 3 * (config.retries + 1) + 10

    def run(self) -> None:
        from distributed import as_completed

        self.completed = as_completed(loop=self.client.loop)
        self.client.subscribe_topic(TOPIC, lambda event: self.events.put(event[1]))
        try:
            for c in self.captures.values():
                self.submit(c)
            while any(c.future is not None for c in self.captures.values()):
                deadline = time.monotonic() + self.config.poll_s
                while not self.completed.has_ready() and time.monotonic() < deadline:
                    time.sleep(0.05)
                done = self.completed.next_batch(block=False)
                self.drain()
                for f in done:
                    c = self.captures[self.keys[f.key]]
                    if c.future is f:  # else a submission given up already
                        self.settle(c, f)
                self.show()
        finally:
            with contextlib.suppress(Exception):
                self.client.unsubscribe_topic(TOPIC)
            self.records.close()

    def submit(self, c: _Capture) -> None:
        c.submissions += 1
        c.key = f"sfm-face-capture-{c.spec['id']}-{c.submissions}"
        c.started_now = False
        c.step = ""
        c.future = self.client.submit(run_capture, c.spec, key=c.key, pure=False, resources={RESOURCE: 1})
        self.keys[c.key] = c.spec["id"]
        self.completed.add(c.future)

    def drain(self) -> None:
        """Apply the tasks' events: starts (attempts; a capture started more than ``retries`` + 1 times is given up) and steps."""
        while True:
            try:
                msg = self.events.get_nowait()
            except queue.Empty:
                return
            c = self.captures.get(str(msg.get("id")))
            if c is None or c.future is None or msg.get("key") != c.key:
                continue  # an earlier submission's, or a capture already settled
            if msg.get("event") == "start":
                if c.started_now:  # the scheduler ran it again by itself: its worker died
                    logger.warning("%s: its worker died during attempt %d; the cluster runs it again (it resumes where it stopped)",
                                   c.spec["id"], c.starts)
                c.starts += 1
                c.started_now = True
                if c.starts > self.config.retries + 1:  # the cluster's scheduler retried it by itself past our count
                    self.client.cancel([c.future])
                    self.fail(c, self.died_message(c, c.starts - 1))
            elif msg.get("event") == "step":
                c.step = str(msg.get("step", ""))

    def settle(self, c: _Capture, f: Any) -> None:
        from distributed import KilledWorker

        if f.status == "finished":
            try:
                result = f.result()
            except Exception as exc:  # noqa: BLE001 - a result that cannot reach us is that capture's failure only
                self.fail(c, f"its result could not be fetched ({type(exc).__name__}: {exc}); run the batch again to resume it")
                return
            self.end(c, result)
            return
        exc = f.exception() if f.status == "error" else None
        if isinstance(exc, KilledWorker):
            if c.starts <= self.config.retries and c.submissions < self.max_submissions:
                if c.started_now:
                    logger.warning("%s: its worker died during attempt %d; running it again (it resumes where it stopped)",
                                   c.spec["id"], c.starts)
                self.submit(c)
                return
            self.fail(c, self.died_message(c, c.starts))
        elif exc is not None:
            text = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else ""
            self.fail(c, f"the worker could not run it ({type(exc).__name__}: {text}); install sfm-face (the same version) on every worker")
        else:
            self.fail(c, f"the scheduler dropped its task ({f.status}); run the batch again to resume it")

    def died_message(self, c: _Capture, deaths: int) -> str:
        return (f"its worker died {deaths} time(s) while running it (killed, or out of memory); run the batch again to resume it, "
                "or give each worker more memory (fewer --workers)")

    def fail(self, c: _Capture, error: str) -> None:
        self.end(c, {"id": c.spec["id"], "status": "failed", "error": error, "ran": [],
                     "figures": _figures_of(Path(c.spec["workspace"]))})

    def end(self, c: _Capture, result: dict[str, Any]) -> None:
        c.future = None  # released: the scheduler forgets the result
        row = self.records.finish(result, attempts=max(c.starts, 1))
        self.finished += 1
        self.failed += row["status"] != "done"
        self.task.advance()
        if self.on_result is not None:
            self.on_result(row)

    def show(self) -> None:
        live = [c for c in self.captures.values() if c.future is not None]
        running = [c for c in live if c.started_now]
        steps = ", ".join(f"{c.spec['id']}: {c.step}" for c in running[:2] if c.step)
        self.task.update(description=(
            f"captures: {self.finished - self.failed} done, {len(running)} running, {self.failed} failed, {len(live) - len(running)} queued"
            + (f" ({steps})" if steps else "")
        ))


def _figures_of(root: Path) -> dict[str, Any]:
    from sfm_face.batch.worker import capture_figures
    from sfm_face.workspace import Workspace

    return capture_figures(Workspace(root)) if root.is_dir() else {}
