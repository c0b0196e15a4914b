"""`panoscan train` end to end: a generated tiny dataset, cnn-small, resume, and the benchmark on its checkpoint."""

from __future__ import annotations

import csv
import json

import pytest

torch = pytest.importorskip("torch")

from panoscan.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def tiny_train_data(tmp_path_factory):
    """A generated tiny dataset with train and val scenes (the `generate` command, tiny preset)."""
    root = tmp_path_factory.mktemp("train") / "tiny"
    assert main(["generate", "--out", str(root), "--preset", "tiny", "--n", "4", "--test", "1", "--val", "0.34",
                 "--seed", "5", "--workers", "1", "--quiet"]) == 0
    assert (root / "splits" / "train.txt").read_text().split() and (root / "splits" / "val.txt").read_text().split()
    return root


def _train(data, out, *extra):
    return main(["train", "cnn-small", "--data", str(data), "--out", str(out), "--config", "tiny", "--threads", "1",
                 "--seed", "3", "--quiet", *extra])


def test_train_command_runs_resumes_and_refuses(tiny_train_data, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(tiny_train_data, run, "--epochs", "1") == 0
    for name in ("run.json", "log.csv", "final.safetensors", "final.json", "checkpoints/train_state.safetensors"):
        assert (run / name).is_file(), name
    first = json.loads((run / "final.json").read_text())
    assert first["method"] == "cnn-small" and first["epoch"] == 1 and first["config_name"] == "tiny"
    assert first["dataset"]["split_sizes"]["train"] >= 1 and len(first["sha256"]) == 64
    # the same --out without --resume is refused (exit 1, the message says how to continue)
    capsys.readouterr()
    assert _train(tiny_train_data, run, "--epochs", "1") == 1
    assert "--resume" in capsys.readouterr().err
    # --resume to 2 epochs: epoch 1 of the history is kept as it was, epoch 2 appended
    assert main(["train", "cnn-small", "--data", str(tiny_train_data), "--out", str(run), "--config", "tiny",
                 "--threads", "1", "--seed", "3", "--epochs", "2", "--resume", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["epoch"] == 2 and out["stopped"] == "done" and [h["epoch"] for h in out["history"]] == [1, 2]
    assert {k: out["history"][0][k] for k in first["history"][0]} == first["history"][0]
    with open(run / "log.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [1, 2]
    # an unknown method and a method without a trainer are errors, not crashes
    assert main(["train", "no-such-method", "--data", str(tiny_train_data), "--out", str(tmp_path / "x")]) == 1
    assert "no-such-method" in capsys.readouterr().err
    assert main(["train", "gray", "--data", str(tiny_train_data), "--out", str(tmp_path / "y")]) == 1
    assert "gray" in capsys.readouterr().err
