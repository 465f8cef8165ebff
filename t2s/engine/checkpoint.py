"""Checkpoints: atomic save, ``weights_only=True`` load, clear errors for bad files.

A checkpoint is one ``torch.save`` file holding only tensors and primitive containers (so it
loads with ``torch.load(weights_only=True)``, which never runs pickled code)::

    {"format": "t2s-checkpoint", "version": 1,
     "model": state_dict, "optimizer": state_dict | None, "scheduler": state_dict | None,
     "step": int, "epoch": int, "batch_in_epoch": int, "train_time_s": float,
     "sampler": {"seed": int, "epoch": int, "skip_batches": int},
     "rng": {"torch": ByteTensor, "cuda": [ByteTensor] , "numpy": {...}, "python": [...]},
     "config": Config.to_dict(), "extra": {...}}

With weight averaging on (``train.ema_decay``, t2s.engine.ema) ``model`` holds the averaged
weights (what evaluation loads), ``train_model`` the optimiser's own weights and ``ema``
``{"decay": float, "updates": int}``; a resume restores both.

Writes go to a temporary file in the same folder, are flushed and fsynced, then renamed over
the target (``os.replace`` is atomic on POSIX), so a crash mid-write leaves the previous
checkpoint intact.
"""
from __future__ import annotations

import random
import re
from pathlib import Path

import numpy as np
import torch

from ..config import config_from_dict
from ..io import atomic_write, flatten_dict, state_dict_mismatch

FORMAT = "t2s-checkpoint"
VERSION = 1
# keys that may differ between a checkpoint's config and the config resuming it: the budget
# and the bookkeeping of the run, where its data lies and how it is loaded, what evaluation
# runs.  Anything else (model.*, the data's meaning, the optimiser, the seed ...) would make
# the resumed run another run, and is refused (check_resume_config); an allowed change is
# recorded in the run folder (t2s.engine.train: config.yaml, config_changes.jsonl).
RESUME_MAY_DIFFER = {
    "train.max_steps", "train.time_budget_s", "train.log_every", "train.eval_every",
    "train.eval_every_s",
    "train.ckpt_every", "train.eval_max_frames", "train.eval_at_end", "train.num_threads",
    "train.device",
    "data.root", "data.num_workers", "data.cache_dir", "eval.batch_size", "eval.drops",
    "eval.split",
}


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


# -- RNG states as weights_only-safe values ---------------------------------------------------
def rng_state() -> dict:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    py = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": [py[0], list(py[1]), py[2]],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached_gaussian"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# -- save / load ----------------------------------------------------------------------------------


def save_checkpoint(path, *, model, optimizer=None, scheduler=None, step=0, epoch=0,
                    batch_in_epoch=0, train_time_s=0.0, sampler=None, config=None,
                    extra=None, rng=None, ema=None) -> Path:
    """Write a checkpoint atomically (temp file + fsync + rename). Returns the path.

    ``ema`` (a :class:`t2s.engine.ema.ModelEMA`): its weights become ``model``, ``model``'s
    own go to ``train_model``."""
    path = Path(path)
    weights = _cpu_state(model)
    state = {
        "format": FORMAT, "version": VERSION,
        "model": weights if ema is None else _cpu_state(ema.model),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step), "epoch": int(epoch), "batch_in_epoch": int(batch_in_epoch),
        "train_time_s": float(train_time_s),
        "sampler": dict(sampler or {}),
        "rng": rng if rng is not None else rng_state(),
        "config": config if config is not None else {},
        "extra": dict(extra or {}),
    }
    if ema is not None:
        state["train_model"], state["ema"] = weights, ema.state()
    return atomic_write(path, lambda f: torch.save(state, f))


def _cpu_state(model) -> dict:
    return {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()}


def resolve_checkpoint(path) -> Path:
    """A checkpoint file, or a run folder holding ``checkpoint``."""
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint"
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint file not found")
    return p


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a checkpoint with ``weights_only=True``; clear errors for bad or foreign files."""
    p = resolve_checkpoint(path)
    size = p.stat().st_size
    if size == 0:
        raise CheckpointError(f"{p}: checkpoint is empty (0 bytes; the write was interrupted?)")
    try:
        state = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, foreign pickle, unsupported globals ...
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip()
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()] or [type(e).__name__]
        msg = next((ln for ln in lines if "Unsupported global" in ln), lines[0])
        low = text.lower()
        if "zip" in low or "eof" in low or "central directory" in low:
            why = "is corrupt or truncated"
        elif "weights only" in low or "weights_only" in low or "unsupported global" in low:
            why = "holds objects other than tensors and plain containers (refused by " \
                  "torch.load(weights_only=True))"
        else:
            why = "is unreadable"
        raise CheckpointError(f"{p}: checkpoint {why} ({size} bytes): {msg}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a t2s checkpoint (no 'format': '{FORMAT}' entry)")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{p}: checkpoint version {state.get('version')} is not "
                              f"supported (this code reads version {VERSION})")
    for key in ("model", "step", "config"):
        if key not in state:
            raise CheckpointError(f"{p}: checkpoint lacks the '{key}' entry")
    state["path"] = str(p)
    return state


def unwrap(model):
    """The module inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if hasattr(model, "module") and isinstance(
        model, torch.nn.parallel.DistributedDataParallel) else model


def load_model_state(model, state: dict, key: str = "model") -> None:
    """Strict load of ``state[key]`` (``model``: the weights to evaluate; ``train_model``: the
    optimiser's, present with weight averaging) with an error listing missing / unexpected /
    mis-shaped keys."""
    target = unwrap(model)
    if key not in state:
        raise CheckpointError(f"{state.get('path', '<checkpoint>')}: checkpoint lacks the "
                              f"'{key}' entry")
    theirs = state[key]
    parts = state_dict_mismatch(target.state_dict(), theirs, label="checkpoint")
    if parts:
        raise CheckpointError(f"{state.get('path', '<checkpoint>')}: checkpoint does not match "
                              f"the model built from this config ({'; '.join(parts)})")
    target.load_state_dict(theirs, strict=True)


def config_differences(saved: dict, current: dict, ignore=RESUME_MAY_DIFFER) -> list:
    """Dotted keys whose values differ between two config dicts (lists/tuples compared equal)."""
    a, b = flatten_dict(saved), flatten_dict(current)

    def norm(v):
        return [norm(x) for x in v] if isinstance(v, (list, tuple)) else v

    diffs = []
    for k in sorted(set(a) | set(b)):
        if k in ignore:
            continue
        if norm(a.get(k, "<absent>")) != norm(b.get(k, "<absent>")):
            diffs.append(f"{k}: checkpoint {a.get(k, '<absent>')!r} vs now {b.get(k, '<absent>')!r}")
    return diffs


def _saved_config(state: dict) -> dict:
    """The checkpoint's config with the keys added to the config since it was written at their
    defaults, which are what that run used (e.g. the ``train.loss`` section, once a mapping
    that held only the set keys)."""
    saved = state["config"]
    try:
        return config_from_dict(saved, source=f"{state.get('path', '<checkpoint>')} (config)"
                                ).to_dict()
    except ValueError:   # a config this code no longer reads: compare it as written
        return saved


def check_resume_config(state: dict, current: dict) -> list:
    """Refuse to resume with a config that differs from the checkpoint's in a key outside
    :data:`RESUME_MAY_DIFFER` (the model, the data's meaning, the optimisation: the resumed
    run would be another run); return the allowed changes, ``[(key, old, new), ...]`` sorted
    by key (:func:`resume_changes`)."""
    saved = _saved_config(state)
    diffs = config_differences(saved, current)
    if diffs:
        run_config = Path(state["path"]).parent / "config.yaml" if state.get("path") else \
            "RUN_DIR/config.yaml"
        raise CheckpointError(
            f"{state.get('path', '<checkpoint>')}: checkpoint was written with another config; "
            f"resuming would not continue the same run. Differences: " + "; ".join(diffs[:8])
            + (f" (+{len(diffs) - 8} more)" if len(diffs) > 8 else "")
            + f". Resume with the run's own config (--config {run_config}; on resume only the "
              "budget, bookkeeping, data location and evaluation options may change: "
            + ", ".join(sorted(RESUME_MAY_DIFFER)) + "), or train a new run into another --out")
    return resume_changes(state, current)


def resume_changes(state: dict, current: dict) -> list:
    """The keys of :data:`RESUME_MAY_DIFFER` whose values differ between the checkpoint's
    config and ``current``: ``[(key, old, new), ...]`` sorted by key (values as in the
    configs' dicts; lists for tuples)."""
    a, b = flatten_dict(_saved_config(state)), flatten_dict(current)

    def norm(v):
        return [norm(x) for x in v] if isinstance(v, (list, tuple)) else v

    return [(k, norm(a.get(k)), norm(b.get(k))) for k in sorted(RESUME_MAY_DIFFER)
            if k in b and norm(a.get(k)) != norm(b.get(k))]
