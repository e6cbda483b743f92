"""The docs describe the software, not how it was made: no development-process words in the
README, BENCHMARKS.md, docs/*.md, bench/*.sh or .gitignore."""

import glob
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FILES = sorted(
    {
        os.path.relpath(p, ROOT)
        for pattern in ("README.md", "BENCHMARKS.md", "docs/*.md", "bench/*.sh", ".gitignore")
        for p in glob.glob(os.path.join(ROOT, pattern))
    }
)

# Conservative on purpose: each pattern names something that only a development diary says.
FORBIDDEN = [
    r"\bsessions?\b",  # "session 4", "this session"
    r"\bsittings?\b",
    r"\bissues? #?\d+",  # numbered issues
    r"\bbudgets?\b",  # device or time budgets
    r"could not be had",
    r"could not get a machine",
    r"\blenders?\b",
    r"\blent\b",
    r"carried wheels",
    r"/tmp/",  # a developer's local paths
    r"/work/",
    r"\.whl/",
]
_RX = re.compile("|".join(f"(?:{p})" for p in FORBIDDEN), re.IGNORECASE)


def test_the_docs_are_found():
    assert {"README.md", "BENCHMARKS.md", ".gitignore"} <= set(FILES)
    assert any(f.startswith("docs" + os.sep) for f in FILES)
    assert any(f.startswith("bench" + os.sep) for f in FILES)


@pytest.mark.parametrize("path", FILES)
def test_no_development_process_words(path):
    with open(os.path.join(ROOT, path), encoding="utf-8") as f:
        hits = [
            f"{path}:{n}: {m.group(0)!r} in {line.strip()[:100]!r}"
            for n, line in enumerate(f, 1)
            for m in _RX.finditer(line)
        ]
    assert not hits, "development-process words in the docs:\n" + "\n".join(hits)


@pytest.mark.parametrize(
    "text",
    [
        "see session 8",
        "In this Sitting",
        "issue 22",
        "issue #6",
        "the device budget",
        "/tmp/out",
        "/work/main",
        "the lender",
    ],
)
def test_patterns_catch(text):
    assert _RX.search(text)


@pytest.mark.parametrize(
    "text",
    [
        "issues a warning",
        "the persistent compilation cache",
        "results go to out/gpu_suite",
        "an excellent fit",
        "tissue 3",
    ],
)
def test_patterns_spare(text):
    assert not _RX.search(text)
