"""``t2s show ROOT FRAME [--sensors camera lidar radar] [--radar R1|R3|R5] [--out PNG]``.

A chosen sensor the frame lacks (no camera image, no radar folder) is left out with a
``warning:`` line naming what is missing, and the closing line lists the sensors drawn.
Errors (a bad root or frame, an ``--out`` that cannot be written) are one ``error:`` line on
stderr, exit 2, with nothing written.
"""
from __future__ import annotations

import sys

from ..data.vod import IMAGE_EXTS, VoDRoot, best_radar
from ..viz.frame import BEV_RANGE, draw_frame, save_png
from .outdir import check_writable
from .usage import UsageError, raise_os_error

SENSOR_ALIASES = {"camera": "camera", "c": "camera", "lidar": "lidar", "l": "lidar",
                  "radar": "radar", "r": "radar"}


def add_arguments(parser) -> None:
    parser.add_argument("root", help="VoD / Talk2Sensors root (holds lidar/, radar*/)")
    parser.add_argument("frame", help="frame id, e.g. 00549")
    parser.add_argument("--sensors", nargs="+", default=["camera", "lidar", "radar"],
                        metavar="SENSOR", help="any of camera lidar radar (default: all)")
    parser.add_argument("--radar", default="auto", choices=("auto", "R1", "R3", "R5"),
                        help="radar accumulation (default auto: the most scans found)")
    parser.add_argument("--out", default=None, metavar="PNG",
                        help="output PNG (default: show_<frame>.png)")
    parser.add_argument("--bev-range", nargs=4, type=float, default=None,
                        metavar=("XMIN", "XMAX", "YMIN", "YMAX"),
                        help="BEV range in metres, LiDAR frame (default 0 51.2 -25.6 25.6)")
    parser.add_argument("--width", type=int, default=1400, help="figure width in pixels")


def missing_image(vod: VoDRoot, frame) -> str:
    """Where the frame's camera image was looked for, for the warning."""
    split = vod.split_of(frame.frame_id)
    first = vod._expected(vod.lidar_dir, split, "image_2", frame.frame_id, IMAGE_EXTS[0])
    return f"{first} (nor {', '.join(IMAGE_EXTS[1:])})"


def run(args) -> int:
    sensors = []
    for s in args.sensors:
        if s.lower() not in SENSOR_ALIASES:
            raise UsageError(f"--sensors: unknown sensor {s!r}: use camera, lidar, radar")
        if SENSOR_ALIASES[s.lower()] not in sensors:
            sensors.append(SENSOR_ALIASES[s.lower()])
    radar = best_radar(args.root) if args.radar == "auto" else args.radar
    if "radar" not in sensors:
        radar = None
    vod = VoDRoot(args.root, radar=radar)   # a bad root or frame: DataError, one line by t2s.cli
    frame = vod.frame(args.frame)
    out = check_writable(args.out or f"show_{frame.frame_id}.png", "--out", folder=False)
    missing = []   # (sensor, why) of chosen sensors the frame lacks
    if "camera" in sensors and frame.image_path is None:
        missing.append(("camera", f"frame {frame.frame_id} has no camera image: "
                                  f"{missing_image(vod, frame)} is missing"))
    if "radar" in sensors and radar is None:
        missing.append(("radar", f"{args.root}: no radar folder (radar/, radar_3frames/ or "
                                 f"radar_5frames/ with training/velodyne)"))
    for sensor, _ in missing:
        sensors.remove(sensor)
    if not sensors:
        raise UsageError("; ".join(why for _, why in missing) + "; nothing else to draw")
    for sensor, why in missing:
        print(f"warning: {why}; drawing without the {sensor}", file=sys.stderr)
    fig = draw_frame(frame, sensors, tuple(args.bev_range) if args.bev_range else BEV_RANGE,
                     width_px=args.width)
    try:
        size = save_png(fig, out)
    except OSError as e:
        raise_os_error(e, f"--out {out}: cannot write")
    print(f"wrote {out} ({size / 1024:.0f} KiB; sensors {' '.join(sensors)}"
          f"{'; radar ' + radar if radar else ''})")
    return 0
