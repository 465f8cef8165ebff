"""Bad input gets a clear error naming the file and the problem (written into tmp_path)."""
from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

import vod_tmp
from t2s.data.vod import VoDRoot
from t2s.errors import DataError, DataWarning

TRAIN_VAL = {"train": ["00001", "00002"], "val": ["00003"]}
TEST = {"test": ["00004"]}


def make(tmp_path, **kw):
    kw.setdefault("ids", [i for s in kw.get("splits", {}).values() for i in s] or ("00001", "00002"))
    return vod_tmp.write_root(tmp_path / "root", **kw)


def test_lidar_bin_not_whole_records(tmp_path):
    root = make(tmp_path)
    path = root / "lidar/training/velodyne/00001.bin"
    path.write_bytes(path.read_bytes() + b"\0\0\0\0\0\0")
    size = path.stat().st_size
    with pytest.raises(DataError, match=re.escape(f"{path}: size {size} bytes is not a whole "
                                                  f"number of 4-float32 records (16 bytes each)")):
        VoDRoot(root, radar="R1").frame("00001")


def test_radar_bin_not_whole_records(tmp_path):
    root = make(tmp_path)
    path = root / "radar/training/velodyne/00002.bin"
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(DataError, match=r"radar/training/velodyne/00002\.bin: size \d+ bytes .*"
                                        r"7-float32 records \(28 bytes each\)"):
        VoDRoot(root, radar="R1").frame("00002")


def test_nonfinite_points_dropped_with_counted_warning(tmp_path):
    root = make(tmp_path)
    path = root / "lidar/training/velodyne/00001.bin"
    pts = np.fromfile(path, np.float32).reshape(-1, 4)
    pts[[3, 10, 11], 0] = np.nan
    pts[20, 2] = np.inf
    pts.tofile(path)
    with pytest.warns(DataWarning, match=r"00001\.bin: dropped 4 of \d+ points with non-finite"):
        f = VoDRoot(root, radar="R1").frame("00001")
    assert len(f.lidar) == len(pts) - 4 and np.isfinite(f.lidar).all()


def test_missing_calib_names_file(tmp_path):
    root = make(tmp_path)
    (root / "lidar/training/calib/00002.txt").unlink()
    with pytest.raises(DataError, match=r"lidar/training/calib/00002\.txt: calibration file is missing"):
        VoDRoot(root, radar="R1").frame("00002")


def test_missing_radar_calib_names_file(tmp_path):
    root = make(tmp_path)
    (root / "radar/training/calib/00001.txt").unlink()
    with pytest.raises(DataError, match=r"radar/training/calib/00001\.txt: radar calibration"):
        VoDRoot(root, radar="R1").frame("00001")
    assert len(VoDRoot(root, radar=None).frame("00001").lidar)  # fine without radar


def test_missing_label_raises_outside_test_split(tmp_path):
    root = make(tmp_path, splits=TRAIN_VAL | TEST)
    (root / "lidar/training/label_2/00003.txt").unlink()
    vr = VoDRoot(root, radar="R1")
    with pytest.raises(DataError, match=r"label_2/00003\.txt: label file is missing \(only test"):
        vr.frame("00003")
    test = vr.frame("00004")  # test frames have no labels by policy
    assert not test.has_labels and len(test.boxes) == 0


def test_missing_prompt_when_root_has_prompts(tmp_path):
    root = make(tmp_path, splits=TRAIN_VAL | TEST)
    for fid in ("00001", "00004"):
        (root / f"lidar/training/prompt/{fid}.txt").unlink()
    vr = VoDRoot(root, radar="R1")
    assert vr.has_prompts
    for fid in ("00001", "00004"):  # the release ships test prompts too
        with pytest.raises(DataError, match=rf"prompt/{fid}\.txt: prompt file is missing"):
            vr.frame(fid)
    assert vr.frame("00002").prompt.endswith("frame 00002")


def test_missing_lidar_scan_names_file(tmp_path):
    root = make(tmp_path)  # no ImageSets: ids come from velodyne/, so remove after indexing
    vr = VoDRoot(root, radar="R1")
    (root / "lidar/training/velodyne/00002.bin").unlink()
    with pytest.raises(DataError, match=r"velodyne/00002\.bin: LiDAR scan is missing"):
        vr.frame("00002")


def test_malformed_label_line_names_file_line_and_field(tmp_path):
    root = make(tmp_path)
    path = root / "lidar/training/label_2/00001.txt"
    lines = path.read_text().splitlines()
    fields = lines[1].split()
    fields[12] = "1.2.3"  # 'y'
    path.write_text("\n".join([lines[0], " ".join(fields)]) + "\n")
    with pytest.raises(DataError, match=re.escape(f"{path}:2: field 'y' is not a number: '1.2.3'")):
        VoDRoot(root, radar="R1").frame("00001")
    path.write_text(lines[0] + "\n" + " ".join(lines[1].split()[:9]) + "\n")
    with pytest.raises(DataError, match=re.escape(f"{path}:2: expected 15 or 16 fields, found 9")):
        VoDRoot(root, radar="R1").frame("00001")


def test_imagesets_ids_without_files_listed(tmp_path):
    root = make(tmp_path, splits=TRAIN_VAL)
    path = root / "lidar/ImageSets/val.txt"
    path.write_text("00003\n" + "".join(f"{i:05d}\n" for i in range(100, 108)))
    with pytest.raises(DataError) as e:
        VoDRoot(root, radar="R1")
    msg = str(e.value)
    assert msg.startswith(f"{path}: 8 of 9 ids have no lidar/*/velodyne/<id>.bin")
    assert "00100, 00101, 00102, 00103, 00104 ..." in msg and "00105" not in msg


def test_imagesets_bad_id_line(tmp_path):
    root = make(tmp_path, splits=TRAIN_VAL)
    path = root / "lidar/ImageSets/train.txt"
    path.write_text("00001\nframe_two\n")
    with pytest.raises(DataError, match=re.escape(f"{path}:2: frame id 'frame_two' is not a number")):
        VoDRoot(root, radar="R1")


def test_missing_radar_folder_names_folder(tmp_path):
    root = make(tmp_path, radars=("R1", "R3"))
    with pytest.raises(DataError, match=r"radar_5frames/training/velodyne: radar folder for R5 is "
                                        r"missing \(radar folders found: radar \(R1\), "
                                        r"radar_3frames \(R3\)\)"):
        VoDRoot(root, radar="R5")
    with pytest.raises(ValueError, match="unknown radar choice 'R4'"):
        VoDRoot(root, radar="R4")


def test_not_a_vod_root(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty/lidar/training: folder is missing"):
        VoDRoot(tmp_path / "empty")


def test_bad_pose_json_names_line(tmp_path):
    root = make(tmp_path)
    path = root / "lidar/training/pose/00001.json"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], '{"mapToCamera": [1, 2,', lines[2]]) + "\n")
    with pytest.raises(DataError, match=re.escape(f"{path}:2: not a JSON object")):
        VoDRoot(root, radar="R1").frame("00001")


def test_objects_sidecar_must_match_label_all(tmp_path):
    root = make(tmp_path, sidecars=True)
    path = root / "lidar/training/objects/00001.json"
    path.write_text('{"objects": [{"class": "Car"}]}')
    with pytest.raises(DataError, match=re.escape(f"{path}: 1 objects but label_all/00001.txt has 2")):
        VoDRoot(root, radar="R1").frame("00001")


def test_unreadable_image_names_file(tmp_path):
    root = make(tmp_path)
    path = root / "lidar/training/image_2/00001.png"
    path.write_bytes(b"not an image")
    with pytest.raises(DataError, match=re.escape(f"{path}: cannot read the image header")):
        VoDRoot(root, radar="R1").frame("00001")


def test_missing_image_raises_only_on_access(tmp_path):
    root = make(tmp_path)
    (root / "lidar/training/image_2/00002.png").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = VoDRoot(root, radar="R1").frame("00002")
    assert f.image_size is None and f.image_path is None
    with pytest.raises(DataError, match=r"frame 00002: no image_2/00002"):
        f.image
