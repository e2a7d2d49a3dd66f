"""tools/mutation_report.py, which `make mutants` ends with: each file's counts, score and test
time from mutmut's result files, the survivors' test time against mutmut's limit, the survivors."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location(
    "mutation_report", ROOT / "tools" / "mutation_report.py"
)
report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(report)


def test_the_report_counts_scores_and_times_each_file(tmp_path: Path, capsys) -> None:
    meta = tmp_path / "kalmanbc" / "m.py.meta"
    meta.parent.mkdir()
    names = [f"kalmanbc.m.x_f__mutmut_{i}" for i in range(1, 7)]
    # killed, killed, killed, survived, no test, timeout
    codes = dict(zip(names, [1, 3, 1, 0, 33, 36], strict=True))
    meta.write_text(json.dumps({
        "exit_code_by_key": codes,
        "durations_by_key": dict(zip(names, [6.0, 6.0, 6.0, 30.0, 0.0, 12.0], strict=True)),
        "estimated_durations_by_key": {names[3]: 2.0},
    }))  # fmt: skip
    (tmp_path / "kalmanbc" / "other.py.meta").write_text("{")  # being rewritten by mutmut
    assert report.main(["--mutants", str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    row = next(line for line in out if line.startswith("kalmanbc/m.py"))
    # 6 mutants: 3 killed, 1 survived, 1 without a test, 1 timeout, 0 not run; 75 %; 1 minute
    assert row.split()[1:] == ["6", "3", "1", "1", "1", "0", "75.0%", "1.0"]
    assert any("other.py" in line and "being written" in line for line in out)
    limit = "survivors' test time / (mutmut's estimate + 1 s): median 10.00, max 10.00 (over 1)"
    assert limit in out
    assert out[-1] == f"  {names[3]}"


def test_an_empty_folder_says_what_to_run(tmp_path: Path, capsys) -> None:
    assert report.main(["--mutants", str(tmp_path)]) == 0
    assert "run `make mutants` first" in capsys.readouterr().out
