"""A method config naming a checkpoint enters the run key by the file's sha256, not its path; tables show it."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from benchmark.api import Method, Reconstruction
from benchmark.results import method_key, run_key
from leaderboard.results import Run
from leaderboard.tables import checkpoint_note

BUILTIN = Path(__file__).resolve().parents[2] / "baselines" / "weights" / "cnn_small_tiny.safetensors"
SPECS = {"psnr": {"version": "1"}}


@dataclass(frozen=True)
class _Cfg:
    checkpoint: str = ""
    gain: float = 1.0


class _Weighted(Method):
    """A test double with a ``checkpoint`` field and no checkpoint code of its own (the generic path)."""

    name = "weighted-double"
    Config = _Cfg

    def reconstruct(self, scene):  # pragma: no cover - never run here
        return Reconstruction(luma=None)


def _copy(dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(BUILTIN, dst)
    shutil.copyfile(BUILTIN.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def _desc(m: Method) -> dict:
    d = m.describe()
    return d


def test_generic_checkpoint_field_keys_by_sha256(tmp_path):
    a = _copy(tmp_path / "a" / "final.safetensors")
    b = _copy(tmp_path / "elsewhere" / "renamed.safetensors")
    da, db = _desc(_Weighted({"checkpoint": str(a)})), _desc(_Weighted({"checkpoint": str(b)}))
    assert da["config"]["checkpoint"] != db["config"]["checkpoint"]  # the paths differ ...
    assert da["checkpoint_sha256"] == db["checkpoint_sha256"] == da["checkpoint"]["sha256"]
    assert len(da["checkpoint"]["short"]) == 12 and da["checkpoint"]["field"] == "checkpoint"
    assert run_key(da, "none", SPECS) == run_key(db, "none", SPECS)  # ... the key does not
    assert method_key(da) == method_key(db)
    # the sidecar's training dataset comes along
    assert da["checkpoint"]["dataset"]["name"] and da["checkpoint"]["dataset"]["manifest_sha256"]
    assert da["checkpoint"]["method"] == "cnn-small"
    # other weights: another key; the other config fields still count
    c = tmp_path / "c.safetensors"
    c.write_bytes(a.read_bytes() + b"\0")
    dc = _desc(_Weighted({"checkpoint": str(c)}))
    assert "dataset" not in dc["checkpoint"]  # no sidecar: the file's hash only
    assert run_key(dc, "none", SPECS) != run_key(da, "none", SPECS)
    dg = _desc(_Weighted({"checkpoint": str(a), "gain": 2.0}))
    assert run_key(dg, "none", SPECS) != run_key(da, "none", SPECS)
    # no file named: nothing added, the key is the plain config's as before
    d0 = _desc(_Weighted())
    assert "checkpoint" not in d0 and "checkpoint_sha256" not in d0
    plain = {"name": d0["name"], "version": d0["version"], "config": d0["config"]}
    assert run_key(d0, "none", SPECS) == run_key(plain, "none", SPECS)


def test_cnn_small_resolves_its_builtin_checkpoint(tmp_path):
    pytest.importorskip("torch")
    from baselines.cnn_small import CNNSmall
    from panoscan.errors import PanoScanError

    d = CNNSmall().describe()  # builtin:tiny -> the committed file
    side = __import__("json").loads(BUILTIN.with_suffix(".json").read_text())
    assert d["checkpoint_sha256"] == side["sha256"] and d["checkpoint"]["epoch"] == side["epoch"]
    copy = _copy(tmp_path / "x.safetensors")
    assert run_key(CNNSmall({"checkpoint": str(copy)}).describe(), "none", SPECS) == run_key(d, "none", SPECS)
    with pytest.raises(PanoScanError, match="does not exist"):
        CNNSmall({"checkpoint": str(tmp_path / "none.safetensors")}).describe()


def test_leaderboard_note_shows_short_hash_and_dataset(tmp_path):
    a = _copy(tmp_path / "final.safetensors")
    d = _desc(_Weighted({"checkpoint": str(a)}))
    run = Run(dataset="ds", label="weighted-double", split="test", alignment="none", method=d, specs={},
              scenes=[], per_scene={}, dir=tmp_path)
    plain = Run(dataset="ds", label="gray", split="test", alignment="none", method={"name": "gray"}, specs={},
                scenes=[], per_scene={}, dir=tmp_path)
    note = checkpoint_note([plain, run])
    assert note is not None and d["checkpoint_sha256"][:12] in note
    assert f"trained on {d['checkpoint']['dataset']['name']}" in note and "gray" not in note
    assert checkpoint_note([plain]) is None
