"""The event simulator: :class:`EventSimulator` holds one sensor's parameters and state; :func:`simulate`.

Output order: within one :meth:`EventSimulator.feed` the events are sorted by t, then by pixel index
``y * width + x`` (so by y, then x), then by the order a pixel generated them. Every event of the frame
interval (t_{k-1}, t_k] has its time in that interval, so the output of a sequence is the same whether its
frames are fed one at a time, in chunks of any size, or all at once, and whatever the number of threads.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.events import EVENT_DTYPE, concat_events, empty_events
from simulator import _kernels as K
from simulator.config import SimulatorConfig
from simulator.core import STATE_FIELDS, new_state, param_vector, pixel_params, scene_key

__all__ = ["EventSimulator", "simulate"]

#: Pixels per block (a block's state, ~100 bytes a pixel, stays in the L2 cache through a chunk of frames).
_BLOCK_PIXELS = 4096
#: At most this many frames per kernel call: the event buffers hold the events of one call.
_MAX_FRAMES_PER_CALL = 64


class EventSimulator:
    """A DVS sensor of ``width`` x ``height`` pixels driven by linear-luminance frames.

    The first frame only initialises the pixels (it yields no events); each later frame yields the events
    of the interval since the previous one. See :mod:`simulator.config` for units and
    :mod:`simulator.core` for the noise model.

    Args:
        width: sensor width in pixels.
        height: sensor height in pixels.
        config: the pixel model (``SimulatorConfig()`` when None).
        seed: non-negative integer; the fixed pattern and every random draw derive from it.
        num_threads: threads for the kernels (None: numba's current setting, ``numba.get_num_threads()``,
            read at each :meth:`feed`). The kernels run in a thread pool of their own (they release the
            GIL), not in numba's threading layer: no OpenMP spin-waiting on a busy machine.
    """

    def __init__(self, width: int, height: int, config: SimulatorConfig | None = None, seed: int = 0, *,
                 num_threads: int | None = None) -> None:
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (1 <= int(v) <= 65535):
                raise PanoScanError(f"EventSimulator {name} must be an integer in [1, 65535], got {v!r}")
        if config is None:
            config = SimulatorConfig()
        if not isinstance(config, SimulatorConfig):
            raise PanoScanError(f"config must be a SimulatorConfig, got {type(config).__name__}")
        if num_threads is not None and (isinstance(num_threads, bool) or not isinstance(num_threads, int)
                                        or num_threads < 1):
            raise PanoScanError(f"num_threads must be a positive integer or None, got {num_threads!r}")
        self.width = int(width)
        self.height = int(height)
        self.config = config
        self._key = scene_key(seed)  # validates the seed
        self.seed = int(seed)
        self.num_threads = num_threads
        self._pix = pixel_params(config, self.width, self.height, self.seed)
        self._prm = param_vector(config)
        npix = self.width * self.height
        nb = max(1, -(-npix // _BLOCK_PIXELS), min(8, npix // 256))  # a few blocks even on small sensors
        edges = np.linspace(0, npix, nb + 1).round().astype(np.int64)
        self._block_lo = edges[:-1].copy()
        self._block_hi = edges[1:].copy()
        self._block_start = np.empty(nb, np.int64)
        self._block_frame = np.zeros(nb, np.int64)
        self._block_n = np.zeros(nb, np.int64)
        self._grow(np.full(nb, max(1024, int(edges[1] - edges[0])), np.int64))
        self._phase = np.zeros(nb, np.uint8)
        self._s_x1 = np.empty(npix, np.float64)  # scratch of the vectorised passes
        self._s_lb = np.empty(npix, np.float64)
        self._s_ok = np.ones(-(-npix // 8) * 8, np.uint8)  # padded to whole words (the walk list skips quiet words)
        self._s_idx = np.empty(npix, np.int32)  # the pixels a block walks
        self._s_dn = np.zeros(npix, np.float64)  # their drift after their next event
        self._s_g = np.zeros((8, npix), np.float64)  # their inputs to it and to their filter
        self._s_lw = np.zeros((9, npix), np.float64)  # their filtered signal at each sub-step's end
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the frames seen so far (the fixed pattern stays)."""
        self._state = new_state(self.width * self.height)
        self._t_prev: int | None = None
        self._frames = 0
        self._events = 0

    @property
    def t_us(self) -> int | None:
        """Time of the last frame fed (None before the first)."""
        return self._t_prev

    @property
    def frames_fed(self) -> int:
        """Number of frames fed since construction or :meth:`reset`."""
        return self._frames

    @property
    def events_emitted(self) -> int:
        """Number of events returned since construction or :meth:`reset`."""
        return self._events

    @property
    def pos_thresholds(self) -> np.ndarray:
        """The per-pixel ON thresholds, (height, width) float32 (a copy)."""
        return self._pix.cpos.reshape(self.height, self.width).copy()

    @property
    def neg_thresholds(self) -> np.ndarray:
        """The per-pixel OFF thresholds, (height, width) float32 (a copy)."""
        return self._pix.cneg.reshape(self.height, self.width).copy()

    @property
    def hot_pixels(self) -> np.ndarray:
        """Boolean (height, width) mask of the hot pixels."""
        return ((self._pix.flags & K.FLAG_HOT) != 0).reshape(self.height, self.width)

    @property
    def dead_pixels(self) -> np.ndarray:
        """Boolean (height, width) mask of the dead pixels."""
        return ((self._pix.flags & K.FLAG_DEAD) != 0).reshape(self.height, self.width)

    def _fingerprint(self) -> str:
        blob = json.dumps({"w": self.width, "h": self.height, "seed": self.seed,
                           "config": dataclasses.asdict(self.config)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def state(self) -> dict[str, Any]:
        """A snapshot of the running state: copies of the per-pixel arrays plus counters.

        Assigning it back (to this simulator or to a new one built with the same size, config and seed)
        continues exactly where the snapshot was taken.
        """
        snap: dict[str, Any] = {k: v.copy() for k, v in self._state.items()}
        snap.update(t_prev_us=self._t_prev, frames=self._frames, events=self._events,
                    fingerprint=self._fingerprint())
        return snap

    @state.setter
    def state(self, snap: dict[str, Any]) -> None:
        if not isinstance(snap, dict):
            raise PanoScanError(f"simulator state must be a dict, got {type(snap).__name__}")
        missing = [k for k in (*STATE_FIELDS, "t_prev_us", "frames", "events", "fingerprint") if k not in snap]
        if missing:
            raise PanoScanError(f"simulator state lacks {', '.join(missing)}")
        if snap["fingerprint"] != self._fingerprint():
            raise PanoScanError("simulator state was saved from a simulator with another size, config or seed")
        npix = self.width * self.height
        arrays = {}
        for name, dt in STATE_FIELDS.items():
            a = np.asarray(snap[name])
            if a.shape != (npix,) or a.dtype != dt:
                raise PanoScanError(f"simulator state {name!r} must be {dt} of shape ({npix},), "
                                    f"got {a.dtype} {a.shape}")
            arrays[name] = a.copy()
        self._state = arrays
        self._t_prev = None if snap["t_prev_us"] is None else int(snap["t_prev_us"])
        self._frames = int(snap["frames"])
        self._events = int(snap["events"])

    # ------------------------------------------------------------------ feeding
    def _grow(self, caps: np.ndarray, keep: bool = True) -> None:
        """Give block b room for ``caps[b]`` events (one buffer, blocks in order), keeping the events they hold.

        Capacities are per block: a block of busy texture needs many times the events of a block of sky, and
        one capacity for all would hold every block at the busiest one's (~0.3 GB more on a busy paper scene).
        ``keep=False``: the events were already gathered, nothing is copied.
        """
        caps = np.asarray(caps, np.int64)
        base = np.zeros(len(caps), np.int64)
        np.cumsum(caps[:-1], out=base[1:])
        total = int(caps.sum())
        if not keep:  # free the old buffers first (peak memory: the new ones alone)
            self._buf_t = self._buf_pix = self._buf_p = None
        buf_t = np.empty(total, np.int64)
        buf_pix = np.empty(total, np.int32)
        buf_p = np.empty(total, np.int8)
        if getattr(self, "_buf_t", None) is not None:
            for b, n in enumerate(self._block_n.tolist()):
                if n:
                    o, d = int(self._block_base[b]), int(base[b])
                    buf_t[d:d + n] = self._buf_t[o:o + n]
                    buf_pix[d:d + n] = self._buf_pix[o:o + n]
                    buf_p[d:d + n] = self._buf_p[o:o + n]
        self._block_base, self._block_cap = base, caps
        self._buf_t, self._buf_pix, self._buf_p = buf_t, buf_pix, buf_p

    def _thread_count(self) -> int:
        if self.num_threads is not None:
            return self.num_threads
        import numba

        return int(numba.get_num_threads())

    def _check(self, frames: Any, t_us: Any, threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
        arr = np.asarray(frames)
        single = arr.ndim == 2
        if single:
            arr = arr[None]
        shape = (self.height, self.width)
        if arr.ndim != 3 or arr.shape[1:] != shape:
            raise PanoScanError(f"frames must be (height, width) = {shape} or (T, height, width), "
                                f"got shape {np.asarray(frames).shape}")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise PanoScanError(f"frames must be real numbers (linear luminance), got dtype {arr.dtype}")
        tt = np.asarray(t_us)
        if single and tt.ndim == 0:
            tt = tt[None]
        if tt.ndim != 1 or tt.shape[0] != arr.shape[0]:
            raise PanoScanError(f"need one timestamp per frame: {arr.shape[0]} frames, timestamps of shape "
                                f"{np.asarray(t_us).shape}")
        if tt.size and not np.issubdtype(tt.dtype, np.integer):
            if not np.all(np.isfinite(tt)) or not np.all(tt == np.round(tt)):
                raise PanoScanError("timestamps must be integer microseconds")
        tt = tt.astype(np.int64)
        if tt.size > 1 and np.any(np.diff(tt) <= 0):
            k = int(np.argmax(np.diff(tt) <= 0))
            raise PanoScanError(f"timestamps must increase strictly: frame {k + 1} at {tt[k + 1]} us follows "
                                f"{tt[k]} us")
        if tt.size and self._t_prev is not None and tt[0] <= self._t_prev:
            raise PanoScanError(f"timestamps must increase strictly: frame at {tt[0]} us follows the previous "
                                f"frame at {self._t_prev} us")
        npix = self.width * self.height
        flat = np.ascontiguousarray(arr, dtype=np.float32).reshape(arr.shape[0], npix)
        if np.issubdtype(arr.dtype, np.floating):
            bad = _first_nonfinite(flat.reshape(-1), threads)
            if bad >= 0:  # values that overflow float32 are reported on the input too
                k, pix = divmod(int(bad), npix)
                y, x = divmod(pix, self.width)
                what = "NaN" if np.isnan(arr[k, y, x]) else "Inf"
                where = f"frame {k} (t={tt[k]} us), " if not single else ""
                raise PanoScanError(f"frame values must be finite: {what} at {where}y={y}, x={x}")
        return flat, tt

    def feed(self, frames: np.ndarray, t_us: int | np.ndarray) -> np.ndarray:
        """Feed one frame (H x W, ``t_us`` an int) or a chunk (T x H x W, ``t_us`` T ints).

        Frames are linear luminance (float32, other real dtypes are converted); negative values count as 0.
        Timestamps are int64 microseconds, strictly increasing across calls. A chunk is processed in one
        kernel call per at most ``_MAX_FRAMES_PER_CALL`` frames (each block of pixels goes through all of
        them while its state is in the cache), so larger chunks amortise the per-call cost.

        Returns:
            the events of the intervals since the previous frame (EVENT_DTYPE), sorted by t (see module).

        Raises:
            PanoScanError: wrong shape, a NaN/Inf value, or timestamps that do not increase. Nothing of the
                chunk is processed then.
        """
        threads = self._thread_count()
        flat, tt = self._check(frames, t_us, threads)
        if flat.shape[0] == 0:
            return empty_events()
        start = 0
        if self._t_prev is None:
            s, pp = self._state, self._pix
            t1 = int(tt[0])
            K.init_pixels(flat[0], t1, self._prm, self._key, pp.cpos, pp.leak_rate, pp.noise_rate, pp.ref_offset,
                          s["i_prev"], s["x_prev"], s["lpf"], s["ref"], s["t_ref"], s["drift"], s["refr_until"],
                          s["noise_next"], s["noise_count"], s["ev_count"])
            self._t_prev = t1
            self._frames += 1
            start = 1
        out = []
        for k in range(start, flat.shape[0], _MAX_FRAMES_PER_CALL):
            part = flat[k:k + _MAX_FRAMES_PER_CALL]
            times = np.empty(part.shape[0] + 1, np.int64)
            times[0] = self._t_prev
            times[1:] = tt[k:k + part.shape[0]]
            out.append(self._run(part, times, threads))
            self._t_prev = int(times[-1])
            self._frames += part.shape[0]
        ev = out[0] if len(out) == 1 else concat_events(out) if out else empty_events()
        self._events += len(ev)
        return ev

    def _run(self, frames: np.ndarray, times: np.ndarray, threads: int) -> np.ndarray:
        """Advance all pixels through ``frames`` (m x n_pixels; ``times`` m + 1) and gather the events."""
        s = self._state
        pp = self._pix
        m = frames.shape[0]
        nb = len(self._block_lo)
        self._block_frame[:] = 0
        self._block_n[:] = 0
        self._phase[:] = 0
        frame_end = np.zeros((nb, m), np.int64)

        def work(blocks: np.ndarray) -> None:
            K.run_blocks(blocks, frames, times, self._prm, self._key, pp.cpos, pp.cneg, pp.leak_rate,
                         pp.noise_rate, pp.p_on, pp.flags, s["i_prev"], s["x_prev"], s["lpf"], s["ref"],
                         s["t_ref"], s["drift"], s["refr_until"], s["noise_next"], s["noise_count"], s["ev_count"],
                         self._block_lo, self._block_hi, self._block_frame, self._block_start, self._phase,
                         self._block_base, self._block_cap, self._buf_t, self._buf_pix, self._buf_p, self._block_n,
                         frame_end,
                         self._s_x1, self._s_lb, self._s_ok, self._s_idx, self._s_dn, self._s_g, self._s_lw)

        todo = np.arange(nb, dtype=np.int64)
        while True:
            _parallel(work, todo, threads)
            todo = np.flatnonzero(self._block_frame < m).astype(np.int64)
            if not len(todo):
                break
            caps = self._block_cap.copy()
            caps[todo] *= 2
            self._grow(caps)  # their buffers filled up: grow them, resume the blocks that stopped
        per_frame = np.diff(frame_end, axis=1, prepend=0).sum(axis=0)
        offsets = np.zeros(m + 1, np.int64)
        np.cumsum(per_frame, out=offsets[1:])
        out = np.empty(int(offsets[-1]), EVENT_DTYPE)
        npix = self.width * self.height

        def gather(ks: np.ndarray) -> None:
            K.gather_frames(int(ks[0]), int(ks[-1]) + 1, self._buf_t, self._buf_pix, self._buf_p, self._block_base,
                            frame_end, times, offsets, self.width, npix, out)

        _parallel(gather, np.arange(m, dtype=np.int64), threads if len(out) > 65536 else 1, contiguous=True)
        busy = self._block_n * 2 > self._block_cap
        if busy.any():  # room for the next chunks; the events are gathered, nothing to copy
            self._grow(np.where(busy, self._block_cap * 2, self._block_cap), keep=False)
        return out


_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def _parallel(fn: Callable[[np.ndarray], None], items: np.ndarray, threads: int, contiguous: bool = False) -> None:
    """Run ``fn`` on groups of ``items`` in ``threads`` threads (the kernels release the GIL).

    One thread: a single call in the caller's thread. Otherwise about four groups per thread, handed out
    as threads become free, so a thread slowed down by another process does not hold the others back.
    ``contiguous`` makes each group a contiguous range (for the gather, which takes ranges).
    """
    threads = max(1, min(int(threads), len(items)))
    if threads == 1:
        fn(items)
        return
    key = (os.getpid(), threads)  # a forked worker does not inherit the parent's threads
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(threads, thread_name_prefix="panoscan-sim")
    n_groups = min(len(items), 4 * threads)
    if contiguous:
        groups = np.array_split(items, n_groups)
    else:  # interleaved: neighbouring blocks (often alike in cost) go to different groups
        groups = [items[g::n_groups] for g in range(n_groups)]
    for f in [_POOLS[key].submit(fn, g) for g in groups if len(g)]:
        f.result()


def _first_nonfinite(values: np.ndarray, threads: int) -> int:
    """Index of the first NaN or Inf of the float32 vector ``values`` (-1: none), in ``threads`` threads."""
    if values.size < (1 << 20) or threads <= 1:
        return int(K.first_nonfinite(values)) if values.size else -1
    n_parts = 4 * threads
    edges = np.linspace(0, values.size, n_parts + 1).astype(np.int64)
    found = np.full(n_parts, -1, np.int64)

    def scan(parts: np.ndarray) -> None:
        for k in parts.tolist():
            i = int(K.first_nonfinite(values[edges[k]:edges[k + 1]]))
            found[k] = -1 if i < 0 else i + int(edges[k])

    _parallel(scan, np.arange(n_parts, dtype=np.int64), threads, contiguous=True)
    hits = found[found >= 0]
    return int(hits.min()) if len(hits) else -1


def simulate(frames: np.ndarray, times_us: np.ndarray, config: SimulatorConfig | None = None, seed: int = 0, *,
             num_threads: int | None = None) -> np.ndarray:
    """Simulate a whole sequence: frames T x H x W (linear luminance), times T int64 us -> events.

    The first frame initialises the sensor; the events cover (times_us[0], times_us[-1]].
    """
    arr = np.asarray(frames)
    if arr.ndim != 3:
        raise PanoScanError(f"frames must be a (T, height, width) stack, got shape {arr.shape}")
    sim = EventSimulator(arr.shape[2], arr.shape[1], config, seed, num_threads=num_threads)
    return sim.feed(arr, times_us)
