"""``python -m t2s.demo`` (``make demo``): the whole workbench once, on the synthetic benchmark.

Stages (each prints a ``[demo]`` line with its wall time; tqdm bars inside):

1. data: write the synthetic tri-sensor set into ``demo/data`` (skipped when complete);
2. train: TSFormer, ``lite`` preset (C+L+R5, LRPS + SPMA), for a bounded wall time;
3. evaluate: the VoD protocol (EAA / DCA), grounding accuracy, breakdown by required cue,
   modality dropout, on the validation split;
4. notebooks: ``01_dataset_statistics`` and ``04_qualitative`` headless through papermill;
5. summary: ``demo/summary.md`` and ``demo/summary.json`` (numbers, stage times, figures).

Everything goes to ``demo/`` (gitignored). The time budget lives in :data:`BUDGET` (the one
place to change it); the whole demo is sized to stay under 30 minutes on 2 CPU cores.
Running it again reuses what is finished: the data set, the trained checkpoint (training
resumes only if it stopped before its budget), and re-runs evaluation and notebooks.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from . import workbench as wb
from .io import atomic_write_json, atomic_write_text
from .notebook_params import repo_root, resolve
from .viz import plots

#: the demo's time and size budget (measured stage times are written to demo/summary.*)
BUDGET = {
    "frames": 500,            # synthetic frames (>= 500), 10 per street scene
    "image_scale": 0.25,      # images stored at 484 x 304: lite asks for 0.5, but a root is
                              # never enlarged, so the demo trains at quarter scale (steps/min)
    "seed": 0,
    "train_seconds": 900,     # wall-clock training budget (train.time_budget_s)
    "eval_split": "val",
    "eval_max_frames": 0,     # 0: the whole validation split
    "notebook_frames": 2,     # frames shown by the qualitative notebook
    "total_minutes": 30,      # the promise: all stages together on 2 cores
}


def _stage(i: int, n: int, name: str, t0: float) -> None:
    print(f"\n[demo] stage {i}/{n}: {name}  (elapsed {time.monotonic() - t0:.0f} s)", flush=True)


def run_demo(out="demo", budget: dict | None = None, threads: int = 2) -> dict:
    """Run every stage into ``out``; returns the summary dict (also written to disk)."""
    import torch

    b = {**BUDGET, **(budget or {})}
    out = resolve(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    torch.set_num_threads(threads)
    t0 = time.monotonic()
    times = {}
    n = 5

    _stage(1, n, f"synthetic data ({b['frames']} frames, image scale {b['image_scale']})", t0)
    t = time.monotonic()
    root = wb.ensure_synthetic(out / "data", b["frames"], b["seed"], b["image_scale"],
                               progress=True)
    times["data"] = time.monotonic() - t

    _stage(2, n, f"train TSFormer (lite preset, C+L+R5, {b['train_seconds']} s budget)", t0)
    t = time.monotonic()
    run = out / "train"
    cfg = wb.train_config("lite", root, threads=threads,
                          overrides=[f"train.time_budget_s={b['train_seconds']}",
                                     "train.eval_every=0", f"train.num_threads={threads}",
                                     f"train.seed={b['seed']}"])
    summary = wb.train_run(cfg, run, progress=True)
    log = plots.read_train_log(run / "log.jsonl")
    fig = plots.plot_loss_curves(log)
    fig.savefig(figs / "loss_curves.png", dpi=110, bbox_inches="tight")
    steps = int(summary.get("step", 0))
    train_s = float(summary.get("train_time_s", 0.0))
    times["train"] = time.monotonic() - t
    print(f"[demo] trained {steps} steps in {train_s:.0f} s of training time", flush=True)

    _stage(3, n, f"evaluate on the {b['eval_split']} split (with modality dropout)", t0)
    t = time.monotonic()
    report, metrics = wb.evaluate_run(run, b["eval_split"], b["eval_max_frames"], dropout=True,
                                      progress=True)
    times["evaluate"] = time.monotonic() - t
    table = wb.metrics_table(metrics)
    print(table, flush=True)

    _stage(4, n, "notebooks 01 (dataset statistics) and 04 (qualitative), headless", t0)
    t = time.monotonic()
    import papermill as pm
    nb_dir = repo_root() / "notebooks"
    runs = {
        "01_dataset_statistics": {"data_root": str(root), "synthetic_frames": 0,
                                  "out_dir": str(out / "01_dataset_statistics")},
        "04_qualitative": {"data_root": str(root), "synthetic_frames": 0,
                           "checkpoint": str(run), "checkpoint_mafs": "none",
                           "split": b["eval_split"], "num_frames": b["notebook_frames"],
                           "out_dir": str(out / "04_qualitative")},
    }
    nb_times = {}
    for name, params in runs.items():
        tn = time.monotonic()
        print(f"[demo] running notebooks/{name}.ipynb -> {params['out_dir']}", flush=True)
        Path(params["out_dir"]).mkdir(parents=True, exist_ok=True)
        pm.execute_notebook(str(nb_dir / f"{name}.ipynb"), str(Path(params["out_dir"]) /
                                                                 f"{name}.ipynb"),
                            parameters=params, progress_bar=True, cwd=str(nb_dir))
        nb_times[name] = time.monotonic() - tn
        for png in sorted(Path(params["out_dir"]).glob("*.png")):
            shutil.copy2(png, figs / f"{name[:2]}_{png.name}")
    times["notebooks"] = time.monotonic() - t

    _stage(5, n, "summary", t0)
    times["total"] = time.monotonic() - t0
    doc = {"budget": b, "stage_seconds": {k: round(v, 1) for k, v in times.items()},
           "notebook_seconds": {k: round(v, 1) for k, v in nb_times.items()},
           "data": {"root": str(root), **(wb.synthetic_meta(root) or {})},
           "train": {"run": str(run), "steps": steps, "train_time_s": train_s,
                     "config": str(run / "config.yaml")},
           "metrics": metrics, "report": str(run / "eval" / "report.md"),
           "figures": sorted(str(p.relative_to(out)) for p in figs.glob("*.png"))}
    atomic_write_json(out / "summary.json", doc)
    atomic_write_text(out / "summary.md", summary_markdown(doc, table))
    print(f"[demo] done in {times['total'] / 60:.1f} min "
          f"(budget {b['total_minutes']} min). Look at:\n"
          f"  {out / 'summary.md'}   numbers, stage times, figure list\n"
          f"  {figs}/   all figures (loss curves, dataset statistics, qualitative)\n"
          f"  {run / 'eval' / 'report.md'}   the full evaluation report\n"
          f"  {out / '04_qualitative' / '04_qualitative.ipynb'}   the executed notebooks",
          flush=True)
    return doc


def summary_markdown(doc: dict, table: str) -> str:
    m = doc["metrics"]
    st = doc["stage_seconds"]
    lines = ["# t2s demo: results", "",
             f"Synthetic set: {doc['data'].get('frames')} frames (seed "
             f"{doc['data'].get('seed')}, image scale {doc['data'].get('image_scale')}); "
             f"TSFormer `lite` (C+L+R5, LRPS + SPMA) trained {doc['train']['steps']} steps in "
             f"{doc['train']['train_time_s']:.0f} s; evaluated on {m.get('frames')} "
             f"{doc['budget']['eval_split']} frames.", "",
             "## VoD protocol (3D AP R11, %) and grounding accuracy", "", table,
             "## Modality dropout at inference (EAA / DCA mAP)", ""]
    lines += [f"- {k}: {v['EAA']['mAP']:.3f} / {v['DCA']['mAP']:.3f}"
              for k, v in m.get("dropout", {}).items()]
    lines += ["", "## By required cue (EAA mAP, Acc@0.5, prompts)", ""]
    lines += [f"- {k}: {v['mAP']:.3f}, {v['Acc@0.5']:.1f} %, {v['prompts']}"
              for k, v in m.get("by_cue", {}).items() if v.get("mAP") is not None]
    lines += ["", f"Inference: {m.get('latency_ms') or 0:.0f} ms per frame on CPU, "
              f"{m.get('parameters_M') or 0:.2f} M parameters.", "",
              "## Stage wall times (s)", "",
              "| " + " | ".join(st) + " |", "|" + "---|" * len(st),
              "| " + " | ".join(f"{v:.0f}" for v in st.values()) + " |", "",
              "## Figures", ""]
    lines += [f"![{p}]({p})" for p in doc["figures"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m t2s.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="demo", help="output folder (default demo/)")
    p.add_argument("--train-seconds", type=float, default=None,
                   help=f"training budget (default {BUDGET['train_seconds']} s)")
    p.add_argument("--frames", type=int, default=None,
                   help=f"synthetic frames (default {BUDGET['frames']})")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    a = p.parse_args(argv)
    over = {k: v for k, v in (("train_seconds", a.train_seconds), ("frames", a.frames))
            if v is not None}
    run_demo(a.out, over, threads=a.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
