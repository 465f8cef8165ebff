"""Hungarian matching of queries to referred boxes (paper Eq. 23-24).

For one sample with ``Nq`` predictions and ``M`` referred ground-truth boxes the cost of
assigning query ``i`` to target ``j`` is (Eq. 24, :meth:`HungarianMatcher.cost_layers`, the
one place it is written)::

    C[i, j] = w_cls * c_cls(i) + w_l1 * || code_i - enc(g_j) ||_1 + w_iou * (1 - GIoU3D(b_i, g_j))

* ``c_cls = -alpha_hat_i`` with ``alpha_hat = sigmoid(logit)``: the paper's literal term
  (default, ``cls_cost="score"``).  Option ``cls_cost="focal"``: the focal-loss cost of
  Deformable DETR / FUTR3D, ``alpha (1-p)^gamma (-log p) - (1-alpha) p^gamma (-log(1-p))``.
* The L1 term is over the 8-number box code (``t2s.models.box_coder``: centre in metres,
  log sizes, sin/cos yaw), so the paper's "L1 on the encoded values" is the same quantity in
  cost and loss.
* ``L_GIoU^3D = 1 - GIoU3D`` (the GIoU *loss*; ``t2s.models.iou3d``, smallest enclosing BEV
  rectangle) on the decoded prediction.

``linear_sum_assignment`` (scipy) solves each sample in a Python loop over the batch (and
layers) only; the cost of all layers and samples is computed in one batched, gradient-free
call on targets padded to the largest ``M`` (padding columns are dropped before solving).  With ``M = 0``
the sample yields empty index tensors (every query is then a negative in the loss).  With
``M > Nq`` only ``Nq`` targets are matched (the rest unmatched, as scipy does).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from .box_coder import decode_boxes, encode_boxes
from .iou3d import giou3d

__all__ = ["HungarianMatcher", "focal_cost"]

# query-target pairs per chunk of the batched GIoU cost (bounds memory)
_CHUNK_PAIRS = 1 << 16


def focal_cost(logits: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Focal matching cost of a positive assignment per query: ``(Nq,) -> (Nq,)``."""
    p = logits.sigmoid()
    neg = (1 - alpha) * p.pow(gamma) * -torch.nn.functional.logsigmoid(-logits)
    pos = alpha * (1 - p).pow(gamma) * -torch.nn.functional.logsigmoid(logits)
    return pos - neg


def _padded_targets(targets, device, dtype):
    """List of B ``{"boxes": (M_b, 7)}`` -> padded boxes (B, Mmax, 7) and counts [M_b]."""
    boxes = [torch.as_tensor(t["boxes"]).reshape(-1, 7).to(device=device, dtype=dtype)
             for t in targets]
    counts = [int(b.shape[0]) for b in boxes]
    mmax = max(counts, default=0)
    pad = torch.zeros(len(boxes), mmax, 7, device=device, dtype=dtype)
    pad[..., 3:6] = 1.0  # harmless unit boxes in the padding
    for b, bx in enumerate(boxes):
        pad[b, :bx.shape[0]] = bx
    return pad, counts


@dataclass
class HungarianMatcher:
    """One-to-one assignment of queries to targets per sample (Eq. 23).

    ``__call__(logits (B, Nq), codes (B, Nq, 8), targets)`` with ``targets`` a list of B dicts
    holding ``"boxes" (M_b, 7)`` returns a list of B pairs ``(query_idx, target_idx)`` of int64
    tensors of equal length ``min(Nq, M_b)``, sorted by query index.
    :meth:`match_layers` does the same for every decoder layer ``(Ld, B, Nq)`` at once (one
    batched cost computation, then one assignment per layer and sample).
    """
    w_cls: float = 1.0
    w_l1: float = 0.25
    w_iou: float = 1.0
    cls_cost: str = "score"
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0

    def __post_init__(self):
        if self.cls_cost not in ("score", "focal"):
            raise ValueError(f"matcher: cls_cost must be 'score' or 'focal', got {self.cls_cost!r}")

    @torch.no_grad()
    def __call__(self, logits: torch.Tensor, codes: torch.Tensor, targets):
        if logits.dim() != 2:
            raise ValueError(f"matcher: expected logits (B, Nq), got {tuple(logits.shape)}")
        return self.match_layers(logits[None], codes[None], targets)[0]

    @torch.no_grad()
    def cost_layers(self, logits: torch.Tensor, codes: torch.Tensor, targets):
        """Eq. 24 for all layers and samples: (Ld, B, Nq), (Ld, B, Nq, 8) -> (Ld, B, Nq, Mmax)
        and the target counts (columns past ``M_b`` are padding; sample ``b``'s block is the
        same computed alone)."""
        logits, codes = logits.float(), codes.float()
        tgt, counts = _padded_targets(targets, codes.device, codes.dtype)   # (B, Mmax, 7)
        if self.cls_cost == "score":
            c_cls = -logits.sigmoid()                                        # (Ld, B, Nq)
        else:
            c_cls = focal_cost(logits, self.focal_alpha, self.focal_gamma)
        tcode = encode_boxes(tgt)                                            # (B, Mmax, 8)
        c_l1 = (codes[..., :, None, :] - tcode[None, :, None, :, :]).abs().sum(-1)
        boxes = decode_boxes(codes)                                          # (Ld, B, Nq, 7)
        Ld, B, Nq = logits.shape
        step = max(1, _CHUNK_PAIRS // max(1, B * Nq * tgt.shape[1]))         # layers per chunk
        c_iou = torch.cat([1.0 - giou3d(boxes[l:l + step, :, :, None, :],
                                        tgt[None, :, None, :, :], aligned=True)
                           for l in range(0, Ld, step)])                     # (Ld, B, Nq, Mmax)
        cost = self.w_cls * c_cls[..., None] + self.w_l1 * c_l1 + self.w_iou * c_iou
        return cost, counts

    @torch.no_grad()
    def match_layers(self, logits: torch.Tensor, codes: torch.Tensor, targets):
        """Separate matching per layer: list over Ld of lists over B of (query_idx, target_idx)."""
        if logits.dim() != 3 or codes.shape[:3] != logits.shape or codes.shape[-1] != 8:
            raise ValueError(f"matcher: expected logits (Ld, B, Nq) and boxes (Ld, B, Nq, 8), "
                             f"got {tuple(logits.shape)} and {tuple(codes.shape)}")
        Ld, B, Nq = logits.shape
        if len(targets) != B:
            raise ValueError(f"matcher: {len(targets)} targets for a batch of {B}")
        empty = torch.empty(0, dtype=torch.int64)
        counts = [int(torch.as_tensor(t["boxes"]).reshape(-1, 7).shape[0]) for t in targets]
        if max(counts, default=0) == 0 or Nq == 0:
            return [[(empty, empty.clone()) for _ in range(B)] for _ in range(Ld)]
        cost, counts = self.cost_layers(logits, codes, targets)
        cost = cost.cpu().numpy()
        out = []
        for l in range(Ld):
            row = []
            for b in range(B):
                c = cost[l, b, :, :counts[b]]
                if c.shape[1] == 0:
                    row.append((empty, empty.clone()))
                    continue
                if not np.isfinite(c).all():
                    raise ValueError(f"matcher: non-finite matching cost in layer {l}, sample "
                                     f"{b} (NaN/inf in predicted logits or boxes?)")
                qi, ti = linear_sum_assignment(c)
                row.append((torch.as_tensor(qi, dtype=torch.int64),
                            torch.as_tensor(ti, dtype=torch.int64)))
            out.append(row)
        return out
