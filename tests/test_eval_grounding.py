"""Grounding accuracy, the Mono3DVG compatibility mode, breakdowns and the Mono3DRefer reader."""
import json

import numpy as np
import pytest

from t2s.data.calib import Calib, format_calib
from t2s.data.kitti import Labels
from t2s.data.mono3drefer import Mono3DRefer, parse_label_field
from t2s.errors import DataError
from t2s.eval.breakdown import breakdown, cue_key
from t2s.eval.grounding import compat_iou_mono3dvg, grounding_accuracy, top1_ious
from t2s.eval.iou import camera_boxes_from_labels
from t2s.eval.vod_protocol import evaluate_vod

GT_CAM = np.array([[0.0, 1.6, 10.0, 4.0, 1.5, 2.0, 0.0]])  # [x y z l h w ry], bottom centre


def test_compat_mode_ignores_yaw_and_mixes_up_the_axes():
    turned = GT_CAM.copy()
    turned[0, 6] = np.pi / 2  # 4 x 2 footprint turned by 90 deg about its centre
    shifted = GT_CAM.copy()
    shifted[0, 0] += 1.0  # 1 m along camera x: along the length
    # oriented: turned -> BEV 2x2 = 4 of union 12 -> 1/3; shifted -> 3/4 of the length -> 9/15
    ours = top1_ious([turned, shifted], [GT_CAM, GT_CAM], frame="camera")
    np.testing.assert_allclose(ours, [1 / 3, 0.6], atol=1e-12)
    # compat: yaw ignored -> 1; x extent is h = 1.5 -> overlap 0.5: 0.5*2*4 / (24 - 4) = 0.2
    compat = top1_ious([turned, shifted], [GT_CAM, GT_CAM], frame="camera", mode="mono3dvg_compat")
    np.testing.assert_allclose(compat, [1.0, 0.2], atol=1e-6)
    np.testing.assert_allclose(compat_iou_mono3dvg(shifted, GT_CAM), [0.2], atol=1e-6)
    a = grounding_accuracy([turned, shifted], [GT_CAM, GT_CAM], frame="camera")
    b = grounding_accuracy([turned, shifted], [GT_CAM, GT_CAM], frame="camera", mode="mono3dvg_compat")
    assert (a["Acc@0.25"], a["Acc@0.5"]) == (100.0, 50.0)
    assert (b["Acc@0.25"], b["Acc@0.5"]) == (50.0, 50.0)
    assert a["mean_iou"] == pytest.approx(100 * (1 / 3 + 0.6) / 2)
    assert b["mode"] == "mono3dvg_compat"
    with pytest.raises(ValueError, match="camera-frame"):
        top1_ious([turned], [GT_CAM], mode="mono3dvg_compat")
    with pytest.raises(ValueError, match="unknown mode"):
        top1_ious([turned], [GT_CAM], mode="axis")


def test_accuracy_splits_and_hand_cases():
    box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0.0]])
    half = box.copy()
    half[0, 0] += 2.0  # half the length off: IoU 1/3
    two_targets = np.concatenate([box + [[0, 5, 0, 0, 0, 0, 0]], box])
    preds = [box, half, box, np.zeros((0, 7))]
    targets = [box, box, two_targets, box]
    ious = top1_ious(preds, targets)
    np.testing.assert_allclose(ious, [1.0, 1 / 3, 1.0, 0.0], atol=1e-12)  # best target; none -> 0
    scene = [["Car", "Pedestrian"], ["Car", "Car"], ["Car", "Car"], None]
    tcls = [["Car"], ["Car"], ["Car", "Car"], ["Car"]]
    r = grounding_accuracy(preds, targets, scene_classes=scene, target_classes=tcls)
    assert r["n"] == 4 and r["Acc@0.25"] == 75.0 and r["Acc@0.5"] == 50.0
    assert r["Unique"] == {"Acc@0.25": 100.0, "Acc@0.5": 100.0, "mean_iou": 100.0, "n": 1}
    assert r["Multiple"]["n"] == 2 and r["Multiple"]["Acc@0.5"] == 50.0  # the unknown scene: Overall only
    assert r["Multiple"]["Acc@0.25"] == 100.0  # 1/3 > 0.25
    r2 = grounding_accuracy(preds, targets, unique=[1, 0, 0, 0])
    assert r2["Unique"]["n"] == 1 and r2["Multiple"]["n"] == 3
    # strictly above the threshold: an IoU of exactly 0.5 does not count
    exact = box.copy()
    exact[0, 3] = 8.0  # twice as long, same centre: IoU 1/2
    assert grounding_accuracy([exact], [box])["Acc@0.5"] == 0.0


def _cam_labels(objs):
    n = len(objs)
    return Labels(name=np.array([o[0] for o in objs], dtype=object), truncated=np.zeros(n),
                  occluded=np.zeros(n, np.int64), alpha=np.zeros(n),
                  bbox=np.array([[100.0 * i, 100, 100.0 * i + 60, 200] for i in range(n)]).reshape(-1, 4),
                  dims_hwl=np.tile([1.5, 2.0, 4.0], (n, 1)),
                  loc=np.array([[o[1], 1.6, o[2]] for o in objs], float).reshape(-1, 3),
                  rot=np.zeros(n), score=np.array([o[3] for o in objs], float))


def test_breakdown_groups_match_the_protocol_on_subsets():
    gts = [_cam_labels([("Car", 0, 8, 1)]), _cam_labels([("Pedestrian", 2, 15, 1)]),
           _cam_labels([("Car", -1, 25, 1)]), _cam_labels([("Cyclist", 1, 12, 1)])]
    dts = [_cam_labels([("Car", 0, 8, 0.9)]), _cam_labels([("Pedestrian", 2.1, 15, 0.8)]),
           _cam_labels([("Car", 5, 25, 0.7)]), _cam_labels([])]
    top1 = [camera_boxes_from_labels(d)[:1] for d in dts]
    targets = [camera_boxes_from_labels(g) for g in gts]
    cues = [("camera",), ("lidar", "radar"), ("camera",), ("radar", "camera", "lidar")]
    bd = breakdown(gts, dts, top1, targets, cues=cues, frame="camera")
    assert sorted(bd["cues"]) == ["C", "C+L+R", "L+R"]
    c = bd["cues"]["C"]
    assert c["frames"] == 2 and c["Acc@0.5"] == 50.0  # frame 0 right, frame 2 off by 5 m
    sub = evaluate_vod([gts[0], gts[2]], [dts[0], dts[2]], regions=("EAA",))["EAA"]
    assert c["EAA_mAP_3d_R11"] == pytest.approx(sub["mAP_3d_R11"])
    assert bd["cues"]["C+L+R"]["Acc@0.25"] == 0.0  # no prediction
    # pooled by sensor: frames 0, 2, 3 need the camera, frame 1 does not; 1 and 3 need radar
    assert bd["sensor"]["needs C"]["prompts"] == 3 and bd["sensor"]["no C"]["prompts"] == 1
    assert bd["sensor"]["needs C"]["Acc@0.5"] == pytest.approx(100 / 3)
    assert bd["sensor"]["needs R"]["prompts"] == 2 and bd["sensor"]["no R"]["prompts"] == 2
    assert "no L" in bd["sensor"] and bd["sensor"]["needs L"]["Acc@0.5"] == 50.0
    sub = evaluate_vod([gts[1], gts[3]], [dts[1], dts[3]], regions=("EAA",))["EAA"]
    assert bd["sensor"]["needs R"]["EAA_mAP_3d_R11"] == pytest.approx(sub["mAP_3d_R11"])
    assert bd["class"]["Pedestrian"]["prompts"] == 1 and bd["class"]["Pedestrian"]["Acc@0.5"] == 100.0
    assert bd["class"]["Car"]["prompts"] == 2
    assert bd["distance"]["0-10m"]["prompts"] == 1 and bd["distance"]["20-30m"]["prompts"] == 1
    assert bd["distance"]["10-20m"]["prompts"] == 2
    assert cue_key(["lidar", "camera"]) == "C+L" and cue_key(None) is None
    with pytest.raises(ValueError, match="unknown cue"):
        cue_key(["sonar"])


# ---------------------------------------------------------------- Mono3DRefer
def _record(im, iid, name, x, desc):
    fields = [name.capitalize(), 0.0, 0, -1.57, 100.0, 150.0, 200.0, 250.0, 1.5, 1.7, 4.0,
              x, 1.6, 12.0, 0.1]
    return {"im_name": im, "instanceID": iid, "ann_id": iid * 10, "objectName": name,
            "description": desc, "label_2": str(fields)}


def _root(tmp_path, with_unique_list=False):
    tmp_path.mkdir(exist_ok=True)
    recs = [_record("000001", 1, "car", 1.0, "the car on the left"),
            _record("000001", 2, "pedestrian", -3.0, "the walking man"),
            _record("000002", 3, "car", 2.0, "the white car")]
    (tmp_path / "Mono3DRefer.json").write_text(json.dumps(recs))
    (tmp_path / "Mono3DRefer_train_image.txt").write_text("000001\n")
    (tmp_path / "Mono3DRefer_test_image.txt").write_text("000002\n")
    (tmp_path / "calib").mkdir()
    (tmp_path / "label_2").mkdir()
    calib = Calib(P2=np.array([[700.0, 0, 600, 45], [0, 700, 180, 0], [0, 0, 1, 0]]),
                  R0_rect=np.eye(3), Tr_velo_to_cam=np.eye(4))
    for im, lines in (("000001", ["Car", "Pedestrian", "Car", "DontCare"]), ("000002", ["Car"])):
        (tmp_path / "calib" / f"{im}.txt").write_text(format_calib(calib))
        (tmp_path / "label_2" / f"{im}.txt").write_text(
            "".join(f"{n} 0 0 0 1 1 50 90 1.5 1.7 4 0 1.6 10 0\n" for n in lines))
    if with_unique_list:
        (tmp_path / "test_instanceID_split.json").write_text(json.dumps({"Unique": [1], "Multiple": [2, 3]}))
    return tmp_path


def test_mono3drefer_reader(tmp_path):
    ds = Mono3DRefer(_root(tmp_path))
    assert len(ds) == 3 and sorted(ds.splits) == ["test", "train"]
    train = ds.samples("train")
    assert [s.instance_id for s in train] == [1, 2]
    s = train[0]
    assert s.im_name == "000001" and s.object_name == "car" and s.description == "the car on the left"
    assert s.ann_id == 10 and s.label.name[0] == "Car"
    np.testing.assert_allclose(s.box_camera, [1.0, 1.6, 12.0, 4.0, 1.5, 1.7, 0.1])  # l h w order
    assert ds.calib("1").P2[0, 3] == 45.0
    # Unique from the scene labels: two cars and one pedestrian (DontCare not counted)
    assert [ds.unique_flag(x) for x in ds.samples()] == [0, 1, 1]
    assert ds.velodyne("000001") is None
    ds2 = Mono3DRefer(_root(tmp_path / "b", with_unique_list=True))
    assert [ds2.unique_flag(x) for x in ds2.samples()] == [1, 0, 0]  # the release's list wins
    # grounding on Mono3DRefer: the target box itself is the top-1 answer
    smp = ds.samples()
    r = grounding_accuracy([x.box_camera[None] for x in smp], [x.box_camera[None] for x in smp],
                           unique=[ds.unique_flag(x) for x in smp], frame="camera")
    assert r["Acc@0.5"] == 100.0 and r["Unique"]["n"] == 2 and r["Multiple"]["n"] == 1
    with pytest.raises(DataError, match="split file"):
        ds.samples("val")


def test_mono3drefer_bad_records(tmp_path):
    (tmp_path / "Mono3DRefer.json").write_text(json.dumps([{"im_name": "000001"}]))
    with pytest.raises(DataError, match=r"record 0: missing key"):
        Mono3DRefer(tmp_path)
    rec = _record("000001", 1, "car", 1.0, "x")
    rec["label_2"] = "['Car', 0.0, 0]"
    (tmp_path / "Mono3DRefer.json").write_text(json.dumps([rec]))
    with pytest.raises(DataError, match="15 or 16 KITTI fields, found 3"):
        Mono3DRefer(tmp_path)
    with pytest.raises(DataError, match="not a Python list"):
        parse_label_field("Car 0 0")
    with pytest.raises(DataError, match="annotation file is missing"):
        Mono3DRefer(tmp_path / "nope")
