"""The simulator as a machine: chunking invariance, determinism, state, buffers, validation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from panoscan.errors import PanoScanError, UnknownNameError
from simulator import EventSimulator, RandomizationRanges, SimulatorConfig, simulate
from tests.simulator.conftest import moving_scene

BUSY = dataclasses.replace(SimulatorConfig.preset("noisy"), refractory_us=300.0, hot_pixel_fraction=0.01,
                           dead_pixel_fraction=0.01, shot_noise_rate_hz=50.0, leak_rate_hz=5.0, cutoff_hz=400.0)


def _feed_chunks(frames, t, sizes, cfg=BUSY, seed=7, **kw):
    sim = EventSimulator(frames.shape[2], frames.shape[1], cfg, seed, **kw)
    out, i, k = [], 0, 0
    while i < len(frames):
        n = sizes[k % len(sizes)]
        out.append(sim.feed(frames[i:i + n], t[i:i + n]))
        i += n
        k += 1
    return np.concatenate(out)


def test_chunking_does_not_change_the_events(rng):
    frames, t = moving_scene(rng, n=45)
    whole = simulate(frames, t, BUSY, seed=7)
    assert len(whole) > 2000
    sim = EventSimulator(32, 24, BUSY, 7)
    one = np.concatenate([sim.feed(f, int(tk)) for f, tk in zip(frames, t)])
    assert np.array_equal(one, whole)
    for sizes in ([2], [5, 1, 9], [44, 1]):
        assert np.array_equal(_feed_chunks(frames, t, sizes), whole), sizes


def test_thread_count_does_not_change_the_events(rng):
    frames, t = moving_scene(rng, n=20, h=40, w=80)
    a = simulate(frames, t, BUSY, seed=3, num_threads=1)
    b = simulate(frames, t, BUSY, seed=3, num_threads=2)
    assert len(a) > 1000 and np.array_equal(a, b)


def test_determinism_and_seed(rng):
    frames, t = moving_scene(rng, n=20)
    a = simulate(frames, t, BUSY, seed=1)
    assert np.array_equal(a, simulate(frames, t, BUSY, seed=1))
    assert not np.array_equal(a, simulate(frames, t, BUSY, seed=2))


def test_state_roundtrip_continues_identically(rng):
    frames, t = moving_scene(rng, n=30)
    sim = EventSimulator(32, 24, BUSY, seed=9)
    first = sim.feed(frames[:12], t[:12])
    snap = sim.state
    rest_a = sim.feed(frames[12:], t[12:])
    other = EventSimulator(32, 24, BUSY, seed=9)
    other.state = snap
    rest_b = other.feed(frames[12:], t[12:])
    assert len(rest_a) > 500 and np.array_equal(rest_a, rest_b)
    assert np.array_equal(np.concatenate([first, rest_a]), simulate(frames, t, BUSY, seed=9))
    # the snapshot is a copy, and refuses a simulator built differently
    sim.state = snap
    assert np.array_equal(sim.feed(frames[12:], t[12:]), rest_a)
    with pytest.raises(PanoScanError, match="another size, config or seed"):
        EventSimulator(32, 24, BUSY, seed=10).state = snap


def _walking_all(sim: EventSimulator) -> EventSimulator:
    """The kernels' verification switch: every pixel walked, none committed by the vectorised passes."""
    from simulator import _kernels as K

    sim._prm[K.PRM["walk_all"]] = 1.0
    return sim


def test_vectorised_passes_only_speed_up_the_walk(rng):
    """Walking every pixel gives the events the passes give (sub-steps, noise, hot and dead pixels, refractory).

    With ``filter_quiet_tolerance`` 0 the passes commit only what the walk would: stream and state are
    identical (leak off: the walk re-anchors the drifting reference of a pixel it visits, which rounds
    differently). With a tolerance, quiet pixels advance in one step and the states part within it, so from
    a common state every interval's events must be identical.
    """
    frames, t = moving_scene(rng, n=40)
    frames = frames * np.float32(3.0)  # brights at full bandwidth, darks near the knee: counts 2 to 4
    exact = dataclasses.replace(BUSY, leak_rate_hz=0.0, filter_quiet_tolerance=0.0)
    a = EventSimulator(32, 24, exact, seed=4)
    b = _walking_all(EventSimulator(32, 24, exact, seed=4))
    ev_a, ev_b = a.feed(frames, t), b.feed(frames, t)
    assert len(ev_a) > 2000 and np.array_equal(ev_a, ev_b)
    for k in ("lpf", "ref", "noise_count", "ev_count"):
        assert np.array_equal(a.state[k], b.state[k], equal_nan=True), k

    assert _parted_intervals(frames, t, dataclasses.replace(BUSY, filter_quiet_tolerance=1e-3)) > 100


def _parted_intervals(frames, t, cfg) -> int:
    """Feed interval after interval; each from a common state with and without every pixel walked.

    Asserts every interval's events are identical; returns how many pixel states parted (one-step pixels).
    """
    run = EventSimulator(frames.shape[2], frames.shape[1], cfg, seed=4)
    run.feed(frames[:2], t[:2])
    parted = 0
    for k in range(2, len(t)):
        walk = _walking_all(EventSimulator(frames.shape[2], frames.shape[1], cfg, seed=4))
        walk.state = run.state
        ev_w = walk.feed(frames[k], int(t[k]))
        ev_r = run.feed(frames[k], int(t[k]))
        assert np.array_equal(ev_r, ev_w), k
        parted += int(np.sum(run.state["lpf"] != walk.state["lpf"]))
    return parted


@pytest.mark.parametrize("fields", [dict(lin_log_threshold=0.0, cutoff_hz=400.0),  # pure log: a -> 0 in the dark
                                    dict(max_filter_substeps=16, filter_substep_fraction=0.1, cutoff_hz=900.0),
                                    dict(max_filter_substeps=1, cutoff_hz=900.0),
                                    dict(filter_substep_fraction=0.6, cutoff_hz=90.0)])  # a_max 0.57: in [0.5, frac]
def test_quiet_tests_hold_across_the_filter_settings(rng, fields):
    """The quiet tests never hide an event, whatever the filter settings.

    Pure log with very dark pixels, many sub-steps, none, and frames whose one step needs the exponential
    without sub-steps.
    """
    frames, t = moving_scene(rng, n=16)
    frames = frames * np.float32(2.0)
    frames[:, :4] *= np.float32(1e-4)
    _parted_intervals(frames, t, dataclasses.replace(SimulatorConfig(), **fields))


def test_buffer_overflow_resumes_exactly(rng):
    frames, t = moving_scene(rng, n=25)
    frames = frames ** 3
    frames[:, 16:] = frames[:1, 16:]  # the bottom rows stay still: their blocks need little room
    whole = simulate(frames, t, BUSY, seed=5)
    sim = EventSimulator(32, 24, BUSY, seed=5)
    sim._grow(np.full(len(sim._block_cap), 8))  # tiny per-block buffers: nearly every frame overflows and resumes
    small = np.concatenate([sim.feed(f, int(tk)) for f, tk in zip(frames, t)])
    assert (sim._block_cap > 8).any() and len(set(sim._block_cap.tolist())) > 1  # grown per block
    assert np.array_equal(small, whole)


def test_first_frame_yields_nothing_and_times_stay_inside_intervals(rng):
    frames, t = moving_scene(rng, n=10, dt_us=7)
    sim = EventSimulator(32, 24, SimulatorConfig.preset("clean"), seed=0)
    assert len(sim.feed(frames[0], int(t[0]))) == 0
    for k in range(1, 10):
        ev = sim.feed(frames[k], int(t[k]))
        assert np.all((ev["t"] > t[k - 1]) & (ev["t"] <= t[k]))


# ----------------------------------------------------------------------------- config and validation
@pytest.mark.parametrize("field,value", [
    ("pos_threshold", -0.1), ("neg_threshold", 0.0), ("threshold_sigma", -0.01), ("cutoff_hz", -1.0),
    ("cutoff_hz", math.nan), ("leak_rate_hz", math.inf), ("shot_noise_rate_hz", -5.0), ("refractory_us", -1.0),
    ("hot_pixel_fraction", 1.5), ("dead_pixel_fraction", -0.1), ("intensity_scale", 0.0),
    ("lin_log_threshold", -1.0), ("max_filter_substeps", 0), ("leak_jitter", math.nan),
    ("pos_threshold", "0.2"), ("random_initial_reference", "yes"),
])
def test_bad_config_values_name_the_field(field, value):
    with pytest.raises(PanoScanError, match=field):
        dataclasses.replace(SimulatorConfig(), **{field: value})


def test_presets():
    assert set(SimulatorConfig.presets()) == {"ideal", "clean", "noisy", "davis346", "dvxplorer"}
    ideal = SimulatorConfig.preset("ideal")
    assert (ideal.threshold_sigma, ideal.cutoff_hz, ideal.leak_rate_hz, ideal.shot_noise_rate_hz,
            ideal.refractory_us, ideal.lin_log_threshold, ideal.random_initial_reference) == (0, 0, 0, 0, 0, 0, False)
    noisy = SimulatorConfig.preset("noisy")
    assert (noisy.threshold_sigma, noisy.cutoff_hz, noisy.leak_rate_hz, noisy.shot_noise_rate_hz) == (0.05, 30, 0.1, 5)
    assert SimulatorConfig.preset("clean", cutoff_hz=100.0).cutoff_hz == 100.0
    with pytest.raises(UnknownNameError, match="did you mean 'noisy'"):
        SimulatorConfig.preset("noisey")
    with pytest.raises(UnknownNameError):
        SimulatorConfig.preset("clean", bogus=1)


def test_randomized_draws_inside_the_ranges():
    r = RandomizationRanges()
    cfgs = [SimulatorConfig.randomized(np.random.default_rng(i)) for i in range(300)]
    pos = np.array([c.pos_threshold for c in cfgs])
    ratio = np.array([c.neg_threshold / c.pos_threshold for c in cfgs])
    assert pos.min() >= r.pos_threshold[0] and pos.max() <= r.pos_threshold[1] and pos.std() > 0.05
    assert abs(ratio.mean() - 1) < 0.03 and abs(ratio.std() - 0.1) < 0.03
    for name in ("threshold_sigma", "cutoff_hz", "leak_rate_hz", "shot_noise_rate_hz", "refractory_us"):
        v = np.array([getattr(c, name) for c in cfgs])
        lo, hi = getattr(r, name)
        assert v.min() >= lo and v.max() <= hi and v.std() > 0, name
    defects = np.mean([c.hot_pixel_fraction > 0 for c in cfgs])
    assert defects < 0.05
    always = RandomizationRanges(hot_dead_probability=1.0)
    c = SimulatorConfig.randomized(np.random.default_rng(0), always)
    assert (c.hot_pixel_fraction, c.dead_pixel_fraction) == (5e-4, 5e-3)
    assert SimulatorConfig.randomized(np.random.default_rng(5)) == SimulatorConfig.randomized(np.random.default_rng(5))
    with pytest.raises(PanoScanError, match="cutoff_hz"):
        RandomizationRanges(cutoff_hz=(900.0, 30.0))


@pytest.mark.parametrize("threads", [1, 2])
def test_first_bad_value_of_a_large_chunk_is_reported(threads):
    # >= 2^20 values: the check runs in parts (one per thread group); the earliest bad value must win
    sim = EventSimulator(128, 64, SimulatorConfig.preset("clean"), num_threads=threads)
    chunk = np.full((160, 64, 128), 0.5, np.float32)
    chunk[150, 1, 2] = np.nan  # in a late part
    chunk[97, 60, 100] = np.inf  # the first one, in an earlier part
    with pytest.raises(PanoScanError, match=r"Inf at frame 97 .*y=60, x=100"):
        sim.feed(chunk, np.arange(160) * 1000)
    chunk[97, 60, 100] = 0.5
    with pytest.raises(PanoScanError, match=r"NaN at frame 150 .*y=1, x=2"):
        sim.feed(chunk, np.arange(160) * 1000)
    assert sim.frames_fed == 0


def test_bad_frames_and_times_get_clear_errors():
    sim = EventSimulator(8, 6, SimulatorConfig.preset("clean"))
    f = np.full((6, 8), 0.5, np.float32)
    with pytest.raises(PanoScanError, match=r"\(height, width\) = \(6, 8\)"):
        sim.feed(np.zeros((8, 6), np.float32), 0)
    bad = f.copy()
    bad[2, 3] = np.nan
    with pytest.raises(PanoScanError, match="NaN at y=2, x=3"):
        sim.feed(bad, 0)
    bad[2, 3] = np.inf
    with pytest.raises(PanoScanError, match="Inf at frame 1"):
        sim.feed(np.stack([f, bad]), [0, 10])
    assert sim.frames_fed == 0  # nothing of a bad chunk is processed
    sim.feed(f, 100)
    with pytest.raises(PanoScanError, match="increase strictly"):
        sim.feed(f, 100)
    with pytest.raises(PanoScanError, match="increase strictly"):
        sim.feed(np.stack([f, f]), [200, 150])
    with pytest.raises(PanoScanError, match="one timestamp per frame"):
        sim.feed(np.stack([f, f]), [200])
    with pytest.raises(PanoScanError, match="integer microseconds"):
        sim.feed(f, 200.5)
    with pytest.raises(PanoScanError, match="seed"):
        EventSimulator(8, 6, seed=-1)
    with pytest.raises(PanoScanError, match="width"):
        EventSimulator(0, 6)
    # negative values count as black, they are not an error
    assert sim.feed(np.full((6, 8), -1.0, np.float32), 300).dtype.names == ("x", "y", "t", "p")
