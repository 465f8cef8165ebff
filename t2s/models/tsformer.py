"""TSFormer: encoders per modality, a text encoder, queries, the grounding decoder and heads.

``build_model(cfg: ModelConfig) -> TSFormer``; ``model(batch, drop=())`` returns the output
dict of docs/interfaces.md::

    logits (Ld, B, Nq), boxes (Ld, B, Nq, 8), class_logits (Ld, B, Nq, Ncls),
    ref_points (Ld, B, Nq, 3), extras {...}

``extras``: ``gates`` (B, M) fusion weights over ``model.modalities`` (0 for a dropped
modality; ``None`` for fusions without weights), ``gates_per_query`` (B, Nq, M) or None,
``sampling`` {modality: {"locations" (B, Nq, Hh, L, P, 2), "weights", "gate" (B, Nq) = G_m or
None, "visible" (B, Nq)}} of the last decoder layer (detached, for visualisation),
``modalities`` (the present ones), and with ``query_init="heatmap"``: ``heatmap`` (B, 1, H, W)
logits and ``heatmap_loss`` (a scalar, only when the batch carries ``targets``) for the
criterion to add.

Queries (``query_init="learned"``, the paper): learned content embeddings plus the projected
global text embedding ("injecting global text embeddings to initialize object queries",
LRPS figure caption), learned reference points.  ``"heatmap"``: a text-conditioned BEV
heatmap (FiLM of the BEV features by the global text vector) whose top-``Nq`` local maxima
give the reference points and whose features at those cells are added to the query content
(REFERENCE.md section 9); it is trained by a Gaussian focal loss on the referred objects'
centres.

``text_queries=False`` (the baselines): neither the content term nor the heatmap's FiLM takes
the text.  ``text_fpn="cross_attention"`` (the paper's rule for language-agnostic
baselines): every map of every present modality is attended to the text tokens
(t2s.models.text_fpn) before the heatmap and the samplers read it.  ``build_model`` builds
the model of ``model.head`` (``HEADS``): TSFormer for ``detr``, CenterPoint
(t2s.models.heads_bev) for ``centerpoint``.

``drop`` removes modalities at inference (modality dropout): their encoders do not run and
the fusion renormalises over the rest.  ``batch["dropped"]`` (one modality name or None per
sample: training-time modality dropout) removes one per sample: its features are left out of
that sample's fusion and heatmap, so each sample is computed as ``drop`` would compute it.  With ``text_encoder="none"`` every prompt is replaced
by the empty string before encoding, so the prompt cannot reach the model.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# the baselines register themselves: heads "bevformer", "bevfusion", "centerpoint", "mono3dvg",
# "tsp3d"; text FPN injections "dynamic_gated_graph" (TPCNet), "gated_graph" (T-RadarNet)
from . import bevformer, bevfusion, heads_bev, mono3dvg, tpcnet, tradarnet, tsp3d  # noqa: F401
from .config import ModelConfig
from .decoder import CrossStage, DecoderLayer, GroundingDecoder
from .encoders import build_encoders, present_modalities, run_encoders
from .fusion import FUSIONS, build_fusion, sample_keep
from .heads import HEADS, GroundingHeads, HeadSpec, inverse_sigmoid, prior_bias
from .losses import GroundingCriterion, build_criterion
from .samplers import SAMPLERS, SamplerContext, build_sampler
from .text import build_text_encoder
from .text_fpn import build_text_fpn


class HeatmapQueryInit(nn.Module):
    """Reference points from the top-k peaks of a text-conditioned BEV heatmap."""

    def __init__(self, dim: int, bev_modalities, size, num_queries: int, pc_range,
                 sigma: float = 1.0, film: bool = True):
        super().__init__()
        self.bev_modalities = tuple(bev_modalities)
        self.size, self.num_queries, self.sigma = tuple(int(s) for s in size), num_queries, sigma
        self.proj = nn.ModuleDict({m: nn.Conv2d(dim, dim, 1) for m in self.bev_modalities})
        self.film = nn.Linear(dim, 2 * dim) if film else None   # None: no text (text_queries off)
        if film:
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)
        self.head = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(dim, 1, 1))
        nn.init.constant_(self.head[-1].bias, prior_bias(0.01))
        self.content = nn.Linear(dim, dim)
        self.z = nn.Parameter(torch.zeros(1))           # shared normalised height of the refs
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def forward(self, feats: dict, text_global: torch.Tensor, keep: dict | None = None):
        """``keep`` {modality: (B,) bool}: per-sample drops (the mean of each sample's kept
        maps, as ``drop`` gives that sample alone)."""
        # proj (1x1 conv) and the resize are both linear and the resize weights of every cell
        # sum to 1, so resizing first gives proj(resize(x)) = resize(proj(x)) on fewer cells
        names = [m for m in self.bev_modalities if m in feats]
        maps = [self.proj[m](F.interpolate(feats[m][0], size=self.size, mode="bilinear",
                                           align_corners=False, antialias=True)) for m in names]
        if not maps:
            raise ValueError("heatmap query init needs a present BEV modality (lidar or radar)")
        if keep is None:
            x = torch.stack(maps).mean(0)                                # (B, C, H, W)
        else:
            w = torch.stack([keep[m] for m in names]).to(maps[0])[..., None, None, None]
            if bool((w.sum(0) == 0).any()):
                raise ValueError("heatmap query init needs a BEV modality (lidar or radar) "
                                 "kept in every sample")
            x = (torch.stack(maps) * w).sum(0) / w.sum(0)
        if self.film is not None:
            gamma, beta = self.film(text_global).chunk(2, -1)            # (B, C) each
            x = x * (1 + gamma[..., None, None]) + beta[..., None, None]
        logit = self.head(x)                                             # (B, 1, H, W)
        heat = logit.detach().sigmoid()
        peaks = heat * (heat == F.max_pool2d(heat, 3, 1, 1)).to(heat)
        b, _, h, w = heat.shape
        idx = peaks.flatten(1).topk(self.num_queries, dim=1).indices    # (B, Nq)
        iy, ix = torch.div(idx, w, rounding_mode="floor"), idx % w
        ref = torch.stack([(ix.to(x) + 0.5) / w, (iy.to(x) + 0.5) / h,
                           torch.sigmoid(self.z).expand(b, self.num_queries)], -1)  # (B, Nq, 3)
        cell = x.flatten(2).gather(2, idx[:, None, :].expand(-1, x.shape[1], -1))   # (B, C, Nq)
        return self.content(cell.transpose(1, 2)), ref, logit

    def loss(self, logit: torch.Tensor, targets) -> torch.Tensor:
        """Gaussian focal loss (CenterNet form) of the heatmap against the referred centres."""
        b, _, h, w = logit.shape
        lo, hi = self.pc_range[:2].to(logit), self.pc_range[3:5].to(logit)
        ys = torch.arange(h, device=logit.device, dtype=logit.dtype) + 0.5
        xs = torch.arange(w, device=logit.device, dtype=logit.dtype) + 0.5
        target = torch.zeros_like(logit)
        for i, t in enumerate(targets):
            boxes = torch.as_tensor(t["boxes"], dtype=logit.dtype, device=logit.device).reshape(-1, 7)
            if not len(boxes):
                continue
            cxy = (boxes[:, :2] - lo) / (hi - lo) * logit.new_tensor([w, h])  # (K, 2) cells
            cxy = cxy.floor() + 0.5                                          # peak 1 at a cell
            d2 = (xs[None, None, :] - cxy[:, 0, None, None]) ** 2 + \
                 (ys[None, :, None] - cxy[:, 1, None, None]) ** 2             # (K, H, W)
            g = torch.exp(-d2 / (2 * self.sigma ** 2)).amax(0)
            target[i, 0] = g
        p = logit.sigmoid().clamp(1e-4, 1 - 1e-4)
        pos = (target >= 1 - 1e-6).to(logit)
        pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
        neg_loss = -(torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (1 - pos)).sum()
        return (pos_loss + neg_loss) / pos.sum().clamp(min=1.0)


class TSFormer(nn.Module):
    """See the module docstring.  Parts are built by :func:`build_model` and passed in."""

    sample_drops = True   # honours batch["dropped"] (training-time modality dropout)

    def __init__(self, encoders: dict, text_encoder: nn.Module, decoder: GroundingDecoder,
                 dim: int, num_queries: int, pc_range, modalities, text_free: bool = False,
                 heatmap: HeatmapQueryInit | None = None,
                 text_fpn: nn.Module | None = None, text_queries: bool = True):
        super().__init__()
        self.modalities = tuple(modalities)
        self.encoders = nn.ModuleDict(encoders)
        self.text_encoder = text_encoder
        self.text_free = text_free
        self.decoder = decoder
        self.heatmap = heatmap
        self.text_fpn = text_fpn                         # None: the sensor maps take no text
        self.query_embed = nn.Embedding(num_queries, dim)
        # global text -> every initial query (None with text_queries off: the baselines)
        self.text_inject = nn.Linear(dim, dim) if text_queries else None
        if heatmap is None:
            self.ref_embed = nn.Parameter(inverse_sigmoid(torch.rand(num_queries, 3)))
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def encode(self, batch: dict, present) -> dict:
        """{modality: list of (B, C, H_l, W_l)} for the present modalities."""
        return run_encoders(self.encoders, batch, present, self.pc_range.device)

    def forward(self, batch: dict, drop=()) -> dict:
        present = present_modalities(self.modalities, drop)
        prompts = list(batch["prompts"])
        b = len(prompts)
        text = self.text_encoder([""] * b if self.text_free else prompts)
        feats = self.encode(batch, present)
        if self.text_fpn is not None:
            feats = self.text_fpn(feats, text)                              # same layout
        lidar2img = batch.get("lidar2img")
        image_hw = batch.get("image_hw")
        if "camera" in present:
            if image_hw is None:
                image_hw = tuple(batch["images"].shape[-2:])
            image_hw = tuple(int(v) for v in image_hw)
            lidar2img = torch.as_tensor(lidar2img, dtype=torch.float32, device=self.pc_range.device)
        # per-sample drops of training-time modality dropout (fusion.fuse applies them)
        keep = sample_keep(self.modalities, present, batch.get("dropped"), self.pc_range.device)
        ctx = SamplerContext(feats=feats, pc_range=self.pc_range, text_global=text.global_,
                             lidar2img=lidar2img, image_hw=image_hw, keep=keep)

        query = self.query_embed.weight[None].expand(b, -1, -1)             # (B, Nq, C)
        if self.text_inject is not None:
            query = query + self.text_inject(text.global_)[:, None, :]
        extras = {"modalities": present}
        if self.heatmap is not None:
            content, ref, heat = self.heatmap(feats, text.global_, None if keep is None else
                                              dict(zip(self.modalities, keep.unbind(1))))
            query = query + content
            extras["heatmap"] = heat
            if batch.get("targets") is not None:
                extras["heatmap_loss"] = self.heatmap.loss(heat, batch["targets"])
        else:
            ref = self.ref_embed.sigmoid()[None].expand(b, -1, -1)           # (B, Nq, 3)

        out = self.decoder(query, ref, ctx, text)
        sampling = out.pop("sampling") or {}
        extras["sampling"] = {m: {k: (v.detach() if torch.is_tensor(v) else v)
                                  for k, v in info.items()} for m, info in sampling.items()}
        extras["gates"] = out.pop("gates")
        extras["gates_per_query"] = out.pop("gates_per_query")
        out.pop("query")
        out["extras"] = extras
        return out


def build_decoder(cfg: ModelConfig) -> GroundingDecoder:
    """Decoder layers (sampler and fusion of each from the registries, with their options
    read from the config fields of the same names) and the heads."""
    mods, levels = cfg.modalities, cfg.levels()

    def sampler(spec):
        return build_sampler(spec, mods, cfg.dim, cfg.num_heads, cfg.num_points, levels,
                             **SAMPLERS.options_of(SAMPLERS.parse(spec)[0], cfg))

    def fusion(name):
        return build_fusion(name, mods, cfg.dim, cfg.num_heads, cfg.ffn_dim, cfg.dropout,
                            **FUSIONS.options_of(name, cfg))

    norm = cfg.modality_norm
    if cfg.layout == "per_layer":
        pre, specs = None, (cfg.sampler, cfg.fusion)
    else:
        pre = CrossStage(cfg.dim, cfg.dropout, sampler(cfg.sampler), fusion(cfg.fusion),
                         mods, norm)
        specs = ("lrps:no_modulation", "sum")
    layers = [DecoderLayer(cfg.dim, cfg.num_heads, cfg.ffn_dim, cfg.dropout,
                           sampler(specs[0]), fusion(specs[1]), mods, norm)
              for _ in range(cfg.num_layers)]
    heads = GroundingHeads(cfg.dim, cfg.num_layers, cfg.num_classes, box_init=cfg.box_init)
    return GroundingDecoder(layers, heads, cfg.dim, cfg.point_range, pre=pre)


def build_text(cfg: ModelConfig) -> nn.Module:
    """The text encoder of ``model.text_encoder`` with its ``model.text_options``."""
    opts = {} if cfg.text_encoder == "none" else dict(cfg.text_options)  # "none" takes none
    return build_text_encoder(cfg.text_encoder, cfg.dim, **opts)


def build_tsformer(cfg: ModelConfig, text_encoder: nn.Module) -> TSFormer:
    """TSFormer (``model.head = "detr"``) from a validated config and its text encoder."""
    heatmap = None
    if cfg.query_init == "heatmap":
        heatmap = HeatmapQueryInit(cfg.dim, [m for m in cfg.modalities if m != "camera"],
                                   cfg.heatmap_size, cfg.num_queries, cfg.point_range,
                                   cfg.heatmap_sigma, film=cfg.text_queries)
    return TSFormer(build_encoders(cfg), text_encoder, build_decoder(cfg), cfg.dim,
                    cfg.num_queries, cfg.point_range, cfg.modalities,
                    text_free=cfg.text_encoder == "none", heatmap=heatmap,
                    text_fpn=build_text_fpn(cfg), text_queries=cfg.text_queries)


def tsformer_criterion(run_cfg) -> GroundingCriterion:
    """Eq. 25-27 of ``train.loss`` plus the heatmap term (``train.heatmap_weight``)."""
    return build_criterion(run_cfg.train.loss, heatmap_weight=run_cfg.train.heatmap_weight)


HEADS.register("detr")(HeadSpec(model=build_tsformer, criterion=tsformer_criterion))


def build_model(cfg: ModelConfig, text_encoder: nn.Module | None = None) -> nn.Module:
    """The model of a validated :class:`ModelConfig`: TSFormer for ``model.head = "detr"``,
    else the registered head's model (``HEADS``); ``text_encoder`` overrides the built one."""
    cfg.validate()
    if text_encoder is None:
        text_encoder = build_text(cfg)
    return HEADS.get(cfg.head).model(cfg, text_encoder)
