"""The differentiable torch Kalman filter: the reference equations on tensors.

The equations, shapes and conventions are those of :mod:`kalmanbc.filters.reference` (read its
module docstring): each step predicts, then updates; (x0, P0) is the state before the first
observation; the update uses the Joseph form, symmetrised, and a Cholesky factor of S that is
solved against, never inverted; an observation whose entries are all NaN (or ``mask`` False) is
predicted but not updated, and one with some NaN entries updates with its observed entries (the
selection D = diag(o) of the reference's docstring).

Every output is differentiable with respect to every input (F, H, Q, R, B, us, x0, P0 and the
observations). The batch is never looped over in Python; time is. Tensors keep their dtype
(float32 or float64, promoted to a common one) and device (CPU or CUDA).

Speed. The covariance recursion does not depend on the observed values, so it runs at the batch
shape of (F, H, Q, R, P0) and of the missing pattern only: with shared matrices and a missing
pattern that every sequence shares (or nothing missing), P, S and K are computed once per step
for the whole batch and only the means are batched. The returned covariances are then expanded
views (no copy) and the means views of the column layout below (not contiguous). With constant
matrices, a step whose P_{k-1} and pattern repeat an earlier step's bit for bit reuses its
results (outside autograd, on the CPU; :class:`kalmanbc.filters._reuse.StepReuse`): past the
steady state the covariance pass stops and its last step stands for the rest, and the results
are identical. The mean recursion that follows is one small product a step: with shared
covariances the sequences are the columns of one (T, n, N) array (the ``"shared"`` mean
strategy), and where a step is too small to pay for a Python call (small batches) the steps are
composed by a blocked prefix scan instead of looped over (equal to the loop to rounding).
Under autograd the steady state is kept too, its tail differentiated in closed form
(``"steady_adjoint"``), and a pass with Q or R per step is differentiated by its adjoint
recursion (``"adjoint"``) instead of a graph of every step.
``torch.compile`` was measured and is not used: at n = 4-16 on the CPU a compiled step or a
compiled 16-step covariance pass is no faster than eager (a compiled step's call costs more
than its 20 eager ops) and compiles for tens of seconds.

``torch.compile``: the functions trace with ``validate=False`` (the value checks copy to numpy and
break the graph). The time loop is unrolled, so compile time grows with T; the Cholesky
failure check is a single host synchronisation after the loop.

Layout. This package is the public surface: :func:`kalman_filter`, :func:`rts_smoother`, the
one-step :func:`predict`, :func:`update`, :func:`gain` and :func:`mean_update`, the covariance
pass alone (:func:`covariances`), the recursion's fixed point (:func:`steady_state`), and
:func:`strategy` / :func:`forced` with :data:`THRESHOLDS` to see and choose the path a call
takes. Behind it: ``_step`` (the one Kalman step), ``sequential`` (the step loop, the mean
recursion, the smoother), ``parallel`` (the prefix scans), ``_autograd`` (the custom backward
passes), ``_linalg`` (the kernels) and ``_dispatch`` (the thresholds, predicates and
:func:`~kalmanbc.filters.torchkf._dispatch.choose`).
"""

from kalmanbc.filters.torchkf._dispatch import (
    COVARIANCE,
    MEANS,
    THRESHOLDS,
    Strategy,
    Thresholds,
    forced,
)
from kalmanbc.filters.torchkf._filter import Covariances, covariances, kalman_filter, strategy
from kalmanbc.filters.torchkf._step import (
    FilterResult,
    Gain,
    SteadyState,
    Update,
    gain,
    mean_update,
    predict,
    steady_state,
    update,
)
from kalmanbc.filters.torchkf.sequential import SmootherResult, rts_smoother

__all__ = [
    "COVARIANCE",
    "MEANS",
    "THRESHOLDS",
    "Covariances",
    "FilterResult",
    "Gain",
    "SmootherResult",
    "SteadyState",
    "Strategy",
    "Thresholds",
    "Update",
    "covariances",
    "forced",
    "gain",
    "kalman_filter",
    "mean_update",
    "predict",
    "rts_smoother",
    "steady_state",
    "strategy",
    "update",
]
