"""Fitting and hyperparameter search (layer 5).

* :mod:`~kalmanbc.training.fit`: :func:`fit`, the behavioural-cloning loop with a resumable run
  directory; :class:`TrainConfig`; :func:`predict` (logits of a policy over windows).
  Its batches and window contract are :mod:`~kalmanbc.training.batches` (:func:`predict` is
  defined there), its loss and validation figures :mod:`~kalmanbc.training.losses`.
* :mod:`~kalmanbc.training.run`: :func:`train_bc` (dataset file -> split by episode -> policy
  -> windows -> fit) and :func:`resume_bc` (continue a run from its directory alone).
* :mod:`~kalmanbc.training.tune`: grid search over learning rate × hidden size × sequence length
  in parallel processes (or on Ray Tune), resumable.
* :mod:`~kalmanbc.training.sysid`: system identification, a linear-Gaussian state-space model
  (F, H, B, Q, R, x0, P0) fitted to a dataset by maximising the torch filter's log-likelihood.
"""

from kalmanbc.training.fit import FitResult, TrainConfig, fit, load_checkpoint, predict
from kalmanbc.training.run import resume_bc, train_bc
from kalmanbc.training.sysid import LinearGaussianModel, SysIdResult, fit_dataset, fit_lgssm
from kalmanbc.training.tune import tune

__all__ = [
    "FitResult",
    "LinearGaussianModel",
    "SysIdResult",
    "TrainConfig",
    "fit",
    "fit_dataset",
    "fit_lgssm",
    "load_checkpoint",
    "predict",
    "resume_bc",
    "train_bc",
    "tune",
]
