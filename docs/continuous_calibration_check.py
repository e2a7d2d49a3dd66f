"""The continuous calibrators on synthetic tanh-squashed Gaussian policies with known faults.

Each case draws a validation and a test split of 20 000 one-dimensional decisions in 100
episodes of 200 steps, with bounds [-2, 2] (Pendulum-v1's torque): the policy predicts
N(μ, σ²) before the squashing, the true action is squashed from N(μ + b σ, (c σ)²). Calibrated:
b = 0, c = 1; over-confident: c = 1.6; biased and under-confident: b = 0.5, c = 0.6; heavy
tails: the truth is μ + σ t₃ (Student's t, 3 degrees of freedom, variance 3). Each case selects a
calibrator on validation (three folds of whole episodes, one-standard-error rule) and reports the
test split's figures for each candidate, the chosen one starred.

Run: ``python docs/continuous_calibration_check.py`` (about 10 s on 2 cores).
"""

from __future__ import annotations

import numpy as np

from kalmanbc.calibration import continuous as cc

LOW, HIGH = np.array([-2.0]), np.array([2.0])
N, EPISODE = 20_000, 200


def _split(case: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    mu = rng.normal(0.0, 0.8, (N, 1))
    sigma = rng.uniform(0.1, 0.6, (N, 1))
    if case == "heavy tails":
        noise = rng.standard_t(3, (N, 1))
    else:
        b, c = {"calibrated": (0, 1), "over-confident": (0, 1.6), "biased": (0.5, 0.6)}[case]
        noise = b + c * rng.standard_normal((N, 1))
    return mu, sigma, cc.squash(mu + sigma * noise, LOW, HIGH)


def _row(case: str, name: str, calib: cc.ContinuousCalibrator, test: tuple) -> str:
    pit = calib.pit(*test, LOW, HIGH)
    cov = cc.interval_coverage(pit)[:, 0]
    pce = cc.pit_calibration_error(pit)[0]
    nll = calib.nll(*test, LOW, HIGH)[0]
    crps = calib.crps(*test, LOW, HIGH)[0]
    return (
        f"{case:<15} {name:<16} {cov[0]:.3f}  {cov[1]:.3f}  {cov[2]:.3f}  {pce:.4f}  {nll:+.4f}"
        f"  {crps:.4f}"
    )


def main() -> None:
    episodes = np.arange(N) // EPISODE
    print("case            calibrator       cov50  cov90  cov95  PIT err   NLL     CRPS")
    for i, case in enumerate(("calibrated", "over-confident", "biased", "heavy tails")):
        val, test = _split(case, 2 * i), _split(case, 2 * i + 1)
        sel = cc.select_continuous_calibrator(*val, LOW, HIGH, episodes=episodes)
        for j, (name, calib) in enumerate(sel.calibrators.items()):
            star = "*" if name == sel.best else " "
            label = star + name
            if isinstance(calib, cc.VarianceCalibrator):
                label += f" {calib.scale[0]:.3f}"
            print(_row(case if j == 0 else "", label, calib, test))


if __name__ == "__main__":
    main()
