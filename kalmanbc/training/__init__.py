"""Fitting and hyperparameter search (layer 5).

* :mod:`~kalmanbc.training.fit`: :func:`fit`, the behavioural-cloning loop with a resumable run
  directory; :class:`TrainConfig`; :func:`predict` (logits of a policy over windows).
* :mod:`~kalmanbc.training.tune`: grid search over learning rate × hidden size × sequence length
  in parallel processes (or on Ray Tune), resumable.
"""

from kalmanbc.training.fit import FitResult, TrainConfig, fit, load_checkpoint, predict

__all__ = ["FitResult", "TrainConfig", "fit", "load_checkpoint", "predict"]
