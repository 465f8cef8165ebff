"""Generation speed of the synthetic benchmark: frames per second at full and reduced image scale.

    python benchmarks/synth_speed.py [--frames 40] [--workers 2] [--scales 1.0 0.5 0.25]

Each scale writes a fresh root into a temporary folder with ``--workers`` processes (default 2,
the CI machine's cores) and reports wall-clock frames/s, CPU seconds per frame and the disk
footprint per frame.  The machine should be otherwise idle for the numbers to mean anything.
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from t2s.data.synth.writer import SynthSpec, write_root


def _cpu_children():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    s = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime + s.ru_utime + s.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    for scale in args.scales:
        tmp = Path(tempfile.mkdtemp(prefix="synth_speed_"))
        try:
            c0, t0 = _cpu_children(), time.perf_counter()
            write_root(tmp / "root", SynthSpec(frames=args.frames, seed=args.seed, image_scale=scale),
                       workers=args.workers, progress=False)
            wall = time.perf_counter() - t0
            cpu = _cpu_children() - c0
            size = sum(p.stat().st_size for p in (tmp / "root").rglob("*") if p.is_file() and not p.is_symlink())
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        rows.append((scale, args.frames / wall, cpu / args.frames, size / args.frames / 1e6,
                     500 * wall / args.frames))
    print(f"synthetic benchmark generation, {args.frames} frames, {args.workers} workers, "
          f"{os.cpu_count()} CPUs visible")
    print(f"{'image scale':>11}  {'frames/s':>8}  {'CPU s/frame':>11}  {'MB/frame':>8}  {'500 frames (s)':>14}")
    for scale, fps, cpu, mb, t500 in rows:
        print(f"{scale:>11.2f}  {fps:>8.2f}  {cpu:>11.3f}  {mb:>8.2f}  {t500:>14.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
