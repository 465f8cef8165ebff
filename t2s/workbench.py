"""Library side of the notebooks and the demo: data set-up, one training run from notebook
parameters, loading a run for inference, predicting on one frame.

Notebook cells only call these functions (DESIGN.md: logic that a test should cover lives in
``t2s``). Relative paths are relative to the project root (:func:`t2s.notebook_params.resolve`).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .notebook_params import resolve


# --------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------
def synthetic_ready(root, frames: int) -> bool:
    """True when ``root`` holds a finished synthetic set of at least ``frames`` frames."""
    root = Path(root)
    marker = root / "synth.json"
    if not marker.exists():
        return False
    try:
        meta = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return False
    return int(meta.get("frames", 0)) >= frames


def ensure_synthetic(root, frames: int, seed: int = 0, image_scale: float = 0.25,
                     log=print) -> Path:
    """Write the synthetic benchmark into ``root`` unless a finished one is there already.

    Calls ``python -m t2s synth ROOT --frames N --seed S --image-scale F`` in-process and
    writes ``ROOT/synth.json`` (the parameters) last, so a half-written set is redone.
    """
    root = resolve(root)
    if synthetic_ready(root, frames):
        log(f"[data] synthetic set present: {root} (skip)")
        return root
    from .cli import main as cli_main
    log(f"[data] writing {frames} synthetic frames (seed {seed}, image scale {image_scale}) "
        f"-> {root}")
    t0 = time.monotonic()
    rc = cli_main(["synth", str(root), "--frames", str(frames), "--seed", str(seed),
                   "--image-scale", str(image_scale)])
    if rc:
        raise RuntimeError(f"t2s synth failed with exit status {rc} (root {root})")
    from .io import atomic_write_json
    atomic_write_json(root / "synth.json", {"frames": frames, "seed": seed,
                                            "image_scale": image_scale,
                                            "seconds": round(time.monotonic() - t0, 1)})
    log(f"[data] done in {time.monotonic() - t0:.0f} s")
    return root


def data_root(path, synthetic_frames: int = 0, seed: int = 0, image_scale: float = 0.25,
              log=print) -> Path:
    """A notebook's ``data_root`` parameter: an existing VoD-layout root (real Talk2Sensors
    or synthetic) is used as is; with ``synthetic_frames > 0`` a missing root is generated."""
    root = resolve(path)
    if (root / "lidar").is_dir() and not (root / "synth.json").exists():
        return root       # a real (or hand-made) VoD-layout root
    if synthetic_frames > 0:
        return ensure_synthetic(root, synthetic_frames, seed, image_scale, log)
    if not (root / "lidar").is_dir():
        raise FileNotFoundError(f"data root {root} has no lidar/ folder: point data_root at a "
                                f"VoD / Talk2Sensors root or set synthetic_frames > 0")
    return root


# --------------------------------------------------------------------------------------
# Runs, models, prediction
# --------------------------------------------------------------------------------------
def load_run(checkpoint, device: str = "cpu"):
    """(model in eval mode, Config) from a checkpoint file or a run folder."""
    from .config import config_from_dict
    from .engine.checkpoint import load_checkpoint, load_model_state
    from .models.tsformer import build_model
    state = load_checkpoint(resolve(checkpoint), map_location=device)
    cfg = config_from_dict(state["config"], source=state.get("path", str(checkpoint)))
    model = build_model(cfg.model)
    load_model_state(model, state)
    model.to(device).eval()
    return model, cfg


def with_prompt(frame, prompt: str | None):
    """The same frame with another prompt (ground truth kept; cue tags dropped when changed)."""
    if prompt is None or prompt == frame.prompt:
        return frame
    return dataclasses.replace(frame, prompt=prompt, cues=None, meaning=None)


def frame_batch(frame, cfg) -> dict:
    """A one-frame batch for the model of ``cfg`` (no flip; range filter as in evaluation)."""
    from .data.dataset import collate, make_sample
    sample = make_sample(frame, cfg.model.modalities, cfg.model.point_range,
                         image_scale=cfg.data.image_scale, flip=False,
                         range_filter=cfg.data.range_filter)
    return collate([sample])


def predict(model, cfg, batch, drop=()) -> tuple[dict, list]:
    """(raw outputs, detections) with the config's post-processing; ``drop`` removes
    modalities at inference."""
    import torch

    from .models.postprocess import postprocess
    with torch.no_grad():
        out = model(batch, drop=tuple(drop))
    kw = postprocess_kwargs(cfg)
    dets = postprocess(out, batch["prompts"], **kw)
    return out, dets


def postprocess_kwargs(cfg) -> dict:
    """Post-processing keywords from the config's ``eval`` section (only those it has)."""
    import inspect

    from .models.postprocess import PostProcessor
    accepted = set(inspect.signature(PostProcessor).parameters)
    ev = dataclasses.asdict(cfg.eval) if dataclasses.is_dataclass(cfg.eval) else {}
    kw = {k: v for k, v in ev.items() if k in accepted}
    if "point_range" in accepted:
        kw["point_range"] = tuple(cfg.model.point_range)
    if "class_rule" in accepted:
        kw["class_rule"] = cfg.model.class_rule
    return kw


def drop_for(sensors: str, model_modalities) -> tuple:
    """Modalities to drop so the model sees only ``sensors`` (a t2s.sensors string)."""
    from .sensors import parse_sensors
    want = set(parse_sensors(sensors)[0])
    keep = want & set(model_modalities)
    if not keep:
        raise ValueError(f"sensor set {sensors!r} shares no modality with the model's "
                         f"{'+'.join(model_modalities)}")
    return tuple(m for m in model_modalities if m not in want)


def gates_over_frames(model, cfg, frames, drop=()) -> tuple[np.ndarray, list]:
    """SPMA sample-level gates (N, M) and the cue tuples of ``frames`` (one forward each)."""
    gates, cues = [], []
    for f in frames:
        out, _ = predict(model, cfg, frame_batch(f, cfg), drop)
        g = out["extras"].get("gates")
        if g is None:
            return np.zeros((0, len(model.modalities))), []
        gates.append(g[0].cpu().numpy())
        cues.append(tuple(f.cues) if f.cues else None)
    return np.stack(gates) if gates else np.zeros((0, len(model.modalities))), cues


def seconds_per_frame(model, cfg, frames, drop=(), warmup: int = 1) -> float:
    """Mean wall time (s) of one forward + post-processing per frame (batch 1)."""
    batches = [frame_batch(f, cfg) for f in frames]
    for b in batches[:warmup]:
        predict(model, cfg, b, drop)
    t0 = time.perf_counter()
    for b in batches:
        predict(model, cfg, b, drop)
    return (time.perf_counter() - t0) / max(1, len(batches))
