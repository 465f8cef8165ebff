"""Why a trained set-prediction model's referring scores stop below 1: queries per object.

    python benchmarks/score_ceiling.py RUN [RUN...] [--split val] [--frames 100] [--radius 1.0]

For every referred box of the first ``--frames`` frames: how many of the last decoder layer's
queries predict a centre within ``--radius`` metres of it (BEV), the largest and the summed
referring score (sigmoid) of those queries; over all queries, the largest score per frame.
The set loss (Eq. 25) matches exactly one query to a box and pushes every other query to 0;
when ``n`` queries are alike (the same place, the same content), the binary cross-entropy is
smallest with each at ``1 / n``, so the best score reads about ``1 / n`` and the scores of a
box sum to about 1. A run prints one line of means and the table of the best score by the
number of queries near the box; for the objects of the frame that the prompt does not refer
to (``label_all``), how many have a query near them and that query's score: a model that
cannot tell the referred object from others spreads its score over all of them (the scores
of a frame then sum to about its number of referred boxes, each candidate near 1 / n).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from t2s.data.dataset import build_dataset, collate  # noqa: E402
from t2s.engine.infer import load_for_eval  # noqa: E402
from t2s.models.box_coder import decode_boxes  # noqa: E402


def near_queries(centres: np.ndarray, scores: np.ndarray, gt: np.ndarray, radius: float):
    """Per referred box (M, 7): (queries within ``radius`` m in BEV, their best score, their
    summed score) from the queries' centres (Nq, 3) and scores (Nq,)."""
    out = []
    for box in gt:
        d = np.hypot(centres[:, 0] - box[0], centres[:, 1] - box[1])
        near = d <= radius
        out.append((int(near.sum()), float(scores[near].max()) if near.any() else 0.0,
                    float(scores[near].sum())))
    return out


@torch.no_grad()
def analyse(run, split: str, frames: int, radius: float) -> dict:
    model, cfg, _ = load_for_eval(run)
    ds = build_dataset(cfg, split, train=False)
    rows, best, others, totals, referred = [], [], [], [], []
    n = min(frames, len(ds.ids))
    for start in range(0, n, 4):
        items = [ds.item(i) for i in range(start, min(start + 4, n))]
        batch = collate([s for _, s in items])
        out = model(batch)
        scores = out["logits"][-1].sigmoid().numpy()                      # (B, Nq)
        boxes = decode_boxes(out["boxes"][-1]).numpy()                   # (B, Nq, 7)
        for b, (frame, sample) in enumerate(items):
            gt = sample["target"]["boxes"].numpy().reshape(-1, 7)
            best.append(float(scores[b].max()))
            totals.append(float(scores[b].sum()))
            referred.append(len(gt))
            rows += near_queries(boxes[b, :, :3], scores[b], gt, radius)
            if frame.all_boxes is not None and len(frame.all_boxes):
                # the objects the prompt does not refer to (label_all minus the referred)
                allb = np.asarray(frame.all_boxes, dtype=np.float64).reshape(-1, 7)

                d = np.hypot(allb[:, None, 0] - gt[None, :, 0], allb[:, None, 1] - gt[None, :, 1]) \
                    if len(gt) else np.full((len(allb), 1), np.inf)
                rest = allb[d.min(1) > 0.1]
                others += near_queries(boxes[b, :, :3], scores[b], rest, radius)
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    by_count = {}
    for k in sorted(set(rows[:, 0].astype(int))):
        sel = rows[:, 0] == k
        by_count[int(k)] = {"boxes": int(sel.sum()), "best_score": float(rows[sel, 1].mean()),
                            "score_sum": float(rows[sel, 2].mean())}
    others = np.asarray(others, dtype=np.float64).reshape(-1, 3)
    hit = others[others[:, 0] > 0]
    return {"run": str(run), "boxes": len(rows), "frames": n,
            "other_objects": len(others),
            "other_covered": float((others[:, 0] > 0).mean()) if len(others) else None,
            "other_best_score": float(hit[:, 1].mean()) if len(hit) else None,
            "queries_near": float(rows[:, 0].mean()) if len(rows) else None,
            "best_score_near": float(rows[:, 1].mean()) if len(rows) else None,
            "score_sum_near": float(rows[:, 2].mean()) if len(rows) else None,
            "frame_max_score": float(np.mean(best)), "frame_max_score_max": float(np.max(best)),
            "frame_score_sum": float(np.mean(totals)), "frame_referred": float(np.mean(referred)),
            "by_count": by_count}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--split", default="val")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--radius", type=float, default=1.0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    for run in a.runs:
        r = analyse(run, a.split, a.frames, a.radius)
        print(f"{run}: {r['boxes']} referred boxes in {r['frames']} frames; queries within "
              f"{a.radius} m of a box {r['queries_near']:.2f}, their best score "
              f"{r['best_score_near']:.3f}, their score sum {r['score_sum_near']:.3f}; best "
              f"score of a frame {r['frame_max_score']:.3f} (max {r['frame_max_score_max']:.3f})")
        print(f"  scores of all queries summed per frame {r['frame_score_sum']:.2f} against "
              f"{r['frame_referred']:.2f} referred boxes a frame")
        if r["other_objects"]:
            print(f"  objects not referred: {r['other_objects']}, with a query within "
                  f"{a.radius} m: {100 * r['other_covered']:.0f} %, that query's score "
                  f"{r['other_best_score'] or 0:.3f}")
        print("  queries near a box | boxes | best score | score sum")
        for k, v in r["by_count"].items():
            print(f"  {k:>18} | {v['boxes']:>5} | {v['best_score']:.3f} | {v['score_sum']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
