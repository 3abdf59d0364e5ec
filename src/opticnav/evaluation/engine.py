"""The engine of batch work: Dask's distributed scheduler, on this machine or on a cluster.

``Engine(EngineOptions(...))`` is a context manager; ``engine.submit(fn, *args)`` returns a
``concurrent.futures.Future`` of a ``TaskDone`` (the value and where and how long it ran).

* **local** (the default): a ``dask.distributed.LocalCluster`` of ``workers`` worker
  processes (default: the CPUs this process may use), one thread each, under nannies; a
  worker gets its next task when it is free, and the workers run no profiler
  (``_LOCAL_CONFIG``).
* **scheduler** ``tcp://HOST:PORT``: an existing cluster. Its workers must have the same
  opticnav installed (checked: ``InputError`` otherwise) and see the input files at the same
  paths (shared storage, as usual with Dask); functions and arguments travel pickled.
* **inline**: each task runs in this process at submit (no cluster: one job).

Every task runs through ``run_task``. In a Dask worker it runs numba and OpenCV on ONE
thread (a worker process per core is the parallelism; several threads per process would
oversubscribe the cores), and the tasks of one worker process run one at a time: numba's
``workqueue`` threading layer (``opticnav/__init__.py``: it survives fork, OpenMP does
not) aborts the process when two Python threads launch parallel kernels at once, so a
worker started with ``--nthreads 2`` is safe, only not faster. Dask's nannies start worker
processes by spawn (``distributed.worker.multiprocessing-method``), never by fork.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import os
import re
import socket
import threading
import time
from dataclasses import dataclass, field

from opticnav.errors import InputError

__all__ = ["EngineOptions", "Engine", "TaskInfo", "TaskDone", "run_task", "machine_workers"]

_ADDRESS = re.compile(r"^(tcp|tls|ucx|inproc)://[^\s/:]+(:\d+)?$")


def machine_workers() -> int:
    """The CPUs this process may use (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class EngineOptions:
    """scheduler: address of a running Dask scheduler (``tcp://HOST:PORT``), or None for a
    local cluster; workers: local worker processes (None: ``machine_workers()``; not with
    ``scheduler``); inline: no cluster, tasks run in this process (not with the others);
    connect_timeout_s: how long to try to reach the scheduler and see a worker there."""

    scheduler: str | None = None
    workers: int | None = None
    inline: bool = False
    connect_timeout_s: float = 30.0

    def __post_init__(self):
        if self.scheduler is not None:
            if not isinstance(self.scheduler, str) or not _ADDRESS.match(self.scheduler):
                raise ValueError(f"EngineOptions.scheduler: expected tcp://HOST:PORT, got "
                                 f"{self.scheduler!r}")
            if self.workers is not None:
                raise ValueError("EngineOptions.workers: local workers and a scheduler "
                                 "exclude each other")
        w = self.workers
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
            raise ValueError(f"EngineOptions.workers: expected an integer >= 1, got {w!r}")
        if not isinstance(self.inline, bool):
            raise ValueError("EngineOptions.inline: expected a bool")
        if self.inline and self.scheduler is not None:
            raise ValueError("EngineOptions.inline: no scheduler with inline tasks")
        t = self.connect_timeout_s
        if isinstance(t, bool) or not isinstance(t, int | float) or not t > 0:
            raise ValueError(f"EngineOptions.connect_timeout_s: expected a number > 0, "
                             f"got {t!r}")

    @property
    def mode(self) -> str:
        return "inline" if self.inline else ("scheduler" if self.scheduler else "local")


@dataclass(frozen=True)
class TaskInfo:
    """Where and when a task ran: the worker's address and name ('inline' in this process),
    host, process id, start (Unix time, s), compute time (s, wall time inside the worker)
    and the CPU time of the thread that ran it (s: unlike the wall time, not stretched by
    other processes sharing the cores)."""

    worker: str
    name: str
    host: str
    pid: int
    start_unix_s: float
    compute_s: float
    cpu_s: float = 0.0

    def to_json(self) -> dict:
        return {"worker": self.worker, "worker_name": self.name, "host": self.host,
                "pid": self.pid, "start_unix_s": self.start_unix_s,
                "compute_s": self.compute_s, "cpu_s": self.cpu_s}


@dataclass(frozen=True)
class TaskDone:
    value: object
    info: TaskInfo


#: the local cluster's Dask settings: a worker is handed its next task when it finishes one
#: (no task queued ahead on a worker: the study's last tasks go to whichever worker is free
#: first, and a task's inputs are a few paths, nothing to prefetch), and no statistical
#: profiler sampling the task's stack every 10 ms. An external cluster keeps its own.
_LOCAL_CONFIG = {"distributed.scheduler.worker-saturation": 1.0,
                 "distributed.worker.profile.enabled": False}

_LOCK = threading.Lock()  # one task at a time per worker process (numba's workqueue layer)
_CV2_ONE_THREAD: list[bool] = []


def _dask_worker():
    try:
        from distributed import get_worker

        return get_worker()
    except (ImportError, ValueError):
        return None


def _one_thread() -> None:
    import numba

    numba.set_num_threads(1)  # per calling thread in numba: set for every task
    if not _CV2_ONE_THREAD:
        import cv2

        cv2.setNumThreads(1)
        _CV2_ONE_THREAD.append(True)


def run_task(fn, *args) -> TaskDone:
    """Run ``fn(*args)`` as a task of the engine (module docstring): ``TaskDone``."""
    worker = _dask_worker()
    if worker is None:
        start, t0, c0 = time.time(), time.perf_counter(), time.thread_time()
        value = fn(*args)
        return TaskDone(value, TaskInfo("inline", "inline", socket.gethostname(), os.getpid(),
                                        start, time.perf_counter() - t0,
                                        time.thread_time() - c0))
    with _LOCK:
        _one_thread()
        start, t0, c0 = time.time(), time.perf_counter(), time.thread_time()
        value = fn(*args)
        compute, cpu = time.perf_counter() - t0, time.thread_time() - c0
    return TaskDone(value, TaskInfo(str(worker.address), str(worker.name),
                                    socket.gethostname(), os.getpid(), start, compute, cpu))


def _worker_version() -> str:
    import opticnav

    return opticnav.__version__


@dataclass
class Engine:
    """Runs tasks as the options say (module docstring). Use as a context manager."""

    options: EngineOptions = field(default_factory=EngineOptions)
    start_s: float = 0.0
    _client: object = None
    _cluster: object = None
    _executor: object = None

    def __enter__(self) -> Engine:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        if self._executor is not None or self.options.inline:
            return
        t0 = time.perf_counter()
        from distributed import Client, LocalCluster

        if self.options.scheduler is None:
            import dask

            n = self.options.workers or machine_workers()
            with dask.config.set(_LOCAL_CONFIG):  # read by the scheduler and the nannies
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1,
                                             processes=True, dashboard_address=":0",
                                             silence_logs=logging.ERROR)
            self._client = Client(self._cluster)
        else:
            addr = self.options.scheduler
            t = self.options.connect_timeout_s
            try:
                self._client = Client(addr, timeout=f"{t}s")
                self._client.wait_for_workers(1, timeout=t)
            except (OSError, TimeoutError) as e:
                self.close()
                raise InputError(f"no Dask scheduler with workers at {addr} ({e})",
                                 field="--scheduler") from None
            self._check_workers()
        self._executor = self._client.get_executor(pure=False)
        self.start_s = time.perf_counter() - t0

    def _check_workers(self) -> None:
        from opticnav import __version__

        try:
            versions = self._client.run(_worker_version)
        except Exception as e:  # noqa: BLE001 - e.g. opticnav not importable on a worker
            self.close()
            raise InputError(f"the workers of {self.options.scheduler} cannot run opticnav "
                             f"({type(e).__name__}: {e}); install it on every worker",
                             field="--scheduler") from None
        bad = {w: v for w, v in versions.items() if v != __version__}
        if bad:
            self.close()
            raise InputError(f"workers run another opticnav than this one ({__version__}): "
                             + ", ".join(f"{w} has {v}" for w, v in bad.items()),
                             field="--scheduler")

    def close(self) -> None:
        for obj in (self._client, self._cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - closing is best effort
                    pass
        self._client = self._cluster = self._executor = None

    def submit(self, fn, *args) -> cf.Future:
        """A future of ``TaskDone`` for ``fn(*args)`` (inline: already done)."""
        if self.options.inline:
            f: cf.Future = cf.Future()
            try:
                f.set_result(run_task(fn, *args))
            except BaseException as e:  # noqa: BLE001 - handed to the caller as a future would
                f.set_exception(e)
            return f
        if self._executor is None:
            raise RuntimeError("Engine.submit: the engine is not open")
        return self._executor.submit(run_task, fn, *args)

    def workers(self) -> dict[str, str]:
        """{address: name} of the workers (inline: {'inline': 'inline'})."""
        if self.options.inline:
            return {"inline": "inline"}
        if self._client is None:
            return {}
        info = self._client.scheduler_info(n_workers=-1)["workers"]
        return {addr: str(w.get("name", addr)) for addr, w in info.items()}

    @property
    def address(self) -> str:
        if self.options.inline:
            return "inline"
        return "" if self._client is None else str(self._client.scheduler.address)
