"""The shared layer under every other package of kalmanbc; it imports none of them.

* :mod:`~kalmanbc.core.checks`: argument validators, one message style
  (``"name: expected ..., got value"``), and the array validators of the metrics
  (:func:`~kalmanbc.core.checks.to_numpy`, :func:`~kalmanbc.core.checks.check_logits_labels`).
* :mod:`~kalmanbc.core.windows`: the window rule (:func:`window_mask`: which positions of a window
  are real) and :func:`shift_real_steps_first`, used by training windows and deployment alike.
* :mod:`~kalmanbc.core.rollout`: the vectorised-rollout protocol (:class:`VecPolicy`), the
  per-episode seeds, the one rollout loop over a vector environment and the one set of episode
  statistics (sample standard deviation, ddof = 1).
* :mod:`~kalmanbc.core.registry`: the policy names and their per-policy argument names.
* :mod:`~kalmanbc.core.workers`: the initializer of worker processes.
* :mod:`~kalmanbc.core.parallel`: independent tasks on a process pool or a Ray cluster, each
  outcome as it ends (:func:`run_tasks`).
* :mod:`~kalmanbc.core.progress`: a tqdm bar on a terminal, periodic plain lines elsewhere.

Import the submodules directly (``from kalmanbc.core.windows import window_mask``); this package
file imports nothing, so using one rule never loads the others.
"""

__all__: list[str] = []
