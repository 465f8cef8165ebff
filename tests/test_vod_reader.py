"""The VoD reader on the two real example frames and on small roots written into tmp_path.

Run with ``-s`` to see the counts the real-data checks print.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

import vod_tmp
from t2s import geometry as g
from t2s.data.kitti import read_labels
from t2s.data.vod import VoDRoot, best_radar, frame_id_str
from t2s.errors import DataError

EVAL = ("Car", "Pedestrian", "Cyclist")


@pytest.fixture(scope="module")
def real_frames(vod_example):
    vr = VoDRoot(vod_example, radar="R1")
    return vr, [vr.frame(i) for i in vr.splits["all"]]


# ------------------------------------------------------------------ real data
def test_real_root_index_and_fields(vod_example, real_frames):
    vr, frames = real_frames
    assert vr.splits == {"all": ["00549", "01047"]}
    assert not vr.has_prompts and best_radar(vod_example) == "R1"
    f = vr.frame(549)  # ints are zero-padded
    assert f.frame_id == "00549" and f.split == "all"
    assert f.image_size == (1936, 1216) and f._image is None  # header only, not decoded yet
    assert f.image.shape == (1216, 1936, 3) and f.image.dtype == np.uint8
    assert f.lidar.shape[1] == 4 and f.lidar.dtype == np.float32 and len(f.lidar) > 100_000
    assert 1.0 <= f.lidar[:, 3].min() and f.lidar[:, 3].max() <= 255.0  # reflectance 1..255
    assert f.radar.shape[1] == 7 and f.radar_lidar.shape == f.radar.shape
    np.testing.assert_array_equal(f.radar[:, 3:], f.radar_lidar[:, 3:])
    assert set(f.pose) == {"odomToCamera", "mapToCamera", "UTMToCamera"}
    assert f.pose["odomToCamera"].shape == (4, 4)
    assert f.prompt is None and f.cues is None and f.all_labels is None and f.objects is None
    lab = read_labels(vod_example / "lidar/training/label_2/00549.txt")
    assert len(f.boxes) == len(lab) == len(f.classes) == len(f.moving) == 15
    np.testing.assert_array_equal(f.moving, lab.truncated == 1)
    assert f.moving[list(f.classes).index("Pedestrian")]  # pedestrians walk in 00549
    with pytest.raises(DataError, match="radar_5frames"):
        VoDRoot(vod_example, radar="R5")


def test_real_boxes_hold_lidar_points(real_frames):
    """Every Car/Pedestrian/Cyclist box holds LiDAR points, or is hidden behind a nearer box.

    In 01047 a Pedestrian at 51 m and a Cyclist + rider at 47 m have no LiDAR point in or
    near their boxes; each lies behind a nearer labelled object at the same bearing.
    """
    _, frames = real_frames
    for f in frames:
        counts = g.count_points_in_boxes(f.lidar, f.boxes)
        rng = np.linalg.norm(f.boxes[:, :2], axis=1)
        az = np.arctan2(f.boxes[:, 1], f.boxes[:, 0])
        half = np.arctan2(np.hypot(f.boxes[:, 3], f.boxes[:, 4]) / 2, rng)  # angular half-size
        print(f"\n{f.frame_id}: LiDAR points per box")
        for k in range(len(f.boxes)):
            print(f"  {f.classes[k]:<14} range {rng[k]:5.1f} m  points {counts[k]}")
            if f.classes[k] not in EVAL:
                continue
            if counts[k] == 0:
                occluders = (rng < rng[k] - 2.0) & (np.abs(az - az[k]) < half + half[k])
                assert occluders.any(), f"{f.frame_id}: empty {f.classes[k]} box {k} not occluded"
                assert rng[k] > 40.0
            else:
                assert counts[k] >= 5
        assert (counts[np.isin(f.classes, EVAL)] > 0).mean() > 0.8


def test_real_lidar_projects_into_image(real_frames):
    _, frames = real_frames
    for f in frames:
        W, H = f.image_size
        uv, depth = g.project_to_image(g.transform_points(f.lidar[:, :3], f.calib_lidar.sensor_to_cam),
                                       f.calib_lidar.P2)
        inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        front = (f.lidar[:, 0] > 0).sum()
        print(f"\n{f.frame_id}: {inside.sum()} of {len(f.lidar)} LiDAR points project into the "
              f"image ({front} in front of the LiDAR)")
        assert inside.sum() > 20_000
        # the projected points spread over the image (not a degenerate line)
        assert np.ptp(uv[inside, 0]) > 0.9 * W and np.ptp(uv[inside, 1]) > 0.3 * H


def test_real_2d_boxes_match_label_files(vod_example, real_frames):
    """Recomputed 2D boxes (clipped to the image) equal the label files' within 1 px.

    Boxes truncated at the image edge are clipped to [0, W-1] x [0, H-1], as VoD's are.
    """
    _, frames = real_frames
    errs, n_edge = [], 0
    for f in frames:
        b2d, valid = g.boxes_to_2d(f.boxes, f.calib_lidar.sensor_to_cam, f.calib_lidar.P2, f.image_size)
        assert valid.all()
        errs.append(np.abs(b2d - f.labels.bbox).ravel())
        W, H = f.image_size
        n_edge += int(((f.labels.bbox[:, [0, 1]] <= 0) | (f.labels.bbox[:, 2] >= W - 1)[:, None]
                       | (f.labels.bbox[:, 3] >= H - 1)[:, None]).any(1).sum())
    errs = np.concatenate(errs)
    print(f"\n2D box error vs label files: max {errs.max():.4f} px, median {np.median(errs):.4f} px "
          f"over {len(errs) // 4} boxes ({n_edge} truncated at the image edge)")
    assert errs.max() < 1.0
    assert n_edge >= 2


def _json_boxes_radar_frame(path):
    """Boxes of the example's radar-folder JSON labels as (N, 7) in the radar frame.

    Their centres and yaw are stored with y and z negated (x, -y, -z; yaw -> -yaw): with that
    the centres agree with the label_2 boxes to under 1 cm.  Roll and pitch (a few degrees)
    are ignored.
    """
    out = []
    for o in json.loads(path.read_text()):
        c, s, q = (o["geometry"][k] for k in ("center", "size", "quaternion"))
        yaw = np.arctan2(2 * (q["w"] * q["z"] + q["x"] * q["y"]), 1 - 2 * (q["y"] ** 2 + q["z"] ** 2))
        out.append([c["x"], -c["y"], -c["z"], s["length"], s["width"], s["height"], -yaw])
    return np.array(out)


def test_real_radar_lands_on_lidar_structure(vod_example, real_frames):
    _, frames = real_frames
    for f in frames:
        json_boxes = _json_boxes_radar_frame(vod_example / f"radar/training/label_2/{f.frame_id}.json")
        in_radar = g.points_in_boxes(f.radar[:, :3], json_boxes).any(1)  # radar frame
        in_lidar = g.points_in_boxes(f.radar_lidar[:, :3], f.boxes).any(1)  # mapped, label_2 boxes
        unmapped = g.points_in_boxes(f.radar[:, :3], f.boxes).any(1)  # control: no mapping
        both = (in_radar & in_lidar).sum()
        d_mapped = cKDTree(f.lidar[:, :3]).query(f.radar_lidar[:, :3])[0]
        d_raw = cKDTree(f.lidar[:, :3]).query(f.radar[:, :3])[0]
        print(f"\n{f.frame_id}: radar points in a box: {in_radar.sum()} in the radar frame, "
              f"{both} of them also in the LiDAR frame ({(in_radar & unmapped).sum()} without "
              f"the mapping); nearest LiDAR point median {np.median(d_mapped):.2f} m "
              f"(unmapped {np.median(d_raw):.2f} m), within 1 m: {(d_mapped < 1).mean():.0%}")
        assert in_radar.sum() >= 20
        assert both >= 0.9 * in_radar.sum()
        assert (in_radar & unmapped).sum() < 0.5 * in_radar.sum()
        assert np.median(d_mapped) < 1.0 and np.median(d_mapped) < 0.8 * np.median(d_raw)


def test_real_camera_lidar_camera_round_trip(real_frames):
    _, frames = real_frames
    worst = 0.0
    for f in frames:
        loc, dims, rot = g.lidar_boxes_to_camera_labels(f.boxes, f.calib_lidar.sensor_to_cam)
        err = max(np.abs(loc - f.labels.loc).max(), np.abs(dims - f.labels.dims_hwl).max(),
                  np.abs(g.wrap_angle(rot - f.labels.rot)).max())
        worst = max(worst, err)
    print(f"\ncamera -> LiDAR -> camera round trip: max error {worst:.2e}")
    assert worst < 1e-6


# ------------------------------------------------------------------ layouts in tmp_path
@pytest.mark.parametrize("extras", ["absent", "symlink", "copy"])
def test_radar_folder_extras_symlinked_copied_or_absent(tmp_path, extras):
    root = vod_tmp.write_root(tmp_path / extras, radars=("R1",), radar_extras=extras)
    if extras == "symlink":
        assert (root / "radar/training/label_2").is_symlink()
    f = VoDRoot(root, radar="R1").frame("00001")
    assert f.image_size == vod_tmp.IMAGE_SIZE and len(f.boxes) == 2
    np.testing.assert_allclose(f.boxes, vod_tmp.BOXES, atol=1e-5)
    # radar points were written 2.5 m behind in the radar frame: mapped back they sit in boxes
    counts = g.count_points_in_boxes(f.radar_lidar, f.boxes)
    np.testing.assert_array_equal(counts, vod_tmp.RADAR_IN_PER_SCAN)


def test_radar_choice_picks_the_accumulation_folder(tmp_path):
    root = vod_tmp.write_root(tmp_path, radars=("R1", "R3", "R5"))
    n = {}
    for key, scans in (("R1", 1), ("R3", 3), ("R5", 5)):
        f = VoDRoot(root, radar=key).frame("00002")
        assert f.radar_choice == key
        counts = g.count_points_in_boxes(f.radar_lidar, f.boxes)
        np.testing.assert_array_equal(counts, np.array(vod_tmp.RADAR_IN_PER_SCAN) * scans)
        n[key] = len(f.radar)
    assert n["R1"] < n["R3"] < n["R5"]
    f = VoDRoot(root, radar=None).frame("00002")
    assert f.radar.shape == (0, 7) and f.calib_radar is None
    assert best_radar(root) == "R5"


def test_splits_from_imagesets_and_test_policy(tmp_path):
    splits = {"train": ["00001", "00002"], "val": ["00003"], "test": ["00004", "00005"]}
    root = vod_tmp.write_root(tmp_path, ids=[i for s in splits.values() for i in s],
                              splits=splits, test_in_testing=True)
    vr = VoDRoot(root, radar="R1")
    assert vr.splits == splits and len(vr) == 5
    val = vr.frame("00003")
    assert val.split == "val" and val.has_labels and len(val.boxes) == 2
    test = list(vr.frames("test"))
    assert [t.frame_id for t in test] == ["00004", "00005"]
    for t in test:  # read from testing/, no label files: empty referred set
        assert not t.has_labels and t.boxes.shape == (0, 7) and t.labels.name.size == 0
        assert t.prompt.startswith("the moving pedestrian")  # prompts stripped
        assert len(t.lidar) > 0 and len(t.radar) > 0
    with pytest.raises(DataError, match="unknown split"):
        list(vr.frames("trainval"))


def test_root_without_imagesets_reads_as_all(tmp_path):
    root = vod_tmp.write_root(tmp_path, ids=("00007", "00003"), prompts=False)
    vr = VoDRoot(root, radar="R1")
    assert vr.splits == {"all": ["00003", "00007"]}
    assert vr.frame("00007").prompt is None


def test_sidecars_read_when_present(tmp_path):
    root = vod_tmp.write_root(tmp_path, sidecars=True)
    f = VoDRoot(root, radar="R1").frame("00001")
    assert f.cues == ("lidar", "radar") and f.meaning == {"class": "Pedestrian"}
    assert len(f.objects) == 2 and f.objects[1]["moving"] is True
    assert len(f.all_labels) == 2
    np.testing.assert_allclose(f.all_boxes, vod_tmp.BOXES, atol=1e-5)
    np.testing.assert_array_equal(f.moving, [False, True])


def test_frame_id_normalisation():
    assert frame_id_str(549) == "00549" and frame_id_str("01047") == "01047"
    with pytest.raises(DataError, match="not a number"):
        frame_id_str("abc")
