"""How many frames a synthetic root needs for val and test splits that the VoD protocol does
not cap (issue 11, item 5): at least 41 valid boxes of every class in the EAA.

A frame's content depends on the seed and its index alone (its scene is ``index //
frames_per_scene``), while the split of each scene depends on the number of scenes.  So the
referred labels of frames ``0 .. --frames - 1`` are generated once (the generator of
``python -m t2s synth`` without rendering images, written and read back as label text, as a
root holds them), and for every root size ``N`` of the scan (``--step``) the val and test
splits of that root are counted with :func:`t2s.data.stats.valid_boxes`' rule (the protocol
itself, 40 px height rule at ``40 x --image-scale``).

    .venv/bin/python benchmarks/split_sizes.py --frames 3000 --step 100 --seed 0
    .venv/bin/python benchmarks/split_sizes.py --frames 3000 --step 100 --seed 42 --json out.json

Prints one line per size and the smallest size from which every larger size of the scan has
both splits uncapped in the EAA (the DCA counts are printed beside them).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from t2s.data.kitti import Labels, format_labels, parse_label_lines  # noqa: E402
from t2s.data.synth.writer import (SPLIT_FRACTIONS, SynthSpec, frame_split_lists,  # noqa: E402
                                   generate_frame)
from t2s.eval.vod_protocol import (CLASSES, MIN_HEIGHT, UNCAPPED_GT,  # noqa: E402
                                   evaluate_vod)
from t2s.io import atomic_write_json  # noqa: E402


def _labels(job) -> Labels:
    spec, index = job
    data = generate_frame(spec, index, render_image=False)
    text = format_labels(data["labels_all"].select(data["referred"]), with_score=True)
    return parse_label_lines(text.splitlines(), f"frame {index:05d}")


def counts(labels: list, min_height: float) -> dict:
    """``{"EAA": {class: valid boxes}, "DCA": {...}}`` of a split's referred labels."""
    res = evaluate_vod(labels, [Labels()] * len(labels), min_height=min_height)
    return {reg: {c: int(res[reg][c]["num_gt"]) for c in CLASSES} for reg in ("EAA", "DCA")}


def scan(labels: list, args) -> list:
    rows = []
    for n in range(args.step, len(labels) + 1, args.step):
        spec = SynthSpec(frames=n, seed=args.seed, image_scale=args.image_scale,
                         frames_per_scene=args.frames_per_scene)
        row = {"frames": n}
        for split, ids in frame_split_lists(spec).items():
            if split == "train":
                continue
            row[split] = {"frames": len(ids), **counts([labels[int(i)] for i in ids],
                                                       MIN_HEIGHT * args.image_scale)}
        row["uncapped"] = all(row[s]["EAA"][c] >= UNCAPPED_GT for s in ("val", "test")
                              for c in CLASSES)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=3000, help="largest root size scanned")
    p.add_argument("--step", type=int, default=100, help="root sizes scanned: step, 2 step, ...")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-scale", type=float, default=0.25)
    p.add_argument("--frames-per-scene", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", default=None, help="also write the scan as JSON")
    args = p.parse_args(argv)
    spec = SynthSpec(frames=args.frames, seed=args.seed, image_scale=args.image_scale,
                     frames_per_scene=args.frames_per_scene)
    t0 = time.time()
    jobs = [(spec, i) for i in range(args.frames)]
    with mp.get_context("fork").Pool(args.workers) as pool:
        labels = pool.map(_labels, jobs, chunksize=8)
    gen_s = time.time() - t0
    rows = scan(labels, args)
    fr = ", ".join(f"{k} {v:.0%}" for k, v in SPLIT_FRACTIONS)
    print(f"seed {args.seed}, {args.frames_per_scene} frames a scene, scenes dealt {fr}; "
          f"labels of {args.frames} frames in {gen_s:.0f} s")
    print("frames | val frames: EAA Car/Ped/Cyc (DCA) | test frames: EAA Car/Ped/Cyc (DCA)")
    for r in rows:
        cells = [f"{r[s]['frames']}: " + "/".join(str(r[s]['EAA'][c]) for c in CLASSES)
                 + " (" + "/".join(str(r[s]['DCA'][c]) for c in CLASSES) + ")"
                 for s in ("val", "test")]
        print(f"{r['frames']:6d} | {cells[0]:<32} | {cells[1]:<32} |"
              f"{' uncapped' if r['uncapped'] else ''}")
    first = next((r["frames"] for i, r in enumerate(rows)
                  if all(x["uncapped"] for x in rows[i:])), None)
    print(f"smallest size from which every larger one scanned is uncapped: {first}")
    if args.json:
        atomic_write_json(args.json, {"seed": args.seed, "image_scale": args.image_scale,
                                      "frames_per_scene": args.frames_per_scene,
                                      "rows": rows, "uncapped_from": first,
                                      "generation_s": round(gen_s, 1)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
