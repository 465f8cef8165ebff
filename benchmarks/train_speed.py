"""Training throughput of the ``lite`` preset (C+L+R5, batch 4): this tree against a git revision.

    .venv/bin/python benchmarks/train_speed.py 7de488b            # a few minutes on 2 cores
    .venv/bin/python benchmarks/train_speed.py 7de488b --rounds 3 --steps 40 --frames 60

What is measured
    Each measurement is one ``t2s.engine.train.train`` run of the ``lite`` preset (its
    threads, data options and model) in a fresh subprocess, with ``PYTHONPATH`` set to the
    tree, on one synthetic root written once (by this tree's generator, image scale 0.25) and
    shared by both trees.  Both trees train the revision's model on its inputs
    (``--config-from rev``, the default: the ``model`` section, ``data.image_scale``,
    ``max_lidar_points``, ``range_filter``, ``flip_prob``, ``repeat``, the batch size and the
    thread count as the revision resolves its preset), so both build the same model even
    where this tree's preset has moved on, while data loading and engine options (a sample
    cache, workers) are each tree's own preset's; ``--config-from each`` gives every tree its
    whole own preset.  The run logs every step
    (``train.log_every=1``); the first ``--warmup`` steps are left out (allocation, first
    touches, a per-frame cache being filled where the tree has one) and the rate is the
    timed steps over the sum of their ``step_s + data_s`` (model step plus waiting for the
    batch), i.e. what the training loop itself spends per step.
    The revision is checked out with ``git worktree add`` into a temporary folder (removed at
    the end).  Runs alternate between the trees (round 1: this tree, then the revision;
    round 2 the other order; ...), so drifting load on a shared machine hits both alike; a
    tree's rate is the median of its rounds, the speed-up the geometric mean of the rounds'
    ratios (each round's two runs are neighbours in time).
    Parameter counts of both models are printed and must be equal.

Sweep
    The sweep runner's total rate: its default number of concurrent runs, each with its
    default thread count (``t2s.sweep.default_concurrency()``; a revision without it ran one
    run at a time with the training notebook's default of one thread), started together as
    that many training processes of the same kind; the total is the sum of their rates.
    ``--concurrency 1x2,2x1`` measures other layouts on this tree (runs x threads per run).

The last line is ``speedup vs REV: N x`` (this tree's lite rate over the revision's).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# the configuration as one tree resolves it, as JSON
RESOLVE = r"""
import json, sys
from t2s.config import load_config
print(json.dumps(load_config(sys.argv[1]).to_dict()))
"""
#: what --config-from rev takes from the revision: the model and what defines its inputs
PINNED_DATA = ("image_scale", "max_lidar_points", "range_filter", "flip_prob", "repeat")

# one training run in the tree on PYTHONPATH; prints a JSON line
WORKER = r"""
import json, sys, time
from pathlib import Path
a = json.loads(sys.argv[1])
import torch
import t2s
from t2s.config import load_config
from t2s.engine.train import train
over = [f"data.root={a['root']}", f"train.max_steps={a['warmup'] + a['steps']}",
        "train.time_budget_s=0", "train.log_every=1", "train.eval_every=0",
        "train.eval_every_s=0", "train.ckpt_every=0", "train.eval_at_end=false",
        "train.seed=0"] + ([f"train.num_threads={a['threads']}"] if a["threads"] else [])
cfg = load_config(a["config"], over + a.get("overrides", []))
pin = a.get("pin")
if pin:                    # the revision's model and inputs; this tree's data loading and engine
    from t2s.models.config import ModelConfig
    cfg.model = ModelConfig.from_dict(pin["model"])
    for k, v in pin["data"].items():
        setattr(cfg.data, k, v)
    cfg.train.batch_size = pin["batch_size"]
    if not a["threads"]:
        cfg.train.num_threads = pin["num_threads"]
    cfg.validate("pinned to the revision")
t0 = time.perf_counter()
train(cfg, a["out"], progress=False)
wall = time.perf_counter() - t0
log = [json.loads(l) for l in (Path(a["out"]) / "log.jsonl").read_text().splitlines() if l.strip()]
start = next(r for r in log if r.get("event") == "start")
steps = [r for r in log if r.get("event") == "train" and r["step"] > a["warmup"]]
spent = sum(r["step_s"] + r["data_s"] for r in steps)
print(json.dumps({"t2s": str(Path(t2s.__file__).parent), "threads": torch.get_num_threads(),
                  "parameters": start["parameters"], "timed_steps": len(steps),
                  "timed_s": spent, "rate": len(steps) / spent if spent else 0.0,
                  "data_s": sum(r["data_s"] for r in steps), "wall_s": wall}))
"""

SWEEP_DEFAULTS = r"""
import json
try:
    from t2s.sweep import default_concurrency
    jobs, threads = default_concurrency()
except ImportError:        # before t2s.sweep.default_concurrency: one run, the notebook's 1 thread
    jobs, threads = 1, 1
print(json.dumps([int(jobs), int(threads)]))
"""


def run_python(tree: Path, args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("OMP_NUM_THREADS", None)
    return subprocess.Popen([sys.executable, *args], cwd=tree, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def finish(proc: subprocess.Popen, what: str) -> dict:
    out, err = proc.communicate()
    if proc.returncode:
        sys.exit(f"{what} failed (exit {proc.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def measure(tree: Path, config: str, root: Path, work: Path, tag: str, threads: int, warmup: int,
            steps: int, jobs: int = 1, overrides=(), pin=None) -> list[dict]:
    """``jobs`` training runs of ``tree`` started together; one result dict per run."""
    procs = []
    try:
        return _measure(procs, tree, config, root, work, tag, threads, warmup, steps, jobs,
                        overrides, pin)
    finally:                                  # interrupted: no training process left behind
        for proc in procs:
            if proc.poll() is None:
                proc.kill()


def _measure(procs, tree, config, root, work, tag, threads, warmup, steps, jobs, overrides, pin):
    for j in range(jobs):
        out = work / f"{tag}-{j}"
        shutil.rmtree(out, ignore_errors=True)
        a = {"config": config, "root": str(root), "out": str(out), "threads": threads,
             "warmup": warmup, "steps": steps, "overrides": list(overrides), "pin": pin}
        procs.append(run_python(tree, ["-c", WORKER, json.dumps(a)]))
    res = [finish(p, f"training run {tag}-{j} in {tree}") for j, p in enumerate(procs)]
    for r in res:
        if Path(r["t2s"]).resolve() != (tree / "t2s").resolve():
            sys.exit(f"run {tag} imported t2s from {r['t2s']}, not from {tree}")
    return res


def median(values: list[float]) -> float:
    v = sorted(values)
    return (v[(len(v) - 1) // 2] + v[len(v) // 2]) / 2


def load() -> str:
    return "%.2f %.2f %.2f" % os.getloadavg()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("rev", help="git revision to compare with (e.g. 7de488b)")
    p.add_argument("--config", default="lite", help="preset or YAML file (default lite)")
    p.add_argument("--config-from", choices=("rev", "each"), default="rev",
                   help="rev (default): both trees train the revision's model on its inputs "
                        "(the same model even where this tree's preset changed), with their "
                        "own data loading and engine options; each: every tree its own preset")
    p.add_argument("--frames", type=int, default=50, help="synthetic frames (default 50: 30 train)")
    p.add_argument("--root", default=None, help="reuse this synthetic root instead of writing one")
    p.add_argument("--warmup", type=int, default=8, help="steps left out per run (default 8: over one epoch of the default root)")
    p.add_argument("--steps", type=int, default=16, help="timed steps per run (default 16)")
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads of the lite runs (default 0: the preset's own)")
    p.add_argument("--no-sweep", action="store_true", help="skip the sweep measurement")
    p.add_argument("--sweep-steps", type=int, default=None,
                   help="timed steps per sweep run (default: --steps)")
    p.add_argument("--concurrency", default="",
                   help="extra layouts of this tree, e.g. 1x2,2x1 (runs x threads per run)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for this tree's runs only (repeatable; to try options)")
    p.add_argument("--also-own", action="store_true",
                   help="also measure this tree's own preset once (when it differs from the "
                        "revision's: the rate behind the README's demo estimate)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--keep", default=None, help="work folder to keep (default: a temp folder)")
    a = p.parse_args(argv)
    # SIGTERM (a timeout) unwinds like Ctrl-C, so the worktree and the temp folder go away
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="t2s-train-speed-"))
    work.mkdir(parents=True, exist_ok=True)
    rev = subprocess.run(["git", "rev-parse", "--short", a.rev], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout.strip()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, check=True,
                          capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                           capture_output=True, text=True).stdout.strip()
    old_tree = work / f"rev-{rev}"
    print(f"[speed] machine: {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load {load()}; python {platform.python_version()}")
    print(f"[speed] this tree: {REPO} at {head}{' + local changes' if dirty else ''}; "
          f"revision {a.rev} ({rev}) in {old_tree}")
    try:
        if not old_tree.exists():
            subprocess.run(["git", "worktree", "add", "--detach", str(old_tree), rev], cwd=REPO,
                           check=True, capture_output=True, text=True)
        root = Path(a.root) if a.root else work / f"synth{a.frames}"
        if not (root / "synth.json").exists():
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "t2s", "synth", str(root), "--frames",
                            str(a.frames), "--seed", "0", "--image-scale", "0.25", "--quiet"],
                           cwd=REPO, check=True)
            print(f"[speed] synthetic root {root} ({a.frames} frames) in "
                  f"{time.perf_counter() - t0:.0f} s")
        trees = {"this tree": REPO, a.rev: old_tree}
        configs = {k: a.config for k in trees}
        pin = None
        if a.config_from == "rev":
            d = finish(run_python(old_tree, ["-c", RESOLVE, a.config]),
                       f"resolving {a.config} in {rev}")
            pin = {"model": d["model"], "data": {k: d["data"][k] for k in PINNED_DATA},
                   "batch_size": d["train"]["batch_size"],
                   "num_threads": d["train"]["num_threads"]}
            print(f"[speed] both trees train the model of {a.config} as {rev} defines it, on "
                  f"its inputs ({', '.join(f'data.{k}={v}' for k, v in pin['data'].items())}, "
                  f"batch {pin['batch_size']}, {a.threads or pin['num_threads']} threads); data loading and "
                  f"engine options are each tree's own {a.config}")
        runs = {k: [] for k in trees}
        for r in range(a.rounds):
            order = list(trees) if r % 2 == 0 else list(trees)[::-1]
            for k in order:
                res = measure(trees[k], configs[k], root, work,
                              f"lite-{r}-{'new' if k == 'this tree' else 'old'}",
                              a.threads, a.warmup, a.steps,
                              overrides=a.set if k == "this tree" else (), pin=pin)[0]
                runs[k].append(res)
                print(f"[speed] round {r + 1} {k:>10}: {res['rate']:.3f} steps/s "
                      f"({res['timed_steps']} steps, {res['threads']} threads, data "
                      f"{res['data_s'] / res['timed_steps'] * 1000:.0f} ms/step), load {load()}",
                      flush=True)
        rates = {k: median([r["rate"] for r in v]) for k, v in runs.items()}
        params = {k: v[0]["parameters"] for k, v in runs.items()}
        # each round's two runs are adjacent in time: the speed-up is the geometric mean of
        # the rounds' ratios (a loaded round slows both of its runs)
        ratios = [n["rate"] / o["rate"] for n, o in zip(runs["this tree"], runs[a.rev])]
        own = None
        if a.also_own and a.config_from == "rev":
            own = measure(REPO, a.config, root, work, "own", a.threads, a.warmup, a.steps,
                          overrides=a.set)[0]
            print(f"[speed] this tree's own {a.config} preset: {own['rate']:.3f} steps/s "
                  f"({own['parameters']:,} parameters), load {load()}", flush=True)

        sweep = {}
        if not a.no_sweep:
            n = a.sweep_steps or a.steps
            layouts = {}
            for k in (a.rev, "this tree"):
                proc = run_python(trees[k], ["-c", SWEEP_DEFAULTS])
                jobs, threads = finish(proc, f"sweep defaults of {k}")
                layouts[(k, jobs, threads)] = k
            for spec in filter(None, a.concurrency.split(",")):
                jobs, threads = (int(v) for v in spec.lower().split("x"))
                layouts[("this tree", jobs, threads)] = "this tree"
            for (k, jobs, threads) in layouts:
                res = measure(trees[k], configs[k], root, work, f"sweep-{jobs}x{threads}-"
                              f"{'new' if k == 'this tree' else 'old'}", threads, a.warmup, n, jobs,
                              overrides=a.set if k == "this tree" else (), pin=pin)
                total = sum(r["rate"] for r in res)
                sweep[f"{k} {jobs}x{threads}"] = {"tree": k, "jobs": jobs, "threads": threads,
                                                  "total_rate": total,
                                                  "rates": [r["rate"] for r in res]}
                print(f"[speed] sweep {k:>10} {jobs} run(s) x {threads} thread(s): "
                      f"{total:.3f} steps/s in total "
                      f"({', '.join(f'{r:.3f}' for r in sweep[f'{k} {jobs}x{threads}']['rates'])}),"
                      f" load {load()}", flush=True)
    finally:
        if not a.keep:
            subprocess.run(["git", "worktree", "remove", "--force", str(old_tree)], cwd=REPO,
                           capture_output=True)
            shutil.rmtree(work, ignore_errors=True)

    speedup = 1.0
    for r in ratios:
        speedup *= r ** (1.0 / len(ratios))
    print()
    print(f"| tree | revision | parameters | " +
          " | ".join(f"round {r + 1} steps/s" for r in range(a.rounds)) + " | median steps/s |")
    print("|---|---|---|" + "---|" * a.rounds + "---|")
    for k in trees:
        label = f"{head}{'+' if dirty else ''}" if k == "this tree" else rev
        print(f"| {k} | {label} | {params[k]:,} | " +
              " | ".join(f"{r['rate']:.3f}" for r in runs[k]) + f" | {rates[k]:.3f} |")
    print("| speed-up | | | " + " | ".join(f"{r:.2f} x" for r in ratios) + f" | {speedup:.2f} x "
          "(geometric mean) |")
    same = params["this tree"] == params[a.rev]
    print(f"parameters equal: {'yes' if same else 'NO'}")
    if own is not None:
        print(f"this tree's own {a.config} preset: {own['rate']:.3f} steps/s, "
              f"{own['parameters']:,} parameters")
    if sweep:
        defaults = [v for v in sweep.values()][:2]
        old_s = next(v for v in defaults if v["tree"] == a.rev)
        new_s = next(v for v in defaults if v["tree"] == "this tree")
        for name, v in sweep.items():
            print(f"sweep {name} (runs x threads): {v['total_rate']:.3f} steps/s total")
        print(f"sweep speedup (defaults, {new_s['jobs']}x{new_s['threads']} vs "
              f"{old_s['jobs']}x{old_s['threads']}): {new_s['total_rate'] / old_s['total_rate']:.2f} x")
    if a.json:
        Path(a.json).write_text(json.dumps({
            "rev": a.rev, "rev_short": rev, "head": head, "dirty": bool(dirty),
            "cpus": os.cpu_count(), "frames": a.frames, "warmup": a.warmup, "steps": a.steps,
            "runs": runs, "rates": rates, "ratios": ratios, "parameters": params,
            "sweep": sweep, "own_preset": own, "speedup": speedup}, indent=1))
    print(f"speedup vs {a.rev}: {speedup:.2f} x")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
