"""Neural-ODE models of the Kalman filter's noise covariances (above :mod:`kalmanbc.core`).

- :mod:`kalmanbc.dynamics.cholesky`: covariances from unconstrained Cholesky parameters, SPD by
  construction.
- :mod:`kalmanbc.dynamics.covariance_ode`: :class:`CovarianceODE`, Q(t) and R(t) from
  ``torchdiffeq.odeint`` (autonomous or innovation-driven), configured by :class:`ODEConfig`.
"""

from kalmanbc.dynamics.cholesky import (
    cholesky_factor,
    covariance,
    isotropic_params,
    num_params,
    params_from_covariance,
)
from kalmanbc.dynamics.covariance_ode import (
    MODES,
    CovarianceODE,
    ODEConfig,
    normalised_innovation,
)

__all__ = [
    "MODES",
    "CovarianceODE",
    "ODEConfig",
    "cholesky_factor",
    "covariance",
    "isotropic_params",
    "normalised_innovation",
    "num_params",
    "params_from_covariance",
]
