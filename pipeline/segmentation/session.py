"""ONNX Runtime sessions for model cards: load, check the card against the graph, cache.

One session per process: :func:`load_model` is cached on the resolved model path (and its
modification time), so every tile a worker process handles reuses the same session. The CPU
execution provider is always used; CUDA is put first when onnxruntime offers it.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import onnxruntime as ort

from pipeline.errors import InputDataError
from pipeline.segmentation.card import ModelCard, ModelCardError, card_path_for, read_card

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
DEFAULT_MODEL = "building-rgbn-unet8"
NDSM_RULE = "ndsm-rule"


class ModelFileError(InputDataError):
    """A model file is missing or is not a loadable ONNX graph."""


class CardGraphMismatchError(ModelCardError):
    """The card and the ONNX graph disagree (input rank, channel count, window, classes)."""


def resolve_model(name_or_path: str | Path) -> tuple[Path | None, Path]:
    """(onnx path or None for a rule, card path) of a bundled name or a path.

    A bundled name is looked up in ``pipeline/models`` (``NAME.onnx`` + ``NAME.card.yaml``, or
    only ``NAME.card.yaml`` for a rule). A path may name the ``.onnx`` or the card.
    """
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        onnx_path = MODELS_DIR / f"{p.name}.onnx"
        for suffix in (".card.yaml", ".card.json"):
            card = MODELS_DIR / f"{p.name}{suffix}"
            if card.exists():
                return (onnx_path if onnx_path.exists() else None), card
        bundled = sorted(c.name.split(".card.")[0] for c in MODELS_DIR.glob("*.card.*"))
        raise ModelFileError(f"no bundled model {p.name!r}; bundled: {bundled}", path=p)
    if p.name.endswith((".card.yaml", ".card.yml", ".card.json")):
        stem = p.name.split(".card.")[0]
        onnx_path = p.with_name(stem + ".onnx")
        return (onnx_path if onnx_path.exists() else None), p
    if not p.exists():
        raise ModelFileError("model file does not exist", path=p)
    return p, card_path_for(p)


def providers() -> list[str]:
    """CUDA first when onnxruntime has it, always CPU."""
    have = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in have]


def worker_cores() -> int:
    """Cores this process should use: its dask worker's threads, else the CPU affinity.

    The local cluster runs one single-threaded worker process per core, so a session (and
    OpenCV) in a worker takes 1 thread; 2 threads per worker on 2 cores would oversubscribe.
    """
    try:
        from distributed import get_worker

        return max(1, int(get_worker().state.nthreads))
    except (ImportError, ValueError, AttributeError):
        pass
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_threads() -> int:
    """Threads for onnxruntime and OpenCV: ``TWIN_ORT_THREADS``, else :func:`worker_cores`."""
    return int(os.environ.get("TWIN_ORT_THREADS", "0")) or worker_cores()


def make_session(onnx_path: Path, *, threads: int | None = None) -> ort.InferenceSession:
    """An onnxruntime session: all graph optimisations, sequential execution, ``threads``.

    ``threads`` intra-op threads (default ``TWIN_ORT_THREADS``, else :func:`worker_cores`);
    one thread runs in the calling thread, without spinning thread-pool threads.
    """
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    n = threads or default_threads()
    opts.intra_op_num_threads = n
    opts.inter_op_num_threads = 1
    if n > 1:
        # spinning pool threads burn a core another worker process may need (shared machine)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(onnx_path), sess_options=opts, providers=providers())
    except Exception as exc:  # onnxruntime raises its own (non-exported) error types
        raise ModelFileError(
            f"not a loadable ONNX model ({type(exc).__name__}: {str(exc)[:200]})", path=onnx_path
        ) from exc


def check_card_against_graph(
    card: ModelCard, session: ort.InferenceSession, *, model: Path, card_path: Path
) -> None:
    """Raise :class:`CardGraphMismatchError` unless the graph fits the card.

    Checked: one (or the named) float input of rank 4, its channel dimension equals the number
    of card channels, static spatial dimensions equal ``window_px``, and the output's class
    dimension equals the number of card classes (when static).
    """
    inputs = session.get_inputs()
    where = f"model {model.name}"
    if card.input_name is not None:
        named = [i for i in inputs if i.name == card.input_name]
        if not named:
            raise CardGraphMismatchError(
                f"{where} has no input {card.input_name!r} (inputs: {[i.name for i in inputs]})",
                path=card_path,
                field="input_name",
            )
        inp = named[0]
    elif len(inputs) != 1:
        raise CardGraphMismatchError(
            f"{where} has {len(inputs)} inputs; name one in the card",
            path=card_path,
            field="input_name",
        )
    else:
        inp = inputs[0]
    shape = list(inp.shape)
    if len(shape) != 4:
        raise CardGraphMismatchError(
            f"{where} input {inp.name!r} has rank {len(shape)} ({shape}); expected NCHW rank 4",
            path=card_path,
            field="channels",
        )
    n_ch = len(card.channels)
    if isinstance(shape[1], int) and shape[1] != n_ch:
        raise CardGraphMismatchError(
            f"{where} input {inp.name!r} takes {shape[1]} channels; the card lists {n_ch} "
            f"({card.channel_names})",
            path=card_path,
            field="channels",
        )
    for dim in shape[2:]:
        if isinstance(dim, int) and dim != card.window_px:
            raise CardGraphMismatchError(
                f"{where} input is {shape[2:]} px; the card's window_px is {card.window_px}",
                path=card_path,
                field="window_px",
            )
    out = session.get_outputs()[0]
    if len(out.shape) != 4 or (isinstance(out.shape[1], int) and out.shape[1] != len(card.classes)):
        raise CardGraphMismatchError(
            f"{where} output {out.name!r} has shape {out.shape}; expected (N, "
            f"{len(card.classes)} classes, H, W)",
            path=card_path,
            field="classes",
        )


def _open(
    name_or_path: str | Path, threads: int | None
) -> tuple[ModelCard, ort.InferenceSession | None]:
    onnx_path, card_path = resolve_model(name_or_path)
    card = read_card(card_path)
    if card.kind == "rule":
        return card, None
    if onnx_path is None:
        raise ModelFileError(
            f"card {card_path.name} is kind 'onnx' but no .onnx lies beside it", path=card_path
        )
    session = make_session(onnx_path, threads=threads)
    check_card_against_graph(card, session, model=onnx_path, card_path=card_path)
    return card, session


@functools.lru_cache(maxsize=8)
def _cached(key: str, mtime_ns: int, threads: int | None):  # noqa: ANN202
    return _open(key, threads)


def load_model(
    name_or_path: str | Path = DEFAULT_MODEL, *, threads: int | None = None
) -> tuple[ModelCard, ort.InferenceSession | None]:
    """Card and session of a bundled model name or a model path, cached per process.

    Returns ``(card, None)`` for a rule card (``kind: rule``, e.g. ``ndsm-rule``).

    Raises
    ------
    ModelFileError
        Unknown name, missing file, or not ONNX.
    ModelCardError, CardGraphMismatchError
        Card missing, invalid, or not matching the graph.
    """
    onnx_path, card_path = resolve_model(name_or_path)
    target = onnx_path or card_path
    key = str(target.resolve())
    return _cached(
        key if onnx_path else str(card_path.resolve()), target.stat().st_mtime_ns, threads
    )


@contextmanager
def open_model(
    name_or_path: str | Path = DEFAULT_MODEL, *, threads: int | None = None
) -> Iterator[tuple[ModelCard, ort.InferenceSession | None]]:
    """Uncached ``(card, session)`` as a context manager; the session is released on exit."""
    card, session = _open(name_or_path, threads)
    try:
        yield card, session
    finally:
        del session
