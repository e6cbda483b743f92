"""Task families. Importing this package registers every family module in it.

python -m envs_mjx.tasks list      # families, colour args, episode lengths, templates
"""

from __future__ import annotations

import importlib
import pkgutil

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
