"""tools/gen_numbers.py: the fields of a generated region."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "gen_numbers", Path(__file__).resolve().parents[1] / "tools" / "gen_numbers.py"
)
gen_numbers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gen_numbers)


def test_fields_follow_dotted_paths_whose_keys_may_hold_dots() -> None:
    data = {
        "settings": {"noise-0.01": {"ret": {"mean": 280.94, "se": 22.4}}, "noise": {"x": 1}},
        "rows": [{"v": 0.5}],
    }
    assert gen_numbers.render("{settings.noise-0.01.ret!m:.1f}", data) == "280.9 ± 22.4"
    assert gen_numbers.render("{settings.noise.x} {rows.0.v!2}", data) == "1 0.50"
    with pytest.raises(KeyError, match="no key 'missing'"):
        gen_numbers.render("{settings.missing.x}", data)


def test_lowest_and_highest_of_an_entry_or_a_list() -> None:
    data = {"ret": {"mean": 480.0, "se": 11.8, "values": [500.0, 400.0, 419.5]}, "xs": [3, 1, 2]}
    assert gen_numbers.render("{ret!l:.1f} to {ret!h:.1f}", data) == "400.0 to 500.0"
    assert gen_numbers.render("{xs!l:.0f}/{xs!h:.0f}", data) == "1/3"


def test_counts_name_the_deployed_calibrator_as_the_reproduction_report_does() -> None:
    from kalmanbc.evaluation.confidence import chosen_label

    for chosen in ({"isotonic": 10}, {"temperature": 1, "position": 9}, {"b": 5, "a": 5}):
        assert gen_numbers.render("{c!k}", {"c": chosen}) == chosen_label(chosen)
    assert gen_numbers.render("{c!k}", {"c": {"temperature": 1, "position": 9}}) == (
        "position 9, temperature 1"
    )
