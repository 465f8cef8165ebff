"""TSFormer, its ablation variants and the paper's baselines (pure PyTorch).

``build(cfg)`` is the one way from a run's config to the parts: the model
(:func:`t2s.models.tsformer.build_model`: the head of ``model.head`` from ``HEADS``,
t2s.models.heads, every swappable part from its registry, t2s.models.registry), the
criterion of that head (TSFormer's :func:`t2s.models.losses.build_criterion`, CenterPoint's
:class:`t2s.models.heads_bev.CenterPointCriterion`) and the post-processor
(:func:`t2s.models.postprocess.build_postprocessor`).
"""
from __future__ import annotations

from torch import nn

from .heads import HEADS
from .losses import GroundingCriterion, build_criterion
from .postprocess import PostProcessor, build_postprocessor
from .tsformer import TSFormer, build_model

__all__ = ["build", "build_model", "build_criterion", "build_postprocessor", "HEADS"]


def build(cfg) -> tuple[nn.Module, nn.Module, PostProcessor]:
    """``(model, criterion, postprocessor)`` of a :class:`t2s.config.Config`: the model of
    ``cfg.model``, the criterion of its head (``model.head``; TSFormer's from
    ``cfg.train.loss`` and ``cfg.train.heatmap_weight``), the post-processor of ``cfg.eval``
    (with the model's point range and class rule).  The model is built first, so a seed set
    before the call fixes its parameters."""
    model = build_model(cfg.model)
    criterion = HEADS.get(cfg.model.head).criterion(cfg)
    return model, criterion, build_postprocessor(cfg)
