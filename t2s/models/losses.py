"""Grounding loss of TSFormer (paper Eq. 25-27).

For each decoder layer ``l`` the queries are matched to the referred boxes by the Hungarian
matcher (Eq. 23-24, a *separate* matching per layer), then (Eq. 25)::

    L_ground = sum_j [ L_ce(a_sigma(j), 1) + w_l1 ||s_sigma(j) - s_j||_1 + w_iou (1 - GIoU3D) ]
             + sum_{i unmatched} L_ce(a_i, 0)
    L_aux    = sum_{l=1}^{L-1} L_ground^(l)                                   (Eq. 26)
    L_total  = L_ground^(L) + lambda_aux * L_aux                              (Eq. 27)

One method per term, each returning its value per layer ``(Ld,)``: :meth:`loss_cls` (the
referring score), :meth:`loss_boxes` (L1 and GIoU of the matched boxes), :meth:`loss_class`
(the auxiliary class head); :meth:`loss_heatmap` adds the heatmap query-init term the model
reports (``extras["heatmap_loss"]``, ``query_init="heatmap"``), weighted by ``heatmap_weight``,
to ``total`` (it is no part of Eq. 25-27).  :func:`build_criterion` makes the criterion from
the ``train.loss`` section (:class:`t2s.models.config.LossConfig`).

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
* The yaw in the GIoU term (``giou_yaw``, ``train.loss.giou_yaw``). The paper regresses the
  yaw as ``[sin, cos]`` by the L1 (Eq. 25) and adds a 3D GIoU of the boxes; it does not say
  that the GIoU should move the angle. Left free (``"free"``) it does, and wrongly: the GIoU
  cannot tell ``(l, w, theta)`` from ``(w, l, theta + pi/2)`` nor a heading from its reverse,
  and its gradient on ``(sin, cos)`` grows as ``1 / |(sin, cos)|`` (the head starts near the
  origin), about 760 against the L1's 0.35 at a length of 0.001: early in training the GIoU
  sets the angle, cars end up turned 90 degrees with length and width swapped, and the L1
  never pulls them back. Default ``"detach"``: the GIoU of the predicted box whose yaw is
  detached, so the GIoU trains centre and size in the predicted box's own frame and the L1
  alone trains the angle. ``"target"``: the GIoU of the predicted centre and size at the
  matched target's yaw (size learnt in the target's frame whatever the angle).

Inputs (docs/interfaces.md): ``outputs["logits"] (Ld, B, Nq)``, ``outputs["boxes"]
(Ld, B, Nq, 8)``, optional ``outputs["class_logits"] (Ld, B, Nq, Ncls)``; ``targets`` a list of
B dicts with ``"boxes" (M, 7)`` LiDAR boxes and ``"labels" (M,)`` int64 class indices.

Returned dict: ``total``, ``ground`` (last layer), ``aux`` (unweighted sum over the
intermediate layers), the last layer's parts ``cls``, ``l1``, ``giou``, ``class`` (weighted),
the parts of intermediate layer ``k`` (0-based) as ``cls_aux{k}``, ``l1_aux{k}``,
``giou_aux{k}``, ``class_aux{k}``, ``heatmap`` (weighted, when the model reports one) and
``num_targets``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .box_coder import decode_boxes, encode_boxes
from .iou3d import giou3d
from .matcher import HungarianMatcher

__all__ = ["GroundingCriterion", "build_criterion", "sigmoid_focal_loss", "giou_boxes", "GIOU_YAW"]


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


GIOU_YAW = ("detach", "target", "free")


def giou_boxes(codes: torch.Tensor, targets: torch.Tensor, yaw: str = "detach") -> torch.Tensor:
    """The predicted boxes (K, 7) the GIoU term sees, from box codes (K, 8) and the matched
    targets (K, 7): decoded, with the yaw detached (``"detach"``), replaced by the target's
    (``"target"``) or as predicted (``"free"``); see the module docstring."""
    boxes = decode_boxes(codes)                                                # (K, 7)
    if yaw == "free":
        return boxes
    angle = boxes[:, 6].detach() if yaw == "detach" else targets[:, 6].to(boxes)
    return torch.cat([boxes[:, :6], angle[:, None]], 1)


@dataclass
class Matched:
    """The matched (query, target) pairs of every layer, ``K`` in all: layer ``li``, sample
    ``bi`` and query ``qi`` (K,) of each; ``targets`` the (sample, target indices) of each
    layer and sample, in the same order."""
    li: torch.Tensor
    bi: torch.Tensor
    qi: torch.Tensor
    targets: list

    @property
    def count(self) -> int:
        return int(self.li.numel())

    def gather(self, per_sample) -> torch.Tensor:
        """The matched rows of a per-sample list (boxes (M_b, 7) or labels (M_b,)) -> (K, ...)."""
        return torch.cat([per_sample[b][t] for b, t in self.targets])


class GroundingCriterion(torch.nn.Module):
    """Eq. 25-27 with per-layer Hungarian matching; see the module docstring."""

    def __init__(self, w_cls: float = 1.0, w_l1: float = 0.25, w_iou: float = 1.0,
                 lambda_aux: float = 1.0, w_class: float = 1.0, cls_loss: str = "bce",
                 focal_alpha: float = 0.25, focal_gamma: float = 2.0,
                 matcher: HungarianMatcher | None = None, giou_enclosing: str = "min_rect",
                 heatmap_weight: float = 1.0, giou_yaw: str = "detach"):
        super().__init__()
        if cls_loss not in ("bce", "focal"):
            raise ValueError(f"GroundingCriterion: cls_loss must be 'bce' or 'focal', "
                             f"got {cls_loss!r}")
        self.w_cls, self.w_l1, self.w_iou = w_cls, w_l1, w_iou
        self.lambda_aux, self.w_class = lambda_aux, w_class
        if giou_yaw not in GIOU_YAW:
            raise ValueError(f"GroundingCriterion: giou_yaw must be one of {list(GIOU_YAW)}, "
                             f"got {giou_yaw!r}")
        self.cls_loss, self.focal_alpha, self.focal_gamma = cls_loss, focal_alpha, focal_gamma
        self.giou_yaw = giou_yaw
        self.giou_enclosing, self.heatmap_weight = giou_enclosing, heatmap_weight
        # the matching cost uses the same weights as the loss (Eq. 24 vs Eq. 25)
        self.matcher = matcher or HungarianMatcher(
            w_cls=w_cls, w_l1=w_l1, w_iou=w_iou,
            cls_cost="focal" if cls_loss == "focal" else "score",
            focal_alpha=focal_alpha, focal_gamma=focal_gamma)

    def forward(self, outputs: dict, targets, num_targets: float | None = None) -> dict:
        out, _, _, num_targets = self.set_losses(outputs, targets, num_targets)
        heatmap = self.loss_heatmap(outputs)
        if heatmap is not None:
            out["heatmap"] = heatmap
            out["total"] = out["total"] + heatmap
        out["num_targets"] = torch.tensor(num_targets)
        return out

    def set_losses(self, outputs: dict, targets, num_targets: float | None = None):
        """The set-prediction terms over every decoder layer (Eq. 25-27) -> (losses with
        ``total``, the matches, the target boxes (B lists of (Ni, 7)), the box count the sums
        are divided by)."""
        logits, codes, class_logits = self._layers(outputs)       # (Ld, B, Nq), (Ld, B, Nq, 8)
        if len(targets) != logits.shape[1]:
            raise ValueError(f"{type(self).__name__}: {len(targets)} targets for a batch of "
                             f"{logits.shape[1]}")
        tboxes = [torch.as_tensor(t["boxes"], device=logits.device).reshape(-1, 7).to(codes.dtype)
                  for t in targets]
        if num_targets is None:
            num_targets = sum(int(b.shape[0]) for b in tboxes)
        num_targets = max(float(num_targets), 1.0)
        m = self.match(logits, codes, targets)
        parts = {"cls": self.loss_cls(logits, m, num_targets),
                 **self.loss_boxes(codes, m, tboxes, num_targets)}
        if class_logits is not None and self.w_class > 0:
            parts["class"] = self.loss_class(class_logits, m, targets, tboxes)
        return self._over_layers(parts), m, tboxes, num_targets

    # -- the steps -------------------------------------------------------------------------
    @staticmethod
    def _layers(outputs: dict):
        """logits (Ld, B, Nq), box codes (Ld, B, Nq, 8), class logits or None; one layer
        given as (B, Nq) is taken as Ld = 1."""
        logits, codes = outputs["logits"], outputs["boxes"]
        class_logits = outputs.get("class_logits")
        if logits.dim() == 2:
            logits, codes = logits[None], codes[None]
            class_logits = None if class_logits is None else class_logits[None]
        if logits.dim() != 3 or codes.shape[:3] != logits.shape or codes.shape[-1] != 8:
            raise ValueError(f"GroundingCriterion: expected logits (Ld, B, Nq) and boxes "
                             f"(Ld, B, Nq, 8), got {tuple(logits.shape)} and "
                             f"{tuple(codes.shape)}")
        return logits, codes, class_logits

    def match(self, logits, codes, targets) -> Matched:
        """Separate Hungarian matching per layer (Eq. 23-24, 26), one batched cost."""
        indices = self.matcher.match_layers(logits.detach(), codes.detach(), targets)
        li, bi, qi, ti = [], [], [], []
        for l, row in enumerate(indices):
            for b, (q, t) in enumerate(row):
                li.append(torch.full_like(q, l)), bi.append(torch.full_like(q, b))
                qi.append(q)
                ti.append((b, t.to(logits.device)))
        li, bi, qi = (torch.cat(x).to(logits.device) for x in (li, bi, qi))
        return Matched(li, bi, qi, ti)

    def _per_layer(self, m: Matched, values: torch.Tensor, layers: int) -> torch.Tensor:
        """(K,) values of the matched pairs -> (Ld,) sums over each layer's pairs."""
        return torch.zeros(layers, device=values.device, dtype=values.dtype).index_add(
            0, m.li, values)

    def loss_cls(self, logits, m: Matched, num_targets: float) -> torch.Tensor:
        """Referring score per layer (Ld,): matched -> 1, unmatched -> 0 (Eq. 25's first and
        last sums), BCE or sigmoid focal loss, summed and divided by the referred boxes."""
        target = torch.zeros_like(logits)                                      # (Ld, B, Nq)
        target[m.li, m.bi, m.qi] = 1.0
        if self.cls_loss == "bce":
            ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        else:
            ce = sigmoid_focal_loss(logits, target, self.focal_alpha, self.focal_gamma)
        return self.w_cls * ce.sum((1, 2)) / num_targets

    def loss_boxes(self, codes, m: Matched, tboxes, num_targets: float) -> dict:
        """``{"l1", "giou"}`` per layer (Ld,): L1 on the box code and 1 - GIoU3D of the
        matched queries; zero (still in the graph) when no box is referred."""
        layers = codes.shape[0]
        if not m.count:
            zero = codes.sum() * 0.0
            return {"l1": zero.expand(layers), "giou": zero.expand(layers)}
        tgt = m.gather(tboxes)                                                 # (K, 7)
        matched = codes[m.li, m.bi, m.qi]                                      # (K, 8)
        l1 = (matched - encode_boxes(tgt)).abs().sum(-1)                       # (K,)
        giou = giou3d(giou_boxes(matched, tgt, self.giou_yaw), tgt, aligned=True,
                      enclosing=self.giou_enclosing)                           # (K,)
        return {"l1": self.w_l1 * self._per_layer(m, l1, layers) / num_targets,
                "giou": self.w_iou * self._per_layer(m, 1.0 - giou, layers) / num_targets}

    def loss_class(self, class_logits, m: Matched, targets, tboxes) -> torch.Tensor:
        """Auxiliary class head per layer (Ld,): cross-entropy of the matched queries, the
        mean over each layer's matched pairs."""
        if any("labels" not in t for t in targets):
            raise ValueError("GroundingCriterion: class_logits given but a target has no "
                             "'labels' (set w_class=0 to train without the class head)")
        device, ncls, layers = class_logits.device, class_logits.shape[-1], class_logits.shape[0]
        labels = [torch.as_tensor(t["labels"], device=device).reshape(-1).long() for t in targets]
        for b, lab in enumerate(labels):
            if lab.numel() != tboxes[b].shape[0]:
                raise ValueError(f"GroundingCriterion: sample {b} has {lab.numel()} labels "
                                 f"for {tboxes[b].shape[0]} boxes")
            if lab.numel() and (lab.min() < 0 or lab.max() >= ncls):
                raise ValueError(f"GroundingCriterion: target label out of range for "
                                 f"{ncls} classes in sample {b}: {lab.tolist()}")
        if not m.count:
            return (class_logits.sum() * 0.0).expand(layers)
        ce = F.cross_entropy(class_logits[m.li, m.bi, m.qi], m.gather(labels), reduction="none")
        n = torch.zeros(layers, device=device).index_add(0, m.li, torch.ones_like(ce))
        return self.w_class * self._per_layer(m, ce, layers) / n.clamp_min(1)

    def loss_heatmap(self, outputs: dict) -> torch.Tensor | None:
        """``heatmap_weight`` x the heatmap query-init loss the model reports, or None."""
        extras = outputs.get("extras") or {}
        if "heatmap_loss" not in extras or self.heatmap_weight <= 0:
            return None
        return self.heatmap_weight * extras["heatmap_loss"]

    def _over_layers(self, parts: dict) -> dict:
        """Eq. 25 per layer, Eq. 26-27 over layers; every part of the last layer and, as
        ``<part>_aux<k>``, of intermediate layer k."""
        ground = sum(parts.values())                                           # (Ld,)
        out = {}
        for k, v in parts.items():
            out[k] = v[-1]
            out.update({f"{k}_aux{l}": v[l] for l in range(v.shape[0] - 1)})
        out["ground"] = ground[-1]
        out["aux"] = ground[:-1].sum()
        out["total"] = out["ground"] + self.lambda_aux * out["aux"]
        return out


def build_criterion(loss, heatmap_weight: float = 1.0) -> GroundingCriterion:
    """The criterion of a ``train.loss`` section (:class:`t2s.models.config.LossConfig`) and
    ``train.heatmap_weight``."""
    return GroundingCriterion(w_cls=loss.w_cls, w_l1=loss.w_l1, w_iou=loss.w_iou,
                              lambda_aux=loss.lambda_aux, w_class=loss.w_class,
                              cls_loss=loss.cls_loss, focal_alpha=loss.focal_alpha,
                              focal_gamma=loss.focal_gamma, giou_enclosing=loss.giou_enclosing,
                              heatmap_weight=heatmap_weight, giou_yaw=loss.giou_yaw)
