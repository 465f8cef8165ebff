"""Moving a collated batch (t2s.data.dataset.collate) to a device, for training and inference."""
from __future__ import annotations

import torch


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch with its tensors on ``device`` (images, lidar2img, the point lists, the
    targets); the batch itself on the CPU."""
    device = torch.device(device)
    if device.type == "cpu":
        return batch
    out = dict(batch)
    for k in ("images", "lidar2img"):
        if out.get(k) is not None:
            out[k] = out[k].to(device, non_blocking=True)
    for k in ("lidar", "radar"):
        if out.get(k) is not None:
            out[k] = [t.to(device, non_blocking=True) for t in out[k]]
    out["targets"] = [{kk: vv.to(device) for kk, vv in t.items()} for t in out["targets"]]
    return out
