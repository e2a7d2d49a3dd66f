"""What the thesis's Table 4.4 ECE values imply (docs/metrics.md prints this script's output).

1. For each row: with accuracy A and ECE E over K classes, the mean top-1 confidence C̄ must lie in
   [A - E, min(A + E, 2 - A - E)] (see kalmanbc.calibration.metrics), so the test NLL is at least
   -log(min(1, 2 - A - E)).
2. A simulation: a perfectly calibrated classifier, evaluated correctly and with the softmax
   applied twice (probabilities passed where logits are expected). The second caps the top-1
   confidence at e / (e + K - 1): 0.731 for K = 2, 0.576 for K = 3.

Run: python docs/thesis_ece_check.py   (about 2 s)
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import softmax

from kalmanbc.calibration.metrics import accuracy, expected_calibration_error

# Table 4.4 of the thesis: (environment, model, K, accuracy, ECE).
TABLE_4_4 = [
    ("CartPole", "FF", 2, 0.9516, 0.2640),
    ("CartPole", "LSTM", 2, 0.9392, 0.3521),
    ("CartPole", "DKF", 2, 0.9155, 0.2502),
    ("AcroBot", "FF", 3, 0.9441, 0.3970),
    ("AcroBot", "LSTM", 3, 0.7034, 0.1959),
    ("AcroBot", "DKF", 3, 0.8585, 0.3533),
]


def main() -> None:
    print("env       model  K  acc     ECE     1-A     C̄ range          NLL >=  A - e/(e+K-1)")
    for env, model, k, a, e in TABLE_4_4:
        lo, hi = a - e, min(a + e, 2 - a - e, 1.0)
        cap = math.e / (math.e + k - 1)
        print(
            f"{env:9s} {model:5s} {k}  {a:.4f}  {e:.4f}  {1 - a:.4f}  [{lo:.3f}, {hi:.3f}]"
            f"   {-math.log(hi):.3f}   {a - cap:+.3f}"
        )
    print()
    rng = np.random.default_rng(0)
    for k, scale in [(2, 4.0), (2, 6.0), (3, 4.0), (3, 6.0)]:
        z = rng.normal(size=(200_000, k)) * scale
        p = softmax(z, axis=1)
        # Labels drawn from the model's own probabilities: calibrated by construction.
        y = np.minimum((rng.random(len(z))[:, None] > np.cumsum(p, axis=1)).sum(axis=1), k - 1)
        print(
            f"calibrated, K={k}, logit scale {scale}: accuracy {accuracy(z, y):.4f}, "
            f"ECE {expected_calibration_error(z, y):.4f}; "
            f"softmax applied twice: ECE {expected_calibration_error(p, y):.4f}"
        )


if __name__ == "__main__":
    main()
