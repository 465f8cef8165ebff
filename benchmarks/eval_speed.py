"""Speed (and agreement) of our VoD protocol against the official devkit.

A VoD-val-sized set is generated, seeded: 1,296 frames, about 5 ground-truth boxes a frame
(Car, Pedestrian, Cyclist and some other VoD classes) and about 50 predictions a frame over
the 3 evaluated classes (noisy copies of the ground truth plus random false positives),
with real projected 2D boxes through a VoD-like camera.  Both are written as KITTI folders;
then both regions (EAA and DCA) are evaluated from the folders.

    python benchmarks/eval_speed.py [--frames 1296] [--seed 0] [--keep DIR]
        [--official-python PY [--official-path DIR]]

``--official-python`` names a Python interpreter that can ``import vod`` (the package
``vod-tudelft`` plus ``numba``, installed in a separate virtual environment, never in this
project's); ``--official-path`` is put first on its ``PYTHONPATH`` (a copy of the package
with its debug +0.01 offset removed).  ``--devkit-offset 0.01`` makes ours reproduce the
unpatched package instead.  The official code returns only the 11-point 3D, BEV and AOS
values; the script also calls its ``do_eval`` (untimed) to compare the 40-point and 2D values.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from t2s.data.kitti import Labels  # noqa: E402
from t2s.eval.kitti_io import load_folders, write_labels_file  # noqa: E402
from t2s.eval.vod_protocol import evaluate_vod  # noqa: E402
from t2s.geometry import alpha_from_rot, camera_box_corners, project_to_image, wrap_angle  # noqa: E402

P2 = np.array([[1495.0, 0, 961.0, 0], [0, 1495.0, 625.0, 0], [0, 0, 1, 0]])
IMAGE = (1936, 1216)
# class -> (h, w, l) mean size in metres
SIZES = {"Car": (1.6, 1.8, 4.2), "Pedestrian": (1.75, 0.6, 0.7), "Cyclist": (1.7, 0.7, 1.8),
         "rider": (1.7, 0.6, 0.8), "bicycle": (1.1, 0.6, 1.7), "truck": (3.0, 2.5, 8.0)}
GT_MIX = (["Car"] * 3 + ["Pedestrian"] * 4 + ["Cyclist"] * 3 + ["rider", "bicycle", "truck"])
EVAL = ("Car", "Pedestrian", "Cyclist")


def _labels(names, loc, dims, rot, score=None):
    n = len(names)
    corners = camera_box_corners(loc, dims, rot).reshape(-1, 3)
    uv, depth = project_to_image(corners, P2)
    uv = uv.reshape(n, 8, 2)
    W, H = IMAGE
    bbox = np.stack([np.clip(uv[..., 0].min(1), 0, W - 1), np.clip(uv[..., 1].min(1), 0, H - 1),
                     np.clip(uv[..., 0].max(1), 0, W - 1), np.clip(uv[..., 1].max(1), 0, H - 1)], 1)
    return Labels(name=np.asarray(names, dtype=object), truncated=np.zeros(n),
                  occluded=np.zeros(n, np.int64), alpha=alpha_from_rot(rot, loc), bbox=bbox,
                  dims_hwl=dims, loc=loc, rot=wrap_angle(rot),
                  score=np.ones(n) if score is None else score)


def make_dataset(n_frames: int = 1296, seed: int = 0, n_pred: int = 50):
    """Seeded ground truth and predictions: two lists of :class:`Labels` (camera frame)."""
    rng = np.random.default_rng(seed)
    gts, dts = [], []
    for _ in range(n_frames):
        k = int(rng.integers(2, 9))  # about 5 a frame
        names = rng.choice(GT_MIX, k)
        z = rng.uniform(4.0, 45.0, k)
        x = rng.uniform(-0.45, 0.45, k) * z  # inside the camera's field of view
        loc = np.stack([x, rng.normal(1.6, 0.1, k), z], 1)
        dims = np.array([SIZES[n] for n in names]) * rng.uniform(0.85, 1.15, (k, 3))
        rot = rng.uniform(-np.pi, np.pi, k)
        gts.append(_labels(names, loc, dims, rot))
        # predictions: 1-4 noisy copies of each evaluated-class box, the rest random
        ev = np.nonzero(np.isin(names, EVAL))[0]
        reps = rng.integers(1, 5, len(ev))
        src = np.repeat(ev, reps)
        m = len(src)
        p_names = names[src].copy()
        flip = rng.random(m) < 0.1  # some wrong classes
        p_names[flip] = rng.choice(EVAL, int(flip.sum()))
        p_loc = loc[src] + rng.normal(0, 1, (m, 3)) * np.array([0.25, 0.08, 0.35])
        p_dims = dims[src] * rng.uniform(0.85, 1.15, (m, 3))
        p_rot = rot[src] + rng.normal(0, 0.15, m) + np.where(rng.random(m) < 0.1, np.pi, 0)
        p_score = np.clip(rng.beta(5, 2, m), 0.01, 0.999)
        r = max(n_pred - m, 0)
        r_names = rng.choice(EVAL, r)
        rz = rng.uniform(3.0, 50.0, r)
        r_loc = np.stack([rng.uniform(-0.5, 0.5, r) * rz, rng.normal(1.6, 0.1, r), rz], 1)
        r_dims = np.array([SIZES[n] for n in r_names]).reshape(-1, 3) * rng.uniform(0.85, 1.15, (r, 3))
        r_rot = rng.uniform(-np.pi, np.pi, r)
        r_score = rng.beta(1.5, 5, r)
        dts.append(_labels(np.concatenate([p_names, r_names]), np.concatenate([p_loc, r_loc]),
                           np.concatenate([p_dims, r_dims]), np.concatenate([p_rot, r_rot]),
                           np.round(np.concatenate([p_score, r_score]), 4)))
    return gts, dts


OFFICIAL_DRIVER = r"""
import json, sys, time
import numpy as np
from vod.evaluation.evaluate import Evaluation
from vod.evaluation import evaluation_common as kitti
from vod.evaluation.kitti_official_evaluate import do_eval, get_official_eval_result
from vod import get_frame_list_from_folder
gt_dir, pred_dir = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
res = Evaluation(test_annotation_file=gt_dir).evaluate(result_path=pred_dir, current_class=[0, 1, 2])
t1 = time.perf_counter()
res2 = Evaluation(test_annotation_file=gt_dir).evaluate(result_path=pred_dir, current_class=[0, 1, 2])
t2 = time.perf_counter()
ids = get_frame_list_from_folder(pred_dir)
dt = kitti.get_label_annotations(pred_dir, ids)
gt = kitti.get_label_annotations(gt_dir, ids)
ov5 = np.array([[0.7, 0.5, 0.5], [0.5, 0.25, 0.25], [0.5, 0.25, 0.25]])
ov7 = np.array([[0.7, 0.5, 0.5], [0.7, 0.5, 0.5], [0.7, 0.5, 0.5]])
mo = np.stack([ov7, ov5], 0)
full = {}
for name, cm in (("EAA", 0), ("DCA", 3)):
    r = do_eval(gt, dt, [0, 1, 2], mo, True, custom_method=cm)
    keys = ["2d_R11", "bev_R11", "3d_R11", "aos_R11", "2d_R40", "bev_R40", "3d_R40", "aos_R40"]
    full[name] = {c: {k: float(v[j, 0, 1]) for k, v in zip(keys, r)}
                  for j, c in enumerate(["Car", "Pedestrian", "Cyclist"])}
print("JSON" + json.dumps({"cold_s": t1 - t0, "warm_s": t2 - t1, "result": res, "full": full}))
"""


IDENTICAL_DRIVER = r"""
import json
import numpy as np
from vod.evaluation.rotate_iou_cpu import rotate_iou_eval
out = []
for ang in np.linspace(-np.pi, np.pi, 25):
    b = np.array([[12.3, 20.1, 4.0, 1.8, ang]])
    out.append(float(rotate_iou_eval(b, b, -1)[0, 0]))
print("JSON" + json.dumps(out))
"""


def identical_check(python, path):
    """The official BEV IoU of a box with itself at 25 angles in [-pi, pi], and ours."""
    from t2s.eval.iou import bev_iou_camera
    env = dict(os.environ)
    if path:
        env["PYTHONPATH"] = str(path) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([python, "-c", IDENTICAL_DRIVER], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"official devkit failed:\n{proc.stderr[-3000:]}")
    off = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("JSON")][-1][4:])
    ours = [float(bev_iou_camera(b, b)[0, 0]) for b in
            (np.array([[12.3, 1.0, 20.1, 4.0, 1.5, 1.8, a]]) for a in np.linspace(-np.pi, np.pi, 25))]
    vals, counts = np.unique(np.round(off, 3), return_counts=True)
    print("identical boxes, 25 angles in [-pi, pi]: official IoU values "
          + ", ".join(f"{v:g} x{c}" for v, c in zip(vals, counts))
          + f"; ours: min {min(ours):.15f} max {max(ours):.15f}")


def run_official(python, path, gt_dir, pred_dir):
    env = dict(os.environ)
    if path:
        env["PYTHONPATH"] = str(path) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([python, "-c", OFFICIAL_DRIVER, str(gt_dir), str(pred_dir)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"official devkit failed:\n{proc.stderr[-3000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("JSON")][-1]
    return json.loads(line[4:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1296)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="write the folders here (default: a temp dir)")
    ap.add_argument("--official-python", default=None)
    ap.add_argument("--official-path", default=None)
    ap.add_argument("--devkit-offset", type=float, default=0.0)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs of ours (best is reported)")
    ap.add_argument("--identical-only", action="store_true",
                    help="only compare the official IoU of identical boxes with ours")
    args = ap.parse_args(argv)
    if args.identical_only:
        if not args.official_python:
            ap.error("--identical-only needs --official-python")
        identical_check(args.official_python, args.official_path)
        return 0

    tmp = tempfile.TemporaryDirectory() if args.keep is None else None
    root = Path(args.keep or tmp.name)
    gt_dir, pred_dir = root / "gt", root / "pred"
    gts, dts = make_dataset(args.frames, args.seed)
    for i, (g, d) in enumerate(zip(gts, dts)):
        write_labels_file(gt_dir, i, g)
        write_labels_file(pred_dir, i, d, with_score=True)
    n_gt, n_dt = sum(map(len, gts)), sum(map(len, dts))
    print(f"{args.frames} frames, {n_gt} ground-truth boxes ({n_gt / args.frames:.1f}/frame), "
          f"{n_dt} predictions ({n_dt / args.frames:.1f}/frame)")

    best_total = best_eval = np.inf
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        _, g, d, _ = load_folders(gt_dir, pred_dir)
        t1 = time.perf_counter()
        ours = evaluate_vod(g, d, regions=("EAA", "DCA"), devkit_offset=args.devkit_offset)
        t2 = time.perf_counter()
        best_total, best_eval = min(best_total, t2 - t0), min(best_eval, t2 - t1)
    print(f"ours: {best_total:.2f} s from the folders ({best_eval:.2f} s evaluation, "
          f"{best_total - best_eval:.2f} s reading), best of {args.repeat}")
    for r in ("EAA", "DCA"):
        print(f"  {r}: " + "  ".join(f"{c} 3D {ours[r][c]['3d_R11']:.4f}" for c in EVAL)
              + f"  mAP {ours[r]['mAP_3d_R11']:.4f}  mAOS {ours[r]['mAOS_R11']:.4f}")
    if args.official_python:
        off = run_official(args.official_python, args.official_path, gt_dir, pred_dir)
        print(f"official: {off['cold_s']:.2f} s first call (with numba compilation), "
              f"{off['warm_s']:.2f} s second call")
        print(f"speed-up: {off['warm_s'] / best_total:.1f}x (warm official / ours from folders), "
              f"{off['cold_s'] / best_total:.1f}x (first call)")
        names = {"entire_area": "EAA", "roi": "DCA"}
        worst = 0.0
        for key, r in names.items():
            for c in EVAL:
                for m in ("3d", "bev", "aos"):
                    a, b = ours[r][c][f"{m}_R11"], off["result"][key][f"{c}_{m}_all"]
                    worst = max(worst, abs(a - b))
        print(f"returned values (R11 3D/BEV/AOS): max |ours - official| = {worst:.2e}")
        worst = 0.0
        for r in ("EAA", "DCA"):
            for c in EVAL:
                for k, b in off["full"][r][c].items():
                    if k == "2d_R40":
                        continue  # not part of our output
                    worst = max(worst, abs(ours[r][c][k] - b))
        print(f"all values (R11 and R40, 3D/BEV/2D/AOS): max |ours - official| = {worst:.2e}")
        identical_check(args.official_python, args.official_path)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
