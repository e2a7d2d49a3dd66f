"""The policy interface for FF, LSTM and DKF: registry, windows, streaming, files, training."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

import kalmanbc
from kalmanbc.policies import (
    DeployedPolicy,
    DKFPolicy,
    FFPolicy,
    LSTMPolicy,
    Policy,
    load_policy,
    make_policy,
)

OBS_DIM, N_ACTIONS = 4, 2

# Every configuration the streaming/window equivalence is checked for.
CONFIGS = [
    ("ff", {}),
    ("ff", {"frame_stack": 3}),
    ("lstm", {"hidden": 8}),
    ("lstm", {"hidden": 8, "num_layers": 2}),
    ("dkf", {"dt": 0.02, "latent_dim": 5}),
    (
        "dkf",
        {
            "dt": 0.02,
            "latent_dim": 5,
            "zero_init": False,
            "diagonal": True,
            "head_inputs": ["mean", "logvar"],
        },
    ),
    (
        "dkf",
        {
            "dt": 0.2,
            "latent_dim": 5,
            "mode": "innovation",
            "zero_init": False,
            "time_input": True,
            "head_inputs": ["prediction"],
        },
    ),
    ("dkf", {"dt": 0.2, "latent_dim": 5, "control": True, "zero_init": False}),
]
IDS = [f"{n}-{i}" for i, (n, _) in enumerate(CONFIGS)]


def _build(name: str, hp: dict, dtype: torch.dtype = torch.float64) -> Policy:
    policy = make_policy(name, OBS_DIM, N_ACTIONS, seed=3, **hp).to(dtype)
    if isinstance(policy, DKFPolicy) and policy.B is not None:
        with torch.no_grad():  # B is zero-initialised; make the control input matter here
            policy.B.normal_(0.0, 0.5)
    return policy


def _episode(T: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """One episode: obs (T, d) float64 and the actions taken before each step (T,) (-1 first)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(T, OBS_DIM, generator=g, dtype=torch.float64)
    prev = torch.randint(0, N_ACTIONS, (T,), generator=g)
    prev[0] = -1
    return obs, prev


def _left_padded(obs: torch.Tensor, prev: torch.Tensor, k: int, L: int):
    """The training window of length L ending at step k-1 (0-based) of the episode."""
    start = max(0, k - L)
    real = k - start
    w = torch.zeros(1, L, OBS_DIM, dtype=obs.dtype)
    w[0, L - real :] = obs[start:k]
    m = torch.zeros(1, L, dtype=torch.bool)
    m[0, L - real :] = True
    p = torch.full((1, L), -1, dtype=torch.long)
    p[0, L - real :] = prev[start:k]
    return w, m, p


# ------------------------------------------------------------------ registry
def test_registry_builds_each_kind_and_rejects_unknowns() -> None:
    assert isinstance(make_policy("ff", 4, 2), FFPolicy)
    assert isinstance(make_policy("lstm", 4, 2), LSTMPolicy)
    assert isinstance(make_policy("dkf", 4, 2, dt=0.02), DKFPolicy)
    with pytest.raises(ValueError, match=r"policy name: expected one of \('ff', 'lstm', 'dkf'\)"):
        make_policy("gru", 4, 2)
    with pytest.raises(ValueError, match=r"does not take \['hiden'\]"):
        make_policy("lstm", 4, 2, hiden=3)
    with pytest.raises(ValueError, match="dt: expected the environment's time step"):
        make_policy("dkf", 4, 2)
    with pytest.raises(ValueError, match="n_actions: expected at least 2"):
        make_policy("ff", 4, 1)


@pytest.mark.parametrize("name, hp", CONFIGS, ids=IDS)
def test_config_rebuilds_the_same_policy(name: str, hp: dict) -> None:
    a = make_policy(name, OBS_DIM, N_ACTIONS, seed=5, **hp)
    b = type(a)(**a.config)
    assert a.config == b.config and a.config["seed"] == 5
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)


def test_seed_controls_initialisation_and_leaves_the_global_rng_alone() -> None:
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a = make_policy("lstm", 4, 2, seed=1)
    assert torch.equal(torch.random.get_rng_state(), before)
    b = make_policy("lstm", 4, 2, seed=2)
    assert not torch.equal(a.head.weight, b.head.weight)


# ------------------------------------------------------------------ windows and streaming
@pytest.mark.parametrize("name, hp", CONFIGS, ids=IDS)
def test_streaming_the_first_L_steps_equals_the_windowed_forward(name: str, hp: dict) -> None:
    policy = _build(name, hp)
    L = 6
    obs, prev = _episode(L, seed=1)
    with torch.no_grad():
        policy.reset(1)
        for k in range(1, L + 1):
            streamed = policy.step(obs[k - 1 : k], prev[k - 1 : k])
            w, m, p = _left_padded(obs, prev, k, L)
            windowed = policy(w, m, p)
            torch.testing.assert_close(streamed, windowed, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name, hp", CONFIGS, ids=IDS)
def test_padded_values_are_ignored(name: str, hp: dict) -> None:
    policy = _build(name, hp)
    g = torch.Generator().manual_seed(2)
    obs = torch.randn(5, 7, OBS_DIM, generator=g, dtype=torch.float64)
    pads = torch.tensor([0, 1, 3, 6, 2])
    mask = torch.arange(7)[None] >= pads[:, None]
    prev = torch.where(mask, torch.randint(0, 2, (5, 7), generator=g), -1)
    noisy = torch.where(mask[..., None], obs, 100 * torch.randn_like(obs))
    noisy_prev = torch.where(mask, prev, torch.randint(0, 2, (5, 7), generator=g))
    with torch.no_grad():
        torch.testing.assert_close(
            policy(obs, mask, prev), policy(noisy, mask, noisy_prev), rtol=0, atol=1e-12
        )
        # And a window's row does not depend on the other rows of the batch.
        torch.testing.assert_close(
            policy(obs, mask, prev)[3:4], policy(obs[3:4], mask[3:4], prev[3:4]), rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("name, hp", CONFIGS, ids=IDS)
def test_reset_where_restarts_only_the_chosen_episodes(name: str, hp: dict) -> None:
    policy = _build(name, hp)
    a, pa = _episode(5, seed=3)
    b, pb = _episode(5, seed=4)
    with torch.no_grad():
        policy.reset(2)
        for k in range(3):  # both run episode a for 3 steps
            policy.step(torch.stack([a[k], a[k]]), torch.stack([pa[k], pa[k]]))
        policy.reset_where(torch.tensor([False, True]))
        for k in range(2):  # env 0 continues a, env 1 starts b
            out = policy.step(torch.stack([a[3 + k], b[k]]), torch.stack([pa[3 + k], pb[k]]))
        policy.reset(1)
        for k in range(5):
            ref_a = policy.step(a[k : k + 1], pa[k : k + 1])
        policy.reset(1)
        for k in range(2):
            ref_b = policy.step(b[k : k + 1], pb[k : k + 1])
    torch.testing.assert_close(out[0:1], ref_a, rtol=0, atol=1e-12)
    torch.testing.assert_close(out[1:2], ref_b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name, hp", CONFIGS, ids=IDS)
def test_runner_window_and_stream_modes(name: str, hp: dict) -> None:
    policy = _build(name, hp)
    L = 4
    obs, prev = _episode(9, seed=5)
    win, stream = DeployedPolicy(policy, "window", window=L), DeployedPolicy(policy, "stream")
    assert win.describe() == {"policy": name, "mode": "window", "window": L}
    assert stream.describe()["mode"] == "stream"
    win.reset(1)
    stream.reset(1)
    for k in range(1, 10):
        lw = win.logits(obs[k - 1 : k], prev[k - 1 : k])
        ls = stream.logits(obs[k - 1 : k], prev[k - 1 : k])
        w, m, p = _left_padded(obs, prev, k, L)
        with torch.no_grad():
            # The sliding window is exactly the training input, at every step.
            torch.testing.assert_close(lw, policy(w, m, p), rtol=0, atol=1e-12)
        if k <= L or (name == "ff" and policy.context_length <= L):
            torch.testing.assert_close(ls, lw, rtol=0, atol=1e-12)


def test_runner_act_tracks_the_previous_action() -> None:
    policy = _build("dkf", {"dt": 0.2, "latent_dim": 3, "control": True, "zero_init": False})
    runner = DeployedPolicy(policy, "window", window=3)
    runner.reset(2)
    obs, _ = _episode(4, seed=6)
    chosen = []
    for k in range(4):
        chosen.append(runner.act(obs[k].expand(2, -1)))
    assert all(a.shape == (2,) and a.dtype == torch.int64 for a in chosen)
    # The window holds the actions chosen before each of its steps.
    assert runner._prev[0].tolist() == [int(chosen[0][0]), int(chosen[1][0]), int(chosen[2][0])]


# ------------------------------------------------------------------ bad input
def test_bad_windows_are_value_errors_naming_the_argument() -> None:
    policy = make_policy("dkf", OBS_DIM, N_ACTIONS, dt=0.02, control=True)
    obs = torch.zeros(2, 3, OBS_DIM)
    mask = torch.ones(2, 3, dtype=torch.bool)
    prev = torch.full((2, 3), -1)
    with pytest.raises(ValueError, match=r"obs: expected a tensor shaped \(B, L, 4\), got \(2, 3"):
        policy(torch.zeros(2, 3, 5), mask, prev)
    with pytest.raises(ValueError, match=r"mask: expected a bool tensor shaped \(2, 3\)"):
        policy(obs, mask.float(), prev)
    bad = mask.clone()
    bad[0, -1] = False
    with pytest.raises(ValueError, match="last step of every window to be real"):
        policy(obs, bad, prev)
    bad = mask.clone()
    bad[0, 1] = False
    with pytest.raises(ValueError, match="padding at the front only"):
        policy(obs, bad, prev)
    with pytest.raises(ValueError, match="prev_action: this policy uses the previous action"):
        policy(obs, mask)
    with pytest.raises(ValueError, match=r"prev_action: expected values in \[-1, 1\]"):
        policy(obs, mask, torch.full((2, 3), 2))
    nan = obs.clone()
    nan[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="obs: expected finite values"):
        policy(nan, mask, prev)
    with pytest.raises(ValueError, match=r"step: call reset\(batch_size\)"):
        policy.step(torch.zeros(2, OBS_DIM), torch.full((2,), -1))
    policy.reset(2)
    with pytest.raises(ValueError, match=r"obs: expected a tensor shaped \(2, 4\)"):
        policy.step(torch.zeros(3, OBS_DIM), torch.full((3,), -1))
    with pytest.raises(ValueError, match=r"done: expected a bool tensor shaped \(2,\)"):
        policy.reset_where(torch.ones(2))


# ------------------------------------------------------------------ files
@pytest.mark.parametrize("name, hp", CONFIGS, ids=IDS)
def test_save_load_round_trip(name: str, hp: dict, tmp_path: Path) -> None:
    policy = _build(name, hp, dtype=torch.float32)
    path = tmp_path / "sub" / f"{name}.pt"
    policy.save(path, metadata={"env_id": "CartPole-v1", "epochs": 3})
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    blob = torch.load(path, weights_only=True)
    assert blob["kind"] == name and blob["kalmanbc_version"] == kalmanbc.__version__
    assert blob["config"] == policy.config
    for loaded in (type(policy).load(path), load_policy(path), Policy.load(path)):
        assert type(loaded) is type(policy) and loaded.config == policy.config
        assert loaded.metadata["env_id"] == "CartPole-v1"
        obs, prev = _episode(5, seed=7)
        w, m, p = _left_padded(obs.float(), prev, 5, 5)
        with torch.no_grad():
            torch.testing.assert_close(loaded(w, m, p), policy(w, m, p), rtol=0, atol=0)


def test_loading_another_kind_or_a_damaged_file_is_a_value_error(tmp_path: Path) -> None:
    path = tmp_path / "lstm.pt"
    make_policy("lstm", 4, 2).save(path)
    with pytest.raises(ValueError, match="expected a policy file of kind 'dkf', got kind 'lstm'"):
        DKFPolicy.load(path)
    data = path.read_bytes()
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable kalmanbc policy file"):
        load_policy(damaged)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="not a kalmanbc policy file"):
        load_policy(other)
    tampered = tmp_path / "tampered.pt"
    blob = torch.load(path, weights_only=True)
    blob["config"]["hidden"] = 5
    torch.save(blob, tampered)  # the stored digest no longer matches
    with pytest.raises(ValueError, match=r"tampered\.pt: damaged kalmanbc policy file .*sha256"):
        load_policy(tampered)
    del blob["payload_sha256"]  # a file without a digest: the checks of its content remain
    torch.save(blob, tampered)
    with pytest.raises(ValueError, match="stored weights do not fit"):
        load_policy(tampered)
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.pt")


def test_a_failed_save_leaves_the_old_file(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "p.pt"
    make_policy("ff", 4, 2, seed=1).save(path)
    before = path.read_bytes()

    def broken_save(obj, f):  # dies half-way through writing
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        make_policy("ff", 4, 2, seed=2).save(path)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["p.pt"]


# ------------------------------------------------------------------ training
def _toy_windows(n_episodes: int, T: int, L: int, seed: int):
    """Windows from a noisy rotating 2-D latent observed in 4-D; the expert's action is
    1 when the latent's first coordinate is positive. Learnable from the current observation
    (so every policy can learn it), harder than chance for all."""
    g = torch.Generator().manual_seed(seed)
    angle = 0.3
    rot = torch.tensor(
        [
            [torch.cos(torch.tensor(angle)), -torch.sin(torch.tensor(angle))],
            [torch.sin(torch.tensor(angle)), torch.cos(torch.tensor(angle))],
        ]
    )
    C = torch.randn(OBS_DIM, 2, generator=torch.Generator().manual_seed(1234))  # fixed sensor
    obs_w, mask_w, act_w = [], [], []
    for _ in range(n_episodes):
        x = torch.randn(2, generator=g)
        xs = []
        for _ in range(T):
            x = rot @ x + 0.05 * torch.randn(2, generator=g)
            xs.append(x)
        lat = torch.stack(xs)
        obs = lat @ C.T + 0.05 * torch.randn(T, OBS_DIM, generator=g)
        act = (lat[:, 0] > 0).long()
        for k in range(1, T + 1):
            start = max(0, k - L)
            real = k - start
            w = torch.zeros(L, OBS_DIM)
            w[L - real :] = obs[start:k]
            m = torch.zeros(L, dtype=torch.bool)
            m[L - real :] = True
            obs_w.append(w)
            mask_w.append(m)
            act_w.append(act[k - 1])
    return torch.stack(obs_w), torch.stack(mask_w), torch.stack(act_w)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, hp, lr",
    [
        ("ff", {}, 1e-2),
        ("lstm", {"hidden": 16}, 1e-2),
        ("dkf", {"dt": 0.02, "latent_dim": 4}, 3e-2),
    ],
)
def test_each_policy_learns_a_toy_task(name: str, hp: dict, lr: float) -> None:
    L = 6
    obs, mask, act = _toy_windows(40, 30, L, seed=0)
    vobs, vmask, vact = _toy_windows(10, 30, L, seed=1)
    policy = make_policy(name, OBS_DIM, N_ACTIONS, seed=0, **hp)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        chance = float((policy(vobs, vmask).argmax(-1) == vact).float().mean())
    for _ in range(300):
        idx = torch.randint(0, len(act), (64,), generator=g)
        loss = torch.nn.functional.cross_entropy(policy(obs[idx], mask[idx]), act[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        acc = float((policy(vobs, vmask).argmax(-1) == vact).float().mean())
    assert acc > 0.9, (name, chance, acc)


def test_the_former_deployment_names_are_aliases_for_one_release() -> None:
    from kalmanbc import policies
    from kalmanbc.policies import deployment, dkf

    assert policies.PolicyRunner is deployment.DeployedPolicy is policies.DeployedPolicy
    assert policies.RunnerPolicy is deployment.VecDeployedPolicy is policies.VecDeployedPolicy
    assert policies.DKFWindow is dkf.FilteredWindow is policies.FilteredWindow


def test_the_registry_checks_each_class_against_its_entry() -> None:
    from kalmanbc.core.registry import REGISTERED, PolicyName
    from kalmanbc.policies import POLICIES, registry

    assert tuple(POLICIES) == tuple(p.name for p in REGISTERED)
    wrong_arg = PolicyName("ff", "FF", "kalmanbc.policies.ff:FFPolicy", "latent_dim", "frame_stack")
    with pytest.raises(ImportError, match=r"lacks the arguments \['latent_dim'\]"):
        registry._registered_class(wrong_arg)
    wrong_kind = PolicyName("lstm", "LSTM", "kalmanbc.policies.ff:FFPolicy", "hidden", "window")
    with pytest.raises(ImportError, match="has kind 'ff'"):
        registry._registered_class(wrong_kind)
