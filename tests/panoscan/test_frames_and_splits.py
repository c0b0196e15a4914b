"""Data for learned methods: ``generate --frames --frame-every-ms`` and ``generate --split`` (issue 19 §4)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from panoscan.errors import PanoScanError
from panoscan.format import Scene as SceneFile
from panoscan.pipeline import generate as gen
from panoscan.pipeline import generate_scene


def _tiny(**kw):
    return gen.preset_config("tiny", **{"n": 1, "n_test": 1, "val_fraction": 0.0, **kw})


def test_frame_stride_picks_the_first_frame_of_each_slot_across_chunks():
    t = np.array([0, 10_000, 30_000, 49_999, 50_000, 51_000, 99_000, 180_000, 200_001], np.int64)
    keep_all, slot = gen.frame_stride(t, None, 0, -1)
    assert keep_all.tolist() == list(range(len(t))) and slot == -1
    a, slot = gen.frame_stride(t[:5], 50.0, 0, -1)  # one chunk ends right at a slot's first frame
    b, slot = gen.frame_stride(t[5:], 50.0, 0, slot)
    kept = np.concatenate([t[:5][a], t[5:][b]])
    assert kept.tolist() == [0, 50_000, 180_000, 200_001]  # slots 0, 1, 3, 4 (slot 2 has no frame)
    whole, _ = gen.frame_stride(t, 50.0, 0, -1)
    assert t[whole].tolist() == kept.tolist()  # chunking does not matter
    with pytest.raises(PanoScanError, match="needs --frames"):
        _tiny(frame_every_ms=50.0)
    with pytest.raises(PanoScanError, match="frame-every-ms"):
        _tiny(store_frames=True, frame_every_ms=0.0)


@pytest.fixture(scope="module")
def frames_runs(tmp_path_factory):
    """One tiny scene with every frame, with one every 50 ms, and without frames."""
    out = {}
    for name, kw in {"all": {"store_frames": True}, "every50": {"store_frames": True, "frame_every_ms": 50.0},
                     "none": {}}.items():
        d = tmp_path_factory.mktemp(name)
        gen.make_scene(_tiny(**kw), 0, d)
        out[name] = d / "scenes" / f"{gen.scene_id(0)}.h5"
    return out


def test_frame_every_ms_stores_the_first_rendered_frame_of_every_ms(frames_runs):
    with SceneFile(frames_runs["all"]) as f:
        t_all, fr_all, ev_all = f.frames_t, f.frames(), f.events()
    with SceneFile(frames_runs["every50"]) as f:
        t50, fr50, ev50 = f.frames_t, f.frames(), f.events()
        assert f.attrs["generate_config"]["frame_every_ms"] == 50.0
    with SceneFile(frames_runs["none"]) as f:
        assert not f.has_frames
        ev_none = f.events()
    slots = (t_all - t_all[0]) // 50_000
    first = np.flatnonzero(np.diff(np.concatenate([[-1], slots])) > 0)
    assert t50.tolist() == t_all[first].tolist()  # each slot's first rendered frame, with its own time
    assert len(t50) == len(np.unique(slots)) and len(t50) < len(t_all) / 5
    assert np.diff(t50).min() >= 50_000 - np.diff(t_all).max() and np.diff(t50).max() < 50_000 + np.diff(t_all).max()
    assert np.array_equal(fr50, fr_all[first])  # the very frames of a full --frames run
    for ev in (ev50, ev_none):  # storing frames changes no event
        assert all(np.array_equal(ev[k], ev_all[k]) for k in ("x", "y", "t", "p"))


def test_frames_are_stored_relative_to_white(tmp_path, monkeypatch):
    """White = 1 whatever the source's Y_white and the simulator's white_level (docs/FORMAT.md)."""
    base = _tiny(store_frames=True, frame_every_ms=100.0)
    gen.make_scene(base, 0, tmp_path / "ref")
    gen.make_scene(dataclasses.replace(base, white_level=4.0), 0, tmp_path / "wl4")

    real_source = generate_scene._source

    class Brighter:  # the same scene in other units: luminance and Y_white x 5 (an HDR source's kind)
        def __init__(self, src):
            self._src = src

        def __len__(self):
            return len(self._src)

        def __getattr__(self, name):
            return getattr(self._src, name)

        def panorama(self, *a, **kw):
            p = self._src.panorama(*a, **kw)
            return dataclasses.replace(p, luminance=np.asarray(p.luminance) * np.float32(5.0),
                                       y_white=float(p.y_white) * 5.0)

    monkeypatch.setattr(generate_scene, "_source", lambda cfg: Brighter(real_source(cfg)))
    monkeypatch.setattr(generate_scene, "_CACHE", {})
    gen.make_scene(base, 0, tmp_path / "x5")
    frames = {}
    for name in ("ref", "wl4", "x5"):
        with SceneFile(tmp_path / name / "scenes" / f"{gen.scene_id(0)}.h5") as f:
            frames[name] = (f.frames(), float(f.attrs["y_white"]), float(f.attrs["white_level"]))
    ref, wl4, x5 = frames["ref"][0], frames["wl4"][0], frames["x5"][0]
    assert frames["x5"][1] == 5.0 * frames["ref"][1] and frames["wl4"][2] == 4.0
    assert 0.3 < float(ref.max()) <= 1.0 + 1e-6  # an LDR source: white = 1
    np.testing.assert_allclose(wl4, ref, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(x5, ref, rtol=1e-5, atol=1e-7)  # the old scaling stored Y: x5 here


# ------------------------------------------------------------------------------------------------ --split
def test_split_test_is_byte_identical_to_the_full_run(tmp_path, monkeypatch):
    from panoscan.cli import main
    from panoscan.dataset import open_dataset

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    cfg = gen.preset_config("tiny", n=3, n_test=1, val_fraction=0.5)
    splits = {i: gen.scene_split(cfg, i) for i in range(3)}
    assert splits[0] == "test" and set(splits.values()) - {"test"}  # other splits to leave out
    full = gen.generate(cfg, tmp_path / "full", progress=False, preset="tiny")
    assert full.ok and "splits_generated" not in full.manifest and full.manifest["preset"] == "tiny"

    args = ["generate", "--out", str(tmp_path / "test"), "--preset", "tiny", "--n", "3", "--test", "1",
            "--val", "0.5", "--split", "test", "--quiet"]
    assert main(args) == 0
    part = tmp_path / "test"
    made = sorted(p.name for p in (part / "scenes").glob("*.h5"))
    sid = [gen.scene_id(i) for i in range(3)]
    assert made == [f"{sid[0]}.h5"]
    assert (part / "scenes" / made[0]).read_bytes() == (tmp_path / "full" / "scenes" / made[0]).read_bytes()
    assert sorted(p.name for p in (part / "splits").glob("*.txt")) == ["test.txt"]
    man = json.loads((part / "manifest.json").read_text())
    assert man["splits_generated"] == ["test"] and man["preset"] == "tiny"
    assert man["config_hash"] == full.manifest["config_hash"]
    assert man["scenes"][sid[0]]["sha256"] == full.manifest["scenes"][sid[0]]["sha256"]
    ds = open_dataset(part)
    assert ds.split("test") == [sid[0]] and ds.incomplete(ds.split("test")) == []
    ident = ds.identity()
    assert ident["preset"] == "tiny" and ident["splits_generated"] == ["test"]
    from leaderboard.tables import made_from

    assert made_from(ident) == " (tiny preset, test split)"
    assert made_from(open_dataset(tmp_path / "full").identity()) == " (tiny preset)"
    assert made_from({}) == ""

    # a later full run adds the other splits; every scene equals the full run's, the test one kept
    rest = gen.generate(cfg, part, progress=False)
    assert rest.skipped == [sid[0]] and sorted(rest.done) == sid[1:]
    assert "splits_generated" not in rest.manifest and rest.manifest["preset"] == "tiny"
    for i in range(3):
        name = f"{sid[i]}.h5"
        assert (part / "scenes" / name).read_bytes() == (tmp_path / "full" / "scenes" / name).read_bytes()
    assert sorted(p.name for p in (part / "splits").glob("*.txt")) == ["test.txt", "train.txt", "val.txt"]
    with pytest.raises(PanoScanError, match="split"):
        gen.generate(cfg, tmp_path / "bad", progress=False, splits=["tset"])
