"""Fusion of the per-modality sampled features: SPMA (the paper's) and the ablation baselines.

Every fusion is built for the configured modalities and called with any non-empty subset::

    fusion(outs {modality: O_m (B, Nq, C)}, text, query (B, Nq, C)) -> F (B, Nq, C), info

``text`` carries ``tokens`` (B, Lt, C), ``pad_mask`` (B, Lt, True = padding) and ``global_``
(B, C).  ``info["gates"]`` is (B, M) over the *configured* modalities (0 for absent ones) where
the fusion has modality weights, else ``None``.  The decoder adds the residual and the norm
(``q = LN(q + dropout(F))``), for every fusion alike.

Modality dropout at inference: a modality missing from ``outs`` is excluded and every fusion
renormalises over the present ones -- softmax gates over the present modalities only; fixed
sums/concatenations scale the present features by M / |present| (the inverted-dropout rule),
so a full set gives exactly the trained computation.

Registered in ``FUSIONS`` (t2s.models.registry) and chosen by name (``model.fusion``):
``spma``, ``sum``, ``concat_mlp``, ``cross_attention``, ``gmu``, ``se``.  SPMA's options are
fields of the model config, passed to :class:`SPMA` under the same names: ``gate``
(sample | uniform | per_query), ``topk`` (0 = off), ``topk_mode`` (exclude | literal),
``text_ca`` and ``text_ca_residual``.  The fusion string holds only the name; the spelling
``spma:gate=uniform`` of earlier versions is an error naming the fields to set instead.

Per-sample modality drops (training-time modality dropout, ``train.modality_dropout``):
:func:`fuse` calls a fusion on each group of samples that share their present modalities, so
every sample is fused exactly as ``model(batch, drop=...)`` would fuse it alone.
"""
from __future__ import annotations

from types import SimpleNamespace

import torch
from torch import nn

from .registry import Registry
from .text import masked_mean

FUSIONS = Registry("fusion")
GATES = ("sample", "uniform", "per_query")
TOPK_MODES = ("exclude", "literal", "straight_through")
SPMA_OPTIONS = ("gate", "topk", "topk_mode", "text_ca", "text_ca_residual")


def _present(outs: dict, modalities: tuple) -> list[str]:
    unknown = [m for m in outs if m not in modalities]
    if unknown:
        raise ValueError(f"fusion built for {modalities} got features of {unknown}")
    present = [m for m in modalities if m in outs]
    if not present:
        raise ValueError("fusion needs at least one modality's features")
    return present


def _stack_full(outs: dict, modalities: tuple, like: torch.Tensor) -> torch.Tensor:
    """(B, Nq, M, C) over the configured modalities, zeros for absent ones."""
    return torch.stack([outs[m] if m in outs else torch.zeros_like(like) for m in modalities], 2)


def _present_mask(outs: dict, modalities: tuple, device) -> torch.Tensor:
    return torch.tensor([m in outs for m in modalities], device=device)   # (M,) bool


def safe_key_padding(pad_mask: torch.Tensor | None) -> torch.Tensor | None:
    """A row with every token padded would make attention NaN: let it see its first token."""
    if pad_mask is None:
        return None
    full = pad_mask.all(1)
    if full.any():
        pad_mask = pad_mask.clone()
        pad_mask[full, 0] = False
    return pad_mask


class FFN(nn.Module):
    def __init__(self, dim, hidden, dropout):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True),
                                 nn.Dropout(dropout), nn.Linear(hidden, dim))

    def forward(self, x):
        return self.net(x)


class _Fusion(nn.Module):
    def __init__(self, modalities, dim, heads, ffn, dropout):
        super().__init__()
        self.modalities = tuple(modalities)
        if not self.modalities:
            raise ValueError("a fusion needs at least one configured modality")


@FUSIONS.register("spma", options=SPMA_OPTIONS)
class SPMA(_Fusion):
    """Sparse-Preserving Modality Arbiter (Eq. 8-17).

    t_g = phi_g(mean_l T_l)             Eq. 8  mean over the valid tokens only (pad mask)
    z = eta_g(t_g)                      Eq. 9  Linear - ReLU - LayerNorm - Linear -> (B, M)
    z' = z * m_topk                     Eq. 10 (``topk_mode``, below)
    alpha = Softmax_M(z')               Eq. 11
    F_s = sum_m alpha_m O_m             Eq. 12
    F_c = MHA(Q=F_s, K=T, V=T)          Eq. 13-15 (pad mask respected)
    Y = LN(F_c); F = LN(Y + FFN(Y))     Eq. 16-17

    Choices where the paper is open:

    * ``topk_mode="exclude"`` (default): logits outside the Top-K get -inf, so exactly K
      modalities receive weight.  ``"literal"`` is the paper's z' = z * m: masked logits
      become 0 and still take part in the softmax, so a "dropped" modality keeps the weight
      exp(0) / sum -- more than a kept modality with a negative logit.  That form neither
      sparsifies nor lets the gate learn about masked modalities (their gradient is 0); we keep
      it as an option for the ablation, and default to the form that does what the text says.
      ``"straight_through"``: the weights of ``exclude`` in the forward pass, the gradient of
      the dense softmax over the present modalities in the backward pass, so an excluded
      modality's logit still learns and Top-K cannot lock it out.
    * Dense warm-up (``model.topk_warmup_steps``): while :attr:`dense_topk` is set (by
      :func:`set_topk_warmup`, which the trainer calls before each of the first steps), a
      module in training mode skips the Top-K and uses the dense softmax, so every gate logit
      gets a gradient before the mask starts to pick; evaluation always applies the Top-K.
    * ``text_ca_residual=True`` (default): F_c = F_s + MHA(F_s, T, T), the usual attention
      sub-layer.  Read letter by letter, Eq. 15 has no residual, and the sampled sensor
      features would then reach the output only through the attention weights over the
      prompt's tokens (F_c is a mix of text values); ``text_ca_residual=False`` gives that
      letter.
    * ``gate="per_query"``: z = eta_g(t_g + W q) per query (B, Nq, M); ``"uniform"``:
      alpha = 1 / |present|; ``"sample"`` is Eq. 9-11.
    * Absent modalities (dropped at inference) are always excluded (-inf) before Top-K; K is
      capped at the number present.
    """

    def __init__(self, modalities, dim, heads, ffn, dropout, gate: str = "sample", topk: int = 2,
                 topk_mode: str = "exclude", text_ca: bool = True, text_ca_residual: bool = True):
        super().__init__(modalities, dim, heads, ffn, dropout)
        if gate not in GATES:
            raise ValueError(f"SPMA: gate must be one of {list(GATES)}, got {gate!r}")
        if topk_mode not in TOPK_MODES:
            raise ValueError(f"SPMA: topk_mode must be one of {list(TOPK_MODES)}, got {topk_mode!r}")
        if isinstance(topk, bool) or not isinstance(topk, int) or topk < 0:
            raise ValueError(f"SPMA: topk must be 0 (off) or a positive K, got {topk!r}")
        self.gate, self.topk, self.topk_mode = gate, topk, topk_mode
        self.dense_topk = False             # the Top-K warm-up (training mode only)
        self.text_ca, self.text_ca_residual = bool(text_ca), bool(text_ca_residual)
        if gate != "uniform":
            self.phi_g = nn.Linear(dim, dim)                                  # Eq. 8
            self.eta_g = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True),
                                       nn.LayerNorm(dim), nn.Linear(dim, len(self.modalities)))
            if gate == "per_query":
                self.query_proj = nn.Linear(dim, dim)
        if text_ca:
            self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
            self.drop = nn.Dropout(dropout)
        self.norm_y = nn.LayerNorm(dim)
        self.ffn = FFN(dim, ffn, dropout)
        self.norm_out = nn.LayerNorm(dim)

    def gate_logits(self, text, query) -> torch.Tensor:
        """z of Eq. 8-9: (B, M), or (B, Nq, M) for the per-query gate."""
        t_g = self.phi_g(masked_mean(text.tokens, text.pad_mask))            # (B, C)    Eq. 8
        if self.gate == "per_query":
            return self.eta_g(t_g[:, None, :] + self.query_proj(query))       # (B, Nq, M)
        return self.eta_g(t_g)                                               # (B, M)    Eq. 9

    def arbitrate(self, z: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """alpha of Eq. 10-11 from logits z (..., M) and the present mask (M,)."""
        neg = torch.finfo(z.dtype).min
        z = z.masked_fill(~present, neg)                                     # absent: excluded
        if not self.topk or (self.training and self.dense_topk):
            return z.softmax(-1)                                             # Eq. 11, dense
        k = min(int(self.topk), int(present.sum()))
        keep = torch.zeros_like(z, dtype=torch.bool).scatter_(
            -1, z.topk(k, dim=-1).indices, True)                             # m_topk
        if self.topk_mode == "literal":
            return torch.where(keep | ~present, z, torch.zeros_like(z)).softmax(-1)  # Eq. 10
        sparse = z.masked_fill(~keep, neg).softmax(-1)                       # Eq. 10-11
        if self.topk_mode == "straight_through":
            dense = z.softmax(-1)
            return sparse + (dense - dense.detach())                         # dense gradient
        return sparse

    def forward(self, outs, text, query):
        present_names = _present(outs, self.modalities)
        o = _stack_full(outs, self.modalities, outs[present_names[0]])       # (B, Nq, M, C)
        present = _present_mask(outs, self.modalities, o.device)
        if self.gate == "uniform":
            alpha = present.to(o) / present.sum()
            alpha = alpha.expand(o.shape[0], -1)                              # (B, M)
        else:
            alpha = self.arbitrate(self.gate_logits(text, query), present)
        a = alpha if alpha.dim() == 3 else alpha[:, None, :]                 # (B, 1|Nq, M)
        f_s = (a.unsqueeze(-1) * o).sum(2)                                   # (B, Nq, C) Eq. 12
        if self.text_ca:
            ca, _ = self.cross_attn(f_s, text.tokens, text.tokens,
                                    key_padding_mask=safe_key_padding(text.pad_mask),
                                    need_weights=False)                      # Eq. 13-15
            f_c = f_s + self.drop(ca) if self.text_ca_residual else ca
        else:
            f_c = f_s
        y = self.norm_y(f_c)                                                 # Eq. 16
        out = self.norm_out(y + self.ffn(y))                                 # Eq. 17
        gates = alpha.mean(1) if alpha.dim() == 3 else alpha
        return out, {"gates": gates, "gates_per_query": alpha if alpha.dim() == 3 else None}


@FUSIONS.register("sum")
class SumFusion(_Fusion):
    """F = sum_m O_m; with a modality dropped, M / |present| times the sum of the present ones."""

    def forward(self, outs, text, query):
        present = _present(outs, self.modalities)
        total = sum(outs[m] for m in present)
        return total * (len(self.modalities) / len(present)), {"gates": None}


@FUSIONS.register("concat_mlp")
class ConcatMLP(_Fusion):
    """FUTR3D fusion: concat over modalities, Linear-LN-ReLU-Linear-LN (the decoder adds the
    residual).  Absent modalities are zeros and present ones scaled by M / |present|."""

    def __init__(self, modalities, dim, heads, ffn, dropout):
        super().__init__(modalities, dim, heads, ffn, dropout)
        m = len(self.modalities)
        self.mlp = nn.Sequential(nn.Linear(m * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                 nn.Linear(dim, dim), nn.LayerNorm(dim))

    def forward(self, outs, text, query):
        present = _present(outs, self.modalities)
        o = _stack_full(outs, self.modalities, outs[present[0]])
        o = o * (len(self.modalities) / len(present))
        return self.mlp(o.flatten(2)), {"gates": None}


@FUSIONS.register("cross_attention")
class CrossAttentionFusion(_Fusion):
    """Vanilla cross-attention: each query attends over its M modality features (plus a learned
    modality embedding on the keys); absent modalities are masked out of the softmax."""

    def __init__(self, modalities, dim, heads, ffn, dropout):
        super().__init__(modalities, dim, heads, ffn, dropout)
        self.modality_embed = nn.Parameter(torch.zeros(len(self.modalities), dim))
        nn.init.normal_(self.modality_embed, std=0.02)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(self, outs, text, query):
        present = _present(outs, self.modalities)
        o = _stack_full(outs, self.modalities, outs[present[0]])             # (B, Nq, M, C)
        b, nq, m, c = o.shape
        keys = (o + self.modality_embed).reshape(b * nq, m, c)
        pad = (~_present_mask(outs, self.modalities, o.device)).expand(b * nq, -1)
        out, w = self.attn(query.reshape(b * nq, 1, c), keys, o.reshape(b * nq, m, c),
                           key_padding_mask=pad, need_weights=True)          # w (B*Nq, 1, M)
        return out.view(b, nq, c), {"gates": w.view(b, nq, m).mean(1)}


@FUSIONS.register("gmu")
class GMU(_Fusion):
    """Gated multimodal unit, M-way: h_m = tanh(W_m O_m), z = Softmax_M(W_z [O_1..O_M]) per
    channel, F = sum_m z_m h_m (softmax over the present modalities only)."""

    def __init__(self, modalities, dim, heads, ffn, dropout):
        super().__init__(modalities, dim, heads, ffn, dropout)
        m = len(self.modalities)
        self.hidden = nn.ModuleDict({k: nn.Linear(dim, dim) for k in self.modalities})
        self.gate = nn.Linear(m * dim, m * dim)

    def forward(self, outs, text, query):
        present = _present(outs, self.modalities)
        o = _stack_full(outs, self.modalities, outs[present[0]])             # (B, Nq, M, C)
        b, nq, m, c = o.shape
        mask = _present_mask(outs, self.modalities, o.device)
        h = torch.stack([torch.tanh(self.hidden[k](o[:, :, i])) for i, k in
                         enumerate(self.modalities)], 2)                    # (B, Nq, M, C)
        z = self.gate(o.flatten(2)).view(b, nq, m, c)
        z = z.masked_fill(~mask[:, None], torch.finfo(z.dtype).min).softmax(2)
        return (z * h).sum(2), {"gates": z.mean((1, 3))}


@FUSIONS.register("se")
class SEFusion(_Fusion):
    """SE-style gated fusion: squeeze the concatenated features over the queries, excite with
    Linear-ReLU-Linear-sigmoid into per-modality channel gates, sum the gated features
    (scaled by M / |present| when a modality is dropped)."""

    def __init__(self, modalities, dim, heads, ffn, dropout, reduction: int = 4):
        super().__init__(modalities, dim, heads, ffn, dropout)
        mc = len(self.modalities) * dim
        self.excite = nn.Sequential(nn.Linear(mc, mc // reduction), nn.ReLU(inplace=True),
                                    nn.Linear(mc // reduction, mc))

    def forward(self, outs, text, query):
        present = _present(outs, self.modalities)
        o = _stack_full(outs, self.modalities, outs[present[0]])             # (B, Nq, M, C)
        b, nq, m, c = o.shape
        g = torch.sigmoid(self.excite(o.mean(1).flatten(1))).view(b, 1, m, c)
        mask = _present_mask(outs, self.modalities, o.device).to(o).view(1, 1, m, 1)
        out = (g * o * mask).sum(2) * (m / len(present))
        return out, {"gates": (g[:, 0] * mask[:, 0]).mean(-1)}


def set_topk_warmup(model: nn.Module, step: int, warmup_steps: int) -> None:
    """SPMA's dense Top-K warm-up (``model.topk_warmup_steps``): every SPMA module of
    ``model`` uses the dense softmax while ``step < warmup_steps`` (in training mode)."""
    dense = int(step) < int(warmup_steps)
    for m in model.modules():
        if isinstance(m, SPMA):
            m.dense_topk = dense


def sample_keep(modalities, present, dropped, device=None) -> torch.Tensor | None:
    """(B, M) bool over ``modalities``: the ``present`` ones minus each sample's ``dropped``
    one (``batch["dropped"]``: a modality name or None per sample); None when no sample of
    the batch drops one of the present modalities."""
    if not dropped:
        return None
    unknown = sorted({d for d in dropped if d is not None and d not in modalities})
    if unknown:
        raise ValueError(f"batch['dropped'] names {unknown}, not among {list(modalities)}")
    if not any(d in present for d in dropped if d is not None):
        return None
    rows = [[m in present and m != d for m in modalities] for d in dropped]
    keep = torch.tensor(rows, dtype=torch.bool, device=device)
    empty = [b for b, row in enumerate(rows) if not any(row)]
    if empty:
        raise ValueError(f"batch['dropped'] removes every present modality of samples {empty}")
    return keep


def _take_text(text, rows: torch.Tensor):
    """The text features of the samples ``rows`` (tokens, pad mask, global vector)."""
    return SimpleNamespace(tokens=text.tokens[rows], global_=text.global_[rows],
                           pad_mask=None if text.pad_mask is None else text.pad_mask[rows])


def fuse(fusion: nn.Module, outs: dict, text, query: torch.Tensor, keep=None):
    """``fusion(outs, text, query)`` where ``keep`` (B, M) bool over ``fusion.modalities``
    (or None) drops modalities per sample: the samples are grouped by the modalities they keep
    and each group is fused alone, as ``drop`` would fuse it; the outputs (and gates, (B, M)
    with 0 for a dropped modality) are put back in batch order."""
    names = list(outs)
    cols = [fusion.modalities.index(m) for m in names]
    if keep is None or bool(keep[:, cols].all()):
        return fusion(outs, text, query)
    groups: dict = {}
    for b, row in enumerate(keep[:, cols].tolist()):
        groups.setdefault(tuple(m for m, k in zip(names, row) if k), []).append(b)
    if () in groups:
        raise ValueError(f"samples {groups[()]} keep none of the modalities {names}")
    parts, infos, order = [], [], []
    for kept, rows in groups.items():
        ix = torch.tensor(rows, device=query.device)
        f, info = fusion({m: outs[m][ix] for m in kept}, _take_text(text, ix), query[ix])
        parts.append(f)
        infos.append(info)
        order += rows
    inverse = torch.argsort(torch.tensor(order, device=query.device))
    info = {}
    for key in ("gates", "gates_per_query"):
        vals = [i.get(key) for i in infos]
        info[key] = None if any(v is None for v in vals) else torch.cat(vals)[inverse]
    return torch.cat(parts)[inverse], info


#: the options once written in the fusion string -> the model field that holds each now
_MOVED = {"gate": "gate", "topk": "topk", "topk_mode": "topk_mode", "text_ca": "text_ca",
          "ca_residual": "text_ca_residual", "text_ca_residual": "text_ca_residual"}


def check_fusion(spec: str) -> str:
    """The fusion name of ``model.fusion``; options written in the string (``spma:topk=off``,
    the spelling of earlier versions) raise a ValueError naming the fields to set instead."""
    name, _, rest = str(spec).partition(":")
    name = FUSIONS.entry(name.strip().lower()).name
    if not rest.strip():
        return name
    fields = []
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = (s.strip() for s in part.partition("="))
        if key not in _MOVED or name != "spma":
            raise ValueError(f"fusion {spec!r}: {key!r} is not an option of {name} (fusion "
                             f"options are model fields: {', '.join(SPMA_OPTIONS)} for spma)")
        value = value if eq else "true"
        if key == "topk" and value.lower() in ("off", "none", "false"):
            value = "0"
        elif value.lower() in ("on", "off", "yes", "no"):
            value = "true" if value.lower() in ("on", "yes") else "false"
        fields.append(f"model.{_MOVED[key]}={value}")
    raise ValueError(f"fusion {spec!r}: SPMA options are model fields, not part of the fusion "
                     f"string; write model.fusion={name} {' '.join(fields)}")


def build_fusion(name: str, modalities, dim: int, heads: int, ffn: int, dropout: float,
                 **options) -> nn.Module:
    """``build_fusion("spma", ("camera", "lidar"), 256, 8, 1024, 0.1, topk=1)``; ``options``
    are the fusion's own (``FUSIONS.options_of(name, model_cfg)`` reads them from the config)."""
    return FUSIONS.get(check_fusion(name))(modalities, dim, heads, ffn, dropout, **options)
