"""Tests of kalmanbc.evaluation.reproduce and `kalmanbc reproduce`: a tiny end-to-end run
through the CLI, resumability, the aggregation across trials and the results.md tables."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from kalmanbc.calibration.metrics import calibration_bins
from kalmanbc.cli import main
from kalmanbc.evaluation.confidence import chosen_label
from kalmanbc.evaluation.reproduce import (
    ALL_SETTINGS,
    MODELS,
    OPTIONAL_SETTINGS,
    QUICK,
    SETTINGS,
    load_setting,
    scale_from,
)
from kalmanbc.evaluation.reproduce.aggregation import check_targets, decided, mean_se, pool_bins
from kalmanbc.evaluation.reproduce.report import (
    NOT_RECORDED,
    deployed_calibrator,
    render_markdown,
    results_summary,
)
from kalmanbc.evaluation.reproduce.settings import HARD_SETTING
from kalmanbc.policies import make_policy

TINY = [
    "--settings", "cartpole-v0",
    "--trials", "2",
    "--train-episodes", "4",
    "--test-episodes", "2",
    "--online-episodes", "3",
    "--epochs", "1",
    "--quiet",
]  # fmt: skip


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`kalmanbc reproduce` at its smallest: CartPole-v0, 3 models x 2 trials, 1 epoch."""
    out = tmp_path_factory.mktemp("reproduce") / "out"
    assert main(["reproduce", "--out", str(out), "--workers", "1", *TINY]) == 0
    return out


def _mtimes(out: Path) -> dict[str, int]:
    return {
        str(p.relative_to(out)): p.stat().st_mtime_ns
        for p in out.rglob("*")
        if p.suffix in (".npz", ".pt") or p.name in ("eval.json", "result.json")
    }


@pytest.mark.slow
def test_tiny_run_writes_every_output(tiny: Path) -> None:
    res = json.loads((tiny / "results.json").read_text())
    md = (tiny / "results.md").read_text()
    assert res["scale"]["trials"] == 2 and res["scale"]["max_epochs"] == 1
    models = res["settings"]["cartpole-v0"]["models"]
    assert set(models) == set(MODELS)
    for m in MODELS:
        for k in range(2):
            run = tiny / "runs" / "cartpole-v0" / m / f"trial{k}"
            assert (run / "best.pt").is_file() and (run / "eval.json").is_file()
            cfg = json.loads((run / "config.json").read_text())
            assert cfg["train"]["seed"] == k and cfg["train"]["epochs"] == 1  # trial = seed
    for kind in ("reliability", "learning_curves", "returns", "risk_coverage"):
        assert res["plots"][kind]
        for name in res["plots"][kind]:
            assert (tiny / "plots" / name).stat().st_size > 1000
            assert f"plots/{name}" in md
    # the thesis's row beside ours, with the thesis's ± 00
    assert "| CartPole-v0 | FF | 0.9516 ± 00 |" in md
    assert "| CartPole-v0 | LSTM | 0.9392 ± 00 |" in md
    assert "Acrobot-v1 DKF >= -100 per episode | n/a | -100 | not run |" in md
    # the headline table and the closing summary give the deployed calibrator's ECE, named
    assert "| ECE raw (ours) | ECE deployed (ours) | Deployed calibrator (ours) |" in md
    dkf = models["dkf"]
    name, ece = deployed_calibrator(dkf)
    assert name == chosen_label(dkf["offline"]["confidence"]["chosen"])
    assert f"| {_fmt(ece)} | {name} |" in md
    summary = results_summary(res)
    assert f"deployed {_fmt(ece)} ({name})" in summary and " -> " not in summary


@pytest.mark.slow
def test_figures_are_mean_and_standard_error_across_trials(tiny: Path) -> None:
    res = json.loads((tiny / "results.json").read_text())
    dkf = res["settings"]["cartpole-v0"]["models"]["dkf"]
    evals = [
        json.loads((tiny / "runs" / "cartpole-v0" / "dkf" / f"trial{k}" / "eval.json").read_text())
        for k in range(2)
    ]
    acc = [e["offline"]["raw"]["accuracy"] for e in evals]
    assert dkf["offline"]["raw"]["accuracy"]["mean"] == pytest.approx(np.mean(acc))
    assert dkf["offline"]["raw"]["accuracy"]["se"] == pytest.approx(np.std(acc, ddof=1) / 2**0.5)
    per_ep = [e["online"]["window"]["mean_return"] for e in evals]
    on = dkf["online"]["window"]
    assert on["per_episode"]["values"] == pytest.approx(per_ep)
    assert on["n_episodes_per_trial"] == 3
    # the same online episodes for every trial and model (a paired comparison)
    seeds = {tuple(e["online"]["window"]["episode_seeds"]) for e in evals}
    assert len(seeds) == 1


@pytest.mark.slow
def test_rerun_skips_finished_work_and_redoes_only_what_is_missing(tiny: Path) -> None:
    before = _mtimes(tiny)
    assert main(["reproduce", "--out", str(tiny), "--workers", "1", *TINY]) == 0
    assert _mtimes(tiny) == before  # nothing saved was redone
    timings = json.loads((tiny / "timings.json").read_text())
    last = timings[-1]["stages"]
    assert [last[s]["tasks_run"] for s in ("collect", "train", "evaluate")] == [0, 0, 0]
    assert last["train"]["tasks_skipped"] == 6
    # lose one evaluation and one finished training's summary (as if killed before writing
    # them): the rerun, in a process pool this time, redoes exactly those
    run = tiny / "runs" / "cartpole-v0" / "lstm" / "trial1"
    (run / "eval.json").unlink()
    (run / "result.json").unlink()
    best = (run / "best.pt").stat().st_mtime_ns
    assert main(["reproduce", "--out", str(tiny), "--workers", "2", *TINY]) == 0
    last = json.loads((tiny / "timings.json").read_text())[-1]["stages"]
    assert [last[s]["tasks_run"] for s in ("collect", "train", "evaluate")] == [0, 1, 1]
    assert (run / "eval.json").is_file() and (run / "result.json").is_file()
    assert (run / "best.pt").stat().st_mtime_ns == best  # resumed, not retrained


@pytest.mark.slow
def test_a_failed_session_is_recorded_in_the_timings(
    tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    from kalmanbc.evaluation.reproduce import pipeline

    out = tmp_path / "out"
    shutil.copytree(tiny, out)
    (out / "runs" / "cartpole-v0" / "ff" / "trial0" / "eval.json").unlink()

    def broken(spec):
        raise ValueError("simulated failure\nsecond line")

    monkeypatch.setattr(pipeline, "_evaluate_task", broken)
    n_before = len(json.loads((out / "timings.json").read_text()))
    assert main(["reproduce", "--out", str(out), "--workers", "1", *TINY]) != 0
    timings = json.loads((out / "timings.json").read_text())
    assert len(timings) == n_before + 1
    last = timings[-1]
    assert "simulated failure" in last["error"] and "second line" not in last["error"]
    assert last["stages"]["evaluate"]["failed"] and last["stages"]["evaluate"]["tasks_run"] == 1
    assert "report" not in last["stages"] and last["wall_s"] >= 0
    # the next session finishes the work and the table marks the failed one
    monkeypatch.undo()
    assert main(["reproduce", "--out", str(out), "--workers", "1", *TINY]) == 0
    md = (out / "results.md").read_text()
    assert "(1 / 5, failed)" in md


@pytest.mark.slow
def test_a_different_scale_in_the_same_directory_is_refused(
    tiny: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a if a != "4" else "5" for a in TINY]  # --train-episodes 5
    assert main(["reproduce", "--out", str(tiny), "--workers", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert "cartpole-v0_train.npz" in err and "another --out" in err


def _fmt(ms: dict) -> str:
    """A mean ± SE as the report writes it."""
    return f"{ms['mean']:.4f} ± {ms['se']:.4f}"


COMMITTED = Path(__file__).resolve().parents[1] / "validation" / "reproduce" / "results.json"


def test_headline_ece_is_the_deployed_calibrators_or_says_it_is_not_recorded() -> None:
    """The committed reproduction: the masked CartPole DKF deploys isotonic, whose test ECE is far
    below the temperature-scaled one; the closing summary and Table 4.4 give that one, named,
    and an evaluation without a calibrator selection says so instead of substituting another
    figure."""
    res = json.loads(COMMITTED.read_text())
    dkf = res["settings"]["cartpole-v1-masked"]["models"]["dkf"]
    chosen, scaled = dkf["offline"]["confidence"]["chosen_ece"], dkf["offline"]["scaled"]["ece"]
    assert chosen["mean"] < scaled["mean"] / 5
    line = next(ln for ln in results_summary(res).splitlines() if "masked " in ln and "DKF" in ln)
    assert f"deployed {_fmt(chosen)} (isotonic)" in line and _fmt(scaled) not in line
    v0 = res["settings"]["cartpole-v0"]["models"]["dkf"]
    md = render_markdown(res)
    assert f"| {_fmt(v0['offline']['confidence']['chosen_ece'])} | isotonic |" in md
    v0["offline"]["confidence"] = None  # an evaluation that recorded no calibrator selection
    assert deployed_calibrator(v0) == (NOT_RECORDED, None)
    row = next(
        ln for ln in render_markdown(res).splitlines() if ln.startswith("| CartPole-v0 | DKF")
    )
    assert f"| {NOT_RECORDED} | {NOT_RECORDED} |" in row
    assert _fmt(v0["offline"]["scaled"]["ece"]) not in row
    line = next(
        ln
        for ln in results_summary(res).splitlines()
        if ln.startswith("cartpole-v0 ") and "DKF" in ln
    )
    assert f"deployed {NOT_RECORDED}" in line


def test_bad_arguments() -> None:
    with pytest.raises(SystemExit):
        main(["reproduce", "--settings", "pong"])
    with pytest.raises(ValueError, match="trials"):
        scale_from(False, trials=0)
    assert scale_from(True) == QUICK and scale_from(True, trials=5).trials == 5


@pytest.mark.slow
def test_quick_trains_the_configured_models() -> None:
    """--quick runs the shipped configurations on less data: every model of every setting
    trains its configured epochs (a cap changed the models, and the ranking with them); an
    explicit --epochs still caps them."""
    from kalmanbc.evaluation.reproduce.pipeline import _train_config
    from kalmanbc.evaluation.reproduce.settings import ALL_SETTINGS, load_setting

    for name in ALL_SETTINGS:
        for model, mcfg in load_setting(name)["models"].items():
            train = dict(mcfg.get("train") or {})
            assert _train_config(mcfg, 3, QUICK) == {**train, "seed": 3}, (name, model)
            capped = _train_config(mcfg, 3, scale_from(True, max_epochs=2))
            assert capped["epochs"] == min(int(train.get("epochs", 20)), 2)


def test_pooled_bins_equal_the_bins_of_the_pooled_predictions() -> None:
    rng = np.random.default_rng(0)
    c1, c2 = rng.uniform(0.5, 1.0, 200), rng.uniform(0.5, 1.0, 50)
    ok1, ok2 = rng.random(200) < c1, rng.random(50) < c2
    pooled = pool_bins([calibration_bins(c1, ok1).to_dict(), calibration_bins(c2, ok2).to_dict()])
    direct = calibration_bins(np.r_[c1, c2], np.r_[ok1, ok2]).to_dict()
    assert pooled["count"] == direct["count"]
    for key in ("confidence", "accuracy"):
        np.testing.assert_allclose(
            [np.nan if v is None else v for v in pooled[key]],
            [np.nan if v is None else v for v in direct[key]],
        )


def test_mean_se() -> None:
    ms = mean_se([1.0, 2.0, 3.0, None])
    assert ms["mean"] == 2.0 and ms["n"] == 3 and ms["se"] == pytest.approx(1 / 3**0.5)
    assert mean_se([None])["mean"] is None


def _fake_results(per_episode: dict[tuple[str, str], float], ece: float) -> dict:
    def model(v: float) -> dict:
        return {
            "primary_mode": "window",
            "online": {"window": {"per_episode": {"mean": v, "se": 0.0, "values": [v]}}},
            "offline": {"scaled": {"ece": {"mean": ece}}},
        }

    settings: dict = {}
    for (s, m), v in per_episode.items():
        settings.setdefault(s, {"models": {}})["models"][m] = model(v)
    return {"settings": settings}


def test_targets() -> None:
    good = {("cartpole-v0", m): 200.0 for m in MODELS}
    good |= {("acrobot-v1", "ff"): -90.0, ("acrobot-v1", "dkf"): -80.0}
    good |= {("cartpole-v1-masked", "dkf"): 450.0}
    good |= {("cartpole-v1-masked-noise", "ff"): 30.0, ("cartpole-v1-masked-noise", "dkf"): 91.0}
    t = {x["target"]: x["met"] for x in check_targets(_fake_results(good, 0.01))}
    # the thesis's 5 return targets, one ECE target per model present, Acrobot's DKF against the
    # FF within their SE, and four targets of the masked DKF (490, SE, worst seed; no LSTM here)
    assert t.pop("masked CartPole-v1: DKF >= 490 per episode") is False
    assert t.pop("masked CartPole-v1, noise 0.005: DKF >= 490 per episode") is False
    assert t.pop("masked CartPole-v1: DKF worst seed >= 450") is True
    assert t.pop("masked CartPole-v1, noise 0.005: DKF worst seed >= 450") is False
    assert all(t.values()) and len(t) == 8 + 2 + len(good)
    bad = dict(good)
    bad[("cartpole-v0", "lstm")] = 198.9
    bad[("cartpole-v1-masked-noise", "dkf")] = 89.0  # < 3 x 30
    t = {x["target"]: x["met"] for x in check_targets(_fake_results(bad, 0.03))}
    assert t["CartPole-v0 LSTM >= 199 per episode"] is False
    assert t["CartPole-v0 FF >= 199 per episode"] is True
    assert t["masked CartPole-v1, noise 0.005: DKF >= 3 x FF per episode"] is False
    assert t["acrobot-v1 DKF ECE after temperature scaling < 0.02"] is False


def test_targets_of_the_masked_dkf_and_its_deployments() -> None:
    res = _fake_results(
        {
            ("cartpole-v1-masked", "dkf"): 495.0,
            ("cartpole-v1-masked", "lstm"): 499.0,
            ("acrobot-v1", "ff"): -80.0,
            ("acrobot-v1", "dkf"): -81.0,
        },
        0.01,
    )
    masked = res["settings"]["cartpole-v1-masked"]["models"]
    masked["dkf"]["online"]["window"]["per_episode"] |= {"se": 3.0, "values": [460.0, 500.0]}
    masked["lstm"]["online"]["window"]["per_episode"]["se"] = 0.5
    masked["dkf"]["online"]["stream"] = {"per_episode": {"mean": 492.5, "se": 2.0}}
    acro = res["settings"]["acrobot-v1"]["models"]
    acro["ff"]["online"]["window"]["per_episode"]["se"] = 0.4
    acro["dkf"]["online"]["window"]["per_episode"]["se"] = 0.5
    t = {x["target"]: x for x in check_targets(res)}
    assert t["masked CartPole-v1: DKF >= 490 per episode"]["met"] is True
    assert t["masked CartPole-v1: DKF standard error <= 5"]["met"] is True
    assert t["masked CartPole-v1: DKF worst seed >= 450"]["value"] == 460.0
    # 495 against 499 - (0.5 + 3): not within the combined SE
    lstm = t["masked CartPole-v1: DKF no worse than the LSTM (beyond their combined SE)"]
    assert lstm["bound"] == pytest.approx(495.5) and lstm["met"] is False
    # -81 against -80 - (0.4 + 0.5) = -80.9: beyond
    assert t["Acrobot-v1 DKF no worse than the FF (beyond their combined SE)"]["met"] is False
    stream = t["cartpole-v1-masked DKF streamed within one SE of (or above) its window mode"]
    assert stream["met"] is False and stream["bound"] == pytest.approx(493.0)
    masked["dkf"]["online"]["stream"]["per_episode"]["mean"] = 493.5
    t = {x["target"]: x for x in check_targets(res)}
    assert t["cartpole-v1-masked DKF streamed within one SE of (or above) its window mode"]["met"]


def test_a_target_within_two_standard_errors_of_its_bound_is_undecided() -> None:
    res = _fake_results({("cartpole-v1-masked", "dkf"): 480.0}, 0.01)
    masked = res["settings"]["cartpole-v1-masked"]["models"]
    masked["dkf"]["online"]["window"]["per_episode"] |= {"se": 6.0, "values": [474.0, 486.0]}
    masked["dkf"]["online"]["stream"] = {"per_episode": {"mean": 470.0, "se": 3.0}}
    t = {x["target"]: x for x in check_targets(res)}
    at490 = t["masked CartPole-v1: DKF >= 490 per episode"]
    # 480 is 10 below 490 with SE 6: within 2 SE, so the two trials cannot decide it
    assert at490["met"] is False and at490["se"] == pytest.approx(6.0)
    assert at490["decided"] is False
    # 80 above 400 is 13 SE: decided
    assert t["masked CartPole-v1 DKF >= 400 per episode"]["decided"] is True
    stream = t["cartpole-v1-masked DKF streamed within one SE of (or above) its window mode"]
    # 470 against 480 - 3: the difference's SE is hypot(3, 6)
    assert stream["se"] == pytest.approx(np.hypot(3.0, 6.0))
    assert stream["met"] is False and stream["decided"] is False
    masked["dkf"]["online"]["window"]["per_episode"] |= {"mean": 500.0, "se": 1.0}
    stream = {x["target"]: x for x in check_targets(res)}[stream["target"]]
    assert stream["met"] is False and stream["decided"] is True  # 27 below, SE 3.2
    # a worst seed or a count has no standard error: its verdict is decided
    assert t["masked CartPole-v1: DKF worst seed >= 450"]["se"] is None
    assert t["masked CartPole-v1: DKF worst seed >= 450"]["decided"] is True
    assert decided(None, 1.0, 0.5) is None and decided(1.0, 1.0, 0.0) is True


@pytest.mark.slow
def test_markdown_rows_follow_the_results(tiny: Path) -> None:
    res = json.loads((tiny / "results.json").read_text())
    ff = res["settings"]["cartpole-v0"]["models"]["ff"]
    ff["offline"]["raw"]["accuracy"] |= {"mean": 0.98765, "se": 0.00123}
    ff["online"]["window"]["per_episode"] |= {"mean": 199.5, "se": 0.25}
    ff["online"]["window"]["cumulative_reward"] |= {"mean": 199500.0, "se": 250.0}
    md = render_markdown(res)
    row = next(line for line in md.splitlines() if line.startswith("| CartPole-v0 | FF |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2:4] == ["0.9516 ± 00", "0.9877 ± 0.0012"]
    assert cells[8:] == ["196460", "199500 ± 250", "196.46 ± 0.135", "199.50 ± 0.25"]
    assert "CartPole-v0 FF: online 199.50 per episode against the thesis's 196.46 (+3.04)" in md
    assert "## Table 4.4, the thesis beside ours" in md
    # A run without a setting of the thesis's table has no Table 4.4 section.
    res["settings"] = {"other-setting": res["settings"]["cartpole-v0"]}
    md = render_markdown(res)
    assert "## Table 4.4" not in md and "Where they differ" not in md
    assert "\n## Every setting, every figure" in md


@pytest.mark.parametrize("setting", ALL_SETTINGS)
def test_packaged_configs_build_their_policies(setting: str) -> None:
    cfg = load_setting(setting)
    obs_dim, n_actions, dt = {
        "Acrobot-v1": (6, 3, 0.2),
        "LunarLander-v3": (8, 4, 0.02),
    }.get(cfg["env_id"], (4, 2, 0.02))
    for m in MODELS:
        args = dict(cfg["models"][m]["policy_args"])
        if m == "dkf":
            args["dt"] = dt
        make_policy(m, obs_dim, n_actions, **args)
    assert set(cfg["seeds"]) == {"train", "test", "online"}
    assert len({cfg["seeds"]["train"], cfg["seeds"]["test"], cfg["seeds"]["online"]}) == 3
    assert os.path.basename(cfg["name"]) == setting


def test_targets_of_the_calibrators_the_probe_and_the_harder_level() -> None:
    res = _fake_results(
        {
            ("cartpole-v1-masked", "dkf"): 500.0,
            (HARD_SETTING, "dkf"): 260.0,
            (HARD_SETTING, "lstm"): 240.0,
        },
        0.05,  # the global temperature's ECE: above 0.02
    )
    res["settings"][HARD_SETTING]["title"] = "harder level"

    def cal(nll: float) -> dict:
        return {"nll": {"mean": nll}}

    dkf = res["settings"]["cartpole-v1-masked"]["models"]["dkf"]
    dkf["offline"]["confidence"] = {
        "chosen_ece": {"mean": 0.004},
        "calibrators": {
            "temperature": cal(0.33),
            "uncertainty:logdet_P": cal(0.34),
            "uncertainty:trace_P": cal(0.329),
        },
        "probe_r2": {"cart velocity": {"mean": 0.95}, "s3": {"mean": 0.89}},
    }
    hard = res["settings"][HARD_SETTING]["models"]
    hard["dkf"]["online"]["window"]["per_episode"]["se"] = 6.0
    hard["lstm"]["online"]["window"]["per_episode"]["se"] = 8.0
    t = {x["target"]: x for x in check_targets(res)}
    # the chosen calibrator's ECE where there is a confidence report, the temperature's elsewhere
    assert t["cartpole-v1-masked DKF ECE after its calibrator < 0.02"]["met"] is True
    assert t[f"{HARD_SETTING} DKF ECE after temperature scaling < 0.02"]["met"] is False
    # the better of the two filter-based calibrators against the global temperature
    filt = t["cartpole-v1-masked DKF filter-based calibrator NLL <= the global temperature's"]
    assert filt["value"] == 0.329 and filt["met"] is True
    # 260 against 240 + 2 sqrt(6² + 8²) = 260: not above
    above = t["harder level: DKF above the LSTM by more than 2 SE of the difference"]
    assert above["bound"] == pytest.approx(260.0) and above["met"] is False
    assert t["masked CartPole-v1 DKF probe R² of the cart velocity (s1) >= 0.9"]["met"] is True
    assert (
        t["masked CartPole-v1 DKF probe R² of the pole angular velocity (s3) >= 0.9"]["met"]
        is False
    )
    hard["dkf"]["online"]["window"]["per_episode"]["mean"] = 260.5
    t = {x["target"]: x for x in check_targets(res)}
    assert t["harder level: DKF above the LSTM by more than 2 SE of the difference"]["met"] is True


def test_targets_of_the_optional_lunarlander_setting() -> None:
    lunar = OPTIONAL_SETTINGS[0]
    res = _fake_results({(lunar, "ff"): 20.0, (lunar, "lstm"): 150.0, (lunar, "dkf"): 140.0}, 0.01)
    res["settings"][lunar]["title"] = "lunar"
    for m, se in (("ff", 10.0), ("lstm", 6.0), ("dkf", 8.0)):
        res["settings"][lunar]["models"][m]["online"]["window"]["per_episode"]["se"] = se
    t = {x["target"]: x for x in check_targets(res)}
    # 140 against 20 + 2 sqrt(8² + 10²): above; 140 against 150 - (6 + 8): no worse
    wide = t["lunar: DKF above the FF by more than 2 SE of the difference"]
    assert wide["bound"] == pytest.approx(20.0 + 2.0 * np.hypot(8.0, 10.0)) and wide["met"]
    assert t["lunar: DKF no worse than the LSTM (beyond their combined SE)"]["met"] is True
    res["settings"][lunar]["models"]["dkf"]["online"]["window"]["per_episode"]["mean"] = 135.0
    t = {x["target"]: x for x in check_targets(res)}
    assert t["lunar: DKF no worse than the LSTM (beyond their combined SE)"]["met"] is False
    # the default run has no such setting, and so no such target
    assert not [x for x in check_targets(_fake_results({}, 0.01)) if "lunar" in x["target"]]


def test_optional_settings_run_only_when_named() -> None:
    assert set(OPTIONAL_SETTINGS).isdisjoint(SETTINGS)
    assert ALL_SETTINGS == SETTINGS + OPTIONAL_SETTINGS
    with pytest.raises(ValueError, match="setting must be one of"):
        load_setting("lunarlander-v2")


def test_the_primary_mode_is_the_configured_deployment_not_the_first_key() -> None:
    from kalmanbc.evaluation.reproduce.aggregation import _primary_mode

    # eval.json is written with sorted keys: "stream" comes before "window"
    ev = {"offline": {"mode": "window"}, "online": {"stream": {}, "window": {}}}
    assert _primary_mode(ev) == "window"
    ev["offline"]["mode"] = "stream"
    assert _primary_mode(ev) == "stream"
    assert _primary_mode({"offline": {}, "online": {"window": {}}}) == "window"
