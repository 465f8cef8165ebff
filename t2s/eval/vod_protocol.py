"""The official View-of-Delft evaluation protocol, reimplemented vectorised (REFERENCE.md §4).

What it computes, exactly as the official devkit does (``vod/evaluation``, itself the KITTI
object evaluation in python):

* Classes Car, Pedestrian, Cyclist; IoU thresholds 3D / BEV 0.5 / 0.25 / 0.25 and 2D
  0.7 / 0.5 / 0.5 (a match needs IoU *strictly* above the threshold).  3D and BEV boxes are
  compared in the camera frame (BEV = the camera x-z plane, height along camera y).
* One difficulty level: a ground-truth box whose 2D box is <= 40 px tall is ignored, a
  detection whose 2D box is < 40 px tall is ignored; occlusion and truncation are not used.
* Every class other than the evaluated one is "other" (``ignored = -1``): such ground truth
  never matches, such a detection is never counted.  As in the KITTI code a Van counts as a
  neighbour of Car and a Person_sitting of Pedestrian (ignored when matched; absent in VoD);
  ``DontCare`` boxes suppress false positives of the 2D metric (absent in VoD).
* Regions: ``EAA`` (entire annotated area) uses everything; ``DCA`` (driving corridor)
  ignores ground truth *and* detections whose camera-frame location has x < -4 or x > 4 or
  z > 25 (an ignored detection never counts as a false positive; it may still absorb a
  ground truth it overlaps, as in the official code).
* Per class: greedy matching in ground-truth order (for the score thresholds: the
  highest-scoring free detection above the IoU threshold; for the precision curve: the free
  detection of largest IoU, an ignored detection only when no valid one is left), the 41
  score thresholds of KITTI's ``get_thresholds`` taken from the true-positive scores (so AP
  is coarse when a class has few ground-truth boxes), precision made monotone from the
  right, AP over 11 recall points (samples 0, 4, ..., 40, /11) and over 40 (samples 1..40);
  AOS adds (1 + cos(alpha_gt - alpha_dt)) / 2 per true positive of the 2D matching.
* mAP = mean over the classes of the 3D AP; mAOS = mean of the AOS.

What caps the numbers on small splits (:func:`perfect_ap`): the thresholds are taken from
the true-positive scores, at most one per valid ground-truth box, so a class with ``n < 41``
valid boxes (after the filters above) has ``n`` thresholds, and precision is 0 beyond them:
even a perfect detector scores ``ceil(n / 4) / 11`` (R11) and ``(n - 1) / 40`` (R40)
(13 boxes: 36.4 / 30.0).  Every class dict carries ``num_gt`` (its valid boxes) and
``max_3d_R11`` / ``max_3d_R40`` (the perfect detector's 3D AP), every region dict
``max_mAP_3d_R11`` / ``max_mAP_3d_R40``.

Where we differ from the released code, on purpose:

* our rotated IoU is exact float64 (:mod:`t2s.eval.iou`); the official float32 one returns
  0 or 1/3 for exactly identical boxes at most angles.
* the official package ``vod-tudelft`` 1.0.3 adds a debug +0.01 to one side's 2D boxes and
  yaw before the IoU (in its code the predictions, through swapped arguments); we do not,
  unless ``devkit_offset=0.01`` asks for it to reproduce that package's numbers.
* frames without a prediction file are the reader's business (:mod:`t2s.eval.kitti_io`).

How it is fast: all (gt, detection) pairs of all frames are enumerated at once and their
IoUs computed in a few vectorised calls; the sequential greedy matching runs as a loop over
the *k-th matchable ground truth of every frame* (a handful of steps), with the frames and
all 41 score thresholds as array axes, so no Python code runs per frame or per box.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from ..data.kitti import Labels
from .iou import iou_2d_pairs, rect_intersection_pairs

__all__ = [
    "CLASSES", "MIN_OVERLAPS", "MIN_HEIGHT", "N_SAMPLE_PTS", "REGIONS", "in_corridor",
    "kitti_thresholds", "ap_r11", "ap_r40", "FrameSet", "evaluate_vod", "class_curves",
    "perfect_ap", "UNCAPPED_GT",
]

CLASSES = ("Car", "Pedestrian", "Cyclist")
# metric -> class -> IoU threshold (the devkit's second overlap set, the one it reports)
MIN_OVERLAPS = {
    "2d": {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5},
    "bev": {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25},
    "3d": {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25},
}
NEIGHBOURS = {"car": "van", "pedestrian": "person_sitting"}  # KITTI's "neighbouring" classes
MIN_HEIGHT = 40.0
MAX_OCCLUSION = 4  # the devkit's single difficulty level: no occlusion limit in practice
N_SAMPLE_PTS = 41
UNCAPPED_GT = N_SAMPLE_PTS  # fewer valid ground-truth boxes cap AP below 100 (perfect_ap)
CORRIDOR = (-4.0, 4.0, 25.0)  # camera x in [-4, 4], z <= 25 (m)


def in_corridor(loc) -> np.ndarray:
    """Driving corridor of VoD: camera-frame locations (N, 3) -> (N,) bool (inside)."""
    loc = np.asarray(loc, dtype=np.float64).reshape(-1, 3)
    left, right, far = CORRIDOR
    return ~((loc[:, 0] < left) | (loc[:, 0] > right) | (loc[:, 2] > far))


# region name -> inside(loc_cam (N, 3)) -> (N,) bool; outside ground truth and detections are ignored
REGIONS: dict[str, Callable | None] = {"EAA": None, "DCA": in_corridor}


# ------------------------------------------------------------------ thresholds and AP
def kitti_thresholds(scores, num_gt: int, n_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """KITTI's ``get_thresholds``: score thresholds at about every 1/(n_pts-1) of recall.

    Walks the true-positive scores from the highest down and keeps a score when its recall
    (i+1)/num_gt is at least as close to the next recall target as the following one; the
    last score is always kept.  The float arithmetic follows the official loop (the target
    grows by repeated addition of 1/40) so that ties break the same way.
    """
    s = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    L = len(s)
    if L == 0:
        return s
    i = np.arange(L)
    l_rec = (i + 1) / num_gt
    r_rec = np.where(i < L - 1, (i + 2) / num_gt, l_rec)
    out, current, start, step = [], 0.0, 0, 1.0 / (n_pts - 1.0)
    while start < L:
        keep = ~((r_rec[start:] - current) < (current - l_rec[start:]))
        keep[-1] = True
        k = start + int(np.argmax(keep))
        out.append(s[k])
        current += step
        start = k + 1
    return np.array(out[:n_pts])


def _seq_sum(values) -> float:
    total = 0.0
    for v in values:  # left-to-right, as the official loop sums (bit-identical results)
        total = total + float(v)
    return total


def ap_r11(prec) -> float:
    """11-point AP (%) of a monotone precision curve sampled at 41 recall points."""
    return _seq_sum(np.asarray(prec)[0::4]) / 11 * 100


def ap_r40(prec) -> float:
    """40-point AP (%) (samples 1..40) of a 41-point precision curve."""
    return _seq_sum(np.asarray(prec)[1:]) / 40 * 100


def perfect_ap(num_gt: int) -> tuple[float, float]:
    """(R11, R40) AP (%) of a perfect detector on a class with ``num_gt`` valid boxes.

    Computed by this module's own rules: the thresholds :func:`kitti_thresholds` takes
    from ``num_gt`` true positives, precision 1 at each and 0 beyond.  Equals
    ``ceil(n / 4) / 11`` and ``(n - 1) / 40`` for ``0 < n < 41``, 100 for ``n >= 41``, 0
    for ``n = 0``.
    """
    n = int(num_gt)
    if n <= 0:
        return 0.0, 0.0
    prec = np.zeros(N_SAMPLE_PTS)
    prec[:len(kitti_thresholds(np.ones(n), n))] = 1.0
    return ap_r11(prec), ap_r40(prec)


# ------------------------------------------------------------------ data
@dataclass
class FrameSet:
    """Ground truth and detections of many frames, concatenated (NG boxes, ND boxes).

    ``*_frame`` is the frame index of each box; boxes are grouped by frame in order.
    Camera boxes are ``[x, y, z, l, h, w, ry]`` (``location`` bottom centre).
    """

    n_frames: int
    gt_frame: np.ndarray   # (NG,) int
    gt_name: np.ndarray    # (NG,) str lower case
    gt_dontcare: np.ndarray  # (NG,) bool: name == "DontCare"
    gt_bbox: np.ndarray    # (NG, 4)
    gt_alpha: np.ndarray   # (NG,)
    gt_occluded: np.ndarray  # (NG,)
    gt_box: np.ndarray     # (NG, 7) camera
    dt_frame: np.ndarray   # (ND,) int
    dt_name: np.ndarray    # (ND,) str lower case
    dt_bbox: np.ndarray    # (ND, 4)
    dt_alpha: np.ndarray   # (ND,)
    dt_score: np.ndarray   # (ND,)
    dt_box: np.ndarray     # (ND, 7) camera

    @staticmethod
    def from_labels(gt: Sequence[Labels], dt: Sequence[Labels]) -> "FrameSet":
        if len(gt) != len(dt):
            raise ValueError(f"{len(gt)} ground-truth frames but {len(dt)} prediction frames")
        G, D = Labels.concat(list(gt)), Labels.concat(list(dt))

        def cam(L):
            d = np.asarray(L.dims_hwl, dtype=np.float64).reshape(-1, 3)
            return np.concatenate([np.asarray(L.loc, dtype=np.float64).reshape(-1, 3),
                                   d[:, [2, 0, 1]], np.asarray(L.rot, np.float64).reshape(-1, 1)], 1)

        def frames(parts):
            return np.repeat(np.arange(len(parts)), [len(p) for p in parts])

        gname = np.asarray(G.name, dtype=str)
        return FrameSet(
            n_frames=len(gt), gt_frame=frames(gt), gt_name=np.char.lower(gname),
            gt_dontcare=gname == "DontCare", gt_bbox=np.asarray(G.bbox, np.float64).reshape(-1, 4),
            gt_alpha=np.asarray(G.alpha, np.float64), gt_occluded=np.asarray(G.occluded),
            gt_box=cam(G), dt_frame=frames(dt), dt_name=np.char.lower(np.asarray(D.name, dtype=str)),
            dt_bbox=np.asarray(D.bbox, np.float64).reshape(-1, 4),
            dt_alpha=np.asarray(D.alpha, np.float64), dt_score=np.asarray(D.score, np.float64),
            dt_box=cam(D))


@dataclass
class _Pairs:
    """Every (gt, detection) pair of the same frame with a non-zero IoU in some metric."""

    gi: np.ndarray  # (P,) gt index
    dj: np.ndarray  # (P,) detection index
    iou: dict       # metric -> (P,) IoU


def _frame_pairs(fs: FrameSet, devkit_offset: float = 0.0, chunk: int = 2_000_000) -> _Pairs:
    """All same-frame pairs and their 2D / BEV / 3D IoUs (vectorised over all frames)."""
    nd_f = np.bincount(fs.dt_frame, minlength=fs.n_frames)
    d_start = np.concatenate([[0], np.cumsum(nd_f)[:-1]])  # (F,)
    per_gt = nd_f[fs.gt_frame]  # (NG,) pairs of each gt
    total = int(per_gt.sum())
    gi = np.repeat(np.arange(len(fs.gt_frame)), per_gt)  # (P,)
    first = np.concatenate([[0], np.cumsum(per_gt)[:-1]])
    dj = d_start[fs.gt_frame[gi]] + (np.arange(total) - first[gi])
    keep_gi, keep_dj, parts = [], [], {"2d": [], "bev": [], "3d": []}
    for s in range(0, max(total, 1), chunk):
        g, d = gi[s:s + chunk], dj[s:s + chunk]
        if len(g) == 0:
            break
        gb, db = fs.gt_box[g], fs.dt_box[d]
        d_rot = db[:, 6] + devkit_offset
        # BEV rectangles in the camera x-z plane: length along (cos ry, -sin ry)
        ra = np.stack([gb[:, 0], gb[:, 2], gb[:, 3], gb[:, 5], -gb[:, 6]], 1)
        rb = np.stack([db[:, 0], db[:, 2], db[:, 3], db[:, 5], -d_rot], 1)
        inter = rect_intersection_pairs(ra, rb)  # (p,)
        area_a, area_b = gb[:, 3] * gb[:, 5], db[:, 3] * db[:, 5]
        bev = _ratio(inter, area_a + area_b - inter)
        low = np.minimum(gb[:, 1], db[:, 1])
        high = np.maximum(gb[:, 1] - gb[:, 4], db[:, 1] - db[:, 4])
        inter3 = inter * np.clip(low - high, 0.0, None)
        iou3 = _ratio(inter3, area_a * gb[:, 4] + area_b * db[:, 4] - inter3)
        iou2 = iou_2d_pairs(fs.gt_bbox[g], fs.dt_bbox[d] + devkit_offset)
        nz = (iou2 > 0) | (bev > 0)
        keep_gi.append(g[nz]); keep_dj.append(d[nz])
        parts["2d"].append(iou2[nz]); parts["bev"].append(bev[nz]); parts["3d"].append(iou3[nz])
    cat = (lambda x: np.concatenate(x) if x else np.zeros(0))
    return _Pairs(gi=cat(keep_gi).astype(np.int64), dj=cat(keep_dj).astype(np.int64),
                  iou={k: cat(v) for k, v in parts.items()})


def _ratio(num, den):
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def _ignore_flags(fs: FrameSet, cls: str, inside: Callable | None, min_height: float = MIN_HEIGHT):
    """Official ``clean_data`` for one class and region -> (ig_gt (NG,), ig_dt (ND,), n_valid_gt)."""
    c = cls.lower()
    gt_h = fs.gt_bbox[:, 3] - fs.gt_bbox[:, 1]
    valid = np.where(fs.gt_name == c, 1, np.where(fs.gt_name == NEIGHBOURS.get(c, "\0"), 0, -1))
    ignore = (fs.gt_occluded > MAX_OCCLUSION) | (gt_h <= min_height)
    if inside is not None:
        ignore |= ~inside(fs.gt_box[:, :3])
    ig_gt = np.where((valid == 1) & ~ignore, 0, np.where((valid == 0) | (ignore & (valid == 1)), 1, -1))
    dt_h = np.abs(fs.dt_bbox[:, 3] - fs.dt_bbox[:, 1])
    outside = ~inside(fs.dt_box[:, :3]) if inside is not None else np.zeros(len(dt_h), bool)
    ig_dt = np.where(dt_h < min_height, 1, np.where(outside, 1, np.where(fs.dt_name == c, 0, -1)))
    return ig_gt.astype(np.int8), ig_dt.astype(np.int8), int((ig_gt == 0).sum())


def _dontcare_hits(fs: FrameSet, min_overlap: float) -> np.ndarray:
    """(ND,) bool: the detection covers a DontCare box of its frame by > min_overlap of its area."""
    hit = np.zeros(len(fs.dt_frame), dtype=bool)
    dc = np.nonzero(fs.gt_dontcare)[0]
    if len(dc) == 0 or len(fs.dt_frame) == 0:
        return hit
    for k in dc:  # DontCare boxes are rare (none in VoD)
        d = np.nonzero(fs.dt_frame == fs.gt_frame[k])[0]
        a, b = fs.dt_bbox[d], fs.gt_bbox[k]
        iw = np.minimum(a[:, 2], b[2]) - np.maximum(a[:, 0], b[0])
        ih = np.minimum(a[:, 3], b[3]) - np.maximum(a[:, 1], b[1])
        area = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
        ov = np.where((iw > 0) & (ih > 0), iw * ih / np.where(area != 0, area, 1.0), 0.0)
        hit[d] |= ov > min_overlap
    return hit


# ------------------------------------------------------------------ greedy matching
@dataclass
class _Blocks:
    """Candidate pairs of one (class, metric, region) laid out per frame.

    Frames F' (with at least one candidate pair) are sorted by their number of matchable
    ground-truth boxes, descending, so the frames still active at step g are a prefix.
    """

    ov: np.ndarray      # (F', Gm, Dm) IoU of candidate pairs, -1 elsewhere
    cand: np.ndarray    # (F', Gm, Dm) bool
    g_ig: np.ndarray    # (F', Gm) ignored flag of the matchable gt (0/1)
    g_alpha: np.ndarray  # (F', Gm)
    d_ig: np.ndarray    # (F', Dm) ignored flag of the candidate detection (0/1), 2 = padding
    d_score: np.ndarray  # (F', Dm) (-inf on padding)
    d_alpha: np.ndarray  # (F', Dm)
    d_index: np.ndarray  # (F', Dm) global detection index (-1 on padding)
    active: np.ndarray  # (Gm,) number of frames that have a g-th matchable gt


def _blocks(fs, pairs, iou, min_overlap, ig_gt, ig_dt) -> _Blocks | None:
    m = (iou > min_overlap) & (ig_gt[pairs.gi] != -1) & (ig_dt[pairs.dj] != -1)
    gi, dj, ov = pairs.gi[m], pairs.dj[m], iou[m]
    if len(gi) == 0:
        return None
    # local (per frame) ranks of matchable gts and candidate detections, in index order
    ug = np.unique(gi)
    ud = np.unique(dj)
    fg, fd = fs.gt_frame[ug], fs.dt_frame[ud]
    frames, f_new = np.unique(np.concatenate([fg, fd]), return_inverse=True)
    fg_new, fd_new = f_new[:len(ug)], f_new[len(ug):]
    ng = np.bincount(fg_new, minlength=len(frames))
    nd = np.bincount(fd_new, minlength=len(frames))
    order = np.argsort(-ng, kind="stable")  # frames by number of matchable gts, descending
    rank_of = np.empty(len(frames), np.int64)
    rank_of[order] = np.arange(len(frames))
    g_start = np.concatenate([[0], np.cumsum(ng)[:-1]])
    d_start = np.concatenate([[0], np.cumsum(nd)[:-1]])
    g_loc = np.arange(len(ug)) - g_start[fg_new]  # ug sorted by index => grouped by frame
    d_loc = np.arange(len(ud)) - d_start[fd_new]
    Fp, Gm, Dm = len(frames), int(ng.max()), int(nd.max())
    ov_b = np.full((Fp, Gm, Dm), -1.0)
    cand = np.zeros((Fp, Gm, Dm), dtype=bool)
    pg = np.searchsorted(ug, gi)
    pd = np.searchsorted(ud, dj)
    fr = rank_of[f_new[:len(ug)][pg]]
    ov_b[fr, g_loc[pg], d_loc[pd]] = ov
    cand[fr, g_loc[pg], d_loc[pd]] = True
    g_ig = np.zeros((Fp, Gm), np.int8)
    g_alpha = np.zeros((Fp, Gm))
    g_ig[rank_of[fg_new], g_loc] = ig_gt[ug]
    g_alpha[rank_of[fg_new], g_loc] = fs.gt_alpha[ug]
    d_ig = np.full((Fp, Dm), 2, np.int8)
    d_score = np.full((Fp, Dm), -np.inf)
    d_alpha = np.zeros((Fp, Dm))
    d_index = np.full((Fp, Dm), -1, np.int64)
    rd = rank_of[fd_new]
    d_ig[rd, d_loc] = ig_dt[ud]
    d_score[rd, d_loc] = fs.dt_score[ud]
    d_alpha[rd, d_loc] = fs.dt_alpha[ud]
    d_index[rd, d_loc] = ud
    active = (np.sort(ng)[::-1][None, :] > np.arange(Gm)[:, None]).sum(1)  # (Gm,)
    return _Blocks(ov_b, cand, g_ig, g_alpha, d_ig, d_score, d_alpha, d_index, active)


def _tp_scores(b: _Blocks) -> np.ndarray:
    """First pass (compute_fp=False): each gt in order takes the highest-scoring free
    candidate; the scores of the true positives set the thresholds."""
    Fp, Gm, Dm = b.cand.shape
    assigned = np.zeros((Fp, Dm), dtype=bool)
    out = []
    for g in range(Gm):
        n = b.active[g]
        avail = b.cand[:n, g] & ~assigned[:n]  # (n, Dm)
        key = np.where(avail, b.d_score[:n], -np.inf)
        j = np.argmax(key, axis=1)  # first of the highest scores
        found = avail.any(1)
        rows = np.arange(n)
        tp = found & (b.g_ig[:n, g] == 0) & (b.d_ig[rows, j] == 0)
        out.append(b.d_score[rows[tp], j[tp]])
        assigned[rows[found], j[found]] = True
    return np.concatenate(out) if out else np.zeros(0)


def _curve_stats(b: _Blocks | None, thresholds, compute_aos: bool):
    """Second pass (compute_fp=True) at every threshold at once.

    Returns tp (T,), fn_matchable (T,), sim (T,), and assigned (T, F', Dm) for the FP count.
    At each step every frame's g-th matchable gt takes, among the free candidates above the
    threshold, the valid detection of largest IoU, else the first ignored one.
    """
    T = len(thresholds)
    if b is None:
        return np.zeros(T), np.zeros(T), np.zeros(T), None
    Fp, Gm, Dm = b.cand.shape
    above = b.d_score[None] >= thresholds[:, None, None]  # (T, F', Dm)
    assigned = np.zeros((T, Fp, Dm), dtype=bool)
    tp, fn, sim = np.zeros(T), np.zeros(T), np.zeros(T)
    valid0 = b.d_ig == 0  # (F', Dm)
    valid1 = b.d_ig == 1
    for g in range(Gm):
        n = b.active[g]
        avail = b.cand[None, :n, g] & above[:, :n] & ~assigned[:, :n]  # (T, n, Dm)
        v0 = avail & valid0[None, :n]
        has0 = v0.any(2)
        j0 = np.argmax(np.where(v0, b.ov[None, :n, g], -np.inf), axis=2)  # (T, n)
        v1 = avail & valid1[None, :n]
        has1 = v1.any(2)
        j1 = np.argmax(v1, axis=2)
        j = np.where(has0, j0, j1)
        found = has0 | has1
        gig = b.g_ig[None, :n, g]  # (1, n)
        fn += (~found & (gig == 0)).sum(1)
        is_tp = has0 & (gig == 0)  # found a valid (ig 0) detection for a valid gt
        tp += is_tp.sum(1)
        if compute_aos:
            da = np.take_along_axis(np.broadcast_to(b.d_alpha[None, :n], (T, n, Dm)),
                                    j[..., None], axis=2)[..., 0]
            sim += np.where(is_tp, (1.0 + np.cos(b.g_alpha[None, :n, g] - da)) / 2.0, 0.0).sum(1)
        t_i, f_i = np.nonzero(found)
        assigned[t_i, f_i, j[t_i, f_i]] = True
    return tp, fn, sim, assigned


def class_curves(fs: FrameSet, pairs: _Pairs, cls: str, metric: str, min_overlap: float,
                 inside: Callable | None, compute_aos: bool = False, dc_hit=None,
                 min_height: float = MIN_HEIGHT) -> dict:
    """Precision (41,) (monotone) and, for the 2D metric, AOS (41,) of one class."""
    ig_gt, ig_dt, n_valid = _ignore_flags(fs, cls, inside, min_height)
    b = _blocks(fs, pairs, pairs.iou[metric], min_overlap, ig_gt, ig_dt)
    scores = _tp_scores(b) if b is not None else np.zeros(0)
    thr = kitti_thresholds(scores, n_valid)
    T = len(thr)
    prec = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS)
    rec = np.zeros(N_SAMPLE_PTS)
    if T == 0:
        return {"precision": prec, "recall": rec, "aos": aos, "thresholds": thr, "n_gt": n_valid}
    tp, fn_m, sim, assigned = _curve_stats(b, thr, compute_aos)
    # false negatives of valid gts that have no candidate at all
    matchable = np.zeros(len(ig_gt), dtype=bool)
    if b is not None:
        m = (pairs.iou[metric] > min_overlap) & (ig_gt[pairs.gi] != -1) & (ig_dt[pairs.dj] != -1)
        matchable[pairs.gi[m]] = True
    fn = fn_m + int(((ig_gt == 0) & ~matchable).sum())
    # false positives: valid detections above the threshold that were not assigned
    valid_scores = np.sort(fs.dt_score[ig_dt == 0])
    n_above = len(valid_scores) - np.searchsorted(valid_scores, thr, side="left")  # (T,)
    fp = n_above.astype(np.float64)
    if assigned is not None:
        fp -= (assigned & (b.d_ig == 0)[None]).sum((1, 2))
    if dc_hit is not None and dc_hit.any():
        cand_det = np.zeros(len(ig_dt), dtype=bool)
        if b is not None:
            cand_det[b.d_index[b.d_index >= 0]] = True
        free = dc_hit & (ig_dt == 0) & ~cand_det
        fs_scores = np.sort(fs.dt_score[free])
        fp -= len(fs_scores) - np.searchsorted(fs_scores, thr, side="left")
        if b is not None:
            dch = np.zeros(b.d_index.shape, dtype=bool)
            ok = b.d_index >= 0
            dch[ok] = dc_hit[b.d_index[ok]]
            above = b.d_score[None] >= thr[:, None, None]
            fp -= (dch[None] & (b.d_ig == 0)[None] & above & ~assigned).sum((1, 2))
    prec[:T] = tp / (tp + fp)
    rec[:T] = tp / (tp + fn)
    if compute_aos:
        aos[:T] = sim / (tp + fp)
    # monotone from the right over all 41 samples (zeros beyond the last threshold)
    prec = np.maximum.accumulate(prec[::-1])[::-1].copy()
    rec = np.maximum.accumulate(rec[::-1])[::-1].copy()
    aos = np.maximum.accumulate(aos[::-1])[::-1].copy()
    return {"precision": prec, "recall": rec, "aos": aos, "thresholds": thr, "n_gt": n_valid}


def evaluate_vod(gt: Sequence[Labels] | FrameSet, dt: Sequence[Labels] | None = None,
                 classes: Sequence[str] = CLASSES,
                 regions: Mapping[str, Callable | None] | Sequence[str] = ("EAA", "DCA"),
                 min_overlaps: Mapping = MIN_OVERLAPS, devkit_offset: float = 0.0,
                 return_curves: bool = False, min_height: float = MIN_HEIGHT) -> dict:
    """The VoD protocol on per-frame ground truth and detections (percentages).

    ``gt`` and ``dt`` are equally long lists of :class:`~t2s.data.kitti.Labels` (camera-frame
    labels; detections with their ``score``), or ``gt`` a prebuilt :class:`FrameSet`.
    ``regions`` names entries of :data:`REGIONS` or maps names to ``inside(loc_cam) -> bool``
    functions (ground truth and detections outside are ignored, like DCA).  Returns
    ``{region: {cls: {"3d_R11", "3d_R40", "bev_R11", "bev_R40", "2d_R11", "aos_R11",
    "aos_R40", "num_gt", "max_3d_R11", "max_3d_R40"}, "mAP_3d_R11", "mAP_3d_R40",
    "mAOS_R11", "mAOS_R40", "max_mAP_3d_R11", "max_mAP_3d_R40"}}``: ``num_gt`` is the
    class's valid ground truth in the region (after the height, class and region filters),
    ``max_*`` what a perfect detector scores there (:func:`perfect_ap`); with
    ``return_curves`` each class also gets ``"curves"`` (the 41-point precision curves).
    ``min_height`` is the 2D-height rule in pixels of the label files' images (40 for VoD's
    full-resolution 1936 x 1216 images); a root whose images and calibration were shrunk by a
    factor ``s`` (our synthetic benchmark's ``--image-scale``) keeps the same objects with
    ``40 * s`` (:func:`t2s.data.vod.VoDRoot.pixel_scale`).
    """
    fs = gt if isinstance(gt, FrameSet) else FrameSet.from_labels(gt, dt)
    if not isinstance(regions, Mapping):
        unknown = [r for r in regions if r not in REGIONS]
        if unknown:
            raise ValueError(f"unknown region(s) {unknown}; known: {sorted(REGIONS)}")
        regions = {r: REGIONS[r] for r in regions}
    for c in classes:
        for metric in ("2d", "bev", "3d"):
            if c not in min_overlaps[metric]:
                raise ValueError(f"no {metric} IoU threshold for class {c!r}")
    pairs = _frame_pairs(fs, devkit_offset=devkit_offset)
    dc = {c: _dontcare_hits(fs, min_overlaps["2d"][c]) for c in classes} if fs.gt_dontcare.any() else {}
    out = {}
    for rname, inside in regions.items():
        res = {}
        for c in classes:
            r = {}
            curves = {}
            for metric in ("3d", "bev", "2d"):
                cv = class_curves(fs, pairs, c, metric, min_overlaps[metric][c], inside,
                                  compute_aos=(metric == "2d"),
                                  dc_hit=dc.get(c) if metric == "2d" else None,
                                  min_height=min_height)
                curves[metric] = cv
                if metric == "2d":
                    r["2d_R11"] = ap_r11(cv["precision"])
                    r["aos_R11"] = ap_r11(cv["aos"])
                    r["aos_R40"] = ap_r40(cv["aos"])
                else:
                    r[f"{metric}_R11"] = ap_r11(cv["precision"])
                    r[f"{metric}_R40"] = ap_r40(cv["precision"])
            r = {k: r[k] for k in ("3d_R11", "3d_R40", "bev_R11", "bev_R40", "2d_R11",
                                   "aos_R11", "aos_R40")}
            r["num_gt"] = int(curves["3d"]["n_gt"])
            r["max_3d_R11"], r["max_3d_R40"] = perfect_ap(r["num_gt"])
            if return_curves:
                r["curves"] = curves
            res[c] = r
        n = len(classes)
        res["mAP_3d_R11"] = sum(res[c]["3d_R11"] for c in classes) / n
        res["mAP_3d_R40"] = sum(res[c]["3d_R40"] for c in classes) / n
        res["mAOS_R11"] = sum(res[c]["aos_R11"] for c in classes) / n
        res["mAOS_R40"] = sum(res[c]["aos_R40"] for c in classes) / n
        res["max_mAP_3d_R11"] = sum(res[c]["max_3d_R11"] for c in classes) / n
        res["max_mAP_3d_R40"] = sum(res[c]["max_3d_R40"] for c in classes) / n
        out[rname] = res
    return out
