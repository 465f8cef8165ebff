"""Where a run's boxes land: does a system fail to localise objects, or localise them and pick
the wrong one?

For each evaluated run (its ``eval_val/pred`` folder of KITTI-format predictions, as
``t2s evaluate`` and ``benchmarks/claims.py`` write them) and the root's labels, per frame:

- **top-1 against the referred objects** (``label_2``): the highest-scoring box's bird's-eye
  centre offset to the nearest referred box, split into lateral (camera x) and depth (camera z);
- **top-k against every object** (``label_all``): the same for the k highest-scoring boxes and
  the nearest object of any class, referred or not.

A system whose top-k sit on objects (small offsets to ``label_all``) but whose top-1 misses
the referred one detects without grounding; one whose boxes sit on no object does not localise.
Offsets are medians over frames (top-1) or over boxes (top-k); "within 2 m" is the share of
those with a bird's-eye centre distance under 2 m.  Frames with no prediction or no label are
left out (their count is printed).

    .venv/bin/python benchmarks/localisation.py --root data/claims_synth \\
        runs/claims/BEVFormer@C/seed2 runs/claims/Mono3DVG-TR@C/seed1 [--k 5] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from t2s.data.kitti import read_labels  # noqa: E402
from t2s.io import atomic_write_json  # noqa: E402


def nearest_offsets(pred_xz: np.ndarray, gt_xz: np.ndarray) -> np.ndarray:
    """Per predicted centre ``pred_xz (P, 2)`` (camera x, z) the offset ``gt - pred`` to the
    nearest of ``gt_xz (G, 2)`` in the bird's-eye plane -> ``(P, 2)``; G must be >= 1."""
    if len(gt_xz) == 0:
        raise ValueError("nearest_offsets: no ground-truth boxes to compare with")
    d = gt_xz[None, :, :] - pred_xz[:, None, :]              # (P, G, 2)
    j = np.linalg.norm(d, axis=-1).argmin(axis=1)            # (P,)
    return d[np.arange(len(pred_xz)), j]                     # (P, 2)


def summarise(offsets: np.ndarray) -> dict:
    """Medians of ``|lateral|``, depth (gt - pred, signed), ``|depth|`` and the share within 2 m,
    of ``offsets (N, 2)``."""
    dist = np.linalg.norm(offsets, axis=1)
    return {"n": int(len(offsets)),
            "median_abs_lateral_m": float(np.median(np.abs(offsets[:, 0]))),
            "median_depth_m": float(np.median(offsets[:, 1])),
            "median_abs_depth_m": float(np.median(np.abs(offsets[:, 1]))),
            "within_2m": float((dist < 2.0).mean())}


def run_offsets(run: Path, root: Path, k: int) -> dict:
    pred_dir = run / "eval_val" / "pred"
    if not pred_dir.is_dir():
        raise SystemExit(f"error: {pred_dir}: no predictions (evaluate the run first)")
    labels = root / "lidar" / "training"
    for sub in ("label_2", "label_all"):
        if not (labels / sub).is_dir():
            raise SystemExit(f"error: {labels / sub}: missing (is --root a t2s / VoD root?)")
    top1, topk, skipped = [], [], 0
    for f in sorted(pred_dir.glob("*.txt")):
        pred = read_labels(f)
        referred = read_labels(labels / "label_2" / f.name)
        every = read_labels(labels / "label_all" / f.name)
        if len(pred) == 0 or len(referred) == 0 or len(every) == 0:
            skipped += 1
            continue
        order = np.argsort(-pred.score, kind="stable")
        xz = pred.loc[:, [0, 2]][order]                      # (P, 2) highest score first
        top1.append(nearest_offsets(xz[:1], referred.loc[:, [0, 2]]))
        topk.append(nearest_offsets(xz[:k], every.loc[:, [0, 2]]))
    if not top1:
        raise SystemExit(f"error: {pred_dir}: no frame with both predictions and labels")
    return {"run": str(run), "frames_left_out": skipped,
            "top1_vs_referred": summarise(np.concatenate(top1)),
            f"top{k}_vs_any": summarise(np.concatenate(topk))}


def markdown(rows: list, k: int) -> str:
    out = [f"| run | top-1 vs referred: abs lateral / depth / abs depth (m), within 2 m | "
           f"top-{k} vs any object: abs lateral / depth / abs depth (m), within 2 m |",
           "|---|---|---|"]
    for r in rows:
        cells = []
        for key in ("top1_vs_referred", f"top{k}_vs_any"):
            s = r[key]
            cells.append(f"{s['median_abs_lateral_m']:.2f} / {s['median_depth_m']:+.2f} / "
                         f"{s['median_abs_depth_m']:.2f}, {100 * s['within_2m']:.0f} % (n {s['n']})")
        out.append(f"| {r['run']} | {cells[0]} | {cells[1]} |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders holding eval_val/pred")
    ap.add_argument("--root", type=Path, required=True, help="the dataset root the runs used")
    ap.add_argument("--k", type=int, default=5, help="boxes per frame against every object")
    ap.add_argument("--out", type=Path, help="also write the numbers as JSON (atomically)")
    args = ap.parse_args(argv)
    if args.k < 1:
        ap.error("--k must be at least 1")
    rows = [run_offsets(r, args.root, args.k) for r in args.runs]
    print(markdown(rows, args.k))
    if args.out:
        atomic_write_json(args.out, {"root": str(args.root), "k": args.k, "runs": rows})


if __name__ == "__main__":
    main()
