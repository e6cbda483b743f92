"""Task families. Importing this package registers every family module in it.

python -m envs_mjx.tasks list      # families, colour args, episode lengths, templates
"""

from __future__ import annotations

import importlib
import pkgutil
import re

from envs_mjx.tasks.base import (
    COLOUR_NAMES,
    FAMILIES,
    INSTRUCTION_SETS,
    SPLITS,
    TaskArgs,
    TaskFamily,
    parse_task,
    register,
)

for _m in pkgutil.iter_modules(__path__):
    if not _m.name.startswith("_") and _m.name not in ("base",):
        importlib.import_module(f"{__name__}.{_m.name}")

__all__ = [
    "COLOUR_NAMES",
    "FAMILIES",
    "INSTRUCTION_SETS",
    "SPLITS",
    "TaskArgs",
    "TaskFamily",
    "parse_task",
    "register",
    "describe",
    "episode_counts",
    "episodes_meta",
    "resolve_tasks",
]


def resolve_tasks(spec: str) -> list[str]:
    """'all' or a comma list of task strings -> list of task strings (validated)."""
    tasks = sorted(FAMILIES) if spec.strip() == "all" else [t.strip() for t in spec.split(",") if t.strip()]
    if not tasks:
        raise ValueError(f"--tasks {spec!r} names no task; use 'all' or e.g. 'button,pick_place/red/green'")
    for t in tasks:
        parse_task(t)
    return tasks


def episode_counts(tasks: list[str], episodes: int | str, name: str = "episodes per task") -> dict[str, int]:
    """{task: successful episodes to record} from `episodes`: an int for every task, or the
    command line's "N,FAMILY=M,...": N for every task, M for the tasks of FAMILY (or for
    exactly the task named, e.g. pick_place/red/green=M, which wins over its family). A family
    or task named but absent from `tasks` is ignored, so one spec serves any task list; a
    malformed spec, a key named twice, an unknown family or a count below 1 raises ValueError
    naming it (and `name`, e.g. the command line's flag)."""
    if isinstance(episodes, bool):
        raise ValueError(f"{name} {episodes}: want N or N,FAMILY=M,... (e.g. 1000,push=4000)")
    if isinstance(episodes, int):
        default, extra = episodes, {}
    else:
        spec = str(episodes)
        head, *rest = [p.strip() for p in spec.split(",")]
        pairs = [[x.strip() for x in item.split("=")] for item in rest]
        number = re.compile(r"-?[0-9]+")
        if not number.fullmatch(head) or any(len(kv) != 2 or not number.fullmatch(kv[1]) for kv in pairs):
            raise ValueError(f"{name} {spec}: want N or N,FAMILY=M,... (e.g. 1000,push=4000)")
        default, extra = int(head), {}
        for key, n in pairs:
            if key in extra:
                raise ValueError(f"{name} {spec}: {key} is named twice")
            extra[key] = int(n)
        for key in extra:
            try:
                parse_task(key)
            except ValueError as e:
                raise ValueError(f"{name} {spec}: {e}") from None
    for key, n in {"every task": default, **extra}.items():
        if n < 1:
            raise ValueError(f"{name} {episodes}: {key} asks for {n}; want >= 1")
    return {t: extra.get(t, extra.get(t.split("/")[0], default)) for t in tasks}


def episodes_meta(counts: dict[str, int]) -> int | dict[str, int]:
    """What meta.json's "episodes_per_task" holds: one int when every task has the same count
    (so such a recording's config hash is the same as before per-task counts existed), else
    {task: count}."""
    values = set(counts.values())
    return values.pop() if len(values) == 1 else dict(counts)


def describe() -> str:
    lines = []
    for name in sorted(FAMILIES):
        f = FAMILIES[name]
        ex = f.instruction_templates[0] if f.instruction_templates else ""
        lines.append(f"{name:12s} colours={f.n_colour_args} episode_length={f.episode_length:4d}  e.g. {ex!r}")
    return "\n".join(lines)


def main(argv=None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["list"]:
        print("usage: python -m envs_mjx.tasks list", file=sys.stderr)
        return 2
    print(describe())
    print(f"colours: {', '.join(COLOUR_NAMES)}; splits: {', '.join(SPLITS)}")
    return 0
