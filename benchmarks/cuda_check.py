"""The CUDA path in one prepared run (issue 13), for a machine with a GPU.

Three parts, each timed and written to one JSON file (atomically, after every part, so a run
cut short keeps what it measured):

1. **Models on the GPU equal the CPU.**  The configurations the model tests build (the tiny
   sizes of tests/: every sampler x fusion on C+L+R5, every sensor subset, each baseline of
   configs/baselines/, and the ``lite`` and ``paper`` presets on reduced input, with their
   dropout set to 0 as tiny's so that train mode runs the same network on both devices) are
   built once on the CPU with seed 0, copied to the device, and compared:

   * eval mode, no gradients: every output tensor (``logits``, ``boxes``, ``class_logits``,
     ``ref_points``) within ``--rtol`` of the CPU's, as max|gpu - cpu| / max|cpu|;
   * train mode: the head's own criterion (``t2s.models.build``) on two targets, backward;
     the loss within ``--rtol``, every trainable parameter's gradient finite, and the
     gradients within ``--grad-rtol`` of the CPU's (max over parameters of
     max|g_gpu - g_cpu| / max|g_cpu|).

   TF32 is switched off for this part (``torch.backends.{cuda.matmul,cudnn}.allow_tf32``), so
   the comparison is float32 against float32.  A configuration that differs names itself in
   the output; the script's exit status is 1 when any does.
2. **The paper preset's frames per second at batch 1**: eval mode, no gradients, the model's
   forward only (no post-processing), after ``--warmup`` passes, median of ``--repeats``
   passes with ``torch.cuda.synchronize()`` around each; input a full-resolution VoD-sized
   frame (1936 x 1216 image, 30,000 LiDAR and 1,500 radar points in range). The text encoder
   is the ``small`` one unless ``--clip PATH`` gives CLIP ViT-B/32 weights (no download
   here); TF32 as torch's defaults leave it (recorded). The paper: 9.2 FPS on an RTX 4090;
   the issue's goal on an H100: 18.
3. **The ``lite`` step rate on the GPU**: ``python -m t2s train --config lite
   train.device=cuda`` for ``--train-steps`` steps on a freshly written synthetic root;
   steps per second from the training log, leaving out the first ``--train-warmup`` steps.

    python benchmarks/cuda_check.py                          # on the GPU machine
    python benchmarks/cuda_check.py --device cpu --quick     # a dry run of the same code here
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from t2s.io import atomic_write_json  # noqa: E402

SAMPLERS = ("lrps", "mafs", "detr3d")
FUSIONS = ("spma", "sum", "concat_mlp", "cross_attention", "gmu", "se")
SUBSETS = ("C", "L", "R5", "C+L", "C+R5", "L+R5", "C+L+R5")
OUTPUTS = ("logits", "boxes", "class_logits", "ref_points")
# tests/test_tsformer.py's tiny sizes (the model tests' own)
TINY = dict(dim=32, num_heads=4, num_layers=2, num_queries=10, ffn_dim=64, dropout=0.0,
            num_points=2, text_encoder="small",
            text_options={"width": 32, "layers": 1, "heads": 2, "dropout": 0.0},
            camera_depth=18, camera_base_channels=8, camera_levels=2, lidar_pillar=(1.6, 1.6),
            lidar_bev_channels=(16, 32), lidar_bev_blocks=(1, 1), lidar_levels=2,
            radar_pillar=(1.6, 1.6), radar_levels=1, heatmap_size=(8, 8))


def configs(quick: bool) -> list:
    """``(name, Config, batch kwargs)`` of every configuration part 1 compares."""
    import yaml

    from t2s.config import CONFIG_DIR, load_config, update_config
    out = []

    def tiny(name, **model):
        cfg = load_config("tiny")
        update_config(cfg, {"model": {**TINY, **model}}, source=name)
        out.append((name, cfg.validate(), dict(b=2, hw=(64, 96), n_lidar=600, n_radar=60)))

    grid = [(s, f) for s in SAMPLERS for f in FUSIONS]
    subsets = SUBSETS
    baselines = sorted(p for p in (CONFIG_DIR / "baselines").glob("*.yaml")
                       if not p.stem.endswith("_paper"))
    if quick:
        grid, subsets, baselines = grid[:2], ("C", "L+R5"), baselines[:1]
    for s, f in grid:
        tiny(f"tiny {s}+{f} C+L+R5", sampler=s, fusion=f)
    for sub in subsets:
        tiny(f"tiny lrps+spma {sub}", sensors=sub, **({"query_init": "learned"} if sub == "C"
                                                         else {}))
    for path in baselines:
        d = yaml.safe_load(path.read_text())
        cfg = load_config("tiny")
        update_config(cfg, {"model": d["model"]}, source=f"baselines/{path.name}")
        out.append((f"tiny baseline {path.stem}", cfg.validate(),
                    dict(b=2, hw=(64, 96), n_lidar=600, n_radar=60)))
    if not quick:
        for preset, hw in (("lite", (304, 484)), ("paper", (128, 192))):
            cfg = load_config(preset)
            # no dropout (as tiny): the two devices must run the same network in train mode
            update_config(cfg, {"model": {"text_encoder": "small", "dropout": 0.0,
                                          "text_options": {"small": {"dropout": 0.0}}}},
                          source=preset)
            out.append((f"{preset} preset C+L+R5", cfg.validate(),
                        dict(b=2, hw=hw, n_lidar=8000, n_radar=400)))
    return out


def rel(a, b) -> float:
    """max|a - b| / max|b| (0 when both are zero)."""
    scale = float(b.abs().max()) if b.numel() else 0.0
    diff = float((a.float().cpu() - b.float()).abs().max()) if b.numel() else 0.0
    return diff / scale if scale > 0 else diff


def compare_one(name, cfg, batch_kw, device, rtol, grad_rtol) -> dict:
    import torch

    from t2s.engine.device import to_device
    from t2s.models import build
    from t2s.models.random_batch import random_batch
    torch.manual_seed(0)
    model, criterion, _ = build(cfg)
    batch = random_batch(**batch_kw)
    dbatch = to_device(batch, device)
    res = {"config": name}
    # eval, no gradients
    model.eval()
    with torch.no_grad():
        ref = model(batch)
        model.to(device)
        got = model(dbatch)
    res["output_rel"] = {k: rel(got[k], ref[k]) for k in OUTPUTS if k in ref}
    # train mode: the head's criterion, backward (every compared config has dropout 0, so
    # both devices run the same network)
    grads = {}
    losses = {}
    for dev, b in (("cpu", batch), (device, dbatch)):
        model.to(dev).train()
        model.zero_grad(set_to_none=True)
        loss = criterion(model(b), b["targets"])["total"]
        loss.backward()
        losses[dev] = float(loss.detach())
        grads[dev] = {n: p.grad for n, p in model.named_parameters()
                      if p.requires_grad and p.grad is not None}
    cpu_g, dev_g = grads["cpu"], grads[device]
    res["loss"] = losses["cpu"]
    res["loss_rel"] = abs(losses[device] - losses["cpu"]) / max(abs(losses["cpu"]), 1e-12)
    res["params_with_grad"] = [len(cpu_g), len(dev_g)]
    res["nonfinite_grads"] = sorted(n for n, g in dev_g.items() if not torch.isfinite(g).all())
    worst = max(((rel(dev_g[n], g), n) for n, g in cpu_g.items() if n in dev_g),
                default=(0.0, ""))
    res["grad_rel"], res["grad_worst_param"] = worst
    res["ok"] = (max(res["output_rel"].values()) <= rtol and res["loss_rel"] <= rtol
                 and not res["nonfinite_grads"] and set(cpu_g) == set(dev_g)
                 and res["grad_rel"] <= grad_rtol)
    return res


def part_equality(args, device) -> dict:
    import torch
    if device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    from tqdm import tqdm
    rows = []
    for name, cfg, kw in tqdm(configs(args.quick), desc="cpu vs " + device):
        t0 = time.perf_counter()
        try:
            r = compare_one(name, cfg, kw, device, args.rtol, args.grad_rtol)
        except Exception as e:                           # one broken config must not hide the rest
            r = {"config": name, "ok": False, "error": f"{type(e).__name__}: {e}"}
        r["wall_s"] = round(time.perf_counter() - t0, 2)
        rows.append(r)
        if not r["ok"]:
            print("DIFFERS:", json.dumps(r), flush=True)
    return {"rtol": args.rtol, "grad_rtol": args.grad_rtol, "tf32": False,
            "configs": len(rows), "failed": [r["config"] for r in rows if not r["ok"]],
            "rows": rows}


def part_fps(args, device) -> dict:
    import torch

    from t2s.config import load_config, update_config
    from t2s.engine.device import to_device
    from t2s.models import build
    from t2s.models.random_batch import random_batch
    cfg = load_config("paper")
    text = ({"text_encoder": "clip", "text_options": {"clip_checkpoint": args.clip}}
            if args.clip else {"text_encoder": "small"})
    update_config(cfg, {"model": text}, source="cuda_check")
    torch.manual_seed(0)
    model = build(cfg.validate())[0].to(device).eval()
    hw = (128, 192) if args.quick else (1216, 1936)
    n_lidar, n_radar = (2000, 100) if args.quick else (30000, 1500)
    batch = to_device(random_batch(hw, n_lidar, n_radar), device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    times = []
    with torch.no_grad():
        for i in range(args.warmup + args.repeats):
            sync()
            t0 = time.perf_counter()
            model(batch)
            sync()
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    out = {"preset": "paper", "text_encoder": text["text_encoder"], "image_hw": list(hw),
           "lidar_points": n_lidar, "radar_points": n_radar, "batch": 1,
           "median_s": med, "fps": 1.0 / med, "runs_s": times,
           "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
           "tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32,
                    "cudnn": torch.backends.cudnn.allow_tf32}}
    if device.startswith("cuda"):
        out["max_memory_GiB"] = torch.cuda.max_memory_allocated() / 2 ** 30
    return out


def part_train(args, device) -> dict:
    py = sys.executable
    with tempfile.TemporaryDirectory(prefix="t2s_cuda_check_") as tmp:
        root, run = Path(tmp) / "synth", Path(tmp) / "run"
        frames = 16 if args.quick else 60
        t0 = time.perf_counter()
        subprocess.run([py, "-m", "t2s", "synth", str(root), "--frames", str(frames), "--seed",
                        "0", "--image-scale", "0.25"], check=True, cwd=REPO,
                       stdout=subprocess.DEVNULL)
        synth_s = time.perf_counter() - t0
        cmd = [py, "-m", "t2s", "train", "--config", "lite", "--out", str(run), "--no-progress",
               f"data.root={root}", f"train.max_steps={args.train_steps}",
               f"train.device={'cuda' if device.startswith('cuda') else 'cpu'}",
               "train.time_budget_s=0", "train.eval_every=0", "train.eval_every_s=0",
               "train.eval_at_end=false", "train.log_every=1", "train.ckpt_every=0"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        steps = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
        steps = [e for e in steps if e.get("event") == "train"]
    timed = [e for e in steps if e["step"] > args.train_warmup]
    if len(timed) < 2:
        raise RuntimeError(f"only {len(timed)} logged steps after the warm-up: raise --train-steps")
    rate = (timed[-1]["step"] - timed[0]["step"]) / (timed[-1]["train_time_s"]
                                                       - timed[0]["train_time_s"])
    return {"preset": "lite", "sensors": "C+L+R5", "batch_size": "lite's", "steps":
            args.train_steps, "warmup_steps": args.train_warmup, "steps_per_s": rate,
            "median_step_s": statistics.median(e["step_s"] for e in timed),
            "train_process_wall_s": wall, "synth_s": synth_s, "frames": frames}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", help="cuda (default), cuda:N, or cpu for a dry run")
    ap.add_argument("--quick", action="store_true", help="a few configs and small inputs")
    ap.add_argument("--parts", default="equality,fps,train", help="comma-separated parts to run")
    ap.add_argument("--rtol", type=float, default=1e-3)
    ap.add_argument("--grad-rtol", type=float, default=1e-2)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--clip", default="", help="CLIP ViT-B/32 weights file for the FPS part")
    ap.add_argument("--train-steps", type=int, default=200)
    ap.add_argument("--train-warmup", type=int, default=20)
    ap.add_argument("--json", default="benchmarks/results/cuda_check.json")
    args = ap.parse_args(argv)
    import torch
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"--device {args.device}: no CUDA device is visible to torch {torch.__version__} "
              "(run on a GPU machine, or --device cpu for a dry run)", file=sys.stderr)
        return 2
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - {"equality", "fps", "train"})
    if unknown:
        ap.error(f"--parts: unknown {unknown} (choose from equality, fps, train)")
    out_path = Path(args.json)
    if not out_path.is_absolute():
        out_path = REPO / out_path
    out_path.parent.mkdir(parents=True, exist_ok=True)
    result = {"device": args.device, "torch": torch.__version__, "python": platform.python_version(),
              "quick": args.quick, "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    if args.device.startswith("cuda"):
        result["gpu"] = torch.cuda.get_device_name(torch.device(args.device))
        result["cuda"] = torch.version.cuda
    status = 0
    funcs = {"equality": part_equality, "fps": part_fps, "train": part_train}
    for part in parts:
        t0 = time.perf_counter()
        print(f"== {part}", flush=True)
        try:
            result[part] = funcs[part](args, args.device)
        except Exception as e:
            result[part] = {"error": f"{type(e).__name__}: {e}"}
            status = 1
        result[part]["part_wall_s"] = round(time.perf_counter() - t0, 1)
        atomic_write_json(out_path, result)
    eq = result.get("equality", {})
    if eq.get("failed"):
        status = 1
    print(f"equality: {eq.get('configs', 0) - len(eq.get('failed', []))} / {eq.get('configs', 0)} "
          f"configs within tolerance; failed: {eq.get('failed', [])}" if "configs" in eq else
          f"equality: {eq.get('error', 'not run')}")
    if "fps" in result:
        f = result["fps"]
        print(f"paper preset, batch 1: {f['fps']:.2f} FPS" if "fps" in f else f"fps: {f['error']}")
    if "train" in result:
        t = result["train"]
        print(f"lite step rate: {t['steps_per_s']:.2f} steps/s" if "steps_per_s" in t
              else f"train: {t['error']}")
    print(f"written: {out_path}")
    return status


if __name__ == "__main__":
    sys.exit(main())
