"""cnn-small: the builtin checkpoint, training with the generic loop, and checkpoint checks."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from baselines.cnn_small import CNNSmall, event_features, resolve_checkpoint  # noqa: E402
from benchmark.api import Scene  # noqa: E402
from benchmark.testing import make_tiny_dataset  # noqa: E402
from benchmark.training import TrainOptions, load_checkpoint, run_training, save_checkpoint  # noqa: E402
from panoscan.errors import PanoScanError  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("ds") / "tiny", n_scenes=3, seed=4, val=(2,))
    (root / "splits" / "train.txt").write_text("tiny0000\ntiny0001\n")
    (root / "splits" / "test.txt").write_text("tiny0002\n")
    return root


def _scene(root, sid="tiny0002"):
    from panoscan.format import Scene as SceneFile

    path = root / "scenes" / f"{sid}.h5"
    with SceneFile(path) as sf:
        shape = sf.gt_luma.shape
    return Scene(path, pano_shape=shape, allow_gt_poses=True, method_name="cnn-small")


def test_builtin_checkpoint_reconstructs(data_dir):
    path = resolve_checkpoint("builtin:tiny")
    state, side = load_checkpoint(path)
    assert side["method"] == "cnn-small" and side["dataset"]["split_sizes"]["train"] > 0
    m = CNNSmall()
    rec = m.reconstruct(_scene(data_dir)).validated((64, 128))
    assert rec.luma.shape == (64, 128) and 0 < rec.mask.mean() < 1
    assert rec.extra["checkpoint_sha256"] == side["sha256"]
    assert float(rec.luma[rec.mask].std()) > 0


def test_train_then_reconstruct_with_the_checkpoint(tmp_path, data_dir):
    res = run_training(CNNSmall, data_dir, tmp_path / "run", config="tiny",
                       options=TrainOptions(progress=False, epochs=2, threads=1))
    assert res.stopped == "done" and len(res.history) == 2
    assert list((tmp_path / "run" / "cache").glob("*.npz"))  # the features were cached per scene
    m = CNNSmall({"checkpoint": str(res.checkpoint)})
    m.setup()
    scene = _scene(data_dir)
    rec = m.reconstruct(scene).validated((64, 128))
    assert rec.extra["checkpoint_sha256"] == res.sha256
    # the network sees what the trainer saw: the same features, the same prediction
    x = event_features(scene, (64, 128))
    with torch.no_grad():
        again = m._net(torch.from_numpy(x)[None])[0, 0].numpy()
    assert np.allclose(again, rec.luma, atol=1e-6)


def test_bad_checkpoints_are_refused(tmp_path):
    with pytest.raises(PanoScanError, match="does not exist"):
        CNNSmall({"checkpoint": str(tmp_path / "none.safetensors")}).setup()
    with pytest.raises(PanoScanError, match="builtin"):
        CNNSmall({"checkpoint": "builtin:huge"}).setup()
    other = tmp_path / "other.safetensors"
    save_checkpoint(other, {"w": torch.zeros(1)}, {"method": "e2pano"})
    with pytest.raises(PanoScanError, match="e2pano"):
        CNNSmall({"checkpoint": str(other)}).setup()
    wrong = tmp_path / "wrong.safetensors"
    save_checkpoint(wrong, {"w": torch.zeros(1)}, {"method": "cnn-small",
                                                   "checkpoint_config": {"channels": 8, "kernel": 5}})
    with pytest.raises(PanoScanError, match="does not fit"):
        CNNSmall({"checkpoint": str(wrong)}).setup()
    with pytest.raises(PanoScanError, match="checkpoint"):
        CNNSmall({"checkpoint": ""})
