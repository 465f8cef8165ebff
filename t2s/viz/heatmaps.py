"""What the model looks at: per-sensor BEV responses against the fused one, deformable
sampling locations (LRPS against MAFS), SPMA gates per prompt type.

Definitions (the paper shows these figures without defining the maps; our choices):

* **Response of a sensor** at a BEV cell = ``max(0, cos(F_m(cell), t))``: cosine similarity
  of the sensor's first-level feature at that cell with the prompt's global text embedding
  ``t`` (both C-dimensional in TSFormer), so it shows where a sensor's features agree with
  the prompt. LiDAR and radar maps are BEV already; the camera is brought to BEV by sampling
  its first FPN level at the projection of each cell centre (at the middle height of the
  point range, like the DETR3D sampler; cells behind the camera or outside the image are 0).
* **Fused response** = the sum of the sensors' responses weighted by the SPMA sample-level
  gates (``extras["gates"]``; uniform weights for fusions without gates).  When the model
  has the text-conditioned query heatmap (``query_init="heatmap"``), its sigmoid is shown
  as well (that one is what places the reference points).
* **Sampling locations**: the last decoder layer's deformable sampling points of the chosen
  queries (``extras["sampling"][m]["locations"]``, (x, y) in [0, 1] of the BEV range),
  converted to metres, marker area proportional to the attention weight.
"""
from __future__ import annotations

import numpy as np

from ..geometry import box_corners
from .canvas import subplots
from .plots import BEV_RANGE, cue_label

MOD_LABELS = {"camera": "camera", "lidar": "LiDAR", "radar": "radar"}


def _cos_map(feat, text):
    """feat (C, H, W), text (C,) -> (H, W) clamp(cos, 0)."""
    import torch
    f = torch.nn.functional.normalize(feat, dim=0)
    t = torch.nn.functional.normalize(text, dim=0)
    return torch.clamp(torch.einsum("chw,c->hw", f, t), min=0.0)


def camera_to_bev(feat, lidar2img, image_hw, pc_range, size):
    """Sample a camera feature map (C, h, w) at the projections of a BEV grid's cell centres.

    ``size`` (ny, nx); rows along +y from ``y_min``, columns along +x from ``x_min`` (the
    BEV layout of docs/interfaces.md). Returns (C, ny, nx); invisible cells are 0.
    """
    import torch
    ny, nx = size
    x0, y0, z0, x1, y1, z1 = [float(v) for v in pc_range]
    xs = x0 + (torch.arange(nx, dtype=torch.float32) + 0.5) * (x1 - x0) / nx
    ys = y0 + (torch.arange(ny, dtype=torch.float32) + 0.5) * (y1 - y0) / ny
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    pts = torch.stack([gx, gy, torch.full_like(gx, (z0 + z1) / 2), torch.ones_like(gx)], -1)
    cam = pts.reshape(-1, 4) @ torch.as_tensor(lidar2img, dtype=torch.float32).T   # (N, 4)
    depth = cam[:, 2]
    uv = cam[:, :2] / depth.clamp(min=1e-5)[:, None]
    H, W = image_hw
    grid = torch.stack([uv[:, 0] / W * 2 - 1, uv[:, 1] / H * 2 - 1], -1)
    visible = (depth > 1e-5) & (grid.abs() <= 1).all(-1)
    out = torch.nn.functional.grid_sample(feat[None], grid[None, None], align_corners=False)
    out = out[0, :, 0] * visible[None].float()                                      # (C, N)
    return out.reshape(-1, ny, nx)


def bev_responses(model, batch, drop=(), index: int = 0) -> dict:
    """{"camera"/"lidar"/"radar": (ny, nx), "fused": (ny, nx)[, "query heatmap"]} as numpy,
    for sample ``index`` of ``batch`` (see the module docstring for the definitions)."""
    import torch
    model.eval()
    with torch.no_grad():
        present = tuple(m for m in model.modalities if m not in set(drop))
        prompts = list(batch["prompts"])
        text = model.text_encoder([""] * len(prompts) if model.text_free else prompts)
        feats = model.encode(batch, present)
        out = model(batch, drop=drop)
    t = text.global_[index]
    size = None
    for m in ("lidar", "radar"):
        if m in feats:
            size = tuple(feats[m][0].shape[-2:])
            break
    size = size or (64, 64)
    resp = {}
    for m in present:
        f = feats[m][0][index]
        if m == "camera":
            f = camera_to_bev(f, batch["lidar2img"][index], batch["image_hw"],
                              model.pc_range.cpu(), size)
        elif tuple(f.shape[-2:]) != size:
            f = torch.nn.functional.interpolate(f[None], size=size, mode="bilinear",
                                                align_corners=False)[0]
        resp[m] = _cos_map(f, t).numpy()
    gates = out["extras"].get("gates")
    mods = list(model.modalities)
    if gates is not None:
        w = {m: float(gates[index, mods.index(m)]) for m in present}
    else:
        w = {m: 1.0 / len(present) for m in present}
    resp["fused"] = sum(w[m] * resp[m] for m in present)
    heat = out["extras"].get("heatmap")
    if heat is not None:
        resp["query heatmap"] = torch.sigmoid(heat[index, 0]).numpy()
    return resp


def _bev_axes(ax, bev_range=BEV_RANGE, labels: bool = True):
    """A bird's-eye view in the LiDAR frame: x (forward) up, y (left) to the left, metres."""
    x0, x1, y0, y1 = bev_range
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    if labels:
        ax.set_xlabel("y (m, left +)", fontsize=8)
        ax.set_ylabel("x (m, forward)", fontsize=8)


def _draw_boxes(ax, boxes, colour="w", lw=1.2):
    from matplotlib.patches import Polygon

    boxes = np.asarray(boxes, dtype=float).reshape(-1, 7)
    if len(boxes):
        for c in box_corners(boxes)[:, :4, :2]:
            ax.add_patch(Polygon(c[:, ::-1], closed=True, fill=False, ec=colour, lw=lw))


def plot_bev_responses(resp: dict, boxes=None, bev_range=BEV_RANGE, title=None):
    """One panel per map (own colour scale each, like the paper's figure), GT boxes on top."""
    names = list(resp)
    fig, axes = subplots(1, len(names), figsize=(2.9 * len(names), 3.3))
    x0, x1, y0, y1 = bev_range
    for ax, name in zip(np.atleast_1d(axes), names):
        h = np.asarray(resp[name])            # (ny, nx): rows +y, cols +x
        im = ax.imshow(h.T[::-1, ::-1], extent=(y1, y0, x0, x1), cmap="inferno",
                       interpolation="nearest", vmin=0.0)
        if boxes is not None:
            _draw_boxes(ax, boxes, "c")
        _bev_axes(ax, bev_range)
        ax.set_title(f"{MOD_LABELS.get(name, name)} (max {h.max():.2f})", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    if title:
        fig.suptitle(_wrap(title, fig), fontsize=9)
    fig.tight_layout()
    return fig


def _wrap(title: str, fig) -> str:
    import textwrap
    width = max(40, int(fig.get_figwidth() * 14))
    return "\n".join(textwrap.wrap(title, width))


def top_queries(outputs, index: int = 0, k: int = 1) -> np.ndarray:
    """Indices of the ``k`` highest-scoring queries (last decoder layer) of sample ``index``."""
    import torch
    scores = torch.sigmoid(outputs["logits"][-1, index])
    return scores.argsort(descending=True)[:k].cpu().numpy()


def sampling_points(outputs, modality: str, queries, pc_range, index: int = 0):
    """BEV sampling points of ``queries``: ``(K, 2)`` metres (x, y) and ``(K,)`` weights.

    Only BEV modalities (LiDAR, radar); all heads, levels and points are pooled.
    """
    s = outputs["extras"]["sampling"].get(modality)
    if s is None or s.get("locations") is None:
        raise ValueError(f"no sampling locations for {modality!r} in the model output "
                         f"(sampled: {sorted(outputs['extras']['sampling'])})")
    loc = s["locations"][index, queries].reshape(-1, 2).cpu().numpy()      # (K, 2) in [0, 1]
    w = s.get("weights")
    w = (w[index, queries].reshape(-1).cpu().numpy() if w is not None
         else np.ones(len(loc)))
    x0, y0, _, x1, y1, _ = [float(v) for v in pc_range]
    xy = np.stack([x0 + loc[:, 0] * (x1 - x0), y0 + loc[:, 1] * (y1 - y0)], -1)
    return xy, w


def plot_sampling(panels: dict, boxes=None, lidar=None, bev_range=BEV_RANGE, title=None):
    """``panels``: {name: (xy (K, 2) metres, weights (K,)) or None}, e.g. LRPS and MAFS side by
    side on the same BEV axes (LiDAR grey, referred boxes blue, marker area by weight); a
    panel given None says it has no sampling points (no model of that kind)."""
    fig, axes = subplots(1, max(1, len(panels)), figsize=(3.8 * max(1, len(panels)), 4.0),
                         sharex=True, sharey=True, squeeze=False)
    for i, (ax, (name, pts)) in enumerate(zip(axes[0], panels.items())):
        if lidar is not None and len(lidar):
            ax.scatter(lidar[:, 1], lidar[:, 0], s=0.1, c="0.7", linewidths=0, rasterized=True)
        if boxes is not None:
            _draw_boxes(ax, boxes, "#1f77b4", lw=1.5)
        _bev_axes(ax, bev_range)
        if i:
            ax.set_ylabel("")
        if pts is None:
            ax.text(0.5, 0.5, f"{name}:\nno sampling points\n(no such model given)",
                    transform=ax.transAxes, ha="center", va="center", fontsize=8)
            ax.set_title(name, fontsize=9)
            continue
        xy, w = pts
        w = np.asarray(w, dtype=float)
        size = 4 + 60 * w / max(float(w.max()), 1e-9) if len(w) else 4
        ax.scatter(xy[:, 1], xy[:, 0], s=size, c="#d62728", alpha=0.6, linewidths=0)
        ax.set_title(f"{name}: {len(xy)} sampling points", fontsize=9)
    if title:
        fig.suptitle(_wrap(title, fig), fontsize=9)
    fig.tight_layout()
    return fig


def gates_by_prompt_type(gates, cues, modalities) -> dict:
    """Mean SPMA gate per modality for each required-cue group: {group: {modality: mean}}.

    ``gates`` (N, M) over ``modalities``; ``cues``: per prompt a cue tuple (or None).
    """
    gates = np.asarray(gates, dtype=float).reshape(len(cues), len(modalities))
    groups: dict = {}
    for g, c in zip(gates, cues):
        groups.setdefault(cue_label(c), []).append(g)
    return {k: {m: float(np.mean(np.stack(v)[:, j])) for j, m in enumerate(modalities)}
            for k, v in groups.items()}


def plot_gates(by_type: dict, title="SPMA gates per prompt type"):
    groups = list(by_type)
    mods = list(next(iter(by_type.values()))) if by_type else []
    fig, ax = subplots(figsize=(max(5.0, 1.2 * len(groups) + 2), 3.2))
    w = 0.8 / max(1, len(mods))
    for j, m in enumerate(mods):
        ax.bar(np.arange(len(groups)) + j * w, [by_type[g][m] for g in groups], w,
               label=MOD_LABELS.get(m, m))
    ax.set_xticks(np.arange(len(groups)) + 0.4 - w / 2, groups, rotation=25, ha="right",
                  fontsize=8)
    ax.set_ylabel("mean gate weight")
    ax.set_ylim(0, 1)
    ax.set_title(title + ("" if groups else " (model has no gates)"))
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
