"""Run the full filterpy comparison and keep its report under validation/results/.

    python validation/run_validation.py [--cases 500] [--max-length 1000] [--seed 0]

Writes ``filterpy_validation.json`` (the report of ``kalmanbc validate --json``) and
``filterpy_validation.txt`` (its table) atomically; exits non-zero if any comparison fails.
The comparison itself lives in :mod:`kalmanbc.evaluation.validate`, so that ``kalmanbc validate``
and this script are one piece of code.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from kalmanbc.evaluation.validate import format_table, run_validation
from kalmanbc.files import atomic_write_json, atomic_write_text

HERE = Path(__file__).resolve().parent


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--cases", type=int, help="random systems (500; --quick 20)")
    p.add_argument("--max-length", type=int, help="longest sequence (1000; --quick 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out", type=Path, help="report folder (validation/results; --quick: none unless given)"
    )
    p.add_argument("--quick", action="store_true", help="a smoke run (CI): few, short systems")
    args = p.parse_args()
    if args.cases is None:
        args.cases = 20 if args.quick else 500
    if args.max_length is None:
        args.max_length = 100 if args.quick else 1000
    if args.out is None and not args.quick:  # a quick run never replaces the committed report
        args.out = HERE / "results"
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    # The non-linear rows' 200 random systems cost minutes; a smoke run checks that they run.
    nonlinear = 8 if args.quick else 200
    report = run_validation(
        args.cases, args.max_length, args.seed, progress=True, nonlinear_cases=nonlinear
    )
    report["wall_seconds"] = round(time.perf_counter() - t0, 1)
    table = format_table(report) + f"\n(wall time {report['wall_seconds']} s, 1 torch thread)\n"
    if args.out is not None:
        atomic_write_json(args.out / "filterpy_validation.json", report)
        atomic_write_text(args.out / "filterpy_validation.txt", table)
    print(table)
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
