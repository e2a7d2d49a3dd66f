"""JSON files of the wrong type or with the wrong contents: one line naming the file, never a
traceback (an AttributeError, a KeyError) and never a message without the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from faults_helpers import assert_one_line_error

from kalmanbc.files import read_json


def _with_metadata(src: Path, dst: Path, text: str) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["metadata"] = np.array(text)
    np.savez(dst, **arrays)
    return dst


def test_dataset_metadata_of_the_wrong_type(cartpole, tmp_path, run_cli, fault) -> None:
    for name, text in (("a JSON list", "[1, 2]"), ("a JSON number", "3")):
        data = _with_metadata(cartpole["train"], tmp_path / "meta.npz", text)
        with fault("wrong-type", f"dataset metadata {name}: dataset info"):
            assert_one_line_error(run_cli("dataset", "info", data), data, "metadata")
        with fault("wrong-type", f"dataset metadata {name}: train"):
            out = tmp_path / "run"
            o = run_cli("train", data, "--policy", "ff", "--out", out, "--quiet")
            assert_one_line_error(o, data, "metadata")
            assert not out.exists()


def _tune_args(cartpole, out: Path) -> list[object]:
    return ["tune", cartpole["train"], "--policy", "ff", "--lr", "0.001", "--hidden", "8",
            "--seq-len", "1", "--epochs", "1", "--out", out, "--quiet"]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "text"),
    [("[]", "[]"), ("empty", ""), ("invalid JSON", '{"search": '), ("trials a list", None)],
)
def test_a_damaged_tune_json_is_one_line_naming_it(
    name, text, cartpole, tmp_path, run_cli, fault
) -> None:
    out = tmp_path / "tune"
    out.mkdir()
    if text is None:  # the right search, its trials of the wrong type
        assert run_cli(*_tune_args(cartpole, out)).rc == 0
        state = json.loads((out / "tune.json").read_text())
        text = json.dumps({**state, "trials": [1, 2]})
    (out / "tune.json").write_text(text)
    with fault("wrong-type", f"tune.json {name}: tune"):
        assert_one_line_error(run_cli(*_tune_args(cartpole, out)), out / "tune.json")
    assert (out / "tune.json").read_text() == text


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("a JSON list", "[0.001]"),
        ("lr a string", '{"lr": "x", "hidden": [8], "seq_len": [1]}'),
        ("no hidden", '{"lr": [0.001], "seq_len": [1]}'),
        ("empty", ""),
        ("invalid JSON", '{"lr": ['),
        ("binary", None),
    ],
)
def test_a_bad_tune_grid_is_one_line_naming_it(name, text, cartpole, tmp_path, run_cli, fault):
    grid = tmp_path / "grid.json"
    if text is None:
        grid.write_bytes(bytes(range(256)))
    else:
        grid.write_text(text)
    with fault("wrong-type", f"tune --grid {name}"):
        o = run_cli("tune", cartpole["train"], "--policy", "ff", "--grid", grid,
                    "--out", tmp_path / "t", "--quiet")  # fmt: skip
        assert_one_line_error(o, grid)


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("a JSON list", "[1, 2]"),
        ("no calibrator", '{"format": "kalmanbc.calibrator", "format_version": 1}'),
        ("empty", ""),
        ("a calibrator of unknown kind", None),
    ],
)
def test_a_bad_calibrator_beside_a_policy_file(name, text, cartpole, tmp_path, run_cli, fault):
    alone = tmp_path / "alone"
    alone.mkdir()
    policy = alone / "policy.pt"
    shutil.copy(cartpole["run"] / "best.pt", policy)
    calib = alone / "calibrator.json"
    if text is None:
        text = json.dumps({"format": "kalmanbc.calibrator", "format_version": 1,
                           "calibrator": {"kind": "nope"}})  # fmt: skip
    calib.write_text(text)
    with fault("wrong-type", f"calibrator.json beside a policy file: {name}"):
        o = run_cli("evaluate", policy, "--test", cartpole["test"], "--offline-only", "--quiet")
        assert_one_line_error(o, calib)


@pytest.mark.parametrize(
    ("name", "damage"),
    [
        ("without F", lambda d: {k: v for k, v in d.items() if k != "F"}),
        ("F a string", lambda d: {**d, "F": "x"}),
        ("F of the wrong shape", lambda d: {**d, "F": [[1.0]]}),
        ("a JSON list", lambda d: [d]),
        ("binary", None),
        ("empty", ""),
    ],
)
def test_a_bad_monitor_model_is_one_line_naming_it(
    name, damage, cartpole, tmp_path, run_cli, fault
) -> None:
    from kalmanbc.training.sysid import LinearGaussianModel

    n = 2
    good = LinearGaussianModel(
        F=np.eye(n), H=np.eye(4, n), Q=np.eye(n), R=np.eye(4), x0=np.zeros(n), P0=np.eye(n)
    ).to_dict()
    model = tmp_path / "model.json"
    if damage is None:
        model.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    elif isinstance(damage, str):
        model.write_text(damage)
    else:
        model.write_text(json.dumps(damage(good)))
    with fault("wrong-type", f"monitor model {name}: monitor run"):
        o = run_cli("monitor", "run", cartpole["test"], "--model", model)
        assert_one_line_error(o, model)


def test_run_config_values_on_resume_name_the_file(cartpole, tmp_path, run_cli, fault) -> None:
    for name, change in (
        ("train.epochs a string", lambda c: c["train"].update(epochs="x")),
        ("train.patience negative", lambda c: c["train"].update(patience=-1)),
        ("data.policy unknown", lambda c: c["data"].update(policy="nope")),
        ("data.policy_args a list", lambda c: c["data"].update(policy_args=[1])),
        ("data.val_fraction 2", lambda c: c["data"].update(val_fraction=2)),
        ("data.dataset a number", lambda c: c["data"].update(dataset=3)),
    ):
        run = tmp_path / name.replace(" ", "_")
        shutil.copytree(cartpole["run"], run)
        config = json.loads((run / "config.json").read_text())
        change(config)
        (run / "config.json").write_text(json.dumps(config))
        with fault("config", f"config.json {name}: train --resume"):
            o = run_cli("train", "--resume", run, "--quiet")
            assert_one_line_error(o, run / "config.json")


def test_a_damaged_minari_metadata_json_is_one_line_naming_it(
    cartpole, tmp_path, run_cli, fault, monkeypatch
) -> None:
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert run_cli("dataset", "export-minari", cartpole["test"], "--dataset-id", "kb/t-v0").rc == 0
    meta = next((tmp_path / "minari").rglob("metadata.json"))
    good = meta.read_text()
    for name, text in (("invalid JSON", good[: len(good) // 2]), ("a JSON list", "[]")):
        meta.write_text(text)
        with fault("wrong-type", f"Minari metadata.json {name}: dataset import-minari"):
            o = run_cli("dataset", "import-minari", "kb/t-v0", "--out", tmp_path / "x.npz")
            assert_one_line_error(o, meta)


def test_read_json_names_the_file_and_the_types(tmp_path) -> None:
    path = tmp_path / "x.json"
    path.write_text("[1]")
    with pytest.raises(ValueError, match=r"x\.json: not a test file \(expected a JSON object, got"):
        read_json(path, dict, "test file")
    path.write_text("true")
    with pytest.raises(ValueError, match="expected a JSON number, got a JSON boolean"):
        read_json(path, (int, float), "test file")
    path.write_text('{"a": 1}')
    assert read_json(path, dict, "test file") == {"a": 1}
