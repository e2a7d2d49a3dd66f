"""Sub-optimal experts: the first DQN checkpoint whose return lies in a band."""

import json

import pytest

from kalmanbc.data.experts import load_expert, train_to_target


def _scores(values):
    it = iter(values)
    return lambda qnet: {"mean_return": float(next(it)), "std_return": 0.0}


def test_the_first_checkpoint_in_the_band_is_kept(tmp_path):
    lines = []
    res = train_to_target(
        "CartPole-v1",
        target=20.0,
        tolerance=2.5,
        eval_every=100,
        total_timesteps=600,
        out_dir=tmp_path,
        command="kalmanbc expert train --env CartPole-v1 --target-return 20",
        evaluate=_scores([10, 21, 19, 40]),
        log=lines.append,
    )
    assert res.found and res.seed == 0 and res.timesteps == 200
    assert [c["mean_return"] for c in res.checkpoints] == [10.0, 21.0]  # it stopped there
    manifest = json.loads(res.manifest_path.read_text())
    assert manifest["timesteps"] == 200 and manifest["eval"]["mean_return"] == 21.0
    assert manifest["target_return"] == 20.0 and manifest["command"].startswith("kalmanbc")
    assert {"torch", "gymnasium", "stable_baselines3"} <= set(manifest["versions"])
    assert res.weights_path.name == "dqn_CartPole-v1-target20.pt"
    expert = load_expert("CartPole-v1", path=res.weights_path)
    assert expert.manifest["seed"] == 0 and expert.n_actions == 2
    assert any("in the band" in line for line in lines)


def test_no_checkpoint_in_the_band_writes_nothing(tmp_path):
    res = train_to_target(
        "CartPole-v1",
        target=100.0,
        tolerance=1.0,
        seeds=(0, 1),
        eval_every=150,
        total_timesteps=300,
        out_dir=tmp_path,
        evaluate=_scores(range(10, 200, 10)),
        log=lambda s: None,
    )
    assert not res.found and res.weights_path is None and list(tmp_path.iterdir()) == []
    # Every seed was tried; DQN collects in chunks of train_freq, so it may pass 300 steps.
    assert {c["seed"] for c in res.checkpoints} == {0, 1}
    assert [c["timesteps"] for c in res.checkpoints if c["seed"] == 1][:2] == [150, 300]


def test_bad_arguments():
    with pytest.raises(ValueError, match="tolerance"):
        train_to_target("CartPole-v1", 20.0, 0.0)
    with pytest.raises(ValueError, match="eval_every"):
        train_to_target("CartPole-v1", 20.0, 1.0, eval_every=0)
    with pytest.raises(ValueError, match="seeds"):
        train_to_target("CartPole-v1", 20.0, 1.0, seeds=())
