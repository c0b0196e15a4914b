"""Render throughput of the ``remap`` and ``mitsuba`` renderers, and the PSNR between them.

A 1024 x 2048 panorama (``layoutnet_testPano.png`` from ../shared/data when present, else a seeded
synthetic texture) is viewed along a yaw sweep at +-20 deg pitch with slight roll (a typical scan) by the
``davis346`` (346 x 260) and ``dvxplorer`` (640 x 480) presets (both with radtan distortion) and by
undistorted pinholes of the same sizes (where Mitsuba renders directly, without its supersampled pinhole
+ remap step). Every figure is measured in the same run as the baseline: a naive per-frame numpy map build
(rotate the bearings, arctan2 / arcsin) + ``cv2.remap`` bilinear with BORDER_WRAP. PSNR (peak = the 99th
percentile of the panorama) is between remap and Mitsuba at 64 spp (the reference) on the same frames.
``remap_cpu_ms_per_frame`` is process CPU time per frame (all threads): less sensitive to a busy machine.
``one_level`` is the pre-filtered level every pixel samples (None: per-pixel blends); ``per_pixel_*`` are
the same renderer with ``lod_spread=0``, which blends two levels at every pixel's own pitch.

    .venv/bin/python tests/perf/perf_renderers.py [--frames 200] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from panoscan.geometry import Camera, dir_to_equirect, so3_exp  # noqa: E402
from panoscan.provenance import provenance  # noqa: E402


def _panorama(height: int | None = None) -> tuple[np.ndarray, str]:
    shared = Path(__file__).resolve().parents[3] / "shared" / "data" / "panoramas" / "layoutnet_testPano.png"
    if height is None and shared.is_file():
        from renderers.sources import read_panorama

        p = read_panorama(shared)
        if p.shape == (1024, 2048):
            return p.luminance, shared.name
    from renderers.synthetic import SyntheticConfig, synthetic_panorama

    h = height or 1024
    return synthetic_panorama(SyntheticConfig(height=h), 0), f"synthetic texture {h}x{2 * h}"


def _rotations(n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    yaw = 2 * np.pi * s
    pitch = np.radians(20.0) * np.sin(6 * np.pi * s)
    roll = np.radians(3.0) * np.sin(10 * np.pi * s)
    Ry = so3_exp(np.stack([0 * s, yaw, 0 * s], 1))
    Rx = so3_exp(np.stack([pitch, 0 * s, 0 * s], 1))
    Rz = so3_exp(np.stack([0 * s, 0 * s, roll], 1))
    return Ry @ Rx @ Rz


class NaiveRemap:
    """The baseline: numpy map build per frame + cv2.remap (no antialiasing, clamped poles)."""

    def render(self, pano: np.ndarray, camera: Camera, rotations: np.ndarray) -> np.ndarray:
        import cv2

        H, W = pano.shape
        b = camera.bearings()
        out = np.empty((len(rotations), camera.height, camera.width), np.float32)
        for i, R in enumerate(rotations):
            u, v = dir_to_equirect(b @ R.T, H, W)
            out[i] = cv2.remap(pano, (u - 0.5).astype(np.float32), (v - 0.5).astype(np.float32),
                               cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return out


def _fps(renderer, pano, cam, R, repeat: int = 2, cpu: list | None = None) -> tuple[float, np.ndarray]:
    """Frames per wall-clock second (best of ``repeat``); appends CPU ms per frame to ``cpu`` if given."""
    frames = renderer.render(pano, cam, R[:1])  # warm-up: compile / JIT / caches
    best = float("inf")
    best_cpu = float("inf")
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        frames = renderer.render(pano, cam, R)
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    if cpu is not None:
        cpu.append(1e3 * best_cpu / len(R))
    return len(R) / best, frames


def _psnr(a: np.ndarray, b: np.ndarray, peak: float) -> float:
    return float(10 * np.log10(peak ** 2 / np.mean((a.astype(np.float64) - b) ** 2)))


def main(argv: list[str] | None = None) -> int:
    """Run the measurements and print (or write) them."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="frames per remap / baseline measurement")
    ap.add_argument("--mitsuba-frames", type=int, default=40, help="frames per Mitsuba measurement")
    ap.add_argument("--threads", type=int, default=2, help="numba / Dr.Jit threads")
    ap.add_argument("--no-mitsuba", action="store_true")
    ap.add_argument("--height", type=int, help="use a synthetic texture of this many rows instead (e.g. 2048, "
                                                  "the paper preset's worlds)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)

    from renderers.remap import RemapRenderer

    pano, pano_name = _panorama(args.height)
    peak = float(np.percentile(pano, 99))
    R = _rotations(args.frames)
    Rm = R[:: max(1, len(R) // args.mitsuba_frames)][: args.mitsuba_frames]
    cams = {
        "davis346": Camera.preset("davis346"),
        "pinhole346": Camera.pinhole(346, 260, 67.0),
        "dvxplorer": Camera.preset("dvxplorer"),
        "pinhole640": Camera.pinhole(640, 480, 60.0),
    }
    remap = RemapRenderer(threads=args.threads)
    per_pixel = RemapRenderer(threads=args.threads, lod_spread=0.0)  # the two-level blend of every pixel
    base = NaiveRemap()
    rows = []
    for name, cam in cams.items():
        base_fps, _ = _fps(base, pano, cam, R, repeat=1)
        cpu: list[float] = []
        remap_fps, _ = _fps(remap, pano, cam, R, cpu=cpu)
        pp_fps, _ = _fps(per_pixel, pano, cam, R)
        star = remap.one_level(cam, pano.shape[0])
        row = {"camera": name, "size": f"{cam.width}x{cam.height}", "baseline_fps": round(base_fps, 1),
               "remap_fps": round(remap_fps, 1), "remap_vs_baseline": round(remap_fps / base_fps, 2),
               "remap_cpu_ms_per_frame": round(cpu[0], 2),
               "one_level": None if star is None else round(star, 3),
               "per_pixel_fps": round(pp_fps, 1)}
        if not args.no_mitsuba:
            from renderers.mitsuba_render import MitsubaRenderer

            ref = MitsubaRenderer(spp=64, threads=args.threads).render(pano, cam, Rm[:8])
            fast = remap.render(pano, cam, Rm[:8])
            row["psnr_remap_vs_mitsuba64_db"] = round(_psnr(fast, ref, peak), 2)
            row["psnr_per_pixel_vs_mitsuba64_db"] = round(_psnr(per_pixel.render(pano, cam, Rm[:8]), ref, peak), 2)
            for spp in (1, 4):
                mi_r = MitsubaRenderer(spp=spp, threads=args.threads)
                mi_fps, frames = _fps(mi_r, pano, cam, Rm, repeat=1)
                row[f"mitsuba_spp{spp}_fps"] = round(mi_fps, 1)
                row[f"mitsuba_spp{spp}_vs_baseline"] = round(mi_fps / base_fps, 2)
                row[f"psnr_mitsuba_spp{spp}_vs_spp64_db"] = round(_psnr(frames[:8], ref, peak), 2)
        rows.append(row)
        print(json.dumps(row))
    result = {"panorama": pano_name, "panorama_shape": list(pano.shape), "frames": args.frames,
              "threads": args.threads, "results": rows, "provenance": provenance()}
    print()
    keys = list(rows[0])
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(str(r.get(k, "")) for k in keys))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
