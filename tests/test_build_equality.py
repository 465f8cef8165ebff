"""A model built from a given config and seed keeps its parameters and outputs.

The numbers below were recorded from the code before the config-to-parts clean-up (one
registry, ``t2s.models.build``, the typed loss config, the split training loop); the
clean-up must not move them.  Per variant: a digest of the state dict's names and shapes
(checkpoints keep loading), float64 sums of every parameter and buffer, of the outputs on a
fixed batch, of the criterion's losses and of the post-processed detections.

Record anew only for a change that is meant to change what a config builds (then say so in
the commit): ``python tests/test_build_equality.py`` prints the current values.
"""
from __future__ import annotations

import hashlib
import math
import sys

import pytest
import torch

from test_baselines import make_batch as baseline_batch
from t2s.config import load_config
from t2s.models import build

#: (preset, overrides) per variant; the SPMA options as fields of the model section
VARIANTS = {
    "tiny": ("tiny", []),
    "lite": ("lite", []),
    "lite_resnet": ("lite", ["model.camera_backbone=resnet"]),
    "tiny_spma_options": ("tiny", ["model.gate=per_query", "model.topk=0",
                                   "model.text_ca_residual=false",
                                   "train.loss={cls_loss: focal, w_class: 0.0}"]),
    "tiny_spma_literal": ("tiny", ["model.topk=1", "model.topk_mode=literal",
                                   "model.text_ca=false", "model.class_rule=prompt"]),
    "tiny_once_mafs": ("tiny", ["model.layout=once", "model.sampler=mafs",
                                "model.fusion=concat_mlp", "model.query_init=learned",
                                "model.text_encoder=none", "eval.nms=circle"]),
    "tiny_lrps_flags": ("tiny", ["model.sampler=lrps:shared_projection,fixed_temperature",
                                 "model.fusion=gmu", "model.sensors=L+R3"]),
}

#: the options added with the TSFormer fixes, at the values that build the earlier model: the
#: numbers recorded before them must hold with these (the new defaults are recorded apart)
EARLIER = ["model.modality_norm=none", "model.box_init=zero", "train.loss.giou_yaw=free"]
VARIANTS = {name: (preset, overrides + EARLIER) for name, (preset, overrides) in VARIANTS.items()}
VARIANTS.update({"tiny_fixed": ("tiny", []), "lite_fixed": ("lite", [])})

SEED = 7


def make_batch(b=2, h=64, w=96, n_lidar=600, n_radar=50, seed=0):
    """The recorded batch: test_baselines' random batch at these sizes and prompts."""
    return baseline_batch(b, h, w, n_lidar, n_radar, seed,
                          prompts=("the red car on the left", "a pedestrian about 20 m ahead"))


def _sum(t) -> float:
    return float(t.detach().double().sum())


def digest(name: str) -> dict:
    """The recorded numbers of one variant (built, run once in eval mode on the fixed batch)."""
    preset, overrides = VARIANTS[name]
    # a threshold under the initial scores (prior 0.01), so that detections come out
    cfg = load_config(preset, ["eval.score_threshold=0.005"] + overrides)
    torch.manual_seed(SEED)
    model, criterion, postprocessor = build(cfg)
    model.eval()
    state = model.state_dict()
    layout = ";".join(f"{k}:{tuple(v.shape)}" for k, v in state.items())
    floats = [v for v in state.values() if v.is_floating_point()]
    batch = make_batch()
    with torch.no_grad():
        out = model(batch)
        losses = criterion(out, batch["targets"])
    dets = postprocessor(out, batch["prompts"])
    return {
        "layout": hashlib.sha256(layout.encode()).hexdigest()[:16],
        "params": sum(_sum(v) for v in floats),
        "params_sq": sum(_sum(v.double() ** 2) for v in floats),
        "params_ordered": sum((i + 1) * _sum(v) for i, v in enumerate(floats)),
        "logits": _sum(out["logits"]), "boxes": _sum(out["boxes"]),
        "class_logits": _sum(out["class_logits"]),
        "ref_points": _sum(out["ref_points"]),
        "loss_total": _sum(losses["total"]),
        "loss_keys": ",".join(sorted(losses)),
        "detections": sum(len(d["scores"]) for d in dets),
        "det_scores": sum(_sum(d["scores"]) for d in dets),
        "det_labels": hashlib.sha256(",".join(
            str(x) for d in dets for x in d["labels"]).encode()).hexdigest()[:16],
    }


RECORDED = {
    # the defaults after the TSFormer fixes (modality_norm, box_init, giou_yaw)
    'lite_fixed': {'layout': 'cfce6b96276e3c80', 'params': 417493.15811188926, 'params_sq': 32132922.902703457, 'params_ordered': 65359850.63572879, 'logits': -837.2793366909027, 'boxes': 4323.599979400635, 'class_logits': -10734.687864542007, 'ref_points': 262.6874994337559, 'loss_total': 45.292938232421875, 'loss_keys': 'aux,class,class_aux0,class_aux1,cls,cls_aux0,cls_aux1,giou,giou_aux0,giou_aux1,ground,heatmap,l1,l1_aux0,l1_aux1,num_targets,total', 'detections': 60, 'det_scores': 0.48281257366761565, 'det_labels': '46d45900dfd0babb'},
    'tiny_fixed': {'layout': 'd397f96e4a784354', 'params': 2831.0630221917586, 'params_sq': 1057794.8602645276, 'params_ordered': 425845.6249653237, 'logits': -142.8873906135559, 'boxes': 860.8000345230103, 'class_logits': -1962.7634270191193, 'ref_points': 48.50000008940697, 'loss_total': 26.507965087890625, 'loss_keys': 'aux,class,class_aux0,cls,cls_aux0,giou,giou_aux0,ground,heatmap,l1,l1_aux0,num_targets,total', 'detections': 16, 'det_scores': 0.22670692298561335, 'det_labels': '29bfb79dc6db395f'},
    'lite': {'layout': '5d5c0fb7bce3ba66', 'params': 416914.15811188926, 'params_sq': 32132343.902703457, 'params_ordered': 65059762.11326795, 'logits': -829.2384631633759, 'boxes': 4143.599979400635, 'class_logits': -10705.548055171967, 'ref_points': 262.6874994337559, 'loss_total': 45.20457077026367, 'loss_keys': 'aux,class,class_aux0,class_aux1,cls,cls_aux0,cls_aux1,giou,giou_aux0,giou_aux1,ground,heatmap,l1,l1_aux0,l1_aux1,num_targets,total', 'detections': 60, 'det_scores': 0.5045780511572957, 'det_labels': '3f2f609c1eb692cb'},
    'lite_resnet': {'layout': '4910ad48c3092f93', 'params': 5676.853439551207, 'params_sq': 1068320.9942392118, 'params_ordered': 1053218.5519618792, 'logits': -880.9569606781006, 'boxes': 6596.4001750946045, 'class_logits': -10720.691311120987, 'ref_points': 310.59375101327896, 'loss_total': 42.03506088256836, 'loss_keys': 'aux,class,class_aux0,class_aux1,cls,cls_aux0,cls_aux1,giou,giou_aux0,giou_aux1,ground,heatmap,l1,l1_aux0,l1_aux1,num_targets,total', 'detections': 11, 'det_scores': 0.0678441934287548, 'det_labels': '31a2d04f00597f9d'},
    'tiny': {'layout': '0bddb12714b12044', 'params': 2637.0630221917586, 'params_sq': 1057600.8602645276, 'params_ordered': 367855.34642906877, 'logits': -144.57234907150269, 'boxes': 828.8000345230103, 'class_logits': -1954.7806689739227, 'ref_points': 48.50000008940697, 'loss_total': 26.68509292602539, 'loss_keys': 'aux,class,class_aux0,cls,cls_aux0,giou,giou_aux0,ground,heatmap,l1,l1_aux0,num_targets,total', 'detections': 16, 'det_scores': 0.22465147450566292, 'det_labels': '8b3f05db568fab91'},
    'tiny_lrps_flags': {'layout': '17148a136d7c2ffb', 'params': 1246.778430765689, 'params_sq': 1054404.4016053984, 'params_ordered': 82368.19290420052, 'logits': -141.2142472267151, 'boxes': 764.800060749054, 'class_logits': -1886.022968530655, 'ref_points': 47.250000447034836, 'loss_total': 33.16794967651367, 'loss_keys': 'aux,class,class_aux0,cls,cls_aux0,giou,giou_aux0,ground,heatmap,l1,l1_aux0,num_targets,total', 'detections': 16, 'det_scores': 0.17795149888843298, 'det_labels': '3d1014305206acc5'},
    'tiny_once_mafs': {'layout': '47545b4c606278f2', 'params': 2079.5874827594334, 'params_sq': 6030.758850718602, 'params_ordered': 240186.5493172493, 'logits': -148.96491193771362, 'boxes': 367.3086256980896, 'class_logits': -1912.7650191783905, 'ref_points': 36.46846783161163, 'loss_total': 27.83176040649414, 'loss_keys': 'aux,class,class_aux0,cls,cls_aux0,giou,giou_aux0,ground,l1,l1_aux0,num_targets,total', 'detections': 16, 'det_scores': 0.19973924523219466, 'det_labels': 'd7d335e7ffdf9fd9'},
    'tiny_spma_literal': {'layout': '1df2a09b60d72abf', 'params': 2668.42063804785, 'params_sq': 1057471.6126044043, 'params_ordered': 377562.38406942855, 'logits': -138.36111044883728, 'boxes': 828.8000345230103, 'class_logits': -1898.537178993225, 'ref_points': 48.50000008940697, 'loss_total': 26.388870239257812, 'loss_keys': 'aux,class,class_aux0,cls,cls_aux0,giou,giou_aux0,ground,heatmap,l1,l1_aux0,num_targets,total', 'detections': 16, 'det_scores': 0.18616482662037015, 'det_labels': '5a2431d0a0178737'},
    'tiny_spma_options': {'layout': 'a1d34122a8fbc53d', 'params': 2622.189219735296, 'params_sq': 1057594.690892115, 'params_ordered': 364158.7696268825, 'logits': -151.12866115570068, 'boxes': 828.8000345230103, 'class_logits': -1888.762460231781, 'ref_points': 48.50000008940697, 'loss_total': 15.262308120727539, 'loss_keys': 'aux,cls,cls_aux0,giou,giou_aux0,ground,heatmap,l1,l1_aux0,num_targets,total', 'detections': 15, 'det_scores': 0.12277095718309283, 'det_labels': 'a8248d2f515234fc'},
}


def _close(a, b) -> bool:
    return math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-6)


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_built_model_unchanged(name):
    if name not in RECORDED:
        pytest.fail(f"no recorded numbers for {name}")
    got, want = digest(name), RECORDED[name]
    bad = [f"{k}: {got[k]!r} != recorded {want[k]!r}" for k in want
           if not (_close(got[k], want[k]) if isinstance(want[k], float) else got[k] == want[k])]
    assert not bad, f"{name}: " + "; ".join(bad)


if __name__ == "__main__":
    for n in (sys.argv[1:] or sorted(VARIANTS)):
        print(f"    {n!r}: {digest(n)!r},")
