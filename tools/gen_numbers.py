"""Render the measured numbers in README.md and docs/ from the committed result files.

A generated region of a Markdown file is::

    <!-- numbers SOURCE.json
    a template: any text with {path.to.value!conversion:format} fields
    -->
    ...the rendered template (this script writes it)...
    <!-- /numbers -->

The template lives in the comment, beside the text it renders, so the words stay in the document
and only the figures come from the JSON. A field is a dotted path into the JSON (dict keys or list
indices), then an optional conversion and a ``format()`` spec:

* ``!2``, ``!3``: round to 2 or 3 significant digits, written plainly with thousands commas
  (``56,700``, ``0.43``, ``1,458``);
* ``!x``: a speed-up ratio, 2 significant digits below 100, a whole number above (``1.8``, ``76``,
  ``263``);
* ``!e``: a float whose exponent is written short (``{x!e:.1e}`` gives ``5.3e-13``, not
  ``5.3e-13``'s padded ``1e-09`` form for tolerances);
* ``!m``: a ``{"mean", "se"}`` entry as ``mean ± se`` in the format given (``± se`` left out when
  the standard error is 0);
* ``!l``, ``!h``: the lowest / highest of a list, or of an entry's ``values`` (the worst and best
  seed of a ``{"mean", "se", "values"}`` entry);
* ``!k``: a ``{name: count}`` entry (how many trials chose each calibrator) as its one name, or
  each name with its count, most counted first (``isotonic``, ``position 9, temperature 1``),
  the words of :func:`kalmanbc.evaluation.confidence.chosen_label`.

``python tools/gen_numbers.py`` rewrites every region; ``--check`` changes nothing and exits 1,
naming each region whose text differs from what its JSON gives (CI runs it: the documents cannot
drift from the results).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import string
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = (
    "README.md",
    "docs/results.md",
    "docs/policies.md",
    "docs/metrics.md",
    "docs/data.md",
    "docs/training.md",
    "docs/dkf_study.md",
    "docs/speed.md",
    "docs/monitor.md",
    "docs/offline_rl.md",
    "validation/reproduce/README.md",
    "validation/lunarlander/README.md",
    "validation/offline_rl/README.md",
)
REGION = re.compile(
    r"(?P<open><!-- numbers (?P<source>\S+)\n(?P<template>.*?)\n-->\n)"
    r"(?P<body>.*?)"
    r"(?P<close><!-- /numbers -->)",
    re.DOTALL,
)


def significant(value: float, digits: int) -> str:
    """``value`` rounded to ``digits`` significant digits, plain notation, thousands commas."""
    if value == 0 or not math.isfinite(value):
        return f"{value:g}"
    places = digits - 1 - math.floor(math.log10(abs(value)))
    return f"{round(value, places):,.{max(places, 0)}f}"


def ratio(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.2g}"


class _Exponent:
    """A float whose ``e`` format drops the exponent's padding: 5.3e-13, 1e-9."""

    def __init__(self, value: float) -> None:
        self.value = value

    def __format__(self, spec: str) -> str:
        return re.sub(
            r"e([+-])0*(\d)", lambda m: "e" + m[1].replace("+", "") + m[2], format(self.value, spec)
        )


class _MeanSE:
    def __init__(self, entry: dict[str, Any]) -> None:
        self.mean, self.se = entry["mean"], entry["se"]

    def __format__(self, spec: str) -> str:
        text = format(self.mean, spec)
        return text if not self.se else f"{text} ± {format(self.se, spec)}"


class _Formatter(string.Formatter):
    def get_field(self, field_name: str, args: Any, kwargs: Any) -> tuple[Any, str]:
        value: Any = kwargs["data"]
        parts = field_name.split(".")
        i = 0
        while i < len(parts):
            if isinstance(value, list):
                value, i = value[int(parts[i])], i + 1
                continue
            # The longest run of parts that is a key: a key may hold dots
            # ("cartpole-v1-masked-noise-0.01").
            for j in range(len(parts), i, -1):
                key = ".".join(parts[i:j])
                if key in value:
                    value, i = value[key], j
                    break
            else:
                raise KeyError(f"{field_name}: no key {parts[i]!r}")
        return value, field_name

    def convert_field(self, value: Any, conversion: str | None) -> Any:
        if conversion == "2":
            return significant(float(value), 2)
        if conversion == "3":
            return significant(float(value), 3)
        if conversion == "x":
            return ratio(float(value))
        if conversion == "m":
            return _MeanSE(value)
        if conversion == "e":
            return _Exponent(float(value))
        if conversion == "k":
            if len(value) == 1:
                return next(iter(value))
            ranked = sorted(value.items(), key=lambda kv: (-kv[1], kv[0]))
            return ", ".join(f"{name} {count}" for name, count in ranked)
        if conversion in ("l", "h"):
            values = value["values"] if isinstance(value, dict) else value
            return (min if conversion == "l" else max)(float(v) for v in values)
        return super().convert_field(value, conversion)


def render(template: str, data: Any) -> str:
    return _Formatter().vformat(template, (), {"data": data})


def process(path: Path, check: bool) -> list[str]:
    """Re-render every region of ``path``; return the names of the regions that differed."""
    text = path.read_text()
    drifted: list[str] = []
    cache: dict[str, Any] = {}

    def fill(m: re.Match[str]) -> str:
        source = m["source"]
        if source not in cache:
            cache[source] = json.loads((ROOT / source).read_text())
        body = render(m["template"], cache[source]) + "\n"
        if body != m["body"]:
            first = m["template"].splitlines()[0][:60]
            drifted.append(f"{path.relative_to(ROOT)}: region from {source} ({first!r}...)")
        return m["open"] + body + m["close"]

    new = REGION.sub(fill, text)
    if not check and new != text:
        path.write_text(new)
    return drifted


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 on drift")
    args = parser.parse_args(argv)
    drifted: list[str] = []
    regions = 0
    for name in DOCUMENTS:
        path = ROOT / name
        if path.is_file():
            regions += len(REGION.findall(path.read_text()))
            drifted += process(path, args.check)
    if args.check:
        for d in drifted:
            print(f"out of date: {d}", file=sys.stderr)
        if drifted:
            print("run: python tools/gen_numbers.py", file=sys.stderr)
            return 1
        print(f"{regions} generated regions match their JSON")
        return 0
    print(f"{regions} generated regions; rewrote {len(drifted)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
