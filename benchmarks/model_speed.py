"""Model size and CPU speed of TSFormer presets, and its overhead over the FUTR3D-style model.

For each preset (``lite``; ``paper`` on a reduced input) and sensor set, TSFormer (LRPS + SPMA)
and the same model with ``sampler=mafs, fusion=sum`` (FUTR3D-style: same backbones, decoder
and heads) are measured in eval mode, without gradients, batch 1, ``--threads`` CPU threads:

* parameters;
* forward latency: median of ``--repeats`` timed runs after ``--warmup`` runs; both models live
  in one process and their runs alternate (A B A B ...), so drifting load on a shared machine
  hits both alike; reported as wall-clock and as process CPU time (with one thread the CPU
  time is the compute itself; it is what the overhead uses, the wall-clock overhead is shown
  beside it);
* peak memory: each model in a fresh process, ``ru_maxrss`` after two forward passes ("peak
  MiB", the whole process) and that minus the resident size before them ("fwd MiB").

The input is synthetic (random points in the point range, a random image; speed does not
depend on the values).  The last line is the paper preset's overhead with all sensors:
``overhead vs mafs+sum: N %``.

    .venv/bin/python benchmarks/model_speed.py                     # the full table
    .venv/bin/python benchmarks/model_speed.py --presets lite --sensors C+L+R5 --repeats 3
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# reduced inputs: (image H, W), LiDAR points, radar points
# (VoD images are 1936 x 1216; quarter scale as configs/lite.yaml; ~30k LiDAR points in range,
# ~1500 accumulated radar points of five scans)
INPUTS = {"lite": ((304, 484), 30000, 1500), "paper": ((304, 484), 30000, 1500)}


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def build(preset: str, sensors: str, model_kind: str):
    import torch
    from t2s.models.config import model_preset
    from t2s.models.tsformer import build_model
    torch.manual_seed(0)
    kw = {"sensors": sensors}
    if sensors == "C":
        kw["query_init"] = "learned"      # the lite heatmap needs a BEV modality
    if preset == "paper":
        kw["text_encoder"] = "small"      # CLIP needs a local weights file
    if model_kind == "mafs+sum":
        kw.update(sampler="mafs", fusion="sum")
    return build_model(model_preset(preset, **kw)).eval()


def memory(preset: str, sensors: str, model_kind: str, threads: int) -> dict:
    """Parameters and peak memory of one configuration (run in a fresh process)."""
    import torch

    from t2s.models.random_batch import random_batch
    torch.set_num_threads(threads)
    model = build(preset, sensors, model_kind)
    batch = random_batch(*INPUTS[preset])
    base = rss_mib()
    with torch.no_grad():
        model(batch)
        model(batch)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"params_M": sum(p.numel() for p in model.parameters()) / 1e6,
            "peak_rss_MiB": peak, "fwd_MiB": max(0.0, peak - base)}


def latency(preset: str, sensors: str, repeats: int, warmup: int, threads: int) -> dict:
    """Both models in one process, runs interleaved (A B A B ...) so that drifting load on a
    shared machine hits both alike; wall-clock and process-CPU medians."""
    import torch

    from t2s.models.random_batch import random_batch
    torch.set_num_threads(threads)
    models = {k: build(preset, sensors, k) for k in ("tsformer", "mafs+sum")}
    batch = random_batch(*INPUTS[preset])
    wall = {k: [] for k in models}
    cpu = {k: [] for k in models}
    with torch.no_grad():
        for i in range(warmup + repeats):
            for k, m in models.items():
                t0, c0 = time.perf_counter(), time.process_time()
                m(batch)
                if i >= warmup:
                    wall[k].append(1000 * (time.perf_counter() - t0))
                    cpu[k].append(1000 * (time.process_time() - c0))
    return {k: {"latency_ms": statistics.median(wall[k]), "cpu_ms": statistics.median(cpu[k]),
                "runs_ms": wall[k], "cpu_runs_ms": cpu[k]} for k in models}


def run_sub(*args) -> dict:
    cmd = [sys.executable, __file__, "--one", *map(str, args)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=REPO).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="lite,paper")
    ap.add_argument("--sensors", default="C,L,R5,L+R5,C+L+R5",
                    help="comma-separated sensor sets (lite); the paper preset runs the last "
                         "one and L unless --paper-sensors is given")
    ap.add_argument("--paper-sensors", default="L,C+L+R5")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default="benchmarks/results/model_speed.json")
    ap.add_argument("--one", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        what, *rest = args.one
        if what == "memory":
            print(json.dumps(memory(rest[0], rest[1], rest[2], int(rest[3]))))
        else:
            print(json.dumps(latency(rest[0], rest[1], *map(int, rest[2:]))))
        return 0
    rows = []
    print(f"{'preset':6} {'sensors':8} {'model':9} {'params M':>9} {'wall ms':>8} {'cpu ms':>8} "
          f"{'peak MiB':>9} {'fwd MiB':>8}  overhead (cpu)")
    for preset in args.presets.split(","):
        sets = args.sensors if preset == "lite" else args.paper_sensors
        for sensors in sets.split(","):
            lat = run_sub("latency", preset, sensors, args.repeats, args.warmup, args.threads)
            ov = 100.0 * (lat["tsformer"]["cpu_ms"] / lat["mafs+sum"]["cpu_ms"] - 1)
            ov_wall = 100.0 * (lat["tsformer"]["latency_ms"] / lat["mafs+sum"]["latency_ms"] - 1)
            for kind in ("tsformer", "mafs+sum"):
                r = {"preset": preset, "sensors": sensors, "model": kind, "threads": args.threads,
                     "input": dict(zip(("image_hw", "lidar_points", "radar_points"),
                                       INPUTS[preset]))}
                r.update(run_sub("memory", preset, sensors, kind, args.threads))
                r.update(lat[kind])
                if kind == "tsformer":
                    r["overhead_pct"], r["overhead_wall_pct"] = ov, ov_wall
                rows.append(r)
                print(f"{preset:6} {sensors:8} {kind:9} {r['params_M']:9.2f} "
                      f"{r['latency_ms']:8.1f} {r['cpu_ms']:8.1f} {r['peak_rss_MiB']:9.0f} "
                      f"{r['fwd_MiB']:8.0f}  "
                      + (f"{ov:+.1f} % (wall {ov_wall:+.1f} %)" if kind == "tsformer" else ""),
                      flush=True)
    if args.json:
        path = REPO / args.json
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rows, indent=1))
    last = [r for r in rows if "overhead_pct" in r]
    final = next((r for r in reversed(last) if r["preset"] == "paper" and r["sensors"] == "C+L+R5"),
                 last[-1])
    print(f"(overhead below: {final['preset']} preset, {final['sensors']}, process-CPU-time "
          f"medians, {args.threads} thread(s); wall-clock {final['overhead_wall_pct']:+.1f} %)")
    print(f"overhead vs mafs+sum: {final['overhead_pct']:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
