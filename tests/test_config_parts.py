"""One way from a config to the parts: t2s.models.build, the typed train.loss section, the
registries, one parse of the sensor string, the resume check of checkpoints written before."""
from __future__ import annotations

import pytest
import torch

from t2s.config import Config, ConfigError, load_config
from t2s.engine.checkpoint import CheckpointError, check_resume_config
from t2s.models import build
from t2s.models.config import LossConfig, ModelConfig
from t2s.models.encoders import CAMERA_BACKBONES, SENSOR_ENCODERS
from t2s.models.fusion import FUSIONS
from t2s.models.samplers import SAMPLERS
from t2s.models.text import TEXT_ENCODERS
from t2s.sensors import MODALITIES, parse_sensors


def test_build_makes_the_three_parts_from_one_config():
    cfg = load_config("tiny", ["train.loss={w_l1: 0.5, cls_loss: focal}", "train.heatmap_weight=0.3",
                               "eval.score_threshold=0.2", "eval.nms=circle", "eval.max_boxes=7",
                               "model.class_rule=prompt"])
    model, criterion, post = build(cfg)
    assert model.modalities == ("camera", "lidar", "radar")
    assert (criterion.w_l1, criterion.cls_loss, criterion.heatmap_weight) == (0.5, "focal", 0.3)
    assert criterion.matcher.cls_cost == "focal" and criterion.matcher.w_l1 == 0.5
    assert (post.score_threshold, post.nms, post.max_boxes, post.class_rule) == \
        (0.2, "circle", 7, "prompt")
    assert post.point_range == tuple(cfg.model.point_range)


def test_train_loss_is_a_typed_section():
    cfg = load_config("tiny")
    assert cfg.train.loss == LossConfig()
    assert load_config("tiny", ["train.loss.w_class=0"]).train.loss.w_class == 0.0
    assert load_config("tiny", ["train.loss={w_class: 0.0}"]).train.loss.w_class == 0.0
    for item, msg in [("train.loss.w_clss=1", r"unknown config key 'train\.loss\.w_clss'; "
                                               r"did you mean"),
                      ("train.loss={lambda: 1}", r"unknown config key 'train\.loss\.lambda'"),
                      ("train.loss.cls_loss=softmax", r"train\.loss\.cls_loss = 'softmax' is not "
                                                       r"one of \['bce', 'focal'\]"),
                      ("train.loss.w_iou=-1", r"train\.loss\.w_iou must be >= 0"),
                      ("train.loss.w_l1=much", r"'train\.loss\.w_l1' expects float")]:
        with pytest.raises(ConfigError, match=msg):
            load_config("tiny", [item])
    # round trip through the dict a checkpoint stores
    cfg = load_config("tiny", ["train.loss.giou_enclosing=aligned"])
    assert Config.from_dict(cfg.to_dict()).train.loss.giou_enclosing == "aligned"


def test_every_swappable_part_sits_in_a_registry():
    assert list(SENSOR_ENCODERS) == list(MODALITIES)
    assert CAMERA_BACKBONES.names() == ["efficientnet_lite0", "resnet"]
    assert TEXT_ENCODERS.names() == ["clip", "minilm", "none", "small"]
    assert SAMPLERS.names() == ["detr3d", "lrps", "mafs"]
    assert "spma" in FUSIONS
    with pytest.raises(ValueError, match=r"model\.camera_backbone = 'effnet'"):
        ModelConfig(camera_backbone="effnet").validate()
    with pytest.raises(ValueError, match=r"unknown text encoder 'clipp'.*did you mean 'clip'"):
        TEXT_ENCODERS.get("clipp")


def test_old_fusion_spelling_names_the_new_one():
    with pytest.raises(ConfigError) as e:
        load_config("tiny", ["model.fusion=spma:topk=off,text_ca=off"])
    msg = str(e.value)
    assert msg.endswith("write model.fusion=spma model.topk=0 model.text_ca=false")
    assert "\n" not in msg and "model.fusion" in msg


def test_sensor_string_parsed_once():
    s = parse_sensors("C+L+R3")
    mods, scans = s
    assert (mods, scans, s.radar) == (("camera", "lidar", "radar"), 3, "R3")
    assert parse_sensors("L").radar is None and parse_sensors("R").radar == "R5"


def test_resume_accepts_a_checkpoint_written_before_the_loss_section(tmp_path):
    """Earlier checkpoints hold ``train.loss`` as the mapping of the keys set (often {}); the
    defaults they leave out are what that run used, so resuming it is no config change (the
    options added later count at the values such a run had: t2s.config.LEGACY_DEFAULTS)."""
    cfg = load_config("tiny", ["model.modality_norm=none", "model.box_init=zero",
                               "train.loss.giou_yaw=free"])
    old = cfg.to_dict()
    old["train"]["loss"] = {}
    check_resume_config({"config": old, "path": "ckpt"}, cfg.to_dict())
    old["train"]["loss"] = {"w_class": 0.0}
    with pytest.raises(CheckpointError, match=r"train\.loss\.w_class: checkpoint 0\.0 vs now 1\.0"):
        check_resume_config({"config": old, "path": "ckpt"}, cfg.to_dict())


def test_top1_is_the_best_query_labelled_by_the_class_rule():
    torch.manual_seed(0)
    cfg = load_config("tiny", ["model.class_rule=prompt"])
    _, _, post = build(cfg)
    logits = torch.tensor([[[0.1, 3.0, -1.0], [2.0, 0.0, 0.5]]])              # (1, 2, 3)
    boxes = torch.zeros(1, 2, 3, 8)
    boxes[..., 3:6] = 0.5
    boxes[..., 7] = 1.0
    cls = torch.zeros(1, 2, 3, 13)
    cls[0, 1, 0, 1] = 5.0                                          # sample 1, query 0: Pedestrian
    top = post.top1({"logits": logits, "boxes": boxes, "class_logits": cls},
                    ["the cyclist ahead", "something moving"])
    assert [t["label"] for t in top] == ["Cyclist", "Pedestrian"]             # prompt, then head
    assert top[0]["score"] == pytest.approx(torch.sigmoid(torch.tensor(3.0)).item())
    assert top[1]["box"].shape == (7,) and top[1]["box"].dtype.name == "float64"
