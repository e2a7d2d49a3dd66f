"""Every ``kalmanbc.x.y`` named in the docs and the docstrings must resolve.

    python tools/check_refs.py          # exit 1, listing each name that does not resolve

A dotted name is resolved by importing its longest importable prefix and reading the rest as
attributes, so ``kalmanbc.training.offline_rl.CQLConfig`` and ``kalmanbc.data.transitions``
both count. Scanned: README.md, docs/*.md, and every string literal (docstrings included) and
comment in kalmanbc/. A name followed by a file suffix (``kalmanbc.policy`` as a format string)
is not a reference; names listed in ``NOT_REFERENCES`` are file formats, not code.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NAME = re.compile(r"(?<![\w.])kalmanbc(?:\.[A-Za-z_]\w*)+")
#: strings that look like module paths but name file formats and record kinds
NOT_REFERENCES = {
    "kalmanbc.dataset",
    "kalmanbc.policy",
    "kalmanbc.train-checkpoint",
    "kalmanbc.offline-rl-checkpoint",
    "kalmanbc.calibrator",
    "kalmanbc.continuous_calibrator",
    "kalmanbc.sac_actor",
    "kalmanbc.monitor",
    "kalmanbc.lock",
    "kalmanbc.lgssm",
}


def resolves(name: str) -> bool:
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def names_in(text: str) -> set[str]:
    out = set()
    for m in NAME.finditer(text):
        name = m.group(0).rstrip(".")
        after = text[m.end() : m.end() + 1]
        if (
            after == "-"
            or name in NOT_REFERENCES
            or any(name.startswith(n + ".") or name == n for n in NOT_REFERENCES)
        ):
            continue
        out.add(name)
    return out


def main() -> int:
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    files += sorted((ROOT / "kalmanbc").rglob("*.py"))
    bad: dict[str, list[str]] = {}
    for path in files:
        for name in names_in(path.read_text(encoding="utf-8")):
            if not resolves(name):
                bad.setdefault(name, []).append(str(path.relative_to(ROOT)))
    for name, where in sorted(bad.items()):
        print(f"{name}: does not resolve (in {', '.join(sorted(set(where)))})")
    checked = len(files)
    print(f"{checked} files checked; {len(bad)} unresolved name(s)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
