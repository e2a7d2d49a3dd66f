"""Continuous actions end to end through the command line: collect masked Pendulum-v1 with the
shipped SAC expert, train an FF clone for one epoch (which writes its continuous calibrator),
evaluate it offline (the continuous report, raw and calibrated, with its plots) and online; and
the one-line refusals of the discrete-only commands."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from kalmanbc import cli
from kalmanbc.calibration.continuous import INTERVAL_LEVELS, load_continuous_calibrator
from kalmanbc.data.dataset import load_dataset


@pytest.mark.slow
def test_collect_train_evaluate_pendulum(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = str(tmp_path / "p.npz")
    run = str(tmp_path / "ff")
    args = ["collect", "--env", "Pendulum-v1", "--episodes", "4", "--mask", "2", "--out", data]
    assert cli.main(args) == 0
    ds = load_dataset(data)
    assert ds.continuous and ds.action.shape == (800, 1) and ds.metadata["expert"]["kind"] == "sac"
    # The expert swings the pendulum up: far above a random policy's -1200 or so.
    assert ds.metadata["behaviour_return"] > -400
    capsys.readouterr()
    assert cli.main(["dataset", "info", data]) == 0
    assert "actions      continuous [1] in [[-2.0], [2.0]]" in capsys.readouterr().out
    assert (
        cli.main(["train", data, "--policy", "ff", "--out", run, "--epochs", "1", "--quiet"]) == 0
    )
    printed = capsys.readouterr().out
    assert "validation NLL" in printed and "calibrator chosen on the validation episodes" in printed
    # Training chose the continuous calibrator on the validation episode and saved it.
    cal = load_continuous_calibrator(Path(run) / "calibrator.json")
    assert cal.n_dims == 1
    _check_offline_report(run, data, cal.describe(), tmp_path, capsys)
    args = ["evaluate", run, "--online-only", "--episodes", "2", "--json", "--quiet"]
    assert cli.main(args) == 0
    online = json.loads(capsys.readouterr().out)["online"]
    assert online["n_episodes"] == 2 and len(online["returns"]) == 2
    assert online["runner"]["action"] == "mean"
    assert cli.main([*args, "--sample-actions", "3"]) == 0
    sampled = json.loads(capsys.readouterr().out)["online"]
    assert sampled["runner"]["action"] == "sample (seed 3)"
    assert sampled["returns"] != online["returns"]
    # Discrete-only commands refuse the continuous file in one line, naming it.
    for argv in (
        ["train", data, "--policy", "ff", "--algo", "iql", "--out", str(tmp_path / "iql")],
        ["evaluate", run, "--test", data, "--offline-only", "--ope"],
    ):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "needs discrete actions" in err and data in err and "\n" not in err


def _check_offline_report(
    run: str, data: str, calibrator: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``evaluate RUN --test DATA`` of a continuous run: the report's keys, finite values,
    coverages in [0, 1], both plots written, and the printed table."""
    pit_png = tmp_path / "pit.png"
    args = ["evaluate", run, "--test", data, "--offline-only", "--plot", str(pit_png)]
    assert cli.main([*args, "--json", "--quiet"]) == 0
    off = json.loads(capsys.readouterr().out)["offline"]
    assert off["kind"] == "continuous" and off["n"] == 800 and off["n_dims"] == 1
    assert off["calibrator"] == calibrator
    assert off["calibrator_source"] == "the run's calibrator.json"
    for part in ("raw", "calibrated"):
        r = off[part]
        for key in ("nll", "pit_error"):
            assert math.isfinite(r[key])
        for key in ("nll_per_dim", "pit_error_per_dim", "crps_per_dim", "mse"):
            assert len(r[key]) == 1 and all(math.isfinite(v) for v in r[key])
        assert sorted(r["coverage"]) == sorted(f"{a:g}" for a in INTERVAL_LEVELS)
        for cov in r["coverage"].values():
            assert all(0.0 <= c <= 1.0 for c in cov)
        assert 0.0 <= r["pit_error"] < 1.0 and r["crps_per_dim"][0] >= 0.0
        assert sum(r["pit_histogram"]["count"][0]) == 800
    # The deployed action of a variance calibrator is the raw median: the same squared error.
    if off["calibrator_params"]["kind"] != "gaussian_isotonic":
        assert off["calibrated"]["mse"] == off["raw"]["mse"]
    assert pit_png.stat().st_size > 0 and (tmp_path / "pit_coverage.png").stat().st_size > 0
    assert cli.main([*args, "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "cov 0.9" in printed and "calibrated" in printed and "PIT err" in printed
    # Without the run's file the calibrator is chosen afresh on its validation episodes (the
    # same decisions training used: the same choice) and written back.
    stored = (Path(run) / "calibrator.json").read_text()
    (Path(run) / "calibrator.json").unlink()
    assert cli.main([*args, "--json", "--quiet"]) == 0
    again = json.loads(capsys.readouterr().out)["offline"]
    assert again["calibrator_source"] == "chosen on the validation decisions"
    assert again["validation"]["n"] == 200 and again["calibrated"] == off["calibrated"]
    assert json.loads((Path(run) / "calibrator.json").read_text()) == json.loads(stored)
