"""Simulate DVS events from a video, a folder of images or a frame stack.

INPUT is one of

- a video file (anything OpenCV reads; its frame rate is used unless --fps or --timestamps is given),
- a folder of images (sorted by name; png, jpg, tif, bmp, exr, ...),
- an ``.npy`` stack (T x H x W, or T x H x W x 3 RGB) or an ``.npz`` with one array (or one named
  ``frames``).

Pixel values become linear luminance: uint8 is sRGB-decoded to linear and divided by 255, uint16 is
taken as linear and divided by 65535, float is taken as linear luminance as is; colour becomes luminance
with the Rec.709 weights (videos and image files are read as BGR, stacks as RGB). With --sensor the
frames are resized (area averaging when shrinking) to that camera preset's size; frames of another aspect
ratio are refused rather than stretched. The calibration written is the preset's only when the frames
already have its size (frames rendered for that sensor); resized frames never went through its optics, so
they get a nominal pinhole at its size, and the file says which (``calibration_source``).

OUT ending in ``.h5`` or ``.hdf5`` is a scene-format file with the events and the simulator settings as
attributes (no trajectory or ground truth); OUT ending in ``.txt`` gets one ``t x y p`` line per event
(t in microseconds, p = -1 or +1); other names are refused. The output is written under a temporary name and renamed when
complete; an existing OUT is kept unless --force.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from panoscan.cli._out import emit

NAME = "simulate"
HELP = "simulate events from a video, an image folder or an .npy/.npz frame stack"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``panoscan simulate``."""
    p.add_argument("input", metavar="INPUT", help="video file, folder of images, or .npy/.npz frame stack")
    p.add_argument("--out", required=True, metavar="OUT",
                   help="output: scene file (.h5, .hdf5) or text file (.txt: t x y p)")
    p.add_argument("--preset", default="noisy", help="simulator preset (ideal, clean, noisy, davis346, "
                                                     "dvxplorer; default noisy)")
    p.add_argument("--sim-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="override a simulator config field (repeatable), e.g. --sim-arg cutoff_hz=100")
    times = p.add_mutually_exclusive_group()
    times.add_argument("--fps", type=float, help="frame rate of the input (frame k at k / fps seconds)")
    times.add_argument("--timestamps", metavar="FILE",
                       help="frame times in microseconds: a text file (one per line) or an .npy array")
    p.add_argument("--sensor", metavar="NAME", help="resize the frames to this camera preset's size (or file:CALIB, a "
                   "ROS / Kalibr YAML or Camera JSON that states its size)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    p.add_argument("--chunk", type=int, default=64, help="frames per simulator call (default 64)")
    p.add_argument("--force", action="store_true", help="replace an existing OUT")


def run(args: argparse.Namespace) -> int:
    """Simulate INPUT and write OUT."""
    from panoscan.pipeline.simulate import simulate_input

    info = simulate_input(Path(args.input), Path(args.out), preset=args.preset, sim_args=list(args.sim_arg),
                          fps=args.fps, timestamps=args.timestamps, sensor=args.sensor, seed=args.seed,
                          chunk=args.chunk, force=args.force, progress=not (args.quiet or args.json))
    emit(args, info, f"{info['out']}: {info['events']:,} events from {info['frames']} frames "
                     f"({info['width']} x {info['height']}, preset {info['preset']})")
    return 0
