"""The one-screen summary printed at the end of a run."""

from __future__ import annotations

from pipeline.runner.run import RunResult


def format_summary(result: RunResult) -> str:
    m = result.manifest
    width = max([12, *(len(s.name) for s in m.stages)])
    lines = [
        f"twin-pipeline {m.pipeline_version}: {m.status} in {result.seconds:.1f} s",
        f"  output     {result.out_dir}",
        f"  working    {m.working_crs}, {m.grid.width} x {m.grid.height} px at "
        f"{m.grid.resolution_m:g} m, {len(m.tiles)} tiles"
        if m.grid
        else "",
        f"  {'stage':<{width}} status   tasks  run  cached  seconds",
    ]
    for s in m.stages:
        lines.append(
            f"  {s.name:<{width}} {s.status:<8} {s.tasks_total:>5} {s.tasks_executed:>4} "
            f"{s.tasks_cached:>7} {s.seconds:>8.1f}"
        )
    for s in m.stages:
        if "line" in s.summary:  # the stage wrote its own one-line summary
            lines.append(f"  {s.summary['line']}")
        elif s.summary:
            counts = ", ".join(f"{k} {v}" for k, v in s.summary.items() if not isinstance(v, dict))
            lines.append(f"  {s.name}: {counts}")
    lines.append("  artefacts")
    for role, rel in m.artifacts.items():
        lines.append(f"    {role:<20} {rel}")
    lines.append(f"  manifest   {result.out_dir / 'manifest.json'}")
    return "\n".join(line for line in lines if line)
