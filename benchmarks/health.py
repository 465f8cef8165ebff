"""A learning-health check for every system of the main table (issue 28): can it overfit 8
training frames, and does it learn the parts it should?

For each system (``--systems``; a name with ``/before`` is the same system with the options
the TSFormer fixes replaced, ``BEFORE``: the GIoU drives the yaw, the box head starts at
zero, no per-modality normalisation before the fusion):

1. a fresh small synthetic root (``python -m t2s synth ROOT --frames 16 --seed S
   --image-scale 0.25 --frames-per-scene 2``: several scenes, so the 8 frames hold cars,
   pedestrians and cyclists) or ``--root``; its first 8 ``train`` frames become the split
   ``health8`` (``lidar/ImageSets/health8.txt``, written into the root);
2. train in this process (the system's preset and overrides of benchmarks/claims.py, the
   cosine schedule over ``--steps`` steps, ``data.flip_prob=0``, one thread) on those 8
   frames (``data.train_split=health8``), then evaluate on the *same* 8 frames;
3. report, from that evaluation (the VoD protocol, EAA region):

   * ``EAA``: per class the 3D AP (R11) against its ``cap`` (what a perfect detector reaches
     on that many valid boxes), the 2D AP and AOS; ``fit`` = sum AP / sum cap and
     ``orientation`` = sum AOS / sum 2D AP over the classes with valid boxes (and per class);
   * ``matched``: predictions matched to the ground truth of their frame, same class, by
     centre distance (greedy, nearest first, at most ``MATCH_DIST`` m in BEV): the median yaw
     error (modulo 2 pi, in [0, 180] degrees), the share 180 degrees off (error > 150) and 90
     degrees off (60-120), the median footprint errors |l - l_gt| and |w - w_gt|, per class
     and over all;
   * ``magnitude``: the mean |O_m| of each modality's sampled features where they enter the
     fusion (a forward hook on every decoder CrossStage's ``fusion``; ``sampled``: the
     sampler's output before the per-modality LayerNorm), at training steps ``PROBE_STEPS``
     (0 = the initialisation) and in the evaluation; for the models without a decoder
     fusion the per-modality maps instead (BEVFusion: the BEV maps entering its ConvFuser;
     the others: the sensor maps after the text FPN, else the encoders' maps; ``of`` says
     which);
   * ``gates``: the fusion's mean modality weights per decoder layer (SPMA), in the
     evaluation (None for fusions without weights);
   * ``zero_grad``: of the trainable parameters, the share (by elements) whose gradient at
     step 0 is exactly zero or absent, with the tensors concerned;
   * ``verdict``: ``fail`` when the system cannot fit the 8 frames (fit < ``FIT_MIN``) or fits
     them with the wrong yaw: AOS / 2D AP < ``ORIENT_MIN``, or the matched boxes' mean
     orientation similarity (1 + cos(yaw error)) / 2 (AOS's term, over every matched box
     alike) < ``ORIENT_MIN``; else ``pass``.  Both, because on 8 frames the AOS / 2D AP
     ratio (R11) weighs a box by its rank: with 3 boxes of a class only the best-scored
     counts, and a model that gives a reversed car a slightly lower score keeps 0.9 or more
     with a fifth of its cars 180 degrees off.

``benchmarks/results/health.json`` is written atomically after every system; a system already
there with the same protocol is skipped (``--force`` trains it again), so an interrupted run
resumes.  A run at other than ``DEFAULT_STEPS`` steps is a row of its own (``NAME (N
steps)``).  The table is printed at the end; ``--report`` prints it from the file;
``--rescore`` evaluates the stored systems again from the checkpoints of their run folders
(``--out``), for a change of the metrics without training again.  The file holds::

    {"protocol": {"frames": 8, "root", "train_ids"}, "criteria": {...}, "machine": {...},
     "systems": {"TSFormer@R5": {"protocol": {...}, "verdict", "reasons", "fit",
                 "orientation", "EAA": {class: {"AP", "cap", "2D_AP", "AOS", "num_gt", "fit",
                 "orientation", ...}}, "matched": {"all" | class: {...}}, "matched_pairs",
                 "magnitude": {"of", "steps": {step | "eval": {modality: mean |O_m|}},
                 "sampled", "per_stage"}, "gates": {layer: {modality: g}} | None,
                 "gates_at_steps", "zero_grad": {"fraction", "names", ...}, "losses_end",
                 "steps", "train_time_s", "config": {"preset", "overrides"}, ...}, ...}}

    .venv/bin/python benchmarks/health.py                                  # every system, 500 steps
    .venv/bin/python benchmarks/health.py --systems TSFormer@R5 TSFormer@R5/before
    .venv/bin/python benchmarks/health.py --systems TSFormer@R5 --before --steps 1500
    .venv/bin/python benchmarks/health.py --report

The check at test size (tests/test_health.py): ``--preset tiny --steps 30 --root <8-frame root>``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
import claims  # noqa: E402  (the systems' presets and overrides)
from t2s.io import atomic_write_json  # noqa: E402

SPLIT = "health8"
N_FRAMES = 8
PROBE_STEPS = (0, 50, 100, 200)
MATCH_DIST = 2.0            # m, BEV centre distance of a match
FIT_MIN = 0.5               # sum AP / sum cap below this: cannot fit the 8 frames
ORIENT_MIN = 0.9            # sum AOS / sum 2D AP, or the matched boxes' orientation
#                             similarity, below this: the wrong yaw
EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist")
# the TSFormer fixes undone: the old model (t2s.config.LEGACY_DEFAULTS)
BEFORE = ("model.box_init=zero", "model.modality_norm=none", "train.loss.giou_yaw=free")
# the main table's systems, TSFormer@R5 and its old model first
SYSTEMS = ["TSFormer@R5", "TSFormer@R5/before", "FUTR3D@C+R5", "CenterPoint@R5",
           *[n for n in claims.MAIN_NAMES if n not in ("TSFormer@R5", "FUTR3D@C+R5",
                                                       "CenterPoint@R5")]]
DEFAULT_RESULTS = REPO / "benchmarks" / "results" / "health.json"
DEFAULT_STEPS = 500


def record_key(name: str, steps: int) -> str:
    """A system's row in the results file: its name at ``DEFAULT_STEPS``, else with the
    steps (``TSFormer@R5 (1500 steps)``), so a longer check sits beside the default one."""
    return name if steps == DEFAULT_STEPS else f"{name} ({steps} steps)"


def system_of(key: str) -> str:
    """The system name of a results-file row (:func:`record_key`'s inverse)."""
    return re.sub(r" \(\d+ steps\)$", "", key)


# -- the metrics (numpy, on LiDAR boxes [x y z l w h yaw]) --------------------------------------
def yaw_error(pred_yaw, gt_yaw) -> np.ndarray:
    """|pred - gt| modulo 2 pi, in [0, pi] (radians)."""
    d = np.mod(np.asarray(pred_yaw, np.float64) - np.asarray(gt_yaw, np.float64), 2 * np.pi)
    return np.minimum(d, 2 * np.pi - d)


def yaw_summary(err) -> dict:
    """Median yaw error (degrees) and the shares 180 degrees off (error > 150) and 90 degrees
    off (60-120) of errors in radians; None values without errors."""
    deg = np.degrees(np.asarray(err, np.float64).reshape(-1))
    if not deg.size:
        return {"yaw_median_deg": None, "yaw_180_frac": None, "yaw_90_frac": None}
    return {"yaw_median_deg": float(np.median(deg)), "yaw_180_frac": float(np.mean(deg > 150)),
            "yaw_90_frac": float(np.mean((deg >= 60) & (deg <= 120)))}


def _boxes(b) -> np.ndarray:
    return np.asarray(b, np.float64).reshape(-1, 7)


def orientation_similarity(err):
    """Mean (1 + cos(error)) / 2 of yaw errors (radians): AOS's term, every box alike (None
    without errors)."""
    err = np.asarray(err, np.float64).reshape(-1)
    return float(np.mean((1.0 + np.cos(err)) / 2.0)) if err.size else None


def footprint_error(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    """(|l - l_gt|, |w - w_gt|) of matched (N, 7) boxes."""
    pred, gt = _boxes(pred), _boxes(gt)
    return np.abs(pred[:, 3] - gt[:, 3]), np.abs(pred[:, 4] - gt[:, 4])


def match_boxes(pred, gt, max_dist: float = MATCH_DIST, pred_labels=None,
                gt_labels=None, scores=None) -> list[tuple[int, int]]:
    """Greedy one-to-one matching by BEV centre distance, at most ``max_dist`` m, only within
    a class when labels are given -> [(pred index, gt index)]: with ``scores`` the
    predictions in descending score each take the nearest free ground truth (as the
    evaluation's matching takes the best-scored box), else the nearest pair first."""
    pred, gt = _boxes(pred), _boxes(gt)
    if not len(pred) or not len(gt):
        return []
    d = np.linalg.norm(pred[:, None, :2] - gt[None, :, :2], axis=-1)
    if pred_labels is not None and gt_labels is not None:
        same = np.asarray(pred_labels, str)[:, None] == np.asarray(gt_labels, str)[None, :]
        d = np.where(same, d, np.inf)
    pairs, used_p, used_g = [], set(), set()
    if scores is not None:
        for i in np.argsort(-np.asarray(scores, np.float64).reshape(-1), kind="stable"):
            free = [j for j in np.argsort(d[i], kind="stable") if j not in used_g
                    and d[i, j] <= max_dist]
            if free:
                pairs.append((int(i), int(free[0])))
                used_g.add(free[0])
        return pairs
    for k in np.argsort(d, axis=None, kind="stable"):
        i, j = np.unravel_index(k, d.shape)
        if d[i, j] > max_dist:
            break
        if i in used_p or j in used_g:
            continue
        pairs.append((int(i), int(j)))
        used_p.add(i)
        used_g.add(j)
    return pairs


def matched_pairs(records) -> list:
    """The matched boxes of predict()'s records (:func:`match_boxes` with the scores), one
    ``{"frame", "class", "score", "gt", "pred"}`` a match (boxes as lists), and the ground
    truth left unmatched with ``"pred": None``."""
    out = []
    for rec in records:
        frame = rec["frame"]
        gt = np.asarray(frame.boxes, np.float64).reshape(-1, 7)
        gcls = np.asarray(frame.classes, str).reshape(-1)
        scores = rec.get("scores")
        pairs = dict((j, i) for i, j in match_boxes(rec["boxes"], gt, pred_labels=rec["labels"],
                                                     gt_labels=gcls, scores=scores))
        for j in range(len(gt)):
            i = pairs.get(j)
            out.append({"frame": str(getattr(frame, "frame_id", "")), "class": str(gcls[j]),
                        "score": None if i is None or scores is None else float(scores[i]),
                        "gt": [float(v) for v in gt[j]],
                        "pred": None if i is None else [float(v) for v in rec["boxes"][i]]})
    return out


def matched_summary(records=None, pairs=None) -> dict:
    """``{"all" | class: {"n", "gt", yaw_summary..., "dl_median", "dw_median", "l_median",
    "w_median", "l_gt_median", "w_gt_median"}}`` of predict()'s records or of their
    :func:`matched_pairs` (see the module docstring)."""
    rows = {}
    for p in pairs if pairs is not None else matched_pairs(records):
        for key in ("all", p["class"]):
            row = rows.setdefault(key, {"pred": [], "gt": [], "n_gt": 0})
            row["n_gt"] += 1
            if p["pred"] is not None:
                row["pred"].append(p["pred"])
                row["gt"].append(p["gt"])
    out = {}
    for key, r in rows.items():
        p, g = np.asarray(r["pred"]).reshape(-1, 7), np.asarray(r["gt"]).reshape(-1, 7)
        dl, dw = footprint_error(p, g)
        med = (lambda v: float(np.median(v)) if len(v) else None)  # noqa: E731
        err = yaw_error(p[:, 6], g[:, 6])
        out[key] = {"n": int(len(p)), "gt": r["n_gt"], **yaw_summary(err),
                    "orientation_similarity": orientation_similarity(err),
                    "dl_median": med(dl), "dw_median": med(dw), "l_median": med(p[:, 3]),
                    "w_median": med(p[:, 4]), "l_gt_median": med(g[:, 3]),
                    "w_gt_median": med(g[:, 4])}
    return dict(sorted(out.items(), key=lambda kv: (kv[0] != "all", kv[0])))


def zero_grad_summary(module, names_shown: int = 30) -> dict:
    """Of ``module``'s parameters with ``requires_grad``: the share (by elements) whose
    gradient is exactly zero everywhere or absent (``None``: not reached by the loss), the
    share of tensors, and the tensors (``names``, at most ``names_shown``, a layer index
    written ``*`` so that each appears once for all layers)."""
    total = zero = absent = tensors = zero_tensors = 0
    names = []
    for name, p in module.named_parameters():
        if not p.requires_grad:
            continue
        n = p.numel()
        total += n
        tensors += 1
        if p.grad is None:
            absent += n
        elif bool((p.grad == 0).all()):
            zero += n
        else:
            continue
        zero_tensors += 1
        # per layer alike: decoder.layers.*.cross.sampler.tau once for every layer
        group = re.sub(r"(layers|blocks|levels)\.\d+", r"\1.*", name)
        group += " (no grad)" if p.grad is None else ""
        if group not in names:
            names.append(group)
    return {"fraction": (zero + absent) / total if total else None,
            "fraction_absent": absent / total if total else None,
            "fraction_tensors": zero_tensors / tensors if tensors else None,
            "trainable": total, "tensors": tensors, "zero_tensors": zero_tensors,
            "names": names[:names_shown], "names_left_off": max(0, len(names) - names_shown)}


def eaa_summary(eaa: dict) -> dict:
    """Per class (valid boxes only) AP / cap / 2D AP / AOS (R11, %) and their ratios, and
    ``fit`` / ``orientation`` over those classes (None without valid boxes)."""
    classes, ap, cap, a2d, aos = {}, 0.0, 0.0, 0.0, 0.0
    for c in EVAL_CLASSES:
        r = eaa.get(c) or {}
        if not r.get("num_gt"):
            continue
        row = {"AP": r["3d_R11"], "cap": r["max_3d_R11"], "AP_R40": r.get("3d_R40"),
               "cap_R40": r.get("max_3d_R40"), "BEV_AP": r.get("bev_R11"), "2D_AP": r["2d_R11"],
               "AOS": r["aos_R11"], "num_gt": r["num_gt"]}
        row["fit"] = row["AP"] / row["cap"] if row["cap"] else None
        row["orientation"] = row["AOS"] / row["2D_AP"] if row["2D_AP"] else None
        classes[c] = row
        ap, cap, a2d, aos = ap + row["AP"], cap + row["cap"], a2d + row["2D_AP"], aos + row["AOS"]
    return {"classes": classes, "fit": ap / cap if cap else None,
            "orientation": aos / a2d if a2d else None}


def verdict(eaa: dict, matched: dict | None = None) -> tuple[str, list]:
    """``("pass" | "fail", reasons)`` of :func:`eaa_summary`'s numbers and
    :func:`matched_summary`'s (its ``all`` row; none given: not checked)."""
    reasons = []
    if eaa["fit"] is None:
        reasons.append("no valid ground truth in the 8 frames")
    elif eaa["fit"] < FIT_MIN:
        reasons.append(f"cannot fit the 8 frames: AP / cap {eaa['fit']:.2f} < {FIT_MIN}")
    if eaa["orientation"] is None:
        if eaa["fit"] is not None:
            reasons.append("no 2D AP: orientation unknown")
    elif eaa["orientation"] < ORIENT_MIN:
        reasons.append(f"wrong yaw: AOS / 2D AP {eaa['orientation']:.2f} < {ORIENT_MIN}")
    every = (matched or {}).get("all") or {}
    os_ = every.get("orientation_similarity")
    if os_ is not None and os_ < ORIENT_MIN:
        reasons.append(f"wrong yaw of the matched boxes: orientation similarity {os_:.2f} < "
                       f"{ORIENT_MIN} ({every.get('yaw_180_frac', 0):.0%} 180° off, "
                       f"{every.get('yaw_90_frac', 0):.0%} 90° off)")
    return ("fail" if reasons else "pass"), reasons


# -- the probes (forward hooks) ---------------------------------------------------------------
def _abs_sum(obj) -> tuple[float, int]:
    """(sum |x|, count) over the floating tensors in ``obj`` (tensor, list, tuple, dict)."""
    import torch
    if torch.is_tensor(obj):
        if obj.is_floating_point():
            x = obj.detach()
            return float(x.abs().sum()), x.numel()
        return 0.0, 0
    s = n = 0
    items = obj.values() if isinstance(obj, dict) else obj if isinstance(obj, (list, tuple)) else ()
    for v in items:
        a, b = _abs_sum(v)
        s, n = s + a, n + b
    return s, n


class Probe:
    """Forward hooks that, while ``phase`` is set, accumulate per phase: the mean |O_m| of the
    features entering each decoder fusion (``fusion``) and leaving each sampler
    (``sampled``), the fusion's gates (``gates``), and the per-modality maps (``maps``)."""

    def __init__(self, model):
        import torch

        from t2s.models.decoder import CrossStage
        self.phase = None
        self.data = {}
        self.modalities = tuple(getattr(model, "modalities", ()))
        self.handles = []
        self.stages = []
        for name, mod in model.named_modules():
            if isinstance(mod, CrossStage):
                label = self._label(name)
                self.stages.append(label)
                self.handles.append(mod.fusion.register_forward_hook(self._fusion_hook(label)))
                self.handles.append(mod.sampler.register_forward_hook(self._sampler_hook(label)))
        self.maps_of = None
        fuser = getattr(model, "fuser", None)
        if not self.stages and fuser is not None and self.modalities:
            self.maps_of = "BEV maps entering the fuser"
            self.handles.append(fuser.register_forward_hook(self._fuser_hook))
        elif isinstance(getattr(model, "text_fpn", None), torch.nn.Module):
            self.maps_of = "sensor maps after the text FPN"
            self.handles.append(model.text_fpn.register_forward_hook(self._maps_hook))
        elif getattr(model, "encoders", None) is not None:
            self.maps_of = "encoder maps"
            for m, enc in model.encoders.items():
                self.handles.append(enc.register_forward_hook(self._encoder_hook(m)))

    @staticmethod
    def _label(name: str) -> str:
        hit = re.search(r"layers\.(\d+)", name)
        return f"layer{hit.group(1)}" if hit else name.split(".")[-2] if "." in name else name

    def _add(self, kind: str, key: str, m: str, s: float, n: int) -> None:
        acc = self.data.setdefault(self.phase, {}).setdefault(kind, {}).setdefault(key, {})
        a = acc.setdefault(m, [0.0, 0])
        a[0] += s
        a[1] += n

    def _fusion_hook(self, label):
        def hook(module, inputs, output):
            if self.phase is None:
                return
            outs = inputs[0]
            for m, o in outs.items():
                self._add("fusion", label, m, *_abs_sum(o))
            info = output[1] if isinstance(output, tuple) and len(output) > 1 else {}
            gates = (info or {}).get("gates")
            if gates is not None:
                g = gates.detach().float()
                for j, m in enumerate(module.modalities):
                    self._add("gates", label, m, float(g[:, j].sum()), int(g.shape[0]))
        return hook

    def _sampler_hook(self, label):
        def hook(module, inputs, output):
            if self.phase is None:
                return
            for m, o in output[0].items():
                self._add("sampled", label, m, *_abs_sum(o))
        return hook

    def _fuser_hook(self, module, inputs, output):
        if self.phase is None:
            return
        for m, x in zip(self.modalities, inputs[0]):
            self._add("maps", "all", m, *_abs_sum(x))

    def _maps_hook(self, module, inputs, output):
        if self.phase is None:
            return
        for m, x in output.items():
            self._add("maps", "all", m, *_abs_sum(x))

    def _encoder_hook(self, m):
        def hook(module, inputs, output):
            if self.phase is not None:
                self._add("maps", "all", m, *_abs_sum(output))
        return hook

    def summary(self) -> dict:
        """``{phase: {kind: {stage: {modality: mean}}}}``, and per kind the mean over stages
        (``"mean"``)."""
        out = {}
        for phase, kinds in self.data.items():
            out[phase] = {}
            for kind, stages in kinds.items():
                table = {st: {m: (s / n if n else None) for m, (s, n) in ms.items()}
                         for st, ms in stages.items()}
                if len(table) > 1:
                    mods = sorted({m for ms in table.values() for m in ms},
                                  key=lambda m: (self.modalities + (m,)).index(m))
                    table["mean"] = {m: float(np.mean([ms[m] for ms in table.values()
                                                       if ms.get(m) is not None]))
                                     for m in mods}
                out[phase][kind] = table
        return out

    def close(self) -> None:
        for h in self.handles:
            h.remove()


# -- the root and the systems ------------------------------------------------------------------
def default_root(args) -> Path:
    return REPO / "data" / (f"health_synth_f{args.synth_frames}_fps{args.frames_per_scene}"
                            f"_seed{args.data_seed}_s{args.image_scale:g}")


def ensure_root(args) -> Path:
    """The root (``--root``, else a fresh one under data/, written once) with its split
    ``health8``: the first 8 ``train`` frames."""
    root = Path(args.root) if args.root else default_root(args)
    if not args.root and not (root / "lidar" / "ImageSets" / "train.txt").exists():
        cmd = [sys.executable, "-m", "t2s", "synth", str(root), "--frames",
               str(args.synth_frames), "--seed", str(args.data_seed), "--image-scale",
               str(args.image_scale), "--frames-per-scene", str(args.frames_per_scene),
               "--workers", "1", "--quiet"]
        print("+", " ".join(shlex.quote(c) for c in cmd), flush=True)
        subprocess.run(cmd, cwd=REPO, check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    sets = root / "lidar" / "ImageSets"
    train = sets / "train.txt"
    if not train.is_file():
        sys.exit(f"error: {root}: no lidar/ImageSets/train.txt (not a VoD-layout root)")
    ids = [s.strip() for s in train.read_text().splitlines() if s.strip()][:N_FRAMES]
    if len(ids) < N_FRAMES:
        sys.exit(f"error: {train}: {len(ids)} train frames, {N_FRAMES} needed")
    text = "\n".join(ids) + "\n"
    split = sets / f"{SPLIT}.txt"
    if not split.is_file() or split.read_text() != text:
        split.write_text(text)
    return root


def system_config(name: str) -> tuple[str, list]:
    """(preset or config file, the system's own overrides) of benchmarks/claims.py; a name
    ending in ``/before`` adds ``BEFORE``."""
    base, _, variant = name.partition("/")
    if variant not in ("", "before"):
        raise ValueError(f"{name}: unknown variant {variant!r} (only /before)")
    arm = claims.ALIASES.get(base, base)
    if arm not in claims.ARMS:
        raise ValueError(f"{name}: not a system of the main table ({', '.join(claims.MAIN_NAMES)})")
    preset = claims.ARM_PRESETS.get(base, claims.ARM_PRESETS.get(arm))
    own = shlex.split(claims.ARMS[arm])
    return preset, own + (list(BEFORE) if variant == "before" else [])


def probe_steps_of(steps: int) -> list:
    """``PROBE_STEPS`` within the run, and its last step."""
    return sorted({s for s in PROBE_STEPS if s < steps} | {max(0, steps - 1)})


def protocol(args, root: Path) -> dict:
    """What a system's numbers depend on besides its config: a stored system of another
    protocol is trained again."""
    synth = root / "synth.json"
    return {"steps": args.steps, "preset": args.preset, "seed": args.seed,
            "warmup_steps": args.warmup_steps, "scheduler": "cosine", "flip_prob": 0.0,
            "frames": N_FRAMES, "root": _rel(root),
            "synth": json.loads(synth.read_text()) if synth.is_file() else None,
            "train_ids": (root / "lidar" / "ImageSets" / f"{SPLIT}.txt").read_text().split(),
            "probe_steps": probe_steps_of(args.steps), "override": args.override}


def run_overrides(name: str, args, root: Path) -> tuple[str, list]:
    preset, own = system_config(name)
    shared = [f"train.max_steps={args.steps}", "train.time_budget_s=0", "train.epochs=100000",
              "train.scheduler=cosine", f"train.warmup_steps={args.warmup_steps}",
              "model.query_init=heatmap", "train.eval_every=0", "train.eval_every_s=0",
              "train.eval_at_end=false", "train.ckpt_every=0"]
    data = [f"data.root={root}", f"data.train_split={SPLIT}", f"data.val_split={SPLIT}",
            "data.flip_prob=0", f"train.seed={args.seed}", "train.num_threads=1",
            f"train.device={args.device}"]
    return preset or args.preset, [*shared, *own, *data, *args.override]


def run_system(name: str, args, root: Path, progress: bool = True) -> dict:
    """Train ``name`` on the 8 frames, evaluate it on them -> its record."""
    import torch

    from t2s.config import load_config
    from t2s.engine.train import StopSignals, Trainer

    preset, overrides = run_overrides(name, args, root)
    cfg = load_config(preset, overrides)
    out_dir = Path(args.out) / slug(record_key(name, args.steps))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    probe_steps = probe_steps_of(args.steps)
    state = {}

    class HealthTrainer(Trainer):
        """The trainer with the probe on at ``PROBE_STEPS`` and the gradients read at step 0
        (after the backward, before the optimiser's step)."""

        def train_step(self, batch):
            probe.phase = str(self.step) if self.step in probe_steps else None
            try:
                return super().train_step(batch)
            finally:
                probe.phase = None

        def set_lr(self):
            if self.step == 0:
                state["zero_grad"] = zero_grad_summary(self.model)
            return super().set_lr()

    t0 = time.time()
    with StopSignals(out_dir / "checkpoint") as signals:
        trainer = HealthTrainer(cfg, out_dir, False, signals)
        probe = Probe(trainer.model)        # the trainer builds the model: hook it, then train
        end = trainer.run(progress)
    train_s = time.time() - t0
    model = trainer.eval_model
    if model is not trainer.model:          # train.ema_decay: the average is evaluated
        train_probes = probe.data
        probe.close()
        probe = Probe(model)
        probe.data = train_probes
    t1 = time.time()
    evaluation = evaluate(model, cfg, probe, str(trainer.dist.device))
    eval_s = time.time() - t1
    probe.close()
    return {
        **evaluation, "zero_grad": state.get("zero_grad"), "losses_end": end.get("losses"),
        "steps": end.get("step"), "train_time_s": end.get("train_time_s"),
        "wall_s": {"train": round(train_s, 1), "evaluate": round(eval_s, 1)},
        "config": {"preset": preset, "overrides": [o for o in overrides
                                                   if not o.startswith("data.root=")]},
        "cpu": claims.cpu_name(), "torch_threads": torch.get_num_threads(),
    }


def evaluate(model, cfg, probe: "Probe", device: str = "cpu") -> dict:
    """The model on the 8 frames (split ``health8`` of ``cfg.data.root``) with the probe's
    ``eval`` phase -> the record's numbers (with the probe's training phases so far)."""
    import torch

    from t2s.data.dataset import build_dataset
    from t2s.engine.infer import predict, score_records

    ds = build_dataset(cfg, SPLIT, train=False)
    probe.phase = "eval"
    probe.data.pop("eval", None)
    try:
        with torch.no_grad():
            recs = predict(model, ds, cfg, device=device)
    finally:
        probe.phase = None
    scores = score_records(recs)
    probes = probe.summary()
    eaa = eaa_summary(scores["EAA"])
    kind = "fusion" if probe.stages else "maps"
    pairs = matched_pairs(recs)
    matched = matched_summary(pairs=pairs)
    v, reasons = verdict(eaa, matched)
    magnitude = {"of": "sampled features entering the decoder fusion" if probe.stages
                 else probe.maps_of,
                 "steps": {ph: _stage_mean(d.get(kind)) for ph, d in probes.items()
                           if d.get(kind)},
                 "sampled": {ph: _stage_mean(d.get("sampled")) for ph, d in probes.items()
                             if d.get("sampled")},
                 "per_stage": {ph: d.get(kind) for ph, d in probes.items() if d.get(kind)}}
    gates = (probes.get("eval") or {}).get("gates")
    return {
        "verdict": v, "reasons": reasons, "fit": eaa["fit"], "orientation": eaa["orientation"],
        "EAA": eaa["classes"], "EAA_mAP": scores["EAA"]["mAP_3d_R11"],
        "EAA_mAOS": scores["EAA"]["mAOS_R11"], "max_mAP": scores["EAA"]["max_mAP_3d_R11"],
        "grounding": scores["grounding"], "matched": matched,
        "matched_pairs": pairs,
        "magnitude": magnitude, "gates": gates, "gates_at_steps":
            {ph: d["gates"] for ph, d in probes.items() if d.get("gates") and ph != "eval"},
        "predictions": int(sum(len(r["boxes"]) for r in recs)),
    }


def rescore(results_path: Path, out: Path, names=None) -> list:
    """Evaluate the stored systems again from their run folders' checkpoints (the metrics
    of this file's code; training and its probes as recorded) -> the names rescored."""
    from t2s.engine.infer import load_for_eval

    done = []
    for name in list(load_results(results_path)["systems"]):
        ckpt = out / slug(name) / "checkpoint"
        if (names and name not in names and system_of(name) not in names) or not ckpt.exists():
            continue
        model, cfg, _ = load_for_eval(ckpt)
        probe = Probe(model)
        evaluation = evaluate(model, cfg, probe)
        probe.close()
        results = load_results(results_path)
        rec = results["systems"][name]
        mag = evaluation.pop("magnitude")
        for key in ("steps", "sampled", "per_stage"):
            if (mag.get(key) or {}).get("eval") is not None:
                rec.setdefault("magnitude", {}).setdefault(key, {})["eval"] = mag[key]["eval"]
        evaluation.pop("gates_at_steps")
        rec.update(evaluation)
        atomic_write_json(results_path, _jsonable(results))
        done.append(name)
    return done


def _stage_mean(table):
    if not table:
        return None
    return table.get("mean") or next(iter(table.values()))


def slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _rel(path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(path)


# -- the results file and its table ------------------------------------------------------------
def load_results(path: Path) -> dict:
    if path.is_file():
        results = json.loads(path.read_text())
        results.setdefault("systems", {})
        return results
    return {"systems": {}}


def _f(v, fmt="{:.2f}", none="n/a") -> str:
    return none if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)


def _mods(d, fmt="{:.2f}") -> str:
    if not d:
        return "n/a"
    short = {"camera": "C", "lidar": "L", "radar": "R"}
    return " ".join(f"{short.get(m, m)} {_f(v, fmt)}" for m, v in d.items())


def _short(reason: str) -> str:
    """A verdict's reason as the table writes it."""
    for start, short in (("cannot fit", f"AP / cap < {FIT_MIN}"),
                         ("wrong yaw of the matched", f"matched OS < {ORIENT_MIN}"),
                         ("wrong yaw", f"AOS / 2D AP < {ORIENT_MIN}")):
        if reason.startswith(start):
            return short
    return reason


def table_markdown(results: dict) -> str:
    """The health table of a results file (one row a system)."""
    head = ("| System | steps | AP / cap | Car AP / cap | AOS / 2D AP | Car AOS / 2D AP | "
            "matched OS | yaw err. median (°) | 180° off | 90° off | \\|Δl\\| / \\|Δw\\| (m) | "
            "mean \\|O_m\\| step 0 → 200 | gates (last layer) | zero grad at step 0 | verdict |")
    rows = [head, "|" + "---|" * head.count(" | ") + "---|"]
    order = {n: i for i, n in enumerate(SYSTEMS)}
    systems = sorted(results.get("systems", {}).items(),
                     key=lambda kv: (order.get(system_of(kv[0]), len(order)),
                                     kv[1].get("steps") or 0))
    for name, r in systems:
        car = (r.get("EAA") or {}).get("Car") or {}
        m = (r.get("matched") or {}).get("all") or {}
        mag = (r.get("magnitude") or {}).get("steps") or {}
        first = mag.get("0")
        later = [k for k in mag if k.isdigit() and k != "0"]
        last = mag.get("200") or (mag.get(max(later, key=int)) if later else None)
        tag = "200" if "200" in mag else (max(later, key=int) if later else "")
        gates = r.get("gates") or {}
        last_gate = gates[sorted(k for k in gates if k != "mean")[-1]] if gates else None
        zg = r.get("zero_grad") or {}
        mag_cell = (f"{_mods(first, '{:.1f}')} → {_mods(last, '{:.1f}')}"
                    + (f" (step {tag})" if tag not in ("200", "") else "")) if first else "n/a"
        sampled = (r.get("magnitude") or {}).get("sampled") or {}
        if sampled.get("0") is not None and sampled.get("0") != first:
            mag_cell += (f" (sampled, before LN_m: {_mods(sampled['0'], '{:.1f}')} → "
                         f"{_mods(sampled.get(tag), '{:.1f}')})")
        if (r.get("magnitude") or {}).get("of", "").startswith(("BEV", "sensor", "encoder")):
            mag_cell += " (maps)"
        verdict_cell = r.get("verdict", "?") + (f": {', '.join(map(_short, r['reasons']))}"
                                                if r.get("reasons") else "")
        rows.append(" | ".join([
            f"| {name}", str(r.get("steps")), _f(r.get("fit")),
            f"{_f(car.get('AP'), '{:.1f}')} / {_f(car.get('cap'), '{:.1f}')}" if car else "n/a",
            _f(r.get("orientation")), _f(car.get("orientation")) if car else "n/a",
            _f(m.get("orientation_similarity")), _f(m.get("yaw_median_deg"), "{:.1f}"),
            _f(m.get("yaw_180_frac"), "{:.0%}"),
            _f(m.get("yaw_90_frac"), "{:.0%}"),
            f"{_f(m.get('dl_median'))} / {_f(m.get('dw_median'))}"
            + (f" ({m.get('n')} of {m.get('gt')})" if m else ""),
            mag_cell, _mods(last_gate), _f(zg.get("fraction"), "{:.1%}"), verdict_cell]) + " |")
    return "\n".join(rows)


def machine() -> dict:
    return {"cpu": claims.cpu_name(), "platform": platform.platform(),
            "python": platform.python_version()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--systems", nargs="+", default=None, metavar="NAME",
                   help=f"systems (default, in this order: {' '.join(SYSTEMS)}); NAME/before "
                        f"is NAME with the fixes undone ({' '.join(BEFORE)})")
    p.add_argument("--before", action="store_true",
                   help="also run NAME/before for every selected system")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"training steps (default {DEFAULT_STEPS}; other values are rows of "
                        f"their own, 'NAME (N steps)')")
    p.add_argument("--warmup-steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--preset", default="lite",
                   help="the preset of the systems without a config file of their own in "
                        "benchmarks/claims.py ARM_PRESETS (TSFormer, FUTR3D@C+L+R5)")
    p.add_argument("--root", default=None, help="an existing root (else a fresh synthetic one)")
    p.add_argument("--synth-frames", type=int, default=16)
    p.add_argument("--frames-per-scene", type=int, default=2)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--image-scale", type=float, default=0.25)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    p.add_argument("--out", default=str(REPO / "runs" / "health"), help="run folders")
    p.add_argument("--results", default=str(DEFAULT_RESULTS))
    p.add_argument("--override", action="append", default=[], metavar="key=value",
                   help="a config override for every system (repeatable)")
    p.add_argument("--force", action="store_true", help="train systems already in the file")
    p.add_argument("--report", action="store_true", help="print the table of --results")
    p.add_argument("--rescore", action="store_true",
                   help="evaluate the systems of --results again from their checkpoints in "
                        "--out (no training; with --systems only those), print the table")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    results_path = Path(args.results)
    if args.report:
        if not results_path.is_file():
            print(f"error: {results_path}: no such file", file=sys.stderr)
            return 2
        print(table_markdown(load_results(results_path)))
        return 0

    import torch
    torch.set_num_threads(1)
    if args.rescore:
        for name in rescore(results_path, Path(args.out), args.systems):
            print(f"{name}: rescored", flush=True)
        print(table_markdown(load_results(results_path)))
        return 0
    names = list(args.systems or SYSTEMS)
    if args.before:
        names = [x for n in names for x in ([n] if n.endswith("/before") else [n, n + "/before"])]
    names = list(dict.fromkeys(names))
    for n in names:
        try:
            system_config(n)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    root = ensure_root(args)
    proto = protocol(args, root)
    results = load_results(results_path)
    from tqdm.auto import tqdm
    bar = tqdm(names, desc="health", unit="system", disable=args.no_progress,
               dynamic_ncols=True)
    for name in bar:
        key = record_key(name, args.steps)
        bar.set_postfix_str(key)
        old = results["systems"].get(key)
        if old is not None and old.get("protocol") == proto and not args.force:
            tqdm.write(f"{key}: in {results_path.name} with this protocol, skipped")
            continue
        rec = run_system(name, args, root, progress=not args.no_progress)
        rec = {"protocol": proto, **rec}
        results = load_results(results_path)            # another command may have written
        results["systems"][key] = rec
        results["protocol"] = {k: proto[k] for k in ("frames", "root", "train_ids")}
        results["criteria"] = {"fit_min": FIT_MIN, "orientation_min": ORIENT_MIN,
                               "orientation_checks": ["AOS / 2D AP (R11, EAA)",
                                                      "matched boxes' orientation similarity"],
                               "match_dist_m": MATCH_DIST, "classes": list(EVAL_CLASSES),
                               "before": list(BEFORE)}
        results["machine"] = machine()
        results_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(results_path, _jsonable(results))
        tqdm.write(f"{key}: {rec['verdict']}" + (f" ({'; '.join(rec['reasons'])})"
                                                  if rec["reasons"] else "")
                   + f", fit {_f(rec['fit'])}, AOS/2D {_f(rec['orientation'])}, "
                     f"{rec['wall_s']['train']:.0f} s")
    bar.close()
    print(table_markdown(load_results(results_path)))
    return 0


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, float) and (math.isnan(obj) or math.isinf(obj)):
        return None
    return obj


if __name__ == "__main__":
    sys.exit(main())
