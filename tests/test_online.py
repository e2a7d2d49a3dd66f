"""Tests of kalmanbc.evaluation.online / evaluate and `kalmanbc evaluate`: batched online
rollouts through DeployedPolicy and run_episodes, the training padding at an episode's start, the
per-episode seeds, and the offline report of a tiny trained run."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc.calibration import load_calibrator
from kalmanbc.cli import main
from kalmanbc.core.rollout import standard_error
from kalmanbc.data import (
    WindowDataset,
    collect,
    episode_seeds,
    run_episodes,
)
from kalmanbc.evaluation.evaluate import evaluate, resolve_target
from kalmanbc.evaluation.online import environment_of, evaluate_online
from kalmanbc.policies import VecDeployedPolicy, load_policy, make_policy
from kalmanbc.training import TrainConfig, train_bc

MASKED = [{"kind": "mask", "indices": [1, 3]}]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A masked CartPole-v1 train/test pair (6 and 3 expert episodes) and an FF trained on it
    for one epoch."""
    root = tmp_path_factory.mktemp("online")
    train, test = root / "train.npz", root / "test.npz"
    collect("CartPole-v1", 6, seed=0, wrappers=MASKED).save(train)
    collect("CartPole-v1", 3, seed=1, wrappers=MASKED).save(test)
    run = root / "run"
    train_bc(train, "ff", run, TrainConfig(epochs=1, batch_size=256), progress=False)
    return {"train": train, "test": test, "run": run}


def test_standard_error_is_the_sample_std_over_root_n() -> None:
    # values 1, 2, 3, 4: sample variance 5/3, s.e. sqrt(5/3) / 2
    assert standard_error([1.0, 2.0, 3.0, 4.0]) == pytest.approx(math.sqrt(5 / 3) / 2)
    assert standard_error([7.0]) == 0.0
    with pytest.raises(ValueError, match="non-empty"):
        standard_error([])


def test_report_figures_follow_from_the_returns() -> None:
    policy = make_policy("lstm", 4, 2, hidden=8, window=4, seed=3)
    rep = evaluate_online(policy, "CartPole-v1", MASKED, n_episodes=7, seed=5, n_envs=3)
    r = np.asarray(rep["returns"])
    assert r.shape == (7,) and len(rep["lengths"]) == 7
    assert rep["cumulative_reward"] == pytest.approx(r.sum())
    assert rep["mean_return"] == pytest.approx(r.mean())
    assert rep["stderr_return"] == pytest.approx(r.std(ddof=1) / math.sqrt(7))
    assert rep["episode_seeds"] == episode_seeds(5, 7).tolist()
    assert rep["runner"] == {"policy": "lstm", "mode": "window", "window": 4}
    assert rep["wrappers"] == MASKED
    # CartPole pays 1 per step: the return of an episode is its length.
    assert rep["returns"] == [float(n) for n in rep["lengths"]]


@pytest.mark.parametrize("mode", ["window", "stream"])
def test_episodes_replay_from_their_seeds_whatever_n_envs(mode: str) -> None:
    policy = make_policy("dkf", 4, 2, dt=0.02, latent_dim=4, window=3, control=True, seed=1)
    short = evaluate_online(
        policy, "CartPole-v1", MASKED, n_episodes=4, seed=9, mode=mode, n_envs=2
    )
    longer = evaluate_online(
        policy, "CartPole-v1", MASKED, n_episodes=9, seed=9, mode=mode, n_envs=5
    )
    # Episode k is reset with episode_seeds(seed, n)[k] whatever slot runs it: a longer run
    # with more environments extends the shorter one.
    assert longer["returns"][:4] == short["returns"]
    assert longer["episode_seeds"][:4] == short["episode_seeds"]


def test_window_mode_equals_streaming_while_episodes_fit_the_window() -> None:
    # With a window longer than any episode the sliding window holds the whole episode, so the
    # left-padded forward() and the recurrent step() see the same steps: same actions.
    policy = make_policy("lstm", 4, 2, hidden=8, window=500, seed=2)
    runs = {
        mode: evaluate_online(
            policy, "CartPole-v1", MASKED, n_episodes=6, seed=4, mode=mode, n_envs=3
        )
        for mode in ("window", "stream")
    }
    assert runs["window"]["returns"] == runs["stream"]["returns"]
    assert runs["stream"]["runner"]["window"] is None


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("ff", {"frame_stack": 3}),
        ("dkf", {"dt": 0.02, "latent_dim": 4, "window": 5, "control": True}),
        (
            "dkf",
            {"dt": 0.02, "latent_dim": 4, "window": 5, "head_inputs": ["mean", "obs"]},
        ),
    ],
)
def test_online_actions_are_the_policy_on_training_windows(name: str, kwargs: dict) -> None:
    # Roll out, record what was seen, cut the recording into training windows (WindowDataset:
    # left padding at an episode's start, previous actions for the control input): the policy's
    # greedy actions on those windows are the actions it took online, step for step.
    policy = make_policy(name, 4, 2, seed=0, **kwargs)
    with torch.no_grad():  # no biases, large head: the actions depend on what is seen
        for key, p in policy.named_parameters():
            if key.endswith("bias"):
                p.zero_()
            elif key.startswith(("net", "head")):
                p.mul_(20.0)
    adapter = VecDeployedPolicy(policy, n_envs=3)
    r = run_episodes("CartPole-v1", adapter, 5, seed=2, wrappers=MASKED, n_envs=3)
    ds = r.to_dataset({"n_actions": 2})
    windows = WindowDataset(ds, policy.context_length, prev_action=policy.uses_prev_action)
    batch = windows.get_batch(np.arange(len(windows)))
    with torch.no_grad():
        logits = policy(batch[0], batch[1], *batch[3:])
    np.testing.assert_array_equal(logits.argmax(-1).numpy(), r.action)
    assert set(r.action.tolist()) == {0, 1}  # not a constant policy: the test can fail
    # the episodes' first steps really are padded windows
    assert not bool(batch[1][0, 0])


def test_bad_input_is_refused_before_any_rollout() -> None:
    policy = make_policy("ff", 4, 2)
    with pytest.raises(ValueError, match="mode"):
        evaluate_online(policy, "CartPole-v1", n_episodes=2, mode="replay")
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_online(policy, "CartPole-v1", n_episodes=0)
    with pytest.raises(ValueError, match="obs_dim 6"):
        evaluate_online(policy, "Acrobot-v1", n_episodes=2)
    with pytest.raises(ValueError, match="env_id"):
        environment_of({"env_id": "Synthetic"})


def test_evaluate_a_run_offline_and_online(tiny_run: dict[str, Path], tmp_path: Path) -> None:
    png = tmp_path / "rel.png"
    rep = evaluate(
        tiny_run["run"], tiny_run["test"], n_episodes=5, seed=3, n_envs=5, reliability_png=png
    )
    off, on = rep["offline"], rep["online"]
    assert off["n"] == 3 * 500  # every step of the three test episodes
    assert 0.0 <= off["raw"]["accuracy"] <= 1.0
    assert off["scaled"]["accuracy"] == off["raw"]["accuracy"]  # T leaves argmax unchanged
    # the temperature is fitted on the run's validation episodes, not on the test set
    cfg = json.loads((tiny_run["run"] / "config.json").read_text())
    assert off["validation"]["episodes"] == len(cfg["data"]["val_episode_ids"])
    assert off["validation"]["nll_scaled"] <= off["validation"]["nll_raw"] + 1e-12
    assert png.is_file() and png.stat().st_size > 1000
    # every calibrator fitted on the validation episodes; the chosen one saved in the run
    conf = off["confidence"]
    assert {"raw", "temperature", "position"} <= set(conf["calibrators"])
    assert conf["calibrators"]["temperature"]["params"]["temperature"] == off["temperature"]
    assert conf["calibrator"] in conf["calibrators"]
    saved = load_calibrator(tiny_run["run"] / "calibrator.json")
    assert saved.to_dict() == conf["calibrators"][conf["calibrator"]]["params"]
    assert off["calibrator_json"] == "calibrator.json"  # relative to the run directory
    assert (tiny_run["run"] / "calibrator.json").is_file()
    raw_rc = conf["selective"]["raw"]
    assert raw_rc["n"] == off["n"] and 0.0 <= raw_rc["aurc"] <= 1.0
    assert raw_rc["accuracy_at"]["1"] == pytest.approx(off["raw"]["accuracy"])
    # online in the training data's environment and wrappers
    assert (on["env_id"], on["wrappers"], on["n_episodes"]) == ("CartPole-v1", MASKED, 5)
    # a policy file finds its run (validation episodes) through its metadata
    tgt = resolve_target(tiny_run["run"] / "best.pt")
    assert tgt.run_dir == tiny_run["run"] and tgt.val_episodes == cfg["data"]["val_episode_ids"]


def test_evaluate_without_validation_data_applies_the_stored_calibrator(
    tiny_run: dict[str, Path], tmp_path: Path
) -> None:
    evaluate(tiny_run["run"], tiny_run["test"], online=False)  # fits and saves calibrator.json
    run = tmp_path / "run"
    shutil.copytree(tiny_run["run"], run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["data"]["dataset"] = str(tmp_path / "gone.npz")  # the training data are not reachable
    (run / "config.json").write_text(json.dumps(cfg))
    rc_png = tmp_path / "rc.png"
    off = evaluate(run, tiny_run["test"], online=False, risk_coverage_png=rc_png)["offline"]
    stored = load_calibrator(run / "calibrator.json")
    conf = off["confidence"]
    assert conf["calibrator"] == "stored" and conf["calibrators"]["stored"]["params"] == (
        stored.to_dict()
    )
    assert off["temperature"] is None and off["validation"] is None
    assert rc_png.is_file() and off["risk_coverage_png"] == str(rc_png)
    (run / "calibrator.json").unlink()
    with pytest.raises(ValueError, match="no validation data for the calibrators"):
        evaluate(run, tiny_run["test"], online=False)


def test_cli_evaluate(tiny_run: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "evaluate",
        str(tiny_run["run"]),
        "--test",
        str(tiny_run["test"]),
        "--episodes",
        "4",
        "--n-envs",
        "2",
        "--quiet",
    ]
    assert main([*argv, "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["online"]["n_episodes"] == 4 and len(rep["online"]["episode_seeds"]) == 4
    assert rep["offline"]["n_bins"] == 15
    assert main([*argv, "--mode", "stream"]) == 0
    text = capsys.readouterr().out
    assert "per episode" in text and "stream" in text and "temperature" in text
    assert "AURC" in text and "calibrator: " in text
    # missing test set for the offline part: a clear error, exit 2
    assert main(["evaluate", str(tiny_run["run"])]) == 2
    assert "--test" in capsys.readouterr().err
    assert main(["evaluate", str(tiny_run["run"]) + "-nope", "--online-only"]) == 2


@pytest.mark.slow
def test_cli_evaluate_a_dkf_with_probe_and_plots(
    tiny_run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "dkf"
    args = {"latent_dim": 4, "window": 4, "control": True}
    train_bc(
        tiny_run["train"],
        "dkf",
        run,
        TrainConfig(epochs=1, batch_size=256),
        policy_args=args,
        progress=False,
    )
    rc, fp = tmp_path / "rc.png", tmp_path / "filter.png"
    argv = ["evaluate", str(run), "--test", str(tiny_run["test"]), "--offline-only", "--quiet"]
    assert main([*argv, "--risk-plot", str(rc), "--filter-plot", str(fp)]) == 0
    text = capsys.readouterr().out
    assert "uncertainty:logdet_P" in text and "uncertainty:trace_P" in text
    assert "linear probe latent -> true state" in text and "cart velocity" in text
    assert "filter on 3 test episodes: mean NIS / m" in text
    assert rc.stat().st_size > 1000 and fp.stat().st_size > 1000
    assert (run / "calibrator.json").is_file()
    # the filter diagnostics of an FF: a one-line error, exit 2
    assert (
        main(
            [
                "evaluate",
                str(tiny_run["run"]),
                "--test",
                str(tiny_run["test"]),
                "--offline-only",
                "--filter-plot",
                str(fp),
            ]
        )
        == 2
    )
    assert "filter_png: the filter diagnostics need a DKF policy" in capsys.readouterr().err


def test_dkf_head_on_the_current_observation_streams_like_its_windows() -> None:
    # head_inputs "obs": the head reads z_L, the window's last observation, beside the filter's
    # mean; streaming the first k <= L steps equals forward() on the left-padded window.
    torch.manual_seed(0)
    policy = make_policy(
        "dkf",
        3,
        2,
        dt=0.1,
        latent_dim=4,
        window=6,
        control=True,
        head_inputs=["mean", "prediction", "obs"],
        seed=4,
    )
    assert policy.head.in_features == 4 + 4 + 3
    obs = torch.randn(2, 6, 3)
    prev = torch.tensor([[-1, 0, 1, 1, 0, 1], [-1, 1, 1, 0, 0, 0]])
    policy.reset(2)
    with torch.no_grad():
        for k in range(6):
            streamed = policy.step(obs[:, k], prev[:, k])
            mask = torch.zeros(2, 6, dtype=torch.bool)
            mask[:, 5 - k :] = True
            window = torch.zeros(2, 6, 3)
            window[:, 5 - k :] = obs[:, : k + 1]
            pw = torch.full((2, 6), -1)
            pw[:, 5 - k :] = prev[:, : k + 1]
            torch.testing.assert_close(streamed, policy(window, mask, pw))
        # the head's z_L part is W_z z_L: with the filter's columns zeroed, the logits are
        # an affine map of the last observation alone
        policy.head.weight[:, :8] = 0.0
        full = torch.ones(2, 6, dtype=torch.bool)
        expected = obs[:, -1] @ policy.head.weight[:, 8:].T + policy.head.bias
        torch.testing.assert_close(policy(obs, full, prev), expected)


def test_dkf_hidden_layer_head_streams_like_its_windows_and_round_trips(tmp_path: Path) -> None:
    # head_hidden: logits = W2 ReLU(W1 [x_L | F x_L | z_L] + b1) + b2; the head is the only
    # change, so streaming still equals the left-padded window, and the file keeps it.
    policy = make_policy(
        "dkf",
        4,
        2,
        dt=0.02,
        latent_dim=3,
        window=4,
        control=True,
        head_inputs=["mean", "prediction", "obs"],
        head_hidden=5,
        seed=1,
    )
    assert [type(m).__name__ for m in policy.head] == ["Linear", "ReLU", "Linear"]
    assert policy.head[0].in_features == 3 + 3 + 4 and policy.head[0].out_features == 5
    with torch.no_grad():
        for layer in (policy.head[0], policy.head[2]):  # the actions depend on the input
            layer.bias.zero_()
            layer.weight.mul_(20.0)
    adapter = VecDeployedPolicy(policy, n_envs=2, mode="stream")
    r = run_episodes("CartPole-v1", adapter, 3, seed=6, wrappers=MASKED, n_envs=2)
    assert set(r.action.tolist()) == {0, 1}
    ds = r.to_dataset({"n_actions": 2})
    # streaming sees the whole episode, the window only the last 4 steps: they agree on each
    # episode's first 4 steps
    first = ds.step_in_episode() < 4
    windows = WindowDataset(ds, 4, prev_action=True)
    batch = windows.get_batch(np.flatnonzero(first))
    with torch.no_grad():
        logits = policy(batch[0], batch[1], batch[3])
    np.testing.assert_array_equal(logits.argmax(-1).numpy(), r.action[first])
    policy.save(tmp_path / "dkf.pt")
    again = load_policy(tmp_path / "dkf.pt")
    assert again.config["head_hidden"] == 5
    with torch.no_grad():
        torch.testing.assert_close(again(batch[0], batch[1], batch[3]), logits)
    with pytest.raises(ValueError, match="head_hidden"):
        make_policy("dkf", 4, 2, dt=0.02, head_hidden=-1)


def test_dkf_residual_head_starts_as_its_linear_part_and_round_trips(tmp_path: Path) -> None:
    # head_residual: logits = W h + b + W2 ReLU(W1 h + b1) + b2 with W2 = 0, b2 = 0 at the
    # start, so the untrained policy is the linear head; after any change to W2 the sum is
    # the two parts' sum, and the file keeps both.
    policy = make_policy(
        "dkf",
        4,
        2,
        dt=0.02,
        latent_dim=3,
        window=4,
        control=True,
        head_inputs=["mean", "prediction", "obs"],
        head_hidden=5,
        head_residual=True,
        seed=1,
    )
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(3, 4, 4, generator=g)
    mask = torch.tensor([[False, True, True, True], [True] * 4, [False, False, True, True]])
    prev = torch.randint(0, 2, (3, 4), generator=g)
    head = policy.head
    features = torch.randn(3, 10, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(head(features), head.linear(features))
        head.correction[2].weight.normal_(generator=g)
        head.correction[2].bias.normal_(generator=g)
        hidden = torch.relu(features @ head.correction[0].weight.T + head.correction[0].bias)
        expected = (
            features @ head.linear.weight.T
            + head.linear.bias
            + hidden @ head.correction[2].weight.T
            + head.correction[2].bias
        )
        torch.testing.assert_close(head(features), expected)
        logits = policy(obs, mask, prev)
    policy.save(tmp_path / "dkf.pt")
    again = load_policy(tmp_path / "dkf.pt")
    assert again.config["head_residual"] is True
    with torch.no_grad():
        torch.testing.assert_close(again(obs, mask, prev), logits)
    with pytest.raises(ValueError, match="head_residual: needs head_hidden > 0"):
        make_policy("dkf", 4, 2, dt=0.02, head_residual=True)
    with pytest.raises(TypeError, match="head_residual"):
        make_policy("dkf", 4, 2, dt=0.02, head_hidden=3, head_residual="yes")


def test_a_deployed_dkf_reads_its_window_covariances_from_the_grid(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Outside autograd the window's covariance pass is the first T steps of the cached gain
    # grid instead of being recomputed every step: the same loop, so the same bits, for full
    # and left-padded windows, with the control input and the head reading log P.
    policy = make_policy(
        "dkf", 4, 2, dt=0.02, latent_dim=4, window=5, control=True,
        head_inputs=["mean", "logvar", "prediction"], seed=3,
    ).eval()  # fmt: skip
    with torch.no_grad():  # a vector field that is not zero: Q(t), R(t) change along the window
        for p in policy.ode.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(0)))
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(6, 5, 4, generator=g)
    mask = torch.arange(5).expand(6, 5) >= torch.tensor([0, 0, 1, 2, 3, 4]).view(6, 1)
    prev = torch.randint(-1, 2, (6, 5), generator=g)
    with torch.inference_mode():
        fast = policy(obs, mask, prev)
        window = policy.filter_window(obs, mask, prev)
    monkeypatch.setattr(policy, "window_covariances", lambda T: None)
    with torch.inference_mode():
        plain = policy(obs, mask, prev)
        plain_window = policy.filter_window(obs, mask, prev)
    assert torch.equal(fast, plain)
    for a, b in zip(window, plain_window, strict=True):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_cli_evaluate_records_the_online_episodes_for_the_monitor(
    tiny_run: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from kalmanbc.data import load_dataset

    rec = tmp_path / "played.npz"
    argv = ["evaluate", str(tiny_run["run"]), "--online-only", "--episodes", "5", "--n-envs", "2",
            "--quiet"]  # fmt: skip
    assert main([*argv, "--record", str(rec), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["online"]
    assert rep["recorded"] == str(rec)
    ds = load_dataset(rec)
    # The file holds exactly the episodes the report scored, in order, with the true states
    # the mask hides, and names what acted (the policy, as deployed) and the command.
    assert ds.n_episodes == 5 and ds.episode_returns().tolist() == rep["returns"]
    assert ds.metadata["seed"] == rep["seed"] and ds.metadata["wrappers"] == MASKED
    assert ds.state is not None and ds.state.shape == (ds.n_transitions, 4)
    assert ds.metadata["expert"]["kind"] == "policy" and ds.metadata["expert"]["policy"] == "ff"
    assert (
        "--record played.npz" in ds.metadata["command"]
        and str(tmp_path) not in (ds.metadata["command"])
    )
    # The monitor reads it like a collected dataset.
    model = tmp_path / "model.json"
    assert main(["monitor", "fit", str(rec), "--out", str(model), "--iterations", "2",
                 "--quiet"]) == 0  # fmt: skip
    assert model.is_file()
    # A destination that is one of evaluate's inputs is refused before any work.
    best = tiny_run["run"] / "best.pt"
    before = best.read_bytes()
    assert main([*argv, "--record", str(best)]) == 2
    assert "--record" in capsys.readouterr().err and best.read_bytes() == before
