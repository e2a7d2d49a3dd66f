"""Linear-Gaussian Kalman filtering, written twice: a numpy float64 reference and a torch twin.

``from kalmanbc.filters import reference, torchkf`` — both modules expose the same functions
(``predict``, ``update``, ``kalman_filter``, ``rts_smoother``) with the same shapes and semantics;
:mod:`kalmanbc.filters.reference` documents the equations.
"""

from kalmanbc.filters import reference, torchkf
from kalmanbc.filters.reference import KalmanFilter

__all__ = ["KalmanFilter", "reference", "torchkf"]
