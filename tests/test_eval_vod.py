"""The VoD protocol (t2s.eval.vod_protocol): hand-computed worked examples and a loop reference."""
import numpy as np
import pytest

from t2s.data.kitti import Labels
from t2s.eval.iou import bev_iou_camera, camera_boxes_from_labels, iou_2d, iou_3d_camera
from t2s.eval.vod_protocol import ap_r11, ap_r40, evaluate_vod, in_corridor, kitti_thresholds


def lab(*objs):
    """Labels from (name, x, z, px[, score[, alpha[, height_px]]]) tuples.

    A box of l=4, w=2, h=1.5 at camera (x, 1.6, z), rot 0; its 2D box starts at pixel px.
    """
    names, loc, bbox, score, alpha = [], [], [], [], []
    for o in objs:
        name, x, z, px = o[:4]
        s = o[4] if len(o) > 4 else 1.0
        a = o[5] if len(o) > 5 else 0.0
        hp = o[6] if len(o) > 6 else 100.0
        names.append(name); loc.append([x, 1.6, z]); bbox.append([px, 100, px + 60, 100 + hp])
        score.append(s); alpha.append(a)
    n = len(objs)
    return Labels(name=np.array(names, dtype=object), truncated=np.zeros(n),
                  occluded=np.zeros(n, np.int64), alpha=np.array(alpha, float),
                  bbox=np.array(bbox, float).reshape(-1, 4),
                  dims_hwl=np.tile([1.5, 2.0, 4.0], (n, 1)), loc=np.array(loc, float).reshape(-1, 3),
                  rot=np.zeros(n), score=np.array(score, float))


def car(x, z, px, *rest):
    return ("Car", x, z, px, *rest)


def test_perfect_predictions_give_100_everywhere():
    # 42 boxes of each class (the 41-point sampling needs >= 40 for 100: see the next test);
    # the boxes are exactly identical, where the official float32 IoU fails
    gts, dts = [], []
    for f in range(14):
        objs = [(c, 0.2 * f - 1.0, 5 + 2.2 * i, 200 * i, 1.0, 0.3 * i)  # all in the corridor
                for i, c in enumerate(["Car", "Pedestrian", "Cyclist"] * 3)]
        gts.append(lab(*objs))
        dts.append(lab(*[o[:4] + (1.0 - 0.01 * f - 0.001 * i,) + o[5:] for i, o in enumerate(objs)]))
    res = evaluate_vod(gts, dts)
    for region in ("EAA", "DCA"):
        for c in ("Car", "Pedestrian", "Cyclist"):
            for k, v in res[region][c].items():
                assert v == (42 if k == "num_gt" else pytest.approx(100.0)), (region, c, k)
        assert res[region]["mAP_3d_R11"] == pytest.approx(100.0)
        assert res[region]["mAOS_R40"] == pytest.approx(100.0)


def test_few_ground_truth_boxes_make_ap_coarse():
    # 2 cars; detections: TP 0.9, FP 0.8, TP 0.7.  Thresholds = the TP scores [0.9, 0.7]
    # (both kept: with 2 gt every TP is a sample); precision at them 1 and 2/3, then zeros.
    # R11 samples index 0 only -> 1/11; R40 samples index 1 -> (2/3)/40.  A textbook AP
    # would be 83 %.
    gt = [lab(car(0, 10, 0), car(5, 20, 300))]
    dt = [lab(car(0, 10, 0, 0.9), car(-6, 15, 600, 0.8), car(5, 20, 300, 0.7))]
    r = evaluate_vod(gt, dt, regions=("EAA",))["EAA"]["Car"]
    assert r["3d_R11"] == pytest.approx(100 / 11)
    assert r["3d_R40"] == pytest.approx(100 * (2 / 3) / 40)
    assert r["bev_R11"] == pytest.approx(100 / 11)
    assert r["2d_R11"] == pytest.approx(100 / 11)


def test_threshold_sampling_with_many_ground_truth_boxes():
    # 80 cars, the first 40 found exactly with decreasing scores, no false positive:
    # get_thresholds keeps the TP of rank 0, 1, 3, 5, ..., 39 (21 samples, recall 0 .. 0.5)
    # with precision 1 -> R11 = 6 samples of 11 (0, 4, ..., 20), R40 = 20 of 40 = 50 %.
    gts, dts, s = [], [], 1.0
    for f in range(8):
        objs = [car(-40 + 8 * i, 20 + f, 70 * i) for i in range(10)]
        gts.append(lab(*objs))
        found = [o + (s - 0.01 * (f * 5 + i),) for i, o in enumerate(objs[:5])]
        dts.append(lab(*found))
    thr = kitti_thresholds(np.linspace(1.0, 0.61, 40), 80)
    assert len(thr) == 21
    r = evaluate_vod(gts, dts, regions=("EAA",))["EAA"]["Car"]
    assert r["3d_R11"] == pytest.approx(100 * 6 / 11)
    assert r["3d_R40"] == pytest.approx(50.0)


def test_duplicate_detection_is_a_false_positive():
    gt = [lab(car(0, 10, 0), car(5, 20, 300))]
    dup = [lab(car(0, 10, 0, 0.9), car(0, 10, 0, 0.8), car(5, 20, 300, 0.7))]
    single = [lab(car(0, 10, 0, 0.9), car(5, 20, 300, 0.7))]
    r_dup = evaluate_vod(gt, dup, regions=("EAA",))["EAA"]["Car"]
    r_one = evaluate_vod(gt, single, regions=("EAA",))["EAA"]["Car"]
    for k in ("3d_R40", "bev_R40"):
        assert r_dup[k] == pytest.approx(100 * (2 / 3) / 40)  # precision 2/3 at recall 1
        assert r_one[k] == pytest.approx(100 * 1 / 40)


def test_zero_score_boxes_below_all_others_change_nothing():
    rng = np.random.default_rng(0)
    gt, dt = _random_set(rng, 25)
    base = evaluate_vod(gt, dt)
    far = []
    for d in dt:  # 5 zero-score boxes per frame, away from every ground truth (z = 80 m)
        extra = lab(*[(c, x, 80.0, 900, 0.0) for c, x in zip(["Car", "Pedestrian", "Cyclist", "Car", "Car"],
                                                             [-2, 0, 2, 4, -4])])
        far.append(Labels.concat([d, extra]))
    assert evaluate_vod(gt, far) == base


def test_dca_ignores_what_lies_outside_the_corridor_on_both_sides():
    # gt1 inside matched by 0.9; gt2 outside (x = 6) matched by 0.8; gt3 far (z = 30) missed;
    # a false positive outside (x = -6) scored 0.95.
    gt = [lab(car(0, 10, 0), car(6, 10, 300), car(1, 30, 600))]
    dt = [lab(car(0, 10, 0, 0.9), car(6, 10, 300, 0.8), car(-6, 12, 900, 0.95))]
    res = evaluate_vod(gt, dt)
    # EAA: 3 gt, thresholds [0.9, 0.8]; precision 1/2 then 2/3 -> monotone 2/3, 2/3
    assert res["EAA"]["Car"]["3d_R11"] == pytest.approx(100 * (2 / 3) / 11)
    assert res["EAA"]["Car"]["3d_R40"] == pytest.approx(100 * (2 / 3) / 40)
    # DCA: only gt1 counts; gt2 and its detection are ignored, the outside FP is ignored
    assert res["DCA"]["Car"]["3d_R11"] == pytest.approx(100 / 11)
    assert res["DCA"]["Car"]["3d_R40"] == 0.0
    np.testing.assert_array_equal(in_corridor([[0, 0, 10], [4, 0, 25], [4.01, 0, 1], [0, 0, 25.1]]),
                                  [True, True, False, False])


def test_height_rule_and_other_classes():
    # a 40 px gt is ignored (<= 40), a 39 px detection is ignored (< 40), 40 px is valid
    gt = [lab(car(0, 10, 0, 1.0, 0.0, 40.0), car(5, 20, 300))]
    dt = [lab(car(0, 10, 0, 0.95, 0.0, 40.0), car(5, 20, 300, 0.9), car(-5, 30, 600, 0.99, 0.0, 39.0))]
    r = evaluate_vod(gt, dt, regions=("EAA",))["EAA"]["Car"]
    assert r["3d_R11"] == pytest.approx(100 / 11) and r["3d_R40"] == 0.0  # one gt, precision 1
    # a Pedestrian detection on a rider is a false positive for Pedestrian
    gt = [lab(("Pedestrian", 0, 10, 0), ("rider", 4, 12, 300))]
    dt = [lab(("Pedestrian", 0, 10, 0, 0.9), ("Pedestrian", 4, 12, 300, 0.95))]
    r = evaluate_vod(gt, dt, regions=("EAA",))["EAA"]["Pedestrian"]
    assert r["3d_R11"] == pytest.approx(100 * 0.5 / 11)
    # ... and a Car detection on a Pedestrian neither helps nor hurts the Pedestrian AP
    dt = [lab(("Pedestrian", 0, 10, 0, 0.9), ("Car", 4, 12, 300, 0.95))]
    r = evaluate_vod(gt, dt, regions=("EAA",))["EAA"]["Pedestrian"]
    assert r["3d_R11"] == pytest.approx(100 / 11)


def test_aos_hand_value():
    gt = [lab(car(0, 10, 0, 1.0, 0.0))]
    dt = [lab(car(0, 10, 0, 0.9, np.pi / 2))]  # alpha off by 90 deg: similarity 1/2
    r = evaluate_vod(gt, dt, regions=("EAA",))["EAA"]
    assert r["Car"]["2d_R11"] == pytest.approx(100 / 11)
    assert r["Car"]["aos_R11"] == pytest.approx(50 / 11)
    assert r["mAOS_R11"] == pytest.approx(50 / 11 / 3)


def test_ap_sums_and_threshold_function():
    prec = np.zeros(41)
    prec[:21] = 1.0
    assert ap_r11(prec) == pytest.approx(100 * 6 / 11)
    assert ap_r40(prec) == pytest.approx(50.0)
    assert list(kitti_thresholds([0.3, 0.9, 0.5], 3)) == [0.9, 0.5, 0.3]
    assert len(kitti_thresholds(np.linspace(1, 0, 500), 500)) == 41
    assert len(kitti_thresholds([], 5)) == 0


def test_bad_input():
    with pytest.raises(ValueError, match="frames"):
        evaluate_vod([Labels()], [])
    with pytest.raises(ValueError, match="unknown region"):
        evaluate_vod([Labels()], [Labels()], regions=("XYZ",))


# ---------------------------------------------------------------- loop reference
def _random_set(rng, n_frames):
    classes = ["Car", "Pedestrian", "Cyclist", "rider", "Car", "Pedestrian"]
    gts, dts = [], []
    for _ in range(n_frames):
        k = int(rng.integers(0, 6))
        names = rng.choice(classes, k)
        loc = np.c_[rng.uniform(-8, 8, k), rng.normal(1.6, 0.1, k), rng.uniform(5, 35, k)]
        dims = np.c_[rng.uniform(1, 2, k), rng.uniform(0.5, 2, k), rng.uniform(0.5, 4.5, k)]
        rot = rng.uniform(-np.pi, np.pi, k)
        px = rng.uniform(0, 1800, k)
        hp = rng.choice([30.0, 40.0, 41.0, 80.0, 150.0], k)
        bbox = np.c_[px, np.full(k, 300.0), px + rng.uniform(20, 100, k), 300 + hp]
        gts.append(Labels(name=names.astype(object), truncated=np.zeros(k), occluded=np.zeros(k, np.int64),
                          alpha=rng.uniform(-np.pi, np.pi, k), bbox=bbox, dims_hwl=dims, loc=loc, rot=rot,
                          score=np.ones(k)))
        src = rng.integers(0, max(k, 1), int(rng.integers(0, 9))) if k else np.zeros(0, int)
        m = len(src)
        d_names = np.where(rng.random(m) < 0.8, names[src] if k else "Car",
                           rng.choice(["Car", "Pedestrian", "Cyclist"], m)).astype(object)
        d_names = np.array([n if n != "rider" else "Pedestrian" for n in d_names], dtype=object)
        jit = rng.normal(0, 1, (m, 3)) * [0.3, 0.05, 0.4]
        d_bbox = bbox[src] + rng.normal(0, 6, (m, 4)) if k else np.zeros((0, 4))
        dts.append(Labels(name=d_names, truncated=np.zeros(m), occluded=np.zeros(m, np.int64),
                          alpha=rng.uniform(-np.pi, np.pi, m), bbox=d_bbox,
                          dims_hwl=dims[src] * rng.uniform(0.8, 1.2, (m, 3)) if k else np.zeros((0, 3)),
                          loc=loc[src] + jit if k else np.zeros((0, 3)),
                          rot=rot[src] + rng.normal(0, 0.2, m) if k else np.zeros(0),
                          score=np.round(rng.uniform(0, 1, m), 2)))  # rounded: ties happen
    return gts, dts


def _ref_class(gts, dts, cls, metric, thr_iou, roi):
    """The protocol written as the plain per-frame loops it describes (slow, for checking)."""
    c = cls.lower()

    def flags(g, d):
        gin = in_corridor(g.loc) if roi else np.ones(len(g), bool)
        din = in_corridor(d.loc) if roi else np.ones(len(d), bool)
        ig = []
        for i in range(len(g)):
            vc = 1 if g.name[i].lower() == c else -1
            ignore = (g.bbox[i, 3] - g.bbox[i, 1] <= 40) or not gin[i]
            ig.append(0 if vc == 1 and not ignore else (1 if vc == 1 else -1))
        idt = []
        for j in range(len(d)):
            h = abs(d.bbox[j, 3] - d.bbox[j, 1])
            idt.append(1 if h < 40 else (1 if not din[j] else (0 if d.name[j].lower() == c else -1)))
        return ig, idt

    def overlaps(g, d):
        if metric == "2d":
            return iou_2d(d.bbox, g.bbox)
        f = bev_iou_camera if metric == "bev" else iou_3d_camera
        return f(camera_boxes_from_labels(d), camera_boxes_from_labels(g))

    def stats(g, d, ov, ig, idt, t, fp_mode):
        assigned = [False] * len(d)
        tp = fn = 0
        sim, scores = 0.0, []
        for i in range(len(g)):
            if ig[i] == -1:
                continue
            best, best_j, best_ov, took_ignored = None, -1, 0.0, False
            for j in range(len(d)):
                if idt[j] == -1 or assigned[j] or (fp_mode and d.score[j] < t):
                    continue
                o = ov[j, i]
                if o <= thr_iou:
                    continue
                if not fp_mode:
                    if best is None or d.score[j] > best:
                        best, best_j = d.score[j], j
                elif idt[j] == 0 and (o > best_ov or took_ignored):
                    best, best_j, best_ov, took_ignored = 1, j, o, False
                elif idt[j] == 1 and best is None:
                    best, best_j, took_ignored = 1, j, True
            if best is None:
                fn += ig[i] == 0
            elif ig[i] == 1 or idt[best_j] == 1:
                assigned[best_j] = True
            else:
                tp += 1
                scores.append(d.score[best_j])
                sim += (1 + np.cos(g.alpha[i] - d.alpha[best_j])) / 2
                assigned[best_j] = True
        fp = sum(1 for j in range(len(d)) if idt[j] == 0 and not assigned[j] and d.score[j] >= t)
        return tp, fp, fn, sim, scores

    n_gt, all_scores, cache = 0, [], []
    for g, d in zip(gts, dts):
        ig, idt = flags(g, d)
        n_gt += sum(1 for x in ig if x == 0)
        ov = overlaps(g, d)
        cache.append((g, d, ov, ig, idt))
        all_scores += stats(g, d, ov, ig, idt, 0.0, False)[4]
    thr = kitti_thresholds(np.array(all_scores), n_gt)
    prec, aos = np.zeros(41), np.zeros(41)
    for k, t in enumerate(thr):
        tp = fp = sim = 0
        for g, d, ov, ig, idt in cache:
            a, b, _, s, _ = stats(g, d, ov, ig, idt, t, True)
            tp, fp, sim = tp + a, fp + b, sim + s
        prec[k], aos[k] = tp / (tp + fp), sim / (tp + fp)
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    aos = np.maximum.accumulate(aos[::-1])[::-1]
    return prec, aos


@pytest.mark.parametrize("seed", [1, 2])
def test_vectorised_protocol_equals_the_loop_reference(seed):
    rng = np.random.default_rng(seed)
    gts, dts = _random_set(rng, 40)
    res = evaluate_vod(gts, dts)
    checked = 0
    for region, roi in (("EAA", False), ("DCA", True)):
        for cls in ("Car", "Pedestrian", "Cyclist"):
            for metric, thr in (("3d", 0.25 if cls != "Car" else 0.5),
                                ("bev", 0.25 if cls != "Car" else 0.5),
                                ("2d", 0.5 if cls != "Car" else 0.7)):
                prec, aos = _ref_class(gts, dts, cls, metric, thr, roi)
                r = res[region][cls]
                if metric == "2d":
                    assert r["2d_R11"] == pytest.approx(ap_r11(prec), abs=1e-9)
                    assert r["aos_R11"] == pytest.approx(ap_r11(aos), abs=1e-9)
                    assert r["aos_R40"] == pytest.approx(ap_r40(aos), abs=1e-9)
                else:
                    assert r[f"{metric}_R11"] == pytest.approx(ap_r11(prec), abs=1e-9)
                    assert r[f"{metric}_R40"] == pytest.approx(ap_r40(prec), abs=1e-9)
                checked += ap_r40(prec) > 0
    assert checked >= 10  # the random set exercises most cells with a non-zero AP


def test_devkit_offset_turns_and_shifts_the_predictions_only_for_the_iou():
    from t2s.eval.vod_protocol import FrameSet, _frame_pairs
    g = lab(car(0, 10, 0))
    d = lab(car(0, 10, 0, 0.9))
    fs = FrameSet.from_labels([g], [d])
    assert _frame_pairs(fs).iou["3d"][0] == pytest.approx(1.0)
    p = _frame_pairs(fs, devkit_offset=0.01)
    turned = camera_boxes_from_labels(d)
    turned[:, 6] += 0.01
    assert p.iou["3d"][0] == pytest.approx(iou_3d_camera(camera_boxes_from_labels(g), turned)[0, 0])
    assert p.iou["2d"][0] == pytest.approx(iou_2d(g.bbox, d.bbox + 0.01)[0, 0])
    assert p.iou["3d"][0] < 1.0
