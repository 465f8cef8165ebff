"""Plain-language notes for evaluation reports: facts that make the numbers read differently.

:func:`prediction_notes` says when no predicted box passed the score threshold (every AP is
then 0 by construction, not by a bad model ranking), so the report, its JSON and the printed
summary say so instead of showing a table of zeros.
"""
from __future__ import annotations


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
