"""Training loop: AdamW + clipping + schedule, JSONL log, periodic evaluation, atomic
checkpoints, exact resume, and torch.distributed (DDP) when launched by ``torchrun``.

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

Log (``RUN_DIR/log.jsonl``), one JSON object a line, ``"event"`` one of ``start``,
``train`` (step, epoch, lr, losses, step/data seconds, train_time_s), ``eval`` (metrics),
``checkpoint``, ``resume``, ``end``.
"""
from __future__ import annotations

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

from ..config import Config
from ..data.dataset import build_dataset, collate
from ..io import atomic_write_text
from .checkpoint import (check_resume_config, load_checkpoint, load_model_state,
                         rng_state, save_checkpoint, set_rng_state, unwrap)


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


def lr_factor(step: int, total: int, scheduler: str, warmup: int, milestones=()) -> float:
    """Multiplier of the base lr at optimisation step ``step`` (0-based) of ``total``."""
    if warmup and step < warmup:
        return 1e-3 + (1 - 1e-3) * step / warmup
    if scheduler == "constant":
        return 1.0
    if scheduler == "cosine":
        span = max(1, total - warmup)
        t = min(1.0, (step - warmup) / span)
        return 1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * t))
    if scheduler == "step":
        return 0.1 ** sum(step >= m * total for m in milestones)
    raise ValueError(f"unknown train.scheduler {scheduler!r} (cosine | step | constant)")


def build_scheduler(optimizer, tcfg, total_steps: int):
    def fn(step):  # a plain closure: LambdaLR keeps no state for it (weights_only safe)
        return lr_factor(step, total_steps, tcfg.scheduler, tcfg.warmup_steps,
                         tcfg.step_milestones)
    lr_factor(0, total_steps, tcfg.scheduler, 0, tcfg.step_milestones)  # validate the name
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)


# -- model / loss construction ------------------------------------------------------------------------
def build_model_and_criterion(cfg: Config):
    from ..models import build
    model, criterion, _ = build(cfg)
    return model, criterion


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


def compute_losses(criterion, outputs: dict, targets, num_targets=None,
                   heatmap_weight: float = 1.0) -> dict:
    """Criterion losses plus the heatmap query-init loss when the model reports one
    (``extras["heatmap_loss"]``) and the criterion has not already counted it."""
    losses = criterion(outputs, targets, num_targets=num_targets)
    extras = outputs.get("extras") or {}
    if "heatmap_loss" in extras and "heatmap" not in losses and heatmap_weight > 0:
        losses["heatmap"] = heatmap_weight * extras["heatmap_loss"]
        losses["total"] = losses["total"] + losses["heatmap"]
    return losses


def global_num_targets(targets, dist: "Dist") -> float:
    """Referred boxes per process, averaged over processes (so that DDP's gradient mean
    equals the gradient of one process normalising by the global batch's box count)."""
    n = float(sum(int(t["boxes"].reshape(-1, 7).shape[0]) for t in targets))
    return dist.mean(n) if dist.enabled else n


def to_device(batch: dict, device: torch.device) -> dict:
    if device.type == "cpu":
        return batch
    out = dict(batch)
    for k in ("images", "lidar2img"):
        if out.get(k) is not None:
            out[k] = out[k].to(device, non_blocking=True)
    for k in ("lidar", "radar"):
        if out.get(k) is not None:
            out[k] = [t.to(device, non_blocking=True) for t in out[k]]
    out["targets"] = [{kk: vv.to(device) for kk, vv in t.items()} for t in out["targets"]]
    return out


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


def train(cfg: Config, out_dir, resume: bool = False, progress: bool = True,
          evaluate_fn=None, keep_model: bool = False) -> dict:
    """Train ``cfg`` into ``out_dir``; returns a summary dict (rank 0's view; this process's
    model under ``"model"`` when ``keep_model``).

    ``evaluate_fn(model, cfg, max_frames) -> dict`` runs the periodic evaluations (default:
    :func:`t2s.engine.infer.evaluate_model` on ``data.val_split``).

    SIGINT / SIGTERM raise :class:`TrainingInterrupted` after saving the last finished step
    (see :class:`StopSignals`).
    """
    with StopSignals(Path(out_dir) / "checkpoint") as signals:
        return _train(cfg, out_dir, resume, progress, evaluate_fn, keep_model, signals)


def _train(cfg: Config, out_dir, resume, progress, evaluate_fn, keep_model,
           signals: StopSignals) -> dict:
    out_dir = Path(out_dir)
    tcfg = cfg.train
    dist = setup_distributed(tcfg.device)
    set_determinism(tcfg.deterministic, tcfg.num_threads)
    keep_freed_memory()
    seed_everything(tcfg.seed + dist.rank)
    signals.rank = dist.rank
    ckpt_path = out_dir / "checkpoint"
    if dist.main:
        out_dir.mkdir(parents=True, exist_ok=True)
    dist.barrier()
    log = JsonlLog(out_dir / "log.jsonl", dist.main)

    state = None
    if resume:
        state = load_checkpoint(ckpt_path)
        check_resume_config(state, cfg.to_dict())
    elif dist.main and ckpt_path.exists():
        raise FileExistsError(f"{ckpt_path}: run folder already holds a checkpoint; pass "
                              f"--resume to continue it or choose another --out")

    model, criterion = build_model_and_criterion(cfg)
    model.to(dist.device)
    criterion.to(dist.device) if hasattr(criterion, "to") else None
    optimizer = build_optimizer(model, tcfg)

    dataset = build_dataset(cfg, cfg.data.train_split, train=True, seed=tcfg.seed)
    sampler = DistributedSampler(dataset, num_replicas=dist.world, rank=dist.rank,
                                 shuffle=True, seed=tcfg.seed, drop_last=False)
    per_epoch = len(sampler) // tcfg.batch_size
    drop_last = per_epoch > 0
    per_epoch = max(1, per_epoch)
    total = tcfg.max_steps if tcfg.max_steps > 0 else tcfg.epochs * per_epoch
    scheduler = build_scheduler(optimizer, tcfg, total)

    step, epoch, skip, train_time = 0, 0, 0, 0.0
    if state is not None:
        load_model_state(model, state)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, epoch = int(state["step"]), int(state["epoch"])
        skip, train_time = int(state["batch_in_epoch"]), float(state["train_time_s"])
        signals.step = signals.saved_step = step
        ranks = state["rng"].get("ranks") if isinstance(state["rng"], dict) else None
        if ranks is not None and len(ranks) == dist.world:
            set_rng_state(ranks[dist.rank])
        else:
            set_rng_state(state["rng"]["ranks"][0] if ranks else state["rng"])
        log.truncate_after(step)
        log.write(event="resume", step=step, epoch=epoch, batch_in_epoch=skip)
    else:
        if dist.main:
            cfg.save(out_dir / "config.yaml")
        log.write(event="start", step=0, world=dist.world, device=str(dist.device),
                  total_steps=total, steps_per_epoch=per_epoch,
                  parameters=sum(p.numel() for p in model.parameters()),
                  trainable=sum(p.numel() for p in model.parameters() if p.requires_grad))

    net = model
    if dist.enabled:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dist.local_rank] if dist.device.type == "cuda" else None,
            find_unused_parameters=True)

    if evaluate_fn is None:
        from .infer import evaluate_model as evaluate_fn  # noqa: N813

    @signals.protected()  # a Ctrl-C waits until the checkpoint is written
    def checkpoint(step, epoch, batch_in_epoch):
        sync_buffers(model, dist)
        rngs = rng_state()
        if dist.enabled:
            gathered = [None] * dist.world
            torch.distributed.all_gather_object(gathered, rngs)
            rngs = {"ranks": gathered}
        if dist.main:
            save_checkpoint(ckpt_path, model=model, optimizer=optimizer, scheduler=scheduler,
                            step=step, epoch=epoch, batch_in_epoch=batch_in_epoch,
                            train_time_s=train_time,
                            sampler={"seed": tcfg.seed, "epoch": epoch,
                                     "skip_batches": batch_in_epoch},
                            config=cfg.to_dict(), rng=rngs)
            log.write(event="checkpoint", step=step, epoch=epoch, path=ckpt_path.name)
        dist.barrier()
        signals.saved_step = step

    def periodic_eval(step):
        if dist.main:
            saved = torch.get_rng_state()
            t0 = time.perf_counter()
            try:
                with signals.immediate():
                    metrics = evaluate_fn(model, cfg, tcfg.eval_max_frames)
            except _StopNow:  # Ctrl-C / SIGTERM: this evaluation is dropped, the run stops
                metrics = None
            torch.set_rng_state(saved)
            if metrics is not None:
                log.write(event="eval", step=step, train_time_s=round(train_time, 3),
                          eval_s=round(time.perf_counter() - t0, 3), **metrics)
            set_train_mode(model, tcfg.norm_eval)
        dist.barrier()

    bar = None
    if progress and dist.main:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, initial=step, desc="train", dynamic_ncols=True)
        signals.on_exit(bar.close)

    loader_gen = torch.Generator()
    loader_gen.manual_seed(tcfg.seed)
    set_train_mode(model, tcfg.norm_eval)
    budget = tcfg.time_budget_s
    stop = step >= total or (budget > 0 and train_time >= budget)
    last = {}
    next_eval_s = (math.floor(train_time / tcfg.eval_every_s) + 1) * tcfg.eval_every_s \
        if tcfg.eval_every_s else math.inf
    signals.mode = "step"  # from here a signal stops after the step in progress
    while not stop:
        sampler.set_epoch(epoch)
        dataset.set_epoch(epoch)
        order = list(sampler)[skip * tcfg.batch_size:]
        loader = DataLoader(dataset, batch_size=tcfg.batch_size, sampler=order,
                            collate_fn=collate, drop_last=drop_last,
                            num_workers=cfg.data.num_workers, generator=loader_gen,
                            worker_init_fn=_ignore_stop_signals)
        batch_in_epoch = skip
        t_data = time.perf_counter()
        for batch in loader:
            t0 = time.perf_counter()
            data_s = t0 - t_data
            batch = to_device(batch, dist.device)
            outputs = net(batch)
            losses = compute_losses(criterion, outputs, batch["targets"],
                                    global_num_targets(batch["targets"], dist),
                                    tcfg.heatmap_weight)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            grad_norm = (torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
                         if tcfg.grad_clip > 0 else torch.tensor(float("nan")))
            optimizer.step()
            lr = optimizer.param_groups[0]["lr"]
            scheduler.step()
            step += 1
            signals.step = step
            batch_in_epoch += 1
            step_s = time.perf_counter() - t0
            train_time += step_s + data_s
            done_epoch = batch_in_epoch >= per_epoch
            last = _loss_items(losses)
            if dist.enabled:
                last = {k: dist.mean(v) for k, v in last.items()}
            if dist.main and (step % max(1, tcfg.log_every) == 0 or step == 1 or step == total):
                log.write(event="train", step=step, epoch=epoch, lr=lr,
                          grad_norm=float(grad_norm), step_s=round(step_s, 4),
                          data_s=round(data_s, 4), train_time_s=round(train_time, 3), **last)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{last.get('total', float('nan')):.3f}", ep=epoch)
            out_of_time = budget > 0 and train_time >= budget
            stop = step >= total or out_of_time
            if stop:
                break
            if tcfg.ckpt_every and step % tcfg.ckpt_every == 0:
                checkpoint(step, epoch + done_epoch, 0 if done_epoch else batch_in_epoch)
            if (tcfg.eval_every and step % tcfg.eval_every == 0) or \
                    (tcfg.eval_every_s and train_time >= next_eval_s):
                periodic_eval(step)
                while tcfg.eval_every_s and next_eval_s <= train_time:
                    next_eval_s += tcfg.eval_every_s
            if signals.requested(dist):  # Ctrl-C / SIGTERM: save this step below, then raise
                stop = True
                break
            if done_epoch:
                break
            t_data = time.perf_counter()
        done_epoch = batch_in_epoch >= per_epoch
        if done_epoch:
            epoch, skip = epoch + 1, 0
        else:
            skip = batch_in_epoch
        if tcfg.max_steps <= 0 and epoch >= tcfg.epochs:
            stop = True
    if bar is not None:
        bar.close()

    checkpoint(step, epoch, skip)
    if tcfg.eval_at_end and not signals.requested(dist):
        periodic_eval(step)
    if signals.requested(dist):
        raise signals.interrupted()
    summary = {"step": step, "epoch": epoch, "train_time_s": round(train_time, 3),
               "losses": last, "world": dist.world, "rank": dist.rank}
    log.write(event="end", **summary)
    if dist.enabled:
        torch.distributed.barrier()
    if keep_model:
        summary["model"] = model
    return summary
