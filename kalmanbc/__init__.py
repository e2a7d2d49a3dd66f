"""kalmanbc: offline reinforcement learning with Kalman filters.

Layers, imports pointing down only::

    filters     numpy reference and differentiable torch Kalman filter
    dynamics    Neural-ODE covariance models on top of the torch filter
    policies    FF, LSTM and DKF behavioural-cloning policies
    data        environments, wrappers, experts, collection, datasets
    training    fitting and hyperparameter search
    evaluation  metrics, online rollouts, reports
    cli         the ``kalmanbc`` command
"""

__version__ = "0.1.0"
