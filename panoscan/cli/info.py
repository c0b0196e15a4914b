"""Summarise one scene file.

Sensor and calibration, events (count, duration, rate, polarity balance), trajectory (span, speed),
ground truth (shape, coverage), the scene's attributes and the size on disk.

Events are read one field and one block at a time, so this is quick and light on large files.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from panoscan.cli._out import emit

NAME = "info"
HELP = "summarise a scene file"

_BLOCK = 1 << 22
_HIDE = ("versions", "machine")  # provenance detail: in --json only


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan info``."""
    p.add_argument("file", metavar="FILE", help="a scene file (.h5)")


def _trajectory(sc: Any) -> dict[str, Any] | None:
    from panoscan.errors import FormatError
    from panoscan.geometry import quat_conjugate, quat_multiply, quat_normalize

    try:
        t, q = sc.trajectory
    except FormatError:
        return None
    q = quat_normalize(q)
    out: dict[str, Any] = {"samples": int(t.size), "t_first_us": int(t[0]), "t_last_us": int(t[-1]),
                           "duration_s": (int(t[-1]) - int(t[0])) * 1e-6}
    if t.size > 1:
        rel = quat_multiply(quat_conjugate(q[:-1]), q[1:])
        ang = 2.0 * np.arctan2(np.linalg.norm(rel[:, 1:], axis=1), np.abs(rel[:, 0]))
        dt = np.diff(t).astype(np.float64) * 1e-6
        speed = np.degrees(ang / dt)
        from panoscan.trajectories import trajectory_angles

        angles = trajectory_angles(q)  # pitch positive looking up, as the scan presets draw it
        yaw, pitch = angles["yaw"], angles["pitch"]
        out.update({
            "rate_hz": (t.size - 1) / max(1e-12, out["duration_s"]),
            "rotation_deg": float(np.degrees(ang.sum())),
            "mean_speed_dps": float(np.degrees(ang.sum()) / max(1e-12, out["duration_s"])),
            "max_speed_dps": float(speed.max()),
            "yaw_span_deg": float(yaw.max() - yaw.min()),
            "pitch_range_deg": [float(pitch.min()), float(pitch.max())],
        })
    return out


def summarise(path: str | Path) -> dict[str, Any]:
    """The summary ``panoscan info`` prints (JSON-able)."""
    from panoscan.errors import FormatError
    from panoscan.format import Scene
    from panoscan.geometry import sphere_fraction

    path = Path(path)
    size = path.stat().st_size if path.is_file() else None
    with Scene(path) as sc:
        attrs = sc.attrs
        n = sc.num_events
        try:
            calib: Any = sc.camera.to_dict()
        except FormatError as exc:
            calib = {"width": sc.width, "height": sc.height, "error": str(exc)}
        t0, t1 = sc.t_range_us
        n_pos = 0
        for i in range(0, n, _BLOCK):
            n_pos += int(np.count_nonzero(sc.read_field("p", i, i + _BLOCK) > 0))
        dur = (t1 - t0) * 1e-6
        info: dict[str, Any] = {
            "path": str(path), "schema_version": attrs.get("schema_version"), "scene_id": attrs.get("scene_id"),
            "sensor": attrs.get("sensor"), "calibration": calib,
            "events": {"count": n, "t_first_us": t0, "t_last_us": t1, "duration_s": dur,
                       "rate_meps": n / dur / 1e6 if dur > 0 else None,
                       "positive_fraction": n_pos / n if n else None,
                       "per_pixel": n / (sc.width * sc.height)},
            "trajectory": _trajectory(sc),
        }
        gt = None
        if sc.has_gt:
            mask = sc.gt_mask.astype(bool)
            h, w = mask.shape
            luma = sc.gt_luma
            gt = {"shape": [h, w], "coverage": float(mask.mean()), "coverage_sphere": sphere_fraction(mask),
                  "luma_mean": float(luma.mean()), "luma_mean_seen": float(luma[mask].mean()) if mask.any() else None,
                  "y_white": sc.y_white, "linear": sc.gt_linear is not None}
        info["gt"] = gt
        info["frames"] = sc.num_frames
    info["file_bytes"] = size
    info["bytes_per_event"] = size / n if size and n else None
    info["attrs"] = attrs
    return info


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) + "}"
    return str(v)


def _text(info: dict[str, Any]) -> str:
    ev, cal = info["events"], info["calibration"]
    lines = [f"{info['path']}  (schema v{info['schema_version']}, scene {info['scene_id']})"]
    lines.append(f"sensor        {info['sensor']}  {cal.get('width')} x {cal.get('height')}, "
                 f"distortion {cal.get('distortion', '?')} {_fmt(cal.get('dist_coeffs', []))}")
    if "K" in cal:
        K = np.asarray(cal["K"])
        lines.append(f"intrinsics    fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}")
    rate = f"{ev['rate_meps']:.3f} M events/s" if ev["rate_meps"] is not None else "-"
    pos = f"{100 * ev['positive_fraction']:.1f} % positive" if ev["positive_fraction"] is not None else "-"
    lines.append(f"events        {ev['count']:,} over {ev['duration_s']:.3f} s "
                 f"[{ev['t_first_us']}, {ev['t_last_us']}] us, {rate}, {pos}, {ev['per_pixel']:.1f} per pixel")
    tr = info["trajectory"]
    if tr is None:
        lines.append("trajectory    none")
    else:
        line = f"trajectory    {tr['samples']} samples over {tr['duration_s']:.3f} s"
        if "rate_hz" in tr:
            line += (f" ({tr['rate_hz']:.0f} Hz), rotation {tr['rotation_deg']:.1f} deg, yaw span "
                     f"{tr['yaw_span_deg']:.1f} deg, pitch {tr['pitch_range_deg'][0]:.1f}..{tr['pitch_range_deg'][1]:.1f}"
                     f" deg, speed mean {tr['mean_speed_dps']:.1f} / max {tr['max_speed_dps']:.1f} deg/s")
        lines.append(line)
    gt = info["gt"]
    if gt is None:
        lines.append("ground truth  none")
    else:
        lines.append(f"ground truth  {gt['shape'][0]} x {gt['shape'][1]}, coverage {100 * gt['coverage']:.1f} % "
                     f"of pixels ({100 * gt['coverage_sphere']:.1f} % of the sphere), mean luma "
                     f"{gt['luma_mean']:.3f}, y_white {gt['y_white']:.4g}" + (", linear stored" if gt["linear"] else ""))
    lines.append(f"frames        {info['frames']}")
    size = info["file_bytes"]
    bpe = f", {info['bytes_per_event']:.2f} bytes/event" if info["bytes_per_event"] else ""
    lines.append(f"file          {size / 1e6:.2f} MB{bpe}" if size is not None else "file          -")
    lines.append("attributes")
    for k, v in info["attrs"].items():
        if k not in _HIDE:
            lines.append(f"  {k:20s} {_fmt(v)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the summary of one scene file."""
    info = summarise(args.file)
    emit(args, info, _text(info))
    return 0
