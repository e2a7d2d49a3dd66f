"""Parallel backends: the process pool and Ray give the same results and the same recording,
failure and resume semantics (``kalmanbc tune --backend ray`` on a local 2-CPU Ray instance)."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from kalmanbc.cli import main
from kalmanbc.core.parallel import MissingExtraError, check_backend, run_tasks
from kalmanbc.data import synthetic_dataset


def _square(spec: dict[str, Any]) -> int:
    if spec["x"] < 0:
        raise ValueError(f"negative x {spec['x']}")
    return spec["x"] ** 2


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[Any]:
    """One local Ray instance (2 CPUs, no dashboard) for the module's tests."""
    import ray  # in the [test] extra: where it is missing these tests fail rather than skip

    # The workers import this module's task function by name: put tests/ on their path.
    here = str(Path(__file__).resolve().parent)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        logging_level="WARNING",
        runtime_env={"env_vars": {"PYTHONPATH": here}},
    )
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "d.npz"
    synthetic_dataset([12] * 16, obs_dim=3, n_actions=2, seed=0).save(path)
    return path


def test_process_backend_yields_every_outcome_and_keeps_going() -> None:
    specs = [{"x": 3}, {"x": -1}, {"x": 4}]
    got = {s["x"]: (r, e) for s, r, e in run_tasks(_square, specs, workers=1)}
    assert got[3] == (9, None) and got[4] == (16, None)
    assert got[-1][0] is None and "negative x -1" in str(got[-1][1])
    with pytest.raises(ValueError, match="backend: expected one of"):
        check_backend("dask", 1)
    with pytest.raises(ValueError, match="workers: expected a positive int, got 0"):
        check_backend("process", 0)
    with pytest.raises(ValueError, match="address: only for backend 'ray'"):
        check_backend("process", 1, address="auto")


def test_a_missing_ray_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(MissingExtraError, match=r"kalmanbc\[ray\].*not installed"):
        check_backend("ray", 2)


@pytest.mark.slow
def test_ray_backend_yields_results_and_the_task_error(ray_instance: Any) -> None:
    specs = [{"x": 3}, {"x": -1}, {"x": 4}]
    got = {s["x"]: (r, e) for s, r, e in run_tasks(_square, specs, workers=2, backend="ray")}
    assert got[3] == (9, None) and got[4] == (16, None)
    # the task's own exception, not Ray's wrapper with a traceback
    assert isinstance(got[-1][1], ValueError) and str(got[-1][1]) == "negative x -1"


def _tune(dataset: Path, out: Path, backend: str, workers: int) -> int:
    return main(
        ["tune", str(dataset), "--policy", "lstm", "--lr", "1e-2", "--hidden", "2,4",
         "--seq-len", "2", "--epochs", "1", "--batch-size", "64", "--workers", str(workers),
         "--backend", backend, "--out", str(out), "--quiet", "--json"]
    )  # fmt: skip


def _scores(state: dict[str, Any]) -> dict[str, tuple[float, float]]:
    return {k: (t["val_accuracy"], t["val_loss"]) for k, t in state["trials"].items()}


@pytest.mark.slow
def test_tune_on_ray_scores_as_the_process_backend(
    ray_instance: Any, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _tune(dataset, tmp_path / "p", "process", 1) == 0
    process = json.loads(capsys.readouterr().out)
    assert _tune(dataset, tmp_path / "r", "ray", 2) == 0
    ray_state = json.loads(capsys.readouterr().out)
    assert set(ray_state["trials"]) == {"lr0.01_h2_L2", "lr0.01_h4_L2"}
    assert _scores(ray_state) == _scores(process)  # the same seeds train the same weights
    assert ray_state["failed"] == {} and ray_state["ranking"] == process["ranking"]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["process", "ray"])
def test_a_failed_configuration_is_recorded_the_rest_go_on_and_a_rerun_retries_it(
    backend: str,
    dataset: Path,
    tmp_path: Path,
    request: pytest.FixtureRequest,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # process: in this process, one after the other (a spawned pool costs seconds to start)
    workers = 1 if backend == "process" else 2
    if backend == "ray":
        request.getfixturevalue("ray_instance")
    out = tmp_path / "search"
    (out / "trials").mkdir(parents=True)
    (out / "trials" / "lr0.01_h2_L2").write_text("not a run directory")  # its training fails
    capsys.readouterr()
    assert _tune(dataset, out, backend, workers) == 2  # one line, no traceback
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "1 of 2 configurations failed" in err
    assert "configuration lr0.01_h2_L2 (lr 0.01, hidden 2, seq_len 2) failed" in err
    state = json.loads((out / "tune.json").read_text())
    assert set(state["trials"]) == {"lr0.01_h4_L2"} and set(state["failed"]) == {"lr0.01_h2_L2"}
    assert state["best"]["key"] == "lr0.01_h4_L2"
    (out / "trials" / "lr0.01_h2_L2").unlink()
    stamp = (out / "trials" / "lr0.01_h4_L2" / "result.json").stat().st_mtime_ns
    assert _tune(dataset, out, backend, workers) == 0
    state = json.loads((out / "tune.json").read_text())
    assert set(state["trials"]) == {"lr0.01_h2_L2", "lr0.01_h4_L2"} and state["failed"] == {}
    # the configuration scored before was not trained again
    assert (out / "trials" / "lr0.01_h4_L2" / "result.json").stat().st_mtime_ns == stamp


@pytest.mark.slow
def test_reproduce_on_ray_matches_the_process_backend_and_resumes(
    ray_instance: Any, tmp_path: Path
) -> None:
    tiny = ["--settings", "cartpole-v0", "--models", "ff,lstm", "--trials", "2",
            "--train-episodes", "4", "--test-episodes", "2", "--online-episodes", "3",
            "--epochs", "1", "--quiet"]  # fmt: skip
    assert main(["reproduce", "--out", str(tmp_path / "p"), "--workers", "1", *tiny]) == 0
    out = tmp_path / "r"
    assert main(["reproduce", "--out", str(out), "--backend", "ray", "--workers", "2", *tiny]) == 0
    runs = sorted((tmp_path / "p" / "runs").rglob("eval.json"))
    assert len(runs) == 4
    for p_eval in runs:
        rel = p_eval.relative_to(tmp_path / "p")
        a, b = json.loads(p_eval.read_text()), json.loads((out / rel).read_text())
        assert a["offline"]["raw"] == b["offline"]["raw"], rel  # the same trainings
        assert a["online"]["window"]["returns"] == b["online"]["window"]["returns"], rel
    timings = json.loads((out / "timings.json").read_text())
    assert timings[-1]["backend"] == "ray"
    # resumable like the process backend: only the missing evaluation runs again
    (out / "runs" / "cartpole-v0" / "lstm" / "trial1" / "eval.json").unlink()
    assert main(["reproduce", "--out", str(out), "--backend", "ray", "--workers", "2", *tiny]) == 0
    last = json.loads((out / "timings.json").read_text())[-1]["stages"]
    assert [last[s]["tasks_run"] for s in ("collect", "train", "evaluate")] == [0, 0, 1]
