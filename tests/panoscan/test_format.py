"""Scene-file format v1: streaming writer, lazy reader, validator."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from panoscan import format as fmt
from panoscan.errors import FormatError, PanoScanError
from panoscan.events import EVENT_DTYPE
from panoscan.format import SCHEMA_VERSION, Problem, Scene, SceneWriter, file_sha256, validate
from panoscan.geometry import Camera, quat_to_matrix

REPO = Path(__file__).resolve().parents[2]
W, H = 64, 48
ATTRS = dict(scene_id="scene-0000", split="train", seed=7,
             source={"kind": "procedural", "id": "p0", "sha256": "ab" * 32}, sensor="tiny",
             scan={"preset": "yaw-sweep", "params": {"speed_dps": 20.0}}, simulator={"pos_threshold": 0.2},
             renderer={"name": "remap", "config": {}})


def yaw_quats(t_us: np.ndarray, dps: float = 60.0) -> np.ndarray:
    a = np.radians(dps) * t_us * 1e-6
    return np.stack([np.cos(a / 2), np.zeros_like(a), np.sin(a / 2), np.zeros_like(a)], axis=1)


def random_events(rng: np.random.Generator, n: int, t_max: int = 1_000_000, t_min: int = 0) -> np.ndarray:
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(t_min, t_max, n))
    ev["x"] = rng.integers(0, W, n)
    ev["y"] = rng.integers(0, H, n)
    ev["p"] = rng.choice(np.array([-1, 1], np.int8), n)
    return ev


def write_scene(path: Path, ev: np.ndarray, *, chunk: int = 7777, chunk_events: int = 4096, frames: bool = False,
                **writer_kw) -> Path:
    rng = np.random.default_rng(3)
    with SceneWriter(path, width=W, height=H, chunk_events=chunk_events, **writer_kw) as w:
        w.write_calibration(Camera.pinhole(W, H, 70.0))
        for i in range(0, len(ev), chunk):
            w.write_events(ev[i:i + chunk])
        t = np.arange(0, 1_000_001, 1000, dtype=np.int64)
        w.write_trajectory(t, yaw_quats(t))
        mask = np.zeros((32, 64), np.uint8)
        mask[8:24, 20:40] = 1
        w.write_gt(rng.random((32, 64)).astype(np.float32), mask, linear=rng.random((32, 64)).astype(np.float32),
                   y_white=2.0)
        if frames:
            w.append_frames(rng.random((3, H, W)).astype(np.float32), np.array([0, 10, 20]))
            w.append_frames(rng.random((2, H, W)).astype(np.float32), np.array([30, 40]))
        w.set_attrs(**ATTRS)
    return path


@pytest.fixture
def events(rng) -> np.ndarray:
    return random_events(rng, 60_000)


@pytest.fixture
def scene_file(tmp_path, events) -> Path:
    return write_scene(tmp_path / "scene.h5", events, frames=True)


# ----------------------------------------------------------------------------------------------- round trip
def test_round_trip_fields_and_metadata(scene_file, events):
    assert not scene_file.with_name(scene_file.name + ".partial").exists()
    with Scene(scene_file) as sc:
        assert (sc.width, sc.height, sc.num_events) == (W, H, len(events))
        np.testing.assert_array_equal(sc.events(), events)
        assert sc.events().dtype == EVENT_DTYPE
        assert sc.t_range_us == (int(events["t"][0]), int(events["t"][-1]))
        cam = sc.camera
        assert cam == Camera.pinhole(W, H, 70.0) or np.allclose(cam.K, Camera.pinhole(W, H, 70.0).K)
        a = sc.attrs
        assert a["schema_version"] == SCHEMA_VERSION
        assert a["source"] == ATTRS["source"] and a["scan"] == ATTRS["scan"] and a["seed"] == 7
        for k in fmt.REQUIRED_ATTRS:
            assert k in a, k
        assert isinstance(a["versions"], dict) and "_json_attrs" not in a
        assert sc.gt_luma.dtype == np.float32 and sc.gt_luma.shape == (32, 64)
        assert sc.gt_mask.sum() == 16 * 20 and sc.gt_linear is not None and sc.y_white == 2.0
        assert sc.has_frames and sc.num_frames == 5 and sc.frames(1, 4).shape == (3, H, W)
        np.testing.assert_array_equal(sc.frames_t, [0, 10, 20, 30, 40])
        t, q = sc.trajectory
        np.testing.assert_allclose(sc.rotations_at(t[[0, 500, 1000]]), quat_to_matrix(q[[0, 500, 1000]]), atol=1e-12)
        mid = sc.rotations_at(np.array([500_500]))[0]  # slerp half-way between samples
        np.testing.assert_allclose(mid, quat_to_matrix(yaw_quats(np.array([500_500.0])))[0], atol=1e-9)
    assert validate(scene_file) == []


def test_file_layout_does_not_depend_on_when_dataset_objects_die(tmp_path, events, monkeypatch):
    # HDF5 allocates a chunk's file space when the chunk leaves the dataset's cache, e.g. when h5py closes
    # the dataset as its last Python reference goes. A Dask worker kept some alive longer than the main
    # process did (gt/mask's header then landed before gt/luma's chunks: same values, other bytes), so
    # here every dataset object the writer creates is kept alive to the end: the bytes must not change
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    plain = file_sha256(write_scene(tmp_path / "plain.h5", events, frames=True))
    kept = []
    create = h5py.Group.create_dataset

    def create_and_keep(self, *args, **kwargs):
        ds = create(self, *args, **kwargs)
        kept.append(ds)
        return ds

    monkeypatch.setattr(h5py.Group, "create_dataset", create_and_keep)
    held = file_sha256(write_scene(tmp_path / "held.h5", events, frames=True))
    assert len(kept) > 5
    assert held == plain


def test_every_chunked_dataset_has_a_fill_value(scene_file):
    # a user-defined fill value makes HDF5 initialise the chunks it allocates: without it the unused part
    # of a partial chunk holds stale process memory, and whole files differ between otherwise equal runs
    seen = []

    def check(name, obj):
        if isinstance(obj, h5py.Dataset) and obj.chunks is not None:
            seen.append(name)
            assert obj.id.get_create_plist().fill_value_defined() == h5py.h5d.FILL_VALUE_USER_DEFINED, name

    with h5py.File(scene_file, "r") as f:
        f.visititems(check)
    assert {"events/t", "events/ms_to_idx", "trajectory/q", "gt/luma", "frames", "frames_t"} <= set(seen)


def test_iter_events_and_read_field(scene_file, events):
    with Scene(scene_file) as sc:
        parts = list(sc.iter_events(9_999))
        assert [len(p) for p in parts[:-1]] == [9_999] * (len(parts) - 1)
        np.testing.assert_array_equal(np.concatenate(parts), events)
        sub = np.concatenate(list(sc.iter_events(1000, t0_us=250_000, t1_us=260_000)))
        np.testing.assert_array_equal(sub, events[(events["t"] >= 250_000) & (events["t"] < 260_000)])
        np.testing.assert_array_equal(sc.read_field("p", 5, 50), events["p"][5:50])


@pytest.mark.parametrize("window", [(None, None), (None, 1000), (-5, 10), (123_456, 654_321), (1000, 2000),
                                    (999_990, None), (2_000_000, 3_000_000), (500_000, 400_000), (0, 1)])
def test_events_window_matches_brute_force(scene_file, events, window):
    t0, t1 = window
    m = np.ones(len(events), bool)
    if t0 is not None:
        m &= events["t"] >= t0
    if t1 is not None:
        m &= events["t"] < t1
    with Scene(scene_file) as sc:
        np.testing.assert_array_equal(sc.events(t0, t1), events[m])


def test_events_windows_random(scene_file, events, rng):
    with Scene(scene_file) as sc:
        for _ in range(50):
            a = int(rng.integers(-1000, 1_001_000))
            b = a + int(rng.integers(0, 30_000))
            want = events[(events["t"] >= a) & (events["t"] < b)]
            np.testing.assert_array_equal(sc.events(a, b), want)


@pytest.mark.parametrize("case", ["plain", "last_on_boundary", "gaps_and_late_start", "duplicates", "single"])
def test_ms_to_idx_against_searchsorted(tmp_path, rng, case):
    if case == "plain":
        t = np.sort(rng.integers(0, 50_000, 20_000))
    elif case == "last_on_boundary":
        t = np.sort(np.concatenate([rng.integers(0, 30_000, 5_000), [30_000, 30_000]]))
    elif case == "gaps_and_late_start":  # nothing in the first 12.3 ms, an 8 ms hole, events on boundaries
        t = np.sort(np.concatenate([rng.integers(12_300, 20_000, 3_000), rng.integers(28_000, 40_000, 3_000),
                                    np.arange(13_000, 40_000, 1000)]))
    elif case == "duplicates":
        t = np.repeat(np.sort(rng.integers(0, 9_000, 500)), 7)
    else:
        t = np.array([4_321])
    ev = np.zeros(len(t), EVENT_DTYPE)
    ev["t"], ev["p"] = t, 1
    with SceneWriter(tmp_path / "m.h5", width=W, height=H, chunk_events=1000) as w:
        for i in range(0, len(ev), 777):  # chunks cross ms boundaries and HDF5 chunks
            w.write_events(ev[i:i + 777])
    with Scene(tmp_path / "m.h5") as sc:
        ms = sc.ms_to_idx
    k = np.arange(-(-int(t[-1]) // 1000) + 1)
    np.testing.assert_array_equal(ms, np.searchsorted(t, k * 1000, side="left"))
    assert ms.shape[0] == int(np.ceil(t[-1] / 1000)) + 1


def test_empty_scene_round_trip(tmp_path):
    with SceneWriter(tmp_path / "e.h5", width=W, height=H) as w:
        w.write_events(np.zeros(0, EVENT_DTYPE))
    with Scene(tmp_path / "e.h5") as sc:
        assert sc.num_events == 0 and len(sc.events()) == 0 and len(sc.events(0, 10)) == 0
        assert sc.ms_to_idx.shape == (0,)


@pytest.mark.parametrize("compression", ["default", "gzip", "none"])
def test_compression_presets_round_trip(tmp_path, events, compression):
    path = write_scene(tmp_path / f"{compression}.h5", events, compression=compression)
    with Scene(path) as sc:
        np.testing.assert_array_equal(sc.events(), events)
    assert validate(path) == []


def test_unknown_compression_lists_known(tmp_path):
    with pytest.raises(PanoScanError, match="gzip"):
        SceneWriter(tmp_path / "x.h5", width=W, height=H, compression="zstd")


ROUND_TRIP_20M = textwrap.dedent("""
    import hashlib, json, resource, sys, tracemalloc
    import numpy as np
    from panoscan.events import EVENT_DTYPE
    from panoscan.format import Scene, SceneWriter

    path, n_total = sys.argv[1], int(sys.argv[2])
    def chunks():
        rng = np.random.default_rng(0)
        t_last, done = 0, 0
        while done < n_total:
            k = min(n_total - done, int(rng.integers(1, 1_500_000)))
            ev = np.empty(k, EVENT_DTYPE)
            ev["t"] = t_last + np.cumsum(rng.integers(0, 3, k))
            ev["x"] = rng.integers(0, 640, k)
            ev["y"] = rng.integers(0, 480, k)
            ev["p"] = rng.integers(0, 2, k) * 2 - 1
            t_last = int(ev["t"][-1])
            done += k
            yield ev
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    hw = {f: hashlib.sha256() for f in "xytp"}
    with SceneWriter(path, width=640, height=480) as w:
        for ev in chunks():
            w.write_events(ev)
            for f in "xytp":
                hw[f].update(np.ascontiguousarray(ev[f]).tobytes())
            del ev
    _, peak_write = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    hr = {f: hashlib.sha256() for f in "xytp"}
    n = 0
    with Scene(path) as sc:
        for ev in sc.iter_events(1_000_000):
            n += len(ev)
            for f in "xytp":
                hr[f].update(np.ascontiguousarray(ev[f]).tobytes())
        win = sc.events(5_000_000, 5_100_000)
        ok_win = bool(np.all((win["t"] >= 5_000_000) & (win["t"] < 5_100_000)) and len(win) > 0)
    _, peak_read = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    from panoscan.format import validate
    fields = sorted({p.field for p in validate(path)})
    _, peak_validate = tracemalloc.get_traced_memory()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"n": n, "same": all(hw[f].digest() == hr[f].digest() for f in "xytp"), "ok_win": ok_win,
                      "peak_write": peak_write, "peak_read": peak_read, "peak_validate": peak_validate,
                      "fields": fields, "rss_growth": (rss1 - rss0) * 1024}))
""")


def test_round_trip_20m_events_bounded_memory(tmp_path):
    """20 M events (300 MB as numpy) streamed in random-size chunks; peak memory stays far below that."""
    n = 20_000_000
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", ROUND_TRIP_20M, str(tmp_path / "big.h5"), str(n)],
                         capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    raw = n * EVENT_DTYPE.itemsize
    assert r["n"] == n and r["same"] and r["ok_win"]
    # the input chunks themselves (up to 1.5 M events = 22 MB, plus their field copies) dominate the peaks
    assert r["peak_write"] < 0.25 * raw, r
    assert r["peak_read"] < 0.25 * raw, r
    assert r["peak_validate"] < 0.25 * raw, r  # validate streams the events in blocks
    assert r["rss_growth"] < 0.4 * raw, r  # includes HDF5's own buffers, which tracemalloc does not see
    # no gt, trajectory or attributes were written: validate says so and finds nothing wrong with the events
    assert "/gt" in r["fields"] and not any(f.startswith("/events") for f in r["fields"]), r["fields"]


# -------------------------------------------------------------------------------------------- writer input
def _ok_chunk(offset: int = 0) -> np.ndarray:
    ev = np.zeros(5, EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = np.array([100, 200, 300, 400, 500]) + offset, [0, 1, 2, 3, W - 1], \
        [0, 1, 2, 3, H - 1], 1
    return ev


def _bad(kind: str):
    ev = _ok_chunk(1000)  # after the first chunk: only the defect is wrong
    if kind == "unsorted":
        ev["t"][2] = 1050
        return ev, "not sorted"
    if kind == "before_previous":
        ev["t"] = ev["t"] - 1099  # the first chunk ended at t = 500
        return ev, "before the last written"
    if kind == "polarity_zero":
        ev["p"][1] = 0
        return ev, "polarity"
    if kind == "x_out":
        ev["x"][3] = W
        return ev, "x = 64 outside"
    if kind == "y_out":
        ev["y"][3] = H + 5
        return ev, "y = 53 outside"
    if kind == "missing_field":
        return np.zeros(3, dtype=[("x", "u2"), ("y", "u2"), ("t", "i8")]), "missing 'p'"
    if kind == "float_t":
        return np.zeros(3, dtype=[("x", "u2"), ("y", "u2"), ("t", "f8"), ("p", "i1")]), "must be integer"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["unsorted", "before_previous", "polarity_zero", "x_out", "y_out",
                                  "missing_field", "float_t"])
def test_write_events_rejects_bad_chunks(tmp_path, kind):
    bad, message = _bad(kind)
    w = SceneWriter(tmp_path / "w.h5", width=W, height=H)
    w.write_events(_ok_chunk())
    with pytest.raises(PanoScanError, match=message):
        w.write_events(bad)
    assert w.num_events == 5  # nothing of the bad chunk was taken
    w.write_events(_ok_chunk()[4:])  # an event at the same time as the last one is fine
    path = w.close()
    with Scene(path) as sc:
        assert sc.num_events == 6


def test_negative_time_rejected(tmp_path):
    ev = _ok_chunk()
    ev["t"][0] = -1
    with SceneWriter(tmp_path / "n.h5", width=W, height=H) as w, pytest.raises(PanoScanError, match=">= 0"):
        w.write_events(ev)


def test_writer_checks_other_parts(tmp_path):
    w = SceneWriter(tmp_path / "o.h5", width=W, height=H)
    t = np.arange(0, 10_000, 1000)
    with pytest.raises(PanoScanError, match="unit"):
        w.write_trajectory(t, yaw_quats(t) * 1.001)
    with pytest.raises(PanoScanError, match="strictly increasing"):
        w.write_trajectory(t[::-1], yaw_quats(t))
    with pytest.raises(PanoScanError, match="H x 2H"):
        w.write_gt(np.zeros((32, 60), np.float32), np.zeros((32, 60), np.uint8))
    with pytest.raises(PanoScanError, match=r"\[0, 1\]"):
        w.write_gt(np.full((32, 64), 1.5, np.float32), np.zeros((32, 64), np.uint8))
    with pytest.raises(PanoScanError, match="0/1"):
        w.write_gt(np.zeros((32, 64), np.float32), np.full((32, 64), 3, np.uint8))
    with pytest.raises(PanoScanError, match="camera is 65 x 48"):
        w.write_calibration(Camera.pinhole(W + 1, H, 70.0))
    with pytest.raises(PanoScanError, match="reserved"):
        w.set_attrs(schema_version=2)
    with pytest.raises(PanoScanError, match="JSON"):
        w.set_attrs(bad={"x": object()})
    with pytest.raises(PanoScanError, match="frames must be"):
        w.append_frames(np.zeros((2, H, W + 1), np.float32), np.array([0, 1]))
    w.abort()
    assert not any(tmp_path.iterdir())


def test_attrs_json_and_big_values(tmp_path):
    with SceneWriter(tmp_path / "a.h5", width=W, height=H) as w:
        w.set_attrs(nested={"a": [1, 2, {"b": None}], "c": "d"}, tup=(1, 2), none=None, big=2 ** 100,
                    flag=True, name="x", value=np.float32(0.5), arr=np.arange(3), long="z" * 100_000)
    with Scene(tmp_path / "a.h5") as sc:
        a = sc.attrs
    assert a["nested"] == {"a": [1, 2, {"b": None}], "c": "d"} and a["tup"] == [1, 2] and a["none"] is None
    assert a["big"] == 2 ** 100 and a["flag"] is True and a["name"] == "x" and a["value"] == 0.5
    assert a["arr"] == [0, 1, 2] and len(a["long"]) == 100_000
    assert a["git_hash"] and a["created"] and a["panoscan_version"]


# ---------------------------------------------------------------------------------------- atomic writing
def test_abort_leaves_no_file(tmp_path, events):
    w = SceneWriter(tmp_path / "s.h5", width=W, height=H, chunk_events=1000)
    w.write_events(events[:5000])
    assert w.partial_path.exists() and not w.path.exists()
    w.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(PanoScanError, match="closed"):
        w.write_events(events[5000:6000])
    with SceneWriter(tmp_path / "t.h5", width=W, height=H) as w2:  # abort inside `with`: exits quietly
        w2.write_events(events[:10])
        w2.abort()
    assert list(tmp_path.iterdir()) == []


def test_exception_inside_with_leaves_nothing_complete(tmp_path, events):
    path = tmp_path / "s.h5"
    with pytest.raises(RuntimeError, match="boom"), SceneWriter(path, width=W, height=H) as w:
        w.write_events(events[:5000])
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    # an existing complete scene is only replaced by a complete one
    write_scene(path, events[:100])
    before = file_sha256(path)
    with pytest.raises(PanoScanError), SceneWriter(path, width=W, height=H) as w:
        w.write_events(events[:5000])
        w.write_events(events[:10])  # goes back in time
    assert file_sha256(path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_close_returns_final_path_and_is_idempotent(tmp_path, events):
    w = SceneWriter(tmp_path / "s.h5", width=W, height=H)
    w.write_events(events[:10])
    assert w.close() == tmp_path / "s.h5" and w.close() == tmp_path / "s.h5"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_writer_needs_existing_folder(tmp_path):
    with pytest.raises(PanoScanError, match="does not exist"):
        SceneWriter(tmp_path / "nope" / "s.h5", width=W, height=H)


# ----------------------------------------------------------------------------------- foreign / broken files
def _single_line(exc: BaseException, path: Path) -> None:
    msg = str(exc)
    assert "\n" not in msg and str(path) in msg


def test_truncated_file_is_a_format_error(scene_file, tmp_path):
    cut = tmp_path / "cut.h5"
    data = scene_file.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="truncated") as ei:
        Scene(cut)
    _single_line(ei.value, cut)
    probs = validate(cut)
    assert len(probs) == 1 and probs[0].field == "file" and "truncated" in probs[0].message


def test_not_hdf5_is_a_format_error(tmp_path):
    p = tmp_path / "x.h5"
    p.write_text("hello, I am not HDF5\n")
    with pytest.raises(FormatError, match="not a readable HDF5") as ei:
        Scene(p)
    _single_line(ei.value, p)
    with pytest.raises(FormatError, match="no such file"):
        Scene(tmp_path / "missing.h5")


def test_foreign_hdf5_is_a_format_error(tmp_path):
    p = tmp_path / "foreign.h5"
    with h5py.File(p, "w") as f:
        f["events"] = np.zeros((10, 4))  # v2e-style layout
    with pytest.raises(FormatError, match="no schema_version") as ei:
        Scene(p)
    _single_line(ei.value, p)
    assert [pr.field for pr in validate(p)] == ["attrs/schema_version"]


def test_wrong_schema_is_a_format_error(scene_file, tmp_path):
    p = tmp_path / "v2.h5"
    shutil.copy(scene_file, p)
    with h5py.File(p, "r+") as f:
        f.attrs["schema_version"] = 2
    with pytest.raises(FormatError, match="schema version 2") as ei:
        Scene(p)
    _single_line(ei.value, p)


def test_missing_dataset_is_a_format_error(scene_file, tmp_path):
    p = tmp_path / "nomsi.h5"
    shutil.copy(scene_file, p)
    with h5py.File(p, "r+") as f:
        del f["events/ms_to_idx"]
    with pytest.raises(FormatError, match="missing dataset /events/ms_to_idx"):
        Scene(p)


def test_missing_gt_raises_on_access_only(tmp_path, events):
    with SceneWriter(tmp_path / "r.h5", width=W, height=H) as w:
        w.write_events(events[:100])
    with Scene(tmp_path / "r.h5") as sc:
        assert sc.num_events == 100 and not sc.has_gt and sc.gt_linear is None and sc.pano_shape is None
        with pytest.raises(FormatError, match="/gt/luma"):
            _ = sc.gt_luma
        with pytest.raises(FormatError, match="trajectory"):
            _ = sc.trajectory
        with pytest.raises(FormatError, match="K"):
            _ = sc.camera


# -------------------------------------------------------------------------------------------- validator
def _replace(f: h5py.File, name: str, data: np.ndarray) -> None:
    del f[name]
    f[name] = data


def _inject(f: h5py.File, defect: str) -> None:
    if defect == "unsorted_t":
        t = f["events/t"]
        t[30_000] = int(t[29_999]) - 5
    elif defect == "x_out_of_bounds":
        f["events/x"][10] = W
    elif defect == "y_out_of_bounds":
        f["events/y"][11] = H + 3
    elif defect == "bad_polarity":
        f["events/p"][12] = 0
    elif defect == "ms_to_idx_wrong":
        f["events/ms_to_idx"][100] += 1
    elif defect == "ms_to_idx_short":
        _replace(f, "events/ms_to_idx", f["events/ms_to_idx"][:-3])
    elif defect == "x_dtype":
        _replace(f, "events/x", f["events/x"][:].astype(np.int32))
    elif defect == "lengths_differ":
        _replace(f, "events/p", f["events/p"][:-1])
    elif defect == "non_unit_q":
        q = f["trajectory/q"]
        q[5] = q[5] * 1.01
    elif defect == "traj_t_not_increasing":
        t = f["trajectory/t"]
        t[3] = t[2]
    elif defect == "traj_t_int32":
        _replace(f, "trajectory/t", f["trajectory/t"][:].astype(np.int32))
    elif defect == "q_shape":
        _replace(f, "trajectory/q", f["trajectory/q"][:, :3])
    elif defect == "bad_mask_values":
        m = f["gt/mask"][:]
        m[0, 0] = 2
        _replace(f, "gt/mask", m)
    elif defect == "mask_shape":
        _replace(f, "gt/mask", np.zeros((32, 32), np.uint8))
    elif defect == "luma_out_of_range":
        lu = f["gt/luma"][:]
        lu[3, 3] = 1.25
        _replace(f, "gt/luma", lu)
    elif defect == "luma_not_2to1":
        _replace(f, "gt/luma", np.zeros((32, 60), np.float32))
    elif defect == "luma_float64":
        _replace(f, "gt/luma", f["gt/luma"][:].astype(np.float64))
    elif defect == "wrong_schema":
        f.attrs["schema_version"] = 2
    elif defect == "missing_attr":
        del f.attrs["scene_id"]
    elif defect == "source_incomplete":
        f.attrs["source"] = json.dumps({"kind": "folder"})
    elif defect == "missing_K":
        del f["calibration"].attrs["K"]
    elif defect == "bad_distortion":
        f["calibration"].attrs["distortion"] = "fisheye9"
    elif defect == "radtan_coeff_count":
        f["calibration"].attrs["distortion"] = "radtan"
        f["calibration"].attrs["dist_coeffs"] = np.zeros(2)
    elif defect == "frames_t_missing":
        del f["frames_t"]
    else:
        raise AssertionError(defect)


DEFECTS = {
    "unsorted_t": "/events/t", "x_out_of_bounds": "/events/x", "y_out_of_bounds": "/events/y",
    "bad_polarity": "/events/p", "ms_to_idx_wrong": "/events/ms_to_idx", "ms_to_idx_short": "/events/ms_to_idx",
    "x_dtype": "/events/x", "lengths_differ": "/events", "non_unit_q": "/trajectory/q",
    "traj_t_not_increasing": "/trajectory/t", "traj_t_int32": "/trajectory/t", "q_shape": "/trajectory/q",
    "bad_mask_values": "/gt/mask", "mask_shape": "/gt/mask", "luma_out_of_range": "/gt/luma",
    "luma_not_2to1": "/gt/luma", "luma_float64": "/gt/luma", "wrong_schema": "attrs/schema_version",
    "missing_attr": "attrs/scene_id", "source_incomplete": "attrs/source", "missing_K": "/calibration.K",
    "bad_distortion": "/calibration.distortion", "radtan_coeff_count": "/calibration.dist_coeffs",
    "frames_t_missing": "/frames_t",
}


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_validate_catches_each_defect(scene_file, tmp_path, defect):
    assert validate(scene_file) == []
    bad = tmp_path / f"{defect}.h5"
    shutil.copy(scene_file, bad)
    with h5py.File(bad, "r+") as f:
        _inject(f, defect)
    probs = validate(bad)
    fields = [p.field for p in probs]
    assert DEFECTS[defect] in fields, probs
    for p in probs:
        assert p.path == str(bad) and str(p).startswith(f"{bad}: {p.field}: ")


def test_validate_streams_in_blocks(scene_file, tmp_path, monkeypatch, events):
    """Defects are found across block boundaries when the events are read a block at a time."""
    monkeypatch.setattr(fmt.validator, "_BLOCK", 1000)
    assert validate(scene_file) == []
    bad = tmp_path / "b.h5"
    shutil.copy(scene_file, bad)
    with h5py.File(bad, "r+") as f:
        f["events/t"][3000] = int(f["events/t"][2999]) - 1  # first event of the 4th block
        f["events/x"][59_999] = 1000
    msgs = {p.field: p.message for p in validate(bad)}
    assert "first at index 3000" in msgs["/events/t"] and "first at index 59999" in msgs["/events/x"]


def test_validate_trajectory_coverage_and_rate(tmp_path, events):
    p = tmp_path / "s.h5"
    with SceneWriter(p, width=W, height=H) as w:
        w.write_calibration(Camera.pinhole(W, H, 70.0))
        w.write_events(events)
        t = np.arange(0, 500_001, 2000, dtype=np.int64)  # 500 Hz and only half the events' span
        w.write_trajectory(t, yaw_quats(t))
    msgs = [p.message for p in validate(p) if p.field == "/trajectory/t"]
    assert any("1 kHz" in m for m in msgs)
    p2 = tmp_path / "s2.h5"
    with SceneWriter(p2, width=W, height=H) as w:
        w.write_events(events)
        t = np.arange(0, 500_001, 1000, dtype=np.int64)
        w.write_trajectory(t, yaw_quats(t))
    assert any("not the events'" in p.message for p in validate(p2) if p.field == "/trajectory/t")


def test_problem_str_and_dict():
    pr = Problem("a.h5", "/events/t", "not sorted")
    assert str(pr) == "a.h5: /events/t: not sorted"
    assert pr.to_dict() == {"path": "a.h5", "field": "/events/t", "message": "not sorted"}


def test_file_sha256(tmp_path):
    p = tmp_path / "f.bin"
    data = os.urandom(3 << 20) + b"tail"
    p.write_bytes(data)
    assert file_sha256(p) == hashlib.sha256(data).hexdigest()
    with pytest.raises(PanoScanError):
        file_sha256(tmp_path / "missing")
