"""Contact sheet of one scene file: what the file holds, one labelled panel each.

A person checks a scene faster by looking than by reading. Panels, top to bottom, each when the file has
what it needs:

- GT luma and coverage mask (generated scenes, ``content = "scene"``);
- the event-count panorama: events mapped to the sphere with the stored trajectory and calibration (it
  must line up with the GT luma's edges); for files without ground truth (real captures, events-only
  files) also a crop around the events;
- the events in sensor coordinates: event count (log scale) and net polarity (positive minus negative
  events, blue - white - red, zero white);
- the event rate over time (all, positive, negative);
- stored frames;
- the trajectory (yaw, pitch, roll).

A file without trajectory or ground truth (``panoscan simulate``'s ``content = "events"``, or a capture
imported without an angular velocity) gets the sensor and rate panels only. The events are read once, in
chunks, so memory stays bounded.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["scene_contact_sheet", "sensor_event_images", "event_rate", "net_polarity_image"]

#: Panorama shape for the sphere panel of a file with a trajectory but no GT and no ``pano_shape``.
_FALLBACK_PANO = (256, 512)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` under a dark bar with ``text``; the font scales with the tile's width and the text fits it.

    A full-width panel (1024 px) gets the 0.5 font and a 26-px bar; narrower tiles (the frames of a sheet,
    small ``width``) a proportionally smaller font, shrunk further or cut with ``...`` if it would overflow.
    """
    import cv2

    from panoscan.pipeline.contact_sheet import fit_text

    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    width = out.shape[1]
    text, scale = fit_text(text, width, min(0.5, max(0.3, 0.5 * width / 640)), pad=6)
    k = scale / 0.5
    bar = np.full((max(12, round(26 * k)), width, 3), 30, np.uint8)
    cv2.putText(bar, text, (6, round(18 * k)), cv2.FONT_HERSHEY_SIMPLEX, scale, (235, 235, 235), 1, cv2.LINE_AA)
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


#: Rows below a plot's frame that its lowest tick label reaches (its text is centred 4 rows below the frame).
_TICK_ROWS = 6


def _plot_bands(t_s: np.ndarray, series: dict[str, np.ndarray], width: int, height: int,
                unit: str = "deg") -> np.ndarray:
    """One band per series, each on its own axis scaled to its data.

    A small pitch next to a 180-degree yaw stays readable instead of a flat line on the yaw's scale.
    """
    import cv2

    n = max(len(series), 1)
    band = max((height - 30 - (n - 1) * _TICK_ROWS) // n, 40)
    parts = []
    for name, v in series.items():
        part = _plot(t_s, {name: v}, width, band + 30, unit)
        # the time axis once, under the last band; the others keep the rows of their lowest tick label
        parts.append(part[:-(30 - _TICK_ROWS)] if len(parts) < n - 1 else part)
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


def net_polarity_image(pos: np.ndarray, neg: np.ndarray) -> tuple[np.ndarray, int]:
    """(BGR uint8 image of ``pos - neg`` on a diverging map, the count shown at full colour).

    Blue (net negative) - white (zero: no events, or as many of each sign) - red (net positive), scaled to
    the 99th percentile of ``|pos - neg|`` over the pixels with events. Net polarity says where brightness
    rose and where it fell; the two counts overlaid instead (red + blue) give a near-uniform magenta on any
    textured scene, where every pixel sees both signs.

    Raises:
        PanoScanError: ``pos`` and ``neg`` differ in shape or are not 2-D.
    """
    from panoscan.errors import PanoScanError

    pos, neg = np.asarray(pos), np.asarray(neg)
    if pos.shape != neg.shape or pos.ndim != 2:
        raise PanoScanError(f"net polarity: pos and neg must be 2-D of one shape, got {pos.shape} and {neg.shape}")
    net = pos.astype(np.int64) - neg.astype(np.int64)
    seen = np.abs(net[(pos + neg) > 0])
    scale = max(1, int(np.ceil(np.percentile(seen, 99)))) if seen.size else 1
    n = np.clip(net / scale, -1.0, 1.0)
    img = np.empty(net.shape + (3,), np.float64)
    img[..., 0] = np.where(n > 0, 1.0 - n, 1.0)  # BGR: blue stays up unless net positive
    img[..., 1] = 1.0 - np.abs(n)
    img[..., 2] = np.where(n < 0, 1.0 + n, 1.0)  # red stays up unless net negative
    return _to_u8(img), scale


def _sensor_panel(pos: np.ndarray, neg: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """(event count (log) | net polarity, side by side at ``width``; the polarity map's full-colour count)."""
    import cv2

    counts = pos + neg
    half = (width - 4) // 2
    cnt = cv2.applyColorMap(_to_u8(_log_image(counts)), cv2.COLORMAP_INFERNO)
    pol, scale = net_polarity_image(pos, neg)
    a, b = _fit(cnt, half), _fit(pol, half)
    gap = np.full((a.shape[0], width - 2 * half, 3), 30, np.uint8)
    return np.hstack([a, gap, b]), scale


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
@dataclass
class _SceneData:
    """What one pass over a scene file gathers for its sheet (the events are read once, in chunks)."""

    attrs: dict[str, Any]
    content: str
    luma: np.ndarray | None  # GT luma, H x W
    mask: np.ndarray | None  # GT mask, H x W
    t_us: np.ndarray | None  # trajectory times
    q: np.ndarray | None  # trajectory quaternions
    pano: tuple[int, int]  # (H, W) of the sphere panels
    t_range: tuple[int, int]
    bins: int
    counts: np.ndarray | None  # events on the sphere (None without a trajectory)
    pos: np.ndarray  # positive events per sensor pixel
    neg: np.ndarray
    r_pos: np.ndarray  # positive events per rate bin
    r_neg: np.ndarray
    centres: np.ndarray | None  # rate bin centres (s)
    n_ev: int
    frames: list[tuple[np.ndarray, int]]  # (frame, t_us) shown
    sensor: tuple[int, int]


def _pano_shape(attrs: dict[str, Any], luma: np.ndarray | None) -> tuple[int, int]:
    """The sphere panels' (H, W): the GT's, else the file's ``pano_shape``, else :data:`_FALLBACK_PANO`."""
    if luma is not None:
        return luma.shape
    if isinstance(attrs.get("pano_shape"), list) and len(attrs["pano_shape"]) == 2:
        return tuple(int(v) for v in attrs["pano_shape"])  # type: ignore[return-value]
    return _FALLBACK_PANO


def _picked_frames(sc: Any, n_frames: int) -> list[tuple[np.ndarray, int]]:
    """Up to ``n_frames`` stored frames, evenly spread over the recording, with their times."""
    if not sc.has_frames:
        return []
    ft = sc.frames_t
    picks = np.linspace(0, len(ft) - 1, num=min(n_frames, len(ft))).round().astype(int)
    return [(np.asarray(sc.frames(int(i), int(i) + 1))[0], int(ft[i])) for i in picks]


def _read_scene(path: Path, n_frames: int, rate_bins: int) -> _SceneData:
    """Everything the sheet shows of the scene file at ``path``, its events accumulated chunk by chunk."""
    from panoscan.errors import FormatError
    from panoscan.format import Scene
    from panoscan.geometry import event_map

    with Scene(path) as sc:
        attrs = sc.attrs
        luma = np.asarray(sc.gt_luma, dtype=np.float32) if sc.has_gt else None
        mask = np.asarray(sc.gt_mask) if sc.has_gt else None
        try:
            t_us, q = sc.trajectory
        except FormatError:
            t_us = q = None
        camera = sc.camera if (t_us is not None) else None
        H, W = _pano_shape(attrs, luma)
        t0, t1 = sc.t_range_us
        bins = int(max(1, min(rate_bins, (t1 - t0) // 1000 + 1)))
        counts = np.zeros((H, W)) if t_us is not None else None
        pos = np.zeros((sc.height, sc.width), np.int64)
        neg = np.zeros_like(pos)
        r_pos, r_neg = np.zeros(bins, np.int64), np.zeros(bins, np.int64)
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
        return _SceneData(attrs, str(attrs.get("content", "scene")), luma, mask, t_us, q, (H, W), (t0, t1), bins,
                          counts, pos, neg, r_pos, r_neg, centres, n_ev, _picked_frames(sc, n_frames),
                          (sc.width, sc.height))


def _gt_panels(d: _SceneData, sid: str, width: int) -> tuple[list[tuple[str, np.ndarray]], float | None]:
    """(the GT luma and coverage-mask panels, the mask's share of the sphere); none without GT."""
    from panoscan.geometry import sphere_fraction

    if d.luma is None or d.mask is None:
        return [], None
    H, W = d.pano
    mask_img = np.where(d.mask > 0, 0.85, 0.15).astype(np.float32)
    sphere = sphere_fraction(d.mask > 0)
    split = d.attrs.get("split", "?")
    return [("gt_luma", _label(_fit(_to_u8(d.luma), width), f"{sid}  GT luma {H}x{W}  split {split}")),
            ("gt_mask", _label(_fit(_to_u8(mask_img), width), f"coverage mask: {100 * sphere:.1f} % of the sphere"))
            ], sphere


def _sphere_panels(d: _SceneData, head: str, width: int) -> list[tuple[str, np.ndarray]]:
    """The event-count panorama, and for files without GT a crop around the events; none without poses."""
    import cv2

    if d.counts is None:
        return []
    H, W = d.pano
    ev_img = _log_image(d.counts, d.mask > 0 if d.mask is not None else None)
    colored = cv2.applyColorMap(_to_u8(ev_img), cv2.COLORMAP_INFERNO)
    out = [("sphere_events", _label(_fit(colored, width), f"{head}event count on the sphere {H}x{W} (stored "
                                                          f"trajectory): {d.n_ev:,} events, log scale"))]
    box = _crop_box(d.counts) if d.luma is None else None
    if box is not None:
        r0, r1, c0, cw = box
        crop = np.take(colored[r0:r1], np.arange(c0, c0 + cw) % W, axis=1)
        scale = min(4.0, width / crop.shape[1], 360 / max(1, crop.shape[0]))
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                          interpolation=cv2.INTER_NEAREST)
        out.append(("sphere_events_crop", _label(_pad_to(crop, width), f"the same, rows {r0}..{r1 - 1}, columns "
                                                                      f"{c0 % W}..{(c0 + cw - 1) % W} "
                                                                      f"(x{scale:.1f})")))
    return out


def _rate_panel(d: _SceneData, width: int) -> list[tuple[str, np.ndarray]]:
    """The event rate over time (all, positive, negative), in the unit that suits its size."""
    if d.centres is None or not d.n_ev:
        return []
    dur_s = (d.t_range[1] - d.t_range[0]) * 1e-6
    bw = max(dur_s / d.bins, 1e-6)
    tot = (d.r_pos + d.r_neg) / bw
    unit, div = ("M events/s", 1e6) if tot.max() >= 1e6 else (("k events/s", 1e3) if tot.max() >= 1e3 else
                                                              ("events/s", 1.0))
    plot = _plot(d.centres, {"all": tot / div, "positive": d.r_pos / bw / div, "negative": d.r_neg / bw / div},
                 width, 200, unit=unit)
    return [("event_rate", _label(plot, f"event rate: {d.n_ev:,} events over {dur_s:.4g} s, mean "
                                        f"{d.n_ev / max(dur_s, 1e-9) / 1e6:.3g} M events/s, {d.bins} bins"))]


def _frames_panel(frames: list[tuple[np.ndarray, int]], width: int) -> list[tuple[str, np.ndarray]]:
    """The stored frames side by side (display gamma, each scaled to its 99.5th percentile)."""
    if not frames:
        return []
    tiles = []
    tile_w = width // len(frames)
    for f, t in frames:
        g = np.clip(f / max(float(np.percentile(f, 99.5)), 1e-6), 0, 1) ** (1 / 2.2)
        tiles.append(_label(_fit(_to_u8(g), tile_w), f"frame t={t / 1e6:.2f}s"))
    hmax = max(t.shape[0] for t in tiles)
    tiles = [np.vstack([t, np.zeros((hmax - t.shape[0], t.shape[1], 3), np.uint8)]) for t in tiles]
    return [("frames", np.hstack(tiles))]


def _trajectory_panel(d: _SceneData, width: int) -> list[tuple[str, np.ndarray]]:
    """Yaw, pitch and roll over time, one band each; none without a trajectory."""
    if d.q is None:
        return []
    from panoscan.trajectories import trajectory_angles

    ang = trajectory_angles(d.q)
    return [("trajectory", _label(_plot_bands((d.t_us - d.t_us[0]) / 1e6, ang, width, 260),
                                  _trajectory_label(d.attrs)))]


def _facts(d: _SceneData, names: list[str], sphere: float | None) -> dict[str, Any]:
    """What the sheet shows, as :func:`scene_contact_sheet` returns it."""
    ts = d.attrs.get("trajectory_source")
    traj_kind = None if d.q is None else (
        "estimate" if isinstance(ts, dict) and not ts.get("ground_truth") else "ground_truth")
    dur_s = (d.t_range[1] - d.t_range[0]) * 1e-6
    return {"events": d.n_ev, "content": d.content,
            "coverage": float(d.mask.mean()) if d.mask is not None else None,
            "coverage_sphere": sphere, "frames_shown": len(d.frames), "panels": names,
            "sensor_pixels_with_events": int(np.count_nonzero(d.pos + d.neg)),
            "sphere_pixels_with_events": int(np.count_nonzero(d.counts)) if d.counts is not None else None,
            "event_rate_hz": d.n_ev / dur_s if dur_s > 0 else None, "trajectory": traj_kind}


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

    from panoscan.errors import PanoScanError

    path = Path(path)
    out = Path(out) if out is not None else Path.cwd() / f"{path.stem}.png"  # never into the dataset folder
    d = _read_scene(path, n_frames, rate_bins)
    sid = d.attrs.get("scene_id", path.stem)
    title = f"{sid}  ({d.content}, split {d.attrs.get('split', '?')})"
    panels, sphere = _gt_panels(d, sid, width)
    panels += _sphere_panels(d, "" if panels else f"{title}  ", width)
    head = "" if panels else f"{title}  "
    sensor, pol_scale = _sensor_panel(d.pos, d.neg, width)
    panels.append(("sensor_events", _label(sensor, f"{head}sensor {d.sensor[0]}x{d.sensor[1]}: event count (log) "
                                                   f"| net polarity: red +, blue -, white 0 (full at "
                                                   f"{pol_scale} events)")))
    panels += _rate_panel(d, width) + _frames_panel(d.frames, width) + _trajectory_panel(d, width)
    sheet = np.vstack([_pad_to(p, width) for _, p in panels])
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise PanoScanError(f"cannot write {out}")
    return out, _facts(d, [name for name, _ in panels], sphere)
