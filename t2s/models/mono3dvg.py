"""Mono3DVG-TR (Zhan et al., "Mono3DVG: 3D Visual Grounding in Monocular Images", AAAI 2024;
release ZhanYang-nwpu/Mono3DVG) as a camera-only grounding baseline (``model.head =
"mono3dvg"``, ``model.sensors = C``; presets configs/baselines/mono3dvg.yaml and
mono3dvg_paper.yaml, the paper's "Mono3DVG-TR, C, CLIP" row).

Path (``F_l`` the camera FPN maps, ``T`` the prompt's tokens, ``d`` the depth level: the FPN
level of stride 16, or the nearest one)::

    images -> the shared camera encoder (TSFormer's)          F_l (B, C, H_l, W_l), l < L
    prompts -> the run's text encoder                         T (B, Lt, C), padding mask
    depth predictor (MonoDETR's, on F_{d-1}, F_d, F_{d+1}):
        X_D   = mean(GN(conv_s2 F_{d-1}), GN(conv F_d), GN(conv up(F_{d+1})))   (B, C, Hd, Wd)
        X_D   = (conv-GN-ReLU)^2 X_D;  p = softmax(conv X_D) over K + 1 LID bins
        D_w   = sum_k p_k c_k                                 weighted depth (B, Hd, Wd)
        E_D   = Enc_1(X_D + pos) + emb(D_w)                   depth embedding (B, HdWd, C)
    visual encoder, 3 layers, every cell of every level:
        V = LN(V + MSDeformAttn(V + pos, own cell, V));  V = LN(V + MHA(V + pos, T, T));
        V = LN(V + FFN(V))                                    V (B, S, C), S = sum H_l W_l
    text-guided adapter (on level d, the score spread to every level):
        A  = MHA(V_d + pos, T, T)
        s  = tf_scale * exp(-(1 - cos(W_o V_d, W_a A))^2 / (2 tf_sigma^2))   (B, HdWd)
        V' = (LN(V) + LN(MSDeformAttn([.., V_d + A, ..] + pos, own cell, V))) * s_l
        E' = (LN(E_D) + LN(MHA(E_D + MHA(E_D, T, T), same, E_D))) * s
    depth-text-visual stacking decoder, 1 layer, Nq = model.num_queries learned queries:
        r = sigmoid(W_r q_pos)                                reference (u, v) in [0, 1]
        t = LN(MHA(h, E', E_D));  t = LN(MHA(t + q_pos, T, T))
        h = LN(h + MSDeformAttn(t + q_pos, r, V'));  h = LN(h + FFN(h))      (h_0 = 0)
    heads on h (B, Nq, C):
        referring logit, class logits, [u, v, l, r, t, b] = sigmoid(MLP(h) + [isig(r), 0..]),
        log sizes (w, h, l), heading (12 bins + 12 residuals), depth (raw, log-variance)
        z     = (1 / sigmoid(raw) - 1 + h3d f_y / ((t + b) H) + D_w(u, v)) / 3    (Mono3DVG)
        X     = lidar2img^-1 [u W z, v H z, z, 1]             the centre in the ego frame
        yaw   = alpha + atan2(Y - C_y, X - C_x)               C = the camera centre (ego)

Output: the layout of docs/interfaces.md with one decoder layer (``Ld = 1``) --
``logits (1, B, Nq)``, ``boxes (1, B, Nq, 8)`` (the project's box code, ego / LiDAR frame),
``class_logits (1, B, Nq, Ncls)``, ``ref_points (1, B, Nq, 3)`` (the predicted centres,
normalised to the point range, clamped, detached); ``extras``: ``mono`` {"center" (B, Nq, 2)
(u, v) / (W, H), "lrtb" (B, Nq, 4) 2D box edges from the centre / (W, H), "depth" (B, Nq, 2)
(depth m, log-variance), "heading" (B, Nq, 24), "depth_logits" (B, K + 1, Hd, Wd),
"lidar2img" (B, 4, 4), "image_hw"} for :class:`Mono3DVGCriterion`, ``modalities``, ``gates``
None, ``gates_per_query`` None, ``sampling`` {}.

Calibration: the batch carries only ``lidar2img`` (rows 0-2 = P2 @ Tr for the resized /
flipped image, row 3 = [0, 0, 0, 1]); its inverse takes a pixel and a depth to the ego frame
exactly (:func:`pixels_to_lidar`), ``lidar2img^-1 [0, 0, 0, 1]`` is the camera centre and the
focal lengths are the norms of its rows 0 and 1 with their component along row 2 removed
(:func:`focal_lengths`: rows 0-2 of its 3 x 3 part are K R with R orthonormal).  The heading
is the observation angle in the ego BEV: ``alpha = yaw - azimuth of the camera ray`` (for a
camera looking along LiDAR +x this is ``-(alpha_KITTI + pi/2)``, a fixed reparametrisation of
Mono3DVG's; VoD's pitched camera makes it differ slightly); its bin is the argmax, so the
box's yaw takes gradient through the residual and the ray only.

Training (:class:`Mono3DVGCriterion`): the project's grounding criterion on the ego boxes
(Hungarian matching and Eq. 25: BCE referring score, L1 on the box code -- its log sizes are
Mono3DVG's dimension-aware relative L1 to first order -- GIoU3D, class cross-entropy;
``train.loss.*``), plus Mono3DVG's camera terms on the same matched pairs with its release's
weights: projected-centre L1 (10), 2D box edge L1 (5) and GIoU2D (2), Laplacian-uncertainty
depth ``sqrt(2) exp(-s) |z - z*| + s`` (1), multi-bin heading cross-entropy + residual L1
(1), and the depth-map loss of its depth predictor (1): focal loss (alpha 0.25, gamma 2) of
the LID bin of the referred objects' centre depth inside their 2D boxes (nearer objects win,
background = the extra bin), foreground weight 13, background 1, over every cell.  Camera
targets come from the referred LiDAR boxes through the batch's ``lidar2img``: the centre's
pixel and depth, the 2D box of the 8 projected corners in front of the camera clipped to the
image; pairs whose centre is not 0.1 m in front of the camera get no camera term.

==============================================  ==========================================
follows Mono3DVG-TR (paper + release config)    deviates / unsure (why)
==============================================  ==========================================
depth predictor: levels 8/16/32 fused at        on the shared camera encoder + FPN (the
stride 16, two conv-GN-ReLU, 80 LID bins +      paper's fairness rule: same backbone), not
background in [1e-3, 60] m, weighted depth,     ResNet-50 with per-level input projections;
one transformer layer, depth embedding          the depth level is the FPN level of stride
interpolated from a per-metre table             16 (or the nearest one)
visual encoder: 3 layers of multi-scale         the adapter's deformable attention anchors
deformable self-attention + text cross-         each cell at itself (unsure: as we read the
attention + FFN; sine + level embeddings        release, it broadcasts its one query's
                                                reference point to every cell; there is no
                                                one point with several queries); pure-
                                                PyTorch deformable attention (DeformBranch
                                                of t2s.models.samplers) instead of the
                                                compiled MSDeformAttn
text-guided adapter: text attention on the      the score goes to coarser levels by
stride-16 level, Gaussian of the cosine         adaptive max pooling, to finer ones by
(pow 2, learned scale 1 / sigma 0.5) as a       bilinear upsampling (the release: max-pool
pixel score, deformable ctx, (LN + LN) x        3x3/2 and a 2x upsample, the same sizes for
score; depth: text attn + self attn             its 4 levels)
decoder: 1 layer, depth -> text -> visual       ``model.num_queries`` queries (the paper's
stacked attention, one residual, FFN; no        query setting), not one query per
query self-attention; reference from the        expression: a Talk2Sensors prompt may refer
query embedding, box refinement                 to several objects; no averaging over queries
heads: 2D [u v l r t b] (bias -2 on lrtb),      a separate referring logit (the project's
heading 12 bins + residuals, depth (reg +       layout); Mono3DVG's class logits are its
geometric + depth-map) / 3 with log-variance,   score (focal); sizes as log sizes (the box
class head (prior 0.01)                         code) not metres; f_y of the batch's
                                                lidar2img for the geometric depth (the
                                                release: f_u); heading in the ego BEV
losses: centre 10, 2D L1 5, GIoU2D 2, depth 1,  + the project's BCE / L1 code / GIoU3D /
angle 1, depth map 1 (fg 13, bg 1)              class terms and matcher (Eq. 24) on the ego
                                                boxes instead of Mono3DVG's focal class 2
                                                and 2D matching costs (same criterion for
                                                every system); 2D box targets from the
                                                LiDAR boxes' projected corners (the batch
                                                holds no 2D labels; the release uses the
                                                annotated ones): upright in the LiDAR
                                                frame, up to ~30 px off VoD's camera-
                                                upright 2D boxes at 10 m (geometry.py)
RoBERTa-base, frozen, 110 tokens, Linear-LN     the run's text encoder (CLIP in the paper's
resizer                                         table, ``small`` on CPU), trained as the
                                                run's; no resizer (it outputs ``dim``);
                                                padded tokens masked everywhere (the
                                                release's encoder attends to its padding)
==============================================  ==========================================

Initialisation as the release (zero deformable offset / weight layers, ``h_0 = 0``, zero
attention biases): the query content reaches the visual sampling, and so the decoder's depth
and text stages their gradient, from the second optimiser step on, the adapter's depth part
from the third.

Memory: the depth encoder and adapter attend over all ``Hd x Wd`` stride-16 cells (full
attention, as the release): 9.2k cells on a full-resolution VoD image.

Pure PyTorch; nothing compiled.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .box_coder import LOG_SIZE_RANGE
from .decoder import sine_embed
from .deform_attn import flatten_maps, level_normalizer, ms_deform_attn
from .encoders import build_encoders, present_modalities, run_encoders
from .fusion import FFN, safe_key_padding
from .heads import HEADS, HeadSpec, inverse_sigmoid, prior_bias
from .iou3d import bev_corners
from .losses import GroundingCriterion
from .samplers import DeformBranch

__all__ = ["Mono3DVGTR", "Mono3DVGCriterion", "DepthPredictor", "TextGuidedAdapter",
           "VisualEncoderLayer", "DTVDecoderLayer", "MonoHead", "lidar_to_pixels",
           "pixels_to_lidar", "camera_centre", "focal_lengths", "heading_to_bin",
           "bin_to_heading", "decode_camera_boxes", "camera_targets", "depth_map_targets",
           "lid_bin_values", "depth_to_bin", "build_mono3dvg", "mono3dvg_criterion"]

ENCODER_LAYERS = 3                         # Mono3DVG's enc_layers
DEPTH_BINS, DEPTH_MIN, DEPTH_MAX = 80, 1e-3, 60.0   # LID depth bins (+1 background)
DEPTH_STRIDE = 16                          # the depth predictor's / adapter's level
HEADING_BINS = 12
TF_POW, TF_SCALE, TF_SIGMA = 2.0, 1.0, 0.5  # the adapter's Gaussian score
LRTB_BIAS = -2.0                           # initial bias of the 2D box edges
MIN_DEPTH = 0.1                            # a target centre this far in front gets camera terms
# Mono3DVG's release loss weights (configs/mono3dvg.yaml) and the depth-map focal loss
W_CENTER, W_BOX2D, W_GIOU2D, W_DEPTH, W_HEADING, W_DEPTH_MAP = 10.0, 5.0, 2.0, 1.0, 1.0, 1.0
FG_WEIGHT, BG_WEIGHT, DM_ALPHA, DM_GAMMA = 13.0, 1.0, 0.25, 2.0


# ---- geometry (torch, batched) -----------------------------------------------------------------
def lidar_to_pixels(points: torch.Tensor, lidar2img: torch.Tensor):
    """Ego points (B, N, 3) -> pixels (B, N, 2) and depth (B, N): ``M [X, 1] = [u z, v z, z, 1]``
    (the samplers' projection, unnormalised)."""
    hom = torch.cat([points, torch.ones_like(points[..., :1])], -1)           # (B, N, 4)
    cam = torch.einsum("bij,bnj->bni", lidar2img.to(points), hom)            # (B, N, 4)
    z = cam[..., 2]
    safe = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    return cam[..., :2] / safe[..., None], z


def pixels_to_lidar(uv: torch.Tensor, depth: torch.Tensor, lidar2img: torch.Tensor):
    """Pixels (B, N, 2) at depth (B, N) -> ego points (B, N, 3): ``M^-1 [u z, v z, z, 1]``, the
    point that :func:`lidar_to_pixels` takes to that pixel at that depth."""
    inv = torch.linalg.inv(lidar2img.double()).to(uv)                        # (B, 4, 4)
    hom = torch.stack([uv[..., 0] * depth, uv[..., 1] * depth, depth,
                       torch.ones_like(depth)], -1)                         # (B, N, 4)
    return torch.einsum("bij,bnj->bni", inv, hom)[..., :3]


def camera_centre(lidar2img: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) -> the camera centre in the ego frame (B, 3): ``M^-1 [0, 0, 0, 1]``."""
    e = lidar2img.new_zeros(lidar2img.shape[0], 4, 1)
    e[:, 3] = 1.0
    return torch.linalg.solve(lidar2img.double(), e.double())[:, :3, 0].to(lidar2img)


def focal_lengths(lidar2img: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) -> (f_x, f_y) (B, 2) in pixels: rows 0-2 of the 3 x 3 part are
    ``[f_x r1 + c_x r3, f_y r2 + c_y r3, r3]`` (K R, R orthonormal), so
    ``f = |row - (row . r3) r3|`` (a flip or resize folded into lidar2img keeps the form)."""
    m = lidar2img[:, :3, :3]
    r3 = m[:, 2] / m[:, 2].norm(dim=-1, keepdim=True)                         # (B, 3)
    rows = m[:, :2]                                                          # (B, 2, 3)
    return (rows - (rows * r3[:, None]).sum(-1, keepdim=True) * r3[:, None]).norm(dim=-1)


def wrap(a: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def heading_to_bin(angle: torch.Tensor, bins: int = HEADING_BINS):
    """Angle -> (bin (long), residual): bin k centred on ``k 2 pi / bins``, residual in
    [-pi / bins, pi / bins) (the multi-bin code of Mono3DVG / GUPNet)."""
    step = 2 * math.pi / bins
    shifted = torch.remainder(angle + step / 2, 2 * math.pi)
    k = torch.div(shifted, step, rounding_mode="floor").clamp(0, bins - 1)
    return k.long(), shifted - k * step - step / 2


def bin_to_heading(k: torch.Tensor, residual: torch.Tensor, bins: int = HEADING_BINS):
    """Inverse of :func:`heading_to_bin`, wrapped to [-pi, pi)."""
    return wrap(k.to(residual) * (2 * math.pi / bins) + residual)


def decode_camera_boxes(center: torch.Tensor, depth: torch.Tensor, log_size: torch.Tensor,
                        alpha: torch.Tensor, lidar2img: torch.Tensor, image_hw) -> torch.Tensor:
    """Camera-side prediction -> the project's box code in the ego frame (B, N, 8).

    center (B, N, 2) = (u / W, v / H) of the projected 3D centre, depth (B, N) its camera
    depth (m), log_size (B, N, 3) = (log w, log h, log l), alpha (B, N) the heading relative
    to the camera ray in the ego BEV; ``yaw = alpha + atan2(Y - C_y, X - C_x)``."""
    h, w = float(image_hw[0]), float(image_hw[1])
    uv = center * center.new_tensor([w, h])                                   # (B, N, 2) px
    xyz = pixels_to_lidar(uv, depth, lidar2img)                               # (B, N, 3)
    cam = camera_centre(lidar2img).to(xyz)                                    # (B, 3)
    ray = torch.atan2(xyz[..., 1] - cam[:, None, 1], xyz[..., 0] - cam[:, None, 0])
    yaw = alpha + ray
    return torch.cat([xyz, log_size, yaw.sin()[..., None], yaw.cos()[..., None]], -1)


def box_corners_3d(boxes: torch.Tensor) -> torch.Tensor:
    """Ego boxes (K, 7) -> corners (K, 8, 3): the BEV corners (t2s.models.iou3d) at the bottom
    and the top (upright in the ego frame)."""
    bev = bev_corners(boxes)                                                  # (K, 4, 2)
    zs = torch.stack([boxes[:, 2] - boxes[:, 5] / 2, boxes[:, 2] + boxes[:, 5] / 2], 1)
    return torch.cat([torch.cat([bev, zs[:, i, None, None].expand(-1, 4, 1)], -1)
                      for i in (0, 1)], 1)


def camera_targets(boxes: torch.Tensor, lidar2img: torch.Tensor, image_hw) -> dict:
    """Mono3DVG's targets of ego boxes (K, 7), each with its sample's lidar2img (K, 4, 4):
    ``center`` (K, 2) (u / W, v / H), ``depth`` (K,), ``lrtb`` (K, 4) / (W, H), ``box2d``
    (K, 4) x1 y1 x2 y2 px (the projected corners in front, clipped to the image), ``alpha``
    (K,) and ``valid`` (K,) bool (centre >= MIN_DEPTH in front, a non-empty 2D box)."""
    h, w = float(image_hw[0]), float(image_hw[1])
    uv, z = lidar_to_pixels(boxes[:, None, :3], lidar2img)                    # (K, 1, 2), (K, 1)
    cuv, cz = lidar_to_pixels(box_corners_3d(boxes), lidar2img)               # (K, 8, 2), (K, 8)
    front = cz > MIN_DEPTH
    big = torch.full_like(cuv[..., 0], 1e9)
    x1 = torch.where(front, cuv[..., 0], big).amin(1).clamp(0, w)
    y1 = torch.where(front, cuv[..., 1], big).amin(1).clamp(0, h)
    x2 = torch.where(front, cuv[..., 0], -big).amax(1).clamp(0, w)
    y2 = torch.where(front, cuv[..., 1], -big).amax(1).clamp(0, h)
    u, v = uv[:, 0, 0], uv[:, 0, 1]
    cam = camera_centre(lidar2img)
    ray = torch.atan2(boxes[:, 1] - cam[:, 1], boxes[:, 0] - cam[:, 0])
    return {"center": torch.stack([u / w, v / h], -1), "depth": z[:, 0],
            "lrtb": torch.stack([(u - x1) / w, (x2 - u) / w, (v - y1) / h, (y2 - v) / h], -1),
            "box2d": torch.stack([x1, y1, x2, y2], -1), "alpha": wrap(boxes[:, 6] - ray),
            "valid": (z[:, 0] > MIN_DEPTH) & front.any(1) & (x2 > x1) & (y2 > y1)}


# ---- depth bins (LID) --------------------------------------------------------------------------
def lid_bin_values(bins: int = DEPTH_BINS, dmin: float = DEPTH_MIN, dmax: float = DEPTH_MAX):
    """(bins + 1,) depth of each LID bin (its lower edge ``dmin + s k (k + 1) / 2``, what the
    release's formula evaluates to, ``s = 2 (dmax - dmin) / (bins (bins + 1))``) and ``dmax``
    for the background bin."""
    s = 2 * (dmax - dmin) / (bins * (1 + bins))
    k = torch.arange(bins, dtype=torch.float32)
    return torch.cat([dmin + s * k * (k + 1) / 2, torch.tensor([dmax])])


def depth_to_bin(depth: torch.Tensor, bins: int = DEPTH_BINS, dmin: float = DEPTH_MIN,
                 dmax: float = DEPTH_MAX) -> torch.Tensor:
    """Depth -> LID bin index (long); out of [dmin, dmax) or not finite -> ``bins`` (background)."""
    s = 2 * (dmax - dmin) / (bins * (1 + bins))
    idx = -0.5 + 0.5 * torch.sqrt((1 + 8 * (depth - dmin) / s).clamp_min(0))
    bad = (depth < dmin) | (idx >= bins) | ~torch.isfinite(idx)
    return torch.where(bad, torch.full_like(idx, bins), idx.floor()).long()


def depth_map_targets(box2d: torch.Tensor, depth: torch.Tensor, shape, image_hw):
    """One sample's depth-map targets on an ``(Hd, Wd)`` grid: 2D boxes (K, 4) px and centre
    depths (K,) -> bin indices (Hd, Wd) (the box's depth bin inside it, the nearer box where
    boxes overlap, background elsewhere) and the foreground mask (Hd, Wd)."""
    hd, wd = int(shape[0]), int(shape[1])
    sx, sy = wd / float(image_hw[1]), hd / float(image_hw[0])
    dmap = torch.zeros(hd, wd, dtype=depth.dtype, device=depth.device)
    fg = torch.zeros(hd, wd, dtype=torch.bool, device=depth.device)
    for k in torch.argsort(depth, descending=True).tolist():                 # far first
        x1, x2 = int(math.floor(box2d[k, 0] * sx)), int(math.ceil(box2d[k, 2] * sx))
        y1, y2 = int(math.floor(box2d[k, 1] * sy)), int(math.ceil(box2d[k, 3] * sy))
        dmap[y1:y2, x1:x2] = depth[k]
        fg[y1:y2, x1:x2] = True
    return torch.where(fg, depth_to_bin(dmap), torch.full_like(dmap, DEPTH_BINS).long()), fg


# ---- small parts -------------------------------------------------------------------------------
def mlp(dim: int, out: int, layers: int) -> nn.Sequential:
    """Mono3DVG's MLP: ``layers`` linear layers of width ``dim``, ReLU between."""
    mods = []
    for _ in range(layers - 1):
        mods += [nn.Linear(dim, dim), nn.ReLU(inplace=True)]
    return nn.Sequential(*mods, nn.Linear(dim, out))


def group_norm(dim: int) -> nn.GroupNorm:
    """GroupNorm with gcd(32, dim) groups (the release: 32)."""
    return nn.GroupNorm(math.gcd(32, dim), dim)


def cell_grid(shapes, device, dtype) -> torch.Tensor:
    """(S, 2) centres (x, y) in [0, 1] of every cell of every level, level by level."""
    out = []
    for h, w in shapes:
        ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
        xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
        out.append(torch.stack([xs[None, :].expand(h, w), ys[:, None].expand(h, w)], -1)
                   .reshape(-1, 2))
    return torch.cat(out)


def unflatten(x: torch.Tensor, shapes) -> list:
    """(B, S, C) -> list of (B, C, H_l, W_l) (inverse of deform_attn.flatten_maps)."""
    b, _, c = x.shape
    parts = x.split([h * w for h, w in shapes], 1)
    return [p.transpose(1, 2).reshape(b, c, h, w) for p, (h, w) in zip(parts, shapes)]


def attend(attn: nn.MultiheadAttention, q, k, v, pad=None) -> torch.Tensor:
    return attn(q, k, v, key_padding_mask=pad, need_weights=False)[0]


class SelfAttentionLayer(nn.Module):
    """Post-norm transformer encoder layer (DETR's): ``x = LN(x + MHA(x + pos, x + pos, x));
    x = LN(x + FFN(x))`` -- the depth predictor's one-layer depth encoder."""

    def __init__(self, dim: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = FFN(dim, ffn, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.drop1, self.drop2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x, pos):
        x = self.norm1(x + self.drop1(attend(self.attn, x + pos, x + pos, x)))
        return self.norm2(x + self.drop2(self.ffn(x)))


# ---- depth predictor ---------------------------------------------------------------------------
class DepthPredictor(nn.Module):
    """MonoDETR's depth predictor as Mono3DVG uses it (module docstring).

    ``forward(maps [(B, C, H_l, W_l)], pos_d (1, HdWd, C))`` -> depth logits (B, K + 1, Hd, Wd),
    depth embedding E_D (B, HdWd, C), weighted depth D_w (B, Hd, Wd)."""

    def __init__(self, dim: int, levels: int, depth_level: int, heads: int, ffn: int,
                 dropout: float):
        super().__init__()
        self.d = int(depth_level)
        self.finer = self.d > 0                       # a stride-8 level below the depth level
        self.coarser = self.d + 1 < levels
        self.proj = nn.Sequential(nn.Conv2d(dim, dim, 1), group_norm(dim))
        self.down = nn.Sequential(nn.Conv2d(dim, dim, 3, 2, 1), group_norm(dim)) \
            if self.finer else None
        self.up = nn.Sequential(nn.Conv2d(dim, dim, 1), group_norm(dim)) if self.coarser else None
        self.head = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), group_norm(dim), nn.ReLU(),
                                  nn.Conv2d(dim, dim, 3, padding=1), group_norm(dim), nn.ReLU())
        self.classifier = nn.Conv2d(dim, DEPTH_BINS + 1, 1)
        self.encoder = SelfAttentionLayer(dim, heads, ffn, dropout)
        self.depth_embed = nn.Embedding(int(DEPTH_MAX) + 1, dim)   # one row a metre
        self.register_buffer("bin_values", lid_bin_values(), persistent=False)

    def forward(self, maps: list, pos_d: torch.Tensor):
        x = maps[self.d]
        size = x.shape[-2:]
        srcs = [self.proj(x)]
        if self.down is not None:
            srcs.append(_fit(self.down(maps[self.d - 1]), size))
        if self.up is not None:
            srcs.append(self.up(F.interpolate(maps[self.d + 1], size=size, mode="nearest")))
        x = self.head(torch.stack(srcs).mean(0))                                # (B, C, Hd, Wd)
        logits = self.classifier(x)                                             # (B, K+1, Hd, Wd)
        weighted = (logits.softmax(1) * self.bin_values.view(1, -1, 1, 1)).sum(1)  # (B, Hd, Wd)
        tokens = self.encoder(x.flatten(2).transpose(1, 2), pos_d)              # (B, HdWd, C)
        return logits, tokens + self.embed_depth(weighted.flatten(1)), weighted

    def embed_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """(B, N) metres -> (B, N, C): the per-metre table, linearly interpolated."""
        d = depth.clamp(0, DEPTH_MAX)
        lo = d.floor()
        frac = (d - lo)[..., None]
        lo = lo.long()
        hi = (lo + 1).clamp(max=self.depth_embed.num_embeddings - 1)
        return self.depth_embed(lo) * (1 - frac) + self.depth_embed(hi) * frac


def _fit(x: torch.Tensor, size) -> torch.Tensor:
    return x if tuple(x.shape[-2:]) == tuple(size) else \
        F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


# ---- visual encoder, adapter, decoder ----------------------------------------------------------
class CellDeformAttention(DeformBranch):
    """Multi-scale deformable attention of every cell around itself (the encoder's and the
    adapter's): DeformBranch's parameters and initialisation, but the value projected once on
    the flattened memory and sampled per head (:func:`t2s.models.deform_attn.ms_deform_attn`)
    -- the same values; with as many queries as cells this reads ``C / heads`` channels a
    sample instead of ``C``.

    ``forward(query (B, S, C), anchors (S, 2), value (B, S, C), shapes)`` -> (B, S, C)."""

    def forward(self, query, anchors, value, shapes):
        b, s, c = query.shape
        hh, nl, npt = self.heads, self.levels, self.points
        if len(shapes) != nl:
            raise ValueError(f"cell attention built for {nl} levels got {len(shapes)}")
        delta = self.offsets(query).view(b, s, hh, nl, npt, 2)       # in cells of each level
        attn = self.weights(query).view(b, s, hh, nl * npt).softmax(-1).view(b, s, hh, nl, npt)
        omega = level_normalizer(shapes, query.device, query.dtype)            # (L, 2) as (W, H)
        loc = anchors[None, :, None, None, None, :] + delta / omega[None, None, None, :, None, :]
        v = self.value_proj(value).view(b, s, hh, c // hh)
        return self.out_proj(ms_deform_attn(v, shapes, loc, attn))


class VisualEncoderLayer(nn.Module):
    """``forward(v (B, S, C), pos (1, S, C), anchors (S, 2), shapes, tokens, pad)`` -> (B, S, C):
    deformable self-attention around each cell, text cross-attention, FFN (post-norm)."""

    def __init__(self, dim, heads, levels, points, ffn, dropout):
        super().__init__()
        self.deform = CellDeformAttention(dim, heads, levels, points)
        self.text = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = FFN(dim, ffn, dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))
        self.drops = nn.ModuleList(nn.Dropout(dropout) for _ in range(3))

    def forward(self, v, pos, anchors, shapes, tokens, pad):
        v = self.norms[0](v + self.drops[0](self.deform(v + pos, anchors, v, shapes)))
        v = self.norms[1](v + self.drops[1](attend(self.text, v + pos, tokens, tokens, pad)))
        return self.norms[2](v + self.drops[2](self.ffn(v)))


class TextGuidedAdapter(nn.Module):
    """The text-guided adapter (module docstring): ``forward(v, pos, anchors, shapes, tokens,
    pad, depth)`` -> adapted visual memory V' (B, S, C), adapted depth E' (B, HdWd, C) and the
    pixel score s (B, Hd, Wd)."""

    def __init__(self, dim, heads, levels, points, depth_level, dropout):
        super().__init__()
        self.d = int(depth_level)
        self.img2text = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.adapt_proj, self.orig_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.tf_scale = nn.Parameter(torch.tensor([TF_SCALE]))
        self.tf_sigma = nn.Parameter(torch.tensor([TF_SIGMA]))
        self.img2img = CellDeformAttention(dim, heads, levels, points)
        self.norm_img, self.norm_ctx = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.depth2text = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.depth2depth = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm_depth, self.norm_depth_ctx = nn.LayerNorm(dim), nn.LayerNorm(dim)

    def score(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Gaussian of the cosine between the projected cells and their text context (B, N)."""
        cos = (F.normalize(self.orig_proj(x), dim=-1) * F.normalize(self.adapt_proj(a), dim=-1)
               ).sum(-1)
        return self.tf_scale * torch.exp(-(1 - cos).pow(TF_POW) / (2 * self.tf_sigma ** 2))

    def spread(self, s: torch.Tensor, shapes) -> torch.Tensor:
        """Score map (B, Hd, Wd) -> every level's cells (B, S): finer levels bilinear
        upsampled, coarser ones adaptive max-pooled."""
        out = []
        for i, hw in enumerate(shapes):
            if i < self.d:
                m = F.interpolate(s[:, None], size=hw, mode="bilinear", align_corners=False)
            elif i > self.d:
                m = F.adaptive_max_pool2d(s[:, None], hw)
            else:
                m = s[:, None]
            out.append(m.flatten(1))
        return torch.cat(out, 1)

    def forward(self, v, pos, anchors, shapes, tokens, pad, depth):
        sizes = [h * w for h, w in shapes]
        parts, pos_parts = list(v.split(sizes, 1)), pos.split(sizes, 1)
        x = parts[self.d]                                                      # (B, HdWd, C)
        a = attend(self.img2text, x + pos_parts[self.d], tokens, tokens, pad)
        s = self.score(x, a)                                                   # (B, HdWd)
        hd, wd = shapes[self.d]
        s_map = s.view(-1, hd, wd)
        parts[self.d] = x + a
        query = torch.cat(parts, 1) + pos
        ctx = self.img2img(query, anchors, v, shapes)
        visual = (self.norm_img(v) + self.norm_ctx(ctx)) * self.spread(s_map, shapes)[..., None]
        q = depth + attend(self.depth2text, depth, tokens, tokens, pad)
        dctx = attend(self.depth2depth, q, q, depth)
        depth_adapted = (self.norm_depth(depth) + self.norm_depth_ctx(dctx)) * s[..., None]
        return visual, depth_adapted, s_map


class DTVDecoderLayer(nn.Module):
    """Depth-text-visual stacking attention (module docstring): ``forward(h, q_pos, ref
    (B, Nq, 2), visual maps, depth keys E', depth values E_D, tokens, pad)`` -> h (B, Nq, C),
    sampling locations and weights of the visual step."""

    def __init__(self, dim, heads, levels, points, ffn, dropout):
        super().__init__()
        self.depth = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.text = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.visual = DeformBranch(dim, heads, levels, points)
        self.ffn = FFN(dim, ffn, dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(4))
        self.drops = nn.ModuleList(nn.Dropout(dropout) for _ in range(4))

    def forward(self, h, q_pos, ref, maps, depth_keys, depth_values, tokens, pad):
        t = self.norms[0](self.drops[0](attend(self.depth, h, depth_keys, depth_values)))
        t = self.norms[1](self.drops[1](attend(self.text, t + q_pos, tokens, tokens, pad)))
        out, loc, weights = self.visual(t + q_pos, ref, maps)
        h = self.norms[2](h + self.drops[2](out))
        return self.norms[3](h + self.drops[3](self.ffn(h))), loc, weights


class MonoHead(nn.Module):
    """Mono3DVG's grounding heads (+ the project's referring logit): ``forward(h (B, Nq, C),
    ref (B, Nq, 2))`` -> {"logit" (B, Nq), "class" (B, Nq, Ncls), "center" (B, Nq, 2),
    "lrtb" (B, Nq, 4), "log_size" (B, Nq, 3) (w, h, l), "heading" (B, Nq, 24), "depth_raw"
    (B, Nq, 2)}."""

    def __init__(self, dim: int, num_classes: int):
        super().__init__()
        self.ref = nn.Linear(dim, 1)
        self.cls = nn.Linear(dim, num_classes)
        self.box2d = mlp(dim, 6, 3)
        self.size = mlp(dim, 3, 2)
        self.heading = mlp(dim, 2 * HEADING_BINS, 2)
        self.depth = mlp(dim, 2, 2)
        nn.init.constant_(self.ref.bias, prior_bias(0.01))
        nn.init.constant_(self.cls.bias, prior_bias(0.01))
        nn.init.constant_(self.box2d[-1].bias[2:], LRTB_BIAS)

    def forward(self, h: torch.Tensor, ref: torch.Tensor) -> dict:
        raw = self.box2d(h)                                                    # (B, Nq, 6)
        box = torch.cat([raw[..., :2] + inverse_sigmoid(ref), raw[..., 2:]], -1).sigmoid()
        return {"logit": self.ref(h)[..., 0], "class": self.cls(h), "center": box[..., :2],
                "lrtb": box[..., 2:], "log_size": self.size(h).clamp(*LOG_SIZE_RANGE),
                "heading": self.heading(h), "depth_raw": self.depth(h)}


def estimate_depth(head: dict, weighted: torch.Tensor, fy: torch.Tensor, image_h: float):
    """Mono3DVG's depth: the mean of the regressed depth ``1 / sigmoid(raw) - 1``, the
    geometric depth ``h3d f_y / h2d`` and the weighted depth map at the (detached) centre ->
    (B, Nq) metres."""
    reg = 1.0 / (head["depth_raw"][..., 0].sigmoid() + 1e-6) - 1.0
    h2d = ((head["lrtb"][..., 2] + head["lrtb"][..., 3]) * image_h).clamp(min=1.0)
    geo = head["log_size"][..., 1].exp() / h2d * fy[:, None]
    grid = (head["center"].detach() * 2 - 1)[:, :, None, :]                   # (B, Nq, 1, 2)
    sampled = F.grid_sample(weighted[:, None], grid, mode="bilinear",
                            align_corners=True)[:, 0, :, 0]                   # (B, Nq)
    return (reg + geo + sampled) / 3


# ---- the model ---------------------------------------------------------------------------------
class Mono3DVGTR(nn.Module):
    """See the module docstring; parts built by :func:`build_mono3dvg` and passed in.
    ``forward(batch, drop=())`` as TSFormer's (docs/interfaces.md)."""

    def __init__(self, encoders: dict, text_encoder: nn.Module, depth: DepthPredictor,
                 encoder_layers, adapter: TextGuidedAdapter, decoder: DTVDecoderLayer,
                 head: MonoHead, dim: int, levels: int, num_queries: int, pc_range,
                 text_free: bool = False):
        super().__init__()
        if set(encoders) != {"camera"}:
            raise ValueError(f"Mono3DVG-TR is monocular: it takes the camera only, got "
                             f"{sorted(encoders)}")
        self.modalities = ("camera",)
        self.encoders = nn.ModuleDict(encoders)
        self.text_encoder, self.text_free = text_encoder, text_free
        self.depth, self.adapter, self.decoder, self.head = depth, adapter, decoder, head
        self.encoder = nn.ModuleList(encoder_layers)
        self.level_embed = nn.Parameter(torch.randn(levels, dim))
        self.query_embed = nn.Embedding(num_queries, dim)
        self.ref_point = nn.Linear(dim, 2)
        nn.init.xavier_uniform_(self.ref_point.weight)
        nn.init.zeros_(self.ref_point.bias)
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def positions(self, shapes, dtype):
        """Sine embedding of every cell's centre plus its level embedding (1, S, C), the
        centres (S, 2) and the depth level's sine embedding alone (1, HdWd, C)."""
        dev, dim = self.level_embed.device, self.level_embed.shape[1]
        cells = cell_grid(shapes, dev, dtype)                                   # (S, 2)
        sine = sine_embed(cells[None], num_feats=dim // 2)                       # (1, S, C)
        level = torch.cat([self.level_embed[i, None].expand(h * w, -1).to(dtype)
                           for i, (h, w) in enumerate(shapes)])
        sizes = [h * w for h, w in shapes]
        return sine + level[None], cells, sine.split(sizes, 1)[self.depth.d]

    def forward(self, batch: dict, drop=()) -> dict:
        present = present_modalities(self.modalities, drop)
        prompts = list(batch["prompts"])
        b = len(prompts)
        text = self.text_encoder([""] * b if self.text_free else prompts)
        tokens, pad = text.tokens, safe_key_padding(text.pad_mask)
        maps = run_encoders(self.encoders, batch, present, self.pc_range.device)["camera"]
        if batch.get("lidar2img") is None:
            raise ValueError("Mono3DVG-TR needs batch['lidar2img'] (its boxes go back to the "
                             "ego frame through the calibration)")
        lidar2img = torch.as_tensor(batch["lidar2img"], dtype=torch.float32,
                                    device=self.pc_range.device)
        image_hw = batch.get("image_hw")
        image_hw = tuple(int(v) for v in (batch["images"].shape[-2:] if image_hw is None
                                          else image_hw))

        memory, shapes = flatten_maps(maps)                                     # (B, S, C)
        pos, cells, pos_d = self.positions(shapes, memory.dtype)
        depth_logits, depth_tokens, weighted = self.depth(maps, pos_d)
        for layer in self.encoder:
            memory = layer(memory, pos, cells, shapes, tokens, pad)
        visual, depth_keys, _ = self.adapter(memory, pos, cells, shapes, tokens, pad,
                                             depth_tokens)

        q_pos = self.query_embed.weight[None].expand(b, -1, -1)                 # (B, Nq, C)
        ref = self.ref_point(q_pos).sigmoid()                                   # (B, Nq, 2)
        h, _, _ = self.decoder(torch.zeros_like(q_pos), q_pos, ref, unflatten(visual, shapes),
                               depth_keys, depth_tokens, tokens, pad)
        out = self.head(h, ref)
        fy = focal_lengths(lidar2img)[:, 1]
        depth = estimate_depth(out, weighted, fy, float(image_hw[0]))            # (B, Nq)
        k = out["heading"][..., :HEADING_BINS].argmax(-1)                        # (B, Nq)
        res = out["heading"][..., HEADING_BINS:].gather(-1, k[..., None])[..., 0]
        codes = decode_camera_boxes(out["center"], depth, out["log_size"],
                                    bin_to_heading(k, res), lidar2img, image_hw)  # (B, Nq, 8)
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        ref3 = ((codes[..., :3] - lo) / (hi - lo)).clamp(0, 1).detach()
        mono = {"center": out["center"], "lrtb": out["lrtb"],
                "depth": torch.stack([depth, out["depth_raw"][..., 1]], -1),
                "heading": out["heading"], "depth_logits": depth_logits,
                "lidar2img": lidar2img, "image_hw": image_hw}
        return {"logits": out["logit"][None], "boxes": codes[None],
                "class_logits": out["class"][None], "ref_points": ref3[None],
                "extras": {"modalities": present, "mono": mono, "gates": None,
                           "gates_per_query": None, "sampling": {}}}


# ---- the criterion -----------------------------------------------------------------------------
def _area(x: torch.Tensor) -> torch.Tensor:
    return (x[:, 2] - x[:, 0]).clamp_min(0) * (x[:, 3] - x[:, 1]).clamp_min(0)


def giou_2d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of aligned boxes (K, 4) x1 y1 x2 y2 -> (K,)."""
    iw = (torch.minimum(a[:, 2], b[:, 2]) - torch.maximum(a[:, 0], b[:, 0])).clamp_min(0)
    ih = (torch.minimum(a[:, 3], b[:, 3]) - torch.maximum(a[:, 1], b[:, 1])).clamp_min(0)
    inter = iw * ih
    union = _area(a) + _area(b) - inter
    ew = torch.maximum(a[:, 2], b[:, 2]) - torch.minimum(a[:, 0], b[:, 0])
    eh = torch.maximum(a[:, 3], b[:, 3]) - torch.minimum(a[:, 1], b[:, 1])
    enclosing = (ew * eh).clamp_min(1e-9)
    iou = inter / union.clamp_min(1e-9)
    return iou - (enclosing - union) / enclosing


def lrtb_to_xyxy(center: torch.Tensor, lrtb: torch.Tensor) -> torch.Tensor:
    return torch.stack([center[..., 0] - lrtb[..., 0], center[..., 1] - lrtb[..., 2],
                        center[..., 0] + lrtb[..., 1], center[..., 1] + lrtb[..., 3]], -1)


class Mono3DVGCriterion(GroundingCriterion):
    """The project's grounding criterion (Eq. 24-25) on the ego boxes plus Mono3DVG's camera
    terms on the same matched pairs (module docstring).

    ``forward(outputs, targets, num_targets=None)`` -> the parent's keys (``total``, ``cls``,
    ``l1``, ``giou``, ``class``, ...) plus ``center``, ``box2d``, ``giou2d``, ``depth``,
    ``heading``, ``depth_map`` (weighted)."""

    def __init__(self, *, w_center: float = W_CENTER, w_box2d: float = W_BOX2D,
                 w_giou2d: float = W_GIOU2D, w_depth: float = W_DEPTH,
                 w_heading: float = W_HEADING, w_depth_map: float = W_DEPTH_MAP, **kw):
        super().__init__(**kw)
        self.w_center, self.w_box2d, self.w_giou2d = w_center, w_box2d, w_giou2d
        self.w_depth, self.w_heading, self.w_depth_map = w_depth, w_heading, w_depth_map

    def forward(self, outputs: dict, targets, num_targets: float | None = None) -> dict:
        mono = (outputs.get("extras") or {}).get("mono")
        if mono is None:
            raise ValueError("Mono3DVGCriterion: outputs['extras'] needs 'mono' (a "
                             "model.head = mono3dvg model)")
        out, m, tboxes, num_targets = self.set_losses(outputs, targets, num_targets)
        last = self._layers(outputs)[0].shape[0] - 1
        camera = {**self.loss_camera(mono, m, tboxes, num_targets, layer=last),
                  "depth_map": self.w_depth_map * self.loss_depth_map(mono, tboxes)}
        out.update(camera)
        out["total"] = out["total"] + sum(camera.values())
        out["num_targets"] = torch.tensor(num_targets)
        return out

    def loss_camera(self, mono: dict, m, tboxes, num_targets: float, layer: int = 0) -> dict:
        """Centre, 2D box, depth and heading terms of decoder layer ``layer``'s matched pairs
        whose target is in front of the camera (sums / referred boxes, as Mono3DVG)."""
        keys = ("center", "box2d", "giou2d", "depth", "heading")
        anchor = sum(mono[k].sum() * 0.0 for k in ("center", "lrtb", "depth", "heading"))
        if not m.count:
            return {k: anchor for k in keys}
        last = m.li == layer                                                     # (K_all,)
        bi, qi = m.bi[last], m.qi[last]
        if not bi.numel():
            return {k: anchor for k in keys}
        tgt = m.gather(tboxes)[last]                                             # (K, 7)
        t = camera_targets(tgt, mono["lidar2img"][bi], mono["image_hw"])
        ok = t["valid"].to(tgt)                                                  # (K,)
        center, lrtb = mono["center"][bi, qi], mono["lrtb"][bi, qi]             # (K, 2), (K, 4)
        depth, logvar = mono["depth"][bi, qi].unbind(-1)
        heading = mono["heading"][bi, qi]                                        # (K, 24)
        tb, tr = heading_to_bin(t["alpha"])
        res = heading[:, HEADING_BINS:].gather(1, tb[:, None])[:, 0]
        per_pair = {
            "center": self.w_center * (center - t["center"]).abs().sum(-1),
            "box2d": self.w_box2d * (lrtb - t["lrtb"]).abs().sum(-1),
            "giou2d": self.w_giou2d * (1 - giou_2d(lrtb_to_xyxy(center, lrtb),
                                                   lrtb_to_xyxy(t["center"], t["lrtb"]))),
            "depth": self.w_depth * (math.sqrt(2) * torch.exp(-logvar) *
                                     (depth - t["depth"]).abs() + logvar),
            "heading": self.w_heading * (F.cross_entropy(heading[:, :HEADING_BINS], tb,
                                                         reduction="none") + (res - tr).abs()),
        }
        return {k: (v * ok).sum() / num_targets + anchor for k, v in per_pair.items()}

    def loss_depth_map(self, mono: dict, tboxes) -> torch.Tensor:
        """Focal loss of the depth-map bins (alpha 0.25, gamma 2), foreground x 13, background
        x 1, summed over every cell of the batch and divided by their number."""
        logits = mono["depth_logits"]                                            # (B, K+1, H, W)
        b, _, hd, wd = logits.shape
        bins, fg = [], []
        for i in range(b):
            boxes = tboxes[i]
            if len(boxes):
                t = camera_targets(boxes, mono["lidar2img"][i:i + 1].expand(len(boxes), -1, -1),
                                   mono["image_hw"])
                keep = t["valid"]
                bi, fi = depth_map_targets(t["box2d"][keep].detach(), t["depth"][keep].detach(),
                                           (hd, wd), mono["image_hw"])
            else:
                bi = torch.full((hd, wd), DEPTH_BINS, dtype=torch.long, device=logits.device)
                fi = torch.zeros(hd, wd, dtype=torch.bool, device=logits.device)
            bins.append(bi), fg.append(fi)
        bins, fg = torch.stack(bins), torch.stack(fg)                             # (B, H, W)
        logp = F.log_softmax(logits, 1).gather(1, bins[:, None])[:, 0]           # (B, H, W)
        focal = -DM_ALPHA * (1 - logp.exp()).pow(DM_GAMMA) * logp
        weight = torch.where(fg, torch.full_like(focal, FG_WEIGHT),
                             torch.full_like(focal, BG_WEIGHT))
        return (focal * weight).sum() / focal.numel()


# ---- from the config ---------------------------------------------------------------------------
def depth_level_of(strides) -> int:
    """Index of the FPN level whose stride is nearest to DEPTH_STRIDE (in log scale)."""
    return min(range(len(strides)), key=lambda i: abs(math.log2(strides[i] / DEPTH_STRIDE)))


def check_mono3dvg(cfg) -> None:
    """``model.head = mono3dvg``: the camera alone, no text FPN injection."""
    if tuple(cfg.modalities) != ("camera",):
        raise ValueError(f"model.head = 'mono3dvg' is monocular: model.sensors must be 'C', "
                         f"got model.sensors = {cfg.sensors!r}")
    if cfg.text_fpn != "none":
        raise ValueError(f"model.head = 'mono3dvg' reads the text in its own adapter and "
                         f"decoder: model.text_fpn must be 'none', got {cfg.text_fpn!r}")


def build_mono3dvg(cfg, text_encoder: nn.Module) -> Mono3DVGTR:
    """Mono3DVG-TR from a validated :class:`t2s.models.config.ModelConfig`: the camera encoder,
    ``dim``, ``num_heads``, ``num_points``, ``ffn_dim``, ``dropout``, ``camera_levels``,
    ``num_queries``, ``num_classes``, ``point_range``, ``text_encoder``."""
    encoders = build_encoders(cfg)
    levels = int(cfg.camera_levels)
    strides = list(getattr(encoders["camera"], "strides", [8 * 2 ** i for i in range(levels)]))
    d = depth_level_of(strides)
    dim, heads, pts, ffn, drop = cfg.dim, cfg.num_heads, cfg.num_points, cfg.ffn_dim, cfg.dropout
    return Mono3DVGTR(
        encoders, text_encoder, DepthPredictor(dim, levels, d, heads, ffn, drop),
        [VisualEncoderLayer(dim, heads, levels, pts, ffn, drop) for _ in range(ENCODER_LAYERS)],
        TextGuidedAdapter(dim, heads, levels, pts, d, drop),
        DTVDecoderLayer(dim, heads, levels, pts, ffn, drop), MonoHead(dim, cfg.num_classes),
        dim, levels, cfg.num_queries, cfg.point_range, text_free=cfg.text_encoder == "none")


def mono3dvg_criterion(run_cfg) -> Mono3DVGCriterion:
    """The criterion of a run's config: ``train.loss`` for the grounding terms, Mono3DVG's
    release weights (module constants) for the camera terms."""
    loss = run_cfg.train.loss
    return Mono3DVGCriterion(w_cls=loss.w_cls, w_l1=loss.w_l1, w_iou=loss.w_iou,
                             lambda_aux=loss.lambda_aux, w_class=loss.w_class,
                             cls_loss=loss.cls_loss, focal_alpha=loss.focal_alpha,
                             focal_gamma=loss.focal_gamma, giou_enclosing=loss.giou_enclosing,
                             heatmap_weight=0.0, giou_yaw=loss.giou_yaw)


HEADS.register("mono3dvg")(HeadSpec(model=build_mono3dvg, criterion=mono3dvg_criterion,
                                    check=check_mono3dvg))
