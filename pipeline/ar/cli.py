"""``twin ar ...`` subcommands. The main CLI calls :func:`register` on its subparsers.

Each subcommand sets ``func(args) -> int`` (exit code) with ``set_defaults``. Unreadable or
invalid input raises :class:`pipeline.errors.UserInputError` (the main CLI maps it to exit 2).

``twin ar correct OBSERVATION [--twin OUT]``: JSON result on standard output; exit 0 when
corrected, 1 when the estimator refused (the JSON says why).

``twin ar validate REGISTRATIONS [--twin OUT]``: JSON report on standard output or ``--report
PATH``; exit 0 when no object fails, 1 when any fails (twin checks skipped without ``--twin``).

``twin ar place REGISTRATIONS --twin OUT``: the nearest passing position of each failing
object; exit 0 when every failing object got one, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.ar.correct import correct_observation
from pipeline.ar.estimators import METHODS
from pipeline.ar.models import Observation, Registrations, load_json_model
from pipeline.ar.validate import finite, validate_registrations
from pipeline.io.atomic import write_json_atomic

# Keeps the epilogs' example lines as written.
_FORMATTER = argparse.RawDescriptionHelpFormatter


def register(
    subparsers: argparse._SubParsersAction, *, parents: list[argparse.ArgumentParser] = ()
) -> None:
    """Add the ``ar`` command group (``ar correct``, ``ar validate``) to argparse subparsers.

    ``parents`` carries options every subcommand accepts (the main CLI's ``--log-level``).
    """
    ar = subparsers.add_parser(
        "ar",
        parents=list(parents),
        help="AR pose correction and registration checks",
        description="AR pose correction (GPS/compass from 2D-3D correspondences) and checks of "
        "AR object registrations.",
        epilog="examples:\n  twin ar correct observation.json --method auto\n"
        "  twin ar validate registrations.json --report report.json",
        formatter_class=_FORMATTER,
    )
    sub = ar.add_subparsers(dest="ar_command", metavar="{correct,validate,place}")
    sub.required = True
    _add_correct(sub, parents)
    _add_validate(sub, parents)
    _add_place(sub, parents)


def _add_correct(
    sub: argparse._SubParsersAction, parents: Sequence[argparse.ArgumentParser]
) -> None:
    """``twin ar correct OBSERVATION [--method] [--geoid] [--twin]``."""
    c = sub.add_parser(
        "correct",
        help="correct a camera's GPS position (and heading) from 2D-3D correspondences",
        description="Correct a camera's GPS/compass pose from 2D-3D correspondences, or from a "
        "building mask aligned to the twin (--twin); JSON to standard output (exit 0 corrected, "
        "1 refused, 2 unreadable input).",
        epilog="examples:\n  twin ar correct observation.json\n"
        "  twin ar correct observation.json --method pnp --geoid /usr/share/proj/egm96_15.gtx\n"
        "  twin ar correct frame-with-mask.json --twin out",
        formatter_class=_FORMATTER,
        parents=list(parents),
    )
    c.add_argument("observation", type=Path, help="Observation JSON (see docs/ar.md)")
    c.add_argument("--method", choices=METHODS, default="auto", help="estimator (default auto)")
    c.add_argument(
        "--geoid",
        type=Path,
        default=None,
        help="PROJ geoid grid for orthometric heights (e.g. /usr/share/proj/egm96_15.gtx)",
    )
    c.add_argument(
        "--twin",
        type=Path,
        default=None,
        help="pipeline OUT folder (or its twin/ folder); required for building_mask observations",
    )
    c.set_defaults(func=run_correct)


def _add_validate(
    sub: argparse._SubParsersAction, parents: Sequence[argparse.ArgumentParser]
) -> None:
    """``twin ar validate REGISTRATIONS [--twin] [--geoid] [--report]``."""
    v = sub.add_parser(
        "validate",
        help="check AR object registrations (coordinates, three-point fit, overlaps, and "
        "against the twin: coverage, base, buildings, visibility)",
        description="Validate AR object registrations; JSON report (exit 0 none fails, 1 any "
        "fails, 2 unreadable input). Without --twin the twin checks are reported as skipped.",
        epilog="examples:\n  twin ar validate registrations.json --twin out\n"
        "  twin ar validate registrations.json --twin out --report report.json",
        formatter_class=_FORMATTER,
        parents=list(parents),
    )
    _registration_args(v)
    v.set_defaults(func=run_validate)


def _add_place(sub: argparse._SubParsersAction, parents: Sequence[argparse.ArgumentParser]) -> None:
    """``twin ar place REGISTRATIONS --twin OUT [--geoid] [--report] [--radius M]``."""
    pl = sub.add_parser(
        "place",
        help="propose, for each failing object, the nearest position that passes",
        description="Validate against the twin, then search the nearest passing position of "
        "each failing object (smallest displacement, ENU metres); JSON to standard output or "
        "--report (exit 0 every failing object placed, 1 some could not be, 2 unreadable "
        "input).",
        epilog="examples:\n  twin ar place registrations.json --twin out\n"
        "  twin ar place registrations.json --twin out --radius 30 --report placed.json",
        formatter_class=_FORMATTER,
        parents=list(parents),
    )
    _registration_args(pl, twin_required=True)
    pl.add_argument("--radius", type=float, default=20.0, help="search radius, metres (default 20)")
    pl.set_defaults(func=run_place)


def _registration_args(p: argparse.ArgumentParser, *, twin_required: bool = False) -> None:
    p.add_argument("registrations", type=Path, help="Registrations JSON (see docs/ar.md)")
    p.add_argument(
        "--twin",
        type=Path,
        default=None,
        required=twin_required,
        help="pipeline OUT folder (or its twin/ folder) to check against",
    )
    p.add_argument(
        "--geoid",
        type=Path,
        default=None,
        help="geoid grid for orthometric heights (default: the registrations' geoid_grid, "
        "else the grid the twin was exported with)",
    )
    p.add_argument("--report", type=Path, default=None, help="write the report here, not stdout")


def _load_registrations(args: argparse.Namespace) -> tuple[Registrations, object, Path | None]:
    reg = load_json_model(args.registrations, Registrations)
    assert isinstance(reg, Registrations)
    geoid = args.geoid
    if geoid is None and reg.geoid_grid is not None:
        geoid = Path(reg.geoid_grid)
        if not geoid.is_absolute():  # relative to the registrations file
            geoid = Path(args.registrations).resolve().parent / geoid
    twin = None
    if args.twin is not None:
        from pipeline.ar.twin import Twin

        twin = Twin.open(args.twin)
    return reg, twin, geoid


def _emit(args: argparse.Namespace, report: dict) -> None:
    report = finite(report)
    if args.report is not None:
        write_json_atomic(args.report, report)
    else:
        json.dump(report, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")


def run_validate(args: argparse.Namespace) -> int:
    """Handler of ``twin ar validate``; returns the exit code."""
    reg, twin, geoid = _load_registrations(args)
    report = validate_registrations(reg, twin, geoid_grid=geoid)  # type: ignore[arg-type]
    _emit(args, report)
    return 1 if report["summary"]["fail"] else 0


def run_place(args: argparse.Namespace) -> int:
    """Handler of ``twin ar place``; returns the exit code."""
    from pipeline.ar.place import place_registrations

    reg, twin, geoid = _load_registrations(args)
    report = place_registrations(reg, twin, geoid_grid=geoid, radius_m=args.radius)  # type: ignore[arg-type]
    _emit(args, report)
    return 1 if report["summary"]["not_found"] or report["summary"]["not_movable"] else 0


def run_correct(args: argparse.Namespace) -> int:
    """Handler of ``twin ar correct``; returns the exit code."""
    obs = load_json_model(args.observation, Observation)
    assert isinstance(obs, Observation)
    twin = None
    if args.twin is not None:
        from pipeline.ar.twin import Twin

        twin = Twin.open(args.twin)
    result = correct_observation(
        obs,
        args.method,
        geoid=args.geoid,
        base_dir=Path(args.observation).resolve().parent,
        twin=twin,
    )
    json.dump(finite(result), sys.stdout, indent=2, allow_nan=False, default=_json_default)
    sys.stdout.write("\n")
    return 0 if result.get("status") == "ok" else 1


def _json_default(o: object) -> object:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
