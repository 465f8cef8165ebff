"""Inference post-processing of TSFormer outputs (paper, Implementation Details).

The paper: "filter detections at a confidence of 0.1 and apply circle-NMS (IoU 0.2), keeping
up to 300 boxes within the range [0, -25.6, -3, 51.2, 25.6, 2] m".  Per sample, on the last
decoder layer:

1. score = sigmoid(referring logit); keep ``score >= score_threshold`` (0.1);
2. decode the box code; keep boxes whose *centre* lies in ``point_range`` (inclusive, as
   mmdet3d's ``post_center_range``);
3. sort by score and suppress duplicates (``nms``), then keep at most ``max_boxes`` (300).

NMS interpretation ("circle-NMS (IoU 0.2)" names a circle but gives an IoU):

* ``nms="bev_iou"`` (default): greedy suppression of a box whose rotated BEV IoU with a
  higher-scoring kept box exceeds ``nms_threshold`` (0.2).  The paper states the threshold
  as an IoU, and an IoU test is scale-aware (a 0.2 centre distance means very different
  things for a car and a pedestrian).
* ``nms="circle"``: CenterPoint's circle NMS: suppress a box whose squared BEV centre
  distance to a higher-scoring kept box is ``<= nms_threshold`` (m^2, CenterPoint's own
  convention, so 0.2 means a radius of about 0.45 m).
* ``nms="none"``: no suppression (the set prediction is duplicate-free by training).

Class of a kept box (VoD AP is per class, the referring head has none), ``class_rule``:

* ``"head"``: argmax of the auxiliary class head ``class_logits`` (trained on matched
  queries, ``t2s.models.losses``);
* ``"prompt"``: the class named by the prompt (:func:`class_from_prompt`); when the prompt
  names none, the head's class if ``class_logits`` exist, else ``default_class``
  (``"DontCare"``: such boxes are not scored by the VoD protocol).

Output: a list of B dicts ``{"boxes": (K, 7) float32 LiDAR boxes, "scores": (K,) float32,
"labels": (K,) numpy str array of class names}`` sorted by decreasing score (torch tensors on
the CPU for boxes/scores).  :meth:`PostProcessor.top1` gives each sample's one answer for the
grounding accuracy: the highest-scoring query of the layer, before any threshold, labelled by
the same class rule.

:func:`build_postprocessor` makes the one post-processor of a run from its config (the
``eval`` section: thresholds, NMS, box count; the ``model`` section: point range, class rule).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch

from ..data.kitti import EVAL_CLASSES, VOD_CLASSES
from .box_coder import decode_boxes
from .iou3d import bev_iou

__all__ = ["PostProcessor", "build_postprocessor", "postprocess", "class_from_prompt",
           "nms_keep", "PAPER_RANGE"]

PAPER_RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)

# ---- class from the prompt ------------------------------------------------------------------
_PERSON = r"(?:person|persons|people|man|men|woman|women|guy|boy|girl|kid|kids|child|children|someone|individual)"
_RIDE = r"(?:\s+(?:who\s+(?:is|are)\s+|that\s+(?:is|are)\s+|is\s+|are\s+)?(?:riding|cycling\s+on)\s+(?:a|the|his|her|their)?\s*(?:bike|bicycle|cycle)s?)"
_CLASS_PATTERNS = [
    # ridden bicycles first (longest match wins at a given position)
    (_PERSON + _RIDE, "Cyclist"),
    (r"(?:bike|bicycle|cycle)\s+riders?", "Cyclist"),
    (r"(?:cyclists?|bicyclists?|bikers?)", "Cyclist"),
    # VoD's `rider` is the person on a bicycle (its Cyclist box holds bicycle and rider)
    (r"(?:riders?|" + _PERSON[3:-1] + r")\s+on\s+(?:a|the|his|her|their)?\s*(?:bike|bicycle)s?",
     "rider"),
    (r"riders?", "rider"),
    (r"(?:pedestrians?|walkers?|" + _PERSON[3:-1] + r")", "Pedestrian"),
    (r"(?:cars?|vehicles?|sedans?|automobiles?|suvs?|hatchbacks?|taxis?|cabs?)", "Car"),
    (r"(?:trucks?|lorry|lorries)", "truck"),
    (r"(?:mopeds?|scooters?)", "moped_scooter"),
    (r"(?:motorcycles?|motorbikes?|motorcyclists?)", "motor"),
    (r"(?:bicycles?|bikes?)", "bicycle"),
]
_CLASS_RE = [(re.compile(r"\b" + p + r"\b", re.IGNORECASE), c) for p, c in _CLASS_PATTERNS]
# places named after a class, removed before matching ("at the pedestrian crossing")
_PLACES = re.compile(r"\b(?:at|on|in|into|along|near|by|before|after|to|across|over|from)\s+(?:the|a)\s+"
                     r"(?:pedestrian|zebra|bike|bicycle|cycle)\s+(?:crossings?|lanes?|paths?)\b",
                     re.IGNORECASE)


def class_from_prompt(text: str | None) -> str | None:
    """The VoD class named by a prompt, or ``None`` when it names none.

    Synonyms: car / vehicle / sedan / automobile / SUV / taxi -> ``Car``; pedestrian / person /
    people / man / woman / walker / child -> ``Pedestrian``; cyclist / bicyclist / biker /
    bike rider / "person riding a bicycle" -> ``Cyclist``; rider / "person on a bike" ->
    ``rider`` (VoD labels the person on a bicycle apart from the Cyclist box); truck / lorry
    -> ``truck``; moped / scooter -> ``moped_scooter``; motorcycle -> ``motor``; a bicycle
    alone -> ``bicycle``.

    When several classes are named, the first mention wins (the referred object is the head
    noun in "the cyclist behind the parked car"); at the same position the longer phrase
    wins ("man riding a bike" is a Cyclist, not a Pedestrian).  Places named after a class
    ("at the pedestrian crossing", "in the bike lane") are skipped.
    """
    if not text:
        return None
    text = _PLACES.sub(lambda m: " " * len(m.group(0)), text)
    best = None  # (start, -length, class)
    for rx, cls in _CLASS_RE:
        m = rx.search(text)
        if m is not None:
            key = (m.start(), -(m.end() - m.start()), cls)
            if best is None or key[:2] < best[:2]:
                best = key
    return None if best is None else best[2]


# ---- NMS ----------------------------------------------------------------------------------------
def _overlap_matrix(boxes: torch.Tensor, nms: str, threshold: float) -> np.ndarray:
    """(n, n) bool: pair (i, j) is a duplicate under the NMS rule.  boxes (n, 7) sorted."""
    n = boxes.shape[0]
    xy = boxes[:, :2].double()
    d2 = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1)             # (n, n)
    if nms == "circle":
        return (d2 <= threshold).cpu().numpy()
    # bev_iou: only pairs whose circumscribed circles meet can overlap
    r = 0.5 * torch.sqrt(boxes[:, 3].double() ** 2 + boxes[:, 4].double() ** 2)  # (n,)
    near = d2 <= (r[:, None] + r[None, :]) ** 2
    near &= ~torch.eye(n, dtype=torch.bool, device=boxes.device)
    i, j = near.nonzero(as_tuple=True)
    over = np.zeros((n, n), dtype=bool)
    if i.numel():
        iou = bev_iou(boxes[i].double(), boxes[j].double(), aligned=True)
        sel = (iou > threshold).cpu().numpy()
        over[i.cpu().numpy()[sel], j.cpu().numpy()[sel]] = True
    return over


def nms_keep(boxes: torch.Tensor, scores: torch.Tensor, nms: str = "bev_iou",
             threshold: float = 0.2, max_keep: int | None = None) -> torch.Tensor:
    """Greedy NMS: indices (into ``boxes``) of the kept boxes, by decreasing score.

    ``nms``: ``"bev_iou"`` (rotated BEV IoU > threshold suppresses), ``"circle"`` (squared
    centre distance <= threshold suppresses) or ``"none"``.
    """
    if nms not in ("bev_iou", "circle", "none"):
        raise ValueError(f"nms must be 'bev_iou', 'circle' or 'none', got {nms!r}")
    order = torch.argsort(scores, descending=True, stable=True)
    if nms == "none" or order.numel() <= 1:
        return order[:max_keep] if max_keep is not None else order
    over = _overlap_matrix(boxes[order], nms, threshold)
    removed = np.zeros(order.numel(), dtype=bool)
    keep = []
    for k in range(order.numel()):
        if removed[k]:
            continue
        keep.append(k)
        if max_keep is not None and len(keep) >= max_keep:
            break
        removed |= over[k]
    return order[torch.as_tensor(keep, dtype=torch.int64, device=order.device)]


# ---- the post-processor -------------------------------------------------------------------------
@dataclass
class PostProcessor:
    """Paper inference settings by default; see the module docstring."""
    score_threshold: float = 0.1
    nms: str = "bev_iou"
    nms_threshold: float = 0.2
    max_boxes: int = 300
    point_range: tuple = PAPER_RANGE
    class_rule: str = "head"
    class_names: tuple | None = None
    default_class: str = "DontCare"
    layer: int = -1

    def __post_init__(self):
        if self.class_rule not in ("head", "prompt"):
            raise ValueError(f"postprocess: class_rule must be 'head' or 'prompt', "
                             f"got {self.class_rule!r}")
        if self.nms not in ("bev_iou", "circle", "none"):
            raise ValueError(f"postprocess: nms must be 'bev_iou', 'circle' or 'none', "
                             f"got {self.nms!r}")
        if len(self.point_range) != 6:
            raise ValueError(f"postprocess: point_range needs 6 numbers, got {self.point_range}")

    def _names(self, ncls: int):
        if self.class_names is not None:
            names = tuple(self.class_names)
        elif ncls == len(VOD_CLASSES):
            names = VOD_CLASSES
        elif ncls == len(EVAL_CLASSES):
            names = EVAL_CLASSES
        else:
            raise ValueError(f"postprocess: class head has {ncls} classes; pass class_names")
        if len(names) != ncls:
            raise ValueError(f"postprocess: {len(names)} class_names for a head of {ncls}")
        return names

    @torch.no_grad()
    def __call__(self, outputs: dict, prompts=None) -> list:
        logits, codes = outputs["logits"], outputs["boxes"]
        cls_logits = outputs.get("class_logits")
        if logits.dim() == 3:  # (Ld, B, Nq): take one layer
            logits, codes = logits[self.layer], codes[self.layer]
            cls_logits = None if cls_logits is None else cls_logits[self.layer]
        B = logits.shape[0]
        if self.class_rule == "head" and cls_logits is None:
            raise ValueError("postprocess: class_rule='head' needs outputs['class_logits'] "
                             "(or use class_rule='prompt')")
        if self.class_rule == "prompt" and (prompts is None or len(prompts) != B):
            raise ValueError(f"postprocess: class_rule='prompt' needs {B} prompts, got "
                             f"{None if prompts is None else len(prompts)}")
        lo = codes.new_tensor(self.point_range[:3])
        hi = codes.new_tensor(self.point_range[3:])
        results = []
        for b in range(B):
            scores = logits[b].float().sigmoid()                    # (Nq,)
            boxes = decode_boxes(codes[b].float())                  # (Nq, 7)
            ok = scores >= self.score_threshold
            ok &= ((boxes[:, :3] >= lo) & (boxes[:, :3] <= hi)).all(-1)
            idx = ok.nonzero(as_tuple=True)[0]
            keep = idx[nms_keep(boxes[idx], scores[idx], self.nms, self.nms_threshold,
                                self.max_boxes)]
            names = self._labels(keep, None if cls_logits is None else cls_logits[b],
                                 None if prompts is None else prompts[b])
            results.append({"boxes": boxes[keep].cpu(), "scores": scores[keep].cpu(),
                            "labels": np.asarray(names, dtype=str)})
        return results

    @torch.no_grad()
    def top1(self, outputs: dict, prompts=None) -> list:
        """Per sample the highest-scoring query of the layer, before the score threshold:
        ``{"box": (7,) float64 LiDAR box, "score": float, "label": class name}``."""
        logits, codes = outputs["logits"][self.layer], outputs["boxes"][self.layer]  # (B, Nq)
        cls_logits = outputs.get("class_logits")
        cls_logits = None if cls_logits is None else cls_logits[self.layer]
        top = logits.argmax(-1)                                                        # (B,)
        boxes = decode_boxes(codes[torch.arange(len(top)), top].float()).cpu().numpy()
        scores = logits.gather(1, top[:, None])[:, 0].sigmoid().cpu().numpy()
        return [{"box": boxes[b].astype(np.float64), "score": float(scores[b]),
                 "label": self._labels(top[b:b + 1], None if cls_logits is None else cls_logits[b],
                                       None if prompts is None else prompts[b])[0]}
                for b in range(len(top))]

    def _labels(self, keep, cls_logits, prompt) -> list:
        k = keep.numel()
        if self.class_rule == "prompt":
            name = class_from_prompt(prompt)
            if name is not None:
                return [name] * k
        if cls_logits is None:
            return [self.default_class] * k
        names = self._names(cls_logits.shape[-1])
        return [names[i] for i in cls_logits[keep].argmax(-1).tolist()]


def build_postprocessor(cfg) -> PostProcessor:
    """The post-processor of a run's config (t2s.config.Config): ``eval.score_threshold``,
    ``eval.nms``, ``eval.nms_threshold``, ``eval.max_boxes``, ``model.point_range``,
    ``model.class_rule``."""
    e = cfg.eval
    return PostProcessor(score_threshold=e.score_threshold, nms=e.nms,
                         nms_threshold=e.nms_threshold, max_boxes=e.max_boxes,
                         point_range=tuple(cfg.model.point_range),
                         class_rule=cfg.model.class_rule)


def postprocess(outputs: dict, prompts=None, **kw) -> list:
    """Functional form: ``PostProcessor(**kw)(outputs, prompts)``."""
    return PostProcessor(**kw)(outputs, prompts)
