"""The stage DAG: registration order, dependency checks, selection."""

from __future__ import annotations

from collections.abc import Sequence

from pipeline.errors import UserInputError
from pipeline.runner.stage import Stage


def stage_order(stages: Sequence[Stage]) -> list[Stage]:
    """Topological order of ``stages`` (stable: registration order among independent ones)."""
    by_name = {s.name: s for s in stages}
    order: list[Stage] = []
    state: dict[str, int] = {}

    def visit(s: Stage) -> None:
        if state.get(s.name) == 2:
            return
        if state.get(s.name) == 1:
            raise ValueError(f"stage dependency cycle through {s.name}")
        state[s.name] = 1
        for dep in s.depends_on:
            if dep not in by_name:
                raise ValueError(f"stage {s.name} depends on unknown stage {dep}")
            visit(by_name[dep])
        state[s.name] = 2
        order.append(s)

    for s in stages:
        visit(s)
    return order


def parse_stage_selection(value: str | None, stages: Sequence[Stage]) -> set[str] | None:
    """``--stages a,b`` -> {"a", "b"}; None selects every stage."""
    if value is None:
        return None
    names = {v.strip() for v in value.split(",") if v.strip()}
    known = [s.name for s in stages]
    unknown = sorted(names - set(known))
    if unknown or not names:
        raise UserInputError(
            f"unknown stage(s) {', '.join(unknown) or '(none given)'}; expected some of "
            f"{', '.join(known)}",
            field="--stages",
        )
    return names
