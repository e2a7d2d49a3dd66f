"""Linear-Gaussian Kalman filtering, written twice: a numpy float64 reference and a torch twin.

``from kalmanbc.filters import reference, torchkf`` — both modules expose the same functions
(``predict``, ``update``, ``kalman_filter``, ``rts_smoother``) with the same shapes and semantics;
:mod:`kalmanbc.filters.reference` documents the equations. The non-linear filters (EKF, UKF,
CKF and their smoothers) are :mod:`kalmanbc.filters.nonlinear` (numpy) and
:mod:`kalmanbc.filters.torchkf.nonlinear` (torch).
"""

from kalmanbc.filters import nonlinear, reference, torchkf
from kalmanbc.filters.reference import KalmanFilter

__all__ = ["KalmanFilter", "nonlinear", "reference", "torchkf"]
