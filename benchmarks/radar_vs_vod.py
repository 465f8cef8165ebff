"""Single-scan radar of a synthetic root against the real View-of-Delft example frames.

    python benchmarks/radar_vs_vod.py ../shared/vod_example ROOT [--limit N]

Prints a markdown table (``t2s.data.stats.radar_stats``): returns per scan, the frame's mean
RCS, median range, RCS > 0 outside the boxes, moving clutter, and per class the in-box RCS
against the frame mean, the share of in-box returns with RCS > 0 and the returns per object
(boxes grown by 0.3 m a side; every labelled object).
"""
from __future__ import annotations

import argparse
import sys

from t2s.data.stats import format_radar_table, radar_stats
from t2s.errors import DataError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("real", help="a View-of-Delft root (e.g. ../shared/vod_example)")
    ap.add_argument("roots", nargs="+", help="synthetic roots to compare")
    ap.add_argument("--limit", type=int, default=None, help="first N frames of each root")
    args = ap.parse_args(argv)
    try:
        cols = {f"View-of-Delft ({args.real})": radar_stats(args.real)}
        for r in args.roots:
            cols[r] = radar_stats(r, limit=args.limit)
    except (DataError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_radar_table(cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
