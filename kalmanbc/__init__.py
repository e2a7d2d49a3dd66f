"""kalmanbc: offline reinforcement learning with Kalman filters.

Layers, bottom first, imports pointing down only (``tests/test_layers.py`` checks it)::

    core        checks, the window rule, the rollout loop, the policy names
    calibration metrics, calibrators and their selection, selective prediction
    filters     numpy reference and differentiable torch Kalman filter
    dynamics    Cholesky-parameterised covariances and the Neural-ODE covariance model
    policies    FF, LSTM and DKF behavioural-cloning policies, deployment   } siblings: neither
    data        environments, wrappers, experts, collection, datasets        } imports the other
    training    fitting and hyperparameter search
    evaluation  offline and online evaluation, validation, the reproduction
    cli         the ``kalmanbc`` command
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
