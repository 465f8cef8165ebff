"""Library side of the notebooks and the demo: data set-up, one training run from notebook
parameters, loading a run for inference, predicting on one frame.

Notebook cells only call these functions (DESIGN.md: logic that a test should cover lives in
``t2s``). Relative paths are relative to the project root (:func:`t2s.notebook_params.resolve`).
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from .config import config_from_dict, load_config
from .data.dataset import collate, make_sample
from .data.synth.writer import SynthSpec, spec_params, version_problem, write_root
from .data.vod import with_prompt  # noqa: F401  (notebooks call wb.with_prompt)
from .engine.checkpoint import CheckpointError, load_checkpoint, load_model_state
from .engine.infer import evaluate_checkpoint
from .engine.train import train
from .models.postprocess import build_postprocessor
from .models.tsformer import build_model
from .notebook_params import resolve, slug
from .sensors import parse_sensors


# --------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------
def synthetic_meta(root) -> dict | None:
    """The parameters a synthetic root was written with (its ``synth.json``), or None."""
    p = Path(root) / "synth.json"
    try:
        return json.loads(p.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def ensure_synthetic(root, frames: int, seed: int = 0, image_scale: float = 0.25,
                     log=print, progress: bool = False) -> Path:
    """Write (or finish) the synthetic benchmark in ``root``; frames already written are
    skipped by the generator, so a complete root costs only a check.

    A root written earlier with at least ``frames`` frames is kept with its own parameters
    (a bigger set serves a smaller request).  A root of another generator version (an older
    t2s wrote it) is written anew: its generated folders and ``synth.json`` are removed first.
    """
    root = resolve(root)
    meta = synthetic_meta(root)
    if meta and version_problem(meta):   # written by an older t2s: write it anew, same size
        log(f"[data] {root / 'synth.json'}: {version_problem(meta).split(';')[0]}; writing it anew")
        for name in ("lidar", "radar", "radar_3frames", "radar_5frames", "synth.json"):
            p = root / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
        meta = meta if int(meta.get("frames", 0)) >= frames else None
    spec = SynthSpec(frames=frames, seed=seed, image_scale=image_scale)
    if meta and int(meta.get("frames", 0)) >= frames:
        spec = SynthSpec(frames=int(meta["frames"]), seed=int(meta.get("seed", seed)),
                         image_scale=float(meta.get("image_scale", image_scale)),
                         frames_per_scene=int(meta.get("frames_per_scene", spec.frames_per_scene)))
    elif meta:  # the generator would refuse: say which parameters differ and the way out
        want = spec_params(spec)
        diff = [k for k in want if meta.get(k) != want[k]]
        raise ValueError(
            f"{root / 'synth.json'}: this root was written by `t2s synth` with "
            f"{', '.join(f'{k} {meta.get(k)!r}' for k in diff)} (asked: "
            f"{', '.join(f'{k} {want[k]!r}' for k in diff)}); set synthetic_frames = 0 to read "
            f"the root as it is, or point data_root at an empty folder for a new set")
    log(f"[data] synthetic set: {spec.frames} frames (seed {spec.seed}, image scale "
        f"{spec.image_scale}) in {root}")
    t0 = time.monotonic()
    write_root(root, spec, progress=progress)
    log(f"[data] ready in {time.monotonic() - t0:.1f} s")
    return root


def data_root(path, synthetic_frames: int = 0, seed: int = 0, image_scale: float = 0.25,
              log=print) -> Path:
    """A notebook's ``data_root`` parameter: an existing VoD-layout root (real Talk2Sensors
    or synthetic) is used as is; with ``synthetic_frames > 0`` a missing root is generated."""
    root = resolve(path)
    if (root / "lidar").is_dir() and synthetic_meta(root) is None:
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
def load_run(checkpoint, device: str = "cpu", with_state: bool = False):
    """(model in eval mode, Config) from a checkpoint file or a run folder; with
    ``with_state`` also the checkpoint's own dict (its ``step``, ``train_time_s``, ...)."""
    state = load_checkpoint(resolve(checkpoint), map_location=device)
    cfg = config_from_dict(state["config"], source=state.get("path", str(checkpoint)))
    model = build_model(cfg.model)
    load_model_state(model, state)
    model.to(device).eval()
    return (model, cfg, state) if with_state else (model, cfg)


def frame_batch(frame, cfg) -> dict:
    """A one-frame batch for the model of ``cfg`` (no flip; range filter as in evaluation)."""
    sample = make_sample(frame, cfg.model.modalities, cfg.model.point_range,
                         image_scale=cfg.data.image_scale, flip=False,
                         range_filter=cfg.data.range_filter,
                         max_lidar_points=cfg.data.max_lidar_points)
    return collate([sample])


def predict(model, cfg, batch, drop=()) -> tuple[dict, list]:
    """(raw outputs, detections) with the run's post-processor (its config's ``eval``
    section, t2s.models.postprocess.build_postprocessor); ``drop`` removes modalities at
    inference."""
    import torch

    with torch.no_grad():
        out = model(batch, drop=tuple(drop))
    return out, build_postprocessor(cfg)(out, batch["prompts"])


class RunPredictor:
    """A run folder or checkpoint as the callable the explorer draws from (loaded on first
    use): ``predictor(frame, sensors) -> dict(outputs, detections, modalities, point_range,
    dropped)``; a sensor set the model cannot run on is a ValueError with the reason."""

    def __init__(self, checkpoint, device: str = "cpu"):
        self.checkpoint, self.device = checkpoint, device
        self._loaded = None

    @property
    def model(self):
        return self._load()[0]

    @property
    def cfg(self):
        return self._load()[1]

    @property
    def steps(self) -> int:
        """The optimisation steps the checkpoint was trained for."""
        self._load()
        return self._steps

    def describe(self) -> str:
        """What the model is, for a figure: ``"8 steps, dim 32, 2 layers"``."""
        m = self.cfg.model
        return f"{self.steps} steps, dim {m.dim}, {m.num_layers} layers"

    def _load(self):
        if self._loaded is None:
            model, cfg, state = load_run(self.checkpoint, self.device, with_state=True)
            self._loaded, self._steps = (model, cfg), int(state.get("step") or 0)
        return self._loaded

    def __call__(self, frame, sensors: str) -> dict:
        model, cfg = self._load()
        drop = drop_for(sensors, model.modalities)
        out, dets = predict(model, cfg, frame_batch(frame, cfg), drop)
        return {"outputs": out, "detections": dets[0], "modalities": tuple(model.modalities),
                "point_range": tuple(cfg.model.point_range), "dropped": drop}


def predictors(checkpoints: dict, device: str = "cpu") -> dict:
    """``{name: run folder or checkpoint}`` -> ``{name: RunPredictor}`` for the explorer."""
    return {name: RunPredictor(path, device) for name, path in checkpoints.items()}


def drop_for(sensors: str, model_modalities) -> tuple:
    """Modalities to drop so the model sees only ``sensors`` (a t2s.sensors string)."""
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


# --------------------------------------------------------------------------------------
# One training run from notebook parameters (notebooks/02_train, the sweeps, the demo)
# --------------------------------------------------------------------------------------
#: breakdown cue keys of t2s.eval.breakdown -> the cue-group names of the paper's figures
CUE_GROUPS = {"C": "camera only", "L": "LiDAR only", "R": "radar only", "C+L": "camera+LiDAR",
              "C+R": "camera+radar", "L+R": "LiDAR+radar", "C+L+R": "camera+LiDAR+radar"}
MODEL_KNOBS = ("sensors", "text_encoder", "sampler", "fusion", "gate", "topk", "text_ca")


def _yaml_scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def train_config(preset: str, data_root, overrides=(), threads: int = 0, **knobs):
    """Config from a preset (``tiny | lite | paper`` or a YAML file) + the notebook's knobs.

    ``knobs``: model fields (``sensors``, ``sampler``, ...) and ``epochs``, ``max_steps``,
    ``time_budget_s``, ``seed``; empty strings / None keep the preset's value. ``overrides``:
    extra dotted ``key=value`` items (applied last).
    """
    train_keys = {"epochs": "train.epochs", "max_steps": "train.max_steps",
                  "time_budget_s": "train.time_budget_s", "seed": "train.seed"}
    items = [f"data.root={resolve(data_root)}"]
    for k, v in knobs.items():
        if v is None or v == "":
            continue
        key = train_keys.get(k) or (f"model.{k}" if k in MODEL_KNOBS else None)
        if key is None:
            raise ValueError(f"unknown training knob {k!r}; use {MODEL_KNOBS} or "
                             f"{tuple(train_keys)}")
        items.append(f"{key}={_yaml_scalar(v)}")
    if threads:
        items.append(f"train.num_threads={threads}")
    items += ["train.eval_at_end=false", *overrides]
    return load_config(preset, items)


def train_run(cfg, run_dir, progress: bool = True) -> dict:
    """Train ``cfg`` into ``run_dir``; a run folder that already holds a checkpoint of the
    same config is resumed (finished runs return at once)."""
    run_dir = Path(run_dir)
    return train(cfg, run_dir, resume=(run_dir / "checkpoint").exists(), progress=progress)


def report_metrics(report: dict, parameters: int | None = None) -> dict:
    """The engine's evaluation report -> the metrics layout of :mod:`t2s.viz.plots`.

    AP numbers are the VoD protocol's 3D AP R11 (the paper's), in percent, as reported.
    """
    m = {}
    for reg in ("EAA", "DCA"):
        x = report[reg]
        m[reg] = {c: x[c]["3d_R11"] for c in ("Car", "Pedestrian", "Cyclist")}
        m[reg].update(mAP=x["mAP_3d_R11"], mAOS=x["mAOS_R11"], mAP_R40=x["mAP_3d_R40"])
    g = report.get("grounding") or {}
    m["grounding"] = {k: v for k, v in g.items() if not isinstance(v, dict)}
    cues = (report.get("breakdown") or {}).get("cues") or {}
    m["by_cue"] = {CUE_GROUPS.get(k, k): {"mAP": v.get("EAA_mAP_3d_R11"),
                                          "Acc@0.25": v.get("Acc@0.25"),
                                          "Acc@0.5": v.get("Acc@0.5"), "prompts": v.get("prompts")}
                   for k, v in cues.items()}
    m["dropout"] = {}
    for k, v in (report.get("dropout") or {}).items():
        if k == "none":
            continue
        name = "w/o " + " w/o ".join(k.lstrip("-").split("-"))
        m["dropout"][name] = {"EAA": {"mAP": v.get("EAA_mAP")}, "DCA": {"mAP": v.get("DCA_mAP")}}
    fps = (report.get("timing") or {}).get("frames_per_s")
    m["fps"] = fps
    m["latency_ms"] = 1000.0 / fps if fps else None
    m["frames"] = report.get("frames")
    if parameters is not None:
        m["parameters_M"] = parameters / 1e6
    return m


def evaluate_run(run_dir, split: str = "val", max_frames: int = 0, dropout: bool = False,
                 progress: bool = False) -> tuple[dict, dict]:
    """(engine report, metrics) of a run folder's checkpoint on ``split``; the report files
    go to ``run_dir/eval``. ``dropout``: also evaluate with each sensor removed."""
    run_dir = Path(run_dir)
    report = evaluate_checkpoint(run_dir, split=split, drop_each=dropout,
                                 out_dir=run_dir / "eval", max_frames=max_frames,
                                 progress=progress)
    n = sum(v.numel() for v in load_checkpoint(run_dir)["model"].values())
    return report, report_metrics(report, parameters=n)


def metrics_table(metrics: dict) -> str:
    """The evaluation table of one run as Markdown (Table 3's columns)."""
    lines = ["| region | Car | Pedestrian | Cyclist | mAP | mAOS |", "|---|---|---|---|---|---|"]
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for reg in ("EAA", "DCA"):
        x = metrics[reg]
        lines.append(f"| {reg} | {f(x['Car'])} | {f(x['Pedestrian'])} | {f(x['Cyclist'])} | "
                     f"{f(x['mAP'])} | {f(x['mAOS'])} |")
    g = {k: v for k, v in (metrics.get("grounding") or {}).items()
         if k.startswith("Acc") or k == "mean_iou"}
    if g:
        lines += ["", "Grounding (top-1 box per prompt, %): " + ", ".join(
            f"{k} {v:.2f}" for k, v in g.items() if isinstance(v, (int, float)))]
    return "\n".join(lines) + "\n"


def cached_tiny_model(root, sampler: str = "lrps", steps: int = 8, sensors: str = "C+L+R5",
                      cache="runs/cache", progress: bool = False) -> Path:
    """A small TSFormer trained for ``steps`` steps on ``root`` (tiny preset), kept in
    ``cache`` so notebooks that only *look at* a model share one (trained on first use)."""
    root = resolve(root)
    run = resolve(cache) / slug({"data": root.name, "sensors": sensors, "sampler": sampler,
                                 "steps": steps})
    cfg = train_config("tiny", root, threads=1, sensors=sensors, sampler=sampler,
                       max_steps=steps)
    try:
        train_run(cfg, run, progress=progress)
    except CheckpointError:       # cached with an older config (e.g. the preset changed)
        import shutil
        shutil.rmtree(run)
        train_run(cfg, run, progress=progress)
    return run
