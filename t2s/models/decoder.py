"""DETR-style grounding decoder with reference-point refinement.

Layer (post-norm, FUTR3D/DETR3D order)::

    q = LN(q + Drop(SelfAttn(q + pos, q + pos, q)))
    O = sampler(q + pos, ref, ctx)                    LRPS / MAFS / DETR3D, {m: (B, Nq, C)}
    O_m = LN_m(O_m)                                   model.modality_norm = "layer"
    q = LN(q + Drop(fusion(O, text, q)))              SPMA / sum / ...
    q = LN(q + Drop(FFN(q)))

``pos = MLP(sine(ref))`` is the positional encoding of the current reference point.  After
every layer the heads predict a box relative to the reference point; the new reference point
is the predicted centre, detached (``ref = sigmoid(inverse_sigmoid(ref) + d).detach()``).

Layout (``ModelConfig.layout``):

* ``per_layer`` (default): sampler and fusion inside every layer, as above.  The paper says
  TSFormer is built upon FUTR3D, whose modality sampler and fusion are the cross-attention of
  every decoder layer, and its ablations swap the sampler and the fusion "with all other
  settings fixed" -- which only keeps the decoder a FUTR3D decoder in this reading.  It is
  also the only reading in which reference refinement can use sensor evidence again.
* ``once``: the Method text read literally (H^0 = F_SPMA, then "a shared transformer
  decoder"): the configured sampler + fusion run once on the initial queries
  (``q = LN(q + F_SPMA)``), followed by plain layers whose cross-attention is text-free
  deformable sampling (``lrps:no_modulation``) with ``sum`` fusion.

Modality normalisation (``model.modality_norm``, a choice where the paper is silent). LRPS
samples the sensor maps as their encoders leave them (TSFormer has no text FPN to normalise
them), so the sampled features differ in scale by modality: at initialisation the camera's
EfficientNet FPN gives mean |O_m| of 15-26 against 1.4-4.4 for LiDAR and radar, and in
training it grows to about 300 while LiDAR stays below 10. Eq. 12's sum
``sum_m alpha_m O_m`` is then the camera's whatever the gates say, and the gate learns to
shut the LiDAR out. SPMA exists to keep "dense camera responses from overwhelming the sparse
yet decisive radar signal", so by default (``"layer"``) every modality's sampled features pass
a LayerNorm of their own (learned scale and shift per modality, ``LN_m``) before the fusion:
the modalities enter Eq. 12 commensurate, and the gates alone weigh them. A LayerNorm rather
than a fixed scale because the maps' magnitudes drift during training; per modality because
one shared norm over the sum would leave the drowning in place. ``"none"`` is the earlier
decoder (stored runs without the option load with it, t2s.config.LEGACY_DEFAULTS).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .fusion import FFN, fuse
from .heads import GroundingHeads, decode_relative


def sine_embed(ref: torch.Tensor, num_feats: int = 128, temperature: float = 10000.0):
    """(B, Nq, 3) in [0, 1] -> (B, Nq, 3 * num_feats) sine/cosine features of each coordinate."""
    dim_t = torch.arange(num_feats, dtype=ref.dtype, device=ref.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)
    pos = ref.unsqueeze(-1) * (2 * math.pi) / dim_t                     # (B, Nq, 3, F)
    pos = torch.stack([pos[..., 0::2].sin(), pos[..., 1::2].cos()], -1).flatten(-2)
    return pos.flatten(-2)


class CrossStage(nn.Module):
    """Sampler + fusion sub-layer: ``q = LN(q + Drop(fusion(LN_m(sampler(q + pos, ref)), text,
    q)))``; ``LN_m`` one LayerNorm per modality of ``modalities`` when ``modality_norm`` is
    ``"layer"`` (module docstring), none with ``"none"``."""

    def __init__(self, dim, dropout, sampler, fusion, modalities=(), modality_norm="none"):
        super().__init__()
        if modality_norm not in ("layer", "none"):
            raise ValueError(f"modality_norm must be 'layer' or 'none', got {modality_norm!r}")
        self.sampler, self.fusion = sampler, fusion
        self.norm, self.drop = nn.LayerNorm(dim), nn.Dropout(dropout)
        self.modality_norm = (nn.ModuleDict({m: nn.LayerNorm(dim) for m in modalities})
                              if modality_norm == "layer" else None)

    def forward(self, query, pos, ref, ctx, text):
        outs, sinfo = self.sampler(query + pos, ref, ctx)               # {m: (B, Nq, C)}
        if self.modality_norm is not None:
            # O_m = LN_m(O_m); rows the sampler left at zero (a camera query that projects
            # outside the image) stay zero rather than becoming LN_m's shift
            outs = {m: self.modality_norm[m](o) * (o != 0).any(-1, keepdim=True).to(o)
                    for m, o in outs.items()}
        fused, finfo = fuse(self.fusion, outs, text, query, getattr(ctx, "keep", None))
        return self.norm(query + self.drop(fused)), sinfo, finfo


class DecoderLayer(nn.Module):
    def __init__(self, dim, heads, ffn, dropout, sampler, fusion, modalities=(),
                 modality_norm="none"):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross = CrossStage(dim, dropout, sampler, fusion, modalities, modality_norm)
        self.ffn = FFN(dim, ffn, dropout)
        self.norm1, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.drop1, self.drop3 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, query, pos, ref, ctx, text):
        qk = query + pos
        sa = self.self_attn(qk, qk, query, need_weights=False)[0]
        query = self.norm1(query + self.drop1(sa))
        query, sinfo, finfo = self.cross(query, pos, ref, ctx, text)
        query = self.norm3(query + self.drop3(self.ffn(query)))
        return query, sinfo, finfo


class GroundingDecoder(nn.Module):
    """Stack of :class:`DecoderLayer` plus per-layer heads and reference refinement.

    ``forward(query (B, Nq, C), ref (B, Nq, 3), ctx, text)`` -> dict with ``logits``
    (Ld, B, Nq), ``boxes`` (Ld, B, Nq, 8), ``class_logits`` (Ld, B, Nq, Ncls), ``ref_points``
    (Ld, B, Nq, 3: the reference points each layer sampled around), ``sampling`` and
    ``gates`` (of the last layer that has them).
    """

    def __init__(self, layers: list, heads: GroundingHeads, dim: int, pc_range,
                 pre: CrossStage | None = None):
        super().__init__()
        self.layers = nn.ModuleList(layers)
        self.pre = pre                       # layout "once": the LRPS + SPMA stage
        self.heads = heads
        self.pos_mlp = nn.Sequential(nn.Linear(3 * (dim // 2), dim), nn.ReLU(inplace=True),
                                     nn.Linear(dim, dim))
        self.half = dim // 2
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def position(self, ref):
        return self.pos_mlp(sine_embed(ref, self.half))

    def forward(self, query, ref, ctx, text):
        logits, boxes, classes, refs = [], [], [], []
        sampling, gates, gates_q = None, None, None
        if self.pre is not None:
            query, sampling, finfo = self.pre(query, self.position(ref), ref, ctx, text)
            gates, gates_q = finfo.get("gates"), finfo.get("gates_per_query")
        for i, layer in enumerate(self.layers):
            query, sinfo, finfo = layer(query, self.position(ref), ref, ctx, text)
            if self.pre is None:
                sampling = sinfo
                if finfo.get("gates") is not None:
                    gates, gates_q = finfo["gates"], finfo.get("gates_per_query")
            logit, raw, cls = self.heads(i, query)
            box, centre = decode_relative(raw, ref, self.pc_range)
            logits.append(logit)
            boxes.append(box)
            classes.append(cls)
            refs.append(ref)
            ref = centre.detach()
        return {"logits": torch.stack(logits), "boxes": torch.stack(boxes),
                "class_logits": torch.stack(classes), "ref_points": torch.stack(refs),
                "sampling": sampling, "gates": gates, "gates_per_query": gates_q,
                "query": query}
