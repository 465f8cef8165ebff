"""``t2s info ROOT [--radar R1 R3 R5] [--json FILE] [--limit N]``: statistics of a data root."""
from __future__ import annotations

from ..data.stats import collect_stats, format_stats
from ..errors import DataError
from ..io import atomic_write_json


def add_arguments(parser) -> None:
    parser.add_argument("root", help="VoD / Talk2Sensors root (holds lidar/, radar*/)")
    parser.add_argument("--radar", nargs="+", choices=("R1", "R3", "R5"), default=None,
                        help="radar accumulations to count (default: every one found)")
    parser.add_argument("--json", metavar="FILE", default=None,
                        help="also write the statistics as JSON (atomic write)")
    parser.add_argument("--limit", type=int, default=None,
                        help="count only the first N frames (quick look at a large root)")


def run(args) -> int:
    try:
        st = collect_stats(args.root, radars=args.radar, limit=args.limit)
    except DataError as e:
        print(f"error: {e}")
        return 2
    print(format_stats(st))
    if args.json:
        atomic_write_json(args.json, st)
        print(f"wrote {args.json}")
    return 0
