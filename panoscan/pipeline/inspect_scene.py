"""Contact sheet of one scene file: what the file holds, one labelled panel each.

A person checks a scene faster by looking than by reading. Panels, top to bottom, each when the file has
what it needs:

- GT luma and coverage mask (generated scenes, ``content = "scene"``);
- the event-count panorama: events mapped to the sphere with the stored trajectory and calibration (it
  must line up with the GT luma's edges); for files without ground truth (real captures, events-only
  files) also a crop around the events;
- the events in sensor coordinates: event count (log scale) and positive (red) / negative (blue) events;
- the event rate over time (all, positive, negative);
- stored frames;
- the trajectory (yaw, pitch, roll).

A file without trajectory or ground truth (``panoscan simulate``'s ``content = "events"``, or a capture
imported without an angular velocity) gets the sensor and rate panels only. The events are read once, in
chunks, so memory stays bounded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["scene_contact_sheet", "sensor_event_images", "event_rate"]

#: Panorama shape for the sphere panel of a file with a trajectory but no GT and no ``pano_shape``.
_FALLBACK_PANO = (256, 512)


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


def _pad_to(img: np.ndarray, width: int) -> np.ndarray:
    if img.shape[1] >= width:
        return img[:, :width]
    return np.hstack([img, np.zeros((img.shape[0], width - img.shape[1], 3), np.uint8)])


_COLORS = {"yaw": (200, 80, 30), "pitch": (40, 150, 40), "roll": (40, 40, 200),
           "all": (40, 40, 40), "positive": (40, 40, 200), "negative": (200, 80, 30)}


def _plot_bands(t_s: np.ndarray, series: dict[str, np.ndarray], width: int, height: int,
                unit: str = "deg") -> np.ndarray:
    """One band per series, each on its own axis scaled to its data.

    A small pitch next to a 180-degree yaw stays readable instead of a flat line on the yaw's scale.
    """
    import cv2

    n = max(len(series), 1)
    band = max((height - 30) // n, 40)
    parts = []
    for name, v in series.items():
        part = _plot(t_s, {name: v}, width, band + 30, unit)
        parts.append(part[:-30] if len(parts) < n - 1 else part)  # the time axis once, under the last band
    img = np.concatenate(parts, axis=0)
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA) if img.shape[0] > height else img


def _plot(t_s: np.ndarray, series: dict[str, np.ndarray], width: int, height: int, unit: str = "deg") -> np.ndarray:
    import cv2

    img = np.full((height, width, 3), 250, np.uint8)
    pad_l, pad_r, pad_t, pad_b = 60, 10, 10, 30
    pw, ph = width - pad_l - pad_r, height - pad_t - pad_b
    allv = np.concatenate([v for v in series.values()])
    lo, hi = float(allv.min()), float(allv.max())
    if hi - lo < 1e-6:
        lo, hi = lo - 1, hi + 1
    t0 = float(t_s[0])
    t1 = float(t_s[-1]) if t_s[-1] > t_s[0] else float(t_s[0]) + 1
    cv2.rectangle(img, (pad_l, pad_t), (pad_l + pw, pad_t + ph), (160, 160, 160), 1)
    for frac in (0.0, 0.5, 1.0):
        val = lo + frac * (hi - lo)
        y = int(pad_t + ph - frac * ph)
        cv2.putText(img, f"{val:.3g}" if abs(hi - lo) < 10 else f"{val:.0f}", (4, y + 4),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    span = f"{t0:.1f} .. {t1:.1f}" if t1 - t0 >= 1 else f"{t0:.3f} .. {t1:.3f}"
    cv2.putText(img, f"t = {span} s; {unit}", (pad_l, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (60, 60, 60), 1, cv2.LINE_AA)
    step = max(1, len(t_s) // (4 * pw))
    for k, (name, v) in enumerate(series.items()):
        xs = pad_l + (t_s[::step] - t0) / (t1 - t0) * pw
        ys = pad_t + ph - (v[::step] - lo) / (hi - lo) * ph
        pts = np.stack([xs, ys], axis=1).round().astype(np.int32)
        color = _COLORS.get(name, (0, 0, 0))
        cv2.polylines(img, [pts], False, color, 1, cv2.LINE_AA)
        cv2.putText(img, name, (pad_l + 8 + 75 * k, pad_t + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1,
                    cv2.LINE_AA)
    return img


# ----------------------------------------------------------------------------------------- pure pieces
def sensor_event_images(events: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (positive, negative) event counts, each ``(height, width)`` int64, of an event array."""
    x = np.asarray(events["x"], dtype=np.int64)
    y = np.asarray(events["y"], dtype=np.int64)
    pos = np.asarray(events["p"]) > 0
    flat = y * width + x
    n = width * height
    return (np.bincount(flat[pos], minlength=n)[:n].reshape(height, width),
            np.bincount(flat[~pos], minlength=n)[:n].reshape(height, width))


def event_rate(t_us: np.ndarray, p: np.ndarray, t0_us: int, t1_us: int, bins: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bin centres in s, positive counts, negative counts) over ``bins`` equal bins of ``[t0_us, t1_us]``."""
    t = np.asarray(t_us, dtype=np.int64)
    span = max(1, int(t1_us) - int(t0_us))
    idx = np.clip(((t - int(t0_us)) * bins) // span, 0, bins - 1)
    pos = np.asarray(p) > 0
    centres = (int(t0_us) + (np.arange(bins) + 0.5) * span / bins) * 1e-6
    return (centres, np.bincount(idx[pos], minlength=bins)[:bins], np.bincount(idx[~pos], minlength=bins)[:bins])


def _log_image(counts: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    sel = counts[where] if where is not None else counts.ravel()
    sel = sel[sel > 0]
    scale = float(np.percentile(sel, 99)) if sel.size else 1.0
    return np.log1p(counts) / np.log1p(max(scale, 1e-9))


def _sensor_panel(pos: np.ndarray, neg: np.ndarray, width: int) -> np.ndarray:
    import cv2

    counts = pos + neg
    half = (width - 4) // 2
    cnt = cv2.applyColorMap(_to_u8(_log_image(counts)), cv2.COLORMAP_INFERNO)
    both = np.concatenate([pos[counts > 0], neg[counts > 0]])
    both = both[both > 0]
    scale = max(float(np.percentile(both, 99)) if both.size else 1.0, 1e-9)
    pol = np.zeros(pos.shape + (3,), np.uint8)
    pol[..., 2] = _to_u8(pos / scale)  # BGR: positive red
    pol[..., 0] = _to_u8(neg / scale)  # negative blue
    a, b = _fit(cnt, half), _fit(pol, half)
    gap = np.full((a.shape[0], width - 2 * half, 3), 30, np.uint8)
    return np.hstack([a, gap, b])


def _crop_box(counts: np.ndarray, margin: int = 8) -> tuple[int, int, int, int] | None:
    """Rows/cols bounding the pixels with events (columns may wrap); None when it is most of the sphere."""
    H, W = counts.shape
    rows = np.flatnonzero(counts.sum(axis=1) > 0)
    cols = np.flatnonzero(counts.sum(axis=0) > 0)
    if not rows.size:
        return None
    # the widest empty run of columns (circularly) is outside the box
    occ = np.zeros(W, bool)
    occ[cols] = True
    if occ.all():
        return None
    start = int(np.argmin(occ))  # an empty column
    rolled = np.roll(occ, -start)
    filled = np.flatnonzero(rolled)
    c0, c1 = (filled[0] + start) % W, (filled[-1] + start) % W
    width = (c1 - c0) % W + 1
    if width > 0.6 * W:
        return None
    r0, r1 = max(0, int(rows[0]) - margin), min(H, int(rows[-1]) + 1 + margin)
    return r0, r1, int(c0 - margin), int(width + 2 * margin)


def _trajectory_label(attrs: dict[str, Any]) -> str:
    ts = attrs.get("trajectory_source")
    if isinstance(ts, dict):
        what = "ground truth" if ts.get("ground_truth") else "estimate, not ground truth"
        return f"trajectory: {ts.get('kind', '?')} ({what})"
    scan = attrs.get("scan")
    return f"trajectory: {scan.get('preset', '?') if isinstance(scan, dict) else scan}"


# ----------------------------------------------------------------------------------------------- sheet
def scene_contact_sheet(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, *,
                        width: int = 1024, n_frames: int = 4, rate_bins: int = 200) -> tuple[Path, dict[str, Any]]:
    """Write the contact sheet PNG of a scene file (any ``content``); returns its path and what it shows.

    Args:
        path: the scene file.
        out: the PNG (default ``./<stem>.png``, never into the dataset folder).
        width: sheet width in pixels.
        n_frames: stored frames shown at most.
        rate_bins: bins of the event-rate plot (fewer for recordings shorter than that many ms).

    Returns:
        (PNG path, facts): ``events``, ``content``, ``coverage`` and ``coverage_sphere`` (of the GT mask;
        None without GT), ``frames_shown``, ``panels`` (their names), ``sensor_pixels_with_events``,
        ``sphere_pixels_with_events`` (None without trajectory), ``event_rate_hz`` (mean), ``trajectory``
        (None, or ``ground_truth`` / ``estimate``).

    Raises:
        FormatError: the file is not a readable scene file.
        PanoScanError: the PNG cannot be written.
    """
    import cv2

    from panoscan.errors import FormatError, PanoScanError
    from panoscan.format import Scene
    from panoscan.geometry import event_map, sphere_fraction

    path = Path(path)
    out = Path(out) if out is not None else Path.cwd() / f"{path.stem}.png"  # never into the dataset folder
    with Scene(path) as sc:
        attrs = sc.attrs
        content = str(attrs.get("content", "scene"))
        has_gt = sc.has_gt
        luma = np.asarray(sc.gt_luma, dtype=np.float32) if has_gt else None
        mask = np.asarray(sc.gt_mask) if has_gt else None
        try:
            t_us, q = sc.trajectory
        except FormatError:
            t_us = q = None
        camera = sc.camera if (t_us is not None) else None
        if luma is not None:
            H, W = luma.shape
        elif isinstance(attrs.get("pano_shape"), list) and len(attrs["pano_shape"]) == 2:
            H, W = (int(v) for v in attrs["pano_shape"])
        else:
            H, W = _FALLBACK_PANO
        t0, t1 = sc.t_range_us
        bins = int(max(1, min(rate_bins, (t1 - t0) // 1000 + 1)))
        counts = np.zeros((H, W)) if t_us is not None else None
        pos = np.zeros((sc.height, sc.width), np.int64)
        neg = np.zeros_like(pos)
        r_pos = np.zeros(bins, np.int64)
        r_neg = np.zeros(bins, np.int64)
        centres = None
        n_ev = 0
        for chunk in sc.iter_events(2_000_000):
            if counts is not None:
                counts += event_map(chunk, camera, t_us, q, H, W)
            a, b = sensor_event_images(chunk, sc.width, sc.height)
            pos += a
            neg += b
            centres, rp, rn = event_rate(chunk["t"], chunk["p"], t0, t1, bins)
            r_pos += rp
            r_neg += rn
            n_ev += len(chunk)
        frames = []
        if sc.has_frames:
            ft = sc.frames_t
            picks = np.linspace(0, len(ft) - 1, num=min(n_frames, len(ft))).round().astype(int)
            for i in picks:
                f = np.asarray(sc.frames(int(i), int(i) + 1))[0]
                frames.append((f, int(ft[i])))
        sensor = (sc.width, sc.height)
    sid = attrs.get("scene_id", path.stem)
    title = f"{sid}  ({content}, split {attrs.get('split', '?')})"
    panels: list[np.ndarray] = []
    names: list[str] = []
    sphere = None
    if luma is not None and mask is not None:
        mask_img = np.where(mask > 0, 0.85, 0.15).astype(np.float32)
        sphere = sphere_fraction(mask > 0)
        panels += [_label(_fit(_to_u8(luma), width), f"{sid}  GT luma {H}x{W}  split {attrs.get('split', '?')}"),
                   _label(_fit(_to_u8(mask_img), width), f"coverage mask: {100 * sphere:.1f} % of the sphere")]
        names += ["gt_luma", "gt_mask"]
    if counts is not None:
        ev_img = _log_image(counts, mask > 0 if mask is not None else None)
        colored = cv2.applyColorMap(_to_u8(ev_img), cv2.COLORMAP_INFERNO)
        head = "" if panels else f"{title}  "
        panels.append(_label(_fit(colored, width), f"{head}event count on the sphere {H}x{W} (stored "
                                                   f"trajectory): {n_ev:,} events, log scale"))
        names.append("sphere_events")
        box = _crop_box(counts) if luma is None else None
        if box is not None:
            r0, r1, c0, cw = box
            crop = np.take(colored[r0:r1], np.arange(c0, c0 + cw) % W, axis=1)
            scale = min(4.0, width / crop.shape[1], 360 / max(1, crop.shape[0]))
            crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                              interpolation=cv2.INTER_NEAREST)
            panels.append(_label(_pad_to(crop, width), f"the same, rows {r0}..{r1 - 1}, columns {c0 % W}.."
                                                       f"{(c0 + cw - 1) % W} (x{scale:.1f})"))
            names.append("sphere_events_crop")
    head = "" if panels else f"{title}  "
    panels.append(_label(_sensor_panel(pos, neg, width),
                         f"{head}sensor {sensor[0]}x{sensor[1]}: event count (log) | positive red, negative blue"))
    names.append("sensor_events")
    dur_s = (t1 - t0) * 1e-6
    if centres is not None and n_ev:
        bw = max(dur_s / bins, 1e-6)
        tot = (r_pos + r_neg) / bw
        unit, div = ("M events/s", 1e6) if tot.max() >= 1e6 else (("k events/s", 1e3) if tot.max() >= 1e3 else
                                                                  ("events/s", 1.0))
        plot = _plot(centres, {"all": tot / div, "positive": r_pos / bw / div, "negative": r_neg / bw / div},
                     width, 200, unit=unit)
        panels.append(_label(plot, f"event rate: {n_ev:,} events over {dur_s:.4g} s, mean "
                                   f"{n_ev / max(dur_s, 1e-9) / 1e6:.3g} M events/s, {bins} bins"))
        names.append("event_rate")
    if frames:
        tiles = []
        tile_w = width // len(frames)
        for f, t in frames:
            g = np.clip(f / max(float(np.percentile(f, 99.5)), 1e-6), 0, 1) ** (1 / 2.2)
            tiles.append(_label(_fit(_to_u8(g), tile_w), f"frame t={t / 1e6:.2f}s"))
        hmax = max(t.shape[0] for t in tiles)
        tiles = [np.vstack([t, np.zeros((hmax - t.shape[0], t.shape[1], 3), np.uint8)]) for t in tiles]
        panels.append(np.hstack(tiles))
        names.append("frames")
    if q is not None:
        from panoscan.trajectories import trajectory_angles

        ang = trajectory_angles(q)
        panels.append(_label(_plot_bands((t_us - t_us[0]) / 1e6, ang, width, 260), _trajectory_label(attrs)))
        names.append("trajectory")
    sheet = np.vstack([_pad_to(p, width) for p in panels])
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise PanoScanError(f"cannot write {out}")
    ts = attrs.get("trajectory_source")
    traj_kind = None if q is None else (
        "estimate" if isinstance(ts, dict) and not ts.get("ground_truth") else "ground_truth")
    return out, {"events": n_ev, "content": content,
                 "coverage": float(mask.mean()) if mask is not None else None,
                 "coverage_sphere": sphere, "frames_shown": len(frames), "panels": names,
                 "sensor_pixels_with_events": int(np.count_nonzero(pos + neg)),
                 "sphere_pixels_with_events": int(np.count_nonzero(counts)) if counts is not None else None,
                 "event_rate_hz": n_ev / dur_s if dur_s > 0 else None, "trajectory": traj_kind}
