"""Learning experiments of the engine issue: TSFormer-lite on the synthetic benchmark.

Runs (``--runs``, default all), each ``python -m t2s train --config lite`` in its own process
with the same seed, data and wall-time budget of *training* (evaluation time not counted):

    tsformer   C+L+R5, LRPS + SPMA (the lite preset as it is)
    mafs_sum   FUTR3D-style: sampler mafs, fusion sum (same backbones, decoder, heads)
    text_free  text encoder none (the prompt cannot reach the model)
    C, L, L+R5 sensor subsets (C uses learned queries: the heatmap needs a BEV modality)
    C+L+R5     the sensor series' full set: the same configuration as ``tsformer``, so it is
               trained once and recorded under both names (``"alias_of"`` says so)
    tsformer_learned  the paper's learned queries (+ global text) instead of the lite
               preset's text-conditioned heatmap reference points: the query-init comparison

Each run evaluates on the val split every ``--eval-every-s`` seconds of training (the
learning curve: val EAA mAP against training wall time) and at the end, then gets the full
report (``python -m t2s evaluate ... --drop-each``: per-class AP, breakdown by required cue).

Writes, atomically, after every run (so a partial sweep is readable):
``benchmarks/results/learning.json`` = {"EAA_mAP": {run: val EAA mAP (3D R11, %)},
"same_budget": {...}, "runs": {run: details, curve, cue and sensor breakdowns}, "meta": {...},
"commands": [...]}, ``learning.md`` (its tables) and ``learning_curves.png``.

    .venv/bin/python benchmarks/learning.py --budget-s 1800            # every run, 30 min each
    # as run for RESULTS.md: item 1 at 30 min, the comparisons at 15 min, then the test split
    .venv/bin/python benchmarks/learning.py --runs tsformer C+L+R5 --budget-s 1800
    .venv/bin/python benchmarks/learning.py --runs mafs_sum text_free L L+R5 C tsformer_learned --budget-s 900
    .venv/bin/python benchmarks/learning.py --collect --test-split
    .venv/bin/python benchmarks/learning.py --frames 60 --budget-s 30 --eval-every-s 10 --results benchmarks/results/learning_smoke.json

The data root is generated with the benchmark generator at its frozen defaults
(``python -m t2s synth ROOT --frames N --seed S --image-scale 0.25``; the image scale only
sets the stored image size) unless ``--root`` names an existing one. A run folder is resumed
when it holds a checkpoint of the same run (``learning_run.json``), refused otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from t2s.io import atomic_write_json, atomic_write_text  # noqa: E402

RUNS = {
    "tsformer": [],
    "mafs_sum": ["model.sampler=mafs", "model.fusion=sum"],
    "text_free": ["model.text_encoder=none"],
    "C": ["model.sensors=C", "model.query_init=learned"],
    "L": ["model.sensors=L"],
    "L+R5": ["model.sensors=L+R5"],
    "C+L+R5": None,  # alias of tsformer (identical configuration and seed)
    "tsformer_learned": ["model.query_init=learned"],  # the paper's query initialisation
}
ALIASES = {"C+L+R5": "tsformer"}


def _log(path: Path) -> list:
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def ensure_root(args) -> Path:
    if args.root:
        root = Path(args.root)
        if not (root / "lidar" / "ImageSets").is_dir():
            sys.exit(f"error: {root}: not a generated root (no lidar/ImageSets)")
        return root
    root = REPO / "data" / f"learning_synth_{args.frames}_seed{args.seed}_s{args.image_scale:g}"
    if not (root / "lidar" / "ImageSets" / "val.txt").exists():
        cmd = [sys.executable, "-m", "t2s", "synth", str(root), "--frames", str(args.frames),
               "--seed", str(args.seed), "--image-scale", str(args.image_scale)]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=REPO)
    return root


def _rel(path) -> str:
    """Path relative to the repository when inside it (no machine paths in results)."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(path)


def _env(threads: int) -> dict:
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(REPO)}


def _evaluate(run_dir: Path, split: str, env: dict, *extra: str) -> None:
    cmd = [sys.executable, "-m", "t2s", "evaluate", str(run_dir / "checkpoint"), "--split",
           split, *extra, "--out", str(run_dir / f"eval_{split}")]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO, env=env, stdout=subprocess.DEVNULL)


def train_run(name, overrides, root, args, out: Path) -> dict:
    run_dir = out / name
    base = [f"data.root={root}", f"train.time_budget_s={args.budget_s}",
            f"train.eval_every_s={args.eval_every_s}", "train.eval_every=0",
            f"train.seed={args.seed}", f"train.num_threads={args.threads}",
            f"train.eval_max_frames={args.eval_max_frames}", "train.ckpt_every=0",
            *args.override]
    # A run folder is resumed only when it was started by this experiment with the same data
    # and settings: the engine lets data.root differ on resume (data that moved), which here
    # would silently continue a run on another benchmark.
    marker = run_dir / "learning_run.json"
    spec = {"preset": args.preset, "root": _rel(root), "overrides": [
        o.replace(str(root), _rel(root)) for o in base] + overrides}
    resume = (run_dir / "checkpoint").exists()
    if resume and (not marker.exists() or json.loads(marker.read_text()) != spec):
        sys.exit(f"error: {run_dir}: holds a checkpoint of another run (no or different "
                 f"{marker.name}); delete the folder or pass another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(marker, spec)
    cmd = [sys.executable, "-m", "t2s", "train", "--config", args.preset, "--out", str(run_dir),
           "--exist-ok", "--no-progress", *(["--resume"] if resume else []), *base, *overrides]
    env = _env(args.threads)
    print("+", " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=REPO, env=env)
    train_wall = time.time() - t0
    t1 = time.time()
    _evaluate(run_dir, "val", env, "--drop-each")
    walls = {"train_process": round(train_wall, 1), "evaluate": round(time.time() - t1, 1)}
    if args.test_split:  # a second, larger held-out set: how much of a difference is noise
        _evaluate(run_dir, "test", env)
    return record(run_dir, walls)


def record(run_dir: Path, walls: dict | None = None) -> dict:
    """A run's entry of learning.json, read from its folder: ``config.yaml`` (budget),
    ``learning_run.json`` (overrides), ``log.jsonl`` (curve, steps) and ``eval_val/report.json``."""
    import yaml
    report = json.loads((run_dir / "eval_val" / "report.json").read_text())
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    marker = run_dir / "learning_run.json"
    spec = json.loads(marker.read_text()) if marker.exists() else {}
    log = _log(run_dir / "log.jsonl")
    evals = [r for r in log if r["event"] == "eval" and "EAA_mAP" in r]
    end = next((r for r in reversed(log) if r["event"] == "end"), {})
    start = next((r for r in log if r["event"] == "start"), {})
    return {
        "EAA_mAP": report["EAA"]["mAP_3d_R11"], "EAA_mAP_R40": report["EAA"]["mAP_3d_R40"],
        "DCA_mAP": report["DCA"]["mAP_3d_R11"], "EAA_mAOS": report["EAA"]["mAOS_R11"],
        "EAA_per_class": {c: report["EAA"][c]["3d_R11"] for c in ("Car", "Pedestrian", "Cyclist")},
        "Acc@0.25": report["grounding"]["Acc@0.25"], "Acc@0.5": report["grounding"]["Acc@0.5"],
        "breakdown_cues": report["breakdown"].get("cues", {}),
        "breakdown_sensor": report["breakdown"].get("sensor", {}),
        "dropout": report["dropout"],
        "dropout_by_sensor": report.get("dropout_by_sensor", {}),
        "budget_s": float(cfg["train"]["time_budget_s"]),
        "curve": [[r["train_time_s"], r["EAA_mAP"]] for r in evals],
        "curve_steps": {str(r["train_time_s"]): r["step"] for r in evals},
        "steps": end.get("step"), "train_time_s": end.get("train_time_s"),
        "parameters": start.get("parameters"), "val_frames": report["frames"],
        "wall_s": walls, "overrides": spec.get("overrides"), "run_dir": _rel(run_dir),
        **_test_numbers(run_dir),
    }


def _test_numbers(run_dir: Path) -> dict:
    path = run_dir / "eval_test" / "report.json"
    if not path.exists():
        return {}
    rep = json.loads(path.read_text())
    return {"test": {"frames": rep["frames"], "EAA_mAP": rep["EAA"]["mAP_3d_R11"],
                     "DCA_mAP": rep["DCA"]["mAP_3d_R11"],
                     "Acc@0.25": rep["grounding"]["Acc@0.25"],
                     "Acc@0.5": rep["grounding"]["Acc@0.5"],
                     "breakdown_sensor": rep["breakdown"].get("sensor", {})}}


def same_budget(results: dict) -> dict:
    """Every run's val EAA mAP at the smallest training budget among the runs.

    A run trained longer is read off its learning curve at that budget (the lite preset's
    learning rate is constant after warm-up, so the first ``budget_s`` seconds of a longer run
    are a run of ``budget_s``); runs of exactly that budget give their final number.
    """
    runs = {k: v for k, v in results["runs"].items() if "alias_of" not in v}
    budgets = [v.get("budget_s") for v in runs.values() if v.get("budget_s")]
    if not budgets:
        return {}
    b = min(budgets)
    out = {"budget_s": b, "EAA_mAP": {}, "steps": {}}
    for name, v in runs.items():
        if v.get("budget_s") == b:
            out["EAA_mAP"][name], out["steps"][name] = v["EAA_mAP"], v.get("steps")
            continue
        point = next((p for p in v.get("curve", []) if p[0] >= b - 5.0), None)
        if point is not None and point[0] <= b + 60.0:
            out["EAA_mAP"][name] = point[1]
            out["steps"][name] = v.get("curve_steps", {}).get(str(point[0]))
    for name, src in ALIASES.items():
        if src in out["EAA_mAP"] and name in results["runs"]:
            out["EAA_mAP"][name], out["steps"][name] = out["EAA_mAP"][src], out["steps"][src]
    return out


def _f(x, nd=1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(results: dict) -> str:
    """The tables of RESULTS.md's learning section, from learning.json."""
    runs = results["runs"]
    order = [r for r in RUNS if r in runs]
    lines = ["| run | training budget | steps | val EAA mAP | val DCA mAP | val Acc@0.25 | "
             "val Acc@0.5 | test EAA mAP | test Acc@0.25 |", "|---" * 9 + "|"]
    for name in order:
        v = runs[name]
        t = v.get("test") or {}
        lines.append(f"| {name}{' (= ' + v['alias_of'] + ')' if 'alias_of' in v else ''} | "
                     f"{v.get('budget_s', 0) / 60:g} min | {v.get('steps')} | {_f(v['EAA_mAP'])} | "
                     f"{_f(v.get('DCA_mAP'))} | {_f(v.get('Acc@0.25'))} | {_f(v.get('Acc@0.5'))} | "
                     f"{_f(t.get('EAA_mAP'))} | {_f(t.get('Acc@0.25'))} |")
    sb = results.get("same_budget") or {}
    if sb:
        lines += ["", f"Same budget ({sb['budget_s'] / 60:g} min of training; a longer run read "
                      f"off its curve):", "", "| run | steps | val EAA mAP |", "|---|---|---|"]
        for name in order:
            if name in sb["EAA_mAP"]:
                lines.append(f"| {name} | {sb['steps'].get(name)} | {_f(sb['EAA_mAP'][name])} |")
    lines += ["", "Learning curves (val EAA mAP at minutes of training):", "",
              "| run | minutes: mAP |", "|---|---|"]
    for name in order:
        v = runs[name]
        if "alias_of" in v:
            continue
        pts = ", ".join(f"{t / 60:.0f}: {m:.1f}" for t, m in v.get("curve", []))
        lines.append(f"| {name} | {pts} |")
    groups = ["needs C", "no C", "needs L", "no L", "needs R", "no R"]
    lines += ["", "By needed sensor (val; EAA mAP / Acc@0.25, prompts in brackets):", "",
              "| run | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
    for name in order:
        v = runs[name]
        if "alias_of" in v:
            continue
        b = v.get("breakdown_sensor") or {}
        lines.append(f"| {name} | " + " | ".join(
            f"{_f(b[g]['EAA_mAP_3d_R11'])} / {_f(b[g]['Acc@0.25'])} ({b[g]['prompts']})"
            if g in b else "-" for g in groups) + " |")
    for name in order:
        by = runs[name].get("dropout_by_sensor") or {}
        if len(by) < 2 or "alias_of" in runs[name]:
            continue
        lines += ["", f"{name}, one sensor dropped at test time (val; EAA mAP / Acc@0.25):", "",
                  "| dropped | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
        for d, b in by.items():
            lines.append(f"| {d} | " + " | ".join(
                f"{_f(b[g]['EAA_mAP_3d_R11'])} / {_f(b[g]['Acc@0.25'])}" if g in b else "-"
                for g in groups) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, r in results["runs"].items():
        if "alias_of" in r or not r.get("curve"):
            continue
        xs = [p[0] / 60 for p in r["curve"]]
        ys = [p[1] for p in r["curve"]]
        ax.plot(xs, ys, marker="o", ms=3, label=name)
    ax.set_xlabel("training wall time (min, 2 CPU cores)")
    ax.set_ylabel("val EAA mAP (3D, R11, %)")
    ax.set_title("TSFormer-lite on the synthetic benchmark")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="*", default=list(RUNS), help=f"subset of {list(RUNS)}")
    p.add_argument("--budget-s", type=float, default=1800.0,
                   help="training wall-time budget per run in seconds (default 1800 = 30 min)")
    p.add_argument("--eval-every-s", type=float, default=300.0,
                   help="learning-curve point every N s of training (default 300)")
    p.add_argument("--eval-max-frames", type=int, default=0,
                   help="frames of val used by the curve points (0 = all; the final report "
                        "always uses all)")
    p.add_argument("--frames", type=int, default=1000,
                   help="frames to generate (scenes are dealt 59/15/26 %% to train/val/test: "
                        "1000 -> 150 val frames; default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-scale", type=float, default=0.25,
                   help="image scale the root is written at (default 0.25 = the lite preset's "
                        "input size, so training does not shrink full-size images every step; "
                        "the rest of the generator stays at its frozen defaults)")
    p.add_argument("--root", default=None, help="use this generated root instead")
    p.add_argument("--preset", default="lite")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--override", nargs="*", default=[], metavar="key=value",
                   help="extra config overrides applied to every run")
    p.add_argument("--out", default=str(REPO / "runs" / "learning"),
                   help="run folders (default runs/learning, git-ignored)")
    p.add_argument("--results", default=str(REPO / "benchmarks" / "results" / "learning.json"))
    p.add_argument("--collect", action="store_true",
                   help="train nothing: rebuild the named runs' entries from their folders "
                        "under --out (e.g. after the report format grew), keeping wall times")
    p.add_argument("--test-split", action="store_true",
                   help="also evaluate each final checkpoint on the test split (recorded "
                        "under 'test'; with --collect, for runs that lack it)")
    args = p.parse_args(argv)
    unknown = [r for r in args.runs if r not in RUNS]
    if unknown:
        p.error(f"unknown runs {unknown}; choose from {list(RUNS)}")

    root = ensure_root(args)
    out = Path(args.out)
    res_path = Path(args.results)
    results = json.loads(res_path.read_text()) if res_path.exists() else {}
    results.setdefault("runs", {})
    results["meta"] = {
        "preset": args.preset, "eval_every_s": args.eval_every_s,
        "root": _rel(root), "frames": args.frames, "seed": args.seed,
        "image_scale": args.image_scale, "threads": args.threads,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.system()}",
        "python": platform.python_version(),
        "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]) if argv is None else
        " ".join(["learning.py", *argv]),
    }
    cmds = results.get("commands", [])
    results["commands"] = cmds + [results["meta"]["command"]] if results["meta"]["command"] \
        not in cmds else cmds  # every invocation that wrote runs into this file
    import torch
    results["meta"]["torch"] = torch.__version__
    results["meta"].pop("note", None)  # each run records its own budget_s
    todo = [r for r in args.runs if r not in ALIASES] + \
        [r for r in args.runs if r in ALIASES and ALIASES[r] not in args.runs]
    for name in todo:
        src = ALIASES.get(name, name)
        if args.collect:
            if args.test_split and not (out / src / "eval_test" / "report.json").exists():
                _evaluate(out / src, "test", _env(args.threads))
            r = record(out / src, (results["runs"].get(src) or {}).get("wall_s"))
        else:
            r = train_run(src, RUNS[src], root, args, out)
        results["runs"][src] = r
        results["EAA_mAP"] = {k: v["EAA_mAP"] for k, v in results["runs"].items()}
        atomic_write_json(res_path, results)
        print(f"{src}: val EAA mAP {r['EAA_mAP']:.2f} after {r['steps']} steps "
              f"({r['train_time_s']} s of training)", flush=True)
    for name, src in ALIASES.items():
        if name in args.runs and src in results["runs"]:
            results["runs"][name] = {**results["runs"][src], "alias_of": src}
    results["EAA_mAP"] = {k: v["EAA_mAP"] for k, v in results["runs"].items()}
    results["same_budget"] = same_budget(results)
    atomic_write_json(res_path, results)
    plot(results, res_path.with_name(res_path.stem + "_curves.png"))
    atomic_write_text(res_path.with_suffix(".md"), markdown(results))
    print(json.dumps(results["EAA_mAP"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
