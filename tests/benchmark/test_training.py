"""The training loop, checkpoints and scene caches (benchmark.training) on a toy trainer."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the toy trainer module beside this file
from _toy_trainer import Toy  # noqa: E402

from benchmark.api import Method  # noqa: E402
from benchmark.testing import make_tiny_dataset  # noqa: E402
from benchmark.training import (  # noqa: E402
    CheckpointError,
    SceneCache,
    TrainOptions,
    epoch_batches,
    load_checkpoint,
    run_training,
    save_checkpoint,
    training_data,
)
from benchmark.training.checkpoints import load_training_state, save_training_state  # noqa: E402
from panoscan.errors import PanoScanError  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny", n_scenes=3, seed=3, val=(2,))
    (root / "splits" / "train.txt").write_text("tiny0000\ntiny0001\n")
    (root / "splits" / "test.txt").write_text("")
    return root


QUIET = TrainOptions(progress=False, seed=5)


def test_checkpoint_roundtrip_and_sha(tmp_path):
    sd = {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "b": torch.zeros(2, dtype=torch.bfloat16)}
    sha = save_checkpoint(tmp_path / "m.safetensors", sd, {"method": "x", "val": {"psnr": 12.5}})
    state, side = load_checkpoint(tmp_path / "m.safetensors")
    assert side["sha256"] == sha and side["method"] == "x" and side["format"].startswith("panoscan-checkpoint")
    assert torch.equal(state["w"], sd["w"]) and state["b"].dtype == torch.bfloat16
    # the pair is checked: another tensor file under the same sidecar is refused
    save_checkpoint(tmp_path / "n.safetensors", {"w": torch.ones(1)}, {})
    (tmp_path / "n.safetensors").replace(tmp_path / "m.safetensors")
    with pytest.raises(CheckpointError, match="does not match"):
        load_checkpoint(tmp_path / "m.safetensors")
    with pytest.raises(CheckpointError, match="must end in"):
        save_checkpoint(tmp_path / "m.pt", sd, {})


def test_training_state_roundtrip(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    state = {"optimizer": opt.state_dict(), "t": (1, 2.5, None), "inf": float("inf"), "k": {3: "a"}}
    save_training_state(tmp_path / "s.safetensors", state, {"run": {}})
    back, side = load_training_state(tmp_path / "s.safetensors")
    assert back["t"] == (1, 2.5, None) and back["inf"] == float("inf") and back["k"] == {3: "a"}
    opt2 = torch.optim.Adam(model.parameters(), lr=0.1)
    opt2.load_state_dict(back["optimizer"])
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])


def test_epoch_batches_shard_the_global_batch():
    one = epoch_batches(10, 4, seed=1, epoch=2)
    r0, r1 = (epoch_batches(10, 4, seed=1, epoch=2, rank=r, world=2) for r in (0, 1))
    assert len(one) == 2 and all(sorted(a + b) == sorted(o) for a, b, o in zip(r0, r1, one))
    assert epoch_batches(10, 4, seed=1, epoch=3) != one
    with pytest.raises(PanoScanError, match="multiple"):
        epoch_batches(10, 3, seed=1, epoch=1, world=2)


def test_run_writes_log_curve_checkpoints(tmp_path, data_dir):
    res = run_training(Toy, data_dir, tmp_path / "run", config="tiny", options=QUIET)
    assert res.stopped == "done" and res.epoch == 3 and res.checkpoint.name == "final.safetensors"
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    losses = [float(r["loss"]) for r in rows]
    assert losses[-1] < losses[0]
    assert all(np.isfinite(float(r["val_psnr"])) and float(r["val_psnr"]) > 10 for r in rows)
    assert (tmp_path / "run" / "curves.png").stat().st_size > 1000
    state, side = load_checkpoint(res.checkpoint)
    assert side["method"] == "toy" and side["dataset"]["split_sizes"] == {"train": 2, "val": 1}
    assert side["dataset"]["manifest_sha256"] and side["checkpoint_config"] == {"channels": 4}
    assert side["epoch"] == 3 and side["val"]["psnr"] == pytest.approx(float(rows[-1]["val_psnr"]))
    assert side["sha256"] == res.sha256
    # keep=2: the two newest epoch checkpoints remain
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("epoch_*.safetensors")) == \
        ["epoch_0002.safetensors", "epoch_0003.safetensors"]
    with pytest.raises(PanoScanError, match="already holds"):
        run_training(Toy, data_dir, tmp_path / "run", config="tiny", options=QUIET)


def test_resume_continues_exactly(tmp_path, data_dir):
    full = run_training(Toy, data_dir, tmp_path / "full", config="tiny", options=QUIET)
    run_training(Toy, data_dir, tmp_path / "part", config="tiny",
                 options=TrainOptions(progress=False, seed=5, epochs=1))
    rest = run_training(Toy, data_dir, tmp_path / "part", config="tiny",
                        options=TrainOptions(progress=False, seed=5, resume=True))
    assert [r["loss"] for r in rest.history] == [r["loss"] for r in full.history]
    a, _ = load_checkpoint(full.checkpoint)
    b, _ = load_checkpoint(rest.checkpoint)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(PanoScanError, match="seed"):
        run_training(Toy, data_dir, tmp_path / "part", config="tiny",
                     options=TrainOptions(progress=False, seed=6, resume=True))
    with pytest.raises(PanoScanError, match="no training state"):
        run_training(Toy, data_dir, tmp_path / "none", config="tiny",
                     options=TrainOptions(progress=False, resume=True))


def test_interrupt_leaves_last_complete_checkpoint(tmp_path, data_dir):
    # 4 steps per epoch: interrupt in the middle of epoch 2
    res = run_training(Toy, data_dir, tmp_path / "run", config="tiny", options=QUIET,
                       overrides={"interrupt_at": 6})
    assert res.stopped == "interrupted" and res.epoch == 1
    assert res.checkpoint.name == "epoch_0001.safetensors"
    load_checkpoint(res.checkpoint)
    assert not (tmp_path / "run" / "final.safetensors").exists()
    assert not list((tmp_path / "run").rglob("*.partial"))


def test_max_hours_stops_at_epoch_boundary(tmp_path, data_dir):
    res = run_training(Toy, data_dir, tmp_path / "run", config="tiny",
                       options=TrainOptions(progress=False, max_hours=1e-9))
    assert res.stopped == "max_hours" and res.epoch == 1
    assert json.loads((tmp_path / "run" / "final.json").read_text())["stopped"] == "max_hours"


def test_bad_config_and_not_trainable(tmp_path, data_dir):
    with pytest.raises(PanoScanError, match="paper"):
        run_training(Toy, data_dir, tmp_path / "r", config="paper", options=QUIET)

    class Plain(Method):
        name = "plain"

    with pytest.raises(PanoScanError, match="not trainable"):
        run_training(Plain, data_dir, tmp_path / "r", options=QUIET)


def test_training_data_and_scene_cache(tmp_path, data_dir):
    data = training_data(data_dir)
    assert [s.scene_id for s in data.train] == ["tiny0000", "tiny0001"] and len(data.val) == 1
    cache = SceneCache(tmp_path / "cache")
    ref = data.train[0]
    calls = []

    def build(scale=1.0):
        calls.append(scale)
        return {"a": np.full(3, scale)}

    out = cache.get(ref.scene_id, ref.path, "voxel", {"bins": 5}, build, scene_sha256=ref.sha256)
    out["a"][:] = -1  # a caller's change does not reach the cache
    again = cache.get(ref.scene_id, ref.path, "voxel", {"bins": 5}, build, scene_sha256=ref.sha256)
    assert calls == [1.0] and again["a"].tolist() == [1.0] * 3 and cache.hits == 1
    cache.get(ref.scene_id, ref.path, "voxel", {"bins": 6}, lambda: build(2.0), scene_sha256=ref.sha256)
    assert calls == [1.0, 2.0] and len(list((tmp_path / "cache").glob("*.npz"))) == 1  # stale entry gone
    # the scene's own hash (no manifest value) keys it too; a changed scene file is rebuilt
    assert cache.scene_sha256(ref.path) == ref.sha256
    cache.get(ref.scene_id, ref.path, "voxel", {"bins": 6}, lambda: build(3.0), scene_sha256="0" * 64)
    assert calls[-1] == 3.0
    with pytest.raises(PanoScanError, match="derivation"):
        cache.path("s", "0" * 64, "bad-name", {})


def test_curve_failure_does_not_stop_training(tmp_path, data_dir, monkeypatch, capsys):
    import benchmark.training.loop as loop

    def boom(history, path):
        raise ValueError("no backend")

    monkeypatch.setattr(loop, "plot_curves", boom)
    res = run_training(Toy, data_dir, tmp_path / "run", config="tiny", options=QUIET, overrides={"epochs": 1})
    assert res.stopped == "done" and (tmp_path / "run" / "log.csv").is_file()
    assert "curves.png not drawn" in capsys.readouterr().err


@pytest.mark.slow
def test_torchrun_two_processes_match_one(tmp_path, data_dir):
    """2 gloo processes with batch 2 each follow the loss trajectory of 1 process with batch 4."""
    import os
    import subprocess

    script = Path(__file__).with_name("_ddp_toy.py")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[2])}

    def run(cmd):
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")][-1]
        return json.loads(line[7:])

    one = run([sys.executable, str(script), str(data_dir), str(tmp_path / "one"), "4", "3"])
    two = run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29533",
               str(script), str(data_dir), str(tmp_path / "two"), "4", "3"])
    assert np.allclose(two["loss"], one["loss"], rtol=1e-4, atol=1e-6), (one, two)
    assert np.allclose(two["val_psnr"], one["val_psnr"], atol=1e-3)
    side = json.loads((tmp_path / "two" / "final.json").read_text())
    assert side["world_size"] == 2


def test_curves_are_drawn_when_matplotlib_is_a_stand_in(tmp_path, monkeypatch):
    """colour-science replaces a missing matplotlib by a MagicMock in sys.modules: draw with OpenCV then."""
    import sys
    from unittest.mock import MagicMock

    from benchmark.training.loop import plot_curves

    monkeypatch.setitem(sys.modules, "matplotlib", MagicMock())
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", MagicMock())
    rows = [{"epoch": e, "loss": 1.0 / e, "val_psnr": 10.0 + e} for e in (1, 2, 3)]
    out = plot_curves(rows, tmp_path / "c.png")
    assert out.stat().st_size > 1000
