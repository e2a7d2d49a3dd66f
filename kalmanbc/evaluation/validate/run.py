"""The report: :func:`run_validation` (with :func:`run_nonlinear_validation`, the non-linear
rows) runs every system through the oracles and assembles the rows; :func:`format_table` prints
it."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from kalmanbc.core.progress import progress_bar
from kalmanbc.evaluation.validate.compare import (
    _FILTER_KEYS,
    _NL_KEYS,
    _TORCH_FILTER_KEYS,
    ILL_SMOOTHER_LIMIT,
    SMOOTHER_KEYS,
    TOL_FILTERPY_ILL,
    TOL_FILTERPY_WELL,
    TOL_FINITE_DIFFERENCE,
    TOL_LINEAR_EQUAL,
    TOL_NONLINEAR,
    TOL_TORCH32,
    TOL_TORCH64,
    WELL_CONDITIONED,
    _Comparison,
    _linear_as_nonlinear,
    _nonlinear_cond_S,
    _nonlinear_dynamic_range,
    dynamic_range,
    gradcheck_filter,
    gradcheck_nonlinear,
    max_cond_S,
    relative_error,
)
from kalmanbc.evaluation.validate.oracles import (
    _run_ours,
    _run_torch,
    filterpy_ckf_moments_by_unscented_transform,
    filterpy_ekf,
    filterpy_sigma,
    run_filterpy,
    run_nonlinear,
    run_statsmodels,
)
from kalmanbc.evaluation.validate.systems import (
    NONLINEAR_MAX_LENGTH,
    System,
    filterpy_scenarios,
    nonlinear_scenarios,
    partial_system,
    random_nonlinear_system,
    random_system,
)

__all__ = [
    "format_table",
    "run_nonlinear_validation",
    "run_validation",
]


def run_validation(
    n_cases: int = 500,
    max_length: int = 1000,
    seed: int = 0,
    progress: bool = True,
    gradcheck_cases: int = 3,
    dkf_cases: int = 20,
    nonlinear_cases: int = 200,
) -> dict[str, Any]:
    """Run every comparison; return one JSON-ready dict (``passed`` is the overall verdict).

    ``nonlinear_cases`` random non-linear systems (lengths up to ``min(max_length, 100)``)
    follow filterpy's radar, a range-bearing tracker and a pendulum in the non-linear rows
    (:func:`run_nonlinear_validation`); 0 skips those rows."""
    if n_cases < 4:
        raise ValueError(f"n_cases: expected at least 4 (3 filterpy scenarios + 1), got {n_cases}")
    if max_length < 2:
        raise ValueError(f"max_length: expected at least 2, got {max_length}")
    if (
        isinstance(nonlinear_cases, bool)
        or not isinstance(nonlinear_cases, int)
        or nonlinear_cases < 0
    ):
        raise ValueError(f"nonlinear_cases: expected an int >= 0, got {nonlinear_cases!r}")
    rng = np.random.default_rng(seed)
    systems = filterpy_scenarios(rng, max_length)
    systems += [random_system(rng, max_length, i) for i in range(n_cases - len(systems))]
    C = _Comparison
    rows = {
        "filter_vs_filterpy": C(TOL_FILTERPY_WELL, "filter: reference vs filterpy, cond(S)<1e4"),
        "filter_vs_filterpy_ill": C(
            TOL_FILTERPY_ILL, "filter: reference vs filterpy, cond(S)>=1e4"
        ),
        "smoother_vs_filterpy": C(
            TOL_FILTERPY_WELL, "smoother: reference vs filterpy, cond(P⁻)<1e4"
        ),
        "smoother_vs_filterpy_ill": C(
            TOL_FILTERPY_ILL, "smoother: reference vs filterpy, 1e4<=cond(P⁻)<1e8"
        ),
        "torch64_vs_reference": C(TOL_TORCH64, "filter: torch float64 vs reference, cond(S)<1e4"),
        "torch64_vs_reference_ill": C(
            TOL_FILTERPY_ILL, "filter: torch float64 vs reference, cond(S)>=1e4"
        ),
        "torch64_smoother_vs_reference": C(
            TOL_TORCH64, "smoother: torch float64 vs reference, cond(P⁻)<1e4"
        ),
        "torch32_vs_reference": C(
            TOL_TORCH32, "filter: torch float32 vs reference, cond(S)<1e4, tol·max(1, D/100)"
        ),
        "torch32_smoother_vs_reference": C(
            TOL_TORCH32, "smoother: torch float32 vs reference, cond(P⁻)<1e4"
        ),
        "partial_vs_statsmodels": C(
            TOL_FILTERPY_WELL, "partially missing z: reference vs statsmodels, cond(S)<1e4"
        ),
        "partial_vs_statsmodels_ill": C(
            TOL_FILTERPY_ILL, "partially missing z: reference vs statsmodels, cond(S)>=1e4"
        ),
        "torch64_partial_vs_reference": C(
            TOL_TORCH64, "partially missing z: torch float64 vs reference, cond(S)<1e4"
        ),
    }
    partial_rng = np.random.default_rng(seed + 1)
    tags: dict[str, int] = {}
    worst_cond = 0.0
    skipped_smoother = 0
    # a bar on a terminal, plain periodic lines elsewhere (kalmanbc.core.progress)
    bar = progress_bar(len(systems), "validate", unit="system", enabled=progress)
    for s in systems:
        for tag in s.tags:
            tags[tag] = tags.get(tag, 0) + 1
        ours = _run_ours(s)
        cond_S, cond_Pp = max_cond_S(s, ours), float(np.linalg.cond(ours["P_prior"]).max())
        fp = run_filterpy(s, smoother=cond_Pp < ILL_SMOOTHER_LIMIT)
        worst_cond = max(worst_cond, cond_S)
        well_S, well_Pp = cond_S < WELL_CONDITIONED, cond_Pp < WELL_CONDITIONED
        errs = {k: relative_error(ours[k], fp[k]) for k in _FILTER_KEYS}
        errs |= {f"batch_filter_{k}": relative_error(ours[k], fp[f"batch_{k}"]) for k in ("x", "P")}
        rows["filter_vs_filterpy" if well_S else "filter_vs_filterpy_ill"].add(s.name, errs)
        if cond_Pp < ILL_SMOOTHER_LIMIT:
            errs = {k: relative_error(ours[k], fp[k]) for k in SMOOTHER_KEYS}
            rows["smoother_vs_filterpy" if well_Pp else "smoother_vs_filterpy_ill"].add(
                s.name, errs
            )
        else:
            skipped_smoother += 1
        tor = _run_torch(s, torch.float64)
        rows["torch64_vs_reference" if well_S else "torch64_vs_reference_ill"].add(
            s.name, {k: relative_error(tor[k], ours[k]) for k in _TORCH_FILTER_KEYS}
        )
        if well_Pp:
            errs = {k: relative_error(tor[k], ours[k]) for k in SMOOTHER_KEYS}
            rows["torch64_smoother_vs_reference"].add(s.name, errs)
        if well_S:
            tor = _run_torch(s, torch.float32)
            errs = {k: relative_error(tor[k], ours[k]) for k in _TORCH_FILTER_KEYS}
            rows["torch32_vs_reference"].add(s.name, errs, max(1.0, dynamic_range(s, ours) / 100))
            if well_Pp:
                errs = {k: relative_error(tor[k], ours[k]) for k in SMOOTHER_KEYS}
                rows["torch32_smoother_vs_reference"].add(s.name, errs)
        sp = partial_system(s, partial_rng)
        if sp is not None:
            ours = _run_ours(sp)
            well_S = max_cond_S(sp, ours) < WELL_CONDITIONED
            sm = run_statsmodels(sp)
            if sm is not None:
                rows["partial_vs_statsmodels" if well_S else "partial_vs_statsmodels_ill"].add(
                    sp.name, {k: relative_error(ours[k], sm[k]) for k in _FILTER_KEYS}
                )
            if well_S:
                tor = _run_torch(sp, torch.float64)
                rows["torch64_partial_vs_reference"].add(
                    sp.name, {k: relative_error(tor[k], ours[k]) for k in _TORCH_FILTER_KEYS}
                )
        bar.update(1)
    bar.close()
    comparisons = {name: c.report() for name, c in rows.items()}
    comparisons["gradcheck"] = gradcheck_filter(gradcheck_cases, seed)
    if dkf_cases > 0:
        comparisons["dkf_vs_reference"] = _dkf_row(dkf_cases, seed)
    nl = None
    if nonlinear_cases > 0:
        nl = run_nonlinear_validation(nonlinear_cases, max_length, seed, systems, progress)
        comparisons |= nl.pop("comparisons")
    return {
        "cases": len(systems),
        "seed": seed,
        "max_length": max_length,
        "tags": tags,
        "max_cond_S": worst_cond,
        "smoother_skipped_cond_over_1e8": skipped_smoother,
        "nonlinear": nl,
        "comparisons": comparisons,
        "passed": all(c["passed"] for c in comparisons.values()),
    }


def _dkf_row(n_cases: int, seed: int) -> dict[str, Any]:
    """The DKF with its vector field zeroed against the reference filter and filterpy."""
    from kalmanbc.policies import dkf_regression_check

    r = dkf_regression_check(n_cases=n_cases, seed=seed)
    errs = {k.removeprefix("max_err_"): float(v) for k, v in r.items() if k.startswith("max_err_")}
    return {
        "what": "DKF (zeroed ODE field) vs reference and filterpy",
        "cases": int(r["cases"]),
        "tolerance": float(r["tolerance"]),
        "max_error": errs,
        "worst": max(errs.values()),
        "worst_case": None,
        "passed": bool(r["passed"]),
    }


def format_table(report: dict[str, Any]) -> str:
    """A plain-text table of :func:`run_validation`'s report."""
    lines = [
        f"kalmanbc validate: {report['cases']} systems (seed {report['seed']}, lengths up to "
        f"{report['max_length']}; largest cond(S) {report['max_cond_S']:.3g})",
        "tags: " + ", ".join(f"{k} {v}" for k, v in sorted(report["tags"].items())),
    ]
    nl = report.get("nonlinear")
    if nl:
        lines.append(
            f"non-linear: {nl['cases']} systems; tags: "
            + ", ".join(f"{k} {v}" for k, v in sorted(nl["tags"].items()))
        )
    lines += [
        "",
        f"{'comparison':<70} {'cases':>5} {'max error':>10} {'tolerance':>10}  result",
    ]
    for c in report["comparisons"].values():
        worst = c.get("worst")
        err = "-" if worst is None else f"{worst:.2e}" if c["cases"] else "no cases"
        tol = "-" if c.get("tolerance") is None else f"{c['tolerance']:.0e}"
        lines.append(
            f"{c['what'][:70]:<70} {c['cases']:>5} {err:>10} {tol:>10}  "
            + ("pass" if c["passed"] else "FAIL")
        )
        for k, v in c.get("max_error", {}).items():
            lines.append(f"    {k:<66} {'':>5} {v:>10.2e}")
    lines.append("")
    lines.append("PASSED" if report["passed"] else "FAILED")
    return "\n".join(lines)


_FILTERPY_ROWS = (
    ("ekf", "ekf_vs_filterpy"),
    ("merwe", "ukf_merwe_vs_filterpy"),
    ("julier", "ukf_julier_vs_filterpy"),
    ("ckf", "ckf_vs_filterpy"),
    ("ckf_redraw", "ckf_redraw_vs_filterpy"),
)


def run_nonlinear_validation(
    n_cases: int, max_length: int, seed: int, linear_systems: list[System], progress: bool
) -> dict[str, Any]:
    """The non-linear rows (the package docstring): a dict with the number of systems, their tags
    and the rows' reports. torch runs with one intra-op thread here (restored after): its
    matrices are 5×5 at most, and a second thread only adds synchronisation (a 3×3 Cholesky
    factorisation took 12 ms with two threads on a loaded two-core machine, 9 µs with one)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _nonlinear_rows(n_cases, max_length, seed, linear_systems, progress)
    finally:
        torch.set_num_threads(threads)


def _nonlinear_rows(
    n_cases: int, max_length: int, seed: int, linear_systems: list[System], progress: bool
) -> dict[str, Any]:
    from kalmanbc.filters.torchkf import nonlinear as tnl

    rng = np.random.default_rng(seed + 2)
    length = min(max_length, NONLINEAR_MAX_LENGTH)
    systems = nonlinear_scenarios(rng, max_length)
    systems += [random_nonlinear_system(rng, length, i) for i in range(n_cases)]
    C = _Comparison
    rows = {
        "ekf_vs_filterpy": C(TOL_NONLINEAR, "EKF: reference vs filterpy ExtendedKalmanFilter"),
        "ukf_merwe_vs_filterpy": C(
            TOL_NONLINEAR, "UKF Merwe points: reference vs filterpy UnscentedKalmanFilter"
        ),
        "ukf_julier_vs_filterpy": C(
            TOL_NONLINEAR, "UKF Julier points: reference vs filterpy UnscentedKalmanFilter"
        ),
        "ckf_vs_filterpy": C(
            TOL_NONLINEAR, "CKF: reference vs filterpy CubatureKalmanFilter (its moments by UT)"
        ),
        "ckf_vs_filterpy_as_is": C(
            TOL_NONLINEAR,
            "CKF: reference vs filterpy CubatureKalmanFilter as is, tol·max(1, x̄²/1e4)",
        ),
        "ckf_redraw_vs_filterpy": C(
            TOL_NONLINEAR, "CKF, points redrawn: reference vs filterpy UKF with its cubature points"
        ),
        "urts_vs_filterpy": C(
            TOL_NONLINEAR, "unscented RTS smoother: reference vs filterpy (Merwe, Julier)"
        ),
        "ekf_finite_difference": C(
            TOL_FINITE_DIFFERENCE, "EKF finite-difference vs analytic Jacobians (reference)"
        ),
        "torch64_ekf_vs_reference": C(
            TOL_TORCH64, "EKF + smoother: torch float64 (torch.func Jacobians) vs reference"
        ),
        "torch64_sigma_vs_reference": C(
            TOL_TORCH64, "UKF (Merwe, Julier), CKF + smoothers: torch float64 vs reference"
        ),
        "torch32_nonlinear_vs_reference": C(
            TOL_TORCH32,
            "EKF, UKF Julier, CKF: torch float32 vs reference, tol·max(1,D/100)·(1+2ε·cond S/tol)",
        ),
        "linear_through_nonlinear": C(
            TOL_LINEAR_EQUAL, "linear f, h through EKF/UKF/CKF vs the linear filter, cond(S)<1e4"
        ),
        "linear_through_nonlinear_ill": C(
            TOL_FILTERPY_ILL, "linear f, h through EKF/UKF/CKF vs the linear filter, cond(S)>=1e4"
        ),
    }
    tags: dict[str, int] = {}
    keys = (*_NL_KEYS, *SMOOTHER_KEYS)
    bar = progress_bar(len(systems), "validate non-linear", unit="system", enabled=progress)
    for s in systems:
        for tag in s.tags:
            tags[tag] = tags.get(tag, 0) + 1
        kinds = ("ekf", "ekf_fd", "merwe", "julier", "ckf", "ckf_redraw")
        ours = {k: run_nonlinear(s, k) for k in kinds}
        fp = {"ekf": filterpy_ekf(s), "ckf_as_is": filterpy_sigma(s, "ckf")}
        fp |= {k: filterpy_sigma(s, k) for k in ("merwe", "julier")}
        fp["ckf_redraw"] = filterpy_sigma(s, "cubature")
        with filterpy_ckf_moments_by_unscented_transform():
            fp["ckf"] = filterpy_sigma(s, "ckf")
        for kind, row in _FILTERPY_ROWS:
            rows[row].add(s.name, {k: relative_error(ours[kind][k], fp[kind][k]) for k in _NL_KEYS})
        errs = {k: relative_error(ours["ckf"][k], fp["ckf_as_is"][k]) for k in _NL_KEYS}
        x2 = float(np.max(fp["ckf_as_is"]["x_prior"] ** 2))
        rows["ckf_vs_filterpy_as_is"].add(s.name, errs, max(1.0, x2 / 1e4))
        if "smoothed_x" in fp["merwe"]:
            errs = {
                f"{kind}_{k}": relative_error(ours[kind][k], fp[kind][k])
                for kind in ("merwe", "julier")
                for k in SMOOTHER_KEYS
            }
            rows["urts_vs_filterpy"].add(s.name, errs)
        rows["ekf_finite_difference"].add(
            s.name, {k: relative_error(ours["ekf_fd"][k], ours["ekf"][k]) for k in _NL_KEYS}
        )
        tor = run_nonlinear(s, "ekf_autodiff", tnl, torch.float64)
        errs = {k: relative_error(tor[k], ours["ekf"][k]) for k in keys}
        rows["torch64_ekf_vs_reference"].add(s.name, errs)
        errs = {}
        for kind in ("merwe", "julier", "ckf", "ckf_redraw"):
            tor = run_nonlinear(s, kind, tnl, torch.float64)
            errs |= {f"{kind}_{k}": relative_error(tor[k], ours[kind][k]) for k in keys}
        rows["torch64_sigma_vs_reference"].add(s.name, errs)
        # float32: the points with positive weights (Merwe's weights grow as 1/α², and
        # float32 cannot hold their cancellation at the radar's |x| = 2,000).
        errs = {}
        for kind in ("ekf_autodiff", "julier", "ckf"):
            tor = run_nonlinear(s, kind, tnl, torch.float32)
            ref = ours["ekf" if kind == "ekf_autodiff" else kind]
            errs |= {f"{kind}_{k}": relative_error(tor[k], ref[k]) for k in _NL_KEYS}
        scale = max(1.0, _nonlinear_dynamic_range(s, ours["julier"]) / 100)
        # float32 also loses about eps·cond(S) in each solve against S (2 eps cond(S) to first
        # order): 1.3e-4 on a system of cond(S) = 1.3e3 (random 101 of seed 0)
        cond_S = _nonlinear_cond_S(s, ours["ekf"])
        scale *= 1.0 + 2 * float(np.finfo(np.float32).eps) * cond_S / TOL_TORCH32
        rows["torch32_nonlinear_vs_reference"].add(s.name, errs, scale)
        bar.update(1)
    bar.close()
    n_linear = 0
    for s in linear_systems:
        if n_linear >= n_cases:
            break
        errs = _linear_as_nonlinear(s)
        if errs is not None:
            well = max_cond_S(s, _run_ours(s)) < WELL_CONDITIONED
            rows["linear_through_nonlinear" if well else "linear_through_nonlinear_ill"].add(
                s.name, errs
            )
            n_linear += 1
    reports = {name: c.report() for name, c in rows.items()}
    reports["gradcheck_nonlinear"] = gradcheck_nonlinear(seed)
    return {"cases": len(systems), "tags": tags, "comparisons": reports}
