"""Plain-language notes for evaluation reports: facts that make the numbers read differently.

:func:`prediction_notes` says when no predicted box passed the score threshold (every AP is
then 0 by construction, not by a bad model ranking), so the report, its JSON and the printed
summary say so instead of showing a table of zeros.

:func:`capped_notes` says, for each region and class with fewer than 41 valid ground-truth
boxes, that its AP is capped (what a perfect detector reaches there): a small split's numbers
are read against that ceiling, not against 100.
"""
from __future__ import annotations

from .vod_protocol import CLASSES, UNCAPPED_GT


def prediction_notes(records, score_threshold: float, what: str = "") -> list[str]:
    """Notes on one prediction set (records of :func:`t2s.engine.infer.predict`)."""
    if not records:
        return []
    kept = sum(len(r["boxes"]) for r in records)
    if kept:
        return []
    where = f" {what}" if what else ""
    return [f"no predicted box passed the score threshold {score_threshold:g}{where} in "
            f"{len(records)} frame{'s' * (len(records) != 1)}: every AP is 0 by construction "
            f"(grounding accuracy still ranks the top-1 box); lower it with "
            f"--set eval.score_threshold=VALUE"]


def capped_notes(scores: dict, regions=("EAA", "DCA"), classes=None) -> list[str]:
    """One line per (region, class) whose AP a small split caps, and one per region mAP.

    ``scores`` holds region dicts of :func:`t2s.eval.vod_protocol.evaluate_vod` (with their
    ``num_gt`` and ``max_3d_R11`` / ``max_3d_R40``); every line contains "capped".
    """
    out = []
    for reg in regions:
        res = scores.get(reg)
        if not isinstance(res, dict):
            continue
        names = [c for c in (classes or CLASSES) if isinstance(res.get(c), dict)
                 and "num_gt" in res[c]]
        low = [c for c in names if res[c]["num_gt"] < UNCAPPED_GT]
        for c in low:
            r = res[c]
            n = r["num_gt"]
            cap = f"3D AP capped at {r['max_3d_R11']:.2f} R11 / {r['max_3d_R40']:.2f} R40"
            if n == 0:
                out.append(f"{reg} {c}: 0 valid ground-truth boxes: {cap} (no detection can "
                           f"count)")
                continue
            out.append(f"{reg} {c}: {n} valid ground-truth box{'es' * (n != 1)}, fewer than "
                       f"{UNCAPPED_GT}: {cap} even for a perfect detector (the protocol's "
                       f"{UNCAPPED_GT} score thresholds run out; more frames lift the cap)")
        if low and "max_mAP_3d_R11" in res:
            out.append(f"{reg} mAP capped at {res['max_mAP_3d_R11']:.2f} R11 / "
                       f"{res['max_mAP_3d_R40']:.2f} R40 by the classes above")
    return out
