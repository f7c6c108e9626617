"""Errors of twin-pipeline: one root, stdlib mix-ins where they fit.

User errors (bad input, bad arguments) derive from :class:`UserInputError` and map to exit
code 2 in the CLI. Their message names the file, the field or pixel, and what was expected.
"""

from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """Root of every error raised by twin-pipeline."""


class UserInputError(PipelineError, ValueError):
    """Bad input or arguments: exit code 2.

    Parameters
    ----------
    message:
        What is wrong and what was expected.
    path:
        The file concerned, if any.
    field:
        The key path, band, pixel or attribute concerned, if any (e.g. ``stages.ingest.gsd_m``).
    """

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None):
        self.path = str(path) if path is not None else None
        self.field = field
        self.detail = message
        super().__init__(self._format())

    def __reduce__(self) -> tuple:
        # rebuilt without calling __init__: subclasses take other arguments (MissingChannelError
        # wants the channel and the layers), and a task's error crosses to the client pickled
        return _rebuild_user_error, (type(self), self.args, dict(self.__dict__))

    def _format(self) -> str:
        where = []
        if self.path:
            where.append(self.path)
        if self.field:
            where.append(self.field)
        prefix = ": ".join(where)
        return f"{prefix}: {self.detail}" if prefix else self.detail


def _rebuild_user_error(
    cls: type[UserInputError], args: tuple, state: dict[str, object]
) -> UserInputError:
    # the constructor of the instance layout (OSError's for InputIOError, whose MRO lists
    # ValueError first), without __init__
    builtin = (b for b in cls.__mro__ if b.__module__ == "builtins")
    solid = max(builtin, key=lambda b: b.__basicsize__)
    exc = solid.__new__(cls, *args)
    exc.args = args
    exc.__dict__.update(state)
    return exc


class WorkflowError(UserInputError):
    """A workflow file is missing, unparsable, or fails validation."""


class InputDataError(UserInputError):
    """An input dataset (raster, point cloud, vector, JSON) is missing, corrupt or unusable."""


class InputIOError(InputDataError, OSError):
    """An input file cannot be opened or read (missing, truncated, not the expected format)."""


class OutputPathError(UserInputError):
    """An output folder cannot be created where the user asked (a file is there, the parent
    cannot hold folders, no permission)."""


class OutputSpaceError(PipelineError, OSError):
    """An output file could not be written because its file system is full (exit code 1:
    the machine, not the input; the message names the file and the space left)."""


class CRSError(InputDataError):
    """A coordinate reference system is missing, unsupported or inconsistent."""


class RunLockedError(PipelineError, RuntimeError):
    """Another run holds the lock on the same output folder."""


class StageError(PipelineError, RuntimeError):
    """A stage failed while running (not a user error)."""


class SchemaCheckError(PipelineError):
    """Checked-in JSON schemas differ from the ones the models generate."""
