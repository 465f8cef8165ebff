"""KITTI prediction I/O (t2s.eval.kitti_io) and the evaluate-kitti command."""
import json
import warnings

import numpy as np
import pytest

from t2s.cli import main
from t2s.data.calib import Calib
from t2s.data.kitti import Labels, read_labels
from t2s.errors import DataError, DataWarning
from t2s.eval.kitti_io import (load_folders, predictions_to_labels, read_predictions,
                               write_labels_file, write_predictions)
from t2s.eval.vod_protocol import evaluate_vod
from t2s.geometry import camera_labels_to_lidar_boxes

# camera = axis permutation of the LiDAR frame (x_cam = -y, y_cam = -z, z_cam = x)
TR = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
P2 = np.array([[1000.0, 0, 960, 0], [0, 1000.0, 600, 0], [0, 0, 1, 0]])
CALIB = Calib(P2=P2, R0_rect=np.eye(3), Tr_velo_to_cam=TR)
SIZE = (1920, 1200)


def test_writer_projects_real_2d_boxes_and_alpha(tmp_path):
    # a 4 x 2 x 1.5 car 10 m straight ahead, facing the camera's right (yaw -pi/2 -> rot 0)
    boxes = np.array([[10.0, 0, 0, 4, 2, 1.5, -np.pi / 2], [-5.0, 0, 0, 4, 2, 1.5, 0.0]])
    path = write_predictions(tmp_path, 7, boxes, [0.9, 0.5], ["Car", "Pedestrian"], CALIB, SIZE)
    assert path.name == "00007.txt"
    lines = path.read_text().splitlines()
    assert [len(ln.split()) for ln in lines] == [16, 16]
    lab = read_predictions(path)
    # hand values: nearest face at z = 9, far face at z = 11; x in [-2, 2], y in [-0.75, 0.75]
    np.testing.assert_allclose(lab.bbox[0], [960 - 2000 / 9, 600 - 750 / 9, 960 + 2000 / 9,
                                             600 + 750 / 9], atol=1e-3)
    np.testing.assert_allclose(lab.loc[0], [0, 0.75, 10], atol=1e-6)  # bottom centre
    np.testing.assert_allclose(lab.dims_hwl[0], [1.5, 2, 4], atol=1e-6)
    assert lab.rot[0] == pytest.approx(0.0, abs=1e-6)
    assert lab.alpha[0] == pytest.approx(0.0, abs=1e-6)  # rot - atan2(x, z) with x = 0
    np.testing.assert_array_equal(lab.bbox[1], [0, 0, 0, 0])  # behind the camera: no 2D box
    assert list(lab.name) == ["Car", "Pedestrian"] and list(lab.score) == [0.9, 0.5]
    empty = write_predictions(tmp_path, "8", np.zeros((0, 7)), [], [], CALIB, SIZE)
    assert empty.read_text() == ""
    idx = predictions_to_labels(boxes[:1], [0.3], np.array([2]), CALIB, SIZE)
    assert list(idx.name) == ["Cyclist"]
    with pytest.raises(ValueError, match="labels"):
        predictions_to_labels(boxes, [0.3, 0.2], ["Car"], CALIB, SIZE)


def test_writer_reproduces_the_real_label_files(vod_example, tmp_path):
    from t2s.data.vod import VoDRoot
    root = VoDRoot(vod_example, radar="R1")
    for fid in ("00549", "01047"):
        f = root.frame(fid)
        gt = read_labels(vod_example / "lidar" / "training" / "label_2" / f"{fid}.txt")
        boxes = camera_labels_to_lidar_boxes(gt.loc, gt.dims_hwl, gt.rot, f.calib_lidar.sensor_to_cam)
        write_predictions(tmp_path / "pred", fid, boxes, np.linspace(0.9, 0.1, len(gt)), list(gt.name),
                          f.calib_lidar, f.image_size)
        back = read_predictions(tmp_path / "pred" / f"{fid}.txt")
        np.testing.assert_allclose(back.bbox, gt.bbox, atol=0.05)  # the files' own 2D boxes
        np.testing.assert_allclose(back.loc, gt.loc, atol=1e-5)
        np.testing.assert_allclose(np.cos(back.rot - gt.rot), 1.0, atol=1e-9)
        write_labels_file(tmp_path / "gt", fid, gt)
    ids, gts, preds, missing = load_folders(tmp_path / "gt", tmp_path / "pred")
    assert ids == ["00549", "01047"] and missing == []
    res = evaluate_vod(gts, preds)
    for c in ("Car", "Pedestrian", "Cyclist"):
        n = sum(int(((g.name == c) & (g.bbox[:, 3] - g.bbox[:, 1] > 40)).sum()) for g in gts)
        if n:  # few boxes: the 41-point sampling gives n/41-ish, but precision is 1 throughout
            assert res["EAA"][c]["3d_R40"] == pytest.approx(100 * (min(n, 41) - 1) / 40)


def _folders(tmp_path, n_pred_frames):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    for i in range(3):
        lab = Labels(name=np.array(["Car"], dtype=object), truncated=np.zeros(1),
                     occluded=np.zeros(1, np.int64), alpha=np.zeros(1),
                     bbox=np.array([[100.0 * i, 100, 100.0 * i + 80, 200]]),
                     dims_hwl=np.array([[1.5, 2, 4.0]]), loc=np.array([[0, 1.6, 10.0 + 5 * i]]),
                     rot=np.zeros(1), score=np.array([0.9 - 0.1 * i]))
        write_labels_file(gt, i, lab)
        if i < n_pred_frames:
            write_labels_file(pred, i, lab, with_score=True)
    return gt, pred


def test_missing_prediction_file_counts_as_missed_and_warns(tmp_path):
    gt, pred = _folders(tmp_path, 2)
    with pytest.warns(DataWarning, match=r"1 of 3 frame\(s\) have no prediction file \(00002\)"):
        ids, gts, preds, missing = load_folders(gt, pred)
    assert ids == ["00000", "00001", "00002"] and missing == ["00002"] and len(preds[2]) == 0
    counted = evaluate_vod(gts, preds, regions=("EAA",))["EAA"]["Car"]
    with pytest.warns(DataWarning, match="skipped"):
        ids_s, gts_s, preds_s, _ = load_folders(gt, pred, missing="skip")
    assert ids_s == ["00000", "00001"]
    skipped = evaluate_vod(gts_s, preds_s, regions=("EAA",))["EAA"]["Car"]
    # 3 gt with 2 found -> thresholds at both, precision 1: R40 = 1/40; skip: same precision
    # but 2 of 2 found; both give precision 1 at each threshold, recall differs
    assert counted["3d_R40"] == pytest.approx(100 / 40)
    assert skipped["3d_R40"] == pytest.approx(100 / 40)
    from t2s.eval.vod_protocol import FrameSet, _frame_pairs, class_curves, MIN_OVERLAPS
    fs = FrameSet.from_labels(gts, preds)
    rec = class_curves(fs, _frame_pairs(fs), "Car", "3d", MIN_OVERLAPS["3d"]["Car"], None)["recall"]
    assert rec[0] == pytest.approx(2 / 3)  # the missing frame's car is a false negative
    fs = FrameSet.from_labels(gts_s, preds_s)
    rec = class_curves(fs, _frame_pairs(fs), "Car", "3d", MIN_OVERLAPS["3d"]["Car"], None)["recall"]
    assert rec[0] == pytest.approx(1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_folders(gt, pred, frames=["0", "1"])  # only frames that have predictions: no warning


def test_bad_prediction_folders(tmp_path):
    gt, pred = _folders(tmp_path, 3)
    (pred / "00009.txt").write_text("")
    with pytest.raises(DataError, match="without ground truth"):
        load_folders(gt, pred)
    (pred / "00009.txt").unlink()
    line = (pred / "00001.txt").read_text().split()
    (pred / "00001.txt").write_text(" ".join(line[:15]) + "\n")
    with pytest.raises(DataError, match=r"00001.txt:1: prediction line has 15 fields"):
        load_folders(gt, pred)
    (pred / "00001.txt").write_text(" ".join(line[:5] + ["oops"] + line[6:]) + "\n")
    with pytest.raises(DataError, match=r"00001.txt:1: field 'y1' is not a number"):
        load_folders(gt, pred)
    with pytest.raises(ValueError, match="missing must be"):
        load_folders(gt, pred, missing="ignore")
    with pytest.raises(DataError, match="folder is missing"):
        load_folders(gt, tmp_path / "nope")


def test_evaluate_kitti_command_prints_table_and_writes_json(tmp_path, capsys):
    gt, pred = _folders(tmp_path, 2)
    out = tmp_path / "res.json"
    assert main(["evaluate-kitti", str(gt), str(pred), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "warning:" in text and "00002" in text
    for word in ("EAA R11", "DCA R11", "Car 3D", "Pedestrian 3D", "Cyclist 3D", "mAP", "mAOS", "Car BEV"):
        assert word in text
    res = json.loads(out.read_text())
    assert list(res) == ["EAA", "DCA", "height_rule", "warnings"]
    for region in (res["EAA"], res["DCA"]):
        assert list(region) == ["Car", "Pedestrian", "Cyclist", "mAP_3d_R11", "mAP_3d_R40",
                                "mAOS_R11", "mAOS_R40", "max_mAP_3d_R11", "max_mAP_3d_R40"]
        for c in ("Car", "Pedestrian", "Cyclist"):
            assert list(region[c]) == ["3d_R11", "3d_R40", "bev_R11", "bev_R40", "2d_R11",
                                       "aos_R11", "aos_R40", "num_gt", "max_3d_R11", "max_3d_R40"]
            assert isinstance(region[c].pop("num_gt"), int)
            assert all(isinstance(v, float) and 0 <= v <= 100 for v in region[c].values())
    assert res["EAA"]["Car"]["3d_R40"] == pytest.approx(100 / 40)
    assert res["EAA"]["mAP_3d_R40"] == pytest.approx(100 / 40 / 3)
    assert main(["evaluate-kitti", str(gt), str(tmp_path / "nope")]) == 2
    assert "error:" in capsys.readouterr().err
    assert main(["evaluate-kitti", str(gt), str(pred), "--missing", "skip"]) == 0
