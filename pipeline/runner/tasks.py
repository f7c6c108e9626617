"""Tasks: the unit of work the runner caches and sends to dask workers."""

from __future__ import annotations

import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import OutputSpaceError, StageError, UserInputError
from pipeline.io.checksum import sha256_file

#: A task function: keyword arguments in, a small JSON-able payload out. It must write its
#: outputs atomically (pipeline.io.atomic) to the absolute paths it is given.
TaskFunc = Callable[..., Mapping[str, Any] | None]


@dataclass(frozen=True)
class TaskSpec:
    """One cacheable unit of work.

    Attributes
    ----------
    name:
        Unique within its stage (e.g. ``chunk-r000c001``).
    func:
        Module-level function (picklable), run on a worker as ``func(**kwargs)``.
    kwargs:
        Arguments; paths in them are absolute.
    outputs:
        Files the task writes, relative to OUT.
    inputs:
        Files whose content keys the cache (their SHA-256 enters the cache key).
    params:
        JSON-able parameters that key the cache (stage parameters, window, grid...).
    """

    name: str
    func: TaskFunc
    kwargs: Mapping[str, Any]
    outputs: tuple[str, ...]
    inputs: tuple[Path, ...] = ()
    params: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskResult:
    """What a finished (or cached) task produced."""

    name: str
    outputs: dict[str, str]  # relative path -> sha256
    payload: dict[str, Any]
    cached: bool


@dataclass(frozen=True)
class TaskReportedError:
    """A task's error whose message says all (a user error: bad input; a full disk), returned
    as the task's result instead of raised.

    Raised on the worker, dask would log it as a crashed task, retry it (a full disk stays
    full), and pickle it with its cause chain, which fails for some library causes (GDAL/OGR
    errors), turning it into a bare crash. The executor raises ``error`` in the client;
    ``traceback`` is the worker's, for debug logs.
    """

    error: UserInputError | OutputSpaceError
    traceback: str


def execute_task(
    func: TaskFunc, kwargs: Mapping[str, Any], out_dir: str, outputs: tuple[str, ...]
) -> tuple[dict[str, str], dict[str, Any]] | TaskReportedError:
    """Run one task on a worker; return the outputs' checksums and the task's payload.

    A task whose file set is only known once it ran (the twin's tiles) lists the extra files,
    relative to OUT, under the payload key ``_outputs``; they are checksummed and cached too.
    A :class:`~pipeline.errors.UserInputError` or :class:`~pipeline.errors.OutputSpaceError`
    comes back as a :class:`TaskReportedError`.
    """
    try:
        payload = dict(func(**kwargs) or {})
    except (UserInputError, OutputSpaceError) as exc:
        # the message states its cause; the chain (library exceptions) stays on the worker
        trace = "".join(traceback.format_exception(exc))
        exc.__cause__ = exc.__context__ = exc.__traceback__ = None
        return TaskReportedError(exc, trace)
    extra = payload.pop("_outputs", [])
    sums: dict[str, str] = {}
    for rel in dict.fromkeys([*outputs, *extra]):
        path = Path(out_dir) / rel
        if not path.is_file():
            raise StageError(f"task {func.__name__} did not write its output {rel}")
        sums[rel] = sha256_file(path)
    return sums, payload
