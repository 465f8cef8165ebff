"""``python -m t2s.demo`` (``make demo``): the whole workbench once, on the synthetic benchmark.

Stages (each prints a ``[demo]`` line with its wall time; tqdm bars inside):

1. data: write the synthetic tri-sensor set into ``demo/data`` (skipped when complete);
2. train: TSFormer, ``lite`` preset (C+L+R5, LRPS + SPMA), for a fixed number of steps
   (the same on a loaded and a quiet machine; the time estimate comes after the first steps);
3. evaluate: the VoD protocol (EAA / DCA), grounding accuracy, breakdown by required cue,
   modality dropout, on the validation split;
4. notebooks: ``01_dataset_statistics`` and ``04_qualitative`` headless through papermill;
5. summary: ``demo/summary.md`` and ``demo/summary.json`` (numbers, stage times, figures).

Everything goes to ``demo/`` (gitignored). The budget lives in :data:`BUDGET` (the one
place to change it): a step count, so the numbers do not depend on how loaded the machine
is; the whole demo is sized to stay under 30 minutes on 2 quiet CPU cores, and it says how
long it will take once it has timed its first steps (with a warning on a machine much slower
than the README's). Running it again reuses what is finished: the data set, the trained
checkpoint (training resumes only if it stopped before its last step; a run folder of
another budget is moved to ``train.previous``), and re-runs evaluation and notebooks.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import threading
import time
from pathlib import Path

from . import workbench as wb
from .engine.checkpoint import CheckpointError, load_checkpoint
from .io import atomic_write_json, atomic_write_text
from .notebook_params import repo_root, resolve
from .viz import plots

#: the demo's size and step budget (measured stage times are written to demo/summary.*)
BUDGET = {
    "frames": 500,            # synthetic frames (>= 500), 10 per street scene
    "image_scale": 0.25,      # images stored at 484 x 304: lite asks for 0.5, but a root is
                              # never enlarged, so the demo trains at quarter scale (steps/min)
    "seed": 0,
    "preset": "lite",         # the model trained (C+L+R5, LRPS + SPMA)
    "train_steps": 1000,      # optimisation steps of batch 4 (train.max_steps): the README's
                              # numbers hold on any machine, however slow or loaded
    # the README's run: 974 steps in 906 s of training on the shared 2-core CPU machine
    # (1.08 steps/s); the estimate compares this machine with it
    "reference_steps_per_s": 1.08,
    "slow_warning": 0.5,      # warn below this share of the reference rate (2x slower)
    "rate_probe": (10, 30),   # time the steps between these two (the first ones warm up)
    "eval_split": "val",
    "eval_max_frames": 0,     # 0: the whole validation split
    "notebook_frames": 2,     # frames shown by the qualitative notebook
    "mafs_steps": 8,          # notebook 04's MAFS panel: a tiny MAFS model of these steps
    "rest_seconds": 120,      # evaluation + notebooks at the reference rate (the README's
                              # run: 25 + 32 s; room for notebook 04's MAFS model)
    "total_minutes": 30,      # the promise: all stages together on 2 quiet cores
}


def _stage(i: int, n: int, name: str, t0: float) -> None:
    print(f"\n[demo] stage {i}/{n}: {name}  (elapsed {time.monotonic() - t0:.0f} s)", flush=True)


def _minutes(seconds: float) -> str:
    m = seconds / 60.0
    return f"{m:.0f} minute{'s' if round(m) != 1 else ''}" if m >= 1.5 else \
        f"{max(1, round(seconds)):.0f} s"


def step_rate(records, probe=(10, 30)):
    """``(steps per second, first step, last step)`` from a training log's ``train`` records:
    between the first record at step >= ``probe[0]`` and the first at step >= ``probe[1]``
    (by the trainer's own ``train_time_s``: steps and data loading, not checkpoints), or
    None while the log has not got that far."""
    train = [r for r in records if r.get("event") == "train" and "train_time_s" in r]
    a = next((r for r in train if r["step"] >= probe[0]), None)
    b = next((r for r in train if a is not None and r["step"] >= max(probe[1], a["step"] + 1)),
             None)
    if a is None or b is None or b["train_time_s"] <= a["train_time_s"]:
        return None
    return (b["step"] - a["step"]) / (b["train_time_s"] - a["train_time_s"]), a["step"], b["step"]


def estimate_lines(rate: float, steps_done: int, b: dict, span=None) -> list[str]:
    """What the demo says once it has timed its first steps: the time left (training, then
    evaluation and notebooks scaled by this machine's speed), and one warning line when the
    machine is much slower than the README's reference."""
    ref = float(b["reference_steps_per_s"])
    left = max(0, int(b["train_steps"]) - int(steps_done)) / rate
    rest = float(b["rest_seconds"]) * ref / rate
    where = f" over steps {span[0]}-{span[1]}" if span else ""
    lines = [f"[demo] {rate:.2f} steps/s{where} (the README's machine: {ref:.2f}): training "
             f"ends in about {_minutes(left)}, the demo about {_minutes(left + rest)} from now"]
    if rate < float(b["slow_warning"]) * ref:
        lines.append(f"[demo] warning: this machine trains {ref / rate:.1f}x slower than the "
                     f"README's reference ({rate:.2f} against {ref:.2f} steps/s: other "
                     f"processes on the cores, or fewer of them); the numbers will still be "
                     f"the README's, it only takes longer")
    return lines


class RateProbe:
    """Watches a run folder's ``log.jsonl`` while it trains (a daemon thread) and prints
    :func:`estimate_lines` once the steps of ``b["rate_probe"]`` are done. Only records
    after the trainer's next ``start`` / ``resume`` event count (a resumed run's old ones
    do not)."""

    def __init__(self, log_path: Path, b: dict, write=None, poll_s: float = 0.5):
        self.path, self.b, self.poll_s = Path(log_path), b, poll_s
        self.write = write or _bar_safe_print
        self.lines = None        # what was printed (None until it was)
        self.rate = None
        self._starts = self._count_starts(self._records())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-rate-probe", daemon=True)

    def _records(self) -> list:
        try:
            text = self.path.read_text()
        except (FileNotFoundError, OSError):
            return []
        out = []
        for line in text.splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:    # a line being written
                pass
        return out

    @staticmethod
    def _count_starts(records) -> int:
        return sum(r.get("event") in ("start", "resume") for r in records)

    def check(self) -> bool:
        """Print the estimate if the probe's steps are done; whether it has been printed."""
        if self.lines is not None:
            return True
        recs, seen, mine = self._records(), 0, None
        for i, r in enumerate(recs):
            if r.get("event") in ("start", "resume"):
                seen += 1
                if seen == self._starts + 1:
                    mine = recs[i + 1:]
        if mine is None:
            return False
        got = step_rate(mine, tuple(self.b["rate_probe"]))
        if got is None:
            return False
        self.rate, a, z = got
        self.lines = estimate_lines(self.rate, z, self.b, span=(a, z))
        for line in self.lines:
            self.write(line)
        return True

    def _run(self):
        while not self._stop.wait(self.poll_s):
            if self.check():
                return

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        if exc[0] is None:
            self.check()         # a short run can end between two polls


def _bar_safe_print(line: str) -> None:
    """A line printed above tqdm's bar (from the probe's thread) without breaking it."""
    from tqdm.auto import tqdm
    tqdm.write(line)
    sys.stdout.flush()


def train_stage(b: dict, root, run: Path, threads: int = 2) -> dict:
    """Stage 2: ``b["preset"]`` for ``b["train_steps"]`` steps into ``run`` (resumed when it
    stopped early, kept when finished); prints the time estimate after the first steps.
    Returns the trainer's summary plus ``steps_per_s`` (measured here, None when no step
    was trained) and ``batch_size``."""
    ref = float(b["reference_steps_per_s"])
    cfg = wb.train_config(b["preset"], root, threads=threads,
                          overrides=[f"train.max_steps={int(b['train_steps'])}",
                                     "train.time_budget_s=0", "train.eval_every=0",
                                     f"train.num_threads={threads}", f"train.seed={b['seed']}"])
    done = _trained_steps(run)
    if done < int(b["train_steps"]):
        left = int(b["train_steps"]) - done
        print(f"[demo] {left} steps to train{f' (resuming at step {done})' if done else ''}: "
              f"about {_minutes(left / ref)} at the README's {ref:.2f} steps/s; this "
              f"machine's rate follows after step {b['rate_probe'][1]}", flush=True)
    try:
        with RateProbe(run / "log.jsonl", b) as probe:
            summary = wb.train_run(cfg, run, progress=True)
    except CheckpointError as e:   # a run folder of another budget or config: keep it aside
        aside = run.with_name(run.name + ".previous")
        if aside.exists():
            shutil.rmtree(aside)
        run.rename(aside)
        print(f"[demo] {run} holds a run of another budget or config, moved to {aside} "
              f"({str(e).split('Differences: ')[-1][:200]}); training anew", flush=True)
        return train_stage(b, root, run, threads)
    if done >= int(b["train_steps"]):
        print(f"[demo] {run}: reusing the trained checkpoint ({done} steps)", flush=True)
    return {**summary, "steps_per_s": probe.rate, "batch_size": cfg.train.batch_size}


def _trained_steps(run: Path) -> int:
    """The step of ``run``'s checkpoint (0 without one, or an unreadable one)."""
    if not (run / "checkpoint").exists():
        return 0
    try:
        return int(load_checkpoint(run / "checkpoint").get("step") or 0)
    except Exception:   # noqa: BLE001  (the trainer says what is wrong with it)
        return 0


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

    _stage(2, n, f"train TSFormer ({b['preset']} preset, C+L+R5, {b['train_steps']} steps)",
           t0)
    t = time.monotonic()
    run = out / "train"
    summary = train_stage(b, root, run, threads)
    log = plots.read_train_log(run / "log.jsonl")
    fig = plots.plot_loss_curves(log)
    fig.savefig(figs / "loss_curves.png", dpi=110, bbox_inches="tight")
    steps = int(summary.get("step", 0))
    train_s = float(summary.get("train_time_s", 0.0))
    times["train"] = time.monotonic() - t
    rate = steps / train_s if train_s > 0 else None
    print(f"[demo] trained {steps} steps in {train_s:.0f} s of training time"
          + (f" ({rate:.2f} steps/s; the README's machine: "
             f"{b['reference_steps_per_s']:.2f})" if rate else ""), flush=True)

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
                           "checkpoint": str(run), "checkpoint_mafs": "",
                           "train_steps": b["mafs_steps"],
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
           "train": {"run": str(run), "steps": steps, "batch_size": summary["batch_size"],
                     "train_time_s": train_s,
                     "steps_per_s": round(rate, 3) if rate else None,
                     "reference_steps_per_s": b["reference_steps_per_s"],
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
             f"TSFormer `{doc['budget'].get('preset', 'lite')}` (C+L+R5, LRPS + SPMA) trained "
             f"{doc['train']['steps']} steps of batch {doc['train'].get('batch_size', 4)} in "
             f"{doc['train']['train_time_s']:.0f} s"
             + (f" ({doc['train']['steps_per_s']:.2f} steps/s; the README's machine "
                f"{doc['train']['reference_steps_per_s']:.2f})"
                if doc["train"].get("steps_per_s") else "")
             + f"; evaluated on {m.get('frames')} {doc['budget']['eval_split']} frames.", "",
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
    p.add_argument("--steps", type=int, default=None,
                   help=f"training steps of batch 4 (default {BUDGET['train_steps']})")
    p.add_argument("--frames", type=int, default=None,
                   help=f"synthetic frames (default {BUDGET['frames']})")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--train-seconds", type=float, default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.train_seconds is not None:
        p.error("--train-seconds is gone: the demo trains a number of steps, so that its "
                "numbers do not depend on the machine's load; use --steps N "
                f"(default {BUDGET['train_steps']})")
    if a.steps is not None and a.steps < 1:
        p.error(f"--steps {a.steps}: give at least 1")
    over = {k: v for k, v in (("train_steps", a.steps), ("frames", a.frames)) if v is not None}
    run_demo(a.out, over, threads=a.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
