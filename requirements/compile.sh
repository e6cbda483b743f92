#!/usr/bin/env bash
# Re-resolve the lock files from pyproject.toml (run after changing a dependency range, or to
# move to newer releases on purpose; then run the test suite on the new set and commit both).
#   bash requirements/compile.sh            # uses `uv` from PATH, else installs it into a temp venv
# main.lock: `pip install -e .`; test.lock: `pip install -e '.[test,parity]'`, the same versions
# as main.lock for every package they share. torch is the CPU build: the resolver is pointed at
# a directory holding torch-2.13.0+cpu (TORCH_WHEELS, default /opt/wheels), and the lock is
# refused if it would install any nvidia-* package.
set -euo pipefail
cd "$(dirname "$0")/.."
TORCH_WHEELS=${TORCH_WHEELS:-/opt/wheels}
UV=$(command -v uv || true)
if [ -z "$UV" ]; then
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  python3 -m venv "$tmp/venv" && "$tmp/venv/bin/pip" install -q 'uv>=0.13,<0.14'
  UV="$tmp/venv/bin/uv"
fi
common=(--python-version 3.11 --python-platform x86_64-manylinux_2_28 --find-links "$TORCH_WHEELS"
        --no-header --quiet)
hdr() { printf '# Exact versions for `%s` (CPython 3.11, Linux x86_64). Refresh: bash requirements/compile.sh\n# (uv pip compile %s; resolved by %s)\n' "$1" "$2" "$("$UV" --version)"; }
{ hdr "pip install -e ." "pyproject.toml"; "$UV" pip compile pyproject.toml "${common[@]}"; } > requirements/main.lock
{ hdr "pip install -e '.[test,parity]'" "pyproject.toml --extra test --extra parity -c requirements/main.lock"
  "$UV" pip compile pyproject.toml --extra test --extra parity -c requirements/main.lock "${common[@]}"; } \
  > requirements/test.lock
if grep -i -E '^nvidia-|^triton==' requirements/*.lock; then
  echo "error: the lock pulls CUDA packages (is torch the +cpu build in $TORCH_WHEELS?)" >&2; exit 1
fi
grep -h '^torch==' requirements/test.lock
