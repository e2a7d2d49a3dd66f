"""The test systems: :class:`System` (random linear-Gaussian systems, filterpy's scenarios, copies
with entries missing) and the non-linear models with :class:`NonlinearSystem` (filterpy's radar, a
range-bearing tracker, the pendulum, random non-linear systems)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = [
    "NONLINEAR_MAX_LENGTH",
    "NonlinearSystem",
    "PendulumModel",
    "RadarModel",
    "RandomModel",
    "RangeBearingModel",
    "System",
    "filterpy_scenarios",
    "nonlinear_scenarios",
    "partial_system",
    "random_nonlinear_system",
    "random_spd",
    "random_system",
    "random_transition",
]


@dataclass
class System:
    """One random test system with its observations; matrices constant or time-varying."""

    name: str
    F: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    zs: np.ndarray  # (T, m), NaN where missing
    B: np.ndarray | None = None
    us: np.ndarray | None = None
    tags: list[str] = field(default_factory=list)

    @property
    def T(self) -> int:
        return self.zs.shape[0]


def random_spd(
    rng: np.random.Generator, n: int, cond: float = 10.0, rank: int | None = None
) -> np.ndarray:
    """A random symmetric PSD matrix with the given condition number (or rank)."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = np.logspace(0.0, -np.log10(cond), n) if n > 1 else np.ones(1)
    if rank is not None:
        eig[rank:] = 0.0
    A = (U * eig) @ U.T
    return 0.5 * (A + A.T)


def random_transition(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random ``(n, n)`` transition F with spectral radius drawn from [0.5, 1): stable."""
    A = rng.standard_normal((n, n))
    rho = max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    return A * (rng.uniform(0.5, 1.0) / rho)


def random_system(rng: np.random.Generator, max_length: int, index: int) -> System:
    """A random system: sizes, control, time variation, conditioning and gaps drawn from ``rng``."""
    n = int(rng.integers(1, 9))
    m = int(rng.integers(1, n + 1))
    T = int(np.exp(rng.uniform(np.log(5), np.log(max_length))))
    if index % 50 == 0:
        T = max_length  # some sequences are as long as allowed
    tags = []
    time_varying = rng.random() < 0.3
    ill = rng.random() < 0.3
    cond_R = 10 ** rng.uniform(4, 8) if ill else 10 ** rng.uniform(0, 2)
    singular = rng.random() < 0.2 and n > 1
    Qrank = int(rng.integers(1, n)) if singular else None
    # An ill-conditioned R only makes S = H P Hᵀ + R ill-conditioned when H P Hᵀ is small beside
    # it: in half of those systems the process noise and prior are tiny.
    tiny = ill and rng.random() < 0.5
    scale_q = 10 ** rng.uniform(-9, -6) if tiny else 10 ** rng.uniform(-3, 0)
    scale_r = 10 ** rng.uniform(-2, 1)

    def draw_FHQR() -> tuple[np.ndarray, ...]:
        return (
            random_transition(rng, n),
            rng.standard_normal((m, n)),
            scale_q * random_spd(rng, n, 10.0, Qrank),
            scale_r * random_spd(rng, m, cond_R),
        )

    if time_varying:
        tags.append("time-varying")
        F, H, Q, R = (np.stack(a) for a in zip(*(draw_FHQR() for _ in range(T)), strict=True))
    else:
        F, H, Q, R = draw_FHQR()
    if ill:
        tags.append("ill-conditioned R")
    if singular:
        tags.append("singular Q")
    B = us = None
    if rng.random() < 0.5:
        tags.append("control")
        k = int(rng.integers(1, 4))
        B = rng.standard_normal((T, n, k)) if time_varying else rng.standard_normal((n, k))
        us = rng.standard_normal((T, k))
    x0 = rng.standard_normal(n)
    P0 = random_spd(rng, n, 10.0, Qrank if rng.random() < 0.5 else None) * (
        scale_q if tiny else 1.0
    )
    # Simulate observations from the model itself, so the filter is in its operating regime.
    xs = np.empty((T, n))
    x = x0 + np.linalg.cholesky(P0 + 1e-12 * np.eye(n)) @ rng.standard_normal(n)
    for t in range(T):
        Ft, Qt = (F[t], Q[t]) if time_varying else (F, Q)
        x = Ft @ x + rng.multivariate_normal(np.zeros(n), Qt, method="eigh")
        if B is not None:
            x = x + (B[t] if time_varying else B) @ us[t]
        xs[t] = x
    Hs = H if time_varying else np.broadcast_to(H, (T, m, n))
    Rs = R if time_varying else np.broadcast_to(R, (T, m, m))
    v = np.stack([rng.multivariate_normal(np.zeros(m), Rs[t], method="eigh") for t in range(T)])
    zs = np.einsum("tmn,tn->tm", Hs, xs) + v
    if rng.random() < 0.3:
        tags.append("missing")
        zs[rng.random(T) < 0.1] = np.nan
    return System(f"random-{index}", F, H, Q, R, x0, P0, zs, B, us, tags)


def filterpy_scenarios(rng: np.random.Generator, max_length: int) -> list[System]:
    """filterpy's own test systems: the constant-velocity trackers of test_kf.py and test_rts.py."""
    from filterpy.common import Q_discrete_white_noise

    out = []
    # test_kf.py: const_vel_filter(dt=1, x0=2, R_std=1, Q_var=0.0001), P_diag=(1, 1)
    dt = 1.0
    T = min(100, max_length)
    F = np.array([[1.0, dt], [0.0, 1.0]])
    zs = (np.arange(T) + rng.standard_normal(T))[:, None]
    out.append(
        System(
            "filterpy test_kf const_vel", F, np.array([[1.0, 0.0]]),
            Q_discrete_white_noise(2, dt, 0.0001), np.eye(1), np.array([2.0, 0.0]), np.eye(2), zs,
            tags=["filterpy", "singular Q"],
        )
    )  # fmt: skip
    # test_rts.py: x=[-10, 0], P=0.01 I, R=5, Q=0.001 I, zs = t + 4·randn over 40 steps
    T = min(40, max_length)
    zs = (np.arange(T) + 4.0 * rng.standard_normal(T))[:, None]
    out.append(
        System(
            "filterpy test_rts", np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]]),
            0.001 * np.eye(2), 5.0 * np.eye(1), np.array([-10.0, 0.0]), 0.01 * np.eye(2), zs,
            tags=["filterpy"],
        )
    )  # fmt: skip
    # A 2-D constant-velocity tracker over max_length steps (the model on which an
    # unsymmetrised P - K S Kᵀ update blew up): state (x, vx, y, vy), position measured.
    T = max_length
    dt = 0.1
    F1 = np.array([[1.0, dt], [0.0, 1.0]])
    F = np.kron(np.eye(2), F1)
    Q = np.kron(np.eye(2), Q_discrete_white_noise(2, dt, 0.1))
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    t = np.arange(T) * dt
    zs = np.stack([np.cos(0.3 * t), np.sin(0.2 * t)], 1) * 10 + rng.standard_normal((T, 2))
    out.append(
        System(
            "2-D constant-velocity tracker", F, H, Q, np.eye(2), np.zeros(4), 100 * np.eye(4), zs,
            tags=["filterpy", "singular Q"],
        )
    )  # fmt: skip
    return out


def partial_system(s: System, rng: np.random.Generator, fraction: float = 0.2) -> System | None:
    """A copy of ``s`` with each observation entry NaN with probability ``fraction`` (m ≥ 2)."""
    m = s.zs.shape[1]
    if m < 2:
        return None
    zs = s.zs.copy()
    zs[rng.random(zs.shape) < fraction] = np.nan
    return System(f"{s.name} partial", s.F, s.H, s.Q, s.R, s.x0, s.P0, zs, s.B, s.us, s.tags)


# ------------------------------------------------------------------------ non-linear filters
#
# The non-linear filters (kalmanbc.filters.nonlinear and its torch twin) against filterpy's
# ExtendedKalmanFilter, UnscentedKalmanFilter (Merwe and Julier points), CubatureKalmanFilter
# and the unscented RTS smoother, on filterpy's radar example, a pendulum and random non-linear
# systems; the torch twin against the reference; linear f and h against the linear filter.


NONLINEAR_MAX_LENGTH = 100


def _ops(x: Any) -> tuple[Any, Callable[[np.ndarray], Any]]:
    """(numpy or torch, a converter of constants to x's kind): the models below run on both."""
    if isinstance(x, torch.Tensor):
        return torch, lambda a: torch.as_tensor(a, dtype=x.dtype, device=x.device)
    return np, np.asarray


class RadarModel:
    """filterpy's test_ukf.py ``test_radar``: x = (position, velocity, altitude), a constant
    velocity f = A x with dt = 0.05, and the slant range h = sqrt(x_0² + x_2²)."""

    n, m, dt = 3, 1, 0.05

    def __init__(self) -> None:
        self.A = np.eye(3) + self.dt * np.array([[0.0, 1, 0], [0, 0, 0], [0, 0, 0]])

    def f(self, x, u=None):
        _, c = _ops(x)
        return x @ c(self.A).mT if isinstance(x, torch.Tensor) else x @ self.A.T

    def F_jac(self, x, u=None):
        lib, c = _ops(x)
        return lib.broadcast_to(c(self.A), (*x.shape[:-1], 3, 3))

    def h(self, x):
        lib, _ = _ops(x)
        return lib.sqrt(x[..., 0:1] ** 2 + x[..., 2:3] ** 2)

    def H_jac(self, x):
        lib, _ = _ops(x)
        r = lib.sqrt(x[..., 0] ** 2 + x[..., 2] ** 2)
        row = lib.stack([x[..., 0] / r, 0.0 * r, x[..., 2] / r], -1)
        return row[..., None, :]


class RangeBearingModel:
    """A radar at the origin tracking x = (px, vx, py, vy) at constant velocity (dt = 0.1)
    by range and bearing: h = (sqrt(px² + py²), atan2(py, px))."""

    n, m, dt = 4, 2, 0.1

    def __init__(self) -> None:
        F1 = np.array([[1.0, self.dt], [0.0, 1.0]])
        self.A = np.kron(np.eye(2), F1)

    f = RadarModel.f

    def F_jac(self, x, u=None):
        lib, c = _ops(x)
        return lib.broadcast_to(c(self.A), (*x.shape[:-1], 4, 4))

    def h(self, x):
        lib, _ = _ops(x)
        px, py = x[..., 0], x[..., 2]
        atan2 = torch.atan2 if lib is torch else np.arctan2
        return lib.stack([lib.sqrt(px**2 + py**2), atan2(py, px)], -1)

    def H_jac(self, x):
        lib, _ = _ops(x)
        px, py = x[..., 0], x[..., 2]
        r2 = px**2 + py**2
        r = lib.sqrt(r2)
        z = 0.0 * r
        return lib.stack(
            [lib.stack([px / r, z, py / r, z], -1), lib.stack([-py / r2, z, px / r2, z], -1)], -2
        )


class PendulumModel:
    """The pendulum of Särkkä's *Bayesian Filtering and Smoothing* (example 3.7):
    x = (θ, ω), f = (θ + ω dt, ω - g sin(θ) dt) with dt = 0.01, z = sin θ."""

    n, m, dt, g = 2, 1, 0.01, 9.81

    def f(self, x, u=None):
        lib, _ = _ops(x)
        th, om = x[..., 0], x[..., 1]
        return lib.stack([th + om * self.dt, om - self.g * lib.sin(th) * self.dt], -1)

    def F_jac(self, x, u=None):
        lib, _ = _ops(x)
        th = x[..., 0]
        one, zero = 1.0 + 0.0 * th, 0.0 * th
        return lib.stack(
            [
                lib.stack([one, zero + self.dt], -1),
                lib.stack([-self.g * lib.cos(th) * self.dt, one], -1),
            ],
            -2,
        )

    def h(self, x):
        lib, _ = _ops(x)
        return lib.sin(x[..., 0:1])

    def H_jac(self, x):
        lib, _ = _ops(x)
        return lib.stack([lib.cos(x[..., 0]), 0.0 * x[..., 0]], -1)[..., None, :]


class RandomModel:
    """f(x, u) = A x + a ⊙ sin(B x) (+ G u),  h(x) = C x + c ⊙ tanh(D x), with Jacobians
    A + diag(a ⊙ cos(B x)) B and C + diag(c ⊙ (1 - tanh²(D x))) D."""

    def __init__(self, A, a, B, C, c, D, G=None) -> None:
        self.A, self.a, self.B, self.C, self.c, self.D, self.G = A, a, B, C, c, D, G
        self.n, self.m = A.shape[0], C.shape[0]

    def f(self, x, u=None):
        lib, c = _ops(x)
        out = x @ c(self.A).T + c(self.a) * lib.sin(x @ c(self.B).T)
        return out if u is None else out + u @ c(self.G).T

    def F_jac(self, x, u=None):
        lib, c = _ops(x)
        return c(self.A) + (c(self.a) * lib.cos(x @ c(self.B).T))[..., :, None] * c(self.B)

    def h(self, x):
        lib, c = _ops(x)
        return x @ c(self.C).T + c(self.c) * lib.tanh(x @ c(self.D).T)

    def H_jac(self, x):
        lib, c = _ops(x)
        t = lib.tanh(x @ c(self.D).T)
        return c(self.C) + (c(self.c) * (1.0 - t * t))[..., :, None] * c(self.D)


@dataclass
class NonlinearSystem:
    """One non-linear test system with its observations; Q and R constant or per step."""

    name: str
    model: Any  # f, h, F_jac, H_jac on numpy arrays and torch tensors
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    zs: np.ndarray  # (T, m), NaN where missing
    us: np.ndarray | None = None
    merwe: tuple[float, float, float] = (0.5, 2.0, 0.0)  # alpha, beta, kappa
    julier_kappa: float = 0.0
    tags: list[str] = field(default_factory=list)

    @property
    def T(self) -> int:
        return self.zs.shape[0]


def _simulate(model, Q, R, x0, P0, us, T, rng) -> np.ndarray:
    """Observations of the model itself, from a state drawn from the prior."""
    n = x0.shape[0]
    x = x0 + np.linalg.cholesky(P0) @ rng.standard_normal(n)
    zs = []
    for t in range(T):
        u = None if us is None else us[t]
        Qt, Rt = (Q[t] if Q.ndim == 3 else Q), (R[t] if R.ndim == 3 else R)
        x = model.f(x, u) + rng.multivariate_normal(np.zeros(n), Qt, method="eigh")
        zs.append(model.h(x) + rng.multivariate_normal(np.zeros(Rt.shape[0]), Rt, method="eigh"))
    return np.array(zs)


def nonlinear_scenarios(rng: np.random.Generator, max_length: int) -> list[NonlinearSystem]:
    """filterpy's radar (test_ukf.py's ``test_radar``, its simulation with its seed), a
    range-bearing tracker and the pendulum."""
    out = []
    # test_radar: RadarSim(dt) after random.seed(200): velocity 100 + 5 randn, altitude
    # 1000 + 10 randn, range noise x·0.05 randn; Q = 0.01 I, R = 10, x = (0, 90, 1100), P = 100 I.
    T = min(401, max_length)
    legacy = np.random.RandomState(200)
    pos, zs = 0.0, []
    for _ in range(T):
        vel = 100 + 5 * legacy.randn()
        alt = 1000 + 10 * legacy.randn()
        pos += vel * RadarModel.dt
        zs.append((pos**2 + alt**2) ** 0.5 + pos * 0.05 * legacy.randn())
    out.append(
        NonlinearSystem(
            "filterpy test_ukf radar", RadarModel(), 0.01 * np.eye(3), 10.0 * np.eye(1),
            np.array([0.0, 90.0, 1100.0]), 100.0 * np.eye(3), np.array(zs)[:, None],
            merwe=(0.1, 2.0, 0.0), julier_kappa=0.0, tags=["filterpy"],
        )
    )  # fmt: skip
    from filterpy.common import Q_discrete_white_noise

    m = RangeBearingModel()
    Q = np.kron(np.eye(2), Q_discrete_white_noise(2, m.dt, 0.1)) + 1e-6 * np.eye(4)
    R = np.diag([0.5**2, 0.01**2])
    x0, P0 = np.array([50.0, 5.0, 30.0, -2.0]), np.diag([4.0, 1.0, 4.0, 1.0])
    T = min(200, max_length)
    zs = _simulate(m, Q, R, x0, P0, None, T, rng)
    out.append(
        NonlinearSystem(
            "range-bearing tracker", m, Q, R, x0, P0, zs, merwe=(0.3, 2.0, 0.0),
            julier_kappa=1.0, tags=["filterpy-style"],
        )
    )  # fmt: skip
    p = PendulumModel()
    q = 0.1
    Q = q * np.array([[p.dt**3 / 3, p.dt**2 / 2], [p.dt**2 / 2, p.dt]])
    T = min(500, max_length)
    x0, P0 = np.array([1.5, 0.0]), 0.1 * np.eye(2)
    zs = _simulate(p, Q, 0.1 * np.eye(1), x0, P0, None, T, rng)
    out.append(
        NonlinearSystem(
            "pendulum", p, Q, 0.1 * np.eye(1), x0, P0, zs, merwe=(1.0, 2.0, 1.0),
            julier_kappa=1.0, tags=["pendulum"],
        )
    )  # fmt: skip
    return out


def random_nonlinear_system(
    rng: np.random.Generator, max_length: int, index: int
) -> NonlinearSystem:
    """A random non-linear system (:class:`RandomModel`): n from 1 to 5, m from 1 to n + 1
    (at most 4), control, per-step Q and R, and missing steps drawn from ``rng``."""
    n = int(rng.integers(1, 6))
    m = int(rng.integers(1, min(n + 1, 4) + 1))
    T = int(np.exp(rng.uniform(np.log(5), np.log(max(max_length, 6)))))
    tags = []
    A = random_transition(rng, n)
    a = rng.uniform(-0.5, 0.5, n)
    B = rng.standard_normal((n, n)) / np.sqrt(n)
    C = rng.standard_normal((m, n))
    c = rng.uniform(-1.0, 1.0, m)
    D = rng.standard_normal((m, n)) / np.sqrt(n)
    G = us = None
    if rng.random() < 0.3:
        tags.append("control")
        k = int(rng.integers(1, 3))
        G = rng.standard_normal((n, k))
        us = rng.standard_normal((T, k))
    scale_q, scale_r = 10 ** rng.uniform(-3, -1), 10 ** rng.uniform(-2, 0)
    if rng.random() < 0.2:
        tags.append("time-varying Q, R")
        Q = np.stack([scale_q * random_spd(rng, n, 10.0) for _ in range(T)])
        R = np.stack([scale_r * random_spd(rng, m, 100.0) for _ in range(T)])
    else:
        Q, R = scale_q * random_spd(rng, n, 10.0), scale_r * random_spd(rng, m, 100.0)
    x0, P0 = rng.standard_normal(n), random_spd(rng, n, 10.0)
    model = RandomModel(A, a, B, C, c, D, G)
    zs = _simulate(model, Q, R, x0, P0, us, T, rng)
    if rng.random() < 0.3:
        tags.append("missing")
        zs[rng.random(T) < 0.1] = np.nan
    merwe = (float(rng.uniform(0.2, 1.0)), 2.0, float(rng.choice([0.0, 3.0 - n])))
    return NonlinearSystem(
        f"nonlinear-{index}", model, Q, R, x0, P0, zs, us, merwe,
        float(rng.choice([0.0, 1.0, 2.0])), tags,
    )  # fmt: skip
