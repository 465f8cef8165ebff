"""The 2D-height rule follows a root's image scale (synthetic roots are written shrunk)."""
import json

import numpy as np
import pytest

from t2s.data.vod import VoDRoot
from t2s.errors import DataError
from t2s.eval.vod_protocol import evaluate_vod
from test_eval_vod import car, lab


def test_min_height_scales_the_40px_rule():
    # two cars 25 px tall: ignored at VoD's 40 px, both counted at 40 * 0.5 = 20 px
    gt = [lab(car(0, 10, 0, 1.0, 0.0, 25.0), car(5, 20, 300, 1.0, 0.0, 25.0))]
    dt = [lab(car(0, 10, 0, 0.9, 0.0, 25.0))]
    full = evaluate_vod(gt, dt, regions=("EAA",))["EAA"]["Car"]
    half = evaluate_vod(gt, dt, regions=("EAA",), min_height=20.0)["EAA"]["Car"]
    assert full["3d_R11"] == 0.0            # no valid ground truth at 40 px
    # one true positive -> one sampled threshold with precision 1 (official sampling): 100/11
    assert half["3d_R11"] == pytest.approx(100 / 11)


def test_pixel_scale_from_synth_metadata(tmp_path):
    (tmp_path / "lidar" / "training" / "velodyne").mkdir(parents=True)
    np.zeros((1, 4), np.float32).tofile(tmp_path / "lidar" / "training" / "velodyne" / "00000.bin")
    assert VoDRoot(tmp_path, radar=None).pixel_scale == 1.0
    (tmp_path / "synth.json").write_text(json.dumps({"image_scale": 0.25}))
    assert VoDRoot(tmp_path, radar=None).pixel_scale == 0.25
    (tmp_path / "synth.json").write_text(json.dumps({"image_scale": "big"}))
    with pytest.raises(DataError, match="synth.json"):
        VoDRoot(tmp_path, radar=None).pixel_scale


def test_image_scale_is_relative_to_full_resolution(tmp_path):
    """A preset's data.image_scale means the same input size on a full and a shrunk root."""
    import dataclasses

    from engine_root import make_tiny_root
    from t2s.data.dataset import make_sample

    root = make_tiny_root(tmp_path / "root")
    frame = VoDRoot(root).frame(VoDRoot(root).splits["train"][0], split="train")
    W, H = frame.image_size
    mods = ("camera", "lidar", "radar")
    full = make_sample(frame, mods, (0, -25.6, -3, 51.2, 25.6, 2), image_scale=0.5)
    assert full["image_hw"] == (round(H * 0.5), round(W * 0.5))
    # the same images declared as written at scale 0.5: image_scale 0.5 keeps them as they are,
    # 0.25 halves them, and a larger scale never enlarges them
    shrunk = dataclasses.replace(frame, pixel_scale=0.5)
    assert make_sample(shrunk, mods, (0, -25.6, -3, 51.2, 25.6, 2), image_scale=0.5)["image_hw"] == (H, W)
    half = make_sample(shrunk, mods, (0, -25.6, -3, 51.2, 25.6, 2), image_scale=0.25)
    assert half["image_hw"] == (round(H * 0.5), round(W * 0.5))
    np.testing.assert_allclose(half["lidar2img"].numpy(), full["lidar2img"].numpy(), rtol=1e-6)
    assert make_sample(shrunk, mods, (0, -25.6, -3, 51.2, 25.6, 2), image_scale=1.0)["image_hw"] == (H, W)
