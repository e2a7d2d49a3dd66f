"""Kalman filter throughput: steps per second (B·T / seconds), all measured in one run.

    python benchmarks/filter_speed.py --json [--threads 1] [--repeats 3]

Rows, at (B=1, T=1000), (B=256, T=200) and (B=1024, T=200) with n=4, m=2:

- filterpy: one ``KalmanFilter`` per sequence, predict/update in a loop (its normal use). Timed on
  at most ``--filterpy-sequences`` sequences; its cost is linear in B.
- reference / torch (float64, float32): our filters with shared F, H, Q, R, P0 and no missing
  data, where the covariance recursion runs once for the whole batch ("shared").
- the same with a per-sequence P0, so that every covariance is batched ("general": the cost when
  sequences have their own priors or their own missing steps).
- torch float32 forward+backward of the log-likelihood (training cost).
- torch-kf and simdkalman, when installed, on the same data.

Every figure is the best of ``--repeats`` runs; each row has its ratio to filterpy.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable

import numpy as np
import torch

from kalmanbc.filters import reference, torchkf

N, M = 4, 2
SIZES = ((1, 1000), (256, 200), (1024, 200))


def _system(rng: np.random.Generator) -> dict[str, np.ndarray]:
    dt = 0.1
    F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    Q = 0.01 * np.eye(N)
    R = 0.5 * np.eye(M)
    return {"F": F, "H": H, "Q": Q, "R": R, "x0": np.zeros(N), "P0": np.eye(N)}


def _best(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm up (allocations, lazy imports)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _filterpy(sys_: dict[str, np.ndarray], zs: np.ndarray) -> None:
    from filterpy.kalman import KalmanFilter

    for seq in zs:
        kf = KalmanFilter(dim_x=N, dim_z=M)
        kf.F, kf.H, kf.Q, kf.R = sys_["F"], sys_["H"], sys_["Q"], sys_["R"]
        kf.x, kf.P = sys_["x0"][:, None].copy(), sys_["P0"].copy()
        for z in seq:
            kf.predict()
            kf.update(z[:, None])


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--filterpy-sequences", type=int, default=16)
    p.add_argument("--tiny", action="store_true", help="a smoke run (CI): tiny sizes, 1 repeat")
    args = p.parse_args()
    sizes = ((1, 50), (8, 20)) if args.tiny else SIZES
    if args.tiny:
        args.repeats, args.filterpy_sequences = 1, 2
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    sys_ = _system(rng)
    results = []
    for B, T in sizes:
        zs = rng.standard_normal((B, T, M))
        steps = B * T
        row: dict[str, float | int | None] = {"B": B, "T": T}
        nfp = min(B, args.filterpy_sequences)
        row["filterpy"] = nfp * T / _best(lambda zs=zs, nfp=nfp: _filterpy(sys_, zs[:nfp]), 1)
        P0b = np.broadcast_to(sys_["P0"], (B, N, N)).copy()
        row["reference_shared"] = steps / _best(
            lambda zs=zs: reference.kalman_filter(zs, **sys_), args.repeats
        )
        row["reference_general"] = steps / _best(
            lambda zs=zs, P0b=P0b: reference.kalman_filter(zs, **(sys_ | {"P0": P0b})), args.repeats
        )
        for dtype, tag in ((torch.float64, "64"), (torch.float32, "32")):
            t = {k: torch.as_tensor(v, dtype=dtype) for k, v in sys_.items()}
            zt = torch.as_tensor(zs, dtype=dtype)
            P0t = torch.as_tensor(P0b, dtype=dtype)
            row[f"torch{tag}_shared"] = steps / _best(
                lambda zt=zt, t=t: torchkf.kalman_filter(zt, **t, validate=False), args.repeats
            )
            row[f"torch{tag}_general"] = steps / _best(
                lambda zt=zt, t=t, P0t=P0t: torchkf.kalman_filter(
                    zt, **(t | {"P0": P0t}), validate=False
                ),
                args.repeats,
            )
            if tag == "32":
                tg = {k: v.clone().requires_grad_(True) for k, v in t.items()}

                def fwd_bwd(zt=zt, tg=tg):
                    torchkf.kalman_filter(zt, **tg, validate=False).log_likelihood.sum().backward()

                row["torch32_shared_forward_backward"] = steps / _best(fwd_bwd, args.repeats)
        row["torch_kf32"] = _torch_kf(sys_, zs, args.repeats)
        row["simdkalman"] = _simdkalman(sys_, zs, args.repeats)
        fp = row["filterpy"]
        row |= {
            f"{k}_vs_filterpy": (v / fp if v else None)
            for k, v in list(row.items())
            if k not in ("B", "T", "filterpy")
        }
        results.append(row)
    out = {
        "benchmark": "filter_speed",
        "unit": "steps per second (B*T / seconds), best of repeats",
        "n": N,
        "m": M,
        "torch_threads": args.threads,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "machine": platform.machine(),
        "results": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in results:
            print(f"B={r['B']:>5} T={r['T']:>5}")
            for k, v in r.items():
                if k not in ("B", "T") and not k.endswith("_vs_filterpy"):
                    ratio = r.get(f"{k}_vs_filterpy")
                    extra = f"  ({ratio:.1f}x filterpy)" if ratio else ""
                    print(f"  {k:<34} {v:>14,.0f}{extra}" if v else f"  {k:<34} {'n/a':>14}")


def _torch_kf(sys_: dict[str, np.ndarray], zs: np.ndarray, repeats: int) -> float | None:
    try:
        import torch_kf
    except ImportError:
        return None
    t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in sys_.items()}
    kf = torch_kf.KalmanFilter(t["F"], t["H"], t["Q"], t["R"], joseph_update=True)
    B, T, _ = zs.shape
    state = torch_kf.GaussianState(t["x0"].expand(B, N)[..., None], t["P0"])
    meas = torch.as_tensor(zs, dtype=torch.float32).transpose(0, 1)[..., None].contiguous()
    return (
        B * T / _best(lambda: kf.filter(state, meas, update_first=False, return_all=True), repeats)
    )


def _simdkalman(sys_: dict[str, np.ndarray], zs: np.ndarray, repeats: int) -> float | None:
    try:
        import simdkalman
    except ImportError:
        return None
    kf = simdkalman.KalmanFilter(sys_["F"], sys_["Q"], sys_["H"], sys_["R"])
    B, T, _ = zs.shape

    def run() -> None:
        kf.compute(zs, 0, sys_["x0"], sys_["P0"], smoothed=False, filtered=True)

    return B * T / _best(run, repeats)


if __name__ == "__main__":
    main()
