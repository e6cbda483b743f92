"""Check that this environment holds exactly the versions of a lock file.

    python requirements/verify.py requirements/test.lock [-v]

Exit 1 (and name them) when a locked package is missing or at another version, or when a
package that the lock does not list is installed (besides hirt-jax itself and what `python
-m venv` seeds: pip, and setuptools on Python 3.11, unless the lock pins them). Silent
when all is well (-v: says so).
"""
import importlib.metadata as md
import re
import sys


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def main(path: str, verbose: bool = False) -> int:
    want = {}
    with open(path) as f:
        for line in f:
            m = re.match(r"^([A-Za-z0-9][A-Za-z0-9_.\-]*)==(\S+)", line)
            if m:
                want[_norm(m[1])] = m[2]
    have = {_norm(d.metadata["Name"]): d.version for d in md.distributions()}
    wrong = [f"{k}: locked {v}, installed {have.get(k, 'nothing')}" for k, v in sorted(want.items())
             if have.get(k) != v]
    extra = sorted(set(have) - set(want) - {"pip", "setuptools", "wheel", "hirt-jax"})
    for line in wrong:
        print(f"verify: {line}", file=sys.stderr)
    if extra:
        print(f"verify: installed but not in {path}: {', '.join(extra)}", file=sys.stderr)
    if wrong or extra:
        return 1
    if verbose:
        print(f"verify: the {len(want)} packages of {path} are installed at their locked versions")
    return 0


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "-v"]
    sys.exit(main(args[0] if args else "requirements/test.lock", verbose="-v" in sys.argv[1:]))
