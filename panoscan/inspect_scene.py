"""Contact sheet of one scene file: GT luma, coverage mask, event-count panorama, frames, trajectory plot.

A person checks a generated scene faster by looking than by reading: the event panorama (events mapped to
the sphere with the stored trajectory and calibration) must line up with the GT luma's edges, the mask must
cover the band the scan saw, and the trajectory plot shows the scan's shape and speed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["scene_contact_sheet"]


def _to_u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    bar = np.full((26, out.shape[1], 3), 30, np.uint8)
    cv2.putText(bar, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
    return np.vstack([bar, out])


def _fit(img: np.ndarray, width: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    if w == width:
        return img
    interp = cv2.INTER_AREA if w > width else cv2.INTER_NEAREST
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=interp)


def _plot(t_s: np.ndarray, series: dict[str, np.ndarray], width: int, height: int) -> np.ndarray:
    import cv2

    img = np.full((height, width, 3), 250, np.uint8)
    colors = {"yaw": (200, 80, 30), "pitch": (40, 150, 40), "roll": (40, 40, 200)}
    pad_l, pad_r, pad_t, pad_b = 60, 10, 10, 30
    pw, ph = width - pad_l - pad_r, height - pad_t - pad_b
    allv = np.concatenate([v for v in series.values()])
    lo, hi = float(allv.min()), float(allv.max())
    if hi - lo < 1e-6:
        lo, hi = lo - 1, hi + 1
    t0, t1 = float(t_s[0]), float(t_s[-1]) if t_s[-1] > t_s[0] else float(t_s[0]) + 1
    cv2.rectangle(img, (pad_l, pad_t), (pad_l + pw, pad_t + ph), (160, 160, 160), 1)
    for frac in (0.0, 0.5, 1.0):
        val = lo + frac * (hi - lo)
        y = int(pad_t + ph - frac * ph)
        cv2.putText(img, f"{val:.0f}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, f"t = {t0:.1f} .. {t1:.1f} s; deg", (pad_l, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (60, 60, 60), 1, cv2.LINE_AA)
    step = max(1, len(t_s) // (4 * pw))
    for k, (name, v) in enumerate(series.items()):
        xs = pad_l + (t_s[::step] - t0) / (t1 - t0) * pw
        ys = pad_t + ph - (v[::step] - lo) / (hi - lo) * ph
        pts = np.stack([xs, ys], axis=1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, colors.get(name, (0, 0, 0)), 1, cv2.LINE_AA)
        cv2.putText(img, name, (pad_l + 8 + 60 * k, pad_t + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    colors.get(name, (0, 0, 0)), 1, cv2.LINE_AA)
    return img


def scene_contact_sheet(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, *,
                        width: int = 1024, n_frames: int = 4) -> tuple[Path, dict[str, Any]]:
    """Write the contact sheet PNG of a scene file; returns its path and a few figures shown on it."""
    import cv2

    from panoscan.format import Scene
    from panoscan.geometry import event_map, sphere_fraction

    path = Path(path)
    out = Path(out) if out is not None else Path.cwd() / f"{path.stem}.png"  # never into the dataset folder
    with Scene(path) as sc:
        luma = np.asarray(sc.gt_luma, dtype=np.float32)
        mask = np.asarray(sc.gt_mask)
        H, W = luma.shape
        t_us, q = sc.trajectory
        counts = np.zeros((H, W))
        n_ev = 0
        for chunk in sc.iter_events(2_000_000):
            counts += event_map(chunk, sc.camera, t_us, q, H, W)
            n_ev += len(chunk)
        frames = []
        if sc.has_frames:
            ft = sc.frames_t
            picks = np.linspace(0, len(ft) - 1, num=min(n_frames, len(ft))).round().astype(int)
            for i in picks:
                f = np.asarray(sc.frames(int(i), int(i) + 1))[0]
                frames.append((f, int(ft[i])))
        attrs = sc.attrs
    covered = counts[mask > 0]
    scale = np.percentile(covered[covered > 0], 99) if np.any(covered > 0) else 1.0
    ev_img = np.log1p(counts) / np.log1p(max(scale, 1e-9))
    mask_img = np.where(mask > 0, 0.85, 0.15).astype(np.float32)
    sphere = sphere_fraction(mask > 0)
    panels = [
        _label(_fit(_to_u8(luma), width), f"{attrs.get('scene_id', path.stem)}  GT luma {H}x{W}  "
                                          f"split {attrs.get('split', '?')}"),
        _label(_fit(_to_u8(mask_img), width), f"coverage mask: {100 * sphere:.1f} % of the sphere"),
        _label(_fit(cv2.applyColorMap(_to_u8(ev_img), cv2.COLORMAP_INFERNO), width),
               f"event count on the sphere (stored trajectory): {n_ev:,} events, log scale"),
    ]
    if frames:
        tiles = []
        tile_w = width // len(frames)
        for f, t in frames:
            g = np.clip(f / max(float(np.percentile(f, 99.5)), 1e-6), 0, 1) ** (1 / 2.2)
            tiles.append(_label(_fit(_to_u8(g), tile_w), f"frame t={t / 1e6:.2f}s"))
        hmax = max(t.shape[0] for t in tiles)
        tiles = [np.vstack([t, np.zeros((hmax - t.shape[0], t.shape[1], 3), np.uint8)]) for t in tiles]
        row = np.hstack(tiles)
        panels.append(np.hstack([row, np.zeros((row.shape[0], width - row.shape[1], 3), np.uint8)]))
    from panoscan.trajectories import trajectory_angles

    ang = trajectory_angles(q)
    panels.append(_label(_plot((t_us - t_us[0]) / 1e6, ang, width, 220),
                         f"trajectory: {attrs.get('scan', {}).get('preset', '?') if isinstance(attrs.get('scan'), dict) else attrs.get('scan')}"))
    sheet = np.vstack(panels)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        from panoscan.errors import PanoScanError

        raise PanoScanError(f"cannot write {out}")
    return out, {"events": n_ev, "coverage": float(mask.mean()), "coverage_sphere": sphere,
                 "frames_shown": len(frames)}
