"""`t2s info` and `t2s show` on the real example frames and on a tmp root with known counts."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import vod_tmp
from t2s import geometry as g
from t2s.cli import main
from t2s.data.stats import PAPER_TABLE2, format_table2, table2
from t2s.data.vod import VoDRoot
from t2s.viz.frame import frame_title


def _one_error_line(capsys) -> str:
    """The one line a failed command printed on stderr (nothing on stdout)."""
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and not cap.out, cap
    return lines[0]


def test_help_lists_info_and_show():
    out = subprocess.run([sys.executable, "-m", "t2s", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert "info" in out and "show" in out


def test_table2_hand_counts_on_tmp_root(tmp_path):
    root = vod_tmp.write_root(tmp_path, ids=("00001", "00002", "00003"), radars=("R1", "R3", "R5"))
    t = table2(root)
    car, ped = vod_tmp.LIDAR_IN
    rc, rp = vod_tmp.RADAR_IN_PER_SCAN
    assert t["Car"] == {"n": 3, "R1": rc, "R3": 3 * rc, "R5": 5 * rc, "LiDAR": car}
    assert t["Pedestrian"] == {"n": 3, "R1": rp, "R3": 3 * rp, "R5": 5 * rp, "LiDAR": ped}
    assert t["Truck"]["n"] == 0 and t["Truck"]["LiDAR"] is None
    text = format_table2(t, PAPER_TABLE2)
    assert "50.0 (368.3)" in text and "- (2330.0)" in text  # Car LiDAR ours (paper); no truck


def test_info_json_on_tmp_root(tmp_path, capsys):
    splits = {"train": ["00001", "00002"], "test": ["00003"]}
    root = vod_tmp.write_root(tmp_path / "r", ids=("00001", "00002", "00003"), splits=splits,
                              radars=("R1", "R5"))
    out = tmp_path / "stats" / "info.json"
    assert main(["info", str(root), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "frames per split: train 2, test 1" in text and "radar: R1 (radar), R5 (radar_5frames)" in text
    st = json.loads(out.read_text())
    assert st["frames_per_split"] == {"train": 2, "test": 1} and st["frames_with_labels"] == 2
    assert st["objects_per_class"] == {"Car": 2, "Pedestrian": 2}  # test frame: no labels
    assert st["sensors"]["radar"]["R3"]["found"] is False
    assert st["table2"]["Car"]["R3"] is None and st["table2"]["Car"]["R5"] == 10.0
    words = len("the moving pedestrian left of the car in frame 00001".split())
    assert st["prompts"]["count"] == 3 and st["prompts"]["mean"] == st["prompts"]["median"] == words
    assert not list(out.parent.glob(".*.tmp"))  # atomic write left no temporary file


def test_info_on_real_example(vod_example, tmp_path, capsys):
    out = tmp_path / "info.json"
    assert main(["info", str(vod_example), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    print(text)
    st = json.loads(out.read_text())
    assert st["frames_per_split"] == {"all": 2}
    assert st["prompts"]["count"] == 0 and "prompts: none found" in text
    assert st["referred_objects"] == 39 and st["objects_per_class"]["Pedestrian"] == 9
    # Table 2 LiDAR mean of the single Car equals its own count
    f = VoDRoot(vod_example, radar="R1").frame("01047")
    car = np.flatnonzero(f.classes == "Car")
    assert st["table2"]["Car"]["LiDAR"] == g.count_points_in_boxes(f.lidar, f.boxes[car])[0]
    assert st["table2"]["Car"]["R1"] is not None and st["table2"]["Car"]["R5"] is None


def test_show_real_frame_png(vod_example, tmp_path, capsys):
    out = tmp_path / "f.png"
    assert main(["show", str(vod_example), "00549", "--out", str(out)]) == 0
    assert "radar R1" in capsys.readouterr().out
    with Image.open(out) as im:
        w, h = im.size
        arr = np.asarray(im.convert("RGB"))
    assert 1300 <= w <= 1500 and 400 < h < 900
    assert out.stat().st_size < 400_000
    assert arr.std() > 20  # a picture, not a blank canvas


def test_show_bev_only_and_errors(vod_example, tmp_path, capsys):
    out = tmp_path / "bev.png"
    assert main(["show", str(vod_example), "01047", "--sensors", "lidar", "radar",
                 "--out", str(out)]) == 0
    assert "sensors lidar radar; radar R1" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.size[0] < 1000  # BEV panel alone
    assert main(["show", str(vod_example), "01047", "--radar", "R5", "--out", str(out)]) == 2
    assert "radar_5frames" in _one_error_line(capsys)
    assert main(["show", str(vod_example), "99999", "--out", str(out)]) == 2
    assert "frame 99999 is in no split" in _one_error_line(capsys)
    assert main(["show", str(vod_example), "01047", "--sensors", "sonar"]) == 2
    assert "unknown sensor 'sonar'" in _one_error_line(capsys)


def test_show_tmp_root_with_prompt(tmp_path):
    root = vod_tmp.write_root(tmp_path / "r", radars=("R3",), sidecars=True)
    f = VoDRoot(root, radar="R3").frame("00001")
    title = frame_title(f, "R3")
    assert '"the moving pedestrian left of the car in frame 00001"' in title
    assert "radar R3" in title and "2 referred boxes" in title
    out = tmp_path / "s.png"
    assert main(["show", str(root), "1", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000


@pytest.mark.parametrize("cmd", ["info", "show"])
def test_commands_report_bad_root(tmp_path, capsys, cmd):
    args = [cmd, str(tmp_path)] + (["00001"] if cmd == "show" else [])
    assert main(args) == 2
    assert "lidar/training: folder is missing" in _one_error_line(capsys)


# -- a chosen sensor the frame lacks (issue 27, item 9) -------------------------------------------
@pytest.fixture
def tiny_root(tmp_path):
    from engine_root import make_tiny_root
    return make_tiny_root(tmp_path / "root", n_train=2, n_val=1)


def test_show_without_the_camera_image_warns_and_lists_the_sensors_drawn(tiny_root, tmp_path,
                                                                         capsys):
    image = tiny_root / "lidar" / "training" / "image_2" / "00001.png"
    image.unlink()
    out = tmp_path / "s.png"
    assert main(["show", str(tiny_root), "00001", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    missing = tiny_root / "lidar" / "training" / "image_2" / "00001.jpg"
    assert cap.err == (f"warning: frame 00001 has no camera image: {missing} (nor .png, .jpeg) "
                       f"is missing; drawing without the camera\n")
    assert cap.out.endswith("; sensors lidar radar; radar R5)\n")
    with Image.open(out) as im:
        assert im.size[0] < 1000  # the BEV alone
    # the camera alone: nothing to draw, one error line, no file
    out.unlink()
    assert main(["show", str(tiny_root), "00001", "--sensors", "camera", "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert "frame 00001 has no camera image" in line and "nothing else to draw" in line
    assert not out.exists()
    # a frame with its image still draws the camera
    assert main(["show", str(tiny_root), "00000", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "sensors camera lidar radar; radar R5)" in cap.out and not cap.err


def test_show_without_a_radar_folder_says_so(tiny_root, tmp_path, capsys):
    import shutil
    shutil.rmtree(tiny_root / "radar_5frames")
    out = tmp_path / "s.png"
    assert main(["show", str(tiny_root), "00000", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert cap.err.startswith(f"warning: {tiny_root}: no radar folder") and \
        cap.err.endswith("; drawing without the radar\n") and len(cap.err.splitlines()) == 1
    assert "sensors camera lidar)" in cap.out
