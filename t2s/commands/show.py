"""``t2s show ROOT FRAME [--sensors camera lidar radar] [--radar R1|R3|R5] [--out PNG]``."""
from __future__ import annotations

from ..data.vod import VoDRoot, best_radar
from ..errors import DataError
from ..viz.frame import BEV_RANGE, draw_frame, save_png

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


def run(args) -> int:
    sensors = []
    for s in args.sensors:
        if s.lower() not in SENSOR_ALIASES:
            print(f"error: unknown sensor {s!r}: use camera, lidar, radar")
            return 2
        sensors.append(SENSOR_ALIASES[s.lower()])
    radar = best_radar(args.root) if args.radar == "auto" else args.radar
    if "radar" not in sensors:
        radar = None
    try:
        frame = VoDRoot(args.root, radar=radar).frame(args.frame)
        fig = draw_frame(frame, sensors, tuple(args.bev_range) if args.bev_range else BEV_RANGE,
                         width_px=args.width)
    except DataError as e:
        print(f"error: {e}")
        return 2
    out = args.out or f"show_{frame.frame_id}.png"
    size = save_png(fig, out)
    print(f"wrote {out} ({size / 1024:.0f} KiB; sensors {' '.join(sensors)}"
          f"{'; radar ' + radar if radar else ''})")
    return 0
