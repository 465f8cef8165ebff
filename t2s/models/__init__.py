"""TSFormer and its ablation variants (pure PyTorch).

``build(cfg)`` is the one way from a run's config to the parts: the model
(:func:`t2s.models.tsformer.build_model`, every swappable part from its registry,
t2s.models.registry), the criterion (:func:`t2s.models.losses.build_criterion`) and the
post-processor (:func:`t2s.models.postprocess.build_postprocessor`).
"""
from __future__ import annotations

from .losses import GroundingCriterion, build_criterion
from .postprocess import PostProcessor, build_postprocessor
from .tsformer import TSFormer, build_model

__all__ = ["build", "build_model", "build_criterion", "build_postprocessor"]


def build(cfg) -> tuple[TSFormer, GroundingCriterion, PostProcessor]:
    """``(model, criterion, postprocessor)`` of a :class:`t2s.config.Config`: the model of
    ``cfg.model``, the criterion of ``cfg.train.loss`` and ``cfg.train.heatmap_weight``, the
    post-processor of ``cfg.eval`` (with the model's point range and class rule).  The model
    is built first, so a seed set before the call fixes its parameters."""
    model = build_model(cfg.model)
    criterion = build_criterion(cfg.train.loss, heatmap_weight=cfg.train.heatmap_weight)
    return model, criterion, build_postprocessor(cfg)
