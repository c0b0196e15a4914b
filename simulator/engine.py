"""The event simulator: :class:`EventSimulator` holds one sensor's parameters and state; :func:`simulate`.

Output order: within one :meth:`EventSimulator.feed` the events are sorted by t, then by pixel index
``y * width + x`` (so by y, then x), then by the order a pixel generated them. Every event of the frame
interval (t_{k-1}, t_k] has its time in that interval, so the output of a sequence is the same whether its
frames are fed one at a time, in chunks of any size, or all at once, and whatever the number of threads.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
from collections.abc import Iterator
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.events import EVENT_DTYPE, concat_events, empty_events
from simulator import _kernels as K
from simulator.config import SimulatorConfig
from simulator.core import STATE_FIELDS, new_state, param_vector, pixel_params, scene_key

__all__ = ["EventSimulator", "simulate"]

_MAX_BLOCKS = 64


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
        num_threads: numba threads for the kernels (None: numba's setting, i.e. ``NUMBA_NUM_THREADS``).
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
        nb = max(1, min(_MAX_BLOCKS, npix // 256))
        edges = np.linspace(0, npix, nb + 1).round().astype(np.int64)
        self._block_lo = edges[:-1].copy()
        self._block_hi = edges[1:].copy()
        self._block_start = np.empty(nb, np.int64)
        self._block_n = np.zeros(nb, np.int64)
        self._cap = 0
        self._grow(max(1024, (2 * npix) // nb))
        self._phase = np.zeros(nb, np.uint8)
        self._s_x1 = np.empty(npix, np.float64)  # scratch of the vectorised passes
        self._s_lb = np.empty(npix, np.float64)
        self._s_ok = np.empty(npix, np.uint8)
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
    def _grow(self, cap: int) -> None:
        self._cap = int(cap)
        size = self._cap * len(self._block_lo)
        self._buf_t = np.empty(size, np.int64)
        self._buf_pix = np.empty(size, np.int32)
        self._buf_p = np.empty(size, np.int8)

    @contextlib.contextmanager
    def _threads(self) -> Iterator[None]:
        if self.num_threads is None:
            yield
            return
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(min(self.num_threads, numba.config.NUMBA_NUM_THREADS))
        try:
            yield
        finally:
            numba.set_num_threads(before)

    def _check(self, frames: Any, t_us: Any) -> tuple[np.ndarray, np.ndarray]:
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
        if np.issubdtype(arr.dtype, np.floating):
            for k in range(arr.shape[0]):  # one frame at a time: no temporary of the chunk's size
                if not np.isfinite(arr[k]).all():
                    y, x = np.argwhere(~np.isfinite(arr[k]))[0]
                    what = "NaN" if np.isnan(arr[k, y, x]) else "Inf"
                    where = f"frame {k} (t={tt[k]} us), " if not single else ""
                    raise PanoScanError(f"frame values must be finite: {what} at {where}y={y}, x={x}")
        return arr, tt

    def feed(self, frames: np.ndarray, t_us: int | np.ndarray) -> np.ndarray:
        """Feed one frame (H x W, ``t_us`` an int) or a chunk (T x H x W, ``t_us`` T ints).

        Frames are linear luminance (float32, other real dtypes are converted); negative values count as 0.
        Timestamps are int64 microseconds, strictly increasing across calls.

        Returns:
            the events of the intervals since the previous frame (EVENT_DTYPE), sorted by t (see module).

        Raises:
            PanoScanError: wrong shape, a NaN/Inf value, or timestamps that do not increase. Nothing of the
                chunk is processed then.
        """
        arr, tt = self._check(frames, t_us)
        out = []
        with self._threads():
            for k in range(arr.shape[0]):
                frame = np.ascontiguousarray(arr[k], dtype=np.float32).reshape(-1)
                out.append(self._step(frame, int(tt[k])))
        ev = concat_events(out)
        self._events += len(ev)
        return ev

    def _step(self, frame: np.ndarray, t1: int) -> np.ndarray:
        s = self._state
        pp = self._pix
        if self._t_prev is None:
            K.init_pixels(frame, t1, self._prm, self._key, pp.cpos, pp.leak_rate, pp.noise_rate, pp.ref_offset,
                          s["i_prev"], s["x_prev"], s["lpf"], s["ref"], s["t_ref"], s["drift"], s["refr_until"],
                          s["noise_next"], s["noise_count"], s["ev_count"])
            self._t_prev = t1
            self._frames += 1
            return empty_events()
        t0 = self._t_prev
        self._block_start[:] = self._block_lo
        self._phase[:] = 0
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        while True:
            self._block_n[:] = 0
            K.step_frame(frame, t0, t1, self._prm, self._key, pp.cpos, pp.cneg, pp.leak_rate, pp.noise_rate,
                         pp.p_on, pp.flags, s["i_prev"], s["x_prev"], s["lpf"], s["ref"], s["t_ref"], s["drift"],
                         s["refr_until"], s["noise_next"], s["noise_count"], s["ev_count"],
                         self._block_lo, self._block_start, self._block_hi, self._phase, self._cap,
                         self._buf_t, self._buf_pix,
                         self._buf_p, self._block_n, self._s_x1, self._s_lb, self._s_ok)
            done = bool(np.all(self._block_start == self._block_hi))
            if done and not parts:
                out = np.empty(int(self._block_n.sum()), EVENT_DTYPE)
                K.gather_sorted(self._buf_t, self._buf_pix, self._buf_p, self._block_n, self._cap, t0, t1,
                                self.width, self.width * self.height, out)
                break
            # a block's buffer filled up: keep what was written, grow the buffers, resume the rest
            idx = np.concatenate([np.arange(b * self._cap, b * self._cap + n)
                                  for b, n in enumerate(self._block_n.tolist())])
            parts.append((self._buf_t[idx].copy(), self._buf_pix[idx].copy(), self._buf_p[idx].copy()))
            if done:
                t = np.concatenate([q[0] for q in parts])
                pix = np.concatenate([q[1] for q in parts])
                pol = np.concatenate([q[2] for q in parts])
                order = np.lexsort((pix, t))  # stable: ties keep the generation order
                out = np.empty(len(t), EVENT_DTYPE)
                out["t"] = t[order]
                out["x"] = pix[order] % self.width
                out["y"] = pix[order] // self.width
                out["p"] = pol[order]
                break
            self._grow(self._cap * 2)
        self._t_prev = t1
        self._frames += 1
        return out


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
