"""The TSFormer fixes, paired by seed at the old protocol: ``benchmarks/results/fixes.json``.

Each arm trains at the claims protocol (benchmarks/claims.py: the claims root, lite, 800
steps, cosine, heatmap queries, one thread; evaluated on val) twice per seed: ``before``
with the three options at the values of the code before the fixes, ``after`` with the new
defaults. The intervention is exactly the three options; both sides of a pair run at one
revision on one machine::

    before: train.loss.giou_yaw=free model.box_init=zero model.modality_norm=none
    after:  (the defaults: detach, unit_cos, layer)

The results file (written atomically after every run; a run already in it is skipped, so an
interrupted experiment resumes where it stopped)::

    {"protocol": {...claims protocol..., "before": "...", "revision": "...", "cpu": "..."},
     "arms": {"TSFormer@R5": {"seeds": [0, 1, 2], "before": [EAA mAP per seed],
                              "after": [...], "EAA_mAOS_before": [...],
                              "EAA_mAOS_after": [...], "Car_AP_before": [...], ...,
                              "gates_after": {"camera": g, "lidar": g, "radar": g}}},
     "runs": {"TSFormer@R5/after/seed0": {claims.py's record}},
     "goals": [...]}

Run (the claims root: ``python -m t2s synth data/claims_synth --frames 2000 --seed 0
--image-scale 0.25``)::

    .venv/bin/python benchmarks/fixes.py --root data/claims_synth --out runs/fixes \\
        --arms TSFormer@R5 TSFormer@L+R5 TSFormer@C+L+R5 FUTR3D@C+L+R5 --seeds 0 1 2 --jobs 2

Two more sides, each for one arm: ``text_fpn`` (TSFormer@R5 with the baselines' text
injection, ``model.text_fpn=cross_attention``) and ``topk_warmup`` (TSFormer@C+L+R5 with
SPMA's dense softmax for the first 200 steps, ``model.topk_warmup_steps=200``), each against
``after``. ``--report`` prints the table from the file. An arm whose ``before`` runs are not (yet) made
here may take them from the first runs of ``benchmarks/results/claims.json`` with
``--before-from-claims`` (marked ``"before_source": "claims.json"``: another revision, so
such a pair is not an intervention at one revision).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from t2s.io import atomic_write_json  # noqa: E402

_spec = importlib.util.spec_from_file_location("claims", REPO / "benchmarks" / "claims.py")
claims = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(claims)

RESULTS = REPO / "benchmarks" / "results" / "fixes.json"
BEFORE = ["train.loss.giou_yaw=free", "model.box_init=zero", "model.modality_norm=none"]
ARMS = ("TSFormer@R5", "TSFormer@L+R5", "TSFormer@C+L+R5", "FUTR3D@C+L+R5")
SIDES = ("before", "after")
# one more side, TSFormer@R5 only: the fixed model with the baselines' text injection into its
# sensor maps (model.text_fpn=cross_attention), what the paper's design leaves out
EXTRA_SIDES = {"text_fpn": ["model.text_fpn=cross_attention"],
               # TSFormer@C+L+R5 only: the fixed model with SPMA's dense softmax for the first
               # 200 steps, so that Top-K cannot shut a modality out before its branch learns
               "topk_warmup": ["model.topk_warmup_steps=200"]}
EXTRA_ARMS = {"text_fpn": "TSFormer@R5", "topk_warmup": "TSFormer@C+L+R5"}
_lock = threading.Lock()


def revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "t2s", "configs"],
                               cwd=REPO, capture_output=True, text=True).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except OSError:
        return "unknown"


def claims_args(a, side: str):
    """claims.py's arguments for one side of the experiment."""
    argv = ["--root", str(a.root), "--steps", str(a.steps), "--out", str(Path(a.out) / side),
            "--threads", str(a.threads), "--seeds", *map(str, a.seeds)]
    for o in (BEFORE if side == "before" else EXTRA_SIDES.get(side, [])):
        argv += ["--override", o]
    return claims.parse_args(argv)


def load(path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    return {"protocol": {}, "arms": {}, "runs": {}}


def summarise(res: dict, arms, seeds, claims_file: Path | None) -> None:
    """The per-arm lists (seed order) and the goals, from the runs."""
    first = json.loads(claims_file.read_text()) if claims_file and claims_file.exists() else None
    # every seed that has a run, not only this call's: a call for one seed keeps the others
    seeds = sorted(set(seeds) | {int(k.rsplit("seed", 1)[1]) for k in res.get("runs", {})})
    out = {}
    for arm in arms:
        e = {"seeds": list(seeds)}
        for side in SIDES:
            runs = [res["runs"].get(f"{arm}/{side}/seed{s}") for s in seeds]
            e[side] = [r["EAA_mAP"] if r else None for r in runs]
            e[f"EAA_mAOS_{side}"] = [r["EAA_mAOS"] if r else None for r in runs]
            e[f"Car_AP_{side}"] = [r["EAA_per_class"]["Car"] if r else None for r in runs]
            gates = [((r.get("gates_by_cue") or {}).get("all")) for r in runs if r]
            if gates and all(gates):
                e[f"gates_{side}"] = {m: float(np.mean([g[m] for g in gates])) for m in gates[0]}
        for side in EXTRA_SIDES:
            runs = [res["runs"].get(f"{arm}/{side}/seed{s}") for s in seeds]
            if any(runs):
                e[side] = [r["EAA_mAP"] if r else None for r in runs]
                e[f"EAA_mAOS_{side}"] = [r["EAA_mAOS"] if r else None for r in runs]
                gates = [((r.get("gates_by_cue") or {}).get("all")) for r in runs if r]
                if gates and all(gates):
                    e[f"gates_{side}"] = {m: float(np.mean([g[m] for g in gates]))
                                          for m in gates[0]}
        if first and all(v is None for v in e["before"]):
            src = first["arms"].get(arm if arm in first["arms"] else claims.ALIASES.get(arm, arm))
            if src:
                by_seed = dict(zip(src["seeds"], src["EAA_mAP"]))
                e["before"] = [by_seed.get(s) for s in seeds]
                e["before_source"] = "claims.json (first runs, an earlier revision)"
        out[arm] = e
    res["arms"] = out
    res["goals"] = goals(out)


def _ratio(aos, ap):
    vals = [o / p for o, p in zip(aos, ap) if o is not None and p]
    return float(np.mean(vals)) if vals else None


def goals(arms: dict) -> list:
    g = []
    r5 = arms.get("TSFormer@R5")
    if r5:
        pairs = [(b, a) for b, a in zip(r5["before"], r5["after"]) if b is not None and a is not None]
        g.append({"goal": "TSFormer@R5 better on every seed", "value": [round(a - b, 2) for b, a in pairs],
                  "met": (all(a > b for b, a in pairs) if len(pairs) == len(r5["seeds"]) else None)})
        ratio = _ratio(r5["EAA_mAOS_after"], r5["after"])
        g.append({"goal": "TSFormer@R5 mAOS / mAP >= 0.8 after", "value": ratio,
                  "met": None if ratio is None else ratio >= 0.8})
    full, lr = arms.get("TSFormer@C+L+R5"), arms.get("TSFormer@L+R5")
    if full and lr:
        fa = [v for v in full["after"] if v is not None]
        la = [v for v in lr["after"] if v is not None]
        done = len(fa) == len(full["seeds"]) and len(la) == len(lr["seeds"])
        g.append({"goal": "C+L+R5 mean no lower than L+R5 (after)",
                  "value": [float(np.mean(fa)) if fa else None, float(np.mean(la)) if la else None],
                  "met": (np.mean(fa) >= np.mean(la)) if done else None})
    if full and full.get("gates_after"):
        lid = full["gates_after"].get("lidar")
        g.append({"goal": "C+L+R5 LiDAR gate >= 0.2 (after)", "value": lid,
                  "met": None if lid is None else lid >= 0.2})
    for x in g:
        if isinstance(x["met"], np.bool_):
            x["met"] = bool(x["met"])
    return g


def run_one(arm, side, seed, a, res, path):
    # the main table's TSFormer / FUTR3D rows at C+L+R5 and L+R5 are claims arms by other names
    rec = claims.train_and_evaluate(claims.ALIASES.get(arm, arm), seed, claims_args(a, side))
    with _lock:
        fresh = load(path)
        fresh.setdefault("runs", {})[f"{arm}/{side}/seed{seed}"] = rec
        fresh["protocol"] = res["protocol"]
        summarise(fresh, a.arms, a.seeds, a.claims)
        atomic_write_json(path, fresh)
        res.update(fresh)
    print(f"{arm} {side} seed {seed}: EAA mAP {rec['EAA_mAP']:.1f}, mAOS {rec['EAA_mAOS']:.1f}",
          flush=True)


def markdown(res: dict) -> str:
    def cell(v):
        vals = [x for x in v if x is not None]
        return " / ".join("-" if x is None else f"{x:.1f}" for x in v) + \
            (f" (mean {np.mean(vals):.1f})" if vals else "")
    lines = ["| arm | EAA mAP before | EAA mAP after | EAA mAOS after | Car AP before -> after |",
             "|---|---|---|---|---|"]
    for arm, e in res["arms"].items():
        car = " / ".join(f"{'-' if b is None else f'{b:.1f}'} -> {'-' if x is None else f'{x:.1f}'}"
                         for b, x in zip(e["Car_AP_before"], e["Car_AP_after"]))
        mark = " *" if e.get("before_source") else ""
        lines.append(f"| {arm} | {cell(e['before'])}{mark} | {cell(e['after'])} | "
                     f"{cell(e['EAA_mAOS_after'])} | {car} |")
    for arm, e in res["arms"].items():
        for side in EXTRA_SIDES:
            if e.get(side):
                lines.append(f"\n{arm} with {' '.join(EXTRA_SIDES[side])}: EAA mAP {cell(e[side])}"
                             f" against after {cell(e['after'])}")
    for arm, e in res["arms"].items():
        for side in (*SIDES, *EXTRA_SIDES):
            if e.get(f"gates_{side}"):
                g = ", ".join(f"{m} {v:.2f}" for m, v in e[f"gates_{side}"].items())
                lines.append(f"\n{arm} mean last-layer SPMA gates ({side}): {g}")
    if any(e.get("before_source") for e in res["arms"].values()):
        lines.append("\n\\* before from claims.json's first runs (an earlier revision)")
    lines.append("")
    for g in res.get("goals", []):
        lines.append(f"- {g['goal']}: {g['value']} -> {g['met']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=REPO / "data" / "claims_synth")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "fixes")
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    p.add_argument("--sides", nargs="+", default=list(SIDES), choices=[*SIDES, *EXTRA_SIDES])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--claims", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--before-from-claims", action="store_true",
                   help="arms without before runs take claims.json's first runs")
    p.add_argument("--report", action="store_true")
    p.add_argument("--summarise", action="store_true",
                   help="recompute the per-arm lists and goals of --results for --arms and "
                        "--seeds from its runs (nothing trains), then print the table")
    a = p.parse_args(argv)
    a.claims = REPO / "benchmarks" / "results" / "claims.json" if a.before_from_claims else None
    res = load(a.results)
    if a.report:
        print(markdown(res))
        return 0
    if a.summarise:
        summarise(res, a.arms, a.seeds, a.claims)
        atomic_write_json(a.results, res)
        print(markdown(res))
        return 0
    if not (a.root / "lidar" / "ImageSets").is_dir():
        print(f"error: {a.root}: not a synthetic root (make it with python -m t2s synth "
              f"{a.root} --frames 2000 --seed 0 --image-scale 0.25)", file=sys.stderr)
        return 2
    proto = {"steps": a.steps, "preset": "lite", "root": claims._rel(a.root),
             "protocol": "benchmarks/claims.py shared overrides, val split",
             "before": " ".join(BEFORE), "after": "the defaults", "revision": revision(),
             "cpu": claims.cpu_name(), "threads": a.threads}
    if res.get("protocol") and any(res["protocol"].get(k) != proto[k] for k in ("steps", "root", "before")):
        print(f"error: {a.results} holds another protocol; pass another --results", file=sys.stderr)
        return 2
    res["protocol"] = {**proto, "revisions": sorted(set(res.get("protocol", {}).get("revisions", [])) | {proto["revision"]})}
    # seed-major: every arm gets its first seed before any gets its second (a partial
    # experiment still has a pair of every arm)
    todo = [(arm, side, s) for s in a.seeds for arm in a.arms for side in a.sides
            if f"{arm}/{side}/seed{s}" not in res.get("runs", {})
            and EXTRA_ARMS.get(side, arm) == arm]
    print(f"{len(todo)} runs to make: " + ", ".join(f"{x[0]} {x[1]} {x[2]}" for x in todo), flush=True)
    with ThreadPoolExecutor(max(1, a.jobs)) as pool:
        for f in [pool.submit(run_one, arm, side, s, a, res, a.results) for arm, side, s in todo]:
            f.result()
    res = load(a.results)
    summarise(res, a.arms, a.seeds, a.claims)
    atomic_write_json(a.results, res)
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
