"""`kalmanbc monitor fit` and `kalmanbc monitor run` on small synthetic datasets."""

import json

import numpy as np

from kalmanbc import cli
from kalmanbc.data import synthetic_dataset
from kalmanbc.policies import make_policy
from kalmanbc.training.sysid import LinearGaussianModel


def _dataset(path, R_scale: float, seed: int) -> None:
    """Episodes of a known 2-d system as a dataset file (observations z, random actions)."""
    model = LinearGaussianModel(
        F=np.array([[0.9, 0.2], [-0.2, 0.8]]),
        H=np.eye(2),
        Q=0.05 * np.eye(2),
        R=0.1 * R_scale * np.eye(2),
        x0=np.zeros(2),
        P0=np.eye(2),
    )
    ds = synthetic_dataset([40] * 12, obs_dim=2, n_actions=2, seed=seed)
    _, zs = model.simulate(40, 12, seed=seed)
    ds.obs[:] = zs.reshape(-1, 2)
    ds.save(path)


def test_monitor_fit_then_run(tmp_path, capsys):
    nominal, shifted = tmp_path / "nominal.npz", tmp_path / "shifted.npz"
    _dataset(nominal, 1.0, seed=0)
    _dataset(shifted, 9.0, seed=1)  # a sensor three times noisier
    model = tmp_path / "model.json"
    args = ["monitor", "fit", str(nominal), "--out", str(model), "--state-dim", "2"]
    assert cli.main([*args, "--iterations", "2", "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert fit["channels"] == [0, 1] and model.is_file()
    dkf = make_policy("dkf", obs_dim=2, n_actions=2, dt=0.02, latent_dim=2, window=5, control=True)
    dkf.save(tmp_path / "dkf.pt")
    run = ["monitor", "run", str(shifted), "--model", str(model), "--dkf", str(tmp_path / "dkf.pt")]
    assert cli.main([*run, "--nominal", str(nominal), "--alpha", "0.1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rep = out["scores"]["model"]
    assert rep["calibrated"] and rep["episodes"] == 12 and len(rep["alarm_step"]) == 12
    assert rep["alarm_rate"] > 0.8  # the noisier sensor is flagged
    # the fitted model has the actions as input: its control-gain test is reported too
    assert set(out["scores"]) == {"model", "model-gain", "dkf"}
    gain = out["scores"]["model-gain"]
    assert gain["calibrated"] and len(gain["alarm_step"]) == 12 and gain["window"] == 10
    # Without nominal episodes: the chi-square threshold (1 on the normalised statistic).
    assert cli.main([*run[:5], "--window", "5"]) == 0
    text = capsys.readouterr().out
    assert "chi-square" in text and "episodes alarmed" in text
    assert "model-gain: threshold 1.000 (normal" in text


def test_monitor_run_needs_a_model(tmp_path, capsys):
    _dataset(tmp_path / "d.npz", 1.0, seed=0)
    assert cli.main(["monitor", "run", str(tmp_path / "d.npz")]) == 2
    assert "--model" in capsys.readouterr().err
