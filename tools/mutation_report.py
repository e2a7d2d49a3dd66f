"""The mutation score of the last `make mutants` run, per file, and its surviving mutants.

Reads mutmut's result files (``mutants/**/*.py.meta``) and prints, for each mutated file, how
many mutants were killed, survived, had no test reaching them or timed out, the score
killed / (killed + survived) and the wall time of its mutants' tests in mutmut's children; then
the surviving mutants' test time (every selected test that reaches them) against mutmut's
estimate of it plus 1 s, which ``timeout_multiplier`` multiplies into the limit; and every
surviving mutant by name (``mutmut show NAME`` prints its diff). Exit status 0; nothing is written.

    python tools/mutation_report.py [--mutants DIR]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

# mutmut's exit codes of a mutant's test run (mutmut/stats.py): 1 and 3 a failing test, 0 all
# passed, 5 and 33 no test reached the mutated function, 36 and the SIGXCPU codes a timeout.
STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", None: "not run"}
TIMEOUTS = {36, -24, 24, 152, 255}


def status(code: int | None) -> str:
    return "timeout" if code in TIMEOUTS else STATUS.get(code, "suspicious")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", default="mutants", help="mutmut's folder (default: mutants)")
    args = ap.parse_args(argv)
    root = Path(args.mutants)
    metas = sorted(root.rglob("*.py.meta"))
    if not metas:
        print(f"no mutmut results under {root}: run `make mutants` first")
        return 0
    survivors: list[str] = []
    total: Counter[str] = Counter()
    minutes_all, ratios = 0.0, []
    print(f"{'file':40s} {'mutants':>7s} {'killed':>6s} {'survived':>8s} {'no test':>7s} "
          f"{'timeout':>7s} {'not run':>7s} {'score':>6s} {'test min':>8s}")  # fmt: skip
    for meta in metas:
        try:
            data = json.loads(meta.read_text() or "{}")
        except ValueError:  # mutmut rewrites the file after each mutant while it runs
            print(f"{str(meta.relative_to(root))[: -len('.meta')]:40s} (being written: run again)")
            continue
        codes = data.get("exit_code_by_key", {})
        if not codes:
            continue
        count = Counter(status(c) for c in codes.values())
        total.update(count)
        alive = sorted(k for k, c in codes.items() if status(c) == "survived")
        survivors += alive
        took, guess = data.get("durations_by_key", {}), data.get("estimated_durations_by_key", {})
        minutes = sum(took.values()) / 60
        minutes_all += minutes
        # mutmut's wall-clock limit is (estimate + timeout_constant, 1 s) x timeout_multiplier
        ratios += [took[k] / (guess[k] + 1.0) for k in alive if k in took and k in guess]
        print(_row(str(meta.relative_to(root))[: -len(".meta")], len(codes), count, minutes))
    print(_row("all", sum(total.values()), total, minutes_all))
    if ratios:
        r = sorted(ratios)
        print(f"\nsurvivors' test time / (mutmut's estimate + 1 s): median {r[len(r) // 2]:.2f}, "
              f"max {r[-1]:.2f} (over {len(r)})")  # fmt: skip
    print(f"\nsurvived ({len(survivors)}):")
    for name in survivors:
        print(f"  {name}")
    return 0


def _row(name: str, n: int, c: Counter[str], minutes: float) -> str:
    decided = c["killed"] + c["survived"]
    score = f"{100 * c['killed'] / decided:5.1f}%" if decided else "    -"
    return (f"{name:40s} {n:7d} {c['killed']:6d} {c['survived']:8d} {c['no tests']:7d} "
            f"{c['timeout']:7d} {c['not run']:7d} {score:>6s} {minutes:8.1f}")  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
