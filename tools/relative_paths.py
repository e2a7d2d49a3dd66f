"""Rewrite absolute machine paths in committed results as paths relative to their run directory.

A run directory copied into the repository (``validation/reproduce/``) keeps, in its JSON and
Markdown, the ``--out`` path it was written to on the machine that ran it. This rewrites every
occurrence of that run directory's absolute path (given, or found after ``--out`` in the files'
command lines) as ``.``, the run directory itself, and leaves every other byte as it was (no
number is re-rendered).

    python tools/relative_paths.py validation/reproduce [validation/reproduce/linear-head-dkf ...]
    python tools/relative_paths.py --check validation/reproduce   # exit 1 if a path is absolute
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

SUFFIXES = (".json", ".md", ".txt", ".jsonl")
OUT_FLAG = re.compile(r"--out (/[^\s\"'`]+)")
ABSOLUTE = re.compile(r"(?<![\w.])/(?:tmp|work|root|home|Users|var|mnt|srv|opt)/[^\s\"'`)]*")


def files_of(run_dir: Path) -> list[Path]:
    """The run directory's own text files (not those of run directories nested in it)."""
    out = []
    for path in sorted(run_dir.iterdir()):
        # README.md is a person's notes about the run, not one of its results
        if path.is_file() and path.suffix in SUFFIXES and path.name != "README.md":
            out.append(path)
    return out


def rewrite(run_dir: Path, check: bool) -> list[str]:
    """Rewrite (or, with ``check``, only find) the absolute paths in ``run_dir``'s files."""
    found: list[str] = []
    files = files_of(run_dir)
    roots = {m for p in files for m in OUT_FLAG.findall(p.read_text())}
    for path in files:
        text = path.read_text()
        new = text
        for root in sorted(roots, key=len, reverse=True):
            new = new.replace(root, ".")
        left = ABSOLUTE.findall(new)
        if check:
            found += [f"{path}: {m}" for m in ABSOLUTE.findall(text)]
        else:
            found += [f"{path}: {m} (not below the run directory; left as is)" for m in left]
            if new != text:
                path.write_text(new)
                print(f"rewrote {path}")
    return found


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 on any")
    args = p.parse_args(argv)
    found = [f for d in args.run_dirs for f in rewrite(d, args.check)]
    for f in found:
        print(f"absolute path: {f}", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
