"""What a generated dataset is made of: :class:`GenerateConfig`, its presets, and each scene's seeds and split.

Every scene is a pure function of the dataset config and its index: its seeds come from
``SeedSequence(seed, spawn_key=(index,))`` (:func:`scene_seeds`), so scene k is reproducible alone. This
module holds the config and what is drawn from it (scan, simulator parameters, split) without rendering
anything; :mod:`panoscan.pipeline.generate_scene` makes a scene, :mod:`panoscan.pipeline.generate` a dataset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoscan.config import apply_overrides
from panoscan.errors import PanoScanError, unknown_name
from panoscan.geometry import Camera
from panoscan.trajectories import sample_scan
from renderers.sampling import DEFAULT_MAX_PX, DEFAULT_MIN_RATE_HZ
from simulator import SimulatorConfig

__all__ = ["GenerateConfig", "PRESETS", "preset_config", "scene_seeds", "draw_scan", "scene_split",
           "resolve_sensor", "simulator_config"]


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that decides a dataset's content (how it is scheduled is not part of it).

    Attributes:
        n: number of scenes.
        n_test: scenes 0 .. n_test-1 form the test split (scenes are i.i.d., so the first ones are a fair
            sample, and adding scenes later never moves a test scene).
        val_fraction: probability that a non-test scene is drawn into val (a seeded per-scene coin, so a
            scene's split never depends on n).
        seed: the global seed.
        source: scene source spec: a registry name (``procedural``, ``synthetic``) or ``folder:PATH``.
        source_config: keyword overrides for the source's config.
        sensor: the camera's optics: a :meth:`panoscan.geometry.Camera.preset` name (``dvxplorer``,
            ``davis346``, ...: size, intrinsics, distortion) or ``pinhole:WxH:HFOV_DEG``. Not the pixel model.
        scan: trajectory preset (``yaw-sweep``, ``yaw-pitch-rows``, ``handheld``, ``mixed``).
        scan_overrides: overrides of the scan preset's config fields (e.g. ``{"duration_s": 1.0}``).
        renderer: renderer name (``remap`` or ``mitsuba``).
        renderer_config: keyword overrides for the renderer.
        sim_preset: the pixel model: a :meth:`simulator.SimulatorConfig.preset` name (thresholds, noise,
            filters); None draws per-scene parameters (threshold diversity) when ``threshold_diversity`` is on,
            else uses ``clean``. The ``davis346`` / ``dvxplorer`` names of both tables are the same cameras:
            ``sensor`` takes their optics, ``sim_preset`` their pixel circuit; they are set independently.
        threshold_diversity: draw contrast thresholds, noise and filter parameters per scene.
        sim_overrides: fixed overrides applied after the preset or the draw.
        gt_height: ground-truth panorama height (W = 2H).
        max_px: the largest image motion of any sensor pixel between two rendered frames (bounded along each
            trajectory segment's own rotation axis: ``renderers.sampling``). 1 pixel is v2e's rule (its
            ``--auto_timestamp_resolution`` interpolates until the largest flow between frames is one
            pixel), the simulator the paper made PanoScan with; ESIM samples at 0.5. Against a 0.125-pixel
            reference, a generator draw's per-pixel event counts differ by 0.49 % at 1 and 0.17 % at 0.5,
            the p95 event-time error is 0.79 ms against 0.29 ms (tests/perf/perf_sampling.py), for half the
            frames (4674 against 9286 on a paper scene's 360-degree sweep).
        min_rate_hz: the lowest render rate, whatever the motion.
        trajectory_rate_hz: sampling rate of the stored trajectory.
        white_level: the simulator input for the panorama's white: linear luminance is scaled by
            ``white_level / y_white`` before the simulator, whose sensor units put white at 1.0 (v2e's 255 DN).
        full_panoramas: render every panorama in full. Otherwise a source that can (``procedural``) renders in
            full only the rows the scan's views sample (plus a margin), bit-identical to a whole render there,
            and the rest as a preview: ground truth outside the coverage mask, which no metric scores.
        chunk_frames: frames rendered per batch (memory is O(chunk_frames x sensor)).
        store_frames: also store the rendered frames (``/frames``, ``/frames_t``) for debugging and E2VID
            training: linear luminance relative to the panorama's white (``Y / Y_white``, white = 1, as
            docs/FORMAT.md says), whatever ``white_level`` the simulator saw.
        frame_every_ms: with ``store_frames``, store only the first rendered frame of every ``frame_every_ms``
            ms since the scan's first frame (with its own time); None stores every rendered frame.
    """

    n: int = 4370
    n_test: int = 50
    val_fraction: float = 0.1
    seed: int = 0
    source: str = "procedural"
    source_config: dict[str, Any] = field(default_factory=dict)
    sensor: str = "dvxplorer"
    scan: str = "mixed"
    scan_overrides: dict[str, Any] = field(default_factory=dict)
    renderer: str = "remap"
    renderer_config: dict[str, Any] = field(default_factory=dict)
    sim_preset: str | None = None
    threshold_diversity: bool = True
    sim_overrides: dict[str, Any] = field(default_factory=dict)
    gt_height: int = 512
    max_px: float = DEFAULT_MAX_PX
    min_rate_hz: float = DEFAULT_MIN_RATE_HZ
    trajectory_rate_hz: float = 1000.0
    white_level: float = 1.0
    full_panoramas: bool = False
    chunk_frames: int = 32
    store_frames: bool = False
    frame_every_ms: float | None = None

    def __post_init__(self) -> None:
        if int(self.n) < 1:
            raise PanoScanError(f"--n must be >= 1, got {self.n}")
        if not 0 <= int(self.seed) < 2**63:
            raise PanoScanError(f"--seed must be an integer in [0, 2^63), got {self.seed}")
        if not 0 <= int(self.n_test) <= int(self.n):
            raise PanoScanError(f"--test must be in [0, n={self.n}], got {self.n_test}")
        if not 0.0 <= float(self.val_fraction) < 1.0:
            raise PanoScanError(f"--val must be a fraction in [0, 1), got {self.val_fraction}")
        if int(self.gt_height) < 8:
            raise PanoScanError(f"gt_height must be >= 8, got {self.gt_height}")
        if not float(self.max_px) > 0:
            raise PanoScanError(f"max_px must be > 0, got {self.max_px}")
        if int(self.chunk_frames) < 1:
            raise PanoScanError(f"chunk_frames must be >= 1, got {self.chunk_frames}")
        if float(self.white_level) <= 0:
            raise PanoScanError(f"white_level must be > 0, got {self.white_level}")
        if self.frame_every_ms is not None:
            if not float(self.frame_every_ms) * 1000.0 >= 1.0:
                raise PanoScanError(f"--frame-every-ms must be >= 0.001 (one microsecond), got {self.frame_every_ms}")
            if not self.store_frames:
                raise PanoScanError("--frame-every-ms needs --frames (it says which rendered frames to store)")


#: Named configurations. ``paper`` is PanoScan as the E2Pano paper describes it; ``quick`` is what
#: ``make demo`` runs (a few minutes); ``e2pano-train`` is E2Pano's training set; ``tiny`` runs in seconds for tests.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": {
        "n": 4, "n_test": 2, "val_fraction": 0.25, "sensor": "davis240", "scan": "yaw-sweep",
        "scan_overrides": {"speed_dps": [25.0, 30.0], "yaw_extent_deg": [180.0, 180.0]},
        "source_config": {"height": 512},
        "gt_height": 256,
    },
    # E2Pano's `cpu` training set (`make train-e2pano`): the quick preset's scenes with their own seed (disjoint
    # from a quick dataset of seed 0), no test split.
    "e2pano-train": {
        "n": 128, "n_test": 0, "val_fraction": 0.1, "seed": 1, "sensor": "davis240", "scan": "yaw-sweep",
        "scan_overrides": {"speed_dps": [25.0, 30.0], "yaw_extent_deg": [180.0, 180.0]},
        "source_config": {"height": 512},
        "gt_height": 256,
    },
    "tiny": {
        "n": 4, "n_test": 1, "val_fraction": 0.34, "source": "synthetic", "source_config": {"height": 128},
        "sensor": "pinhole:64x48:60", "scan": "yaw-sweep",
        "scan_overrides": {"duration_s": 1.0, "speed_dps": [20.0, 30.0]}, "gt_height": 64,
        "min_rate_hz": 200.0,
    },
}


def preset_config(name: str, **overrides: Any) -> GenerateConfig:
    """The config of a named preset with some fields replaced."""
    if name not in PRESETS:
        raise unknown_name("generate preset", name, list(PRESETS))
    base = dataclasses.replace(GenerateConfig(), **PRESETS[name])
    return dataclasses.replace(base, **overrides) if overrides else base


def scene_seeds(seed: int, index: int) -> dict[str, Any]:
    """Independent seeds of one scene's random stages, from ``SeedSequence(seed, spawn_key=(index,))``."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(int(index),))
    src, scan, sim_params, sim, split = ss.spawn(5)
    return {
        "source": int(src.generate_state(1, np.uint32)[0]),
        "scan": np.random.default_rng(scan),
        "sim_params": np.random.default_rng(sim_params),
        "simulator": int(sim.generate_state(1, np.uint32)[0]),
        "split_u": float(np.random.default_rng(split).random()),
        "entropy": int(seed),
    }


def draw_scan(cfg: GenerateConfig, rng: np.random.Generator) -> Any:
    """The scan ``cfg`` draws from ``rng`` (a scene's is ``scene_seeds(seed, index)["scan"]``).

    ``file:PATH`` re-plays a recorded trajectory (:func:`panoscan.trajectory_files.trajectory_from_file`;
    scan overrides ``time_scale``, ``anchor``, ``camera_axes``, ``format``, ``max_translation_m``).
    """
    if cfg.scan.startswith("file:"):  # a preset's own scan overrides (e.g. duration_s) describe drawn scans
        from panoscan.trajectories import SCAN_PRESETS, scan_config
        from panoscan.trajectory_files import trajectory_from_file

        drawn = {f.name for p in SCAN_PRESETS for f in dataclasses.fields(scan_config(p))}
        args = {k: v for k, v in dict(cfg.scan_overrides).items() if k not in drawn}
        return trajectory_from_file(cfg.scan[5:], rate_hz=cfg.trajectory_rate_hz, **args)
    return sample_scan(cfg.scan, rng, rate_hz=cfg.trajectory_rate_hz, **dict(cfg.scan_overrides))


def scene_split(cfg: GenerateConfig, index: int) -> str:
    """The split of scene ``index``: test for the first ``n_test``, else a seeded coin for val."""
    if index < cfg.n_test:
        return "test"
    return "val" if scene_seeds(cfg.seed, index)["split_u"] < cfg.val_fraction else "train"


def resolve_sensor(spec: str) -> Any:
    """A :class:`panoscan.geometry.Camera` from a preset name, ``pinhole:WxH:HFOV_DEG`` or ``file:PATH``.

    ``file:PATH`` is a calibration file that states its size (ROS camera_info / Kalibr YAML, Camera JSON;
    :func:`panoscan.calibration_files.read_calibration_file`).
    """
    if spec.startswith("file:"):
        from panoscan.calibration_files import read_calibration_file

        return read_calibration_file(spec[5:])
    if spec.startswith("pinhole:"):
        try:
            _, size, fov = spec.split(":")
            w, h = (int(v) for v in size.lower().split("x"))
            return Camera.pinhole(w, h, float(fov))
        except ValueError:
            raise PanoScanError(f"sensor {spec!r}: expected pinhole:WxH:HFOV_DEG, e.g. pinhole:64x48:60") from None
    return Camera.preset(spec)


def simulator_config(cfg: GenerateConfig, rng: np.random.Generator) -> Any:
    """The simulator parameters of one scene: a preset, or a per-scene draw (threshold diversity)."""
    if cfg.sim_preset is not None:
        sim_cfg = SimulatorConfig.preset(cfg.sim_preset)
    elif cfg.threshold_diversity:
        sim_cfg = SimulatorConfig.randomized(rng)
    else:
        sim_cfg = SimulatorConfig.preset("clean")
    return apply_overrides(sim_cfg, dict(cfg.sim_overrides)) if cfg.sim_overrides else sim_cfg
