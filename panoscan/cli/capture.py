"""Import real event recordings as scenes of a capture dataset (docs/FORMAT.md, content "capture").

EVENTS is an event file or a folder in the Event Camera Dataset's layout (``events.txt``, and maybe
``calib.txt`` and ``motion.txt``, which are then used unless --calib / --angular-velocity are given):

- text, one event a line ``t x y p`` (t in seconds with a decimal point, or integer microseconds;
  p in {0, 1} or {-1, +1}; an optional first line ``width height``),
- HDF5 with datasets x, y, t, p in /, /events or /raw_events (or a compound /events, /CD/events),
  event_utils' /events/xs, ys, ts, ps, or v2e's (N, 4) /events (t x y p),
- .npy / .npz structured arrays with fields x, y, t, p, or v2e's (N, 4) array,
- AEDAT 4 (iniVation DV; needs the `aedat` package: pip install 'panoscan[formats]'),
- Prophesee RAW EVT 2.0 / EVT 3.0, N-MNIST / N-Caltech101 .bin.

Events stream into the scene file in chunks (a recording larger than memory imports); events out of time
order are sorted back (within --reorder-window-us, reported) or, with --unsorted refuse, stop the import.
AEDAT 2/3, Prophesee DAT and rosbags are refused with what to convert them to.

Each recording becomes DATASET_DIR/scenes/<id>.h5 (events from t = 0, the original time kept in
t_offset_us; calibration from --calib, else the --sensor preset, else a nominal pinhole; no ground truth),
listed in manifest.json, splits/<split>.txt and DATASET.md. The folder is created when missing and grows
with each call; a generated (synthetic) dataset is refused. With --angular-velocity (``wx wy wz`` rad/s in
the camera frame for the whole clip, or a gyro log ``t wx wy wz``) the integrated rotation-only trajectory
is stored with ``trajectory_source.ground_truth = false`` (an IMU-derived estimate; --trajectory-is-gt
declares it ground truth). --trajectory FILE stores a recorded trajectory (TUM, ECD groundtruth.txt,
rpg `sec nsec x y z qx qy qz qw`, HDF5 /trajectory; positions ignored, refused beyond --max-translation-m);
--poses es-icp stores ES-ICP's estimate from the events (ground_truth = false). Without a trajectory only pose-free methods (e.g. gray) can run on the scene,
and reference-free metrics cannot be computed.

Examples:
  panoscan capture ../shared/data/events/ecd_rotation/poster_rotation --sensor davis240 --out data/ecd
  panoscan capture rec.h5 --size 640x480 --calib calib.txt --angular-velocity gyro.txt --out data/mine
"""

from __future__ import annotations

import argparse
import shlex

from panoscan.cli._out import emit, say
from panoscan.errors import PanoScanError

NAME = "capture"
HELP = "import real event recordings (text, HDF5, .npy, AEDAT4, EVT2/3, .bin) into a capture dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan capture``."""
    from panoscan.pipeline.capture import SPLITS, CaptureConfig
    from panoscan.pipeline.event_formats import EVENT_FORMATS, ORDER_POLICIES
    from panoscan.pipeline.readers import T_UNITS

    d = CaptureConfig()
    p.add_argument("events", nargs="+", metavar="EVENTS",
                   help="event files, or folders holding events.txt (+ calib.txt, motion.txt)")
    p.add_argument("--out", required=True, metavar="DATASET_DIR", help="the capture dataset folder")
    p.add_argument("--calib", metavar="FILE",
                   help="calibration: ECD calib.txt `fx fy cx cy [k1 k2 p1 p2 [k3]]`, a ROS camera_info YAML, a "
                        "Kalibr camchain YAML, or a Camera JSON")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--sensor", metavar="NAME", help="camera preset (size, and calibration unless --calib)")
    size.add_argument("--size", metavar="WxH", help="sensor size when no preset fits, e.g. 240x180")
    p.add_argument("--angular-velocity", metavar="FILE",
                   help="`wx wy wz` rad/s (camera frame, constant) or a gyro log `t wx wy wz`")
    p.add_argument("--trajectory", metavar="FILE",
                   help="a recorded trajectory: TUM / ECD groundtruth.txt `t tx ty tz qx qy qz qw`, rpg `sec nsec x y "
                        "z qx qy qz qw`, or HDF5 /trajectory (camera-to-world), in the events' time base")
    p.add_argument("--poses", choices=("es-icp",), default=None,
                   help="estimate the trajectory from the events (stored as ground_truth = false)")
    p.add_argument("--max-translation-m", type=float, default=d.max_translation_m, metavar="M",
                   help=f"refuse a --trajectory whose camera centre moves more (default {d.max_translation_m} m)")
    p.add_argument("--trajectory-is-gt", action="store_true",
                   help="declare the trajectory ground truth (default: an IMU-derived estimate)")
    p.add_argument("--format", default=d.format, choices=("auto", *EVENT_FORMATS),
                   help="event file format (default auto: recognised by content)")
    p.add_argument("--unsorted", default=d.order, choices=ORDER_POLICIES,
                   help="events out of time order: sort them (reported) or refuse the file (default sort)")
    p.add_argument("--reorder-window-us", type=int, default=d.reorder_window_us, metavar="US",
                   help=f"how late an event may arrive and still be sorted (default {d.reorder_window_us})")
    p.add_argument("--id", default=None, metavar="NAME",
                   help="scene id (default: the file's stem, or its folder's name for events.*)")
    p.add_argument("--split", default=d.split, choices=SPLITS, help=f"split of the scene (default {d.split})")
    p.add_argument("--t-unit", default=d.t_unit, choices=T_UNITS,
                   help="time unit of the event file (default auto: a decimal point means seconds)")
    p.add_argument("--pano-height", type=int, default=None, metavar="H",
                   help="panorama rows methods reconstruct (default: pi * fx, to a multiple of 64)")
    p.add_argument("--force", action="store_true", help="replace a scene of the same id")


def run(args: argparse.Namespace) -> int:
    """Import each EVENTS into the dataset."""
    from panoscan.pipeline.capture import CaptureConfig, capture_scene
    from panoscan.pipeline.readers import parse_size

    if args.id is not None and len(args.events) > 1:
        raise PanoScanError(f"--id names one scene; {len(args.events)} EVENTS were given (leave --id out)")
    config = CaptureConfig(split=args.split, t_unit=args.t_unit, pano_height=args.pano_height,
                           trajectory_is_gt=args.trajectory_is_gt, format=args.format, order=args.unsorted,
                           reorder_window_us=args.reorder_window_us, max_translation_m=args.max_translation_m,
                           poses=args.poses)
    size = parse_size(args.size) if args.size else None
    command = shlex.join(["panoscan", *getattr(args, "argv", [])])
    done = []
    for src in args.events:
        res = capture_scene(src, args.out, calib=args.calib, sensor=args.sensor, size=size,
                            angular_velocity=args.angular_velocity, trajectory=args.trajectory,
                            scene_id=args.id, config=config,
                            command=command, force=args.force)
        r = res.record
        done.append({"scene_id": r["scene_id"], "path": str(res.path), "events": r["events"],
                     "duration_us": r["duration_us"], "size": r["size"], "trajectory": r["trajectory"],
                     "trajectory_ground_truth": r["trajectory_ground_truth"], "calibration": r["calibration"],
                     "pano_shape": r["pano_shape"], "notes": list(res.notes)})
        if not args.json:
            traj = "no trajectory" if not r["trajectory"] else (
                f"trajectory {r['trajectory']} ({'ground truth' if r['trajectory_ground_truth'] else 'estimate'})")
            say(args, f"{res.path}: {r['events']:,} events over {r['duration_us'] * 1e-6:.4f} s, "
                      f"{r['size'][0]} x {r['size'][1]}, {traj}")
            for note in res.notes:
                say(args, f"  {note}")
    emit(args, {"out": str(args.out), "scenes": done},
         f"{args.out}: {len(done)} scene(s) added (split {args.split})")
    return 0
