"""Grounding loss of TSFormer (paper Eq. 20-22).

For each decoder layer ``l`` the queries are matched to the referred boxes by the Hungarian
matcher (Eq. 18-19, a *separate* matching per layer), then (Eq. 20)::

    L_ground = sum_j [ L_ce(a_sigma(j), 1) + w_l1 ||s_sigma(j) - s_j||_1 + w_iou (1 - GIoU3D) ]
             + sum_{i unmatched} L_ce(a_i, 0)
    L_aux    = sum_{l=1}^{L-1} L_ground^(l)                                   (Eq. 21)
    L_total  = L_ground^(L) + lambda_aux * L_aux                              (Eq. 22)

Choices where the paper is silent (all constructor options):

* ``L_ce`` is binary cross-entropy on the referring logit (``cls_loss="bce"``, the paper's
  "cross-entropy"), weighted by ``w_cls``; ``cls_loss="focal"`` gives the sigmoid focal loss
  of FUTR3D (alpha 0.25, gamma 2) instead.
* Normalisation: every sum is divided by the number of referred boxes in the batch
  (at least 1), as DETR does; the paper writes plain sums.  So the negatives' BCE is a
  sum over all unmatched queries per target, not a mean over queries.  ``num_targets`` may
  be passed to the call (e.g. averaged over DDP workers by the engine).
* An auxiliary class cross-entropy on the matched queries (``w_class``, 0 disables) trains
  the optional class head ``class_logits`` used to label boxes for the per-class VoD AP;
  it is applied on every layer (like the other terms) and averaged over the matched queries.
* ``lambda_aux`` (default 1, DETR's convention) weights the intermediate layers.

Inputs (docs/interfaces.md): ``outputs["logits"] (Ld, B, Nq)``, ``outputs["boxes"]
(Ld, B, Nq, 8)``, optional ``outputs["class_logits"] (Ld, B, Nq, Ncls)``; ``targets`` a list of
B dicts with ``"boxes" (M, 7)`` LiDAR boxes and ``"labels" (M,)`` int64 class indices.

Returned dict: ``total``, ``ground`` (last layer), ``aux`` (unweighted sum over the
intermediate layers), the last layer's parts ``cls``, ``l1``, ``giou``, ``class`` (weighted),
the parts of intermediate layer ``k`` (0-based) as ``cls_aux{k}``, ``l1_aux{k}``,
``giou_aux{k}``, ``class_aux{k}``, and ``num_targets``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .box_coder import decode_boxes, encode_boxes
from .iou3d import giou3d
from .matcher import HungarianMatcher

__all__ = ["GroundingCriterion", "sigmoid_focal_loss"]


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.25,
                       gamma: float = 2.0) -> torch.Tensor:
    """Element-wise sigmoid focal loss (no reduction)."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t).pow(gamma)
    if alpha >= 0:
        loss = loss * (alpha * target + (1 - alpha) * (1 - target))
    return loss


class GroundingCriterion(torch.nn.Module):
    """Eq. 20-22 with per-layer Hungarian matching; see the module docstring."""

    def __init__(self, w_cls: float = 1.0, w_l1: float = 0.25, w_iou: float = 1.0,
                 lambda_aux: float = 1.0, w_class: float = 1.0, cls_loss: str = "bce",
                 focal_alpha: float = 0.25, focal_gamma: float = 2.0,
                 matcher: HungarianMatcher | None = None, giou_enclosing: str = "min_rect"):
        super().__init__()
        if cls_loss not in ("bce", "focal"):
            raise ValueError(f"GroundingCriterion: cls_loss must be 'bce' or 'focal', "
                             f"got {cls_loss!r}")
        self.w_cls, self.w_l1, self.w_iou = w_cls, w_l1, w_iou
        self.lambda_aux, self.w_class = lambda_aux, w_class
        self.cls_loss, self.focal_alpha, self.focal_gamma = cls_loss, focal_alpha, focal_gamma
        self.giou_enclosing = giou_enclosing
        # the matching cost uses the same weights as the loss (Eq. 19 vs Eq. 20)
        self.matcher = matcher or HungarianMatcher(
            w_cls=w_cls, w_l1=w_l1, w_iou=w_iou,
            cls_cost="focal" if cls_loss == "focal" else "score",
            focal_alpha=focal_alpha, focal_gamma=focal_gamma)

    def forward(self, outputs: dict, targets, num_targets: float | None = None) -> dict:
        logits, codes = outputs["logits"], outputs["boxes"]
        class_logits = outputs.get("class_logits")
        if logits.dim() == 2:  # a single layer given as (B, Nq)
            logits, codes = logits[None], codes[None]
            class_logits = None if class_logits is None else class_logits[None]
        if logits.dim() != 3 or codes.shape[:3] != logits.shape or codes.shape[-1] != 8:
            raise ValueError(f"GroundingCriterion: expected logits (Ld, B, Nq) and boxes "
                             f"(Ld, B, Nq, 8), got {tuple(logits.shape)} and "
                             f"{tuple(codes.shape)}")
        Ld, B, Nq = logits.shape
        if len(targets) != B:
            raise ValueError(f"GroundingCriterion: {len(targets)} targets for a batch of {B}")
        device = logits.device
        tboxes = [torch.as_tensor(t["boxes"], device=device).reshape(-1, 7).to(codes.dtype)
                  for t in targets]
        if num_targets is None:
            num_targets = sum(int(b.shape[0]) for b in tboxes)
        num_targets = max(float(num_targets), 1.0)

        # separate Hungarian matching per layer (Eq. 18-19, 21), one batched cost
        indices = self.matcher.match_layers(logits.detach(), codes.detach(), targets)
        li, bi, qi = [], [], []
        for l, row in enumerate(indices):
            for b, (q, t) in enumerate(row):
                li.append(torch.full_like(q, l)), bi.append(torch.full_like(q, b))
                qi.append(q)
        li, bi, qi = (torch.cat(x).to(device) for x in (li, bi, qi))
        tgt_boxes = torch.cat([tboxes[b][t.to(device)] for row in indices
                               for b, (_, t) in enumerate(row)]) if li.numel() \
            else codes.new_zeros(0, 7)                                          # (K, 7)

        def per_layer(values):  # (K,) -> (Ld,) sums over each layer's matched pairs
            return torch.zeros(Ld, device=device, dtype=values.dtype).index_add(0, li, values)

        parts = {}
        # referring score: matched -> 1, unmatched -> 0 (Eq. 20 first and last sums)
        target = torch.zeros_like(logits)                                      # (Ld, B, Nq)
        target[li, bi, qi] = 1.0
        if self.cls_loss == "bce":
            ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        else:
            ce = sigmoid_focal_loss(logits, target, self.focal_alpha, self.focal_gamma)
        parts["cls"] = self.w_cls * ce.sum((1, 2)) / num_targets                # (Ld,)

        # box terms on matched queries only
        if li.numel():
            matched = codes[li, bi, qi]                                        # (K, 8)
            l1 = (matched - encode_boxes(tgt_boxes)).abs().sum(-1)             # (K,)
            giou = giou3d(decode_boxes(matched), tgt_boxes, aligned=True,
                          enclosing=self.giou_enclosing)                       # (K,)
            parts["l1"] = self.w_l1 * per_layer(l1) / num_targets
            parts["giou"] = self.w_iou * per_layer(1.0 - giou) / num_targets
        else:  # no referred box in the batch: zero, still connected to the graph
            zero = codes.sum() * 0.0
            parts["l1"] = zero.expand(Ld)
            parts["giou"] = zero.expand(Ld)

        # auxiliary class head: cross-entropy of the matched queries, mean per layer
        if class_logits is not None and self.w_class > 0:
            if any("labels" not in t for t in targets):
                raise ValueError("GroundingCriterion: class_logits given but a target has no "
                                 "'labels' (set w_class=0 to train without the class head)")
            labels = [torch.as_tensor(t["labels"], device=device).reshape(-1).long()
                      for t in targets]
            ncls = class_logits.shape[-1]
            for b, lab in enumerate(labels):
                if lab.numel() != tboxes[b].shape[0]:
                    raise ValueError(f"GroundingCriterion: sample {b} has {lab.numel()} labels "
                                     f"for {tboxes[b].shape[0]} boxes")
                if lab.numel() and (lab.min() < 0 or lab.max() >= ncls):
                    raise ValueError(f"GroundingCriterion: target label out of range for "
                                     f"{ncls} classes in sample {b}: {lab.tolist()}")
            if li.numel():
                lab = torch.cat([labels[b][t.to(device)] for row in indices
                                 for b, (_, t) in enumerate(row)])
                ce_c = F.cross_entropy(class_logits[li, bi, qi], lab, reduction="none")
                n = torch.zeros(Ld, device=device).index_add(0, li, torch.ones_like(ce_c))
                parts["class"] = self.w_class * per_layer(ce_c) / n.clamp_min(1)
            else:
                parts["class"] = (class_logits.sum() * 0.0).expand(Ld)

        # Eq. 20 per layer, Eq. 21-22 over layers
        ground = sum(parts.values())                                           # (Ld,)
        out = {}
        for k, v in parts.items():
            out[k] = v[-1]
            out.update({f"{k}_aux{l}": v[l] for l in range(Ld - 1)})
        out["ground"] = ground[-1]
        out["aux"] = ground[:-1].sum()
        out["total"] = out["ground"] + self.lambda_aux * out["aux"]
        out["num_targets"] = torch.tensor(num_targets)
        return out
