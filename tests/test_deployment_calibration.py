"""A calibrator in deployment: DeployedPolicy's calibrated probabilities equal the offline ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.special import softmax

from kalmanbc.calibration import PositionCalibrator, UncertaintyCalibrator
from kalmanbc.data.dataset import synthetic_dataset
from kalmanbc.evaluation.confidence import decision_features
from kalmanbc.evaluation.decisions import policy_decisions
from kalmanbc.policies import DeployedPolicy, make_policy


def _setup():
    ds = synthetic_dataset([7, 7, 7], obs_dim=3, seed=0)
    ds.obs[:, 0] = ds.obs[:, 0] % 1000 / 7.0  # the step, scaled: a smooth observation
    policy = make_policy("dkf", 3, 2, dt=0.02, latent_dim=4, window=4, control=True, seed=2)
    with torch.no_grad():
        policy.head.weight.mul_(5.0)  # confident enough that the temperatures matter
    return ds, policy


def _calibrators() -> list:
    position = PositionCalibrator([0.5, 1.5, 2.0, 0.8, 1.2], [1] * 5, [False] * 5, 1.0, 1)
    uncertainty = UncertaintyCalibrator("logdet_P", "identity", -3.0, 2.0, -2.0, 2.0, 0.1, 0.7)
    return [position, uncertainty]


@pytest.mark.parametrize("mode", ["window", "stream"])
@pytest.mark.parametrize("which", [0, 1])
def test_runner_probabilities_are_the_offline_calibrated_ones(mode: str, which: int) -> None:
    ds, policy = _setup()
    cal = _calibrators()[which]
    d = policy_decisions(policy, ds, mode=mode)
    offline = softmax(cal(d.logits.astype(np.float64), decision_features(d)), axis=1)
    runner = DeployedPolicy(policy, mode=mode, calibrator=cal)
    runner.reset(3)
    obs = torch.as_tensor(ds.obs.reshape(3, 7, 3))
    act = torch.as_tensor(ds.action.reshape(3, 7))
    online = []
    for k in range(7):
        prev = torch.full((3,), -1) if k == 0 else act[:, k - 1]
        online.append(runner.probabilities(obs[:, k], prev))
        assert runner.features()["t"].tolist() == [k, k, k]
    online = torch.stack(online, 1).reshape(21, 2).double().numpy()
    np.testing.assert_allclose(online, offline, atol=2e-6)
    # the calibration is not the identity here: the test can fail
    assert np.abs(offline - softmax(d.logits.astype(np.float64), axis=1)).max() > 1e-3


def test_act_with_confidence_restart_and_errors() -> None:
    ds, policy = _setup()
    runner = DeployedPolicy(policy, mode="window", calibrator=_calibrators()[0])
    runner.reset(2)
    with pytest.raises(ValueError, match="features: no decision yet"):
        runner.features()
    obs = torch.as_tensor(ds.obs[:2])
    a, c = runner.act_with_confidence(obs)
    a2, c2 = runner.act_with_confidence(obs)
    for action, conf in ((a, c), (a2, c2)):  # two actions: the top probability is >= 1/2
        assert action.dtype == torch.long and ((conf >= 0.5) & (conf <= 1)).all()
    assert runner.features()["t"].tolist() == [1, 1]
    runner.reset_where(torch.tensor([True, False]))
    runner.act_with_confidence(obs)
    assert runner.features()["t"].tolist() == [0, 2]
    ff = make_policy("ff", 3, 2)
    with pytest.raises(ValueError, match=r"calibrator: needs the features \['logdet_P'\]"):
        DeployedPolicy(ff, calibrator=_calibrators()[1])
    with pytest.raises(ValueError, match="calibrator: expected a kalmanbc Calibrator"):
        DeployedPolicy(ff, calibrator="temperature")
