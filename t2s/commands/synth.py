"""``python -m t2s synth OUT --frames N --seed S [--image-scale F] [--workers K]``.

Writes the synthetic tri-sensor grounding benchmark in the real VoD / Talk2Sensors layout
(docs/interfaces.md); rerunning with the same arguments resumes an interrupted run.
"""
from __future__ import annotations

import time

from ..data.synth.writer import SynthSpec, write_root
from .outdir import removing_on_failure


def add_arguments(parser) -> None:
    parser.add_argument("out", help="output root (created; a partly written root is resumed)")
    parser.add_argument("--frames", type=int, default=500,
                        help="number of frames (8682 = the size of the real set; default 500)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--image-scale", type=float, default=1.0,
                        help="shrink the image and its intrinsics together, in (0, 1] (default 1)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes to use (default: all CPU cores)")
    parser.add_argument("--frames-per-scene", type=int, default=10,
                        help="consecutive frames drawn from one street scene (default 10)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from pathlib import Path

    if args.frames < 1:
        raise SystemExit("--frames must be at least 1")
    if args.frames > 99999:
        raise SystemExit("--frames must be at most 99999 (5-digit VoD frame ids)")
    if not (0.0 < args.image_scale <= 1.0):
        raise SystemExit(f"--image-scale must lie in (0, 1], got {args.image_scale}")
    spec = SynthSpec(frames=args.frames, seed=args.seed, image_scale=args.image_scale,
                     frames_per_scene=args.frames_per_scene)
    t0 = time.time()

    def done(root):  # finished frames (their prompt_meta file is written last)
        return sorted((root / "lidar" / "training" / "prompt_meta").glob("*.json"))

    try:
        # a failure before any frame is complete leaves no new folder (nor new entries in an
        # existing one); finished frames stay, for a rerun to resume from
        with removing_on_failure(args.out, keep=lambda root: bool(done(root))):
            st = write_root(args.out, spec, workers=args.workers, progress=not args.quiet)
    except ValueError as e:
        raise SystemExit(str(e))
    except KeyboardInterrupt:
        n = len(done(Path(args.out))) if Path(args.out).is_dir() else 0
        raise SystemExit(f"interrupted: {n} of {args.frames} frames written to {args.out}; "
                         f"rerun the same command to finish" if n else
                         f"interrupted: nothing written to {args.out}") from None
    dt = time.time() - t0
    n = max(st["written"], 1)
    print(f"wrote {st['written']} frames ({st['skipped']} already present) to {args.out} in "
          f"{dt:.1f} s ({st['written'] / max(dt, 1e-9):.2f} frames/s); mean points per frame: "
          f"LiDAR {st['lidar_points'] / n:.0f}, radar {st['radar_points'] / n:.0f}")
    return 0
