"""Forward latency of every encoder on its own (median of repeated runs after a warm-up).

    .venv/bin/python benchmarks/encoder_speed.py --preset lite --threads 1 [--device cuda]

Inputs: the real VoD example frame 00549 (LiDAR, single-scan radar) when ../shared/vod_example
is present (else random clouds of the same size), images of the preset's size (VoD 1936x1216
times ``image_scale``), prompts of about the paper's mean length (20 words). Prints one line per
encoder: name, sizes, parameters, median ms.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from t2s.models.backbones import build_camera_encoder  # noqa: E402
from t2s.models.point_encoders import build_lidar_encoder, build_radar_encoder  # noqa: E402
from t2s.models.text import build_text_encoder  # noqa: E402

PROMPT = ("the cyclist riding away from us on the right side of the road next to the parked "
          "white car, moving faster than the pedestrian")


def _clouds(batch: int, device: str) -> tuple[list[torch.Tensor], list[torch.Tensor], str]:
    root = Path(os.environ.get("T2S_VOD_EXAMPLE", REPO.parent / "shared" / "vod_example"))
    lid = root / "lidar" / "training" / "velodyne" / "00549.bin"
    rad = root / "radar" / "training" / "velodyne" / "00549.bin"
    if lid.is_file() and rad.is_file():
        import numpy as np

        from t2s.data.calib import read_calib

        lidar = torch.from_numpy(np.fromfile(lid, dtype=np.float32).reshape(-1, 4).copy())
        radar = np.fromfile(rad, dtype=np.float32).reshape(-1, 7).copy()
        # radar xyz into the LiDAR frame through the camera (both calibs map sensor -> camera)
        cl = read_calib(root / "lidar" / "training" / "calib" / "00549.txt")
        cr = read_calib(root / "radar" / "training" / "calib" / "00549.txt")
        T = np.linalg.inv(cl.sensor_to_cam) @ cr.sensor_to_cam
        radar[:, :3] = radar[:, :3] @ T[:3, :3].T + T[:3, 3]
        radar = torch.from_numpy(radar)
        src = "VoD frame 00549"
    else:
        g = torch.Generator().manual_seed(0)
        lidar = torch.rand(170_000, 4, generator=g) * torch.tensor([60.0, 60.0, 6.0, 255.0]) - torch.tensor([5.0, 30.0, 3.0, 0.0])
        radar = torch.rand(300, 7, generator=g) * 40.0
        src = "random clouds"
    return [lidar.to(device)] * batch, [radar.to(device)] * batch, f"{src}: {len(lidar)} LiDAR / {len(radar)} radar points"


def _time(fn, reps: int, device: str) -> float:
    with torch.no_grad():
        for _ in range(2):
            fn()
        ts = []
        for _ in range(reps):
            if device == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            fn()
            if device == "cuda":
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t)
    return 1000 * statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="lite", choices=["tiny", "lite", "paper"])
    ap.add_argument("--batch", type=int, default=None, help="default: 4 (tiny/lite), 1 (paper)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--skip", default="", help="comma list of encoders to skip (camera,lidar,radar,minilm,clip,small)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from t2s.config import load_config

    m = load_config(a.preset).model
    B = a.batch or (1 if a.preset == "paper" else 4)
    scale = load_config(a.preset).data.image_scale
    H, W = int(round(1216 * scale)), int(round(1936 * scale))
    lidar, radar, src = _clouds(B, a.device)
    skip = set(filter(None, a.skip.split(",")))
    print(f"preset {a.preset}, batch {B}, {a.threads} thread(s), device {a.device}; {src}")
    rows = []
    if "camera" not in skip:
        cam = build_camera_encoder(m.camera_depth, m.dim, m.camera_levels,
                                   base_channels=m.camera_base_channels).to(a.device).eval()
        img = torch.randn(B, 3, H, W, device=a.device)
        rows.append((f"camera ResNet-{m.camera_depth}/{m.camera_base_channels} + FPN x{m.camera_levels}, {H}x{W}",
                     cam, lambda: cam(img)))
    if "lidar" not in skip:
        lid = build_lidar_encoder(point_range=m.point_range, pillar_size=m.lidar_pillar,
                                  bev_channels=m.lidar_bev_channels, bev_blocks=m.lidar_bev_blocks,
                                  bev_strides=(2,) * len(m.lidar_bev_channels), out_channels=m.dim,
                                  num_levels=m.lidar_levels).to(a.device).eval()
        rows.append((f"lidar pillars {tuple(m.lidar_pillar)} ({lid.nx}x{lid.ny}) + BEV CNN + FPN x{m.lidar_levels}",
                     lid, lambda: lid(lidar)))
    if "radar" not in skip:
        rad = build_radar_encoder(point_range=m.point_range, pillar_size=m.radar_pillar, out_channels=m.dim,
                                  num_levels=m.radar_levels).to(a.device).eval()
        rows.append((f"radar PFN [32,64] pillars {tuple(m.radar_pillar)} ({rad.nx}x{rad.ny})", rad, lambda: rad(radar)))
    prompts = [PROMPT] * B
    for name, kw in (("small", {}), ("minilm", {}), ("clip", {"random_init": True})):
        if name in skip:
            continue
        enc = build_text_encoder(name, m.dim, **kw).to(a.device).eval()
        rows.append((f"text {name}" + (" (ViT-B/32 tower, random weights)" if name == "clip" else ""),
                     enc, lambda enc=enc: enc(prompts)))
    for name, mod, fn in rows:
        n = sum(p.numel() for p in mod.parameters())
        print(f"{name:70s} {n / 1e6:8.2f} M params  {_time(fn, a.reps, a.device):9.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
