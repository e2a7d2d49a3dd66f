"""validation/offline_rl/d3rlpy_anchor.py: the argument checks, and (only where the d3rlpy venv
has been built by hand, never in CI) a quick run end to end."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from kalmanbc.data import collect, run_episodes, save_dataset

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-d3rlpy"
_spec = importlib.util.spec_from_file_location(
    "d3rlpy_anchor", ROOT / "validation" / "offline_rl" / "d3rlpy_anchor.py"
)
anchor = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(anchor)


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--algos", "cql,dqn"], "--algos"),
        (["--seeds", "0,x"], "--seeds"),
        (["--steps", "0"], "--steps"),
        (["--episode-seed", "-1"], "--episode-seed"),
    ],
)
def test_bad_arguments_are_one_line_errors_before_any_work(tmp_path, capsys, flags, named):
    venv = tmp_path / "venv"
    rc = anchor.main(["--data", str(tmp_path / "d.npz"), "--out", str(tmp_path / "out"),
                      "--venv", str(venv), *flags])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and named in err
    assert not venv.exists()  # refused before the environment was built


def test_a_missing_dataset_is_refused_before_the_venv_is_built(tmp_path, capsys):
    venv = tmp_path / "venv"
    rc = anchor.main(["--data", str(tmp_path / "none.npz"), "--out", str(tmp_path / "out"),
                      "--venv", str(venv), "--quick"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "none.npz" in err
    assert not venv.exists()


@pytest.mark.skipif(
    not (VENV / "bin" / "python").exists(),
    reason="the d3rlpy venv is not built (validation/offline_rl/d3rlpy_anchor.py builds it; "
    "CI does not)",
)
def test_quick_anchor_trains_exports_and_rolls_out_on_kalmanbc_episodes(tmp_path, capsys):
    data = tmp_path / "cartpole.npz"
    save_dataset(collect("CartPole-v1", n_episodes=6, seed=0, epsilon=0.3), data)
    out = tmp_path / "anchor"
    argv = ["--data", str(data), "--quick", "--seeds", "0", "--algos", "cql,bcq",
            "--out", str(out), "--venv", str(VENV), "--n-envs", "3"]  # fmt: skip
    assert anchor.main(argv) == 0, capsys.readouterr().err
    text = (out / "results.json").read_text()
    assert str(tmp_path) not in text  # no machine paths
    res = json.loads(text)
    assert res["data"]["file"] == "cartpole.npz" and res["online"] == {"episodes": 5, "seed": 2}
    for algo, name in (("cql", "DiscreteCQL"), ("bcq", "DiscreteBCQ")):
        r = res["algos"][algo]
        assert r["d3rlpy_algo"] == name and r["config"]["hidden_units"] == [256, 256]
        (s,) = r["seeds"]
        assert len(s["returns"]) == 5 and s["mean_return"] == pytest.approx(np.mean(s["returns"]))
        assert s["updates_per_second"] > 0
        train = json.loads((out / f"{algo}-seed0" / "train.json").read_text())
        assert train["export_agreement"] == 1.0 and train["steps"] == 200
        # The same policy on the same episodes one environment at a time: kalmanbc's episodes
        # are fixed by their seeds, not by how many environments step together.
        again = run_episodes(
            "CartPole-v1", anchor.ScriptedPolicy(out / s["policy"]), 5, 2, n_envs=1, record=False
        )
        assert again.returns.tolist() == s["returns"]
    assert res["versions"]["training"]["d3rlpy"].startswith("2.8")
    # A second run reuses the trained seeds (same settings) instead of training again.
    stamp = (out / "cql-seed0" / "train.json").stat().st_mtime_ns
    assert anchor.main(argv) == 0
    assert (out / "cql-seed0" / "train.json").stat().st_mtime_ns == stamp
