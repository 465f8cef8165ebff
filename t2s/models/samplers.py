"""Per-modality feature samplers of the decoder: LRPS (the paper's), MAFS (FUTR3D) and DETR3D.

Every sampler maps object queries and their 3D reference points to one sampled feature per
present modality::

    sampler(query (B, Nq, C), ref (B, Nq, 3) in [0, 1] of the point range, ctx: SamplerContext)
        -> outs {modality: O_m (B, Nq, C)}, info {modality: {"locations", "weights", "gate"}}

``query`` is the content query plus its positional encoding (the decoder adds them).
LiDAR and radar are sampled on their BEV maps: ``ref[..., :2]`` is directly the (x, y)
location of docs/interfaces.md.  The camera is sampled around each reference point projected
into the image with ``lidar2img`` (DETR3D conventions, :func:`project_to_image`).

Variant strings (``ModelConfig.sampler``, parsed by ``SAMPLERS.parse``): a registered name and
its flags.

* ``lrps`` -- Language-Routed Property Sampler, Eq. 1-7 (:class:`LRPS`).  Options
  ``no_modulation`` (G_m = 1: plain deformable attention), ``shared_projection`` (one phi for
  all modalities), ``fixed_temperature`` (tau_m = 1, not learned), ``modulation_after_softmax``
  (A~ = Softmax(A) * G: weights then sum to G_m, not 1).  Options combine: ``lrps:a,b``.
* ``mafs`` -- FUTR3D's modality-agnostic sampler, no text: deformable attention on the BEV
  maps and DETR3D point sampling (sigmoid weights x visibility) for the camera.
* ``detr3d`` -- single-point projection sampling for every modality: the reference point is
  read (bilinear) on each level, weighted by sigmoid weights times visibility and summed.

Fixed with respect to the FUTR3D code (REFERENCE.md section 5): each modality returns its own
output (a radar-only model gets the radar features), and nothing here needs a compiled
extension (the pure-torch path is the only path).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .deform_attn import (flatten_maps, init_circle_offsets, level_normalizer, ms_deform_attn_maps,
                          tap)
from .registry import Registry

SAMPLERS = Registry("sampler")
DEPTH_EPS = 1e-5


@dataclass
class SamplerContext:
    """What a sampler reads besides the queries (built once per forward pass)."""
    feats: dict                     # modality -> list of (B, C, H_l, W_l); only present ones
    pc_range: torch.Tensor          # (6,) x_min y_min z_min x_max y_max z_max (metres)
    text_global: torch.Tensor | None = None   # (B, C) global text feature t of Eq. 1
    lidar2img: torch.Tensor | None = None     # (B, 4, 4) LiDAR -> pixel
    image_hw: tuple | None = None             # (H, W) of the (padded) input image
    keep: torch.Tensor | None = None          # (B, M) bool over the model's modalities: the
    #   per-sample drops of training-time modality dropout, applied by the fusion (fusion.fuse)
    cache: dict = field(default_factory=dict)  # per-forward scratch (flattened maps)

    def tapped(self, modality: str):
        """The modality's maps for deformable sampling and their gradient collectors
        (:func:`t2s.models.deform_attn.tap`: every layer's samplings of a map share one
        gradient buffer), made once per forward; ``(maps, None)`` without autograd."""
        key = ("tapped", modality)
        if key not in self.cache:
            maps = self.feats[modality]
            if torch.is_grad_enabled() and any(m.requires_grad for m in maps):
                pairs = [tap(m) for m in maps]
                self.cache[key] = ([p[0] for p in pairs], [p[1] for p in pairs])
            else:
                self.cache[key] = (maps, None)
        return self.cache[key]

    def flat(self, modality: str):
        """(B, S, C) flattened maps and their shapes, computed once per forward (the samplers
        read ``feats`` directly; this is the layout of :func:`ms_deform_attn`)."""
        if modality not in self.cache:
            self.cache[modality] = flatten_maps(self.feats[modality])
        return self.cache[modality]


def denormalize(ref: torch.Tensor, pc_range: torch.Tensor) -> torch.Tensor:
    """(..., 3) in [0, 1] of the point range -> metres in the LiDAR frame."""
    lo, hi = pc_range[:3].to(ref), pc_range[3:].to(ref)
    return ref * (hi - lo) + lo


def project_to_image(ref: torch.Tensor, pc_range: torch.Tensor, lidar2img: torch.Tensor,
                     image_hw) -> tuple[torch.Tensor, torch.Tensor]:
    """DETR3D projection of normalised reference points into the image.

    ref (B, Nq, 3) in [0, 1], lidar2img (B, 4, 4), image_hw (H, W)
    -> uv (B, Nq, 2) as (x, y) in [0, 1] of the image, visible (B, Nq) bool.
    Pixel = (P @ X)[:2] / max(depth, 1e-5); visible where depth > 1e-5 and 0 < uv < 1.
    """
    pts = denormalize(ref, pc_range)                                   # (B, Nq, 3) metres
    pts = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)          # (B, Nq, 4)
    cam = torch.einsum("bij,bnj->bni", lidar2img.to(pts), pts)          # (B, Nq, 4)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=DEPTH_EPS).unsqueeze(-1)       # pixels
    h, w = float(image_hw[0]), float(image_hw[1])
    uv = uv / uv.new_tensor([w, h])
    visible = (depth > DEPTH_EPS) & (uv > 0).all(-1) & (uv < 1).all(-1)
    # invisible points are masked out downstream; keep their grid finite and small
    uv = torch.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0).clamp(-2.0, 3.0)
    return uv, visible


def anchor_2d(modality: str, ref: torch.Tensor, ctx: SamplerContext):
    """2D sampling anchor (B, Nq, 2) in [0, 1] of the modality's maps, and visibility (B, Nq)."""
    if modality == "camera":
        if ctx.lidar2img is None or ctx.image_hw is None:
            raise ValueError("camera sampling needs batch['lidar2img'] and batch['image_hw']")
        return project_to_image(ref, ctx.pc_range, ctx.lidar2img, ctx.image_hw)
    xy = ref[..., :2]
    return xy, ((xy >= 0) & (xy <= 1)).all(-1)


class DeformBranch(nn.Module):
    """Multi-scale deformable attention around one 2D anchor per query (Eq. 4-7).

    ``gate`` (B, Nq) is the modulation factor G_m; ``gate_mode`` "before" multiplies the raw
    weights A_m before the softmax over L*P (Eq. 5), "after" multiplies the softmaxed weights,
    ``None`` gives plain deformable attention.
    """

    def __init__(self, dim: int, heads: int, levels: int, points: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.dim, self.heads, self.levels, self.points = dim, heads, levels, points
        self.value_proj = nn.Linear(dim, dim)
        self.offsets = nn.Linear(dim, heads * levels * points * 2)      # Delta_m (Eq. 4)
        self.weights = nn.Linear(dim, heads * levels * points)          # A_m (Eq. 4)
        self.out_proj = nn.Linear(dim, dim)
        init_circle_offsets(self.offsets, heads, levels, points)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        for lin in (self.value_proj, self.out_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, query, anchor, maps, visible=None, gate=None, gate_mode=None, grads=None):
        """``maps``: the modality's L maps (B, C, H_l, W_l); the value projection V_m is
        applied to the samples (:func:`ms_deform_attn_maps`, equal to projecting the maps);
        ``grads``: their gradient collectors where ``maps`` are :meth:`SamplerContext.tapped`."""
        b, nq, _ = query.shape
        hh, nl, npt = self.heads, self.levels, self.points
        if len(maps) != nl:
            raise ValueError(f"sampler built for {nl} feature levels got {len(maps)} maps")
        shapes = [(int(m.shape[-2]), int(m.shape[-1])) for m in maps]
        delta = self.offsets(query).view(b, nq, hh, nl, npt, 2)          # pixels of each level
        raw = self.weights(query).view(b, nq, hh, nl * npt)              # A_m  (B,Nq,Hh,L*P)
        if gate is not None and gate_mode == "before":
            raw = raw * gate[:, :, None, None]                           # A_m (.) E(G_m), Eq. 5
        attn = raw.softmax(-1)                                           # Softmax over L*P
        if gate is not None and gate_mode == "after":
            attn = attn * gate[:, :, None, None]
        attn = attn.view(b, nq, hh, nl, npt)                             # A~_m
        omega = level_normalizer(shapes, query.device, query.dtype)      # (L, 2) as (W, H)
        loc = anchor[:, :, None, None, None, :] + delta / omega[None, None, None, :, None, :]
        out = self.out_proj(ms_deform_attn_maps(maps, self.value_proj.weight, self.value_proj.bias,
                                                loc, attn, grads))        # O_m (B, Nq, C), Eq. 7
        if visible is not None:
            out = out * visible.unsqueeze(-1).to(out)
        return out, loc, attn


class PointBranch(nn.Module):
    """DETR3D sampling: the anchor itself read on every level, sigmoid weights x visibility."""

    def __init__(self, dim: int, levels: int):
        super().__init__()
        self.levels = levels
        self.weights = nn.Linear(dim, levels)
        self.out_proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        nn.init.xavier_uniform_(self.out_proj.weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query, anchor, maps, visible):
        if len(maps) != self.levels:
            raise ValueError(f"sampler built for {self.levels} feature levels got {len(maps)} maps")
        grid = (2.0 * anchor - 1.0).unsqueeze(2)                         # (B, Nq, 1, 2)
        samples = torch.stack([F.grid_sample(m, grid.to(m), mode="bilinear", padding_mode="zeros",
                                             align_corners=False)[..., 0] for m in maps], -1)
        w = self.weights(query).sigmoid() * visible.unsqueeze(-1).to(query)  # (B, Nq, L)
        out = torch.einsum("bcnl,bnl->bnc", samples, w)                  # (B, Nq, C)
        loc = anchor[:, :, None, None, None, :].expand(-1, -1, 1, self.levels, 1, -1)
        return self.out_proj(out), loc, w[:, :, None, :, None]


class _Sampler(nn.Module):
    """Common bookkeeping: modalities and per-modality branches."""
    text_aware = False

    def __init__(self, modalities, dim, heads, points, levels):
        super().__init__()
        self.modalities = tuple(modalities)
        missing = [m for m in self.modalities if m not in levels]
        if missing:
            raise ValueError(f"no feature-level count given for {missing}")

    def _check(self, ctx):
        unknown = [m for m in ctx.feats if m not in self.modalities]
        if unknown:
            raise ValueError(f"sampler built for {self.modalities} got maps of {unknown}")
        if not ctx.feats:
            raise ValueError("no modality present: at least one sensor's maps are needed")


LRPS_FLAGS = ("no_modulation", "shared_projection", "fixed_temperature",
              "modulation_after_softmax", "routed_init")


@SAMPLERS.register("lrps", options=("text_hidden",), flags=LRPS_FLAGS)
class LRPS(_Sampler):
    """Language-Routed Property Sampler (Eq. 1-7).

    t_m = phi_m(t)                 Eq. 1  phi_m: Linear(C, 128) - ReLU - Linear(128, C)
    D_m = sum_c Q_c * t_m,c        Eq. 2  (B, Nq); Q is the decoder query (content + position)
    G_m = sigmoid(tau_m D_m)       Eq. 3  tau_m learnable, initialised to 1
    A~_m = Softmax_LP(A_m * G_m)   Eq. 4-5
    S_m = R_m + Delta_m / Omega_m  Eq. 6  Omega_m = (W_l, H_l) of each level
    O_m = MSDeformAttn(V_m, S_m, A~_m)  Eq. 7
    R_m is the BEV location of the reference point (LiDAR, radar) or its image projection
    (camera); camera outputs of queries that project outside the image are zero.

    Eq. 5 followed literally is inert at the start: the attention logits A_m start at zero
    (deformable attention's uniform start), so A_m * G_m is zero whatever G_m is, and phi_m,
    tau_m (and the text through them) get exactly zero gradient until A_m has moved. That is
    the default. The flag ``routed_init`` (``lrps:routed_init``) starts the bias of A_m's
    layer at N(0, 0.5^2) instead of zero, so the logits differ across points from the first
    step and G_m, which scales their contrast, receives a gradient at once.
    """
    text_aware = True

    def __init__(self, modalities, dim, heads, points, levels, text_hidden: int = 128,
                 no_modulation=False, shared_projection=False, fixed_temperature=False,
                 modulation_after_softmax=False, routed_init=False):
        super().__init__(modalities, dim, heads, points, levels)
        self.modulate = not no_modulation
        self.text_aware = self.modulate
        self.gate_mode = "after" if modulation_after_softmax else "before"
        self.branches = nn.ModuleDict({m: DeformBranch(dim, heads, levels[m], points)
                                       for m in self.modalities})
        if routed_init:
            for branch in self.branches.values():
                nn.init.normal_(branch.weights.bias, std=0.5)             # A_m != 0 at step 0
        if self.modulate:
            def phi():
                return nn.Sequential(nn.Linear(dim, text_hidden), nn.ReLU(inplace=True),
                                     nn.Linear(text_hidden, dim))
            self.shared = shared_projection
            self.phi = nn.ModuleDict({"shared": phi()} if shared_projection
                                     else {m: phi() for m in self.modalities})
            tau = torch.ones(len(self.modalities))
            if fixed_temperature:
                self.register_buffer("tau", tau)
            else:
                self.tau = nn.Parameter(tau)

    def modulation(self, query: torch.Tensor, text_global: torch.Tensor, modality: str):
        """G_m (B, Nq) of Eq. 1-3."""
        t_m = self.phi["shared" if self.shared else modality](text_global)   # (B, C)   Eq. 1
        d_m = (query * t_m[:, None, :]).sum(-1)                             # (B, Nq)  Eq. 2
        tau = self.tau[self.modalities.index(modality)]
        return torch.sigmoid(tau * d_m)                                     # (B, Nq)  Eq. 3

    def forward(self, query, ref, ctx: SamplerContext):
        self._check(ctx)
        if self.modulate and ctx.text_global is None:
            raise ValueError("LRPS needs the global text feature (ctx.text_global)")
        outs, info = {}, {}
        for m in ctx.feats:
            gate = self.modulation(query, ctx.text_global, m) if self.modulate else None
            anchor, visible = anchor_2d(m, ref, ctx)
            maps, grads = ctx.tapped(m)
            out, loc, attn = self.branches[m](query, anchor, maps,
                                              visible if m == "camera" else None,
                                              gate, self.gate_mode, grads)
            outs[m] = out
            info[m] = {"locations": loc, "weights": attn, "gate": gate, "visible": visible}
        return outs, info


@SAMPLERS.register("mafs")
class MAFS(_Sampler):
    """FUTR3D's modality-agnostic feature sampler: deformable BEV attention for LiDAR and radar,
    DETR3D point sampling for the camera; no text."""

    def __init__(self, modalities, dim, heads, points, levels):
        super().__init__(modalities, dim, heads, points, levels)
        self.branches = nn.ModuleDict({
            m: PointBranch(dim, levels[m]) if m == "camera"
            else DeformBranch(dim, heads, levels[m], points) for m in self.modalities})

    def forward(self, query, ref, ctx: SamplerContext):
        self._check(ctx)
        outs, info = {}, {}
        for m in ctx.feats:
            anchor, visible = anchor_2d(m, ref, ctx)
            if m == "camera":
                out, loc, w = self.branches[m](query, anchor, ctx.feats[m], visible)
            else:
                maps, grads = ctx.tapped(m)
                out, loc, w = self.branches[m](query, anchor, maps, grads=grads)
            outs[m] = out
            info[m] = {"locations": loc, "weights": w, "gate": None, "visible": visible}
        return outs, info


@SAMPLERS.register("detr3d")
class DETR3DSampler(_Sampler):
    """DETR3D single-point projection sampling for every modality (BEV: the point's (x, y))."""

    def __init__(self, modalities, dim, heads, points, levels):
        super().__init__(modalities, dim, heads, points, levels)
        self.branches = nn.ModuleDict({m: PointBranch(dim, levels[m]) for m in self.modalities})

    def forward(self, query, ref, ctx: SamplerContext):
        self._check(ctx)
        outs, info = {}, {}
        for m in ctx.feats:
            anchor, visible = anchor_2d(m, ref, ctx)
            out, loc, w = self.branches[m](query, anchor, ctx.feats[m], visible)
            outs[m] = out
            info[m] = {"locations": loc, "weights": w, "gate": None, "visible": visible}
        return outs, info


def build_sampler(spec: str, modalities, dim: int, heads: int, points: int, levels: dict,
                  **options) -> nn.Module:
    """``build_sampler("lrps:no_modulation", ("lidar",), 256, 8, 4, {"lidar": 4})``; the flags
    come from the variant string, ``options`` are the sampler's own config fields
    (``SAMPLERS.options_of(name, model_cfg)``: ``text_hidden`` for LRPS)."""
    name, flags = SAMPLERS.parse(spec)
    return SAMPLERS.get(name)(modalities, dim, heads, points, levels, **options, **flags)


__all__ = ["SAMPLERS", "SamplerContext", "LRPS", "MAFS", "DETR3DSampler", "DeformBranch",
           "PointBranch", "LRPS_FLAGS", "build_sampler", "project_to_image",
           "denormalize", "anchor_2d"]
