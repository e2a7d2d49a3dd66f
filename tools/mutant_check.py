"""Run chosen tests against chosen mutants of the last `make mutants`, each in a forked child.

mutmut's own ``mutmut run NAME...`` first re-collects the coverage of every changed test file,
which costs minutes; this runs the given tests (with ``-x``, without the tests marked slow)
against each named mutant at once: one process imports numpy, scipy, torch, kalmanbc from
``mutants/`` and the test modules, then forks one child a mutant, which activates it (mutmut's
trampoline) and runs pytest. A control run with no mutant must pass first. Prints ``killed`` or
``SURVIVED`` and the exit code a mutant. Nothing is written; mutmut's result files stay as
they are.

    python tools/mutant_check.py TEST[,TEST...] NAME... [-k EXPRESSION] [--mutants DIR]

TEST is a pytest path or node id relative to the repository root; NAME as ``mutmut show`` takes it
(``tools/mutation_report.py`` lists the survivors).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tests", help="comma-separated pytest paths or node ids")
    ap.add_argument("names", nargs="+", help="mutant names")
    ap.add_argument("-k", default=None, help="a pytest -k expression")
    ap.add_argument("--mutants", default="mutants", help="mutmut's folder (default: mutants)")
    args = ap.parse_args(argv)
    root = Path.cwd()
    os.chdir(args.mutants)  # mutmut's copy first on sys.path: its kalmanbc, never the installed one
    sys.path.insert(0, os.getcwd())
    import numpy  # noqa: F401  (imported once here: each child forks with them)
    import pytest
    import scipy  # noqa: F401
    import torch  # noqa: F401
    from mutmut.mutation.trampoline import set_mutant_under_test

    import kalmanbc

    if Path(kalmanbc.__file__).resolve().parent.parent != Path.cwd().resolve():
        print(f"kalmanbc imported from {kalmanbc.__file__}, not from {args.mutants}/")
        return 2
    pytest_args = ["-x", "-q", "-p", "no:cacheprovider", "-m", "not slow"]
    pytest_args += [str(root / t) for t in args.tests.split(",")]
    pytest_args += ["-k", args.k] if args.k else []

    def run(name: str) -> int:
        pid = os.fork()
        if pid == 0:
            set_mutant_under_test(name)
            fd = os.open(os.devnull, os.O_WRONLY)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            os._exit(int(pytest.main(pytest_args)))
        return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])

    with open(os.devnull, "w") as null:  # collect once here: the children fork with the
        out, sys.stdout = sys.stdout, null  # test modules and what they import already loaded
        try:
            pytest.main([*pytest_args, "--collect-only"])
        finally:
            sys.stdout = out
    code = run("")
    if code != 0:
        print(f"the tests fail without a mutant (exit {code})")
        return 1
    for name in args.names:
        code = run(name)
        print(f"{'SURVIVED' if code == 0 else 'killed  '} {name} ({code})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
