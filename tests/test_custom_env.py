"""A user's own environment and expert: a gymnasium env in a module of its own, a scripted policy
as the expert, ``module:Id`` and imported ids, zoo entries and thresholds for ``expert train``."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from kalmanbc.core.rollout import ONLINE_SEED
from kalmanbc.data import collect, envs, load_dataset
from kalmanbc.data import experts as ex
from kalmanbc.data.envs import gym_make, import_modules, make_env, qualified_env_id
from kalmanbc.data.experts import (
    PolicyExpert,
    dqn_hyperparams,
    expert_file_stem,
    expert_paths,
    resolve_expert,
    train_until_solved,
)
from kalmanbc.data.experts import train as expert_train

# A point mass on a line: state (x, v); actions push left, coast, push right; reward -x^2 per
# step; 40 steps. The scripted expert is a PD controller on the TRUE state.
MODULE_SOURCE = '''
import gymnasium as gym
import gymnasium as gym
import numpy as np


class PointMass1D(gym.Env):
    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(3)
        self.dt = 0.1
        self.mass = 1.0
        self.force = 1.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = self.np_random.uniform([-1.0, -0.5], [1.0, 0.5]).astype(np.float64)
        return self.s.astype(np.float32), {}

    def step(self, action):
        x, v = self.s
        v = v + self.force * (int(action) - 1) / self.mass * self.dt
        x = x + v * self.dt
        self.s = np.array([x, v])
        return self.s.astype(np.float32), float(-x * x), False, False, {}


def heuristic(state):
    """PD control on the true state: push against x + v."""
    u = state[:, 0] + state[:, 1]
    return np.where(u > 0.05, 0, np.where(u < -0.05, 2, 1))


class Heuristic:
    """The same controller behind the VecPolicy protocol (counts its episode starts)."""

    uses_state = True

    def __init__(self):
        self.starts = 0

    def reset_env(self, env_index, episode_seed):
        self.starts += 1

    def act(self, x, env_indices):
        return heuristic(x)


def bad_shape(state):
    return np.zeros((len(state), 2), dtype=np.int64)


def out_of_range(state):
    return np.full(len(state), 7)


gym.register(id="PointMass1D-v0", entry_point=PointMass1D, max_episode_steps=40)
'''


@pytest.fixture
def pointmass(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """Writes the module into a temporary folder (the working directory) and imports nothing;
    yields its name and removes it and its registration afterwards."""
    name = "kbc_pointmass"
    (tmp_path / f"{name}.py").write_text(MODULE_SOURCE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    yield name
    sys.modules.pop(name, None)
    envs.unregister_env("PointMass1D-v0")
    assert "PointMass1D-v0" not in gym.registry
    assert qualified_env_id("PointMass1D-v0") == "PointMass1D-v0"  # the record of its module too


def test_module_id_form_imports_the_module_from_the_working_directory(pointmass: str) -> None:
    env = make_env(f"{pointmass}:PointMass1D-v0", [{"kind": "mask", "indices": [1]}])
    obs, info = env.reset(seed=0)
    assert obs[1] == 0.0 and info["state"][1] != 0.0
    assert qualified_env_id("PointMass1D-v0") == f"{pointmass}:PointMass1D-v0"


def test_scripted_expert_collects_and_the_metadata_says_what_it_was(pointmass: str) -> None:
    import_modules([pointmass])
    mod = sys.modules[pointmass]
    ds = collect("PointMass1D-v0", 6, seed=1, expert=mod.heuristic, n_envs=3)
    meta = ds.metadata
    # the plain id is recorded with its module, so another process can rebuild the env
    assert meta["env_id"] == f"{pointmass}:PointMass1D-v0"
    assert meta["expert"]["kind"] == "policy"
    assert meta["expert"]["name"] == f"{pointmass}:heuristic"
    assert ds.n_episodes == 6 and ds.n_transitions == 6 * 40
    # the recorded actions are the controller's on the observed (here: true) states
    np.testing.assert_array_equal(ds.action, mod.heuristic(ds.obs))
    idle = collect("PointMass1D-v0", 6, seed=1, expert=lambda s: np.ones(len(s), int), n_envs=3)
    assert ds.episode_returns().mean() > idle.episode_returns().mean()


def test_expert_as_module_attr_string_instantiates_a_class(pointmass: str, tmp_path: Path) -> None:
    env_id = f"{pointmass}:PointMass1D-v0"
    ds = collect(env_id, 4, seed=2, expert=f"{pointmass}:Heuristic", epsilon=0.5, n_envs=2)
    assert ds.metadata["expert"] == {
        "kind": "policy",
        "name": f"{pointmass}:Heuristic",
        "type": f"{pointmass}:Heuristic",
        "env_id": env_id,
        "epsilon": 0.5,
        "uses_state": True,
    }
    greedy = sys.modules[pointmass].heuristic(ds.obs)
    share = float(np.mean(ds.action != greedy))
    assert 0.15 < share < 0.55  # epsilon 0.5 over 3 actions: about a third differ
    again = collect(env_id, 4, seed=2, expert=f"{pointmass}:Heuristic", epsilon=0.5, n_envs=4)
    np.testing.assert_array_equal(ds.action, again.action)  # seeded per episode, not per slot
    path = tmp_path / "d.npz"
    ds.save(path)
    assert load_dataset(path).metadata["expert"]["name"] == f"{pointmass}:Heuristic"


def test_bad_expert_actions_are_named_errors(pointmass: str) -> None:
    env_id = f"{pointmass}:PointMass1D-v0"
    with pytest.raises(ValueError, match=r"expert .*bad_shape.*shape \(2,\)"):
        collect(env_id, 2, expert=f"{pointmass}:bad_shape", n_envs=2)
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 3\).*\[7\]"):
        collect(env_id, 2, expert=f"{pointmass}:out_of_range", n_envs=2)
    with pytest.raises(ValueError, match="has no attribute 'nothing'"):
        collect(env_id, 2, expert=f"{pointmass}:nothing")
    with pytest.raises(ValueError, match="expected a callable"):
        PolicyExpert(3, env_id, n_actions=3)
    with pytest.raises(ValueError, match="Q-network maps 4 -> 2"):
        resolve_expert(None, "CartPole-v1", obs_dim=2, n_actions=3)


def test_a_module_that_fails_to_import_is_one_line(tmp_path: Path, pointmass: str) -> None:
    (tmp_path / "kbc_broken.py").write_text("import numpy\n\nx = 1 / 0\n")
    (tmp_path / "kbc_syntax.py").write_text("def f(:\n")
    try:
        with pytest.raises(ValueError) as info:
            import_modules(["kbc_broken"])
        msg = str(info.value)
        assert "\n" not in msg
        assert "cannot import module 'kbc_broken'" in msg and "ZeroDivisionError" in msg
        assert "kbc_broken.py:3" in msg
        with pytest.raises(ValueError, match=r"SyntaxError.*kbc_syntax.py:1"):
            import_modules(["kbc_syntax"])
        with pytest.raises(ValueError, match="env_id 'kbc_nothere:X-v0': cannot import"):
            gym_make("kbc_nothere:X-v0")
        with pytest.raises(ValueError, match=r"--import MODULE"):
            gym_make("NotRegistered-v0")
        with pytest.raises(ValueError, match="dotted module name"):
            import_modules(["a-b"])
    finally:
        sys.modules.pop("kbc_broken", None)
        sys.modules.pop("kbc_syntax", None)


def test_expert_files_have_no_colon_in_their_name(tmp_path: Path) -> None:
    assert expert_file_stem("mymod:PointMass1D-v0") == "mymod_PointMass1D-v0"
    assert expert_file_stem("ALE/Pong-v5") == "ALE_Pong-v5"
    weights, manifest = expert_paths("mymod:PointMass1D-v0", tmp_path)
    assert weights.name == "dqn_mymod_PointMass1D-v0.pt" and ":" not in manifest.name
    assert expert_paths("CartPole-v0")[0].name == "dqn_CartPole-v1.pt"  # the shipped names


def test_zoo_entries_are_taken_as_the_zoo_writes_them() -> None:
    zoo = {  # hyperparams/dqn.yml's CartPole-v1 entry, as YAML loads it
        "n_timesteps": 5e4,
        "policy": "MlpPolicy",
        "learning_rate": 2.3e-3,
        "batch_size": 64,
        "policy_kwargs": "dict(net_arch=[256, 256])",
        "n_envs": 1,
    }
    hp = dqn_hyperparams(zoo)
    assert hp == {
        "n_timesteps": 50_000,
        "learning_rate": 2.3e-3,
        "batch_size": 64,
        "net_arch": [256, 256],
    }
    assert dqn_hyperparams({"policy_kwargs": {"net_arch": [8]}})["net_arch"] == [8]
    assert dqn_hyperparams(ex.zoo_hyperparams("CartPole-v1")) == ex.zoo_hyperparams("CartPole-v1")
    for bad, match in [
        ({"policy": "CnnPolicy"}, "MlpPolicy"),
        ({"policy_kwargs": "dict(activation_fn=nn.Tanh)"}, "literal values"),
        ({"policy_kwargs": {"net_arch": [8], "dueling": True}}, "only net_arch"),
        ({"net_arch": [8], "policy_kwargs": {"net_arch": [16]}}, "differ"),
        ({"learning_rate": "lin_1e-3"}, "schedules"),
        ({"normalize": True}, "not supported"),
        ({"n_envs": 8}, "1 environment"),
        ({"n_timesteps": 1.5}, "whole number"),
    ]:
        with pytest.raises(ValueError, match=match):
            dqn_hyperparams(bad)


def test_zoo_entry_trains_without_duplicate_keyword_errors() -> None:
    q, _ = ex.train_dqn(
        "CartPole-v1",
        seed=0,
        hyperparams={
            "n_timesteps": 64.0,
            "policy": "MlpPolicy",
            "policy_kwargs": "dict(net_arch=[8])",
            "learning_starts": 0,
        },
    )
    assert q.config == {"obs_dim": 4, "n_actions": 2, "hidden": [8]}
    with pytest.raises(ValueError, match="DQN rejects"):
        ex.train_dqn("CartPole-v1", seed=0, hyperparams={"n_timesteps": 8, "no_such_arg": 1})


def test_threshold_for_an_env_without_one(
    pointmass: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env_id = f"{pointmass}:PointMass1D-v0"
    assert make_env(env_id).spec.reward_threshold is None

    def fake_train(env_id: str, seed: int, **kw: object) -> tuple[ex.QNetwork, float]:
        q = ex.QNetwork(2, 3, hidden=(4,))
        q.seed_marker = seed  # type: ignore[attr-defined]
        return q, 0.01

    scores = {0: -30.0, 1: -9.0, 2: -5.0}

    def evaluate(q: ex.QNetwork) -> dict[str, float]:
        m = scores[q.seed_marker]  # type: ignore[attr-defined]
        return {"mean_return": m, "std_return": 0.0, "min_return": m, "max_return": m}

    monkeypatch.setattr(expert_train, "train_dqn", fake_train)
    hp = {"n_timesteps": 10, "policy": "MlpPolicy", "policy_kwargs": "dict(net_arch=[4])"}
    lines: list[str] = []
    res = train_until_solved(
        env_id, seeds=(0, 1), out_dir=tmp_path, hyperparams=hp, evaluate=evaluate, log=lines.append
    )
    assert not res.solved and any("has none: pass a threshold" in s for s in lines)
    res = train_until_solved(
        env_id,
        seeds=(0, 1, 2),
        out_dir=tmp_path,
        hyperparams=hp,
        evaluate=evaluate,
        threshold=-10.0,
        log=lines.append,
    )
    assert res.solved and res.best_seed == 1
    assert res.weights_path == tmp_path / f"dqn_{pointmass}_PointMass1D-v0.pt"
    manifest = json.loads(res.manifest_path.read_text())
    assert manifest["reward_threshold"] == -10.0 and manifest["threshold_source"] == "argument"
    assert manifest["hyperparams"]["net_arch"] == [4] and "policy" not in manifest["hyperparams"]


# --------------------------------------------------------------------------- end to end, CLI
@pytest.mark.slow
def test_custom_env_and_scripted_expert_to_a_dkf_evaluated_under_shift(
    pointmass: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """docs/custom_env.md's commands: collect with a scripted expert from an environment of a
    module of one's own (velocity masked), train a DKF, evaluate it online under a heavier mass,
    and sweep mass and noise for the DKF and an FF."""
    from kalmanbc.cli import main

    env = f"{pointmass}:PointMass1D-v0"
    assert main(["collect", "--env", env, "--expert", f"{pointmass}:heuristic", "--mask", "1",
                 "--episodes", "24", "--out", "train.npz", "--test-out", "test.npz",
                 "--test-episodes", "8", "--n-envs", "8", "--quiet"]) == 0  # fmt: skip
    meta = load_dataset(tmp_path / "train.npz").metadata
    assert meta["env_id"] == env and meta["expert"]["name"] == f"{pointmass}:heuristic"
    assert meta["wrappers"] == [{"kind": "mask", "indices": [1]}] and meta["dt"] == 0.1
    # the DKF on whole episodes (deployed streaming), the FF on windows
    for policy, hidden, unit in (("dkf", "2", "episode"), ("ff", "8", "window")):
        assert main(["train", "train.npz", "--policy", policy, "--seq-len", "4", "--hidden",
                     hidden, "--epochs", "1", "--batch-size", "64", "--unit", unit, "--out",
                     policy, "--quiet"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["evaluate", "dkf", "--test", "test.npz", "--episodes", "6", "--n-envs", "6",
                 "--physics", "mass=2.0", "--json", "--quiet"]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    on = report["online"]
    assert on["wrappers"] == [
        {"kind": "physics", "params": {"mass": 2.0}},
        {"kind": "mask", "indices": [1]},
    ]
    assert on["shifted"] and on["trained_on"] == {"env_id": env, "wrappers": meta["wrappers"]}
    assert on["n_episodes"] == 6 and report["offline"]["n"] == 8 * 40
    assert main(["shift", "DKF=dkf", "FF=ff", "--vary", "mass=0.5,1,2", "--vary", "noise=0,0.2",
                 "--episodes", "4", "--n-envs", "4", "--out", "shift", "--quiet"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "## mass (physics; training value 1)" in out and "| 1 (training) |" in out
    shift = json.loads((tmp_path / "shift" / "shift.json").read_text())
    mass = shift["axes"][0]
    assert [r["value"] for r in mass["results"]["DKF"]] == [0.5, 1.0, 2.0]
    assert mass["results"]["FF"][2]["wrappers"][0] == {"kind": "physics", "params": {"mass": 2.0}}
    noise = shift["axes"][1]
    assert noise["nominal"] == 0.0 and noise["results"]["DKF"][1]["wrappers"] == [
        {"kind": "noise", "std": 0.2},
        {"kind": "mask", "indices": [1]},
    ]
    # by default each policy is deployed as trained, as evaluate deploys it
    assert shift["mode"] is None
    assert {k: p["mode"] for k, p in shift["policies"].items()} == {"DKF": "stream", "FF": "window"}
    assert "each policy deployed as trained: DKF stream, FF window" in out
    # common random numbers: at the training value the sweep replays evaluate's episodes, with
    # both commands' defaults (one seed, the policy deployed as trained)
    assert main(["evaluate", "dkf", "--online-only", "--episodes", "4", "--n-envs", "4",
                 "--json", "--quiet"]) == 0  # fmt: skip
    nominal = json.loads(capsys.readouterr().out)["online"]
    assert nominal["shifted"] is False and nominal["runner"]["mode"] == "stream"
    assert nominal["seed"] == shift["seed"] == ONLINE_SEED
    assert mass["results"]["DKF"][1]["mean_return"] == pytest.approx(nominal["mean_return"])
    assert (tmp_path / "shift" / "shift.png").stat().st_size > 10_000
    # a constant the simulator lacks is an error before any work
    assert main(["evaluate", "dkf", "--test", "test.npz", "--physics", "nosuch=1"]) == 2
    assert main(["shift", "dkf", "--vary", "nosuch=1,2", "--out", "s2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("'nosuch' is not a numeric attribute of PointMass1D") == 2
    assert not (tmp_path / "s2").exists()
    assert (tmp_path / "shift" / "shift.md").read_text().count("|") > 20


def test_cli_import_flag_and_expert_train_options(
    pointmass: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from kalmanbc.cli import main

    # --import registers the plain id; the dataset records it as module:Id
    assert main(["--threads", "1", "collect", "--import", pointmass, "--env", "PointMass1D-v0",
                 "--expert", f"{pointmass}:Heuristic", "--episodes", "2", "--out", "a.npz",
                 "--quiet"]) == 0  # fmt: skip
    assert load_dataset(tmp_path / "a.npz").metadata["env_id"] == f"{pointmass}:PointMass1D-v0"
    capsys.readouterr()
    assert (
        main(["collect", "--import", "kbc_missing_module", "--env", "X-v0", "--out", "b.npz"]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot import module 'kbc_missing_module'" in err
    assert main(["expert", "eval", "--env", f"{pointmass}:PointMass1D-v0", "--expert",
                 f"{pointmass}:heuristic", "--episodes", "4", "--json"]) == 0  # fmt: skip
    ev = json.loads(capsys.readouterr().out)
    assert ev["episodes"] == 4 and ev["mean_return"] > -40.0
    # expert train: a zoo entry from a file as the zoo writes it, a threshold for an env lacking one
    (tmp_path / "zoo.json").write_text(json.dumps({"PointMass1D-v0": {
        "n_timesteps": 2e2, "policy": "MlpPolicy", "policy_kwargs": "dict(net_arch=[8])",
        "learning_starts": 0}}))  # fmt: skip
    args = ["expert", "train", "--import", pointmass, "--env", "PointMass1D-v0", "--seeds", "0",
            "--hyperparams", "zoo.json", "--eval-episodes", "2", "--out", "experts",
            "--json"]  # fmt: skip
    assert main([*args, "--threshold=-1e9"]) == 0  # a negative value needs the = form
    res = json.loads(capsys.readouterr().out)
    assert res["solved"] and Path(res["weights"]).name == f"dqn_{pointmass}_PointMass1D-v0.pt"
    # the same expert serves the module:Id spelling of the environment
    assert main(["collect", "--env", f"{pointmass}:PointMass1D-v0", "--expert", "experts",
                 "--episodes", "2", "--out", "c.npz", "--quiet", "--json"]) == 0  # fmt: skip
    assert load_dataset(tmp_path / "c.npz").metadata["expert"]["kind"] == "dqn"
    manifest = json.loads(Path(res["manifest"]).read_text())
    assert manifest["hyperparams"] == {"n_timesteps": 200, "net_arch": [8], "learning_starts": 0}
    assert manifest["reward_threshold"] == -1e9
    assert main(args) == 1  # no threshold anywhere: not solved


def test_progress_lines_when_stderr_is_not_a_terminal(
    pointmass: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from kalmanbc.cli import main

    monkeypatch.setenv("KALMANBC_PROGRESS_INTERVAL", "0.01")
    env = f"{pointmass}:PointMass1D-v0"
    assert main(["collect", "--env", env, "--expert", f"{pointmass}:heuristic", "--episodes",
                 "16", "--n-envs", "2", "--out", "d.npz"]) == 0  # fmt: skip
    assert main(["train", "d.npz", "--policy", "ff", "--hidden", "4", "--seq-len", "2",
                 "--epochs", "2", "--batch-size", "8", "--out", "run"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    lines = [s for s in err.splitlines() if s.startswith("kalmanbc: ")]
    assert "kalmanbc: train run: 0/2 epochs, elapsed 0:00:00, ETA ?" in lines
    assert any(
        s.startswith("kalmanbc: train run: 2/2 epochs") and s.endswith(", done") for s in lines
    )
    assert any(" | epoch " in s and " batches, elapsed " in s for s in lines)  # nested bars
    assert "\r" not in err and "\x1b" not in err  # no terminal control in a log file
    assert main(["train", "d.npz", "--policy", "ff", "--hidden", "4", "--seq-len", "2",
                 "--epochs", "1", "--out", "run2", "--quiet"]) == 0  # fmt: skip
    assert "kalmanbc: " not in capsys.readouterr().err
