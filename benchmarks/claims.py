"""The paper's claims tested with seeds and 95 % intervals (issue 11): arms x seeds at one
step budget on the synthetic benchmark, the paired differences by seed.

Arms, each a string of config overrides on the preset (``ARMS``); every arm also gets the
shared ones (``shared_overrides``): the step budget ``train.max_steps`` with no time budget,
the cosine schedule that decays to that budget, the seed, and one query initialisation
(``model.query_init``, ``--query-init``) for all of them:

    tsformer   LRPS + SPMA on C+L+R5; the global text enters the initial queries (LRPS's)
    mafs_sum   the FUTR3D-style baseline: MAFS + sum; the text reaches it through the
               cross-attention on its FPN maps (model.text_fpn), not into the queries
    lrps_sum   LRPS + sum
    mafs_spma  MAFS + SPMA, text as for mafs_sum
    text_free  tsformer with the text encoder ``none`` (the prompt cannot reach the model)
    L, L+R5    tsformer on those sensors
    C+L+R5     the sensor series' full set: the configuration of ``tsformer``, so its runs
               are recorded under both names (``ALIASES``)

With ``--camera`` the camera comparison of issue 17 comes after them (``CAMERA_ARMS``):

    C               tsformer on the camera alone, the preset's ImageNet-pretrained camera;
                    learned queries (the heatmap initialisation needs a BEV map)
    C_scratch       the same camera with no weights and nothing frozen
    C+L+R5_scratch  tsformer with that camera (C+L+R5 pretrained is ``tsformer``)

written to ``--camera-results`` (benchmarks/results/camera.json): per camera the ``C`` and
``C+L+R5`` EAA mAP per seed, ``colour_Acc@0.25`` (C+L+R5's Acc@0.25 on the prompts that need
the camera), the steps per second, the pairs ``C - C_scratch``, ``C+L+R5 - C+L+R5_scratch``,
``C+L+R5 - L+R5`` and ``C+L+R5_scratch - L+R5`` and the issue's two goals.

With ``--main-table`` the paper's main table comes last (issue 16, ``MAIN_ARMS``, named
"System@sensors" as in its table): TSFormer on R5 and C+R5, CenterPoint and T-RadarNet (R5),
BEVFormer and Mono3DVG-TR (C), FUTR3D and BEVFusion (C+R5), TPCNet (L, L+R5) and TSP3D (L),
each baseline
from its preset in configs/baselines/ (``ARM_PRESETS``) with the shared overrides; TSFormer
on C, L, L+R5, C+L+R5 and FUTR3D on C+L+R5 are the runs of ``C``, ``L``, ``L+R5``,
``tsformer`` and ``mafs_sum``. Written to ``--main-table-results``
(benchmarks/results/main_table.json): ``{system: {sensors: {"EAA_mAP": [per seed], "DCA_mAP",
"EAA_mAOS", "seeds"}}}``, TSFormer's paired difference to each row's strongest baseline, the
paper's numbers (``PAPER_MAIN``) and the goals. Ges3ViG is not built.

With ``--rerun`` the selected (arm, seed) runs that are already recorded train once more,
into ``OUT/rerun/<arm>/seed<S>`` and the reruns' file ``--reruns``
(benchmarks/results/claims_reruns.json, the same layout); the first records stay as they
are and every claim and paired difference is still computed from them. A rerun fills what a
first run did not record: the main table takes a missing EAA mAOS from the rerun of the same
arm and seed (``"EAA_mAOS_from"`` says which seeds: ``"run"`` or ``"rerun"``) and lists each
rerun's EAA mAP beside the first run's, with their paired difference (``"reruns"``), since
a rerun on another machine or code version need not reproduce the first run's numbers.

Each (arm, seed) trains with ``python -m t2s train`` into ``OUT/<arm>/seed<S>`` and is
evaluated on the val split (``python -m t2s evaluate``); its numbers are written into the
results file at once (atomically), so a partial run is readable and a rerun skips every run
already there.  A run folder that holds a checkpoint of the same run (``claims_run.json``)
is resumed; one of another run is refused.  Several commands may share one results file
(e.g. one per row of the main table, run side by side): each merges its records into the
file under a lock, and skips a run that another is training or has recorded.  The results
file holds::

    {"protocol": {"steps": N, "seeds": [...], "val_frames": N, "preset", "root",
                  "query_init", "shared": "overrides of every arm", "configs": {arm: "..."},
                  "machine": {...}, "wall_s": training seconds of the runs so far,
                  "num_gt": {"EAA": {"Car": n, "Pedestrian": n, "Cyclist": n}, "DCA": {...}},
                  "capped": [...]},
     "arms": {"tsformer": {"seeds": [...], "EAA_mAP": [one value per seed], "DCA_mAP": [...],
                           "Acc@0.25": [...], "EAA_mAP_needs_R": [...], "Acc@0.25_needs_R": [...],
                           "steps": N, "train_time_s": [...], "config": "..."}, ...},
     "paired": {"tsformer - mafs_sum": {"mean": d, "ci95": [lo, hi], "sd", "n", "seeds",
                                        "verdict"}, ...},                    (EAA mAP)
     "paired_needs_radar": {...},            (the same pairs, EAA mAP on prompts needing radar)
     "paired_metrics": {metric: {pair: {...}}},        (every metric above)
     "goals": [{"goal": "...", "value": ..., "met": true | false | null}],
     "runs": {"tsformer/seed0": {... one run ...}}}

Pairs (``PAIRS``): ``tsformer - mafs_sum``, ``lrps_sum - mafs_sum``, ``mafs_spma - mafs_sum``,
``L+R5 - L``, ``C+L+R5 - L+R5``, and ``tsformer - mafs_spma`` (LRPS against MAFS, both with
SPMA) and ``tsformer - text_free`` (what the text adds); differences and intervals from
t2s.eval.compare (paired by seed; a difference is *separated* only when its interval
excludes 0).

The run (at least 3 seeds, on a root whose val split is not capped: ``python -m t2s info ROOT``
says so, see benchmarks/RESULTS.md "Split sizes"; the step budget and why: RESULTS.md "The
paper's claims"; two runs at once of one thread each, the sweep's measured best on 2 cores):

    .venv/bin/python -m t2s synth data/claims_synth --frames 2000 --seed 0 --image-scale 0.25
    .venv/bin/python benchmarks/claims.py --root data/claims_synth --steps 800 --seeds 0 1 2 \\
        --camera --out runs/claims --jobs 2 --threads 1

The tables of benchmarks/RESULTS.md, from the results files as they stand (partial runs too):

    .venv/bin/python benchmarks/claims.py --report [benchmarks/results/claims.json [camera.json]]

The check at a tiny size (the tiny preset, two seeds, a few steps, a small root):

    .venv/bin/python -m t2s synth runs/data/claims-smoke --frames 40 --seed 0 --image-scale 0.1 \\
        --frames-per-scene 2
    .venv/bin/python benchmarks/claims.py --preset tiny --root runs/data/claims-smoke --steps 3 \\
        --seeds 0 1 --out runs/claims-smoke --results runs/claims-smoke/claims.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import fcntl
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from t2s.data.stats import valid_boxes  # noqa: E402
from t2s.eval import compare  # noqa: E402
from t2s.io import atomic_write_json  # noqa: E402

# the baselines' text: through the cross-attention on their FPN maps, none into the queries
BASELINE_TEXT = "model.text_queries=false model.text_fpn=cross_attention"
ARMS = {
    "tsformer": "model.sampler=lrps model.fusion=spma model.sensors=C+L+R5 "
                "model.text_queries=true model.text_fpn=none",
    "mafs_sum": f"model.sampler=mafs model.fusion=sum model.sensors=C+L+R5 {BASELINE_TEXT}",
    "lrps_sum": "model.sampler=lrps model.fusion=sum model.sensors=C+L+R5 "
                "model.text_queries=true model.text_fpn=none",
    "mafs_spma": f"model.sampler=mafs model.fusion=spma model.sensors=C+L+R5 {BASELINE_TEXT}",
    "text_free": "model.sampler=lrps model.fusion=spma model.sensors=C+L+R5 "
                 "model.text_queries=true model.text_fpn=none model.text_encoder=none",
    "L": "model.sampler=lrps model.fusion=spma model.sensors=L "
         "model.text_queries=true model.text_fpn=none",
    "L+R5": "model.sampler=lrps model.fusion=spma model.sensors=L+R5 "
            "model.text_queries=true model.text_fpn=none",
}
ALIASES = {"C+L+R5": "tsformer"}
ARM_NAMES = [*ARMS, *ALIASES]
# issue 17: the camera with its ImageNet weights (the preset's) against one trained from
# scratch (no weights, nothing frozen); C alone has no BEV map for the heatmap queries, so
# its queries are learned (both C arms alike); C+L+R5 pretrained is ``tsformer``
SCRATCH = "model.camera_pretrained=none model.camera_frozen_stages=-1"
CAMERA_ARMS = {
    "C": "model.sampler=lrps model.fusion=spma model.sensors=C "
         "model.text_queries=true model.text_fpn=none model.query_init=learned",
    "C_scratch": "model.sampler=lrps model.fusion=spma model.sensors=C "
                 f"model.text_queries=true model.text_fpn=none model.query_init=learned {SCRATCH}",
    "C+L+R5_scratch": "model.sampler=lrps model.fusion=spma model.sensors=C+L+R5 "
                      f"model.text_queries=true model.text_fpn=none {SCRATCH}",
}
ARMS.update(CAMERA_ARMS)
CLAIM_ARMS = [a for a in ARM_NAMES if a not in CAMERA_ARMS]
ARM_NAMES = [*ARM_NAMES, *CAMERA_ARMS]

# issue 16: the paper's main table, "System@sensors" (systems named as in its table). A
# baseline trains from its preset (configs/baselines/, base lite) with the shared overrides;
# TSFormer rows that other arms already train are aliases of them. Ges3ViG (L) is not
# built.
TSFORMER = "model.sampler=lrps model.fusion=spma model.text_queries=true model.text_fpn=none"
MAIN_ARMS = {
    "TSFormer@R5": f"{TSFORMER} model.sensors=R5",
    "CenterPoint@R5": "",
    "T-RadarNet@R5": "",
    "BEVFormer@C": "",
    "Mono3DVG-TR@C": "",
    "TSFormer@C+R5": f"{TSFORMER} model.sensors=C+R5",
    "FUTR3D@C+R5": "model.sensors=C+R5",
    "BEVFusion@C+R5": "",
    "TPCNet@L": "",
    "TPCNet@L+R5": "",
    "TSP3D@L": "",
}
ARM_PRESETS = {"CenterPoint@R5": "configs/baselines/centerpoint.yaml",
               "T-RadarNet@R5": "configs/baselines/tradarnet.yaml",
               "BEVFormer@C": "configs/baselines/bevformer.yaml",
               "Mono3DVG-TR@C": "configs/baselines/mono3dvg.yaml",
               "FUTR3D@C+R5": "configs/baselines/futr3d.yaml",
               "BEVFusion@C+R5": "configs/baselines/bevfusion.yaml",
               "TPCNet@L": "configs/baselines/tpcnet_l.yaml",
               "TPCNet@L+R5": "configs/baselines/tpcnet.yaml",
               "TSP3D@L": "configs/baselines/tsp3d.yaml"}
MAIN_ALIASES = {"TSFormer@C": "C", "TSFormer@L": "L", "TSFormer@L+R5": "L+R5",
                "TSFormer@C+L+R5": "tsformer", "FUTR3D@C+L+R5": "mafs_sum"}
ARMS.update(MAIN_ARMS)
ALIASES.update(MAIN_ALIASES)
MAIN_ROWS = ("R5", "C", "C+R5", "L", "L+R5", "C+L+R5")
MAIN_NAMES = [f"{s}@{row}" for row in MAIN_ROWS
              for s in ("TSFormer", "CenterPoint", "T-RadarNet", "BEVFormer", "Mono3DVG-TR",
                        "FUTR3D", "BEVFusion", "TPCNet", "TSP3D")
              if f"{s}@{row}" in MAIN_ARMS or f"{s}@{row}" in MAIN_ALIASES]
ARM_NAMES = [*ARM_NAMES, *(a for a in MAIN_NAMES if a not in ARM_NAMES)]
# the paper's main table (Talk2Sensors, its Table of overall performances): EAA mAP, EAA mAOS,
# DCA mAP (%), per system and sensor set, for RESULTS.md's side-by-side
PAPER_MAIN = {
    "CenterPoint@R5": (0.137, 0.009, 0.223), "T-RadarNet@R5": (0.263, 0.103, 0.524),
    "TSFormer@R5": (1.463, 1.217, 1.635), "BEVFormer@C": (7.228, 5.196, 9.994),
    "Mono3DVG-TR@C": (5.008, 4.143, 6.468), "TSFormer@C": (10.100, 20.322, 16.335),
    "FUTR3D@C+R5": (7.623, 5.032, 10.669), "BEVFusion@C+R5": (11.601, 8.934, 15.794),
    "TSFormer@C+R5": (13.141, 18.460, 18.292), "Ges3ViG@L": (41.926, 38.869, 57.040),
    "TSP3D@L": (41.231, 38.897, 56.306), "TPCNet@L": (42.180, 37.762, 56.407),
    "TSFormer@L": (46.182, 40.412, 59.768), "TPCNet@L+R5": (44.469, 42.036, 59.064),
    "TSFormer@L+R5": (48.275, 41.044, 63.428), "FUTR3D@C+L+R5": (42.949, 39.017, 58.878),
    "TSFormer@C+L+R5": (51.000, 48.437, 66.499)}
NOT_BUILT = ("Ges3ViG@L",)
# the five pairs, then two more: LRPS against MAFS with SPMA on both, and what the
# text adds to TSFormer (the same model without a text encoder)
PAIRS = [("tsformer", "mafs_sum"), ("lrps_sum", "mafs_sum"), ("mafs_spma", "mafs_sum"),
         ("L+R5", "L"), ("C+L+R5", "L+R5"), ("tsformer", "mafs_spma"), ("tsformer", "text_free")]
METRICS = ("EAA_mAP", "DCA_mAP", "Acc@0.25", "EAA_mAP_needs_R", "Acc@0.25_needs_R",
           "EAA_mAP_no_R", "Acc@0.25_no_R", "EAA_mAP_needs_C", "Acc@0.25_needs_C", "EAA_mAOS",
           "DCA_mAOS")
# the camera comparison's pairs (paired by seed): weights against none, and what the camera
# adds over L+R5 on the prompts that need it (the synthetic benchmark's colour prompts)
CAMERA_PAIRS = [("C", "C_scratch"), ("C+L+R5", "C+L+R5_scratch"), ("C+L+R5", "L+R5"),
                ("C+L+R5_scratch", "L+R5")]
CLASSES = ("Car", "Pedestrian", "Cyclist")
_lock = threading.Lock()


# -- one run ------------------------------------------------------------------------------------
def shared_overrides(args) -> list[str]:
    """What every arm shares and what its numbers depend on: the step budget and the
    schedule that decays to it, the query initialisation, no evaluation while training
    (the root and the seed come with each run)."""
    return [f"train.max_steps={args.steps}", "train.time_budget_s=0", "train.scheduler=cosine",
            f"train.warmup_steps={args.warmup_steps}", f"model.query_init={args.query_init}",
            "train.eval_every=0", "train.eval_every_s=0", "train.eval_at_end=false",
            *args.override]


def arm_overrides(arm: str, args) -> list[str]:
    """The shared overrides, then the arm's (an arm may set its own query initialisation:
    the C arms), then ``--override`` (last: it wins)."""
    shared = shared_overrides(args)
    own = len(shared) - len(args.override)
    return [*shared[:own], *shlex.split(ARMS[arm]), *shared[own:]]


def preset_of(arm: str, args) -> str:
    """The config a run starts from: a baseline's own preset (``ARM_PRESETS``, based on lite),
    else ``--preset``."""
    return ARM_PRESETS.get(arm, args.preset)


def run_overrides(arm: str, seed: int, args) -> list[str]:
    """The train command's overrides of one run: the arm's and the shared ones, the root and
    the seed, then how it runs (threads, device, checkpoints: these may change on a resume)."""
    return [*arm_overrides(arm, args), f"data.root={args.root}",
            f"train.seed={seed}", f"train.num_threads={args.threads}",
            f"train.device={args.device}", f"train.ckpt_every={args.ckpt_every}"]


def run_spec(arm: str, seed: int, args) -> dict:
    """What identifies a run (its folder is resumed only for the same spec)."""
    return {"preset": preset_of(arm, args), "arm": arm, "seed": seed, "root": _rel(args.root),
            "overrides": arm_overrides(arm, args)}


def _env(threads: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def _log(path: Path) -> list:
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def train_and_evaluate(arm: str, seed: int, args) -> dict:
    """Train (or resume) one run and evaluate it on the val split -> its record."""
    run_dir = Path(args.out) / arm / f"seed{seed}"
    spec = run_spec(arm, seed, args)
    marker = run_dir / "claims_run.json"
    resume = (run_dir / "checkpoint").exists()
    if resume and (not marker.exists() or json.loads(marker.read_text()) != spec):
        raise SystemExit(f"error: {run_dir}: holds a checkpoint of another run (no or a "
                         f"different {marker.name}); delete the folder or pass another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(marker, spec)
    env = _env(args.threads)
    train_cmd = [sys.executable, "-m", "t2s", "train", "--config", preset_of(arm, args), "--out",
                 str(run_dir), "--exist-ok", "--no-progress", *(["--resume"] if resume else []),
                 *run_overrides(arm, seed, args)]
    t0 = time.time()
    _call(train_cmd, env, run_dir / "train.out")
    train_wall = time.time() - t0
    device = "cuda" if args.device == "cuda" else "cpu"
    eval_cmd = [sys.executable, "-m", "t2s", "evaluate", str(run_dir / "checkpoint"),
                "--split", "val", "--out", str(run_dir / "eval_val"), "--device", device]
    t1 = time.time()
    _call(eval_cmd, env, run_dir / "evaluate.out")
    return record(run_dir, {"train_process": round(train_wall, 1),
                            "evaluate": round(time.time() - t1, 1)})


def _call(cmd: list, env: dict, out_file: Path) -> None:
    print("+", " ".join(shlex.quote(c) for c in cmd), flush=True)
    with open(out_file, "w") as f:
        proc = subprocess.run(cmd, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT)
    if proc.returncode:
        tail = out_file.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"{cmd[3]} exited with {proc.returncode} ({out_file}): {tail[0]}")


def cpu_name() -> str | None:
    """The CPU model of this machine (Linux's /proc/cpuinfo; else what platform says, or None).

    Kept in every run's record: runs of one experiment may come from different sessions on
    different machines, and their step rates compare only within one CPU model."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def record(run_dir: Path, walls: dict | None = None) -> dict:
    """A run's entry: the val report's numbers, the steps and the training time."""
    report = json.loads((run_dir / "eval_val" / "report.json").read_text())
    log = _log(run_dir / "log.jsonl")
    end = next((r for r in reversed(log) if r.get("event") == "end"), {})
    sensor = (report.get("breakdown") or {}).get("sensor") or {}

    def group(name, key):
        v = (sensor.get(name) or {}).get(key)
        return float(v) if v is not None else None
    return {
        "EAA_mAP": report["EAA"]["mAP_3d_R11"], "DCA_mAP": report["DCA"]["mAP_3d_R11"],
        "Acc@0.25": report["grounding"]["Acc@0.25"],
        "EAA_mAP_needs_R": group("needs R", "EAA_mAP_3d_R11"),
        "Acc@0.25_needs_R": group("needs R", "Acc@0.25"),
        "EAA_mAP_no_R": group("no R", "EAA_mAP_3d_R11"),
        "Acc@0.25_no_R": group("no R", "Acc@0.25"),
        "EAA_mAP_needs_C": group("needs C", "EAA_mAP_3d_R11"),
        "Acc@0.25_needs_C": group("needs C", "Acc@0.25"),
        "EAA_mAOS": report["EAA"].get("mAOS_R11"), "DCA_mAOS": report["DCA"].get("mAOS_R11"),
        "EAA_per_class": {c: report["EAA"][c]["3d_R11"] for c in CLASSES},
        "gates_by_cue": report.get("gates_by_cue"),
        "steps": end.get("step"), "train_time_s": end.get("train_time_s"),
        "val_frames": report["frames"], "wall_s": walls or {}, "cpu": cpu_name(),
        "run_dir": _rel(run_dir),
    }


def _rel(path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(path)


# -- the results file ---------------------------------------------------------------------------
def run_key(arm: str, seed: int) -> str:
    return f"{arm}/seed{seed}"


# what a results file's runs share: a file of other values is refused, reruns of others ignored
PROTOCOL_KEYS = ("steps", "preset", "query_init", "shared", "root")


def load_results(path: Path, protocol: dict) -> dict:
    """The results so far (a new file: nothing); one of another protocol is refused."""
    if not path.exists():
        return {"protocol": protocol, "arms": {}, "paired": {}, "runs": {}}
    results = json.loads(path.read_text())
    old = results.get("protocol", {})
    for key in PROTOCOL_KEYS:
        if old.get(key) != protocol.get(key):
            raise SystemExit(f"error: {path}: holds runs with {key} {old.get(key)!r}, not "
                             f"{protocol.get(key)!r}; pass another --results")
    results["protocol"] = {**old, **protocol, "seeds": sorted(set(old.get("seeds", []))
                                                              | set(protocol["seeds"]))}
    results.setdefault("runs", {})
    return results


def arms_table(results: dict, args=None) -> dict:
    """``arms`` of the results file from its runs: per arm, one value per finished seed."""
    arms = {}
    for name in ARM_NAMES:
        arm = ALIASES.get(name, name)
        seeds = sorted(int(k.split("seed")[-1]) for k in results["runs"]
                       if k.split("/")[0] == arm)
        if not seeds:
            continue
        runs = [results["runs"][run_key(arm, s)] for s in seeds]
        entry = {"seeds": seeds}
        for m in METRICS:
            entry[m] = [r.get(m) for r in runs]
        entry["train_time_s"] = [r.get("train_time_s") for r in runs]
        entry["steps"] = results["protocol"]["steps"]
        entry["config"] = " ".join([results["protocol"].get("configs", {}).get(arm, ARMS[arm]),
                                    results["protocol"].get("shared", "")]).strip()
        if name in ALIASES:
            entry["alias_of"] = arm
        arms[name] = entry
    return arms


def paired(arms: dict, metric: str, pairs=None) -> dict:
    """``{"A - B": {"mean", "ci95", "sd", "n", "seeds", "verdict", "note"}}`` of ``pairs``
    (default PAIRS)."""
    table = {a: {"seed": v["seeds"], metric: v[metric]} for a, v in arms.items()
             if all(x is not None for x in v.get(metric, [None]))}
    out = {}
    for a, b in pairs or PAIRS:
        if a not in table or b not in table:
            continue
        try:
            d = compare.paired_difference(table, a, b, metric)
        except ValueError as e:
            out[f"{a} - {b}"] = {"mean": None, "ci95": None, "note": str(e)}
            continue
        out[d["pair"]] = {k: d[k] for k in ("mean", "ci95", "sd", "n", "seeds", "verdict",
                                            "note")}
    return out


def goals(arms: dict, pairs_all: dict) -> list:
    """The issue's goals, each with its value and whether it is met (None: not yet known)."""
    def mean(arm, metric="EAA_mAP"):
        v = arms.get(arm, {}).get(metric)
        return sum(v) / len(v) if v and all(x is not None for x in v) else None

    def ci_above_zero(pair):
        ci = pairs_all["EAA_mAP"].get(pair, {}).get("ci95")
        return None if ci is None else bool(ci[0] > 0)

    series = [mean("L"), mean("L+R5"), mean("C+L+R5")]
    gain = pairs_all.get("EAA_mAP_needs_R", {}).get("L+R5 - L", {}).get("mean")
    gain_no = pairs_all.get("EAA_mAP_no_R", {}).get("L+R5 - L", {}).get("mean")
    return [
        {"goal": "tsformer - mafs_sum: 95 % interval above 0 (EAA mAP)",
         "value": pairs_all["EAA_mAP"].get("tsformer - mafs_sum", {}).get("ci95"),
         "met": ci_above_zero("tsformer - mafs_sum")},
        {"goal": "text_free mean EAA mAP <= 2", "value": mean("text_free"),
         "met": None if mean("text_free") is None else mean("text_free") <= 2},
        {"goal": "means L <= L+R5 <= C+L+R5 (EAA mAP)", "value": series,
         "met": None if None in series else series[0] <= series[1] <= series[2]},
        {"goal": "radar's gain (L+R5 - L) larger on prompts that need radar than on the others",
         "value": [gain, gain_no],
         "met": None if gain is None or gain_no is None else gain > gain_no},
    ]


def summarise(results: dict) -> dict:
    """Arms, paired differences and goals recomputed from the runs."""
    arms = arms_table(results)
    pairs_all = {m: paired(arms, m) for m in METRICS}
    results["arms"] = arms
    results["paired"] = pairs_all["EAA_mAP"]
    results["paired_needs_radar"] = pairs_all["EAA_mAP_needs_R"]
    results["paired_metrics"] = pairs_all
    results["goals"] = goals(arms, pairs_all)
    return results


def _cpu(run: dict) -> str:
    return run.get("cpu") or "CPU not recorded"


def _rates(runs: dict, arm: str) -> list:
    """(CPU model, steps per second) of each of ``arm``'s runs."""
    return [(_cpu(r), r["steps"] / r["train_time_s"]) for k, r in runs.items()
            if k.split("/")[0] == ALIASES.get(arm, arm) and r.get("steps")
            and r.get("train_time_s")]


def _mean_by_cpu(rates: list) -> dict:
    """{CPU model: mean steps per second of the runs on it} from :func:`_rates`."""
    groups = {}
    for cpu, v in rates:
        groups.setdefault(cpu, []).append(v)
    return {cpu: round(sum(v) / len(v), 3) for cpu, v in groups.items()}


def _short_cpu(cpu: str) -> str:
    """``Intel(R) Xeon(R) Processor @ 2.60GHz`` -> ``Intel Xeon``: the CPU's family."""
    if "(R)" not in cpu:  # "AMD EPYC", "CPU not recorded": already short
        return cpu
    words = [w.replace("(R)", "").replace("(TM)", "") for w in cpu.split()]
    return " ".join(w for w in words[:2] if w) or cpu


def _rate_cell(by_cpu: dict, name_cpu: bool = False) -> str:
    """Mean steps/s, per CPU model where the runs ran on more than one (or always)."""
    named = name_cpu or len(by_cpu) > 1
    return " / ".join(f"{v:.2f}" + (f" ({_short_cpu(cpu)})" if named else "")
                      for cpu, v in by_cpu.items()) or "-"


def camera_summary(results: dict) -> dict | None:
    """issue 17's ``camera.json`` from the runs (None without a camera arm): per camera,
    ``C`` and ``C+L+R5`` EAA mAP per seed and ``colour_Acc@0.25`` (C+L+R5's Acc@0.25 on the
    prompts that need the camera), the seeds, the training steps per second; the paired
    differences with their intervals; the goals."""
    arms = results.get("arms") or arms_table(results)
    if not any(a in arms for a in CAMERA_ARMS):
        return None

    def side(c, cl):
        a, b = arms.get(c, {}), arms.get(cl, {})
        rates = {"C": _rates(results["runs"], c), "C+L+R5": _rates(results["runs"], cl)}
        return {"C": a.get("EAA_mAP"), "C_seeds": a.get("seeds"), "C+L+R5": b.get("EAA_mAP"),
                "C+L+R5_seeds": b.get("seeds"), "colour_Acc@0.25": b.get("Acc@0.25_needs_C"),
                "colour_EAA_mAP": b.get("EAA_mAP_needs_C"),
                "steps_per_s": {k: round(sum(v for _, v in r) / len(r), 3) if r else None
                                for k, r in rates.items()},
                "steps_per_s_by_cpu": {k: _mean_by_cpu(r) for k, r in rates.items()}}
    out = {"protocol": {k: results["protocol"].get(k) for k in
                        ("steps", "seeds", "preset", "root", "val_frames", "num_gt",
                         "prompt_blind", "machine")},
           "pretrained": side("C", "C+L+R5"), "scratch": side("C_scratch", "C+L+R5_scratch"),
           "configs": {a: arms[a]["config"] for a in ("C", "C_scratch", "C+L+R5", "C+L+R5_scratch",
                                                       "L+R5") if a in arms},
           "paired": {m: paired(arms, m, CAMERA_PAIRS)
                      for m in ("EAA_mAP", "Acc@0.25_needs_C", "EAA_mAP_needs_C")}}
    c = out["pretrained"]["C"]
    ci = lambda m, p: (out["paired"][m].get(p) or {}).get("ci95")   # noqa: E731
    gain = ci("Acc@0.25_needs_C", "C+L+R5 - L+R5")
    c_ci = compare.describe(c, "C EAA mAP") if c and len(c) >= 2 else None
    out["goals"] = [
        {"goal": "camera-only (C, pretrained) EAA mAP above 0, its 95 % interval excluding 0",
         "value": c_ci, "met": None if c_ci is None else bool(c_ci["ci95"][0] > 0)},
        {"goal": "colour prompts gain from the camera: C+L+R5 - L+R5 Acc@0.25 on prompts "
                 "needing the camera, interval excluding 0",
         "value": gain, "met": None if gain is None else bool(gain[0] > 0)},
    ]
    return out


def main_table_summary(results: dict, reruns: dict | None = None) -> dict | None:
    """issue 16's ``main_table.json`` from the runs (None before any arm only it has):
    ``{system: {sensors: {"EAA_mAP": [per seed], "DCA_mAP", "EAA_mAOS", "seeds"}}}``, and per
    sensor set TSFormer's paired difference to the strongest baseline of that row (the highest
    mean EAA mAP) with its interval, the paper's numbers and the goals.

    ``reruns`` (the ``--rerun`` results file): an EAA mAOS the first run of an arm and seed did
    not record comes from its rerun (``"EAA_mAOS_from"`` per seed), and ``"reruns"`` holds per
    system and row the reruns' EAA mAP beside the first runs' (:func:`rerun_summary`)."""
    arms = results.get("arms") or arms_table(results)
    if not any(a in arms for a in MAIN_ARMS):
        return None
    out = {"protocol": {k: results["protocol"].get(k) for k in
                        ("steps", "seeds", "preset", "root", "val_frames", "num_gt",
                         "prompt_blind", "machine")},
           "paired": {}, "not_built": list(NOT_BUILT),
           "paper": {k: {"EAA_mAP": v[0], "EAA_mAOS": v[1], "DCA_mAP": v[2]}
                     for k, v in PAPER_MAIN.items()},
           "configs": {n: f"--config {ARM_PRESETS.get(ALIASES.get(n, n), results['protocol']['preset'])} "
                          + arms[n]["config"] for n in MAIN_NAMES if n in arms}}
    for name in MAIN_NAMES:
        if name not in arms:
            continue
        system, row = name.split("@")
        a = arms[name]
        aos, source = _aos_with_reruns(ALIASES.get(name, name), a, reruns)
        out.setdefault(system, {})[row] = {     # the layout: {"TSFormer": {"C+L+R5": ...}}
            "EAA_mAP": a["EAA_mAP"], "DCA_mAP": a["DCA_mAP"], "EAA_mAOS": aos,
            "seeds": a["seeds"], **({"EAA_mAOS_from": source} if "rerun" in source else {})}
    again = rerun_summary(results, reruns)
    if again:
        out["reruns"] = again
    mean = lambda v: sum(v) / len(v)   # noqa: E731
    for row in MAIN_ROWS:
        ours = f"TSFormer@{row}"
        rivals = [n for n in MAIN_NAMES if n.endswith(f"@{row}") and n != ours and n in arms
                  and all(x is not None for x in arms[n]["EAA_mAP"])]
        if ours not in arms or not rivals:
            continue
        best = max(rivals, key=lambda n: mean(arms[n]["EAA_mAP"]))
        d = paired(arms, "EAA_mAP", [(ours, best)]).get(f"{ours} - {best}")
        out["paired"][row] = {"strongest_baseline": best.split("@")[0], **(d or {})}
    series = [mean(arms[f"TSFormer@{r}"]["EAA_mAP"]) if f"TSFormer@{r}" in arms else None
              for r in MAIN_ROWS]
    ahead = [bool(d["ci95"][0] > 0) if d.get("ci95") else None
             for d in out["paired"].values()]
    # FUTR3D's all-sensor gain over the best L-only system (every "@L" row, TSFormer's too):
    # "little" read as no gain separated above 0 (paired by seed)
    l_only = [n for n in MAIN_NAMES if n.endswith("@L") and n in arms
              and all(x is not None for x in arms[n]["EAA_mAP"])]
    l_best = max(l_only, key=lambda n: mean(arms[n]["EAA_mAP"])) if l_only else None
    gain = (paired(arms, "EAA_mAP", [("FUTR3D@C+L+R5", l_best)]).get(f"FUTR3D@C+L+R5 - {l_best}")
            if l_best else None)
    gain_ci = (gain or {}).get("ci95")
    out["goals"] = [
        {"goal": "TSFormer ahead of the strongest baseline in every row (interval above 0)",
         "value": {r: d.get("ci95") for r, d in out["paired"].items()},
         # one measured row behind or level settles it; otherwise every row must be measured
         "met": False if False in ahead else None if not ahead or None in ahead else True},
        {"goal": "TSFormer monotone as sensors are added (mean EAA mAP over R5, C, C+R5, L, "
                 "L+R5, C+L+R5)", "value": series,
         "met": None if None in series else all(a <= b for a, b in zip(series, series[1:]))},
        {"goal": "FUTR3D's C+L+R5 gains little over the L-only systems (FUTR3D@C+L+R5 minus "
                 "the best L-only system, paired by seed: no gain separated above 0)",
         "value": None if not gain else {"vs": l_best, "mean": gain.get("mean"),
                                         "ci95": gain_ci},
         "met": None if gain_ci is None else bool(gain_ci[0] <= 0)},
    ]
    return out


def reruns_path_of(results: Path) -> Path:
    """The reruns' file of a results file: ``claims.json`` -> ``claims_reruns.json``."""
    return Path(results).with_name(Path(results).stem + "_reruns.json")


def load_reruns(path, protocol: dict | None = None) -> dict | None:
    """The reruns' results file (``--rerun``); None where there is none or (with
    ``protocol``) where its runs ran under another protocol (``PROTOCOL_KEYS``): a rerun
    stands beside a first run only of the same steps, preset, root and overrides."""
    if not path or not Path(path).exists():
        return None
    reruns = json.loads(Path(path).read_text())
    theirs = reruns.get("protocol", {})
    if protocol is not None and any(theirs.get(k) != protocol.get(k) for k in PROTOCOL_KEYS):
        print(f"warning: {path}: reruns of another protocol, left out of the main table",
              file=sys.stderr)
        return None
    return reruns


def _aos_with_reruns(arm: str, entry: dict, reruns: dict | None) -> tuple[list, list]:
    """(EAA mAOS per seed, where each comes from: "run", "rerun" or None) of one arm: the
    first run's value, else its rerun's."""
    runs = (reruns or {}).get("runs", {})
    aos, source = [], []
    for seed, v in zip(entry["seeds"], entry.get("EAA_mAOS") or [None] * len(entry["seeds"])):
        again = (runs.get(run_key(arm, seed)) or {}).get("EAA_mAOS")
        aos.append(v if v is not None else again)
        source.append("run" if v is not None else "rerun" if again is not None else None)
    return aos, source


def rerun_summary(results: dict, reruns: dict | None) -> dict:
    """Per main-table name with reruns: ``{"seeds", "EAA_mAP_first", "EAA_mAP_rerun",
    "EAA_mAOS_rerun", "train_time_s_rerun", "cpu_first", "cpu_rerun", "rerun - first"}``
    (the last: the paired difference of EAA mAP by seed, t2s.eval.compare's; one seed gives
    no interval). A rerun of a seed with no first record is left out."""
    runs = (reruns or {}).get("runs", {})
    out = {}
    for name in MAIN_NAMES:
        arm = ALIASES.get(name, name)
        seeds = sorted(int(k.split("seed")[-1]) for k in runs if k.split("/")[0] == arm
                       and k in results["runs"])
        if not seeds:
            continue
        first = [results["runs"][run_key(arm, s)] for s in seeds]
        again = [runs[run_key(arm, s)] for s in seeds]
        entry = {"seeds": seeds, "EAA_mAP_first": [r.get("EAA_mAP") for r in first],
                 "EAA_mAP_rerun": [r.get("EAA_mAP") for r in again],
                 "EAA_mAOS_rerun": [r.get("EAA_mAOS") for r in again],
                 "train_time_s_rerun": [r.get("train_time_s") for r in again],
                 "cpu_first": [r.get("cpu") for r in first],
                 "cpu_rerun": [r.get("cpu") for r in again]}
        table = {"rerun": {"seed": seeds, "EAA_mAP": entry["EAA_mAP_rerun"]},
                 "first": {"seed": seeds, "EAA_mAP": entry["EAA_mAP_first"]}}
        d = compare.paired_difference(table, "rerun", "first", "EAA_mAP")
        entry["rerun - first"] = {k: d[k] for k in ("mean", "ci95", "n", "verdict")}
        out[name] = entry
    return out


def save(path: Path, results: dict, camera_path: Path | None = None,
         main_path: Path | None = None, reruns_path: Path | None = None) -> None:
    atomic_write_json(path, summarise(results))
    camera = camera_summary(results) if camera_path is not None else None
    if camera is not None:
        atomic_write_json(camera_path, camera)
    table = (main_table_summary(results, load_reruns(reruns_path, results["protocol"]))
             if main_path is not None else None)
    if table is not None:
        atomic_write_json(main_path, table)


# -- the experiment -----------------------------------------------------------------------------
def protocol_of(args) -> dict:
    check = valid_boxes(args.root).get("val", {})
    return {"steps": args.steps, "seeds": list(args.seeds), "preset": args.preset,
            "root": _rel(args.root), "query_init": args.query_init,
            "shared": " ".join(shared_overrides(args)), "configs": dict(ARMS),
            "val_frames": check.get("frames"),
            "num_gt": {reg: check.get(reg) for reg in ("EAA", "DCA")},
            "capped": check.get("capped", []),
            "prompt_blind": check.get("prompt_blind_mAP_3d_R11"),
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "cpus": os.cpu_count(), "device": args.device}}


def todo(results: dict, arms, seeds) -> list:
    """(arm, seed) pairs without numbers yet (aliases train nothing of their own): the
    claims' arms seed by seed, then the camera arms, then the main table's."""
    groups = ([], [], [])
    for name in arms:
        arm = ALIASES.get(name, name)
        group = groups[2 if arm in MAIN_ARMS else int(arm in CAMERA_ARMS)]
        if arm not in group:
            group.append(arm)
    return [(a, s) for group in groups for s in seeds for a in group
            if run_key(a, s) not in results["runs"]]


@contextmanager
def _file_lock(path: Path):
    """An exclusive ``flock`` on ``path`` (created if missing) while the block runs."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def _try_run_lock(path: Path):
    """The open lock file of one run, held by this process until closed, or None where
    another process (a second claims.py) holds it: that run is being trained there."""
    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def merge_recorded(results: dict, path: Path) -> None:
    """Take in the runs another claims.py has written to ``path`` since this one read it (a
    run already held here wins) and recount ``protocol.wall_s`` over all the runs."""
    if path.exists():
        for key, rec in json.loads(path.read_text()).get("runs", {}).items():
            results["runs"].setdefault(key, rec)
    results["protocol"]["wall_s"] = round(sum(
        (rec.get("wall_s") or {}).get("train_process", 0.0)
        for rec in results["runs"].values()), 1)


def run_all(args, runner=train_and_evaluate) -> dict:
    """Every missing (arm, seed) of ``args``; the results file is rewritten after each.

    Several of these may run at once on one results file (say, one per row of the main
    table): each record is merged into what the file holds at that moment, under a lock
    file beside it (``<results>.lock``), and a run that another process is training (its
    ``OUT/<arm>/seed<S>.lock`` is held) or has finished is skipped here."""
    path = Path(args.results)
    results = load_results(path, protocol_of(args))
    if results["protocol"]["capped"]:
        print(f"warning: val split of {args.root} is capped: "
              f"{', '.join(results['protocol']['capped'])} (fewer than 41 valid boxes)",
              flush=True)
    jobs = todo(results, args.arms, args.seeds)
    print(f"{len(jobs)} runs to do, {len(results['runs'])} already in {path}", flush=True)
    camera_path, main_path = (Path(p) if p else None for p in (args.camera_results,
                                                               args.main_table_results))
    reruns_path = Path(args.reruns) if args.reruns else None
    file_lock = path.with_name(path.name + ".lock")
    path.parent.mkdir(parents=True, exist_ok=True)
    with _lock, _file_lock(file_lock):
        merge_recorded(results, path)
        save(path, results, camera_path, main_path, reruns_path)
    t0 = time.time()

    def one(arm, seed):
        rec = runner(arm, seed, args)
        with _lock, _file_lock(file_lock):
            merge_recorded(results, path)
            results["runs"][run_key(arm, seed)] = rec
            merge_recorded(results, path)          # wall_s with this run
            save(path, results, camera_path, main_path, reruns_path)
        print(f"done {run_key(arm, seed)}: EAA mAP {rec['EAA_mAP']:.2f}, "
              f"{rec.get('train_time_s') or 0:.0f} s of training "
              f"({time.time() - t0:.0f} s since this command started)", flush=True)

    failed, elsewhere = [], []

    def guarded(arm, seed):
        # one run's failure (a refused folder, a crashed training) is reported and the other
        # runs go on; the experiment ends with an error naming every failed run
        key = run_key(arm, seed)
        with _lock, _file_lock(file_lock):
            merge_recorded(results, path)
        if key in results["runs"]:
            print(f"skipped {key}: recorded meanwhile by another claims.py", flush=True)
            return
        held = _try_run_lock(Path(args.out) / arm / f"seed{seed}.lock")
        if held is None:
            elsewhere.append(key)
            print(f"skipped {key}: being trained by another claims.py", flush=True)
            return
        try:
            one(arm, seed)
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - reported below, run by run
            failed.append(f"{key}: {exc}")
            print(f"failed {key}: {exc}", flush=True)
        finally:
            held.close()

    if args.jobs <= 1:
        for arm, seed in jobs:
            guarded(arm, seed)
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for fut in as_completed([pool.submit(guarded, a, s) for a, s in jobs]):
                fut.result()
    if failed:
        raise SystemExit(f"error: {len(failed)} of {len(jobs)} runs failed (the others are in "
                         f"{path}):\n  " + "\n  ".join(failed))
    if elsewhere:
        print(f"{len(elsewhere)} runs left to the other claims.py: {', '.join(elsewhere)}",
              flush=True)
    return summarise(results)


def rerun_all(args, runner=train_and_evaluate) -> int:
    """``--rerun``: the selected runs once more, into ``OUT/rerun`` and ``--reruns`` (as
    :func:`run_all` does, skipping reruns already there); then the main table is re-saved from
    the first results file with the reruns. A selected run with no first record is refused."""
    first = Path(args.results)
    if not first.exists():
        raise SystemExit(f"error: --rerun: {first} does not exist; run the arms without "
                         f"--rerun first")
    missing = todo(json.loads(first.read_text()), args.arms, args.seeds)
    if missing:
        raise SystemExit(f"error: --rerun: {first} has no record of "
                         + ", ".join(run_key(a, s) for a, s in missing)
                         + "; run them without --rerun first")
    again = argparse.Namespace(**{**vars(args), "results": args.reruns,
                                  "out": str(Path(args.out) / "rerun"), "reruns": None,
                                  "camera_results": None, "main_table_results": None})
    run_all(again, runner)
    with _lock, _file_lock(first.with_name(first.name + ".lock")):
        save(first, json.loads(first.read_text()), Path(args.camera_results),
             Path(args.main_table_results), Path(args.reruns))
    print(f"wrote {args.reruns} and {args.main_table_results}")
    return 0


# -- tables -------------------------------------------------------------------------------------
def _cell(values) -> str:
    """``mean ± sd [lo, hi] (n)`` of one arm's values (``-`` when none)."""
    values = [v for v in (values or []) if v is not None]
    if not values:
        return "-"
    d = compare.describe(values)
    if d["ci95"] is None:
        return f"{d['mean']:.1f} (1 seed)"
    return f"{d['mean']:.1f} ± {d['sd']:.1f} [{d['ci95'][0]:.1f}, {d['ci95'][1]:.1f}]"


def _pair_cell(d: dict | None) -> str:
    if not d or d.get("mean") is None:
        return "-"
    if d.get("ci95") is None:
        return f"{d['mean']:+.1f} (n {d.get('n', 1)}, no interval)"
    lo, hi = d["ci95"]
    return f"{d['mean']:+.1f} [{lo:+.1f}, {hi:+.1f}] n {d['n']}: {d['verdict']}"


def main_table_markdown(table: dict) -> list[str]:
    """The main table beside the paper's: per row and system our EAA / DCA mAP and EAA mAOS
    (mean ± sd [95 % interval]) and the paper's; TSFormer's paired difference to the row's
    strongest baseline."""
    lines = ["| sensors | system | EAA mAP | DCA mAP | EAA mAOS | paper EAA mAP / mAOS / DCA mAP |",
             "|---|---|---|---|---|---|"]
    for row in MAIN_ROWS:
        for name in [*MAIN_NAMES, *NOT_BUILT]:
            system, r = name.split("@")
            if r != row:
                continue
            ours = table.get(system, {}).get(row)
            paper = table["paper"].get(name)
            p = (f"{paper['EAA_mAP']:.2f} / {paper['EAA_mAOS']:.2f} / {paper['DCA_mAP']:.2f}"
                 if paper else "-")
            cells = ([_cell(ours["EAA_mAP"]), _cell(ours["DCA_mAP"]),
                      _cell(ours["EAA_mAOS"]) + _rerun_mark(ours)]
                     if ours else ["not built" if name in NOT_BUILT else "not run", "", ""])
            lines.append(f"| {row} | {system} | " + " | ".join(cells) + f" | {p} |")
    blind = blind_sentence(table.get("protocol") or {}).strip()
    lines += ["", blind] if blind else []
    lines += rerun_markdown(table.get("reruns") or {})
    lines += ["", "TSFormer against the strongest baseline of its row (EAA mAP, paired by seed):",
              "", "| sensors | strongest baseline | TSFormer - it |", "|---|---|---|"]
    for row, d in table["paired"].items():
        lines.append(f"| {row} | {d['strongest_baseline']} | {_pair_cell(d)} |")
    lines += [""] + [f"- {g['goal']}: "
                     + {True: "met", False: "not met", None: "not yet measured"}[g["met"]]
                     + f" (value {json.dumps(g['value'])})" for g in table["goals"]]
    return lines


def _rerun_mark(entry: dict) -> str:
    """`` (seeds 1, 2 from reruns)`` after an EAA mAOS cell some of whose seeds come from
    reruns; ``""`` otherwise."""
    seeds = [s for s, f in zip(entry["seeds"], entry.get("EAA_mAOS_from") or []) if f == "rerun"]
    return (f" (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))} from "
            f"rerun{'s' if len(seeds) > 1 else ''})" if seeds else "")


def rerun_markdown(reruns: dict) -> list:
    """The reruns (``--rerun``) under the main table: per name and seed the first run's EAA
    mAP, the rerun's, its EAA mAOS and the CPUs, and rerun minus first paired by seed."""
    if not reruns:
        return []
    lines = ["", "Reruns (the same config and seed trained again; the table above keeps the "
             "first runs' EAA and DCA mAP and takes only a missing EAA mAOS from a rerun, so "
             "such an mAOS goes with the rerun's EAA mAP here, not with the first run's):", "",
             "| system@sensors | seeds | EAA mAP, first | EAA mAP, rerun | EAA mAOS, rerun | "
             "rerun - first | CPU, first / rerun |", "|---|---|---|---|---|---|---|"]
    fmt = lambda v: ", ".join("-" if x is None else f"{x:.1f}" for x in v)  # noqa: E731
    for name, r in reruns.items():
        cpus = sorted({_short_cpu(c or "CPU not recorded") for c in r["cpu_first"]}), \
            sorted({_short_cpu(c or "CPU not recorded") for c in r["cpu_rerun"]})
        lines.append(f"| {name} | {', '.join(map(str, r['seeds']))} | {fmt(r['EAA_mAP_first'])} "
                     f"| {fmt(r['EAA_mAP_rerun'])} | {fmt(r['EAA_mAOS_rerun'])} | "
                     f"{_pair_cell(r['rerun - first'])} | {', '.join(cpus[0])} / "
                     f"{', '.join(cpus[1])} |")
    return lines


def rate_note(runs: dict) -> list:
    """A line under the arms' table when the runs' step rates come from more than one CPU
    model (or from runs that recorded none): which runs ran where."""
    where = {}
    for key, r in runs.items():
        where.setdefault(_cpu(r), []).append(key)
    if len(where) < 2:
        return []
    return ["", "Step rates compare only within one machine; these runs ran on different ones: "
            + "; ".join(f"{cpu}: {', '.join(sorted(keys))}" for cpu, keys in where.items()) + "."]


def blind_sentence(protocol: dict) -> str:
    """The val split's prompt-blind ceiling (t2s.data.stats.prompt_blind_ceiling) as a sentence
    for the tables ("" for a root without label_all): every mAP below is read against it."""
    blind = protocol.get("prompt_blind")
    if not blind:
        return ""
    return (" Prompt-blind ceiling of this val split (every object of a frame given as a "
            "prediction of score 1, the prompt ignored): "
            + ", ".join(f"{reg} mAP {v:.1f}" for reg, v in blind.items())
            + "; a model near it detects well, it need not ground.")


def markdown(results: dict, camera: dict | None = None, main: dict | None = None) -> str:
    """The results file as the tables of benchmarks/RESULTS.md: per arm the mean ± sd and 95 %
    interval over seeds, the paired differences with their intervals and verdicts, the goals,
    and (with ``camera``) the camera comparison."""
    results = summarise(results)
    pr, arms = results["protocol"], results["arms"]
    cols = [("EAA_mAP", "EAA mAP"), ("DCA_mAP", "DCA mAP"), ("Acc@0.25", "Acc@0.25"),
            ("EAA_mAP_needs_R", "EAA mAP, needs R"), ("EAA_mAP_needs_C", "EAA mAP, needs C")]
    lines = [f"Protocol: {pr.get('steps')} steps a run, seeds {pr.get('seeds')}, preset "
             f"`{pr.get('preset')}`, root `{pr.get('root')}` (val {pr.get('val_frames')} frames), "
             f"query init `{pr.get('query_init')}`; training time of the runs so far "
             f"{(pr.get('wall_s') or 0) / 3600:.2f} h. Valid val boxes (EAA / DCA): "
             + ", ".join(f"{c} {((pr.get('num_gt') or {}).get('EAA') or {}).get(c)} / "
                         f"{((pr.get('num_gt') or {}).get('DCA') or {}).get(c)}" for c in CLASSES)
             + (f"; capped: {', '.join(pr['capped'])}" if pr.get("capped") else "") + "."
             + blind_sentence(pr), "",
             "| arm | seeds | " + " | ".join(c[1] for c in cols) + " | steps/s |",
             "|---|---|" + "---|" * (len(cols) + 1)]
    for name, a in arms.items():
        if name in MAIN_ALIASES:          # the main table's names of these runs: its own table
            continue
        lines.append(f"| {name}{' (= ' + a['alias_of'] + ')' if a.get('alias_of') else ''} | "
                     f"{', '.join(map(str, a['seeds']))} | "
                     + " | ".join(_cell(a.get(m)) for m, _ in cols)
                     + f" | {_rate_cell(_mean_by_cpu(_rates(results['runs'], name)))} |")
    lines += rate_note(results["runs"])
    lines += ["", "Paired differences (by seed; mean [95 % interval], n seeds):", "",
              "| pair | EAA mAP | EAA mAP, needs R | EAA mAP, no R | Acc@0.25 |", "|---|---|---|---|---|"]
    pm = results["paired_metrics"]
    for a, b in PAIRS:
        key = f"{a} - {b}"
        lines.append(f"| {key} | " + " | ".join(_pair_cell(pm.get(m, {}).get(key)) for m in (
            "EAA_mAP", "EAA_mAP_needs_R", "EAA_mAP_no_R", "Acc@0.25")) + " |")
    lines += ["", "Goals:", ""]
    for g in results["goals"]:
        met = {True: "met", False: "not met", None: "not yet measured"}[g["met"]]
        lines.append(f"- {g['goal']}: {met} (value {json.dumps(g['value'])})")
    if camera:
        lines += ["", "Camera (EAA mAP; colour = C+L+R5's Acc@0.25 on prompts needing the "
                  "camera):", "", "| camera | C | C+L+R5 | colour Acc@0.25 | steps/s, C | "
                  "steps/s, C+L+R5 |", "|---|---|---|---|---|---|"]
        for side in ("pretrained", "scratch"):
            c = camera[side]
            r = c.get("steps_per_s_by_cpu") or {}
            lines.append(f"| {side} | {_cell(c['C'])} | {_cell(c['C+L+R5'])} | "
                         f"{_cell(c['colour_Acc@0.25'])} | {_rate_cell(r.get('C') or {}, True)} | "
                         f"{_rate_cell(r.get('C+L+R5') or {}, True)} |")
        lines += ["", "| pair | EAA mAP | Acc@0.25, needs C |", "|---|---|---|"]
        for a, b in CAMERA_PAIRS:
            key = f"{a} - {b}"
            lines.append(f"| {key} | {_pair_cell(camera['paired']['EAA_mAP'].get(key))} | "
                         f"{_pair_cell(camera['paired']['Acc@0.25_needs_C'].get(key))} |")
        lines.append("")
        for g in camera["goals"]:
            met = {True: "met", False: "not met", None: "not yet measured"}[g["met"]]
            lines.append(f"- {g['goal']}: {met}")
    if main:
        lines += ["", "Main table:", "", *main_table_markdown(main)]
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="synthetic root (python -m t2s synth)")
    p.add_argument("--steps", type=int, required=True, help="the step budget of every run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--arms", nargs="+", default=None, choices=ARM_NAMES,
                   help="default: the claims' arms (with --camera also the camera arms)")
    p.add_argument("--main-table", action="store_true",
                   help="add the main table's arms (issue 16: every system per sensor set; the "
                   "TSFormer and FUTR3D rows other arms train are theirs), trained last")
    p.add_argument("--camera", action="store_true",
                   help="add the camera comparison's arms (issue 17: " + ", ".join(CAMERA_ARMS)
                   + "), trained after the claims' arms")
    p.add_argument("--preset", default="lite", help="config preset (lite; tiny for checks)")
    p.add_argument("--query-init", default="heatmap", choices=("heatmap", "learned"),
                   help="model.query_init of every arm (default heatmap)")
    p.add_argument("--warmup-steps", type=int, default=50)
    p.add_argument("--ckpt-every", type=int, default=500,
                   help="checkpoint every N steps (a killed run resumes from there)")
    p.add_argument("--threads", type=int, default=2, help="torch threads per run")
    p.add_argument("--jobs", type=int, default=1, help="runs at once")
    p.add_argument("--device", default="cpu", choices=("auto", "cpu", "cuda"))
    p.add_argument("--out", default="runs/claims", help="folder of the run folders")
    p.add_argument("--results", default=str(REPO / "benchmarks" / "results" / "claims.json"))
    p.add_argument("--main-table-results", default=None,
                   help="where the main table goes (written when one of its arms has run; "
                   "default: main_table.json beside --results)")
    p.add_argument("--camera-results", default=None,
                   help="where the camera comparison goes (written when a camera arm has run; "
                   "default: camera.json beside --results)")
    p.add_argument("--override", action="append", default=[], metavar="key=value",
                   help="one more override for every arm (repeatable)")
    p.add_argument("--rerun", action="store_true",
                   help="train the --arms' recorded seeds again, into OUT/rerun and --reruns; "
                   "the first records stay (the main table takes a missing EAA mAOS from them)")
    p.add_argument("--reruns", default=None,
                   help="the reruns' results file (default: --results' name with _reruns, "
                   "claims.json -> claims_reruns.json)")
    args = p.parse_args(argv)
    results_dir = Path(args.results).parent
    args.reruns = args.reruns or str(reruns_path_of(Path(args.results)))
    if args.rerun and args.arms is None:
        p.error("--rerun needs --arms: the arms whose recorded runs train again")
    args.camera_results = args.camera_results or str(results_dir / "camera.json")
    args.main_table_results = args.main_table_results or str(results_dir / "main_table.json")
    extra = [*(CAMERA_ARMS if args.camera else []), *(MAIN_NAMES if args.main_table else [])]
    if args.arms is None:
        args.arms = [*CLAIM_ARMS, *extra]
    else:
        args.arms = [*args.arms, *(a for a in extra if a not in args.arms)]
    if not (Path(args.root) / "lidar" / "ImageSets").is_dir():
        p.error(f"--root {args.root}: not a VoD-layout root (no lidar/ImageSets); write one "
                f"with python -m t2s synth")
    if args.steps < 1:
        p.error("--steps must be >= 1")
    return args


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--report"]:
        # --report [RESULTS [CAMERA]]: print the tables of a results file (with the reruns
        # of its reruns' file beside it, claims_reruns.json for claims.json) and exit
        path = Path(argv[1] if len(argv) > 1 else REPO / "benchmarks" / "results" / "claims.json")
        cam = Path(argv[2] if len(argv) > 2 else path.with_name("camera.json"))
        results = json.loads(path.read_text())
        reruns = load_reruns(reruns_path_of(path), results.get("protocol"))
        print(markdown(results, camera_summary(results) if cam.exists() else None,
                       main_table_summary(results, reruns)), end="")
        return 0
    args = parse_args(argv)
    if args.rerun:
        return rerun_all(args)
    results = run_all(args)
    for pair, d in results["paired"].items():
        ci = d.get("ci95")
        print(f"{pair}: {d['mean']:+.2f} EAA mAP" if d.get("mean") is not None else pair,
              f"[{ci[0]:+.2f}, {ci[1]:+.2f}] {d['verdict']}" if ci else "(no interval)")
    print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
