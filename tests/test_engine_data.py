"""Config overrides and errors; dataset flip / resize / range-filter consistency; collate."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from engine_root import make_tiny_root
from t2s.config import ConfigError, load_config
from t2s.data.dataset import (GroundingDataset, RepeatDataset, collate, flip_boxes,
                              flip_lidar2img, in_range_points, make_sample, project)
from t2s.geometry import box_corners, points_in_boxes


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_tiny_root(tmp_path_factory.mktemp("tiny_root"), n_train=6, n_val=2, seed=3)


# -- config -------------------------------------------------------------------------------------
def test_presets_load_with_paper_settings():
    cfg = load_config("paper")
    t = cfg.train
    assert (t.lr, t.weight_decay, t.grad_clip, t.epochs, t.batch_size) == (1e-4, 1e-4, 35.0, 80, 2)
    assert cfg.data.repeat == 2 and cfg.data.flip_prob > 0 and cfg.data.range_filter
    m = cfg.model
    assert (m.sensors, m.num_queries, m.num_layers, m.dim, m.camera_depth) == ("C+L+R5", 900, 6, 256, 101)
    assert tuple(m.point_range) == (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)
    for name in ("lite", "tiny"):
        load_config(name)


def test_overrides_are_typed_and_dotted(tmp_path):
    cfg = load_config("lite", ["train.lr=3e-4", "train.max_steps=7", "data.flip_prob=0",
                               "model.point_range=[0, -10, -3, 20, 10, 2]", "train.deterministic=true"])
    assert cfg.train.lr == 3e-4 and cfg.train.max_steps == 7
    assert isinstance(cfg.data.flip_prob, float) and cfg.data.flip_prob == 0.0
    assert cfg.model.point_range == (0.0, -10.0, -3.0, 20.0, 10.0, 2.0)
    assert cfg.train.deterministic is True
    # YAML round trip reproduces the same config
    cfg.save(tmp_path / "c.yaml")
    again = load_config(tmp_path / "c.yaml")
    assert again.to_dict() == cfg.to_dict()


@pytest.mark.parametrize("item, words", [
    ("train.lrr=1", ["unknown config key 'train.lrr'", "did you mean 'lr'"]),
    ("trian.lr=1", ["unknown config key 'trian'"]),
    ("train.max_steps=1.5", ["'train.max_steps' expects int", "1.5"]),
    ("train.deterministic=3", ["expects bool"]),
    ("train.lr=fast", ["'train.lr' expects float"]),
    ("train=3", ["is a section"]),
    ("train.lr", ["not of the form key=value"]),
    ("model.sensors=C+X", ["model.sensors", "unknown sensor token 'X'"]),
    ("model.num_queries=0", ["model.num_queries must be >= 1"]),
])
def test_bad_overrides_raise_clear_errors(item, words):
    with pytest.raises(ConfigError) as e:
        load_config("tiny", [item])
    for w in words:
        assert w in str(e.value)


def test_bad_yaml_names_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("train:\n  lr: 1\n  bogus: 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*'train\.bogus'"):
        load_config(p)
    with pytest.raises(ConfigError, match="no config preset 'nosuch'"):
        load_config("nosuch")


# -- flip, resize, range filter -----------------------------------------------------------------
def _pixel(image_chw, uv):
    u, v = int(np.floor(uv[0])), int(np.floor(uv[1]))
    return image_chw[:, v, u]


def test_flip_keeps_points_boxes_image_and_projection_consistent(root):
    ds = GroundingDataset(root, "train", image_scale=0.75, train=False)
    frame = ds.root.frame(ds.ids[0], split="train")
    plain = make_sample(frame, ds.modalities, ds.point_range, 0.75, flip=False)
    flip = make_sample(frame, ds.modalities, ds.point_range, 0.75, flip=True)
    assert plain["image"].shape == (3, 60, 96) and plain["image_hw"] == (60, 96)
    B0, B1 = plain["target"]["boxes"].numpy(), flip["target"]["boxes"].numpy()
    P0, P1 = plain["lidar"].numpy(), flip["lidar"].numpy()
    # the same points stay inside the same (mirrored) boxes
    assert np.array_equal(points_in_boxes(P0, B0), points_in_boxes(P1, B1))
    inside = points_in_boxes(P1, B1)[:, 0]
    assert inside.sum() > 20
    W = flip["image_hw"][1]
    uv0, d0 = project(P0[inside], plain["lidar2img"].numpy())
    uv1, d1 = project(P1[inside], flip["lidar2img"].numpy())
    np.testing.assert_allclose(d0, d1, rtol=1e-5)
    np.testing.assert_allclose(uv1[:, 0], W - uv0[:, 0], atol=1e-3)
    np.testing.assert_allclose(uv1[:, 1], uv0[:, 1], atol=1e-3)
    # each flipped in-box point lands inside the flipped box's projected 2D region ...
    corners, _ = project(box_corners(B1[:1])[0], flip["lidar2img"].numpy())
    lo, hi = corners.min(0), corners.max(0)
    assert np.all((uv1 >= lo - 1e-3) & (uv1 <= hi + 1e-3))
    # ... and sees the same pixel colour there as the original point in the original image
    ok = (uv0[:, 0] > 1) & (uv0[:, 0] < W - 1) & (uv0[:, 1] > 1) & (uv0[:, 1] < 59)
    for a, b in zip(uv0[ok], uv1[ok]):
        assert torch.equal(_pixel(plain["image"], a), _pixel(flip["image"], b))
    # radar: positions mirrored, radial velocities unchanged
    R0, R1 = plain["radar"].numpy(), flip["radar"].numpy()
    np.testing.assert_array_equal(R1[:, 1], -R0[:, 1])
    np.testing.assert_array_equal(R1[:, [0, 2, 3, 4, 5, 6]], R0[:, [0, 2, 3, 4, 5, 6]])
    np.testing.assert_allclose(B1[:, 6], -B0[:, 6], atol=1e-6)


def test_flipping_twice_is_identity(root):
    rng = np.random.default_rng(0)
    boxes = np.c_[rng.uniform(0, 50, (20, 2)), rng.uniform(-2, 1, 20), rng.uniform(0.5, 4, (20, 3)),
                  rng.uniform(-np.pi, np.pi, 20)].astype(np.float32)
    np.testing.assert_allclose(flip_boxes(flip_boxes(boxes)), boxes, atol=1e-5)
    M = np.random.default_rng(1).normal(size=(4, 4))
    np.testing.assert_allclose(flip_lidar2img(flip_lidar2img(M, 96), 96), M, atol=1e-12)
    ds = GroundingDataset(root, "train", train=False)
    frame = ds.root.frame(ds.ids[1], split="train")
    s = make_sample(frame, ds.modalities, ds.point_range, 1.0, flip=True)
    assert torch.equal(torch.flip(s["image"], dims=[-1]),
                       make_sample(frame, ds.modalities, ds.point_range, 1.0)["image"])


def test_range_filter_and_resize_fold_into_lidar2img(root):
    small = (5.0, -4.0, -3.0, 20.0, 4.0, 2.0)
    ds = GroundingDataset(root, "train", point_range=small, image_scale=0.5)
    full = GroundingDataset(root, "train", range_filter=False)
    for i in range(len(ds)):
        s, f = ds[i], full[i]
        assert in_range_points(s["lidar"].numpy(), small).all()
        assert len(s["lidar"]) <= len(f["lidar"])
        b = s["target"]["boxes"].numpy()
        assert np.all((b[:, 0] >= 5) & (b[:, 0] < 20) & (np.abs(b[:, 1]) < 4))
        # half-size image: the projection of any point scales by exactly 0.5
        uv_s, _ = project(f["lidar"].numpy()[:10], s["lidar2img"].numpy())
        uv_f, _ = project(f["lidar"].numpy()[:10], f["lidar2img"].numpy())
        np.testing.assert_allclose(uv_s, 0.5 * uv_f, rtol=1e-5, atol=1e-3)


def test_augmentation_is_a_function_of_seed_epoch_index(root):
    ds = RepeatDataset(GroundingDataset(root, "train", train=True, flip_prob=0.5, seed=5), 2)
    assert len(ds) == 12
    ds.set_epoch(3)
    a = [ds[i]["flipped"] for i in range(12)]
    ds.set_epoch(4)
    ds.set_epoch(3)
    assert a == [ds[i]["flipped"] for i in range(12)]
    assert 0 < sum(a) < 12                       # both outcomes happen
    assert ds[0]["frame_id"] == ds[6]["frame_id"]  # repeat wraps around the frames


def test_collate_builds_the_documented_batch(root):
    ds = GroundingDataset(root, "val", sensors="C+L+R5")
    b = collate([ds[0], ds[1]])
    assert b["images"].shape == (2, 3, 80, 128) and b["images"].dtype == torch.float32
    assert b["lidar2img"].shape == (2, 4, 4) and b["image_hw"] == (80, 128)
    assert len(b["lidar"]) == 2 and b["lidar"][0].shape[1] == 4
    assert len(b["radar"]) == 2 and b["radar"][0].shape[1] == 7
    assert isinstance(b["prompts"][0], str) and b["frame_ids"] == ds.ids[:2]
    t = b["targets"][0]
    assert t["boxes"].dtype == torch.float32 and t["boxes"].shape[1] == 7
    assert t["labels"].dtype == torch.int64
    lidar_only = collate([GroundingDataset(root, "val", sensors="L")[0]])
    assert lidar_only["images"] is None and lidar_only["radar"] is None
    assert lidar_only["image_hw"] == (80, 128)


def test_lidar_only_sample_needs_no_image(tmp_path):
    root = make_tiny_root(tmp_path / "r", n_train=2, n_val=1, seed=0)
    for p in (root / "lidar" / "training" / "image_2").glob("*.png"):
        p.unlink()
    s = GroundingDataset(root, "train", sensors="L", train=True, flip_prob=1.0)[0]
    assert s["image"] is None and s["radar"] is None and s["flipped"]
    assert s["image_hw"] == (0, 0) and len(s["lidar"]) > 0
    with pytest.raises(Exception, match="no image_2"):
        GroundingDataset(root, "train", sensors="C+L")[0]
