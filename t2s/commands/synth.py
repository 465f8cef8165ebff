"""``python -m t2s synth OUT --frames N --seed S [--image-scale F] [--workers K]``.

Writes the synthetic tri-sensor grounding benchmark in the real VoD / Talk2Sensors layout
(docs/interfaces.md); rerunning with the same arguments resumes an interrupted run.  ``OUT`` is
a new or empty folder or a root this command wrote (its ``synth.json``); anything else, and a
path that cannot be written, is refused with one ``error:`` line (exit 2) before any work.
Ctrl-C: one ``interrupted:`` line saying how many frames are finished, exit 130.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..data.synth.writer import SynthSpec, write_root
from .outdir import check_writable, removing_on_failure
from .usage import UsageError, raise_os_error

GENERATOR = "t2s.data.synth"   # the "generator" entry of the synth.json a root of ours holds


def add_arguments(parser) -> None:
    parser.add_argument("out", help="output root: a new or empty folder, or a root written by "
                                    "this command (a partly written one is resumed)")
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


def check_out(out) -> None:
    """Refuse (UsageError) an ``OUT`` that cannot be written, or a non-empty folder that is not
    a root written by ``t2s synth`` (no ``synth.json`` of ours): writing there would mix the
    benchmark's files into someone else's."""
    p = check_writable(out, "OUT", folder=True)
    if not (p.is_dir() and any(p.iterdir())):
        return
    meta = p / "synth.json"
    try:
        ours = json.loads(meta.read_text()).get("generator") == GENERATOR
    except (OSError, ValueError, AttributeError):
        ours = False
    if not ours:
        why = "its synth.json is not the generator's" if meta.exists() else "no synth.json"
        raise UsageError(f"OUT {p}: folder is not empty and is not a root written by "
                         f"`t2s synth` ({why}); write into a new or empty folder")


def run(args) -> int:
    if args.frames < 1:
        raise UsageError("--frames must be at least 1")
    if args.frames > 99999:
        raise UsageError("--frames must be at most 99999 (5-digit VoD frame ids)")
    if not (0.0 < args.image_scale <= 1.0):
        raise UsageError(f"--image-scale must lie in (0, 1], got {args.image_scale}")
    if args.frames_per_scene < 1:
        raise UsageError(f"--frames-per-scene must be at least 1, got {args.frames_per_scene}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    check_out(args.out)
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
    except ValueError as e:   # a root of another generator version or other parameters
        raise UsageError(str(e)) from None
    except OSError as e:      # e.g. the disk is full or the folder turned read-only
        raise_os_error(e)
    except KeyboardInterrupt:
        n = len(done(Path(args.out))) if Path(args.out).is_dir() else 0
        print(f"interrupted: {n} of {args.frames} frames written to {args.out}; rerun the same "
              f"command to finish" if n else f"interrupted: nothing written to {args.out}",
              file=sys.stderr)
        return 130
    dt = time.time() - t0
    n = max(st["written"], 1)
    print(f"wrote {st['written']} frames ({st['skipped']} already present) to {args.out} in "
          f"{dt:.1f} s ({st['written'] / max(dt, 1e-9):.2f} frames/s); mean points per frame: "
          f"LiDAR {st['lidar_points'] / n:.0f}, radar {st['radar_points'] / n:.0f}")
    return 0
