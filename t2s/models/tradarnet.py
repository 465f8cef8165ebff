"""T-RadarNet's text fusion (Talk2Radar, Guan et al., ICRA 2025): Gated Graph Fusion on the
radar BEV maps (``model.text_fpn = gated_graph``; with ``model.head = centerpoint`` on R5 it is
the paper's "T-RadarNet, R5, CLIP" row, preset configs/baselines/tradarnet.yaml).

The Talk2Radar paper names two parts: a Deformable-FPN for the irregular radar point cloud and
a Gated Graph Fusion (GGF) that fuses radar and text features, before a CenterPoint-style
centre head; its release injects the text into the BEV features by cross-attention (BEV
cells as queries, text tokens as keys/values, REFERENCE.md section 3).  Here, per map
``X (B, C, H, W)`` of every present modality, with text tokens ``T`` and their masked mean
``t``::

    A  = MHA(q = X, k = T, v = T)                       text into every cell
    Y  = X + A
    G  = MRConv(Y) over a k-NN graph in feature space   graph aggregation (Vision GNN's
         = W [y_i ; max_{j in N(i)} y_j - y_i]          max-relative graph convolution)
    g  = sigmoid(W_g [x_i ; t])                         the text gate, per cell and channel
    X' = LN(X + g * G)

The graph's neighbours of a cell are its ``k`` nearest (Euclidean, on the text-attended
features) among the cells of the map average-pooled to at most ``graph_cells`` cells (Vision
GNN's spatial reduction of the keys), so the graph costs ``HW x graph_cells`` distances.

==============================================  ==========================================
follows T-RadarNet (as its paper describes it)  deviates / unsure (written down)
==============================================  ==========================================
text fused into the radar BEV features before   the exact layer order, widths and
a centre head; gated fusion of graph-           normalisation of GGF are our reading: the
aggregated features; cross-attention of BEV     paper describes GGF in words and a figure;
cells to the text tokens (its release)          here CA -> max-relative graph conv -> gate
                                                from [cell; mean text] -> residual + LN
graph over BEV cells, neighbours by feature     k = 9 neighbours (Vision GNN's default) among
similarity (dynamic graph)                      keys pooled to <= 1024 cells (cost bound)
Deformable-FPN neck for the irregular radar     not built: the paper's fairness rule keeps
points                                          TSFormer's radar encoder (and deformable
                                                convolutions would need a compiled op)
ALBERT text encoder, 30 tokens                  the run's text encoder (CLIP in the paper's
                                                table, ``small`` on CPU)
CenterPoint-style head                          t2s.models.heads_bev, as CenterPoint's row
==============================================  ==========================================

Pure PyTorch; nothing compiled.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .fusion import safe_key_padding
from .text import masked_mean
from .text_fpn import TEXT_FPNS

__all__ = ["GatedGraphFusion", "GatedGraphFPN", "GRAPH_K", "GRAPH_CELLS"]

GRAPH_K = 9            # neighbours per cell (Vision GNN's default)
GRAPH_CELLS = 1024     # at most this many key cells for the k-NN graph


def knn_max(y: torch.Tensor, keys: torch.Tensor, k: int) -> torch.Tensor:
    """For each row of ``y (B, N, C)`` the channel-wise maximum over its ``k`` nearest rows of
    ``keys (B, S, C)`` (Euclidean) -> (B, N, C).  The neighbour indices carry no gradient (a
    dynamic graph); the maximum does."""
    k = min(k, keys.shape[1])
    with torch.no_grad():
        d = torch.cdist(y, keys)                                          # (B, N, S)
        idx = d.topk(k, dim=-1, largest=False).indices                    # (B, N, k)
    b, n, c = y.shape
    flat = idx.reshape(b, n * k, 1).expand(-1, -1, c)
    nb = keys.gather(1, flat).reshape(b, n, k, c)                         # (B, N, k, C)
    return nb.amax(2)


class GatedGraphFusion(nn.Module):
    """GGF on one map: ``forward(x (B, C, H, W), tokens (B, Lt, C), pad_mask) -> (B, C, H, W)``
    (module docstring)."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, k: int = GRAPH_K,
                 graph_cells: int = GRAPH_CELLS):
        super().__init__()
        self.k, self.graph_cells = int(k), int(graph_cells)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.mrconv = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.GELU(),
                                    nn.Linear(dim, dim))
        self.gate = nn.Linear(2 * dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)

    def keys(self, y: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """(B, HW, C) cells -> (B, S, C) key cells, average-pooled to S <= graph_cells."""
        r = max(1, math.ceil(math.sqrt(h * w / self.graph_cells)))
        if r == 1:
            return y
        b, _, c = y.shape
        grid = y.transpose(1, 2).reshape(b, c, h, w)
        return F.avg_pool2d(grid, r, r, ceil_mode=True).flatten(2).transpose(1, 2)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor, pad_mask=None) -> torch.Tensor:
        b, c, h, w = x.shape
        q = x.flatten(2).transpose(1, 2)                                   # (B, HW, C)
        pad = safe_key_padding(pad_mask)
        a = self.attn(q, tokens, tokens, key_padding_mask=pad, need_weights=False)[0]
        y = q + self.drop(a)                                               # text in every cell
        rel = knn_max(y, self.keys(y, h, w), self.k) - y                   # max_j y_j - y_i
        g_feat = self.mrconv(torch.cat([y, rel], -1))                      # (B, HW, C)
        t = masked_mean(tokens, pad)[:, None, :].expand(-1, q.shape[1], -1)
        gate = torch.sigmoid(self.gate(torch.cat([q, t], -1)))            # (B, HW, C)
        out = self.norm(q + self.drop(gate * g_feat))
        return out.transpose(1, 2).reshape(b, c, h, w)


@TEXT_FPNS.register("gated_graph")
class GatedGraphFPN(nn.Module):
    """One :class:`GatedGraphFusion` per level of every modality of ``levels``; the interface
    of :class:`t2s.models.text_fpn.TextFPNCrossAttention`."""

    def __init__(self, levels: dict, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleDict({
            m: nn.ModuleList(GatedGraphFusion(dim, heads, dropout) for _ in range(int(n)))
            for m, n in levels.items()})

    def forward(self, feats: dict, text) -> dict:
        out, built = {}, {m: len(v) for m, v in self.layers.items()}
        for m, maps in feats.items():
            if built.get(m) != len(maps):
                raise ValueError(f"text_fpn gated_graph: built for {built} (maps per modality), "
                                 f"got {m} with {len(maps)} maps")
            out[m] = [layer(x, text.tokens, text.pad_mask)
                      for layer, x in zip(self.layers[m], maps)]
        return out
