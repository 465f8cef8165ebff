"""Prediction heads of the grounding decoder (one set per decoder layer).

* referring branch f_cls (Eq. for alpha_i): one logit per query, bias initialised for a prior
  probability of 0.01;
* box branch f_box: 8 numbers relative to the query's reference point,
  ``[dx, dy, dz, log w, log h, log l, sin, cos]`` with (dx, dy, dz) added in inverse-sigmoid
  space of the normalised reference point (:func:`decode_relative`); last layer zero-initialised
  but for the cos entry's bias, 1 with ``box_init="unit_cos"`` (the default), so a fresh model
  predicts its reference points with 1 m cubes at yaw 0 whose (sin, cos) has unit length: the
  angle's gradient is defined and moderate from the first step (with ``"zero"``, the earlier
  start, (sin, cos) = (0, 0) and atan2 has no direction to give);
* auxiliary class branch: logits over ``num_classes`` (the VoD classes), trained on matched
  queries by the criterion; it gives kept boxes a class for the per-class VoD AP
  (``ModelConfig.class_rule = "head"``).

``HEADS`` (``ModelConfig.head``) is the registry of the detection heads a model can end in,
each a :class:`HeadSpec` (how to build the model, its criterion and what it asks of the
config): ``detr`` (TSFormer's grounding decoder with these heads, t2s.models.tsformer),
``centerpoint`` (a BEV centre-heatmap head, t2s.models.heads_bev), and the baselines that end
in it, ``bevfusion`` (t2s.models.bevfusion) and ``bevformer`` (t2s.models.bevformer), and
``mono3dvg`` (Mono3DVG-TR's monocular grounding transformer, t2s.models.mono3dvg) and ``tsp3d``
(TSP3D's text-guided pruning of the LiDAR cells, t2s.models.tsp3d).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from .registry import Registry


@dataclass(frozen=True)
class HeadSpec:
    """One entry of ``HEADS``: ``model(model_cfg, text_encoder) -> nn.Module`` (the whole
    model, with the output layout of docs/interfaces.md), ``criterion(run_cfg) -> nn.Module``
    (``criterion(outputs, targets, num_targets=None) -> dict`` with ``total``) and
    ``check(model_cfg)``, raising a one-line ValueError for a config the head cannot take."""
    model: Callable
    criterion: Callable
    check: Callable = lambda cfg: None


HEADS = Registry("head")   # detr | centerpoint | bevfusion | bevformer | mono3dvg | tsp3d


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """log(x / (1 - x)) with x clamped to [0, 1] and both terms to >= eps."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


def prior_bias(prior: float = 0.01) -> float:
    return -math.log((1.0 - prior) / prior)


def _mlp(dim: int, out: int, hidden_layers: int = 2, norm: bool = False) -> nn.Sequential:
    layers = []
    for _ in range(hidden_layers):
        layers += [nn.Linear(dim, dim)] + ([nn.LayerNorm(dim)] if norm else []) + \
                  [nn.ReLU(inplace=True)]
    layers.append(nn.Linear(dim, out))
    return nn.Sequential(*layers)


class LayerHeads(nn.Module):
    """The three branches for one decoder layer: ``query (B, Nq, C)`` -> logit (B, Nq),
    raw box (B, Nq, 8), class logits (B, Nq, Ncls)."""

    def __init__(self, dim: int, num_classes: int, prior: float = 0.01,
                 box_init: str = "unit_cos"):
        super().__init__()
        self.ref = _mlp(dim, 1, norm=True)
        self.box = _mlp(dim, 8)
        self.cls = _mlp(dim, num_classes, norm=True)
        nn.init.constant_(self.ref[-1].bias, prior_bias(prior))
        nn.init.constant_(self.cls[-1].bias, prior_bias(prior))
        nn.init.zeros_(self.box[-1].weight)
        nn.init.zeros_(self.box[-1].bias)
        if box_init == "unit_cos":
            nn.init.constant_(self.box[-1].bias[7:8], 1.0)                  # (sin, cos) = (0, 1)
        elif box_init != "zero":
            raise ValueError(f"box_init must be 'unit_cos' or 'zero', got {box_init!r}")

    def forward(self, query):
        return self.ref(query).squeeze(-1), self.box(query), self.cls(query)


def decode_relative(raw: torch.Tensor, ref: torch.Tensor, pc_range: torch.Tensor):
    """Raw box head output relative to the reference point -> (box code (..., 8) with the centre
    in metres, new normalised centre (..., 3) in [0, 1])."""
    centre = torch.sigmoid(inverse_sigmoid(ref) + raw[..., :3])             # (..., 3) in [0, 1]
    lo, hi = pc_range[:3].to(raw), pc_range[3:].to(raw)
    metres = centre * (hi - lo) + lo
    return torch.cat([metres, raw[..., 3:]], -1), centre


class GroundingHeads(nn.Module):
    """One :class:`LayerHeads` per decoder layer (FUTR3D with box refinement: not shared)."""

    def __init__(self, dim: int, num_layers: int, num_classes: int, prior: float = 0.01,
                 box_init: str = "unit_cos"):
        super().__init__()
        self.layers = nn.ModuleList(LayerHeads(dim, num_classes, prior, box_init)
                                    for _ in range(num_layers))

    def forward(self, layer: int, query):
        return self.layers[layer](query)
