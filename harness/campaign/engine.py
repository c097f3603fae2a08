"""Scale-out on Dask distributed: one code path for a LocalCluster on this machine and a remote cluster.

* default: ``distributed.LocalCluster`` with ``n_workers`` worker *processes* (one thread each: the
  landings are CPU-bound Python), started and stopped here;
* ``scheduler="tcp://host:8786"``: connect to a running scheduler (its workers must have this
  project installed at the same version: tasks are pickled by reference);
* ``processes=False``: the LocalCluster's workers are threads of this process (tests, debugging).

Every landing is one task (:func:`harness.campaign.run.execute_run`). Robustness:

* a worker process that dies loses only the task it was running; the scheduler reschedules it on
  another worker, up to ``distributed.scheduler.allowed-failures`` times (set to ``retries`` on a
  LocalCluster), then the run is recorded as ``worker_lost``;
* a task that raises (infrastructure, not a failed landing: those are rows) is retried ``retries``
  times (``Client.submit(retries=...)``), then recorded as ``error``;
* a landing that hangs is bounded inside the task (simulated-time limit in the lockstep driver and a
  wall-clock timeout around it, see ``execute_run``); if it does not stop when told, the task still
  returns its ``wall_timeout`` row and the campaign restarts that worker (the Nanny starts a fresh
  process) so the stuck thread cannot slow later runs.
"""

from __future__ import annotations

import contextlib
import logging
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from companion.errors import CompanionError
from harness.campaign.run import RunTask, base_row, execute_run, finish_row
from harness.campaign.success import Failure

log = logging.getLogger(__name__)


class EngineError(CompanionError):
    """Dask is missing or the cluster cannot be reached."""


@dataclass(frozen=True, slots=True)
class ClusterSpec:
    """Where the tasks run."""

    scheduler: str | None = None   # "tcp://host:8786": an existing cluster; None: a LocalCluster here
    n_workers: int = 2             # LocalCluster worker count
    processes: bool = True         # LocalCluster: worker processes (True) or threads of this process
    retries: int = 2               # task retries, and (LocalCluster) allowed worker deaths per task

    def __post_init__(self) -> None:
        if self.scheduler is None and not (1 <= self.n_workers <= 256):
            raise EngineError(f"--workers {self.n_workers}: expected 1..256")
        if not (0 <= self.retries <= 20):
            raise EngineError(f"--retries {self.retries}: expected 0..20")

    def describe(self) -> str:
        if self.scheduler:
            return f"Dask cluster at {self.scheduler}"
        kind = "processes" if self.processes else "threads in this process"
        return f"Dask LocalCluster, {self.n_workers} worker {kind}"


def _import_distributed():
    try:
        import dask
        import distributed
    except ImportError as exc:
        raise EngineError('companion campaign needs Dask distributed: pip install "dask[distributed]"') from exc
    return dask, distributed


@contextlib.contextmanager
def open_client(spec: ClusterSpec) -> Iterator[Any]:
    """A ``distributed.Client`` for ``spec``; a LocalCluster is shut down on exit.

    Raises
    ------
    EngineError
        Dask is not installed, or the scheduler cannot be reached.
    """
    dask, distributed = _import_distributed()
    quiet = logging.getLogger("distributed")
    level = quiet.level
    if not log.isEnabledFor(logging.INFO):
        quiet.setLevel(logging.ERROR)   # its INFO chatter (scheduler/nanny start and stop) is not ours
    try:
        yield from _client(spec, dask, distributed)
    finally:
        quiet.setLevel(level)


def _client(spec: ClusterSpec, dask: Any, distributed: Any) -> Iterator[Any]:
    if spec.scheduler:
        try:
            client = distributed.Client(spec.scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise EngineError(f"cannot reach the Dask scheduler at {spec.scheduler}: {exc}") from exc
        try:
            yield client
        finally:
            client.close()
        return
    with dask.config.set({"distributed.scheduler.allowed-failures": spec.retries}):
        cluster = distributed.LocalCluster(n_workers=spec.n_workers, threads_per_worker=1,
                                           processes=spec.processes, dashboard_address="127.0.0.1:0",
                                           silence_logs=logging.ERROR)
        try:
            client = distributed.Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()


def n_workers_of(client: Any) -> int:
    try:
        return len(client.scheduler_info(n_workers=-1)["workers"])
    except TypeError:   # older distributed: no n_workers argument
        return len(client.scheduler_info()["workers"])


def _failed_row(task: RunTask, failure: Failure, reason: str) -> dict[str, Any]:
    row = base_row(task)
    row.update(run_wall_s=float("nan"), worker="", zombie=False)
    return finish_row(row, task, None, None, failure, reason)


def run_tasks(client: Any, tasks: Sequence[RunTask], *, retries: int = 2,
              on_row: Callable[[dict[str, Any]], None] | None = None,
              restart_zombies: bool = True) -> list[dict[str, Any]]:
    """Submit every task, collect one row per task (in completion order), call ``on_row`` for each.

    On KeyboardInterrupt the unfinished tasks are cancelled and the rows so far returned (the
    caller sees ``len(rows) < len(tasks)``).
    """
    _dask, distributed = _import_distributed()
    token = uuid.uuid4().hex[:8]
    futures = {}
    for i, t in enumerate(tasks):
        key = f"landing-{token}-{i:06d}-s{t.spec.campaign_seed}-i{t.spec.index}"
        fut = client.submit(execute_run, t, key=key, pure=False, retries=retries)
        futures[fut] = t
    rows: list[dict[str, Any]] = []
    try:
        for fut in distributed.as_completed(list(futures)):
            task = futures.pop(fut)
            if fut.status == "finished":
                row = fut.result()
            else:
                exc = fut.exception()
                if isinstance(exc, distributed.KilledWorker):
                    row = _failed_row(task, Failure.WORKER_LOST, f"worker died on every attempt: {exc}")
                else:
                    row = _failed_row(task, Failure.ERROR, f"task failed after {retries} retries: "
                                                           f"{type(exc).__name__}: {exc}")
            fut.release()
            if row.get("zombie") and restart_zombies and row.get("worker"):
                _restart(client, row["worker"])
            rows.append(row)
            if on_row is not None:
                on_row(row)
    except KeyboardInterrupt:
        log.warning("interrupted: cancelling %d unfinished runs", len(futures))
        client.cancel(list(futures))
    return rows


def _restart(client: Any, address: str) -> None:
    t0 = time.perf_counter()
    try:
        client.restart_workers([address], raise_for_error=False)
        log.warning("restarted worker %s after a run that would not stop (%.1f s)", address,
                    time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 -- no nanny (threads), or an older distributed
        log.warning("could not restart worker %s (%s); a stuck run may slow it down", address, exc)
