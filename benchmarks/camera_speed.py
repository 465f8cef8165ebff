"""What the pretrained camera's batch-norm folding and frozen early blocks buy a `lite` step.

    .venv/bin/python benchmarks/camera_speed.py                  # about 3 minutes on 2 cores
    .venv/bin/python benchmarks/camera_speed.py --rounds 3 --threads 1

Variants of the ``lite`` preset (C+L+R5, batch 4, the EfficientNet-Lite0 camera with its
ImageNet weights), each the same model and the same forward pass up to float rounding:

    unfolded   batch norm frozen but run as its own operation after each convolution (as
               before t2s.models.efficientnet.conv_bn), nothing frozen
               (``model.camera_frozen_stages=-1``)
    folded     batch norm folded into the convolutions, nothing frozen
    frozen     folded, and the stem and the blocks through C2 (stride 4) not trained
               (``model.camera_frozen_stages=1``, the lite preset's)

Each measurement runs in a fresh process: the model built from the preset, batches of the
train split of a synthetic root (written once, 50 frames at image scale 0.25, unless
``--root``), ``--warmup`` steps, then ``--steps`` timed optimisation steps (forward, the
criterion, backward, fused AdamW) with ``--threads`` threads and the allocator setting of
``t2s train`` (``t2s.engine.train.keep_freed_memory``); data loading is not timed (the
batches are prepared before). Rounds alternate the order of the variants so that drifting load on a
shared machine hits all alike; a variant's rate is the median of its rounds. The last line is
``frozen vs unfolded: N x``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

VARIANTS = {"unfolded": ["model.camera_frozen_stages=-1"],
            "folded": ["model.camera_frozen_stages=-1"],
            "frozen": ["model.camera_frozen_stages=1"]}

ONE = r"""
import json, sys, time, torch
from t2s.config import load_config
from t2s.data.dataset import build_dataset, collate
from t2s.engine.train import build_optimizer, keep_freed_memory, set_train_mode
from t2s.models import build
root, threads, warmup, steps, fold = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1"
keep_freed_memory()           # as t2s train does
torch.set_num_threads(threads)
torch.manual_seed(0)
cfg = load_config("lite", [f"data.root={root}", *sys.argv[6:]])
model, criterion, _ = build(cfg)
cam = model.encoders["camera"].backbone
cam.fold_bn = fold
for block in cam._blocks:
    block.fold_bn = fold
set_train_mode(model, cfg.train.norm_eval)
optimizer = build_optimizer(model, cfg.train)
ds = build_dataset(cfg, cfg.data.train_split, train=True, seed=0)
bs = cfg.train.batch_size
batches = [collate([ds[(i * bs + j) % len(ds)] for j in range(bs)]) for i in range(4)]
def step(b):
    out = model(b)
    loss = criterion(out, b["targets"])["total"]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
for i in range(warmup):
    step(batches[i % 4])
t0 = time.perf_counter()
for i in range(steps):
    step(batches[i % 4])
dt = time.perf_counter() - t0
params = list(model.parameters())
print(json.dumps({"steps_per_s": steps / dt, "parameters": sum(p.numel() for p in params),
                  "trainable": sum(p.numel() for p in params if p.requires_grad)}))
"""


def measure(name: str, args, root: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, "-c", ONE, root, str(args.threads), str(args.warmup), str(args.steps),
           "0" if name == "unfolded" else "1", *VARIANTS[name]]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"error: variant {name} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default=None, help="synthetic root (default: 50 frames written once)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--json", default=None, help="also write the results to this file")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="t2s-camera-speed-") as tmp:
        root = args.root
        if root is None:
            root = str(Path(tmp) / "synth50")
            subprocess.run([sys.executable, "-m", "t2s", "synth", root, "--frames", "50",
                            "--seed", "0", "--image-scale", "0.25"], cwd=REPO, check=True,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True)
        print(f"[camera-speed] {os.cpu_count()} CPUs, {args.threads} threads, root {root}, "
              f"load {' '.join(f'{v:.2f}' for v in os.getloadavg())}", flush=True)
        rates = {n: [] for n in VARIANTS}
        info = {}
        for r in range(args.rounds):
            order = list(VARIANTS) if r % 2 == 0 else list(reversed(VARIANTS))
            for name in order:
                res = measure(name, args, root)
                rates[name].append(res["steps_per_s"])
                info[name] = {k: res[k] for k in ("parameters", "trainable")}
                print(f"[camera-speed] round {r + 1} {name:9s} {res['steps_per_s']:.3f} steps/s "
                      f"(trainable {res['trainable']:,} of {res['parameters']:,}), load "
                      f"{os.getloadavg()[0]:.2f}", flush=True)
    med = {n: statistics.median(v) for n, v in rates.items()}
    print("\n| variant | trainable / parameters | " + " | ".join(
        f"round {i + 1}" for i in range(args.rounds)) + " | median steps/s |")
    print("|---|---|" + "---|" * args.rounds + "---|")
    for n in VARIANTS:
        print(f"| {n} | {info[n]['trainable']:,} / {info[n]['parameters']:,} | "
              + " | ".join(f"{v:.3f}" for v in rates[n]) + f" | {med[n]:.3f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"rates": rates, "median": med, "models": info,
                                               "threads": args.threads, "time": time.time()},
                                              indent=1))
    print(f"folded vs unfolded: {med['folded'] / med['unfolded']:.2f} x")
    print(f"frozen vs unfolded: {med['frozen'] / med['unfolded']:.2f} x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
