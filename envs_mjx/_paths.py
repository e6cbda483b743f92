"""Checks of output paths shared by the CLIs, so that a bad --out / --json is refused before
any work starts (nothing is created or changed by a check)."""

from __future__ import annotations

import os


def _existing_ancestor(path: str) -> str:
    while not os.path.lexists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def _creatable(path: str) -> str | None:
    anc = _existing_ancestor(path)
    if not os.path.isdir(anc):
        return f"{anc} is a file, so nothing can be created under it; choose another path"
    if not os.access(anc, os.W_OK | os.X_OK):
        return f"cannot create it: {anc} is not writable; choose another path"
    return None


def dir_problem(path: str) -> str | None:
    """Why `path` cannot be (or become) a writable directory, else None."""
    path = os.path.abspath(path)
    if os.path.lexists(path):
        if not os.path.isdir(path):
            return "exists and is not a directory; choose a directory path"
        if not os.access(path, os.W_OK | os.X_OK):
            return "is not writable; choose another directory"
        return None
    return _creatable(path)


def file_problem(path: str) -> str | None:
    """Why a file cannot be written at `path`, else None."""
    path = os.path.abspath(path)
    if os.path.isdir(path):
        return "is a directory; give a file path"
    if os.path.lexists(path):
        return None if os.access(path, os.W_OK) else "is not writable; choose another file"
    return _creatable(path)
