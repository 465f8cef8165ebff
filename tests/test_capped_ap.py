"""AP is capped on small splits: a class with n < 41 valid ground-truth boxes gives even a
perfect detector only ceil(n/4)/11 (R11) and (n-1)/40 (R40), and the outputs say so.

Worked example: n valid boxes, ground truth copied as predictions, AP equals the formula;
``evaluate-kitti`` and ``evaluate`` write ``num_gt`` / ``max_3d_R11`` / ``max_3d_R40`` in
every region / class dict and a warning line containing "capped" for each class below 41.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from engine_root import synth_root
from t2s.cli import main
from t2s.data.kitti import Labels
from t2s.eval.vod_protocol import CLASSES, evaluate_vod

CLASS_KEYS = ("num_gt", "max_3d_R11", "max_3d_R40")


def _formula(n):
    if n >= 41:
        return 100.0, 100.0
    return (100.0 * math.ceil(n / 4) / 11, 100.0 * max(n - 1, 0) / 40) if n else (0.0, 0.0)


def _labels(specs, score=None):
    """One frame of camera labels from (class, x, z, bbox height px) tuples."""
    k = len(specs)
    return Labels(name=np.array([s[0] for s in specs], dtype=object), truncated=np.zeros(k),
                  occluded=np.zeros(k, np.int64), alpha=np.zeros(k),
                  bbox=np.array([[100.0, 100.0, 180.0, 100.0 + s[3]] for s in specs]).reshape(-1, 4),
                  dims_hwl=np.tile([[1.5, 1.8, 4.0]], (k, 1)),
                  loc=np.array([[s[1], 1.6, s[2]] for s in specs]).reshape(-1, 3),
                  rot=np.zeros(k), score=np.full(k, 1.0) if score is None else np.asarray(score))


def _split(n_car, n_ped, far=0, small=0):
    """One box a frame: n_car cars and n_ped pedestrians in the driving corridor, ``far``
    cars outside it (z = 40 m) and ``small`` cars 30 px tall (under the 40 px rule)."""
    specs = [("Car", 0.0, 10.0, 60)] * n_car + [("Pedestrian", 2.0, 12.0, 60)] * n_ped \
        + [("Car", 0.0, 40.0, 60)] * far + [("Car", -2.0, 14.0, 30)] * small
    return [_labels([s]) for s in specs]


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 13, 21, 38, 40, 41, 42, 60])
def test_ground_truth_as_predictions_scores_the_formula(n):
    gt = _split(n, 0)
    res = evaluate_vod(gt, gt)
    r11, r40 = _formula(n)
    car = res["EAA"]["Car"]
    assert car["num_gt"] == n
    assert car["3d_R11"] == pytest.approx(r11) and car["3d_R40"] == pytest.approx(r40)
    assert car["max_3d_R11"] == pytest.approx(r11) and car["max_3d_R40"] == pytest.approx(r40)
    # distinct scores: the same (precision 1 at every threshold)
    scores = iter(np.linspace(0.9, 0.2, n))
    scored = [dataclasses.replace(g, score=np.array([next(scores) for _ in g.name])) for g in gt]
    assert evaluate_vod(gt, scored)["EAA"]["Car"]["3d_R40"] == pytest.approx(r40)
    for c in ("Pedestrian", "Cyclist"):
        assert res["EAA"][c]["num_gt"] == 0 and res["EAA"][c]["max_3d_R11"] == 0.0
    assert res["EAA"]["max_mAP_3d_R11"] == pytest.approx(r11 / 3)
    assert res["EAA"]["max_mAP_3d_R40"] == pytest.approx(r40 / 3)


def test_num_gt_counts_what_the_protocol_keeps():
    gt = _split(12, 5, far=4, small=3)            # far: out of the DCA; small: <= 40 px
    res = evaluate_vod(gt, gt)
    assert res["EAA"]["Car"]["num_gt"] == 16 and res["DCA"]["Car"]["num_gt"] == 12
    assert res["EAA"]["Pedestrian"]["num_gt"] == res["DCA"]["Pedestrian"]["num_gt"] == 5
    for region in ("EAA", "DCA"):
        for c in CLASSES:
            r = res[region][c]
            assert (r["max_3d_R11"], r["max_3d_R40"]) == pytest.approx(_formula(r["num_gt"]))
            assert r["3d_R11"] == pytest.approx(r["max_3d_R11"])     # a perfect detector
    # a lower height rule keeps the small cars
    assert evaluate_vod(gt, gt, min_height=20.0)["EAA"]["Car"]["num_gt"] == 19


def test_perfect_ap_matches_the_closed_form():
    from t2s.eval.vod_protocol import perfect_ap
    for n in range(0, 120):
        assert perfect_ap(n) == pytest.approx(_formula(n)), n


# -- the commands ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return synth_root(tmp_path_factory.mktemp("capped"), frames=16, seed=0)


def _assert_class_fields(region_dict):
    for c in CLASSES:
        r = region_dict[c]
        assert all(k in r for k in CLASS_KEYS), r
        assert isinstance(r["num_gt"], int)
        assert (r["max_3d_R11"], r["max_3d_R40"]) == pytest.approx(_formula(r["num_gt"]))


def test_evaluate_kitti_on_ground_truth_reports_the_caps_and_warns(root, tmp_path, capsys):
    labels = root / "lidar" / "training" / "label_2"
    train = root / "lidar" / "ImageSets" / "train.txt"
    out = tmp_path / "res.json"
    assert main(["evaluate-kitti", str(labels), str(labels), "--frames", str(train),
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())
    for region in ("EAA", "DCA"):
        _assert_class_fields(res[region])
        for c in CLASSES:
            r = res[region][c]
            assert r["3d_R11"] == pytest.approx(r["max_3d_R11"])   # GT as predictions: the cap
            assert r["3d_R40"] == pytest.approx(r["max_3d_R40"])
            line = [ln for ln in text.splitlines() if f"{region} {c}:" in ln]
            assert len(line) == (r["num_gt"] < 41), (region, c, line)
            if line:
                assert line[0].startswith("warning:") and "capped" in line[0]
                assert f"{r['num_gt']} valid ground-truth box" in line[0]
    assert res["warnings"] and all("capped" in w for w in res["warnings"])
    assert any(0 < res["EAA"][c]["num_gt"] < 41 for c in CLASSES)     # a cap below 100 seen


def test_evaluate_report_holds_the_caps_and_the_warning(root, tmp_path, capsys):
    from t2s.config import load_config
    from t2s.engine.checkpoint import save_checkpoint
    from t2s.models.tsformer import build_model
    cfg = load_config("tiny", [f"data.root={root}", "model.text_encoder=small"])
    run = tmp_path / "run"
    save_checkpoint(run / "checkpoint", model=build_model(cfg.model), config=cfg.to_dict())
    out = tmp_path / "ev"
    ids = (root / "lidar" / "ImageSets" / "train.txt").read_text().split()[:4]
    (tmp_path / "four.txt").write_text("\n".join(ids) + "\n")
    assert main(["evaluate", str(run / "checkpoint"), "--split", "train", "--max-frames", "4",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    rep = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    # the same ground truth as evaluate-kitti on the split's label files
    labels = root / "lidar" / "training" / "label_2"
    assert main(["evaluate-kitti", str(labels), str(labels), "--frames", str(tmp_path / "four.txt"),
                 "--json", str(tmp_path / "k.json")]) == 0
    capsys.readouterr()
    kitti = json.loads((tmp_path / "k.json").read_text())
    for region in ("EAA", "DCA"):
        _assert_class_fields(rep[region])
        for c in CLASSES:
            assert rep[region][c]["num_gt"] == kitti[region][c]["num_gt"]
    assert any(rep["EAA"][c]["num_gt"] > 0 for c in CLASSES)
    assert rep["warnings"] and all("capped" not in n for n in rep["notes"])
    for w in rep["warnings"]:
        assert "capped" in w
        assert f"**Warning:** {w}" in md
        assert f"warning: {w}" in printed
    capped = [(reg, c) for reg in ("EAA", "DCA") for c in CLASSES if rep[reg][c]["num_gt"] < 41]
    assert capped and all(any(f"{reg} {c}:" in w for w in rep["warnings"]) for reg, c in capped)
