"""``t2s info ROOT [--radar R1 R3 R5] [--json FILE] [--limit N]``: statistics of a data root.

Errors (a bad root, a ``--json`` file that cannot be written) are one ``error:`` line on
stderr, exit 2, with nothing written.
"""
from __future__ import annotations

from ..data.stats import collect_stats, format_stats
from ..io import atomic_write_json
from .outdir import check_writable
from .usage import UsageError, raise_os_error


def add_arguments(parser) -> None:
    parser.add_argument("root", help="VoD / Talk2Sensors root (holds lidar/, radar*/)")
    parser.add_argument("--radar", nargs="+", choices=("R1", "R3", "R5"), default=None,
                        help="radar accumulations to count (default: every one found)")
    parser.add_argument("--json", metavar="FILE", default=None,
                        help="also write the statistics as JSON (atomic write)")
    parser.add_argument("--limit", type=int, default=None,
                        help="count only the first N frames (quick look at a large root)")


def run(args) -> int:
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be at least 1, got {args.limit}")
    if args.json:
        check_writable(args.json, "--json", folder=False)
    st = collect_stats(args.root, radars=args.radar, limit=args.limit)  # DataError: t2s.cli
    print(format_stats(st))
    if args.json:
        try:
            atomic_write_json(args.json, st)
        except OSError as e:
            raise_os_error(e, f"--json {args.json}: cannot write")
        print(f"wrote {args.json}")
    return 0
