"""The DKF's heads: what maps the filtered state to the logits (or a Gaussian's parameters).

The head reads the parts named in ``head_inputs`` (:data:`HEAD_INPUTS`) of the last filtered
state, concatenated::

    h = [x_L | log diag P_L | F x_L | z_L]
    linear:    W h + b                                    (head_hidden = 0)
    MLP:       W₂ ReLU(W₁ h + b₁) + b₂                    (head_hidden > 0)
    residual:  W h + b + W₂ ReLU(W₁ h + b₁) + b₂          (head_residual, W₂ = 0, b₂ = 0 at start)

:func:`check_head` validates the three arguments of
:class:`~kalmanbc.policies.dkf.DKFPolicy` and :func:`make_head` builds the module (drawing its
initial weights from torch's global generator, in the policy's seeded block).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from kalmanbc.core.checks import check_nonnegative_int

__all__ = ["HEAD_INPUTS", "check_head", "make_head"]

#: the parts of the filtered state a DKF head can read: x_L, log diag P_L, F x_L, z_L
HEAD_INPUTS = ("mean", "logvar", "prediction", "obs")


def _mlp_head(features: int, hidden: int, n_actions: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, n_actions))


class _ResidualHead(nn.Module):
    """W h + b + W₂ ReLU(W₁ h + b₁) + b₂ for h (..., features), W₂ = 0 and b₂ = 0 at the start."""

    def __init__(self, features: int, hidden: int, n_actions: int) -> None:
        super().__init__()
        self.linear = nn.Linear(features, n_actions)
        self.correction = _mlp_head(features, hidden, n_actions)
        nn.init.zeros_(self.correction[2].weight)
        nn.init.zeros_(self.correction[2].bias)

    def forward(self, h: Tensor) -> Tensor:
        return self.linear(h) + self.correction(h)


def check_head(
    head_inputs: Sequence[str] | str, head_hidden: int, head_residual: bool
) -> list[str]:
    """The head inputs as a list (a single name allowed); ValueError or TypeError naming the
    argument unless they are distinct names from :data:`HEAD_INPUTS`, ``head_hidden`` ≥ 0 an
    int and ``head_residual`` a bool that needs ``head_hidden`` > 0."""
    if isinstance(head_inputs, str):
        head_inputs = (head_inputs,)
    head_inputs = list(head_inputs)
    if (
        not head_inputs
        or len(set(head_inputs)) != len(head_inputs)
        or any(h not in HEAD_INPUTS for h in head_inputs)
    ):
        raise ValueError(
            f"head_inputs: expected distinct names from {HEAD_INPUTS}, got {head_inputs!r}"
        )
    check_nonnegative_int("head_hidden", head_hidden)
    if not isinstance(head_residual, bool):
        raise TypeError(f"head_residual: expected True or False, got {head_residual!r}")
    if head_residual and head_hidden == 0:
        raise ValueError(
            "head_residual: needs head_hidden > 0 (the hidden layer it adds to the "
            "linear head), got head_hidden=0"
        )
    return head_inputs


def make_head(features: int, hidden: int, residual: bool, out: int) -> nn.Module:
    """The head from ``features`` inputs to ``out`` outputs (module docstring): linear for
    ``hidden`` = 0, else the MLP of ``hidden`` ReLU units, or with ``residual`` the sum."""
    if hidden == 0:
        return nn.Linear(features, out)
    if residual:
        return _ResidualHead(features, hidden, out)
    return _mlp_head(features, hidden, out)
