"""``twin ar ...`` subcommands. The main CLI calls :func:`register` on its subparsers.

Each subcommand sets ``func(args) -> int`` (exit code) with ``set_defaults``. Unreadable or
invalid input raises :class:`pipeline.errors.UserInputError` (the main CLI maps it to exit 2).

``twin ar correct OBSERVATION``: JSON result on standard output; exit 0 when corrected, 1 when
the estimator refused (the JSON says why).

``twin ar validate REGISTRATIONS``: JSON report on standard output or ``--report PATH``; exit 0
when no object fails, 1 when any fails. Only the checks that need no twin are implemented.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.ar.correct import correct_observation
from pipeline.ar.estimators import METHODS
from pipeline.ar.models import Observation, Registrations, load_json_model
from pipeline.ar.validate import validate_registrations
from pipeline.io.atomic import write_json_atomic


def register(
    subparsers: argparse._SubParsersAction, *, parents: list[argparse.ArgumentParser] = ()
) -> None:
    """Add the ``ar`` command group (``ar correct``, ``ar validate``) to argparse subparsers.

    ``parents`` carries options every subcommand accepts (the main CLI's ``--log-level``).
    """
    fmt = argparse.RawDescriptionHelpFormatter
    ar = subparsers.add_parser(
        "ar",
        parents=list(parents),
        help="AR pose correction and registration checks",
        description="AR pose correction (GPS/compass from 2D-3D correspondences) and checks of "
        "AR object registrations.",
        epilog="examples:\n  twin ar correct observation.json --method auto\n"
        "  twin ar validate registrations.json --report report.json",
        formatter_class=fmt,
    )
    sub = ar.add_subparsers(dest="ar_command", metavar="{correct,validate}")
    sub.required = True
    c = sub.add_parser(
        "correct",
        help="correct a camera's GPS position (and heading) from 2D-3D correspondences",
        description="Correct a camera's GPS/compass pose from 2D-3D correspondences; JSON to "
        "standard output (exit 0 corrected, 1 refused, 2 unreadable input).",
        epilog="examples:\n  twin ar correct observation.json\n"
        "  twin ar correct observation.json --method pnp --geoid /usr/share/proj/egm96_15.gtx",
        formatter_class=fmt,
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
    c.set_defaults(func=run_correct)
    v = sub.add_parser(
        "validate",
        help="check AR object registrations (coordinates, units, three-point fit, overlaps)",
        description="Validate AR object registrations; JSON report (exit 0 none fails, 1 any "
        "fails, 2 unreadable input). Checks against the twin are reported as skipped for now.",
        epilog="examples:\n  twin ar validate registrations.json\n"
        "  twin ar validate registrations.json --report report.json",
        formatter_class=fmt,
        parents=list(parents),
    )
    v.add_argument("registrations", type=Path, help="Registrations JSON (see docs/ar.md)")
    v.add_argument("--report", type=Path, default=None, help="write the report here, not stdout")
    v.set_defaults(func=run_validate)


def run_validate(args: argparse.Namespace) -> int:
    """Handler of ``twin ar validate``; returns the exit code."""
    reg = load_json_model(args.registrations, Registrations)
    assert isinstance(reg, Registrations)
    report = _finite(validate_registrations(reg))
    if args.report is not None:
        write_json_atomic(args.report, report)
    else:
        json.dump(report, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    return 1 if report["summary"]["fail"] else 0


def run_correct(args: argparse.Namespace) -> int:
    """Handler of ``twin ar correct``; returns the exit code."""
    obs = load_json_model(args.observation, Observation)
    assert isinstance(obs, Observation)
    result = correct_observation(
        obs, args.method, geoid=args.geoid, base_dir=Path(args.observation).resolve().parent
    )
    json.dump(_finite(result), sys.stdout, indent=2, allow_nan=False, default=_json_default)
    sys.stdout.write("\n")
    return 0 if result.get("status") == "ok" else 1


def _finite(o: object) -> object:
    """NaN/inf -> None, so the output is strict JSON."""
    if isinstance(o, float):
        return o if o == o and abs(o) != float("inf") else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    return o


def _json_default(o: object) -> object:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
