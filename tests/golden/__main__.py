"""`python -m tests.golden [--update] [CASE...]` from the repository root (see the package docstring).

--update runs each case twice, the second time in a fresh interpreter with another hash seed, and
writes nothing unless the two agree exactly: a fingerprint that is not deterministic is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from .compare import differences, report
from .fingerprint import CASES, dumps, path_of, run_case


def _text(fp: dict) -> str:
    return dumps(fp) + "\n"


def _fresh_interpreter(name: str) -> dict:
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-m", "tests.golden", "--print", name], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.golden", description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", metavar="CASE", help=f"default: all ({', '.join(CASES)})")
    ap.add_argument("--update", action="store_true", help="rewrite tests/golden/CASE.json")
    ap.add_argument("--print", action="store_true", help=argparse.SUPPRESS)   # (the determinism check's child)
    args = ap.parse_args(argv)
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        ap.error(f"unknown case {', '.join(unknown)}; the cases are {', '.join(CASES)}")
    failed = 0
    for name in args.cases or list(CASES):
        fp = run_case(name)
        if args.print:
            sys.stdout.write(_text(fp))
        elif args.update:
            again = _fresh_interpreter(name)
            if _text(again) != _text(fp):
                print(f"{name}: two runs differ, not written:\n" + "\n".join(differences(fp, again, fp["tolerance"])))
                failed += 1
                continue
            path_of(name).write_text(_text(fp))
            print(f"{name}: wrote {path_of(name)} (two runs agree exactly)")
        else:
            want = json.loads(path_of(name).read_text())
            lines = differences(want, json.loads(_text(fp)), want["tolerance"])
            print(report(name, lines) if lines else f"{name}: matches {path_of(name).name}")
            failed += bool(lines)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
