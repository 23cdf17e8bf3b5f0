"""Where a campaign's tasks run: worker processes on this machine, or a Dask cluster.

Both executors run `run_task` on each task and hand every outcome to ``on_result`` as it
arrives, in whatever order the tasks finish; neither changes a result (a task depends
only on itself). A task whose worker dies is run again on another worker, up to
``retries`` more times; the tasks of the workers that live on are not touched. A task
that raises is not retried (it would raise again): its outcome carries the error.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from valvebench.campaign.plan import Task
from valvebench.runner import GroupResult, run_group, software_versions, warm_up

DEFAULT_RETRIES = 2
"""Times a task whose worker died is run again before it counts as failed."""

CONNECT_TIMEOUT_S = 10.0
"""How long to try to reach a Dask scheduler before giving up."""

_QUIET_LOGGERS = ("distributed", "distributed.client")
"""Loggers of the Dask client silenced while a campaign uses it (the campaign reports what they would)."""

OnResult = Callable[[int, "TaskOutcome"], None]


class ExecutorError(RuntimeError):
    """The executor could not start (an unreachable scheduler, a cluster that did not come up)."""


@dataclass
class TaskOutcome:
    """What a worker returns for one task: the group's result, or why there is none."""

    group: GroupResult | None
    error: str | None = None
    wall_s: float = 0.0
    worker: str = ""
    versions: dict[str, str] = field(default_factory=dict)


_warm = False


def warm_once() -> None:
    """Load the compiled kernels into this process, once (`valvebench.runner.warm_up`).

    The local pool's fork server calls it as it starts (`valvebench.campaign._preload`),
    so that its workers are forked warm; a Dask worker calls it before its first task.
    """
    global _warm
    if not _warm:
        warm_up()
        _warm = True


def run_task(task: Task) -> TaskOutcome:
    """Run one task in this process: `valvebench.runner.run_group` of its scenario and group.

    The kernels are loaded first if they are not (outside the task's wall time). An
    error of the run is returned, not raised: it is the run's, not the worker's.
    """
    warm_once()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    t0 = time.perf_counter()
    try:
        result = run_group(task.scenario, task.group)
    except Exception as exc:  # noqa: BLE001 - any failure of the run is reported as the run's outcome
        return TaskOutcome(None, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0, worker, software_versions())
    return TaskOutcome(result, None, time.perf_counter() - t0, worker, software_versions())


def _lost(retries: int) -> str:
    return f"its worker died {retries + 1} times (the task was tried on {retries + 1} workers)"


# --- worker processes on this machine -----------------------------------------------------------


def _worker_main(conn: Connection) -> None:
    """A local worker: run the tasks the pool sends until it sends None or goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the pool's to handle
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        index, task = message
        conn.send(("started", index, os.getpid()))
        conn.send(("done", index, run_task(task)))


@dataclass
class _Worker:
    process: Any
    conn: Connection
    task: int | None = None


class LocalPool:
    """Worker processes on this machine, one a core by default.

    Each worker is a process forked from a server that has imported the bench and
    loaded its compiled kernels, so a new worker starts warm in a few milliseconds; each
    runs one task at a time. A
    worker that dies (killed, out of memory) costs its own task only: that task goes
    back to the front of the queue and a fresh worker takes the dead one's place.

    ``on_start(task_index, pid)``, if given, is called when a worker starts a task.
    """

    def __init__(self, workers: int | None = None, retries: int = DEFAULT_RETRIES,
                 on_start: Callable[[int, int], None] | None = None) -> None:
        self.workers = workers or default_workers()
        self.retries = retries
        self.on_start = on_start
        self.attempts: dict[int, int] = {}
        self.startup_s = 0.0

    @property
    def description(self) -> str:
        return f"local pool of {self.workers} worker process{'es' if self.workers != 1 else ''}"

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def execute(self, tasks: Sequence[Task], on_result: OnResult) -> None:
        """Run every task; ``on_result(index, outcome)`` as each one ends (in this thread)."""
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["valvebench.campaign._preload"])
        queue = deque(sorted(range(len(tasks)), key=lambda i: -tasks[i].sim_s))  # long tasks first
        self.attempts = {i: 0 for i in range(len(tasks))}
        finished: set[int] = set()
        workers: list[_Worker] = []
        t0 = time.perf_counter()
        try:
            while len(finished) < len(tasks):
                while len(workers) < min(self.workers, len(tasks) - len(finished)):
                    workers.append(self._spawn(context))
                if not self.startup_s:
                    self.startup_s = time.perf_counter() - t0
                for worker in workers:
                    if worker.task is None and queue:
                        worker.task = queue.popleft()
                        self.attempts[worker.task] += 1
                        try:
                            worker.conn.send((worker.task, tasks[worker.task]))
                        except OSError:
                            pass  # it died: its sentinel tells below
                ready = set(wait([w.conn for w in workers] + [w.process.sentinel for w in workers]))
                for worker in [w for w in workers if w.conn in ready or w.process.sentinel in ready]:
                    if self._drain(worker, finished, on_result):
                        continue
                    workers.remove(worker)
                    worker.conn.close()
                    if worker.task is None:
                        continue
                    if self.attempts[worker.task] <= self.retries:
                        queue.appendleft(worker.task)  # only the dead worker's task is run again
                    else:
                        finished.add(worker.task)
                        on_result(worker.task, TaskOutcome(None, _lost(self.retries)))
        finally:
            self._stop(workers)

    def _spawn(self, context: Any) -> _Worker:
        parent, child = context.Pipe()
        process = context.Process(target=_worker_main, args=(child,), daemon=True, name="valvebench-campaign-worker")
        process.start()
        child.close()  # the worker's end lives in the worker only: its death reads as end of file here
        return _Worker(process, parent)

    def _drain(self, worker: _Worker, finished: set[int], on_result: OnResult) -> bool:
        """Handle every message the worker has sent; False if it is dead."""
        try:
            while worker.conn.poll():
                kind, index, payload = worker.conn.recv()
                if kind == "started":
                    if self.on_start is not None:
                        self.on_start(index, payload)
                    continue
                worker.task = None
                finished.add(index)
                on_result(index, payload)
        except (EOFError, OSError):
            return False
        return worker.process.is_alive()

    @staticmethod
    def _stop(workers: list[_Worker]) -> None:
        for worker in workers:
            try:
                worker.conn.send(None)
            except OSError:
                pass
        for worker in workers:
            worker.process.join(timeout=2.0)
            if worker.process.is_alive():  # still in a task (the campaign was interrupted)
                worker.process.kill()
                worker.process.join()
            worker.conn.close()


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# --- a Dask cluster ---------------------------------------------------------------------------


class DaskExecutor:
    """The workers of a ``dask.distributed`` cluster: a scheduler's, or a `LocalCluster` started here.

    The scheduler runs each task on one worker thread; when a worker dies it reschedules
    that worker's tasks on the others (a `LocalCluster`'s nanny restarts the worker), at
    most ``retries`` times a task (``distributed.scheduler.allowed-failures``: set here
    for a `LocalCluster`, the scheduler's own configuration otherwise). The workers of a
    scheduler must have this version of valvebench installed.
    """

    def __init__(self, scheduler: str | None = None, local_workers: int | None = None,
                 retries: int = DEFAULT_RETRIES, connect_timeout_s: float = CONNECT_TIMEOUT_S) -> None:
        if (scheduler is None) == (local_workers is None):
            raise ValueError("give a scheduler address or a number of local workers")
        self.scheduler = scheduler
        self.local_workers = local_workers
        self.retries = retries
        self.connect_timeout_s = connect_timeout_s
        self.client: Any = None
        self.cluster: Any = None
        self.startup_s = 0.0
        self.attempts: dict[int, int] = {}
        self._log_levels: dict[str, int] = {}

    @property
    def description(self) -> str:
        if self.scheduler is not None:
            workers = len(self.client.nthreads()) if self.client else "?"
            return f"Dask cluster of scheduler {self.scheduler} ({workers} workers at the start)"
        return f"Dask LocalCluster of {self.local_workers} worker process{'es' if self.local_workers != 1 else ''}"

    def __enter__(self) -> DaskExecutor:
        """Connect to the scheduler, or start the LocalCluster; `ExecutorError` if that fails."""
        t0 = time.perf_counter()
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise ExecutorError(f"dask.distributed is not installed ({exc}); pip install 'dask[distributed]'") from exc
        if self.scheduler is not None:
            from distributed.comm.addressing import parse_address, parse_host_port

            try:
                scheme, location = parse_address(self.scheduler)
                if scheme in ("tcp", "tls"):
                    parse_host_port(location)
            except ValueError as exc:
                raise ExecutorError(f"{self.scheduler!r} is not a scheduler address like tcp://HOST:8786 ({exc})") from None
        # the campaign reports a lost or unreachable scheduler itself; the client's own log of
        # its reconnection attempts (tracebacks on stderr) is not for the user
        self._log_levels = {name: logging.getLogger(name).level for name in _QUIET_LOGGERS}
        for name in _QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.CRITICAL)
        try:
            if self.scheduler is not None:
                self.client = Client(self.scheduler, timeout=self.connect_timeout_s, set_as_default=False)
            else:
                with dask.config.set({"distributed.scheduler.allowed-failures": self.retries}):
                    self.cluster = LocalCluster(n_workers=self.local_workers, threads_per_worker=1, processes=True,
                                                dashboard_address=None, silence_logs=logging.ERROR)
                self.client = Client(self.cluster, set_as_default=False)
        except Exception as exc:  # noqa: BLE001 - whatever the cause, the campaign cannot start
            self.__exit__()
            where = f"the Dask scheduler at {self.scheduler}" if self.scheduler else "a Dask LocalCluster"
            raise ExecutorError(f"cannot reach {where}: {type(exc).__name__}: {exc}") from exc
        self.startup_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc: object) -> None:
        for closable in (self.client, self.cluster):
            if closable is not None:
                try:
                    closable.close()
                except Exception:  # noqa: BLE001 - closing what may already be gone
                    pass
        self.client = self.cluster = None
        for name, level in self._log_levels.items():
            logging.getLogger(name).setLevel(level)
        self._log_levels = {}

    def execute(self, tasks: Sequence[Task], on_result: OnResult) -> None:
        """Submit every task; ``on_result(index, outcome)`` as each one ends (in this thread).

        If the scheduler goes away, the tasks not done end with that error.
        """
        from distributed import as_completed

        token = f"{os.getpid()}-{time.monotonic_ns()}"
        order = sorted(range(len(tasks)), key=lambda i: -tasks[i].sim_s)  # long tasks first
        futures = {}
        for i in order:
            task = tasks[i]
            future = self.client.submit(run_task, task, key=f"valvebench-{token}-run{task.run}-group{task.group}",
                                        pure=False)
            futures[future.key] = (i, future)
        done: set[int] = set()
        try:
            for future in as_completed([future for _, future in futures.values()], loop=self.client.loop):
                index = futures[future.key][0]
                done.add(index)
                on_result(index, self._outcome(future))
        except Exception as exc:  # noqa: BLE001 - the scheduler or the connection to it is gone
            for index, _ in futures.values():
                if index not in done:
                    on_result(index, TaskOutcome(None, f"the Dask cluster failed: {type(exc).__name__}: {exc}"))
        finally:
            for _, future in futures.values():
                future.release()

    def _outcome(self, future: Any) -> TaskOutcome:
        if future.status == "finished":
            return future.result()
        if future.status == "cancelled":
            return TaskOutcome(None, "cancelled by the Dask cluster (was the scheduler lost?)")
        exc = future.exception()
        if type(exc).__name__ == "KilledWorker":
            return TaskOutcome(None, f"its worker died on every try the scheduler allows ({exc})")
        return TaskOutcome(None, f"{type(exc).__name__}: {exc}")
