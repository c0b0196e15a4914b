"""How much disk and time a generate run takes: the check before a run, and ``--dry-run``'s calibrated estimate.

Two estimates, for two uses:

- :func:`disk_estimate` is cheap (no rendering) and runs before every ``generate``: the mean size of the
  folder's complete scenes when it has some (a resumed run), else an analytic size from the preset's own
  statistics (planned frames of a sample of its scans, the sensor's pixels, the rates below).
  :func:`check_disk` refuses a run that would not fit on the output's filesystem.
- :func:`calibrate` and :func:`dry_run_estimate` are ``--dry-run``'s: scene 0 is made in three cuts, each
  timed in CPU seconds (the process's threads and its children: a busy machine slows a measurement's wall
  time, not its CPU time), and the cuts' per-frame costs, events and bytes are scaled to the frame counts
  that a sample of the scenes still to make plan.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.errors import PanoScanError
from panoscan.pipeline.generate_config import GenerateConfig, draw_scan, resolve_sensor, scene_seeds
from panoscan.pipeline.generate_scene import cpu_seconds
from renderers.sampling import plan_render_times

__all__ = ["EVENTS_PER_PIXEL_FRAME", "BYTES_PER_EVENT", "DiskEstimate", "disk_estimate", "free_bytes",
           "check_disk", "format_bytes", "SAMPLE_SCANS", "SAMPLE_SCANS_DRY_RUN", "sample_indices",
           "iter_expected_frames", "scan_statistics", "Calibration", "calibrate", "dry_run_estimate", "busy_note"]

#: Events a sensor pixel makes per rendered frame (``max_px`` 1), for the analytic size: measured 0.09 on the
#: paper preset's scene 0 (130 M events, 4674 frames, 640 x 480) and 0.14 on a quick scene (6.4 M, 1047
#: frames, 240 x 180); the larger share errs on the side of a full disk.
EVENTS_PER_PIXEL_FRAME = 0.12
#: Bytes of a stored event (x, y, t, p; shuffled and gzip-compressed): 2.85 on both scenes above.
BYTES_PER_EVENT = 2.9
#: A scene file's bytes that no frame makes: HDF5 structure, calibration, attributes.
SCENE_OVERHEAD_BYTES = 64_000
#: Scans drawn to learn a config's frame counts (evenly over the scenes to make; ~0.25 CPU-s each for paper):
#: before a run, and for ``--dry-run``.
SAMPLE_SCANS = 16
SAMPLE_SCANS_DRY_RUN = 64


def format_bytes(n_bytes: float) -> str:
    """``n_bytes`` in kB, MB, GB or TB (decimal units, as disks are sold)."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.2f} {unit}"
    return f"{n_bytes:.0f} B"


def sample_indices(pending: list[int], n: int) -> list[int]:
    """Up to ``n`` of ``pending``, evenly spread (all of them when there are no more)."""
    m = len(pending)
    if m == 0:
        return []
    return sorted({pending[i] for i in np.linspace(0, m - 1, num=min(m, n)).astype(int).tolist()})


def _planned_scans(cfg: GenerateConfig, indices: list[int]) -> Iterator[tuple[int, float]]:
    """(planned frames, scan seconds) of each scene of ``indices``: its scan is drawn, nothing is rendered."""
    camera = resolve_sensor(cfg.sensor)
    for index in indices:
        traj = draw_scan(cfg, scene_seeds(cfg.seed, index)["scan"])
        times = plan_render_times(traj, camera, max_px=cfg.max_px, min_rate_hz=cfg.min_rate_hz)
        yield len(times), traj.duration_us * 1e-6


def iter_expected_frames(cfg: GenerateConfig, indices: list[int]) -> Iterator[int]:
    """The planned frame count of each scene (drawing its scan only; nothing is rendered)."""
    for frames, _ in _planned_scans(cfg, indices):
        yield frames


def scan_statistics(cfg: GenerateConfig, indices: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(planned frames, scan seconds) of the scenes ``indices``: their scans are drawn, nothing is rendered."""
    stats = list(_planned_scans(cfg, indices))
    return (np.asarray([f for f, _ in stats], dtype=float), np.asarray([s for _, s in stats], dtype=float))


@dataclass(frozen=True)
class DiskEstimate:
    """What a run's scenes will take on disk: ``per_scene`` bytes for each of ``scenes``, and how that was found."""

    scenes: int
    per_scene: float
    how: str

    @property
    def total(self) -> float:
        """Bytes of all the scenes."""
        return self.scenes * self.per_scene


def analytic_scene_bytes(cfg: GenerateConfig, frames: float, seconds: float) -> float:
    """The analytic size of a scene of ``frames`` planned frames and a ``seconds``-long scan.

    Events: sensor pixels x frames x :data:`EVENTS_PER_PIXEL_FRAME` x :data:`BYTES_PER_EVENT`; stored
    frames (``--frames``): 4 bytes a pixel each; ground truth: 5 bytes a pixel (luma and mask); trajectory:
    40 bytes a sample; plus :data:`SCENE_OVERHEAD_BYTES`. Event counts depend on the world's texture and the
    drawn thresholds, which only rendering shows: ``--dry-run`` measures them.
    """
    camera = resolve_sensor(cfg.sensor)
    pixels = camera.width * camera.height
    n_bytes = SCENE_OVERHEAD_BYTES + pixels * frames * EVENTS_PER_PIXEL_FRAME * BYTES_PER_EVENT
    if cfg.store_frames:
        stored = frames if cfg.frame_every_ms is None else min(frames, seconds * 1e3 / cfg.frame_every_ms + 1)
        n_bytes += 4.0 * pixels * stored
    n_bytes += 5.0 * int(cfg.gt_height) * 2 * int(cfg.gt_height)
    n_bytes += 40.0 * seconds * float(cfg.trajectory_rate_hz)
    return float(n_bytes)


def disk_estimate(cfg: GenerateConfig, pending: list[int], records: dict[str, Any] | None = None) -> DiskEstimate:
    """The disk the scenes ``pending`` will take (see the module's docstring for the two ways).

    Args:
        cfg: the dataset config.
        pending: indices of the scenes still to make.
        records: the manifest's scene records; the complete ones' ``bytes`` are a measurement of this very
            config, preferred to the analytic size.
    """
    sizes = [float(r["bytes"]) for r in (records or {}).values()
             if isinstance(r, dict) and r.get("status") == "complete" and r.get("bytes")]
    if not pending:
        return DiskEstimate(0, 0.0, "nothing to make")
    if sizes:
        return DiskEstimate(len(pending), float(np.mean(sizes)), f"the mean of the {len(sizes)} complete scenes here")
    frames, seconds = scan_statistics(cfg, sample_indices(pending, SAMPLE_SCANS))
    per = float(np.mean([analytic_scene_bytes(cfg, f, s) for f, s in zip(frames, seconds)]))
    return DiskEstimate(len(pending), per, f"{frames.mean():.0f} planned frames of {cfg.sensor} at "
                                           f"{EVENTS_PER_PIXEL_FRAME} events a pixel and {BYTES_PER_EVENT} B an event")


def free_bytes(path: str | os.PathLike[str]) -> int:
    """Free bytes of the filesystem ``path`` is on (or will be: its nearest existing parent's)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return int(shutil.disk_usage(p).free)


def check_disk(estimate: DiskEstimate, out: str | os.PathLike[str], *, force: bool = False) -> None:
    """Raise unless ``estimate`` fits into the free space of ``out``'s filesystem (``force`` skips the check).

    Raises:
        PanoScanError: the estimate exceeds the free space; the message names both and ``--force``.
    """
    if force or estimate.scenes == 0:
        return
    free = free_bytes(out)
    if estimate.total > free:
        raise PanoScanError(
            f"--out {out}: the {estimate.scenes} scenes to make need about {format_bytes(estimate.total)} "
            f"({format_bytes(estimate.per_scene)} a scene: {estimate.how}), but its filesystem has "
            f"{format_bytes(free)} free; free some space, lower --n, or give --force to generate anyway")


# --- the dry run ---------------------------------------------------------------------------------------
#: The stages whose cost grows with the frames; the others are paid once a scene.
PER_FRAME_STAGES = ("render", "simulate", "write")


@dataclass
class Calibration:
    """What ``--dry-run`` measured: three cuts of one scene (their records) and the machine while it did.

    Each cut's record has ``frames``, ``events``, ``bytes``, ``timings`` (wall seconds per stage) and
    ``cpu_timings`` (CPU seconds per stage); the estimate reads the CPU ones only.

    Attributes:
        warmup: the first cut (it renders the panorama, which the other two reuse).
        short: the second cut (about half the third's frames).
        long: the third cut.
        full_frames: the frames the whole calibration scene plans.
        wall_seconds: the calibration's wall time.
        cpu_seconds: its CPU time.
        load: the 1-minute load average before and after it (None where the system has none).
        cores: the machine's cores.
        threads: the threads the calibration ran with.
        kernels: the Dr.Jit kernel builds it saw (empty without Dr.Jit).
    """

    warmup: dict[str, Any]
    short: dict[str, Any]
    long: dict[str, Any]
    full_frames: int
    wall_seconds: float
    cpu_seconds: float
    load: tuple[float, float] | None
    cores: int
    threads: int
    kernels: dict[str, Any] = field(default_factory=dict)


def _load() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):  # no load average on this system
        return None


def calibrate(cfg: GenerateConfig, tmp: str | os.PathLike[str], *, threads: int,
              make_scene: Callable[..., dict[str, Any]], kernels: Any = None) -> Calibration:
    """Make three cuts of scene 0 into ``tmp`` (a warm-up, then about 120 and 240 frames) and time them.

    ``make_scene`` is :func:`panoscan.pipeline.generate_scene.make_scene` (a parameter, so a test can feed
    its own); ``kernels`` a context manager that counts Dr.Jit kernel builds around the warm-up.
    """
    import contextlib

    load0 = _load()
    full = next(iter_expected_frames(cfg, [0]))
    n_a = max(2, min(full, 240))
    n_b = max(1, n_a // 2)
    wall0, cpu0 = time.perf_counter(), cpu_seconds()
    seen: dict[str, Any] = {}
    with kernels() if kernels is not None else contextlib.nullcontext(seen) as seen:
        warmup = make_scene(cfg, 0, tmp, max_frames=max(1, n_b // 4))
    short = make_scene(cfg, 0, tmp, max_frames=n_b)
    long = make_scene(cfg, 0, tmp, max_frames=n_a)
    wall, cpu = time.perf_counter() - wall0, cpu_seconds() - cpu0
    load1 = _load()
    load = None if load0 is None or load1 is None else (load0, load1)
    return Calibration(warmup, short, long, int(full), wall, cpu, load, os.cpu_count() or 1, int(threads),
                       dict(seen or {}))


def busy_note(cal: Calibration) -> str | None:
    """Why the calibration's machine looked busy, or None where it did not.

    Busy: a load average above its cores, or a wall time more than 1.5 x the CPU time (the calibration got
    less than two thirds of a core).

    Other work on the machine leaves CPU seconds about as they are (caches and memory bandwidth shared
    with it excepted), but says that the run itself, on such a machine, takes longer than the estimate.
    """
    why = []
    if cal.load is not None and max(cal.load) > cal.cores:
        why.append(f"load average {max(cal.load):.1f} on {cal.cores} cores")
    if cal.wall_seconds > 1.5 * max(cal.cpu_seconds, 1e-9):
        why.append(f"{cal.wall_seconds:.1f} s wall for {cal.cpu_seconds:.1f} CPU-s")
    if not why:
        return None
    return (f"the machine was busy while calibrating ({'; '.join(why)}): the estimate is in CPU time, which "
            "that changes little, but the run takes longer than it says while the machine stays this busy")


def _stage_sum(rec: dict[str, Any], names: tuple[str, ...]) -> float:
    return sum(float(rec["cpu_timings"].get(k, 0.0)) for k in names)


def dry_run_estimate(cal: Calibration, frames: np.ndarray, pending: int, parallel_tasks: int) -> dict[str, Any]:
    """The time and disk of ``pending`` scenes on ``parallel_tasks`` tasks, from a calibration's CPU times.

    How it scales (each figure from the cuts' CPU seconds, never their wall time):

    - CPU a frame: the per-frame stages' (:data:`PER_FRAME_STAGES`) CPU difference of the long and short cut
      over their frame difference (at least half the long cut's mean); its range: the same for the short cut's
      frames and for the long cut's further ones, on which the scan sees other content.
    - CPU once a scene: the long cut's other stages, and the panorama's cost from the warm-up (the other
      cuts reuse its panorama).
    - Events a frame: the long cut's; range: the two halves'. Bytes: a fixed part and a cost an event, from
      the two cuts' sizes and event counts.
    - Frames: the planned frames ``frames`` of a sample of the scenes to make (their scans drawn, nothing
      rendered): the mean for the totals; for one scene the range spans their 10th to 90th percentile too.
    - Time: CPU seconds x scenes / ``parallel_tasks``: each task on a core of its own. A task's threads beyond
      one make it faster where cores are to spare; more tasks than cores make it slower.

    Returns:
        The estimate as ``--dry-run --json`` prints it.
    """
    w, b, a = cal.warmup, cal.short, cal.long
    k = max(1, int(parallel_tasks))
    fa, fb = max(int(a["frames"]), 1), max(int(b["frames"]), 1)
    df = max(fa - fb, 1)
    cost_a, cost_b = _stage_sum(a, PER_FRAME_STAGES), _stage_sum(b, PER_FRAME_STAGES)
    floor = 0.5 * cost_a / fa
    s_frame = max((cost_a - cost_b) / df, floor)
    s_halves = (max(cost_b / fb, floor), s_frame)
    fixed = {n: float(v) for n, v in a["cpu_timings"].items() if n not in PER_FRAME_STAGES and n != "setup"}
    fixed["source"] = max(float(r["cpu_timings"].get("source", 0.0)) for r in (w, b, a))
    s_fixed = sum(fixed.values())
    ev_a, ev_b = int(a.get("events", 0)), int(b.get("events", 0))
    e_frame = ev_a / fa
    e_halves = (ev_b / fb, (ev_a - ev_b) / df)
    if ev_a > ev_b:
        b_event = max((float(a["bytes"]) - float(b["bytes"])) / (ev_a - ev_b), 0.0)
        b_fixed = max(float(a["bytes"]) - b_event * ev_a, 0.0)
    else:  # no events (a blank scene): bytes by the frame
        b_event, b_fixed = 0.0, float(a["bytes"])
    f = np.asarray(frames, dtype=float)
    f_mean, f_lo, f_hi = float(f.mean()), float(np.percentile(f, 10)), float(np.percentile(f, 90))

    def cpu(rate: float, n_frames: float) -> float:
        return s_fixed + rate * n_frames

    def size(events_per_frame: float, n_frames: float) -> float:
        return b_fixed + b_event * events_per_frame * n_frames

    per_s, per_b = cpu(s_frame, f_mean), size(e_frame, f_mean)
    m = int(pending)
    return {
        "pending": m, "parallel_tasks": k, "calibration_seconds": cal.wall_seconds,
        "calibration_cpu_seconds": cal.cpu_seconds, "calibration_load": list(cal.load) if cal.load else None,
        "frames_per_scene_mean": f_mean, "frames_per_scene_p10_p90": [f_lo, f_hi],
        "seconds_per_frame": s_frame, "fixed_seconds_per_scene": s_fixed,
        "seconds_per_scene": per_s,
        "seconds_per_scene_range": [cpu(min(s_halves), f_lo), cpu(max(s_halves), f_hi)],
        "events_per_scene": e_frame * f_mean,
        "bytes_per_event": b_event, "bytes_per_scene": per_b,
        "bytes_per_scene_range": [size(min(e_halves), f_lo), size(max(e_halves), f_hi)],
        "estimated_seconds": per_s * m / k,
        "estimated_seconds_range": [cpu(min(s_halves), f_mean) * m / k, cpu(max(s_halves), f_mean) * m / k],
        "estimated_bytes": per_b * m,
        "estimated_bytes_range": [size(min(e_halves), f_mean) * m, size(max(e_halves), f_mean) * m],
        "calibration_stages": a["cpu_timings"], "calibration_stages_first": w["cpu_timings"],
        "calibration_stages_wall": a["timings"], "calibration_threads": cal.threads,
        "source_seconds_per_scene": fixed["source"], "kernels": cal.kernels or None,
        "busy": busy_note(cal),
    }
