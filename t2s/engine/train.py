"""Training loop: AdamW + clipping + schedule, JSONL log, periodic evaluation, atomic
checkpoints, exact resume, and torch.distributed (DDP) when launched by ``torchrun``.

The loop
    :func:`train` runs a :class:`Trainer` in named steps: build (``t2s.models.build``: model
    and criterion; optimiser, data order, schedule), start or resume, then
    :meth:`Trainer.train_one_epoch` until the steps, epochs or time budget run out
    (:meth:`~Trainer.train_step` a batch, :meth:`~Trainer.log_step`,
    :meth:`~Trainer.save_checkpoint` every ``ckpt_every`` steps, :meth:`~Trainer.evaluate`
    every ``eval_every`` steps / ``eval_every_s`` seconds), a last checkpoint and evaluation.

Budgets, schedule and averaging (the experiment protocol)
    A run stops at ``train.max_steps`` (the unit of comparison between arms), else at
    ``time_budget_s``, else after ``epochs``; the summary and the log record the steps and the
    training time (``train_time_s``) together.  The learning rate decays over that budget
    (:func:`lr_horizon`): by step with ``max_steps`` (cosine reaches its floor, 0.001 x lr, at
    the last step), by the share of the time budget spent when time is the budget.  With
    ``train.ema_decay`` an average of the weights (:mod:`t2s.engine.ema`) is what every
    evaluation and the checkpoint's ``model`` use; the checkpoint keeps both, so a resume
    continues the average.  During the first ``model.topk_warmup_steps`` steps SPMA uses the
    dense softmax instead of its Top-K (t2s.models.fusion.set_topk_warmup).

Exact resume
    The data order of epoch ``e`` is ``DistributedSampler(seed=train.seed).set_epoch(e)``
    (also with one process: ``num_replicas=1``), augmentation draws come from
    ``(seed, epoch, index)`` (see t2s.data.dataset), the DataLoader gets its own generator
    so it never touches the global RNG, and a checkpoint stores model, optimiser, scheduler,
    step, epoch, batch position and the torch / numpy / python RNG states (of every rank).
    Resuming rebuilds the epoch's order, skips the batches already done (without loading
    them) and restores the RNGs, so the remaining steps are the same computation as in an
    uninterrupted run (bit-identical on CPU with ``train.deterministic=true``, one thread).

Distributed
    ``torchrun --nproc_per_node N python -m t2s train ...``: gloo on CPU, nccl on CUDA (one
    GPU per process, ``LOCAL_RANK``), DistributedSampler shards each epoch, DDP averages the
    gradients, rank 0 alone logs, evaluates and writes checkpoints (the others wait at a
    barrier). ``train.batch_size`` is per process, so the global batch is N times it.

Ctrl-C and SIGTERM
    stop the run cleanly (:class:`StopSignals`): the step in progress is finished, a checkpoint
    of it is written (atomically, as always) and :class:`TrainingInterrupted` is raised; the
    train command turns it into one line with the command that resumes the run. A second
    Ctrl-C before the save stops at once without saving; during the save it is ignored.

Resuming with changed options
    Only the keys of :data:`t2s.engine.checkpoint.RESUME_MAY_DIFFER` may differ from the
    checkpoint's config: the budget (``train.max_steps``, ``train.time_budget_s``), the
    bookkeeping (``log_every``, ``eval_every``, ``ckpt_every`` ...), the device and threads,
    where the data lies and how it is loaded (``data.root``, ``data.num_workers``,
    ``data.cache_dir``) and the evaluation options.  Any other change (``model.*``, the
    data's meaning, the optimiser, the seed ...) would make the resumed run another run and is
    refused with an error naming the differences.  An allowed change is applied from the
    resumed step on (a longer ``max_steps`` also stretches the schedule's decay from there) and
    the run folder keeps describing its run (:func:`record_resume`): ``config.yaml`` becomes
    the config the run continues with, ``config_changes.jsonl`` gets one line per changed key,
    ``{"step": s, "key": ..., "old": ..., "new": ...}`` (the new value holds from step ``s``
    on), the ``resume`` record of the log lists them, and one line on stderr says so.

Console (``progress=True``, rank 0)
    A tqdm bar over what bounds the run: ``max_steps`` steps; else the seconds of the
    ``time_budget_s`` (a time budget alone: the step count is shown beside it); else
    ``epochs`` x steps per epoch.  Each periodic evaluation prints one line of its headline
    numbers, and the run ends with a short summary (steps, training time, the final loss and
    the final evaluation's numbers when it evaluated).

Log (``RUN_DIR/log.jsonl``), one JSON object a line, ``"event"`` one of ``start``,
``train`` (step, epoch, lr, losses, step/data seconds, train_time_s), ``eval`` (metrics),
``checkpoint``, ``resume`` (with ``config_changes`` when options changed), ``end``.
"""
from __future__ import annotations

import collections
import contextlib
import ctypes
import json
import math
import os
import random
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, DistributedSampler

from ..config import Config, ConfigError
from ..data.dataset import build_dataset, collate
from ..io import atomic_write_text
from ..models import build
from ..models.fusion import set_topk_warmup
from .checkpoint import (check_resume_config, load_checkpoint, load_model_state, rng_state,
                         save_checkpoint, set_rng_state)
from .device import to_device
from .ema import ModelEMA
from .infer import evaluate_model


# -- distributed set-up -----------------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self):
        if self.enabled:
            torch.distributed.barrier()

    def mean(self, value: float) -> float:
        if not self.enabled:
            return float(value)
        t = torch.tensor([float(value)], dtype=torch.float64,
                         device=self.device if self.device.type == "cuda" else "cpu")
        torch.distributed.all_reduce(t)
        return float(t.item()) / self.world

    def max(self, value: int) -> int:
        if not self.enabled:
            return int(value)
        t = torch.tensor([int(value)], dtype=torch.int64,
                         device=self.device if self.device.type == "cuda" else "cpu")
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return int(t.item())


def setup_distributed(device: str = "auto") -> Dist:
    """Read torchrun's environment; init the process group (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device=cuda but no CUDA device is available")
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if use_cuda:
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    else:
        dev = torch.device("cpu")
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if use_cuda else "gloo",
                                             init_method="env://")
    return Dist(rank=rank, world=world, local_rank=local, device=dev)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def keep_freed_memory() -> None:
    """glibc only: serve blocks up to 32 MiB from the heap and keep freed memory for reuse.

    By default every tensor over about 128 KiB is a fresh ``mmap`` that is unmapped when freed,
    so each step page-faults (and zeroes) all of its large activations and gradients again;
    kept, they are reused.  Values are unchanged; the process keeps its peak memory.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 * 2 ** 20)      # M_MMAP_THRESHOLD (glibc's maximum)
        libc.mallopt(-1, 2 ** 30)           # M_TRIM_THRESHOLD
    except (OSError, AttributeError):       # not glibc
        pass


def set_determinism(deterministic: bool, num_threads: int) -> None:
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        torch.set_num_threads(1)
    elif num_threads:
        torch.set_num_threads(int(num_threads))


# -- optimiser and schedule ---------------------------------------------------------------------------
def build_optimizer(model: torch.nn.Module, tcfg) -> torch.optim.Optimizer:
    """AdamW over the parameters that require gradients (paper: lr = wd = 1e-4).

    Weight decay is applied to every trainable parameter, as mmdet3d's FUTR3D configs do.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    # the fused kernel (one pass per tensor, CPU and CUDA): the same update up to float rounding
    # (tests/test_speed_equivalence.py), several times faster than the per-tensor loop on CPU
    fused = bool(params) and all(p.dtype == torch.float32 and p.device.type in ("cpu", "cuda")
                                 for p in params)
    return torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay,
                             fused=fused or None)


LR_FLOOR = 1e-3   # the schedules' smallest multiplier of the base lr (warm-up start, cosine end)


def lr_horizon(tcfg) -> str:
    """What the schedule decays over: ``"steps"`` (``train.max_steps``, or ``epochs`` x steps
    per epoch when no budget is set) or ``"time"`` (``train.time_budget_s`` without
    ``max_steps``: the lr follows the share of the training time spent)."""
    return "time" if tcfg.max_steps <= 0 and tcfg.time_budget_s > 0 else "steps"


def schedule_factor(progress: float, scheduler: str, milestones=()) -> float:
    """The schedule after warm-up at ``progress`` (clipped to [0, 1]) of its horizon: cosine
    from 1 to LR_FLOOR, ``step`` x0.1 at each milestone fraction, ``constant`` 1."""
    t = min(1.0, max(0.0, float(progress)))
    if scheduler == "constant":
        return 1.0
    if scheduler == "cosine":
        return LR_FLOOR + (1 - LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * t))
    if scheduler == "step":
        return 0.1 ** sum(t >= m for m in milestones)
    raise ValueError(f"unknown train.scheduler {scheduler!r} (cosine | step | constant)")


def lr_factor(step: int, total: int, scheduler: str, warmup: int, milestones=()) -> float:
    """Multiplier of the base lr at optimisation step ``step`` (0-based) of ``total``: a linear
    warm-up from LR_FLOOR over ``warmup`` steps, then :func:`schedule_factor` over the steps
    left, so that the last step (``total - 1``) gets the cosine's floor."""
    if warmup and step < warmup:
        return LR_FLOOR + (1 - LR_FLOOR) * step / warmup
    return schedule_factor((step - warmup) / max(1, total - 1 - warmup), scheduler, milestones)


def build_scheduler(optimizer, tcfg, total_steps: int):
    """LambdaLR of :func:`lr_factor`; with the ``time`` horizon (:func:`lr_horizon`) only the
    warm-up (the trainer sets the decay from the time spent, :meth:`Trainer.set_lr`)."""
    scheduler = tcfg.scheduler if lr_horizon(tcfg) == "steps" else "constant"

    def fn(step):  # a plain closure: LambdaLR keeps no state for it (weights_only safe)
        return lr_factor(step, total_steps, scheduler, tcfg.warmup_steps, tcfg.step_milestones)
    schedule_factor(0.0, tcfg.scheduler, tcfg.step_milestones)  # validate the name
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)


# -- training-mode helpers ------------------------------------------------------------------------------
def set_train_mode(model: torch.nn.Module, norm_eval: bool) -> None:
    """``model.train()``; with ``norm_eval`` every BatchNorm layer stays in eval mode (uses
    and keeps its running statistics), mmdet's ``norm_eval`` option."""
    model.train()
    if norm_eval:
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()


def sync_buffers(model: torch.nn.Module, dist: "Dist") -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank, so that all
    ranks hold the same full state (DDP already keeps the parameters identical)."""
    if dist.enabled:
        for b in model.buffers():
            torch.distributed.broadcast(b.data, src=0)


def global_num_targets(targets, dist: "Dist") -> float:
    """Referred boxes per process, averaged over processes (so that DDP's gradient mean
    equals the gradient of one process normalising by the global batch's box count)."""
    n = float(sum(int(t["boxes"].reshape(-1, 7).shape[0]) for t in targets))
    return dist.mean(n) if dist.enabled else n


# -- Ctrl-C and SIGTERM ---------------------------------------------------------------------------
class TrainingInterrupted(Exception):
    """Training stopped by SIGINT or SIGTERM after ``step`` steps; ``saved_step`` is the step
    the run's ``checkpoint`` holds (None: no checkpoint was written)."""

    def __init__(self, signum: int, step: int, saved_step, checkpoint: Path, rank: int = 0):
        self.signum, self.step, self.saved_step = int(signum), int(step), saved_step
        self.checkpoint, self.rank = Path(checkpoint), rank
        super().__init__(self.describe())

    @property
    def signame(self) -> str:
        return signal.Signals(self.signum).name

    def describe(self) -> str:
        if self.saved_step is None:
            return f"interrupted by {self.signame} at step {self.step}: no checkpoint written"
        if self.saved_step == self.step:
            return f"interrupted by {self.signame}: step {self.step} saved to {self.checkpoint}"
        return (f"interrupted by {self.signame} at step {self.step} before it was saved: "
                f"{self.checkpoint} holds step {self.saved_step}")


class _StopNow(KeyboardInterrupt):
    """Raised by :class:`StopSignals`' handler where a signal stops the run at once."""


class StopSignals:
    """SIGINT / SIGTERM during :func:`train` (a context manager; inert outside the main thread).

    Modes: ``"now"`` (set-up, and evaluations under :meth:`immediate`): a signal stops at once.
    ``"step"`` (the training loop): the first signal is only recorded; the loop asks
    :meth:`requested` after each step, then saves that step and raises. A second SIGINT stops
    at once without saving (the previous checkpoint stays as it was); a further SIGTERM (which
    torchrun sends after forwarding a Ctrl-C) is only recorded. :meth:`protected` (checkpoint
    writes): signals are recorded, never raised, so that a checkpoint is always written whole.
    Leaving the context by a stop-at-once raises :class:`TrainingInterrupted` instead.
    """

    def __init__(self, checkpoint: Path):
        self.checkpoint, self.signum, self.mode = Path(checkpoint), None, "now"
        self.step, self.saved_step, self.rank = 0, None, 0
        self._previous, self._on_exit = {}, []

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, typ, exc, tb):
        self.mode = "protected"
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        for fn in self._on_exit:
            fn()
        if isinstance(exc, _StopNow):
            raise self.interrupted() from None
        return False

    def _handle(self, signum, frame):
        first = self.signum is None
        if first:
            self.signum = signum
        if self.mode == "now" or (self.mode == "step" and not first and signum == signal.SIGINT):
            raise _StopNow()

    def on_exit(self, fn) -> None:
        """Call ``fn()`` when the context ends (closing a progress bar before the message)."""
        self._on_exit.append(fn)

    def requested(self, dist: Dist) -> bool:
        """Was a stop asked for (on any rank: every rank calls this at the same step)?"""
        signum = dist.max(self.signum or 0)
        if signum and self.signum is None:
            self.signum = signum
        return bool(signum)

    @contextlib.contextmanager
    def protected(self):
        previous, self.mode = self.mode, "protected"
        try:
            yield
        finally:
            self.mode = previous

    @contextlib.contextmanager
    def immediate(self):
        """A signal (or one already recorded) raises at once inside (an evaluation)."""
        if self.signum is not None:
            raise _StopNow()
        previous, self.mode = self.mode, "now"
        try:
            yield
        finally:
            self.mode = previous

    def interrupted(self) -> TrainingInterrupted:
        return TrainingInterrupted(self.signum or signal.SIGINT, self.step, self.saved_step,
                                   self.checkpoint, self.rank)


def _ignore_stop_signals(worker_id: int) -> None:
    """DataLoader workers leave SIGINT / SIGTERM to the training process, which stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


# -- the loop -------------------------------------------------------------------------------------
class JsonlLog:
    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled

    def write(self, **record):
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()

    def truncate_after(self, step: int):
        """Drop records of steps past ``step`` (written after the checkpoint a resume uses)."""
        if not (self.enabled and self.path.exists()):
            return
        keep = [ln for ln in self.path.read_text().splitlines()
                if ln.strip() and _record_step(ln) <= step]
        atomic_write_text(self.path, "".join(ln + "\n" for ln in keep))


def _record_step(line: str) -> float:
    """A log line's step (a torn last line, from a killed process, counts as past every step)."""
    try:
        return json.loads(line).get("step", 0)
    except json.JSONDecodeError:
        return math.inf


def _loss_items(losses: dict) -> dict:
    return {k: float(v.detach()) for k, v in losses.items()
            if torch.is_tensor(v) and v.numel() == 1}


CONFIG_CHANGES = "config_changes.jsonl"


def record_resume(out_dir, cfg: Config, step: int, changes, announce: bool = True) -> list:
    """Make the run folder describe the run resumed at ``step`` with ``cfg``.

    ``changes``: ``[(key, old, new), ...]`` (:func:`t2s.engine.checkpoint.check_resume_config`).
    ``config.yaml`` is rewritten with ``cfg``; ``config_changes.jsonl`` keeps its records of
    earlier steps and gets one line per change, ``{"step", "key", "old", "new"}`` (records of
    ``step`` or later came from a resume of the same checkpoint that did not save again: this
    one replaces them, as the log drops the records past the checkpoint).  With ``announce``
    and a change, one line on stderr.  Returns the records written."""
    out_dir = Path(out_dir)
    path = out_dir / CONFIG_CHANGES
    kept = []
    if path.exists():
        kept = [ln for ln in path.read_text().splitlines()
                if ln.strip() and _record_step(ln) < step]
    records = [{"step": int(step), "key": k, "old": old, "new": new} for k, old, new in changes]
    lines = kept + [json.dumps(r) for r in records]
    if lines:
        atomic_write_text(path, "".join(ln + "\n" for ln in lines))
    elif path.exists():
        path.unlink()
    cfg.save(out_dir / "config.yaml")
    if records and announce:
        print(f"resumed at step {step} with changed options: "
              + ", ".join(f"{r['key']} {r['old']!r} -> {r['new']!r}" for r in records)
              + f" (config.yaml updated; recorded in {path})", file=sys.stderr, flush=True)
    return records


#: the headline numbers of an evaluation on the console: (metric key, label); all in %
HEADLINE = (("EAA_mAP", "EAA mAP"), ("DCA_mAP", "DCA mAP"), ("EAA_mAOS", "EAA mAOS"),
            ("Acc@0.25", "Acc@0.25"), ("Acc@0.5", "Acc@0.5"))


def metrics_line(metrics: dict) -> str:
    """An evaluation's headline numbers in one line (any other numbers when it has none of
    :data:`HEADLINE`: an ``evaluate_fn`` of one's own)."""
    def num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    parts = [f"{label} {metrics[k]:.2f}" for k, label in HEADLINE if num(metrics.get(k))]
    if parts:
        return ", ".join(parts) + " (%)"
    other = [f"{k} {v:.4g}" for k, v in metrics.items() if num(v)][:6]
    return ", ".join(other) if other else "no metrics"


def losses_text(losses: dict) -> str:
    """``total`` and the main terms of one step's losses (no auxiliary layers, no counts)."""
    total = losses.get("total", float("nan"))
    terms = [f"{k} {v:.3f}" for k, v in losses.items()
             if k not in ("total", "aux", "num_targets") and "_aux" not in k]
    return f"{total:.3f}" + (f" ({', '.join(terms)})" if terms else "")


def summary_text(summary: dict) -> str:
    """The console summary of a finished run (:meth:`Trainer.run`'s dict): one line of steps,
    time and loss, and one of the final evaluation when there was one."""
    stop = {"time_budget_s": " (the time budget)", "epochs": " (the epochs)"}.get(
        summary.get("stopped_by"), "")
    line = (f"done: {summary['step']} steps{stop}, {summary['train_time_s']:.1f} s of "
            f"training ({summary['wall_s']:.1f} s in all)")
    if summary.get("losses"):
        n = summary.get("loss_steps") or 0
        line += f"; final loss {losses_text(summary['losses'])}"
        if n > 1 and summary.get("loss_mean") is not None:
            line += f"; mean of the last {n} steps {summary['loss_mean']:.3f}"
    ev = summary.get("eval")
    if ev:
        line += (f"\nfinal evaluation (step {ev['step']}): "
                 + metrics_line({k: v for k, v in ev.items() if k != "step"}))
    return line


def train(cfg: Config, out_dir, resume: bool = False, progress: bool = True,
          evaluate_fn=None, keep_model: bool = False) -> dict:
    """Train ``cfg`` into ``out_dir``; returns a summary dict (rank 0's view; this process's
    model under ``"model"`` when ``keep_model``).

    ``evaluate_fn(model, cfg, max_frames) -> dict`` runs the periodic evaluations (default:
    :func:`t2s.engine.infer.evaluate_model` on ``data.val_split``).

    ``progress``: the console reports of rank 0 (the tqdm bar, a line per periodic
    evaluation, the closing summary: see the module's "Console"); off, the run prints nothing
    but a resume's notice of changed options.  The summary holds ``eval`` (the last
    evaluation's metrics and step, None without one) and ``stopped_by`` (``max_steps``,
    ``time_budget_s``, ``epochs``, or None when stopped by a signal).

    SIGINT / SIGTERM raise :class:`TrainingInterrupted` after saving the last finished step
    (see :class:`StopSignals`).
    """
    with StopSignals(Path(out_dir) / "checkpoint") as signals:
        trainer = Trainer(cfg, out_dir, resume, signals, evaluate_fn)
        summary = trainer.run(progress)
        if keep_model:   # the averaged weights when train.ema_decay is on (what was evaluated)
            summary["model"] = trainer.eval_model
        return summary


class Trainer:
    """One training run in named steps: built from the config (:meth:`__init__`), started or
    resumed, then :meth:`train_one_epoch` until the step count, the epochs or the time
    budget run out (:meth:`train_step` each batch, :meth:`save_checkpoint` and
    :meth:`evaluate` every ``ckpt_every`` / ``eval_every`` steps), a last checkpoint and
    evaluation, the end record.  Its position: ``step``, ``epoch``, ``skip`` (batches of
    ``epoch`` already done) and ``train_time`` (seconds of steps and data loading)."""

    def __init__(self, cfg: Config, out_dir, resume: bool, signals: StopSignals,
                 evaluate_fn=None):
        self.cfg, self.tcfg, self.signals = cfg, cfg.train, signals
        self.out_dir = Path(out_dir)
        self.ckpt_path = self.out_dir / "checkpoint"
        self.evaluate_fn = evaluate_fn or evaluate_model
        self.config_changes = []   # [(key, old, new)] of a resume with changed options
        self.dist = self._set_up_process()
        state = self._checkpoint_to_resume(resume)
        self._build()
        self.step, self.epoch, self.skip, self.train_time, self.last = 0, 0, 0, 0.0, {}
        self.console, self.bar_seconds, self.last_eval = False, False, None
        self.recent_totals = collections.deque(maxlen=20)   # the closing summary's loss
        if state is not None:
            self._restore(state)
        else:
            self._start()
        self.net = self.model
        if self.dist.enabled:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, find_unused_parameters=True,
                device_ids=[self.dist.local_rank] if self.dist.device.type == "cuda" else None)

    # -- build ---------------------------------------------------------------------------------
    def _set_up_process(self) -> Dist:
        tcfg = self.tcfg
        dist = setup_distributed(tcfg.device)
        set_determinism(tcfg.deterministic, tcfg.num_threads)
        keep_freed_memory()
        seed_everything(tcfg.seed + dist.rank)
        self.signals.rank = dist.rank
        if dist.main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        dist.barrier()
        self.log = JsonlLog(self.out_dir / "log.jsonl", dist.main)
        return dist

    def _checkpoint_to_resume(self, resume: bool):
        if resume:
            state = load_checkpoint(self.ckpt_path)
            self.config_changes = check_resume_config(state, self.cfg.to_dict())
            return state
        if self.dist.main and self.ckpt_path.exists():
            raise FileExistsError(f"{self.ckpt_path}: run folder already holds a checkpoint; "
                                  f"pass --resume to continue it or choose another --out")
        return None

    def _build(self) -> None:
        """Model and criterion (t2s.models.build), optimiser, data order and schedule."""
        tcfg, dist = self.tcfg, self.dist
        self.model, self.criterion, _ = build(self.cfg)
        self.model.to(dist.device)
        self.criterion.to(dist.device)
        self.optimizer = build_optimizer(self.model, tcfg)
        self.dataset = build_dataset(self.cfg, self.cfg.data.train_split, train=True,
                                     seed=tcfg.seed)
        self.sampler = DistributedSampler(self.dataset, num_replicas=dist.world,
                                          rank=dist.rank, shuffle=True, seed=tcfg.seed,
                                          drop_last=False)
        per_epoch = len(self.sampler) // tcfg.batch_size
        self.drop_last, self.per_epoch = per_epoch > 0, max(1, per_epoch)
        self.total = tcfg.max_steps if tcfg.max_steps > 0 else tcfg.epochs * self.per_epoch
        self.horizon = lr_horizon(tcfg)
        self.scheduler = build_scheduler(self.optimizer, tcfg, self.total)
        self.loader_gen = torch.Generator()
        self.loader_gen.manual_seed(tcfg.seed)
        self.ema = ModelEMA(self.model, tcfg.ema_decay) if tcfg.ema_decay > 0 else None
        self.topk_warmup = int(getattr(self.cfg.model, "topk_warmup_steps", 0) or 0)
        if tcfg.modality_dropout > 0 and not getattr(self.model, "sample_drops", False):
            raise ConfigError(f"train.modality_dropout={tcfg.modality_dropout:g}: the model of "
                             f"model.head={getattr(self.cfg.model, 'head', '?')!r} does not take "
                             f"per-sample modality drops; set train.modality_dropout=0")

    @property
    def eval_model(self) -> torch.nn.Module:
        """The weights evaluated and saved as the checkpoint's model: the average (EMA) when
        ``train.ema_decay`` is on, else the trained model itself."""
        return self.ema.model if self.ema is not None else self.model

    def _restore(self, state: dict) -> None:
        """Weights (and their average), optimiser, schedule, position and the RNGs of this
        rank from a checkpoint."""
        if self.ema is not None:
            load_model_state(self.model, state, "train_model")
            self.ema.load(state["model"], state.get("ema") or {})
        else:
            load_model_state(self.model, state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.epoch = int(state["step"]), int(state["epoch"])
        self.skip, self.train_time = int(state["batch_in_epoch"]), float(state["train_time_s"])
        self.signals.step = self.signals.saved_step = self.step
        ranks = state["rng"].get("ranks") if isinstance(state["rng"], dict) else None
        if ranks is not None and len(ranks) == self.dist.world:
            set_rng_state(ranks[self.dist.rank])
        else:
            set_rng_state(state["rng"]["ranks"][0] if ranks else state["rng"])
        self.log.truncate_after(self.step)
        records = []
        if self.dist.main:   # the run folder describes the run it continues (record_resume)
            records = record_resume(self.out_dir, self.cfg, self.step,
                                    self.config_changes)
        extra = {"config_changes": [{k: r[k] for k in ("key", "old", "new")} for r in records]
                 } if records else {}
        self.log.write(event="resume", step=self.step, epoch=self.epoch,
                       batch_in_epoch=self.skip, **extra)

    def _start(self) -> None:
        if self.dist.main:
            self.cfg.save(self.out_dir / "config.yaml")
        params = list(self.model.parameters())
        self.log.write(event="start", step=0, world=self.dist.world,
                       device=str(self.dist.device), total_steps=self.total,
                       lr_horizon=self.horizon, ema_decay=self.tcfg.ema_decay,
                       steps_per_epoch=self.per_epoch, parameters=sum(p.numel() for p in params),
                       trainable=sum(p.numel() for p in params if p.requires_grad))

    # -- the loop ------------------------------------------------------------------------------
    def run(self, progress: bool = True) -> dict:
        """Train to the end (or a stop signal), checkpoint, evaluate; the summary."""
        tcfg, dist = self.tcfg, self.dist
        bar, t_run = None, time.perf_counter()
        self.console = bool(progress and dist.main)
        if self.console:
            bar = self._progress_bar()
            self.signals.on_exit(bar.close)
        set_train_mode(self.model, tcfg.norm_eval)
        every = tcfg.eval_every_s
        self.next_eval_s = (math.floor(self.train_time / every) + 1) * every if every else math.inf
        stop = self.out_of_steps_or_time()
        self.signals.mode = "step"  # from here a signal stops after the step in progress
        while not stop:
            stop = self.train_one_epoch(bar)
        if bar is not None:
            bar.close()
        self.save_checkpoint(self.step, self.epoch, self.skip)
        if tcfg.eval_at_end and not self.signals.requested(dist):
            self.evaluate(final=True)
        if self.signals.requested(dist):
            raise self.signals.interrupted()
        # train_time_s: the steps and their data loading over the whole run (resumes included);
        # wall_s: this process's run, evaluations and checkpoints included
        summary = {"step": self.step, "epoch": self.epoch, "total_steps": self.total,
                   "train_time_s": round(self.train_time, 3),
                   "wall_s": round(time.perf_counter() - t_run, 3), "losses": self.last,
                   "world": dist.world, "rank": dist.rank, "stopped_by": self.stopped_by()}
        self.log.write(event="end", **summary)
        recent = list(self.recent_totals)
        summary.update(eval=self.last_eval, loss_steps=len(recent),
                       loss_mean=float(np.mean(recent)) if recent else None)
        if self.console:
            print(summary_text(summary), flush=True)
        if dist.enabled:
            torch.distributed.barrier()
        return summary

    def stopped_by(self):
        """What ended the run: ``max_steps``, ``time_budget_s`` or ``epochs`` (None: not
        ended by its budget, e.g. stopped by a signal)."""
        budget = self.tcfg.time_budget_s
        if self.tcfg.max_steps > 0 and self.step >= self.tcfg.max_steps:
            return "max_steps"
        if budget > 0 and self.train_time >= budget:
            return "time_budget_s"
        if self.tcfg.max_steps <= 0 and self.epoch >= self.tcfg.epochs:
            return "epochs"
        return None

    def _progress_bar(self):
        """The tqdm bar over what bounds the run: steps of ``max_steps``; seconds of
        ``time_budget_s`` (training time, the steps beside it) when the time budget alone
        bounds it; else ``epochs`` x steps per epoch."""
        from tqdm.auto import tqdm
        tcfg = self.tcfg
        self.bar_seconds = tcfg.max_steps <= 0 and tcfg.time_budget_s > 0
        if self.bar_seconds:
            budget = float(tcfg.time_budget_s)
            return tqdm(total=budget, initial=min(self.train_time, budget), desc="train",
                        unit="s", dynamic_ncols=True,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s "
                                   "of training [{elapsed}<{remaining}{postfix}]")
        return tqdm(total=self.total, initial=self.step, desc="train", unit="step",
                    dynamic_ncols=True)

    def out_of_steps_or_time(self) -> bool:
        budget = self.tcfg.time_budget_s
        return self.step >= self.total or (budget > 0 and self.train_time >= budget)

    def train_one_epoch(self, bar=None) -> bool:
        """The rest of epoch ``epoch`` (from batch ``skip``), or until the run stops; moves
        the position on and says whether the run stops."""
        tcfg, batch_in_epoch = self.tcfg, self.skip
        t_data = time.perf_counter()
        for batch in self._loader():
            data_s = time.perf_counter() - t_data
            losses, grad_norm, lr, step_s = self.train_step(batch)
            batch_in_epoch += 1
            self.train_time += step_s + data_s
            done_epoch = batch_in_epoch >= self.per_epoch
            self.log_step(losses, grad_norm, lr, step_s, data_s, bar)
            if self.out_of_steps_or_time():
                return self._end_epoch(batch_in_epoch, stop=True)
            if tcfg.ckpt_every and self.step % tcfg.ckpt_every == 0:
                self.save_checkpoint(self.step, self.epoch + done_epoch,
                                     0 if done_epoch else batch_in_epoch)
            if (tcfg.eval_every and self.step % tcfg.eval_every == 0) or \
                    (tcfg.eval_every_s and self.train_time >= self.next_eval_s):
                self.evaluate()
                while tcfg.eval_every_s and self.next_eval_s <= self.train_time:
                    self.next_eval_s += tcfg.eval_every_s
            if self.signals.requested(self.dist):  # Ctrl-C / SIGTERM: saved by run, then raised
                return self._end_epoch(batch_in_epoch, stop=True)
            if done_epoch:
                break
            t_data = time.perf_counter()
        return self._end_epoch(batch_in_epoch, stop=False)

    def _loader(self) -> DataLoader:
        """The batches of epoch ``epoch`` after the first ``skip`` (never loaded), in the order
        of ``DistributedSampler(seed).set_epoch(epoch)``."""
        bs = self.tcfg.batch_size
        self.sampler.set_epoch(self.epoch)
        self.dataset.set_epoch(self.epoch)
        order = list(self.sampler)[self.skip * bs:]
        return DataLoader(self.dataset, batch_size=bs, sampler=order, collate_fn=collate,
                          drop_last=self.drop_last, num_workers=self.cfg.data.num_workers,
                          generator=self.loader_gen, worker_init_fn=_ignore_stop_signals)

    def _end_epoch(self, batch_in_epoch: int, stop: bool) -> bool:
        if batch_in_epoch >= self.per_epoch:
            self.epoch, self.skip = self.epoch + 1, 0
        else:
            self.skip = batch_in_epoch
        return stop or (self.tcfg.max_steps <= 0 and self.epoch >= self.tcfg.epochs)

    def train_step(self, batch: dict):
        """One optimisation step: forward, criterion (Eq. 25-27, boxes counted over every
        process), backward, clipping, AdamW, schedule -> (losses, grad norm, lr, seconds)."""
        t0 = time.perf_counter()
        batch = to_device(batch, self.dist.device)
        if self.topk_warmup:   # SPMA's dense softmax for the first model.topk_warmup_steps
            set_topk_warmup(self.model, self.step, self.topk_warmup)
        outputs = self.net(batch)
        losses = self.criterion(outputs, batch["targets"],
                                num_targets=global_num_targets(batch["targets"], self.dist))
        self.optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        clip = self.tcfg.grad_clip
        grad_norm = (torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip)
                     if clip > 0 else torch.tensor(float("nan")))
        lr = self.set_lr()
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.model)
        self.scheduler.step()
        self.step += 1
        self.signals.step = self.step
        return losses, grad_norm, lr, time.perf_counter() - t0

    def set_lr(self) -> float:
        """The learning rate of the step about to be taken: the scheduler's (steps horizon, and
        the warm-up), or the schedule at the share of ``time_budget_s`` spent (time horizon)."""
        tcfg = self.tcfg
        if self.horizon == "time" and self.step >= tcfg.warmup_steps:
            f = schedule_factor(self.train_time / tcfg.time_budget_s, tcfg.scheduler,
                                tcfg.step_milestones)
            for group in self.optimizer.param_groups:
                group["lr"] = group["initial_lr"] * f
        return self.optimizer.param_groups[0]["lr"]

    # -- logging, checkpoints, evaluation ------------------------------------------------------
    def log_step(self, losses: dict, grad_norm, lr: float, step_s: float, data_s: float,
                 bar=None) -> None:
        """The step's losses (averaged over processes) to the log and the progress bar."""
        last = _loss_items(losses)
        if self.dist.enabled:
            last = {k: self.dist.mean(v) for k, v in last.items()}
        self.last, step = last, self.step
        if self.dist.main and (step % max(1, self.tcfg.log_every) == 0 or step == 1
                               or step == self.total):
            self.log.write(event="train", step=step, epoch=self.epoch, lr=lr,
                           grad_norm=float(grad_norm), step_s=round(step_s, 4),
                           data_s=round(data_s, 4), train_time_s=round(self.train_time, 3),
                           **last)
        if "total" in last:
            self.recent_totals.append(last["total"])
        if bar is not None:
            loss = f"{last.get('total', float('nan')):.3f}"
            if self.bar_seconds:   # seconds of training, clipped to the budget
                bar.update(max(0.0, min(step_s + data_s, bar.total - bar.n)))
                bar.set_postfix(collections.OrderedDict(step=step, loss=loss, ep=self.epoch))
            else:
                bar.update(1)
                bar.set_postfix(loss=loss, ep=self.epoch)

    def save_checkpoint(self, step: int, epoch: int, batch_in_epoch: int) -> None:
        """Every rank's RNGs gathered, rank 0 writes the checkpoint (atomically); a Ctrl-C
        waits until it is written."""
        dist = self.dist
        with self.signals.protected():
            sync_buffers(self.model, dist)
            rngs = rng_state()
            if dist.enabled:
                gathered = [None] * dist.world
                torch.distributed.all_gather_object(gathered, rngs)
                rngs = {"ranks": gathered}
            if dist.main:
                save_checkpoint(self.ckpt_path, model=self.model, optimizer=self.optimizer,
                                scheduler=self.scheduler, step=step, epoch=epoch,
                                batch_in_epoch=batch_in_epoch, train_time_s=self.train_time,
                                sampler={"seed": self.tcfg.seed, "epoch": epoch,
                                         "skip_batches": batch_in_epoch},
                                config=self.cfg.to_dict(), rng=rngs, ema=self.ema)
                self.log.write(event="checkpoint", step=step, epoch=epoch,
                               path=self.ckpt_path.name)
            dist.barrier()
            self.signals.saved_step = step

    def evaluate(self, final: bool = False) -> None:
        """Rank 0 evaluates (``evaluate_fn``) and logs the metrics, the torch RNG untouched; a
        Ctrl-C drops the evaluation (the run then stops).  On the console a periodic one
        prints a line (the ``final`` one is in the closing summary)."""
        if self.dist.main:
            saved = torch.get_rng_state()
            t0 = time.perf_counter()
            try:
                with self.signals.immediate():
                    metrics = self.evaluate_fn(self.eval_model, self.cfg,
                                               self.tcfg.eval_max_frames)
            except _StopNow:
                metrics = None
            torch.set_rng_state(saved)
            if metrics is not None:
                eval_s = time.perf_counter() - t0
                self.log.write(event="eval", step=self.step, train_time_s=round(self.train_time, 3),
                               eval_s=round(eval_s, 3), **metrics)
                self.last_eval = {"step": self.step, **metrics}
                if self.console and not final:
                    from tqdm.auto import tqdm
                    tqdm.write(f"eval at step {self.step} ({eval_s:.1f} s): "
                               + metrics_line(metrics))
            set_train_mode(self.model, self.tcfg.norm_eval)
        self.dist.barrier()
