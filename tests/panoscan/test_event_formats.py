"""Streaming event decoders (panoscan.pipeline.event_formats): hand-built files, the shared samples, bad input."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from panoscan.errors import PanoScanError
from panoscan.pipeline.event_formats import (
    StreamStats,
    detect_event_format,
    normalise_events,
    open_event_file,
    read_event_file,
)

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "events" / "formats"


# ----------------------------------------------------------------------------------------------- builders
def _evt2_words(events: list[tuple[int, int, int, int]]) -> np.ndarray:
    """(t, x, y, p01) -> EVT 2.0 words with a TIME_HIGH word whenever t >> 6 changes."""
    words, high = [], None
    for t, x, y, p in events:
        if t >> 6 != high:
            high = t >> 6
            words.append((0x8 << 28) | high)
        words.append((p << 28) | ((t & 0x3F) << 22) | (x << 11) | y)
    return np.array(words, dtype="<u4")


def _write_raw(path: Path, header: bytes, words: np.ndarray) -> Path:
    path.write_bytes(header + words.tobytes())
    return path


EV2 = [(100, 3, 4, 1), (130, 5, 6, 0), (200, 7, 8, 1), (5000, 9, 1, 0)]


def test_evt2_hand_built(tmp_path):
    f = _write_raw(tmp_path / "a.raw", b"% evt 2.0\n% geometry 16x12\n% end\n", _evt2_words(EV2))
    assert detect_event_format(f) == "evt2"
    ev, src, st = read_event_file(f)
    assert src.size == (16, 12)
    assert ev["x"].tolist() == [3, 5, 7, 9] and ev["y"].tolist() == [4, 6, 8, 1]
    assert ev["p"].tolist() == [1, -1, 1, -1]
    assert st.t_offset_us == 100 and ev["t"].tolist() == [0, 30, 100, 4900]


def test_evt2_events_before_time_base_are_skipped(tmp_path):
    words = np.concatenate([np.array([(1 << 28) | (2 << 11) | 3], "<u4"), _evt2_words(EV2)])
    f = _write_raw(tmp_path / "a.raw", b"% evt 2.0\n", words)
    src = open_event_file(f)
    n = sum(len(c) for c in src.chunks(16))
    assert n == 4 and src.header["skipped_before_time_base"] == 1


def test_evt3_hand_built_vectors_and_time(tmp_path):
    w = [0x8000 | 1,          # TIME_HIGH 1
         0x6000 | 5,          # TIME_LOW 5 -> t = 4096 + 5
         0x0000 | 7,          # ADDR_Y 7
         0x2000 | 0x800 | 3,  # ADDR_X x=3, p=1
         0x3000 | 10,         # VECT_BASE_X 10, p=0
         0x4000 | 0b101,      # VECT_12: x 10, 12; base -> 22
         0x5000 | 0b1,        # VECT_8: x 22; base -> 30
         0x6000 | 9,          # TIME_LOW 9
         0x2000 | 1]          # ADDR_X x=1, p=0
    f = _write_raw(tmp_path / "b.raw", b"% evt 3.0\n% format EVT3;height=20;width=40\n% end\n", np.array(w, "<u2"))
    ev, src, st = read_event_file(f)
    assert src.format == "evt3" and src.size == (40, 20)
    assert ev["x"].tolist() == [3, 10, 12, 22, 1]
    assert set(ev["y"].tolist()) == {7}
    assert ev["p"].tolist() == [1, -1, -1, -1, -1]
    assert st.t_offset_us == 4101 and ev["t"].tolist() == [0, 0, 0, 0, 4]


def test_evt3_time_high_wrap(tmp_path):
    w = [0x8000 | 4095, 0x6000 | 4095, 0x0000, 0x2000 | 1, 0x8000 | 0, 0x6000 | 1, 0x2000 | 2]
    f = _write_raw(tmp_path / "w.raw", b"% evt 3.0\n", np.array(w, "<u2"))
    ev, _, _ = read_event_file(f, size=(8, 8))
    assert ev["t"].tolist() == [0, 2]  # (1 << 24) + 1 - (4095 << 12 | 4095)


def test_chunking_does_not_change_the_decode(tmp_path):
    rng = np.random.default_rng(3)
    t = np.sort(rng.integers(0, 100_000, 3000))
    evs = [(int(a), int(b), int(c), int(d)) for a, b, c, d in
           zip(t, rng.integers(0, 640, 3000), rng.integers(0, 480, 3000), rng.integers(0, 2, 3000))]
    f = _write_raw(tmp_path / "c.raw", b"% evt 2.0\n", _evt2_words(evs))
    whole = np.concatenate(list(open_event_file(f).chunks(1 << 20)))
    small = np.concatenate(list(open_event_file(f).chunks(37)))
    assert np.array_equal(whole, small) and len(whole) == 3000
    assert np.array_equal(whole["t"], t)


def test_ncaltech_bin(tmp_path):
    def ev(x, y, p, t):
        return bytes([x, y, (p << 7) | ((t >> 16) & 0x7F), (t >> 8) & 0xFF, t & 0xFF])

    data = ev(1, 2, 1, 10) + ev(3, 4, 0, 300) + ev(0, 240, 0, 0) + ev(5, 6, 1, 20)  # overflow marker
    f = tmp_path / "img.bin"
    f.write_bytes(data)
    assert detect_event_format(f) == "ncaltech"
    ev_, src, st = read_event_file(f, size=(240, 180))
    assert ev_["x"].tolist() == [1, 3, 5] and ev_["p"].tolist() == [1, -1, 1]
    assert (ev_["t"] + st.t_offset_us).tolist() == [10, 300, 20 + 8192]


def test_event_utils_hdf5(tmp_path):
    f = tmp_path / "eu.h5"
    with h5py.File(f, "w") as h:
        h.attrs["sensor_resolution"] = np.array([180, 240])  # (height, width)
        g = h.create_group("events")
        g["xs"] = np.array([1, 2, 3], np.int16)
        g["ys"] = np.array([4, 5, 6], np.int16)
        g["ts"] = np.array([1.5, 1.500001, 1.7])
        g["ps"] = np.array([True, False, True])
    assert detect_event_format(f) == "event_utils"
    ev, src, st = read_event_file(f)
    assert src.size == (240, 180) and src.t_unit == "s"
    assert ev["t"].tolist() == [0, 1, 200_000] and st.t_offset_us == 1_500_000
    assert ev["p"].tolist() == [1, -1, 1]


def test_v2e_hdf5_and_npy(tmp_path):
    f = tmp_path / "v2e.h5"
    rows = np.array([[10, 1, 2, 1], [20, 3, 4, 0], [35, 5, 6, 1]], np.uint32)
    with h5py.File(f, "w") as h:
        h.create_dataset("events", data=rows, maxshape=(None, 4))
    assert detect_event_format(f) == "v2e-hdf5"
    ev, _, st = read_event_file(f, size=(8, 8))
    assert ev["t"].tolist() == [0, 10, 25] and ev["p"].tolist() == [1, -1, 1] and st.t_offset_us == 10
    g = tmp_path / "v2e.npy"
    np.save(g, np.array([[0.001, 1, 2, 1], [0.0015, 3, 4, -1]]))
    assert detect_event_format(g) == "v2e-npy"
    ev, _, _ = read_event_file(g, size=(8, 8))
    assert ev["t"].tolist() == [0, 500] and ev["p"].tolist() == [1, -1]


# ---------------------------------------------------------------------------------------------- bad input
def test_truncated_evt2_names_the_byte(tmp_path):
    hdr = b"% evt 2.0\n"
    f = tmp_path / "t.raw"
    words = _evt2_words(EV2)
    f.write_bytes(hdr + words.tobytes()[:-2])
    with pytest.raises(PanoScanError, match=rf"t.raw: byte {len(hdr) + 4 * (len(words) - 1)}: truncated"):
        open_event_file(f)


def test_corrupt_word_names_the_byte(tmp_path):
    words = _evt2_words(EV2)
    words[2] = 0x3 << 28  # type 0x3 is not EVT 2.0
    hdr = b"% evt 2.0\n"
    f = _write_raw(tmp_path / "bad.raw", hdr, words)
    with pytest.raises(PanoScanError, match=rf"byte {len(hdr) + 8}: word 0x30000000 has event type 0x3"):
        read_event_file(f)


def test_wrong_magic(tmp_path):
    f = tmp_path / "nohdr.raw"
    f.write_bytes(_evt2_words(EV2).tobytes())
    with pytest.raises(PanoScanError, match="wrong magic"):
        open_event_file(f)
    g = tmp_path / "x.aedat4"
    g.write_bytes(b"#!AER-DAT4.0\r\n" + b"\0" * 7)
    with pytest.raises(PanoScanError, match="x.aedat4: byte 14: truncated AEDAT 4 header"):
        read_event_file(g)
    h = tmp_path / "y.raw"
    h.write_bytes(b"% evt 3.0\n")
    with pytest.raises(PanoScanError, match="header says EVT3"):
        open_event_file(h, format="evt2")


def test_truncated_ncaltech(tmp_path):
    f = tmp_path / "a.bin"
    f.write_bytes(b"\x01\x02\x80\x00\x10\x03\x04")
    with pytest.raises(PanoScanError, match=r"a.bin: byte 5: truncated"):
        open_event_file(f)


def test_out_of_range_coordinates_name_the_event(tmp_path):
    f = _write_raw(tmp_path / "a.raw", b"% evt 2.0\n% geometry 8x8\n", _evt2_words(EV2))
    with pytest.raises(PanoScanError, match=r"a.raw: event 3: x = 9 outside the sensor \(0 <= x < width 8\)"):
        read_event_file(f)


def _unsorted(tmp_path: Path) -> Path:
    f = tmp_path / "u.h5"
    with h5py.File(f, "w") as h:
        h.create_dataset("events", data=np.array([[10, 1, 1, 1], [30, 1, 1, 1], [20, 2, 2, 0], [40, 3, 3, 1]],
                                                  np.uint32))
    return f


def test_unsorted_sorted_with_count_or_refused(tmp_path):
    f = _unsorted(tmp_path)
    ev, _, st = read_event_file(f, size=(8, 8))
    assert ev["t"].tolist() == [0, 10, 20, 30] and st.resorted == 1 and st.max_lateness_us == 10
    assert ev["x"].tolist() == [1, 2, 1, 3]
    with pytest.raises(PanoScanError, match=r"u.h5: event 2: t = 20 us is before an earlier event's t = 30"):
        read_event_file(f, size=(8, 8), order="refuse")
    g = tmp_path / "late.h5"
    rows = np.stack([np.r_[np.arange(40) * 10, 5], np.ones(41), np.ones(41), np.ones(41)], 1).astype(np.uint32)
    with h5py.File(g, "w") as h:
        h.create_dataset("events", data=rows)
    with pytest.raises(PanoScanError, match=r"late.h5: event 40: t = 5 us arrives more than the reorder window"):
        list(normalise_events(open_event_file(g), size=(8, 8), reorder_window_us=100, chunk_events=16))
    ev, _, st = read_event_file(g, size=(8, 8), reorder_window_us=1000)
    assert st.resorted == 1 and np.all(np.diff(ev["t"]) >= 0) and len(ev) == 41


def test_reorder_across_chunks_bounded(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(5000, dtype=np.int64) * 10
    jitter = t + rng.integers(-30, 30, t.shape)
    jitter[0] = 0
    rows = np.stack([np.maximum(jitter, 0), np.arange(5000) % 7, np.zeros(5000), np.ones(5000)], 1).astype(np.uint32)
    f = tmp_path / "j.h5"
    with h5py.File(f, "w") as h:
        h.create_dataset("events", data=rows)
    st = StreamStats()
    parts = list(normalise_events(open_event_file(f), size=(8, 8), reorder_window_us=100, chunk_events=64, stats=st))
    out = np.concatenate(parts)
    assert len(out) == 5000 and np.all(np.diff(out["t"]) >= 0) and st.resorted > 0
    ref = rows[np.argsort(rows[:, 0], kind="stable")]
    assert np.array_equal(out["t"] + st.t_offset_us, ref[:, 0]) and np.array_equal(out["x"], ref[:, 1])


# ------------------------------------------------------------------------------------ the shared samples
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/events/formats not present")


@needs_shared
def test_evt3_sample_against_its_reference_decode():
    """evt3_sample.npy is expelliarmus 1.1.12's decode. x, y, p and the count agree exactly; its t adds 4096 us
    at every EVT_TIME_LOW decrease (11 in the file, 9 of them small backward steps with no EVT_TIME_HIGH
    change), where we follow the format (t = TIME_HIGH << 12 | TIME_LOW): so ours is monotone and the
    difference is a whole number of 4096 us steps that only grows."""
    ref = np.load(SHARED / "evt3_sample.npy")
    ev, src, st = read_event_file(SHARED / "evt3_sample.raw")
    assert src.size == (1280, 720) and len(ev) == len(ref) == 219596
    assert np.array_equal(ev["x"], ref["x"]) and np.array_equal(ev["y"], ref["y"])
    assert np.array_equal(ev["p"], np.where(ref["p"] > 0, 1, -1))
    diff = ref["t"] - (ev["t"] + st.t_offset_us)
    assert diff[0] == 0 and np.all(diff % 4096 == 0) and np.all(np.diff(diff) >= 0)
    assert len(np.unique(diff)) <= 12 and st.resorted == 0


@needs_shared
def test_evt2_sample_against_expelliarmus():
    expelliarmus = pytest.importorskip("expelliarmus")
    ref = expelliarmus.Wizard(encoding="evt2").read(str(SHARED / "evt2_sample.raw"))
    ev, src, st = read_event_file(SHARED / "evt2_sample.raw")
    assert src.size == (640, 480) and len(ev) == len(ref) == 539481
    assert np.array_equal(ev["t"] + st.t_offset_us, ref["t"]) and np.array_equal(ev["x"], ref["x"])
    assert np.array_equal(ev["y"], ref["y"]) and np.array_equal(ev["p"], np.where(ref["p"] > 0, 1, -1))


@needs_shared
def test_aedat4_sample():
    aedat = pytest.importorskip("aedat")
    parts = [pk["events"] for pk in aedat.Decoder(str(SHARED / "sample.aedat4")) if "events" in pk]
    ref = np.concatenate(parts)
    ev, src, st = read_event_file(SHARED / "sample.aedat4")
    assert src.format == "aedat4" and src.size == (346, 260) and len(ev) == len(ref) == 6676
    assert np.array_equal(ev["t"] + st.t_offset_us, ref["t"].astype(np.int64))
    assert np.array_equal(ev["x"], ref["x"]) and np.array_equal(ev["p"], np.where(ref["on"], 1, -1))


@needs_shared
def test_ncaltech_sample_against_a_plain_decode():
    raw = np.fromfile(SHARED / "faces_easy_0001.bin", dtype=np.uint8).astype(np.int64).reshape(-1, 5)
    keep = raw[:, 1] != 240
    t = ((raw[:, 2] & 0x7F) << 16) | (raw[:, 3] << 8) | raw[:, 4]
    ev, src, st = read_event_file(SHARED / "faces_easy_0001.bin", size=(240, 180))
    assert len(ev) == int(keep.sum()) == 67445
    order = np.argsort(t[keep], kind="stable")
    assert np.array_equal(ev["x"], raw[keep, 0][order]) and np.array_equal(ev["t"] + st.t_offset_us, t[keep][order])
    assert np.array_equal(ev["p"], np.where(raw[keep, 2][order] >> 7, 1, -1))


@needs_shared
def test_plain_hdf5_sample_streams():
    ev, src, st = read_event_file(SHARED / "event.hdf5")  # no size in the file, none checked
    assert src.format == "hdf5" and len(ev) == 17 and st.bounds == (145, 181)
    with pytest.raises(PanoScanError, match=r"event.hdf5: event 16: y = 181 outside the sensor"):
        read_event_file(SHARED / "event.hdf5", size=(240, 180))


@needs_shared
def test_truncated_aedat4_names_the_event(tmp_path):
    pytest.importorskip("aedat")
    data = (SHARED / "sample.aedat4").read_bytes()
    f = tmp_path / "cut.aedat4"
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(PanoScanError, match=r"cut.aedat4: AEDAT 4 decoding failed after event \d+ .*truncated"):
        read_event_file(f)
    g = tmp_path / "hdr.aedat4"
    g.write_bytes(data[:20])
    with pytest.raises(PanoScanError, match=r"hdr.aedat4: byte 14: truncated AEDAT 4 header"):
        open_event_file(g)


def test_capture_of_a_bad_file_leaves_the_dataset_as_it_was(tmp_path):
    from panoscan.pipeline.capture import capture_scene

    good = _write_raw(tmp_path / "good.raw", b"% evt 2.0\n% geometry 16x12\n", _evt2_words(EV2))
    res = capture_scene(good, tmp_path / "ds")
    assert res.record["events"] == 4 and res.attrs["source"]["format"] == "evt2"
    before = {p.name: p.read_bytes() for p in (tmp_path / "ds").rglob("*") if p.is_file()}
    words = _evt2_words(EV2)
    words[-1] = (1 << 28) | (20 << 11) | 3  # x = 20 outside the 16-wide sensor, in the last event
    bad = _write_raw(tmp_path / "bad.raw", b"% evt 2.0\n% geometry 16x12\n", words)
    with pytest.raises(PanoScanError, match=r"bad.raw: event 3: x = 20 outside the sensor"):
        capture_scene(bad, tmp_path / "ds")
    after = {p.name: p.read_bytes() for p in (tmp_path / "ds").rglob("*") if p.is_file()}
    assert after == before  # no partial scene, manifest unchanged
