"""Evaluation of a model or a checkpoint on a split: predictions, KITTI files, the report.

Pipeline per frame: the evaluation dataset's sample (no flip; range filtering of the *inputs*
as in training) -> ``model(batch, drop)`` -> the run's post-processor
(:func:`t2s.models.postprocess.build_postprocessor` of the config: score >= 0.1, NMS 0.2,
<= 300 boxes, range) -> LiDAR boxes with scores and class names -> KITTI lines with projected
2D boxes (:func:`t2s.eval.kitti_io.write_predictions`, one file per frame, empty when no box).

Scored against the frame's referred labels as released (``label_2``, not range-filtered: a
referred object outside the model's range counts as missed, as in the official evaluation):

* the VoD protocol (:func:`t2s.eval.vod_protocol.evaluate_vod`): EAA and DCA, per-class 3D /
  BEV / 2D AP with R11 and R40, AOS, mAP and mAOS, and per class the valid ground truth
  (``num_gt``) and what a perfect detector reaches (``max_3d_R11`` / ``max_3d_R40``); a
  class with fewer than 41 valid boxes is capped below 100, said in ``warnings``
  (:func:`t2s.eval.notes.capped_notes`) and at the top of ``report.md``;
* grounding accuracy (:mod:`t2s.eval.grounding`): Acc@0.25 / Acc@0.5 / mean IoU of the
  top-1 box per prompt. The top-1 box is the highest-scoring query of the last decoder layer,
  taken *before* the score threshold, so every prompt has exactly one answer;
* breakdowns (:mod:`t2s.eval.breakdown`) by required cue set and by class;
* modality dropout: the same model evaluated with one sensor removed (``drop``), for each
  single sensor of the model when asked (``drop_each``);
* the fusion's gates (``gates_by_cue``, for a fusion with modality weights such as SPMA):
  the mean weight of each modality per required cue set, over the frames of that set, and
  over every frame (``all``); None for fusions without weights.

The report is written as ``report.json`` and ``report.md`` (atomically) in the output folder,
with ``pred/`` (KITTI predictions of the full-sensor run) and ``pred_drop-<m>/`` beside them.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..config import Config, config_from_dict
from ..data.dataset import build_dataset, collate
from ..data.kitti import Labels
from ..eval import breakdown as Bd
from ..eval import grounding as G
from ..eval.kitti_io import predictions_to_labels, write_predictions
from ..eval.notes import capped_notes, prediction_notes
from ..eval.vod_protocol import MIN_HEIGHT, evaluate_vod
from ..io import atomic_write_json, atomic_write_text
from ..models.postprocess import build_postprocessor
from ..models.tsformer import build_model
from .checkpoint import load_checkpoint, load_model_state
from .device import to_device

REPORT_KEYS = ("checkpoint", "step", "split", "frames", "sensors", "drop", "EAA", "DCA",
               "grounding", "breakdown", "dropout", "dropout_by_sensor", "gates_by_cue", "notes",
               "warnings", "timing")


@torch.no_grad()
def predict(model, dataset, cfg: Config, drop=(), max_frames: int = 0, device="cpu",
            progress: bool = False) -> list:
    """Run the model over the dataset's frames -> one record a frame (with ``progress`` a
    tqdm bar ``eval <split>``, ``eval <split> -<dropped>`` when sensors are dropped)::

        {"frame_id", "frame" (t2s.data.vod.Frame), "boxes" (K, 7) LiDAR, "scores" (K,),
         "labels" (K,) class names, "top1_box" (7,), "top1_score", "top1_label",
         "gates" (M,) the fusion's modality weights over ``model.modalities`` or None}
    """
    model.eval()
    postprocessor = build_postprocessor(cfg)
    n = min(max_frames, len(dataset.ids)) if max_frames else len(dataset.ids)
    bs = max(1, cfg.eval.batch_size)
    chunks = range(0, n, bs)
    if progress:
        from tqdm.auto import tqdm
        chunks = tqdm(chunks, desc=f"eval {dataset.split}"
                      + (f" {_drop_name(drop)}" if drop else ""), unit="batch",
                      dynamic_ncols=True)
    out = []
    for start in chunks:
        frames, samples = zip(*(dataset.item(i) for i in range(start, min(start + bs, n))))
        batch = to_device(collate(list(samples)), device)
        outputs = model(batch, drop=tuple(drop))
        kept = postprocessor(outputs, batch["prompts"])
        top1 = postprocessor.top1(outputs, batch["prompts"])
        gates = (outputs.get("extras") or {}).get("gates")
        gates = [None] * len(frames) if gates is None else gates.detach().float().cpu().numpy()
        for frame, res, top, g in zip(frames, kept, top1, gates):
            out.append({"frame_id": frame.frame_id, "frame": frame,
                        "boxes": res["boxes"].numpy().astype(np.float64).reshape(-1, 7),
                        "scores": res["scores"].numpy().astype(np.float64).reshape(-1),
                        "labels": np.asarray(res["labels"], dtype=str).reshape(-1),
                        "top1_box": top["box"], "top1_score": top["score"],
                        "top1_label": top["label"], "gates": g})
    return out


def _labels_of(rec) -> Labels:
    f = rec["frame"]
    return predictions_to_labels(rec["boxes"], rec["scores"], rec["labels"], f.calib_lidar,
                                 f.image_size)


def write_kitti(records, folder) -> Path:
    """One KITTI prediction file per frame (empty when no box) with projected 2D boxes."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for rec in records:
        f = rec["frame"]
        write_predictions(folder, f.frame_id, rec["boxes"], rec["scores"], rec["labels"],
                          f.calib_lidar, f.image_size)
    return folder


def score_records(records) -> dict:
    """VoD protocol + grounding accuracy + breakdowns of one prediction set.

    The 40 px height rule is applied in the root's own pixels: ``40 * pixel_scale`` for a
    root written at a reduced image scale (labels and predictions are in those pixels).
    """
    gt = [rec["frame"].labels for rec in records]
    dt = [_labels_of(rec) for rec in records]
    scales = {float(getattr(rec["frame"], "pixel_scale", 1.0)) for rec in records} or {1.0}
    if len(scales) > 1:
        raise ValueError(f"frames of different image scales in one evaluation: {sorted(scales)}")
    min_height = MIN_HEIGHT * scales.pop()
    vod = evaluate_vod(gt, dt, min_height=min_height)
    grounding, breakdown = _grounding(records, gt, dt, min_height)
    return {"EAA": vod["EAA"], "DCA": vod["DCA"], "grounding": grounding,
            "breakdown": breakdown}


def _grounding(records, gt, dt, min_height):
    top1 = [rec["top1_box"][None] for rec in records]
    targets = [np.asarray(rec["frame"].boxes, dtype=np.float64).reshape(-1, 7) for rec in records]
    acc = G.grounding_accuracy(top1, targets, scene_classes=[_scene_classes(r["frame"]) for r in records],
                               target_classes=[list(r["frame"].classes) for r in records])
    cues = [tuple(r["frame"].cues) if r["frame"].cues is not None else None for r in records]
    bd = Bd.breakdown(gt, dt, top1, targets, cues=cues,
                      classes=[list(r["frame"].classes) for r in records],
                      min_height=min_height)
    return acc, bd


def _scene_classes(frame):
    if frame.all_labels is not None:
        return list(frame.all_labels.name)
    return None


def gates_by_cue(records, modalities) -> dict | None:
    """``{cue set: {modality: mean gate}}`` of the records of :func:`predict` (cue sets as
    :func:`t2s.eval.breakdown.cue_key` names them, ``none`` for a prompt needing no sensor,
    and ``all`` over every frame; frames without cue metadata count in ``all`` only); None
    when the model's fusion has no gates."""
    rows = [(r["frame"], np.asarray(r["gates"], dtype=np.float64)) for r in records
            if r.get("gates") is not None]
    if not rows:
        return None
    groups: dict = {}
    for frame, g in rows:
        cues = getattr(frame, "cues", None)
        if cues is not None:
            groups.setdefault(Bd.cue_key(cues) or "none", []).append(g)
        groups.setdefault("all", []).append(g)
    order = [*Bd.CUE_SETS, "none", "all"]
    return {key: {m: float(np.mean([g[j] for g in groups[key]])) for j, m in
                  enumerate(modalities)} for key in sorted(groups, key=order.index)}


def summary_metrics(scores: dict) -> dict:
    """Flat numbers for logs and learning curves."""
    out = {"EAA_mAP": scores["EAA"]["mAP_3d_R11"], "EAA_mAP_R40": scores["EAA"]["mAP_3d_R40"],
           "DCA_mAP": scores["DCA"]["mAP_3d_R11"], "EAA_mAOS": scores["EAA"]["mAOS_R11"]}
    for c in ("Car", "Pedestrian", "Cyclist"):
        out[f"EAA_{c}"] = scores["EAA"][c]["3d_R11"]
    g = scores.get("grounding") or {}
    for k in ("Acc@0.25", "Acc@0.5", "mean_iou"):
        if k in g:
            out[k] = g[k]
    return out


def evaluate_model(model, cfg: Config, max_frames: int = 0, split: str | None = None) -> dict:
    """Periodic evaluation used by the training loop: summary numbers on the val split."""
    ds = build_dataset(cfg, split or cfg.data.val_split, train=False)
    dev = next(model.parameters()).device
    recs = predict(model, ds, cfg, max_frames=max_frames, device=str(dev) if dev.type != "cpu" else "cpu")
    return summary_metrics(score_records(recs))


def load_for_eval(checkpoint, overrides=(), device="cpu"):
    """Model (weights loaded, eval mode) and Config from a checkpoint file or run folder."""
    state = load_checkpoint(checkpoint)
    cfg = config_from_dict(state["config"], source=f"{state['path']} (config)")
    cfg.override(overrides)
    cfg.validate()
    model = build_model(cfg.model)
    load_model_state(model, state)
    model.to(device).eval()
    return model, cfg, state


def evaluate_checkpoint(checkpoint, split: str | None = None, drop=(), drop_each: bool = False,
                        out_dir=None, overrides=(), max_frames: int = 0, device: str = "cpu",
                        progress: bool = True) -> dict:
    """The full report of one checkpoint; writes KITTI files, report.json and report.md."""
    model, cfg, state = load_for_eval(checkpoint, overrides, device)
    split = split or cfg.eval.split
    ds = build_dataset(cfg, split, train=False)
    ckpt_path = Path(state["path"])
    tag = split + "".join(f"_drop-{m}" for m in drop)
    out_dir = Path(out_dir) if out_dir else ckpt_path.parent / "eval" / tag
    out_dir.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    recs = predict(model, ds, cfg, drop=drop, max_frames=max_frames, device=device,
                   progress=progress)
    seconds = time.perf_counter() - t0
    write_kitti(recs, out_dir / "pred")
    main = score_records(recs)
    notes = prediction_notes(recs, cfg.eval.score_threshold)
    dropout = {_drop_name(drop): summary_metrics(main)}
    # per dropped sensor, the breakdown pooled by needed sensor: does dropping the camera
    # hurt the prompts that need it more than the others?
    dropout_by_sensor = {_drop_name(drop): main["breakdown"].get("sensor", {})}
    present = [m for m in model.modalities if m not in drop]
    runs = list(cfg.eval.drops)
    if drop_each and len(present) > 1:
        runs += [m for m in present if m not in runs]
    for m in runs:
        if m in drop or m not in present or len(present) < 2:
            continue
        d = tuple(drop) + (m,)
        r = predict(model, ds, cfg, drop=d, max_frames=max_frames, device=device,
                    progress=progress)
        write_kitti(r, out_dir / f"pred_drop-{m}")
        notes += prediction_notes(r, cfg.eval.score_threshold, what=f"with the {m} dropped")
        scores = score_records(r)
        dropout[_drop_name(d)] = summary_metrics(scores)
        dropout_by_sensor[_drop_name(d)] = scores["breakdown"].get("sensor", {})
    report = {
        "checkpoint": str(ckpt_path), "step": int(state["step"]), "split": split,
        "frames": len(recs), "sensors": cfg.model.sensors, "drop": list(drop),
        "EAA": main["EAA"], "DCA": main["DCA"], "grounding": main["grounding"],
        "breakdown": main["breakdown"], "dropout": dropout,
        "dropout_by_sensor": dropout_by_sensor,
        "gates_by_cue": gates_by_cue(recs, model.modalities), "notes": notes,
        "warnings": capped_notes(main),
        "timing": {"seconds": round(seconds, 3),
                   "frames_per_s": round(len(recs) / max(seconds, 1e-9), 3)},
    }
    atomic_write_json(out_dir / "report.json", _jsonable(report))
    atomic_write_text(out_dir / "report.md", report_markdown(report))
    report["out_dir"] = str(out_dir)
    return report


def _drop_name(drop) -> str:
    return "none" if not drop else "-" + "-".join(drop)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _f(v) -> str:
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v)
    return str(v) if isinstance(v, int) else (f"{v:.2f}" if isinstance(v, float) else str(v))


def report_markdown(r: dict) -> str:
    lines = [f"# Evaluation of `{Path(r['checkpoint']).name}` (step {r['step']})", "",
             f"Split `{r['split']}`, {r['frames']} frames, sensors {r['sensors']}"
             + (f", dropped: {', '.join(r['drop'])}" if r["drop"] else "") + ".", "",
             *[f"**Note:** {n}.\n" for n in r.get("notes") or ()],
             *[f"**Warning:** {w}.\n" for w in r.get("warnings") or ()],
             "## VoD protocol (3D AP, %, R11 / R40)", "",
             "| region | Car | Pedestrian | Cyclist | mAP R11 | mAP R40 | mAOS R11 | mAOS R40 |",
             "|---|---|---|---|---|---|---|---|"]
    for reg in ("EAA", "DCA"):
        x = r[reg]
        lines.append(f"| {reg} | " + " | ".join(
            f"{_f(x[c]['3d_R11'])} / {_f(x[c]['3d_R40'])}" for c in ("Car", "Pedestrian", "Cyclist"))
            + f" | {_f(x['mAP_3d_R11'])} | {_f(x['mAP_3d_R40'])} | {_f(x['mAOS_R11'])} | "
              f"{_f(x['mAOS_R40'])} |")
    lines += ["", "BEV AP R11: " + ", ".join(
        f"{reg} {c} {_f(r[reg][c]['bev_R11'])}" for reg in ("EAA", "DCA")
        for c in ("Car", "Pedestrian", "Cyclist")), ""]
    g = r.get("grounding") or {}
    lines += [f"## Grounding (top-1 box per prompt, oriented 3D IoU, %; mode {g.get('mode', '-')})",
              "", "| split | Acc@0.25 | Acc@0.5 | mean IoU | prompts |", "|---|---|---|---|---|"]
    for split in ("Overall", "Unique", "Multiple"):
        t = g.get(split) or {}
        lines.append(f"| {split} | {_f(t.get('Acc@0.25'))} | {_f(t.get('Acc@0.5'))} | "
                     f"{_f(t.get('mean_iou'))} | {t.get('n', '-')} |")
    lines.append("")
    bd = r.get("breakdown") or {}
    for name, table in bd.items():
        if not isinstance(table, dict) or not table:
            continue
        cols = sorted({k for v in table.values() if isinstance(v, dict) for k in v
                       if not isinstance(v[k], dict)})
        lines += [f"## Breakdown by {name}", "", "| " + name + " | " + " | ".join(cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for key, v in table.items():
            if isinstance(v, dict):
                lines.append(f"| {key} | " + " | ".join(_f(v.get(c)) for c in cols) + " |")
        lines.append("")
    lines += ["## Modality dropout (EAA / DCA mAP, Acc@0.25, Acc@0.5)", "",
              "| dropped | EAA mAP | DCA mAP | Acc@0.25 | Acc@0.5 |", "|---|---|---|---|---|"]
    for k, v in r["dropout"].items():
        lines.append(f"| {k} | {_f(v.get('EAA_mAP'))} | {_f(v.get('DCA_mAP'))} | "
                     f"{_f(v.get('Acc@0.25'))} | {_f(v.get('Acc@0.5'))} |")
    by = r.get("dropout_by_sensor") or {}
    groups = sorted({g for v in by.values() for g in v}, key=lambda g: (g[-1], g[0] != "n"))
    if groups and len(by) > 1:
        lines += ["", "## Modality dropout by needed sensor (EAA mAP / Acc@0.25)", "",
                  "| dropped | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
        for k, v in by.items():
            lines.append(f"| {k} | " + " | ".join(
                f"{_f(v[g].get('EAA_mAP_3d_R11'))} / {_f(v[g].get('Acc@0.25'))}" if g in v else "-"
                for g in groups) + " |")
    lines += _gates_markdown(r.get("gates_by_cue"))
    lines += ["", f"Inference: {r['timing']['seconds']} s, {r['timing']['frames_per_s']} frames/s.", ""]
    return "\n".join(lines)


def _gates_markdown(table) -> list:
    if not table:
        return []
    mods = list(next(iter(table.values())))
    lines = ["", "## Fusion gates by required cue set (mean weight per modality)", "",
             "| cues | " + " | ".join(mods) + " |", "|---|" + "---|" * len(mods)]
    for key, v in table.items():
        lines.append(f"| {key} | " + " | ".join(f"{v[m]:.3f}" for m in mods) + " |")
    return lines
