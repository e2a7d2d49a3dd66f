"""Tests of kalmanbc.calibration against closed-form optima and brute-force grids.

The closed form: binary logits (0, d) for every decision, of which a share q is right (label 1).
The NLL-optimal calibrated probability of class 1 is then q, so sigmoid(d / T) = q and
T* = d / log(q / (1 - q)).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.special import log_softmax, softmax

from kalmanbc import calibration as cal
from kalmanbc.calibration import selection
from kalmanbc.calibration.metrics import negative_log_likelihood


def _group(d: float, right: int, wrong: int) -> tuple[np.ndarray, np.ndarray]:
    """``right + wrong`` binary decisions with logits (0, d), label 1 for the right ones."""
    z = np.tile([0.0, d], (right + wrong, 1))
    y = np.array([1] * right + [0] * wrong)
    return z, y


def _t_star(d: float, q: float) -> float:
    return d / math.log(q / (1 - q))


def _random_case(seed: int, n: int, k: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Logits, labels drawn with temperature exp(0.3 + 0.5 u), and u ~ N(0, 1) (N,)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, k)) * 2.0
    u = rng.normal(size=n)
    p = softmax(z / np.exp(0.3 + 0.5 * u)[:, None], axis=1)
    y = (rng.random(n)[:, None] > np.cumsum(p, axis=1)).sum(axis=1)
    return z, np.minimum(y, k - 1), u


# --------------------------------------------------------------------------- each calibrator
def test_identity_changes_nothing() -> None:
    z, y = _group(2.0, 3, 1)
    c = cal.IdentityCalibrator.fit(z, y)
    np.testing.assert_array_equal(c(z), z)
    assert c.nll(z, y) == pytest.approx(negative_log_likelihood(z, y), abs=1e-15)


def test_global_temperature_closed_form() -> None:
    z, y = _group(2.0, 3, 1)
    c = cal.TemperatureCalibrator.fit(z, y)
    assert c.temperature == pytest.approx(2 / math.log(3), rel=1e-5)  # 1.8205
    np.testing.assert_allclose(softmax(c(z), axis=1)[:, 1], 0.75, rtol=1e-6)


def test_position_temperatures_closed_form_and_small_bucket_fallback() -> None:
    # L = 2: bucket t = 0 (4 decisions, q = 3/4), bucket t = 1 (2 decisions, below min_count 4:
    # the global temperature), bucket t >= 2 (t = 2 and 5; 10 decisions, q = 9/10).
    z0, y0 = _group(2.0, 3, 1)
    z1, y1 = _group(2.0, 1, 1)
    z2, y2 = _group(2.0, 9, 1)
    z, y = np.concatenate([z0, z1, z2]), np.concatenate([y0, y1, y2])
    t = np.array([0] * 4 + [1] * 2 + [2] * 5 + [5] * 5)
    c = cal.PositionCalibrator.fit(z, y, {"t": t}, n_positions=2, min_count=4)
    t_global = _t_star(2.0, 13 / 16)  # every decision pooled: 13 of 16 right
    np.testing.assert_allclose(
        c.temperatures_, [_t_star(2.0, 0.75), t_global, _t_star(2.0, 0.9)], rtol=1e-5
    )
    assert c.fallback == [False, True, False]
    assert c.counts == [4, 2, 10]
    assert c.global_temperature == pytest.approx(t_global, rel=1e-5)
    assert c.n_parameters == 3
    # Steps past the fitted range fall in the last bucket.
    T = c.temperatures({"t": np.array([0, 1, 2, 100])}, 4)
    np.testing.assert_allclose(T, np.array(c.temperatures_)[[0, 1, 2, 2]])


def test_uncertainty_two_levels_equals_one_temperature_per_level() -> None:
    # u takes two values with equal counts: standardised to -1 and +1, so exp(a -+ b) can match
    # each level's closed-form temperature exactly.
    za, ya = _group(2.0, 6, 2)  # q = 3/4 at f = 3
    zb, yb = _group(2.0, 7, 1)  # q = 7/8 at f = 7
    z, y = np.concatenate([za, zb]), np.concatenate([ya, yb])
    f = np.array([3.0] * 8 + [7.0] * 8)
    ta, tb = _t_star(2.0, 0.75), _t_star(2.0, 7 / 8)
    for name, values in (("logdet_S", f), ("trace_P", np.exp(f))):
        c = cal.UncertaintyCalibrator.fit(z, y, {name: values}, name)
        assert c.transform == ("identity" if name == "logdet_S" else "log")
        assert (c.mean, c.std) == pytest.approx((5.0, 2.0))
        assert c.a == pytest.approx((math.log(ta) + math.log(tb)) / 2, abs=1e-5)
        assert c.b == pytest.approx((math.log(tb) - math.log(ta)) / 2, abs=1e-5)  # -0.286
        np.testing.assert_allclose(c.temperatures({name: values}, 16)[[0, 8]], [ta, tb], rtol=1e-4)


def test_uncertainty_matches_a_brute_force_grid() -> None:
    z, y, u = _random_case(0, 400)
    c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": u}, "logdet_S")
    us = (u - u.mean()) / u.std()
    grid_a = np.arange(-0.2, 0.8 + 1e-9, 0.01)  # around the generating (0.3, 0.5)
    grid = np.arange(0.0, 1.0 + 1e-9, 0.01)
    rows = np.arange(len(y))

    def nll_over_b(a: float) -> np.ndarray:  # NLL at (a, b) for every b of the grid
        logp = log_softmax(z / np.exp(a + grid[:, None] * us)[..., None], axis=-1)
        return -logp[:, rows, y].mean(axis=1)

    nll = np.array([nll_over_b(a) for a in grid_a])
    ia, ib = np.unravel_index(np.argmin(nll), nll.shape)
    assert 0 < ia < len(grid_a) - 1 and 0 < ib < len(grid) - 1  # inside the grid
    assert abs(c.a - grid_a[ia]) <= 0.011 and abs(c.b - grid[ib]) <= 0.011
    assert c.nll(z, y, {"logdet_S": u}) <= nll.min() + 1e-12
    # The data were drawn with a temperature that grows with u: the fitted slope is positive.
    assert c.b > 0.2


def test_uncertainty_constant_feature_is_the_global_temperature() -> None:
    z, y = _group(2.0, 3, 1)
    c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": np.full(4, 1.5)}, "logdet_S")
    assert c.b == 0.0
    assert math.exp(c.a) == pytest.approx(2 / math.log(3), rel=1e-5)


def test_uncertainty_clips_to_the_validation_range() -> None:
    z, y, u = _random_case(1, 200)
    c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": u}, "logdet_S")
    T = c.temperatures({"logdet_S": np.array([u.max(), u.max() + 100.0, u.min() - 100.0])}, 3)
    assert T[0] == pytest.approx(T[1], rel=1e-12)
    assert T[2] == pytest.approx(math.exp(c.a + c.b * c.u_min), rel=1e-12)


def test_calibration_keeps_the_argmax_and_torch_in_torch_out() -> None:
    z, y, u = _random_case(2, 50)
    c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": u}, "logdet_S")
    out = c(torch.tensor(z, dtype=torch.float32), {"logdet_S": torch.tensor(u)})
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), c(z, {"logdet_S": u}), rtol=1e-6)
    np.testing.assert_array_equal(out.argmax(1).numpy(), z.argmax(1))


# --------------------------------------------------------------------------- selection
def _episodes_case(seed: int, structured: bool) -> tuple[np.ndarray, ...]:
    """60 episodes of 30 steps; the temperature grows with the step when ``structured``."""
    rng = np.random.default_rng(seed)
    n_ep, T = 60, 30
    t = np.tile(np.arange(T), n_ep)
    ep = np.repeat(np.arange(n_ep), T)
    z = rng.normal(size=(n_ep * T, 2)) * 3.0
    temp = np.where(t < 4, 4.0, 1.0) if structured else np.full(len(t), 2.0)
    p = softmax(z / temp[:, None], axis=1)
    y = (rng.random(len(t)) > p[:, 0]).astype(np.int64)
    return z, y, t, ep


def test_select_picks_the_position_calibrator_where_position_matters() -> None:
    z, y, t, ep = _episodes_case(0, structured=True)
    sel = cal.select_calibrator(z, y, {"t": t}, n_positions=8, episodes=ep, min_count=20)
    assert sel.criterion == "cv_nll" and sel.n_folds == 3
    assert list(sel.figures) == ["raw", "temperature", "position", "isotonic"]
    assert sel.best == "position"
    cv = {k: v["cv_nll"] for k, v in sel.figures.items()}
    assert cv["position"] < cv["temperature"] < cv["raw"]
    assert sel.calibrator is sel.calibrators["position"]
    json.dumps(sel.to_dict())  # JSON-ready


def test_select_by_cross_validation_prefers_the_simpler_calibrator_without_structure() -> None:
    picks = []
    for seed in range(6):
        z, y, t, ep = _episodes_case(seed, structured=False)
        rng = np.random.default_rng(5)
        feats = {"t": t, "logdet_S": rng.normal(size=len(t))}  # an uninformative feature
        sel = cal.select_calibrator(z, y, feats, n_positions=8, episodes=ep, min_count=20)
        # In-sample, the richer calibrators nest the global temperature and can only be better...
        nll = {k: v["nll"] for k, v in sel.figures.items()}
        assert nll["position"] <= nll["temperature"] + 1e-12
        assert nll["uncertainty:logdet_S"] <= nll["temperature"] + 1e-12
        picks.append(sel.best)
    # ...but out of fold, with the one-standard-error rule, the extra parameters rarely pay (a
    # feature of pure noise still correlates with the labels by chance in some samples).
    assert picks.count("temperature") >= 5, picks


@pytest.mark.parametrize("n_episodes, n_folds", [(7, 3), (2, 3)])
def test_cross_validation_folds_are_made_of_whole_episodes(
    n_episodes: int, n_folds: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every fit of the cross-validation is on whole episodes, and the held-out folds (the
    rest) partition the decisions into min(n_folds, #episodes) folds of whole episodes. The
    episodes are interleaved, of unequal lengths and with ids that are not 0..E-1, so that no
    assignment by position or by id can pass."""
    rng = np.random.default_rng(1)
    ids = rng.choice(1000, n_episodes, replace=False)
    ep = rng.permutation(np.repeat(ids, rng.integers(5, 40, n_episodes)))
    n = len(ep)
    z = np.stack([np.zeros(n), np.arange(n) / n], 1)  # logit 1 names the row
    y = rng.integers(0, 2, n)
    fitted_on: list[np.ndarray] = []
    real = selection._fitters

    def fitters(*args: object) -> dict:
        def spy(fit):
            return lambda z, y, f: (
                fitted_on.append(np.rint(z[:, 1] * n).astype(int)) or fit(z, y, f)
            )

        return {k: spy(fit) for k, fit in real(*args).items()}

    monkeypatch.setattr(selection, "_fitters", fitters)
    sel = cal.select_calibrator(z, y, episodes=ep, n_folds=n_folds)
    k = min(n_folds, n_episodes)
    assert sel.n_folds == k
    per_candidate = len(fitted_on) // len(sel.calibrators)
    assert per_candidate == k + 1  # the k folds and the refit on everything
    for i in range(0, len(fitted_on), per_candidate):
        refit, *folds = fitted_on[i : i + per_candidate]
        assert refit.tolist() == list(range(n))
        held_out = []
        for rows in folds:
            train = np.zeros(n, bool)
            train[rows] = True
            assert 0 < train.sum() < n
            for e in ids:  # each episode wholly in the fit or wholly held out
                assert len(set(train[ep == e])) == 1, e
            held_out.append(~train)
        assert (np.sum(held_out, 0) == 1).all()  # the held-out folds partition the decisions


def test_selection_to_dict_names_every_field() -> None:
    """The selection as written into calibrator.json: the choice, the criterion, the folds,
    the notes and every candidate's figures beside its calibrator."""
    z, y, t, ep = _episodes_case(0, structured=True)
    sel = cal.select_calibrator(z, y, {"t": t}, n_positions=8, episodes=ep, min_count=20)
    d = sel.to_dict()
    assert list(d) == ["best", "criterion", "n_folds", "n", "notes", "candidates"]
    assert (d["best"], d["criterion"], d["n_folds"], d["n"]) == ("position", "cv_nll", 3, len(y))
    assert d["notes"] == sel.notes and d["notes"] is not sel.notes
    assert list(d["candidates"]) == list(sel.calibrators)
    for name, c in d["candidates"].items():
        assert c == {**sel.figures[name], "calibrator": sel.calibrators[name].to_dict()}
        assert set(c) == {"nll", "cv_nll", "cv_se", "calibrator"}
    assert json.loads(json.dumps(d)) == d


def test_select_without_episodes_uses_in_sample_nll() -> None:
    z, y = _group(2.0, 3, 1)
    sel = cal.select_calibrator(z, y)
    assert sel.criterion == "nll" and list(sel.figures) == ["raw", "temperature"]
    assert sel.best == "temperature"
    assert sel.figures["temperature"]["cv_nll"] is None


# --------------------------------------------------------------------------- JSON and files
def _all_fitted() -> list[cal.Calibrator]:
    z, y, t, _ep = _episodes_case(0, structured=True)
    u = np.random.default_rng(0).normal(size=len(t))
    return [
        cal.IdentityCalibrator(),
        cal.TemperatureCalibrator.fit(z, y),
        cal.PositionCalibrator.fit(z, y, {"t": t}, 8, min_count=20),
        cal.UncertaintyCalibrator.fit(z, y, {"trace_P": np.exp(u)}, "trace_P"),
    ]


@pytest.mark.parametrize("index", range(4))
def test_json_round_trip(index: int, tmp_path) -> None:
    c = _all_fitted()[index]
    back = cal.calibrator_from_dict(json.loads(json.dumps(c.to_dict())))
    assert type(back) is type(c) and back == c and back.to_dict()["kind"] == c.kind
    z, _y, t, _ep = _episodes_case(3, structured=True)
    feats = {"t": t, "trace_P": np.exp(np.random.default_rng(1).normal(size=len(t)))}
    np.testing.assert_array_equal(back(z, feats), c(z, feats))
    path = cal.save_calibrator(tmp_path / "calibrator.json", c)
    assert cal.load_calibrator(path) == c


# --------------------------------------------------------------------------- errors
def test_the_position_calibrator_names_each_bad_argument() -> None:
    P = cal.PositionCalibrator
    good = P([1.0, 2.0], [0, 3], [True, False], 1.5, 1)  # the smallest: L = 1, an empty bucket
    assert (good.counts, good.min_count, good.n_positions) == ([0, 3], 1, 1)
    for args, message in [
        (([1.0], [1], [False], 1.0), "temperatures: expected L + 1 >= 2 entries (L >= 1 "
                                     "positions), got 1"),
        (([1.0, 1.0], [1], [False, False], 1.0), "counts, fallback: expected 2 entries each "
                                                 "(one per bucket), got 1 and 2"),
        (([1.0, -1.0], [1, 1], [False, False], 1.0), "temperatures: expected a finite number > "
                                                     "0, got -1.0"),
        (([1.0, 1.0], [1, -1], [False, False], 1.0), "counts: expected a non-negative int, got "
                                                     "-1"),
        (([1.0, 1.0], [1, 1], [False, False], 0.0), "global_temperature: expected a finite "
                                                    "number > 0, got 0.0"),
        (([1.0, 1.0], [1, 1], [False, False], 1.0, 0), "min_count: expected a positive int, "
                                                       "got 0"),
    ]:  # fmt: skip
        with pytest.raises(ValueError) as info:
            P(*args)
        assert str(info.value) == message
    # fit: its min_count is checked and kept; buckets no step reaches count 0 and fall back.
    z, y = _group(2.0, 3, 1)
    with pytest.raises(ValueError, match=r"^min_count: expected a positive int, got 0$"):
        P.fit(z, y, {"t": np.zeros(4, int)}, 3, min_count=0)
    c = P.fit(z, y, {"t": np.array([0, 0, 1, 1])}, 3, min_count=1)
    assert (c.counts, c.fallback, c.min_count) == ([2, 2, 0, 0], [False, False, True, True], 1)


def test_the_uncertainty_calibrator_names_each_bad_argument() -> None:
    U = cal.UncertaintyCalibrator
    good = U("trace_P", "log", 0.5, 2.0, -1.0, 1.0, 0.1, 0.2)
    assert good.required_features == ("trace_P",) and good.std == 2.0
    ok = ("f", "identity", 0.0, 1.0, 0.0, 1.0, 0.0, 0.0)
    for i, bad, message in [
        (0, "", "feature: expected a feature name, got ''"),
        (0, 3, "feature: expected a feature name, got 3"),
        (2, "0", "mean: expected a finite number, got '0'"),
        (4, True, "u_min: expected a finite number, got True"),
        (5, np.inf, "u_max: expected a finite number, got inf"),
        (6, np.nan, "a: expected a finite number, got nan"),
        (7, None, "b: expected a finite number, got None"),
        (4, 2.0, "u_min, u_max: expected u_min <= u_max, got 2.0 > 1.0"),
        (3, 0.0, "std: expected a finite number > 0, got 0.0"),
    ]:
        with pytest.raises(ValueError) as info:
            U(*ok[:i], bad, *ok[i + 1 :])  # type: ignore[arg-type]
        assert str(info.value) == message
    z, y = _group(2.0, 3, 1)
    with pytest.raises(ValueError, match=r"^feature: expected a feature name, got 3$"):
        U.fit(z, y, {"f": np.arange(4.0)}, 3)  # type: ignore[arg-type]


def test_select_calibrator_names_each_bad_argument_and_notes_what_it_left_out() -> None:
    z, y, u = _random_case(0, 60)
    S = selection.select_calibrator
    for kw, message in [
        ({"n_positions": 0}, "n_positions: expected a positive int, got 0"),
        ({"n_folds": 1}, "n_folds: expected an int >= 2, got 1"),
        ({"seed": -1}, "seed: expected a non-negative int, got -1"),
        ({"min_count": 0}, "min_count: expected a positive int, got 0"),
        ({"features": [u]}, "features: expected a mapping of name to (N,) array, got list"),
        ({"episodes": np.zeros(3)}, "episodes: expected shape (60,) to match logits, got (3,)"),
        ({"episodes": [[0], [0, 1]]}, "episodes must be an array, got list"),
    ]:
        with pytest.raises(ValueError) as info:
            S(z, y, **kw)
        assert str(info.value) == message
    # The smallest values pass; a feature other than t may be negative and fractional.
    sel = S(z, y, {"logdet_S": u}, n_positions=1, n_folds=2, seed=0, min_count=1)
    assert sel.notes == [
        "no step feature 't': the position calibrator was not fitted",
        "no cross-validation: the isotonic calibrator was not a candidate",
    ]
    assert "uncertainty:logdet_S" in sel.calibrators and "position" not in sel.calibrators
    assert S(z, y, episodes=np.zeros(60)).notes == [
        "one validation episode: selected by in-sample NLL",
        "no cross-validation: the isotonic calibrator was not a candidate",
    ]
    # The folds are the seed's, 0 by default: the same figures again, others for seed 1.
    episodes = np.arange(60) // 5
    cv = [S(z, y, episodes=episodes, **kw).figures["temperature"]["cv_nll"]
          for kw in ({}, {"seed": 0}, {"seed": 1})]  # fmt: skip
    assert cv[0] == cv[1] != cv[2]
    # The standard error is of each candidate's difference from the lowest: 0 for that one.
    figures = S(z, y, episodes=episodes).figures
    lowest = min(figures, key=lambda k: figures[k]["cv_nll"])
    assert figures[lowest]["cv_se"] == 0.0
    assert all(f["cv_se"] > 0 for k, f in figures.items() if k != lowest)


def test_a_feature_is_checked_by_name_and_the_candidates_come_in_their_order() -> None:
    z, y, u = _random_case(0, 60)
    S = selection.select_calibrator
    for features, message in [
        ({"b": u, "a": u}, "features: expected a feature 'c' of shape (60,), got ['a', 'b']"),
        (None, "features: expected a feature 'c' of shape (60,), got []"),
        ({"c": [[1.0], [1.0, 2.0]]}, "features['c'] must be an array, got list"),
        ({"c": u.astype(str)}, "features['c']: expected real numbers, got dtype <U32"),
    ]:
        with pytest.raises(ValueError) as info:
            cal.UncertaintyCalibrator.fit(z, y, features, "c")
        assert str(info.value) == message
    # float32 is a real feature; the step t enables the position calibrator only with an L, fit
    # with that L and min_count; the uncertainty features named in the docstring come first.
    f = {"aa": np.exp(u).astype(np.float32), "trace_P": np.exp(u), "t": np.arange(60) % 4}
    assert "position" not in S(z, y, f).calibrators
    sel = S(z, y, f, n_positions=2, min_count=3)
    assert (sel.calibrators["position"].n_positions, sel.calibrators["position"].min_count) == (
        2,
        3,
    )
    assert sel.notes == ["no cross-validation: the isotonic calibrator was not a candidate"]
    names = [k for k in sel.calibrators if k.startswith("uncertainty:")]
    assert names == ["uncertainty:trace_P", "uncertainty:aa"]


def test_an_action_of_zero_probability_leaves_the_uncertainty_fit_as_it_is() -> None:
    """A column of -inf logits (exp(β·(-inf)) = 0) changes no NLL and no gradient: the same
    (a, b) as without it, not NaN."""
    z, y, u = _random_case(1, 80)
    with_zero = np.concatenate([z, np.full((80, 1), -np.inf)], axis=1)
    plain = cal.UncertaintyCalibrator.fit(z, y, {"u": u}, "u", "identity")
    extra = cal.UncertaintyCalibrator.fit(with_zero, y, {"u": u}, "u", "identity")
    assert (extra.a, extra.b) == pytest.approx((plain.a, plain.b), rel=1e-9, abs=1e-12)
    assert plain.b != 0.0


def test_a_calibrator_file_with_a_broken_entry_is_named_with_what_it_should_be(tmp_path) -> None:
    path = tmp_path / "calibrator.json"
    selection.save_calibrator(path, cal.TemperatureCalibrator(2.0))
    d = json.loads(path.read_text())
    d["calibrator"] = {"kind": "temperature"}  # its temperature missing
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError) as info:
        selection.load_calibrator(path)
    assert str(info.value) == (
        f"{path}: not a valid calibrator file (calibrator of kind 'temperature': missing field "
        "'temperature')"
    )


def test_argument_errors() -> None:
    z, y = _group(2.0, 3, 1)
    with pytest.raises(ValueError, match=r"logits must have shape \(N, K\)"):
        cal.TemperatureCalibrator.fit(z[:, :1], y)
    with pytest.raises(ValueError, match=r"labels must have shape \(4,\)"):
        cal.TemperatureCalibrator.fit(z, y[:3])
    with pytest.raises(ValueError, match=r"features: expected a feature 't' of shape \(4,\)"):
        cal.PositionCalibrator.fit(z, y, {}, 2)
    with pytest.raises(ValueError, match=r"features\['t'\]: expected shape \(4,\), got \(3,\)"):
        cal.PositionCalibrator.fit(z, y, {"t": np.arange(3)}, 2)
    with pytest.raises(ValueError, match=r"features\['t'\]: expected integer steps >= 0"):
        cal.PositionCalibrator.fit(z, y, {"t": np.array([0, 1, -1, 2])}, 2)
    with pytest.raises(ValueError, match="n_positions: expected a positive int, got 0"):
        cal.PositionCalibrator.fit(z, y, {"t": np.arange(4)}, 0)
    with pytest.raises(ValueError, match=r"features\['logdet_S'\]: expected finite values"):
        cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": np.array([0, 1, np.nan, 2])}, "logdet_S")
    with pytest.raises(ValueError, match=r"features\['trace_P'\]: expected values > 0"):
        cal.UncertaintyCalibrator.fit(z, y, {"trace_P": np.array([0.0, 1, 2, 3])}, "trace_P")
    with pytest.raises(ValueError, match="transform: expected one of"):
        cal.UncertaintyCalibrator.fit(z, y, {"u": np.arange(4.0)}, "u", transform="sqrt")
    with pytest.raises(ValueError, match="temperature: expected a finite number > 0, got -1"):
        cal.TemperatureCalibrator(-1.0)
    with pytest.raises(ValueError, match="calibrator: expected a dict with kind in"):
        cal.calibrator_from_dict({"kind": "histogram"})
    with pytest.raises(ValueError, match="missing field 'temperature'"):
        cal.calibrator_from_dict({"kind": "temperature"})
    with pytest.raises(ValueError, match=r"episodes: expected shape \(4,\)"):
        cal.select_calibrator(z, y, episodes=np.arange(3))
    with pytest.raises(ValueError, match=r"logits: expected shape \(N, A\)"):
        cal.TemperatureCalibrator(1.0)(np.zeros(3))


def test_messages_name_what_was_given(tmp_path) -> None:
    """Each refusal names the argument, what was expected and what was given."""
    c = cal.TemperatureCalibrator(2.0)
    with pytest.raises(ValueError, match=r"^logits: expected shape \(N, A\) .*, got \(0, 2\)$"):
        c(np.zeros((0, 2)))
    assert c(np.zeros((1, 2))).shape == (1, 2)  # one decision is enough
    with pytest.raises(
        ValueError, match=r"^calibrator: expected a dict with kind in .*got 'nope'$"
    ):
        cal.calibrator_from_dict({"kind": "nope"})
    with pytest.raises(ValueError, match=r"got 'list'$"):
        cal.calibrator_from_dict([1])
    with pytest.raises(ValueError, match=r"^calibrator: expected a Calibrator, got str$"):
        cal.save_calibrator(tmp_path / "c.json", "temperature")
    p = tmp_path / "calibrator.json"
    p.write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match=r"file, got format 'something else'$"):
        cal.load_calibrator(p)
    p.write_text(json.dumps({"format": "kalmanbc.calibrator", "format_version": 99}))
    with pytest.raises(ValueError, match=r"calibrator\.json: expected format_version 1, got 99$"):
        cal.load_calibrator(p)
    with pytest.raises(ValueError, match=r"^logits must be an array, got list$"):  # ragged
        c([[0.0, 1.0], [2.0]])


def test_calibrators_equal_by_their_fields_only() -> None:
    """Two calibrators are equal when their dicts are; a calibrator never equals another type."""
    assert cal.TemperatureCalibrator(2.0) == cal.TemperatureCalibrator(2.0)
    assert cal.TemperatureCalibrator(2.0) != cal.TemperatureCalibrator(3.0)
    assert cal.TemperatureCalibrator(1.0) != cal.IdentityCalibrator()
    assert cal.TemperatureCalibrator(2.0) != {"kind": "temperature", "temperature": 2.0}


def test_the_file_holds_the_selection(tmp_path) -> None:
    z, y, t, ep = _episodes_case(0, structured=True)
    sel = cal.select_calibrator(z, y, {"t": t}, n_positions=8, episodes=ep, min_count=20)
    path = cal.save_calibrator(tmp_path / "calibrator.json", sel.calibrator, sel)
    d = json.loads(path.read_text())
    assert d["selection"] == json.loads(json.dumps(sel.to_dict()))
    assert cal.load_calibrator(path) == sel.calibrator
    d = json.loads(cal.save_calibrator(tmp_path / "bare.json", sel.calibrator).read_text())
    assert d["selection"] is None


def test_load_refuses_other_files(tmp_path) -> None:
    p = tmp_path / "calibrator.json"
    p.write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match=r"expected a kalmanbc\.calibrator file"):
        cal.load_calibrator(p)
    p.write_text("{not json")
    with pytest.raises(
        ValueError, match=r"calibrator\.json: not a calibrator file \(not valid JSON"
    ):
        cal.load_calibrator(p)


def test_covariance_features() -> None:
    A = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64)
    f = cal.covariance_features(torch.stack([A, 3 * A]))
    np.testing.assert_allclose(f["logdet_P"].numpy(), np.log([1.75, 9 * 1.75]), rtol=1e-12)
    np.testing.assert_allclose(f["trace_P"].numpy(), [3.0, 9.0], rtol=1e-12)
    with pytest.raises(
        ValueError, match=r"P: expected a tensor shaped \(\.\.\., n, n\), got \(2, 3\)"
    ):
        cal.covariance_features(torch.zeros(2, 3))
    for bad, got in (
        (torch.zeros(3), r"\(3,\)"),
        (np.eye(2), "ndarray"),
    ):  # not a matrix, not torch
        with pytest.raises(ValueError, match=rf"P: expected a tensor shaped .*, got {got}$"):
            cal.covariance_features(bad)
    # float32 in, float64 features out (the deployment's float32 P scores like the offline one)
    f32 = cal.covariance_features(torch.stack([A, 3 * A]).float())
    assert f32["logdet_P"].dtype == f32["trace_P"].dtype == torch.float64
    torch.testing.assert_close(f32["logdet_P"], f["logdet_P"], rtol=1e-6, atol=0)
    # Any batch shape: (2, 3, 4, 4), the last two dimensions square, the others not.
    B = torch.eye(4, dtype=torch.float64).expand(2, 3, 4, 4) * torch.arange(1.0, 4.0)[:, None, None]
    f = cal.covariance_features(B)
    assert f["trace_P"].shape == (2, 3)
    torch.testing.assert_close(f["trace_P"][1], torch.tensor([4.0, 8.0, 12.0], dtype=torch.float64))
    torch.testing.assert_close(f["logdet_P"][0], 4 * torch.log(torch.arange(1.0, 4.0).double()))


def test_zero_probabilities_are_finite_where_the_label_has_mass() -> None:
    # A logit of -inf (a probability of exactly 0) on a class that is never the label.
    z = np.array([[0.0, 2.0, -np.inf]] * 4)
    y = np.array([1, 1, 1, 0])
    c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": np.array([1.0, 2, 3, 4])}, "logdet_S")
    assert np.isfinite([c.a, c.b]).all()
    assert np.isfinite(c.nll(z, y, {"logdet_S": np.array([1.0, 2, 3, 4])}))


def test_covariance_features_floor_a_rounded_negative_eigenvalue() -> None:
    P = torch.tensor([[1.0, 1.0], [1.0, 1.0 - 1e-9]], dtype=torch.float64)  # λ ≈ -5e-10, 2
    f = cal.covariance_features(P, floor=1e-4)
    assert f["logdet_P"].item() == pytest.approx(np.log(1e-4) + np.log(2.0), abs=1e-6)


def test_the_one_standard_error_rule_uses_the_sample_deviation_of_the_paired_difference() -> None:
    """raw's per-decision NLL minus the lowest's is (0.5, 0, 0.5): mean 1/3, sample deviation
    sqrt(1/12), standard error sqrt(1/12) / sqrt(3) = 1/6, so raw (1/3 above) is not chosen."""
    oof = {"raw": np.array([1.0, 2.0, 3.0]), "t": np.array([0.5, 2.0, 2.5])}
    figures = {name: {"cv_nll": float(v.mean())} for name, v in oof.items()}
    assert selection._one_standard_error_choice(oof, figures) == "t"
    assert figures["raw"]["cv_se"] == pytest.approx(1 / 6, rel=1e-12)
    assert figures["t"]["cv_se"] == 0.0
    # A fourth decision at which raw is 0.5 worse: (0.5, 0, 0.5, 0.5), mean 3/8, SE 1/4 / 2.
    oof = {"raw": np.array([1.0, 2.0, 3.0, 1.0]), "t": np.array([0.5, 2.0, 2.5, 0.5])}
    figures = {name: {"cv_nll": float(v.mean())} for name, v in oof.items()}
    assert selection._one_standard_error_choice(oof, figures) == "t"
    assert figures["raw"]["cv_se"] == pytest.approx(0.125, rel=1e-12)
    # Two decisions, the fewest cross-validation gives: (0.5, 1.0), SE sqrt(1/8) / sqrt(2) = 1/4.
    oof = {"raw": np.array([1.0, 3.0]), "t": np.array([0.5, 2.0])}
    figures = {name: {"cv_nll": float(v.mean())} for name, v in oof.items()}
    assert selection._one_standard_error_choice(oof, figures) == "t"
    assert figures["raw"]["cv_se"] == pytest.approx(0.25, rel=1e-12)


def test_a_calibrator_prints_as_its_kind_and_fields() -> None:
    assert (
        repr(cal.TemperatureCalibrator(1.5))
        == "TemperatureCalibrator({'kind': 'temperature', 'temperature': 1.5})"
    )


def test_the_uncertainty_fit_keeps_its_temperature_within_the_bounds() -> None:
    """Every decision right: the NLL falls as T -> 0, and the fit stops at the bound T = 1e-2
    rather than running a to -inf (the slope stays within its own bounds too)."""
    z, y = _group(0.02, 30, 0)  # a gap of 0.02: at T = 1e-2 the NLL is still log(1 + e^-2)
    u = np.random.default_rng(0).standard_normal(30)
    c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": u}, "logdet_S")
    assert c.a == pytest.approx(math.log(1e-2), abs=1e-9)
    assert -5.0 <= c.b <= 5.0
    assert c.temperatures({"logdet_S": u}, 30).min() >= 1e-2 * math.exp(-5.0 * np.abs(c.u_min))


def test_a_feature_is_constant_when_its_spread_is_at_most_1e12_of_its_size() -> None:
    """The slope is fitted only for a feature whose standard deviation is above 1e-12 times
    max(1, |mean|): exactly at it (0 ± 1e-12) and below it at a large mean (1e6 ± 1e-7) the
    feature is constant and b = 0; just above it at a mean of 0 (± 1.5e-12) b is fitted."""
    za, ya = _group(2.0, 6, 2)
    zb, yb = _group(2.0, 7, 1)
    z, y = np.concatenate([za, zb]), np.concatenate([ya, yb])
    sign = np.array([-1.0] * 8 + [1.0] * 8)
    for mean, spread, constant in ((0.0, 1e-12, True), (1e6, 1e-7, True), (0.0, 1.5e-12, False)):
        c = cal.UncertaintyCalibrator.fit(z, y, {"logdet_S": mean + spread * sign}, "logdet_S")
        assert (c.b == 0.0) is constant, (mean, spread)
        if not constant:
            assert abs(c.b) > 0.1  # the two levels' temperatures differ (as in the test above)
