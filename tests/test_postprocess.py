"""Inference post-processing (score filter, NMS, top-k, range filter, class rules)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from t2s.data.kitti import EVAL_CLASSES, VOD_CLASSES
from t2s.models.box_coder import encode_boxes
from t2s.models.postprocess import (PAPER_RANGE, PostProcessor, class_from_prompt, nms_keep,
                                    postprocess)


def _logit(p):
    p = torch.as_tensor(p, dtype=torch.float32)
    return torch.log(p) - torch.log1p(-p)


def _outputs(boxes, scores, class_idx=None, ncls=len(VOD_CLASSES), Ld=2):
    """Model-shaped outputs (Ld, 1, Nq, ...) from LiDAR boxes and scores of one sample."""
    boxes = torch.as_tensor(boxes, dtype=torch.float32)
    codes = encode_boxes(boxes)[None].expand(Ld, 1, -1, 8).clone()
    logits = _logit(scores)[None, None].expand(Ld, 1, -1).clone()
    logits[:-1] = -10.0  # only the last layer counts
    out = {"logits": logits, "boxes": codes}
    if class_idx is not None:
        cl = torch.full((Ld, 1, len(boxes), ncls), -5.0)
        cl[-1, 0, torch.arange(len(boxes)), torch.as_tensor(class_idx)] = 5.0
        out["class_logits"] = cl
    return out


CAR = [10.0, 0.0, -0.5, 4.2, 1.8, 1.5, 0.3]


def test_score_filter_and_order():
    boxes = [CAR, [20.0, 5.0, -0.5, 4.2, 1.8, 1.5, 0.0], [30.0, -5.0, -0.5, 4.2, 1.8, 1.5, 0.0],
             [40.0, 10.0, -0.5, 4.2, 1.8, 1.5, 0.0]]
    res = postprocess(_outputs(boxes, [0.05, 0.5, 0.1001, 0.9], [0, 0, 0, 0]))
    assert len(res) == 1
    r = res[0]
    assert r["scores"].tolist() == pytest.approx([0.9, 0.5, 0.1001], abs=1e-5)
    assert r["boxes"].shape == (3, 7)
    assert r["boxes"][0, 0].item() == pytest.approx(40.0, abs=1e-4)
    # decoded boxes equal the inputs
    assert torch.allclose(r["boxes"][1], torch.tensor(boxes[1]), atol=1e-5)
    assert list(r["labels"]) == ["Car"] * 3
    hi = postprocess(_outputs(boxes, [0.05, 0.5, 0.1001, 0.9], [0, 0, 0, 0]),
                     score_threshold=0.6)
    assert len(hi[0]["scores"]) == 1


@pytest.mark.parametrize("nms", ["bev_iou", "circle"])
def test_nms_removes_duplicate_keeps_far_box(nms):
    dup = list(CAR)
    dup[0] += 0.15          # 15 cm shift: BEV IoU ~0.93, squared distance 0.0225 m^2
    dup[6] += 0.05
    far = list(CAR)
    far[1] += 8.0
    res = postprocess(_outputs([CAR, dup, far], [0.8, 0.7, 0.6], [0, 0, 0]), nms=nms)[0]
    assert res["scores"].tolist() == pytest.approx([0.8, 0.6], abs=1e-5)
    # the duplicate stays without NMS
    res = postprocess(_outputs([CAR, dup, far], [0.8, 0.7, 0.6], [0, 0, 0]), nms="none")[0]
    assert len(res["scores"]) == 3


def test_nms_threshold_semantics():
    # two cars side by side, overlapping by 0.2 m: BEV IoU 0.8 / 13.6 = 0.059 (< 0.2) -> both kept by
    # bev_iou; centres 1.6 m apart -> both kept by circle (2.56 m^2 > 0.2)
    a = [10.0, 0.0, -0.5, 4.0, 1.8, 1.5, 0.0]
    b = [10.0, 1.6, -0.5, 4.0, 1.8, 1.5, 0.0]
    boxes = torch.tensor([a, b])
    scores = torch.tensor([0.9, 0.8])
    assert len(nms_keep(boxes, scores, "bev_iou", 0.2)) == 2
    assert len(nms_keep(boxes, scores, "bev_iou", 0.05)) == 1
    assert len(nms_keep(boxes, scores, "circle", 0.2)) == 2
    assert len(nms_keep(boxes, scores, "circle", 3.0)) == 1
    # a chain: 0 suppresses 1, and 2 (overlapping 1 only) survives
    c = [10.0, 3.2, -0.5, 4.0, 1.8, 1.5, 0.0]
    boxes = torch.tensor([a, b, c])
    keep = nms_keep(boxes, torch.tensor([0.9, 0.8, 0.7]), "bev_iou", 0.05)
    assert keep.tolist() == [0, 2]
    with pytest.raises(ValueError, match="nms"):
        nms_keep(boxes, torch.tensor([0.9, 0.8, 0.7]), "soft")


def test_at_most_max_boxes_highest_scores():
    gx, gy = torch.meshgrid(torch.linspace(1, 50, 30), torch.linspace(-24, 24, 30), indexing="ij")
    n = gx.numel()  # 900 queries, 1.7 m apart, small boxes: no duplicates
    boxes = torch.zeros(n, 7)
    boxes[:, 0], boxes[:, 1] = gx.flatten(), gy.flatten()
    boxes[:, 3:6] = 0.6
    g = torch.Generator().manual_seed(0)
    scores = torch.rand(n, generator=g) * 0.85 + 0.12
    res = postprocess(_outputs(boxes, scores, [1] * n))[0]
    assert len(res["scores"]) == 300
    top = torch.sort(scores, descending=True).values[:300]
    assert torch.allclose(res["scores"], top, atol=1e-5)
    assert len(postprocess(_outputs(boxes, scores, [1] * n), max_boxes=7)[0]["scores"]) == 7


def test_range_filter_on_centres():
    x0, y0, z0, x1, y1, z1 = PAPER_RANGE
    inside = [x0 + 1, 0.0, 0.0, 1, 1, 1, 0]
    cases = [
        [x0 - 0.5, 0.0, 0.0, 4, 2, 1.5, 0],   # behind the car
        [x1 + 0.5, 0.0, 0.0, 4, 2, 1.5, 0],   # too far
        [20.0, y1 + 0.3, 0.0, 1, 1, 1, 0],    # too far left
        [20.0, y0 - 0.3, 0.0, 1, 1, 1, 0],    # too far right
        [20.0, 0.0, z0 - 0.2, 1, 1, 1, 0],    # below
        [30.0, 10.0, z1 + 0.2, 1, 1, 1, 0],   # above
    ]
    res = postprocess(_outputs([inside] + cases, [0.9] * 7, [0] * 7))[0]
    assert len(res["scores"]) == 1 and res["boxes"][0, 0].item() == pytest.approx(x0 + 1)
    # a box whose centre is inside but whose extent crosses the border is kept
    edge = [x1 - 0.5, 0.0, 0.0, 4, 2, 1.5, 0]
    assert len(postprocess(_outputs([edge], [0.9], [0]))[0]["scores"]) == 1
    # a wider range keeps them all
    wide = postprocess(_outputs([inside] + cases, [0.9] * 7, [0] * 7),
                       point_range=(-100, -100, -10, 100, 100, 10), nms="none")[0]
    assert len(wide["scores"]) == 7


def test_class_rules():
    boxes = [CAR, [25.0, 6.0, -0.8, 0.7, 0.6, 1.7, 0.0]]
    out = _outputs(boxes, [0.9, 0.8], [0, 2])  # head says Car, Cyclist
    assert list(postprocess(out)[0]["labels"]) == ["Car", "Cyclist"]
    # prompt rule: every kept box gets the prompt's class
    res = postprocess(out, ["The pedestrian walking away from us"], class_rule="prompt")[0]
    assert list(res["labels"]) == ["Pedestrian", "Pedestrian"]
    # prompt names no class: fall back to the head; without a head to default_class
    res = postprocess(out, ["the fast moving object"], class_rule="prompt")[0]
    assert list(res["labels"]) == ["Car", "Cyclist"]
    no_head = {k: v for k, v in out.items() if k != "class_logits"}
    res = postprocess(no_head, ["the fast moving object"], class_rule="prompt")[0]
    assert list(res["labels"]) == ["DontCare", "DontCare"]
    with pytest.raises(ValueError, match="class_logits"):
        postprocess(no_head)
    with pytest.raises(ValueError, match="prompts"):
        postprocess(out, None, class_rule="prompt")
    with pytest.raises(ValueError, match="class_rule"):
        PostProcessor(class_rule="vote")
    # a 3-class head maps onto the evaluated classes
    out3 = _outputs(boxes, [0.9, 0.8], [1, 2], ncls=len(EVAL_CLASSES))
    assert list(postprocess(out3)[0]["labels"]) == ["Pedestrian", "Cyclist"]
    with pytest.raises(ValueError, match="class_names"):
        postprocess(_outputs(boxes, [0.9, 0.8], [1, 2], ncls=5))
    # empty result keeps the types
    empty = postprocess(_outputs(boxes, [0.01, 0.02], [0, 2]))[0]
    assert empty["boxes"].shape == (0, 7) and len(empty["labels"]) == 0


@pytest.mark.parametrize("text,cls", [
    ("The white car parked on the right side", "Car"),
    ("the vehicle driving towards us", "Car"),
    ("A sedan about 20 meters ahead", "Car"),
    ("the person standing next to the parked car", "Pedestrian"),
    ("Pedestrians crossing the street", "Pedestrian"),
    ("a walker on the sidewalk", "Pedestrian"),
    ("the woman with a red coat", "Pedestrian"),
    ("the cyclist overtaking the car on the left", "Cyclist"),
    ("a bike rider moving fast", "Cyclist"),
    ("the man riding a bicycle behind the truck", "Cyclist"),
    ("people riding bicycles in the bike lane", "Cyclist"),
    ("the person on a bike", "rider"),
    ("the riders next to the cyclist", "rider"),
    ("At the pedestrian crossing ahead, the white car", "Car"),
    ("the truck unloading", "truck"),
    ("the parked bicycle near the cars", "bicycle"),
    ("a motorcyclist", "motor"),
    ("the fastest moving object in the scene", None),
    ("the moving object in the bike lane on the left", None),
    ("", None),
])
def test_class_from_prompt(text, cls):
    assert class_from_prompt(text) == cls


def test_batch_of_two_and_single_layer_input():
    b1 = _outputs([CAR], [0.9], [0], Ld=1)
    b2 = _outputs([[15.0, 3.0, -0.5, 0.7, 0.6, 1.7, 0.0]], [0.8], [1], Ld=1)
    both = {k: torch.cat([b1[k], b2[k]], 1) for k in b1}
    res = postprocess(both)
    assert [list(r["labels"]) for r in res] == [["Car"], ["Pedestrian"]]
    single = {k: v[0] for k, v in both.items()}  # (B, Nq, ...) without the layer axis
    res2 = postprocess(single)
    assert torch.allclose(res2[1]["boxes"], res[1]["boxes"])
    assert isinstance(res[0]["labels"], np.ndarray)
    assert res[0]["boxes"].dtype == torch.float32 and not res[0]["boxes"].requires_grad
    assert math.isclose(res[0]["scores"][0].item(), 0.9, abs_tol=1e-5)
