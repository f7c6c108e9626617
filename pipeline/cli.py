"""The ``twin`` command: parses arguments, calls the library, maps errors to exit codes.

Exit codes: 0 success, 1 a check found problems (or an internal failure), 2 user error.
"""

from __future__ import annotations

import argparse
import logging
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

from pipeline import __version__
from pipeline.errors import PipelineError, UserInputError

EXIT_OK, EXIT_PROBLEMS, EXIT_USAGE = 0, 1, 2

log = logging.getLogger("pipeline")


def _formatter(prog: str) -> argparse.HelpFormatter:
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=32)


def _examples(text: str) -> str:
    return "examples:\n" + textwrap.indent(textwrap.dedent(text).strip(), "  ")


LOG_LEVELS = ["DEBUG", "INFO", "WARNING", "ERROR"]


def common_options() -> argparse.ArgumentParser:
    """Options every subcommand also accepts after its name (``twin run WF --log-level DEBUG``)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default=argparse.SUPPRESS,
        help="log verbosity (default INFO)",
    )
    return common


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        parents=[common_options()],
        help="run a workflow (resumable; finished work is never redone)",
        description="Run every stage of a workflow. Tasks whose inputs, parameters and pipeline "
        "version are unchanged are taken from the cache in OUT.",
        epilog=_examples("""
            twin run demo/workflow.yaml
            twin run survey/workflow.yaml --out /data/twin --workers 2
            twin run survey/workflow.yaml --scheduler tcp://10.0.0.5:8786
            twin run survey/workflow.yaml --stages ingest --force
        """),
        formatter_class=_formatter,
    )
    p.add_argument("workflow", type=Path, help="workflow YAML file")
    p.add_argument("--out", type=Path, help="output folder (overrides the workflow's `output`)")
    p.add_argument("--workers", type=int, help="local dask worker processes (default: all cores)")
    p.add_argument("--scheduler", help="address of an existing dask.distributed scheduler")
    p.add_argument("--force", action="store_true", help="rerun the selected stages, ignoring cache")
    p.add_argument("--stages", help="comma-separated stages to run (others must be cached)")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from pipeline.runner import RunOptions, run_workflow
    from pipeline.summary import format_summary

    if args.workers is not None and args.workers < 1:
        raise UserInputError("must be at least 1", field="--workers")
    result = run_workflow(
        args.workflow,
        RunOptions(
            out=args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            force=args.force,
            stages=args.stages,
        ),
    )
    print(format_summary(result))
    return EXIT_OK


def _shift(value: str) -> tuple[float, float]:
    try:
        east, north = (float(v) for v in value.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected EAST,NORTH in metres, got {value!r}") from None
    return east, north


def _add_sample(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sample",
        parents=[common_options()],
        help="write a synthetic UAV survey (orthophoto, DSM, DTM, records, truth, workflow)",
        description="Write a synthetic but realistic survey laid out like OpenDroneMap's "
        "outputs, with public records, the truth, and a ready workflow.yaml. Same seed, same "
        "bytes.",
        epilog=_examples("""
            twin sample demo
            twin sample /tmp/s1 --seed 7 --extent-m 200 --gsd 0.2
            twin sample /tmp/s2 --records-shift-m 1.2,-0.7
        """),
        formatter_class=_formatter,
    )
    p.add_argument("dir", type=Path, help="folder to write into")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--extent-m", type=float, default=400.0, help="edge of the square survey, m")
    p.add_argument("--gsd", type=float, default=0.1, help="ground sampling distance, m/pixel")
    p.add_argument("--crs", default="EPSG:5186", help="projected CRS (default EPSG:5186)")
    p.add_argument(
        "--records-shift-m",
        type=_shift,
        default=(0.0, 0.0),
        metavar="E,N",
        help="shift every public record by E,N metres (tests drift estimation)",
    )
    p.set_defaults(func=_cmd_sample)


def _cmd_sample(args: argparse.Namespace) -> int:
    from pipeline.sample import generate_sample

    paths = generate_sample(
        args.dir,
        seed=args.seed,
        extent_m=args.extent_m,
        gsd_m=args.gsd,
        crs=args.crs,
        records_shift_m=args.records_shift_m,
    )
    print(f"sample survey written to {args.dir}; run it with: twin run {paths.workflow}")
    return EXIT_OK


def _add_workflow(sub: argparse._SubParsersAction) -> None:
    from pipeline.datasets import DATASETS

    names = "\n".join(f"  {d.name:20} {d.title}" for d in DATASETS.values())
    p = sub.add_parser(
        "workflow",
        parents=[common_options()],
        help="write a workflow reading one of the real datasets of --data in place",
        description="Write a workflow YAML that reads one of the small real datasets in place "
        "(the data are never copied). Datasets:\n" + names,
        epilog=_examples("""
            twin workflow delft --data ../shared/data --out delft.yaml && twin run delft.yaml
            TWIN_SHARED_DATA=/data/shared twin workflow montpellier
        """),
        formatter_class=_formatter,
    )
    p.add_argument("name", choices=sorted(DATASETS), metavar="NAME", help="dataset (see above)")
    p.add_argument(
        "--data",
        type=Path,
        help="the shared data folder (default: $TWIN_SHARED_DATA, else ../shared/data)",
    )
    p.add_argument("--out", type=Path, help="workflow file to write (default: NAME.yaml)")
    p.set_defaults(func=_cmd_workflow)


def _cmd_workflow(args: argparse.Namespace) -> int:
    from pipeline.datasets import default_data_dir, write_dataset_workflow

    dest = args.out or Path(f"{args.name}.yaml")
    write_dataset_workflow(args.name, args.data or default_data_dir(), dest)
    print(f"workflow written to {dest}; run it with: twin run {dest}")
    return EXIT_OK


def _add_schema(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "schema",
        parents=[common_options()],
        help="write or check the JSON Schemas generated from the models",
        description="JSON Schemas of every file another program may consume, generated from "
        "the pydantic models. --check exits 1 when a checked-in schema is stale.",
        epilog=_examples("""
            twin schema --check
            twin schema --write --dir schemas
        """),
        formatter_class=_formatter,
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="compare with the files in --dir")
    mode.add_argument("--write", action="store_true", help="(re)write the files in --dir")
    p.add_argument("--dir", type=Path, default=Path("schemas"), help="default: ./schemas")
    p.set_defaults(func=_cmd_schema)


def _cmd_schema(args: argparse.Namespace) -> int:
    from pipeline.schemas import check_schemas, write_schemas

    if args.write:
        for path in write_schemas(args.dir):
            print(f"wrote {path}")
        return EXIT_OK
    problems = check_schemas(args.dir)
    for line in problems:
        print(line)
    if problems:
        print("schemas are stale: run `twin schema --write` and commit the result")
        return EXIT_PROBLEMS
    print(f"schemas in {args.dir} are up to date")
    return EXIT_OK


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        parents=[common_options()],
        help="score a run's building footprints against truth footprints or a class raster",
        description="Pixel IoU, object precision/recall/F1 at an IoU threshold, boundary error "
        "and (when both sides have heights) height errors of OUT/buildings.gpkg against "
        "--truth (footprints in any OGR source, or a class raster). JSON on stdout or --json.",
        epilog=_examples("""
            twin eval demo/out --truth demo/truth/buildings.geojson
            twin eval out/montpellier --truth out/montpellier/rasters/classes.tif --json e.json
        """),
        formatter_class=_formatter,
    )
    p.add_argument("out", type=Path, help="output folder of a run (OUT)")
    p.add_argument("--truth", type=Path, required=True, help="truth footprints or class raster")
    p.add_argument("--json", type=Path, help="write the report here instead of stdout")
    p.add_argument("--building-class", type=int, default=6, help="class raster value (ASPRS 6)")
    p.add_argument("--iou", type=float, default=0.5, help="object match threshold (0.5)")
    p.add_argument("--min-area-m2", type=float, default=0.0, help="ignore smaller objects")
    p.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    from pipeline.evaluation import evaluate_output, write_report
    from pipeline.manifest import Manifest

    if not (args.out / "manifest.json").is_file():
        raise UserInputError("not a twin output folder (no manifest.json)", path=args.out)
    if not args.truth.exists():
        raise UserInputError("truth file not found", path=args.truth, field="--truth")
    manifest = Manifest.read(args.out)
    gsd = manifest.grid.resolution_m if manifest.grid else 0.1
    report = evaluate_output(
        args.out,
        args.truth,
        building_class=args.building_class,
        gsd_m=gsd,
        iou_threshold=args.iou,
        min_area_m2=args.min_area_m2,
    )
    if args.json:
        write_report(report, args.json)
        print(f"evaluation written to {args.json}")
    else:
        print(report.model_dump_json(indent=2))
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="twin",
        description="twin-pipeline: turn a UAV survey into an AR-ready digital twin.",
        epilog=_examples("""
            twin sample demo && twin run demo/workflow.yaml
            twin workflow delft --data ../shared/data && twin run delft.yaml --workers 2
            twin schema --check
        """)
        + "\n\nexit codes: 0 success, 1 a check found problems, 2 user error",
        formatter_class=_formatter,
    )
    parser.add_argument("--version", action="version", version=f"twin-pipeline {__version__}")
    parser.add_argument(
        "--log-level", default="INFO", choices=LOG_LEVELS, help="log verbosity (default INFO)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_run(sub)
    _add_sample(sub)
    _add_workflow(sub)
    _add_schema(sub)
    _add_eval(sub)
    try:
        from pipeline.ar.cli import register as register_ar
    except ImportError:  # the AR module is optional at import time of the CLI
        register_ar = None
    if register_ar is not None:
        register_ar(sub, parents=[common_options()])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    # distributed is chatty at INFO; its warnings still show.
    logging.getLogger("distributed").setLevel(max(logging.WARNING, log.getEffectiveLevel()))
    try:
        return int(args.func(args) or 0)
    except UserInputError as exc:
        print(f"twin: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except PipelineError as exc:
        print(f"twin: failed: {exc}", file=sys.stderr)
        return EXIT_PROBLEMS
    except KeyboardInterrupt:
        print("twin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
