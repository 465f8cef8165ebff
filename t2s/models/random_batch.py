"""A random batch in the layout of ``t2s.data.dataset.collate``, for speed and device checks.

Speed does not depend on the values, and a comparison of two devices needs only the same
input on both: ``benchmarks/model_speed.py`` and ``benchmarks/cuda_check.py`` build their
inputs here.  Points lie uniformly in the default point range (LiDAR: x, y, z, intensity;
radar: x, y, z, RCS, v_r, v_r compensated, scan offset in -4..0), the camera is a pinhole with
a 90-degree horizontal field of view looking along LiDAR +x, and every frame has two targets
(a car and a pedestrian) for the criteria.
"""
from __future__ import annotations

import torch

PROMPTS = ("the moving cyclist about twenty metres ahead on the right", "the red car on the left")


def pinhole(h: int, w: int) -> torch.Tensor:
    """(4, 4) LiDAR-to-image matrix: focal w / 2 on both axes, principal point at the centre."""
    return torch.tensor([[w / 2, -w / 2, 0, 0], [h / 2, 0, -w / 2, 0], [1.0, 0, 0, 0],
                         [0, 0, 0, 1]])


def random_batch(hw: tuple[int, int], n_lidar: int, n_radar: int, seed: int = 0,
                 b: int = 1, prompts=PROMPTS) -> dict:
    """``b`` random frames of image size ``hw`` with ``n_lidar`` / ``n_radar`` points each."""
    g = torch.Generator().manual_seed(seed)
    h, w = hw
    lo, span = torch.tensor([0.0, -25.6, -3.0]), torch.tensor([51.2, 51.2, 5.0])
    lidar = [torch.cat([torch.rand(n_lidar, 3, generator=g) * span + lo,        # (N, 4)
                        torch.rand(n_lidar, 1, generator=g) * 255], 1) for _ in range(b)]
    radar = [torch.cat([torch.rand(n_radar, 3, generator=g) * span + lo,        # (M, 7)
                        torch.randn(n_radar, 3, generator=g),
                        -torch.randint(0, 5, (n_radar, 1), generator=g).float()], 1)
             for _ in range(b)]
    boxes = torch.tensor([[12.0, 3.0, -1.0, 4.0, 1.8, 1.5, 0.3],               # (2, 7) lidar frame
                          [25.0, -6.0, -0.8, 0.7, 0.6, 1.7, -1.2]])
    return {"images": torch.randn(b, 3, h, w, generator=g),                     # (B, 3, H, W)
            "lidar2img": pinhole(h, w)[None].repeat(b, 1, 1),                   # (B, 4, 4)
            "image_hw": (h, w), "lidar": lidar, "radar": radar,
            "prompts": [prompts[i % len(prompts)] for i in range(b)],
            "targets": [{"boxes": boxes.clone(), "labels": torch.tensor([0, 1])}
                        for _ in range(b)],
            "frame_ids": [f"{i:05d}" for i in range(b)]}
