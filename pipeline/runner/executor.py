"""Dask execution: a local cluster by default, or an existing dask.distributed scheduler.

The client is created lazily, so a fully cached run starts no cluster at all.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from types import TracebackType

from pipeline.errors import UserInputError
from pipeline.runner.tasks import TaskReportedError, TaskSpec, execute_task

log = logging.getLogger(__name__)


class DaskExecutor:
    """Runs :class:`TaskSpec` objects on dask.distributed workers.

    Parameters
    ----------
    scheduler:
        Address of an existing scheduler (``tcp://HOST:PORT``); ``None`` starts a local cluster.
    workers:
        Worker processes of the local cluster (default: all cores). Ignored with ``scheduler``.
    """

    def __init__(self, *, scheduler: str | None = None, workers: int | None = None) -> None:
        self.scheduler = scheduler
        self.workers = workers or os.cpu_count() or 1
        self._client = None
        self._cluster = None

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _ensure_client(self):  # noqa: ANN202 - distributed.Client
        if self._client is not None:
            return self._client
        from distributed import Client, LocalCluster

        if not log.isEnabledFor(logging.DEBUG):
            # distributed configures its loggers at import; keep only its warnings.
            for name in (
                "distributed",
                "distributed.scheduler",
                "distributed.nanny",
                "distributed.worker",
                "distributed.core",
                "distributed.http",
            ):
                logging.getLogger(name).setLevel(logging.WARNING)

        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout="20s")
            except OSError as exc:
                raise UserInputError(
                    f"cannot reach the dask scheduler ({exc})", field="--scheduler"
                ) from None
            log.info("connected to dask scheduler %s", self.scheduler)
        else:
            self._cluster = LocalCluster(
                n_workers=self.workers,
                threads_per_worker=1,
                processes=True,
                # A random port: concurrent runs must not fight over 8787.
                dashboard_address="127.0.0.1:0",
                host="127.0.0.1",
                silence_logs=logging.WARNING,
            )
            self._client = Client(self._cluster)
            log.info("started local dask cluster with %d workers", self.workers)
        return self._client

    def run(
        self, specs: Sequence[TaskSpec], keys: Sequence[str], out_dir: str
    ) -> Iterator[tuple[int, tuple[dict[str, str], dict]]]:
        """Submit ``specs`` and yield ``(index, (output sums, payload))`` as each completes.

        A task's exception is re-raised here with its original type, a user error
        (:class:`~pipeline.runner.tasks.TaskReportedError`) without the worker's traceback (logged
        at debug level); the tasks still pending are cancelled.
        """
        from distributed import as_completed

        client = self._ensure_client()
        futures = {}
        for i, (spec, key) in enumerate(zip(specs, keys, strict=True)):
            fut = client.submit(
                execute_task,
                spec.func,
                spec.kwargs,
                out_dir,
                spec.outputs,
                key=f"{spec.name}-{key[:16]}",
                pure=False,
                retries=1,
            )
            futures[fut] = i
        try:
            for fut in as_completed(futures):
                result = fut.result()
                if isinstance(result, TaskReportedError):
                    log.debug("task %s failed on its worker:\n%s", fut.key, result.traceback)
                    raise result.error
                yield futures[fut], result
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:  # an error or interruption: do not leave work queued on the cluster
                client.cancel(pending)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None
