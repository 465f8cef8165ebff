"""Comparing sweep arms over seeds: means, spreads, 95 % intervals and paired differences.

An *arm* is one configuration trained with several seeds: the runs of a sweep whose
parameters agree on everything but the seed (and the location parameters ``out_dir`` /
``runs_root``). :func:`group_runs` turns the rows of :func:`t2s.sweep.collect` into
``{arm: {"seed": [...], "run": [...], metric: [value per seed], ...}}``.

Per arm, :func:`describe` gives the mean, the sample standard deviation (n - 1 in the
denominator) and the 95 % Student-t interval ``mean +- t(0.975, n - 1) * sd / sqrt(n)``; one
seed gives no interval (said so in ``note``). :func:`paired_difference` pairs two arms by seed
(only the seeds both have; the others are named in ``dropped_seeds``) and describes the
per-seed differences ``arm - baseline`` the same way. A difference is *separated* only when its
interval excludes 0 (the verdict carries the sign); otherwise it is *not separated* and no
ranking is given.

Pure functions on numbers and row dicts (numpy and scipy only); errors are ValueError with a
one-line message naming the arm, the metric and the seed.
"""
from __future__ import annotations

import math
from numbers import Real

import numpy as np
from scipy import stats

#: confidence level of every interval here
LEVEL = 0.95
#: the keys of an arm that are not metrics
SEED, RUN = "seed", "run"
#: parameters that say where a run writes, not what it computes (as in t2s.notebook_params)
LOCATION_PARAMS = ("out_dir", "runs_root")
#: row keys of t2s.sweep.collect that are neither parameters nor metrics
ROW_KEYS = ("run", "status", "error")

SEPARATED_UP, SEPARATED_DOWN, NOT_SEPARATED = "separated (+)", "separated (-)", "not separated"


# --------------------------------------------------------------------------------------
# One sample
# --------------------------------------------------------------------------------------
def t_quantile(n: int) -> float:
    """t(0.975, n - 1): the two-sided 95 % quantile of Student's t with n - 1 degrees of
    freedom (n >= 2)."""
    if n < 2:
        raise ValueError(f"a t interval needs at least 2 values, got {n}")
    return float(stats.t.ppf(0.5 + LEVEL / 2, n - 1))


def _finite(values, what: str, seeds=None) -> np.ndarray:
    values = list(values)
    if not values:
        raise ValueError(f"{what}: no values")
    for i, v in enumerate(values):
        ok = isinstance(v, Real) and not isinstance(v, bool) and math.isfinite(v)
        if not ok:
            at = f"seed {seeds[i]!r}" if seeds is not None else f"value {i}"
            raise ValueError(f"{what}: {at} is {v!r}, not a finite number")
    return np.asarray(values, dtype=float)


def describe(values, what: str = "values") -> dict:
    """``{"n", "mean", "sd", "half_width", "ci95", "note"}`` of a sample.

    ``sd`` uses n - 1 (None for n = 1); ``ci95`` is ``[mean - h, mean + h]`` with
    ``h = t(0.975, n - 1) * sd / sqrt(n)``; for n = 1 ``sd``, ``half_width`` and ``ci95`` are
    None and ``note`` says so. ``what`` names the sample in errors (empty, non-finite).
    """
    x = _finite(values, what)
    n = len(x)
    mean = float(x.mean())
    if n == 1:
        return {"n": 1, "mean": mean, "sd": None, "half_width": None, "ci95": None,
                "note": "1 seed: no standard deviation, no interval"}
    sd = float(x.std(ddof=1))
    h = t_quantile(n) * sd / math.sqrt(n)
    return {"n": n, "mean": mean, "sd": sd, "half_width": h, "ci95": [mean - h, mean + h],
            "note": ""}


def verdict(summary: dict) -> str:
    """``separated (+)`` / ``separated (-)`` when the interval excludes 0 (above / below),
    else ``not separated`` (also when there is no interval)."""
    ci = summary.get("ci95")
    if ci is None:
        return NOT_SEPARATED
    lo, hi = ci
    if lo > 0:
        return SEPARATED_UP
    if hi < 0:
        return SEPARATED_DOWN
    return NOT_SEPARATED


# --------------------------------------------------------------------------------------
# Arms
# --------------------------------------------------------------------------------------
def _check_arm(arms: dict, name: str, what: str = "arm") -> dict:
    if name not in arms:
        raise ValueError(f"unknown {what} {name!r}; arms: {', '.join(map(str, arms)) or 'none'}")
    arm = arms[name]
    if SEED not in arm:
        raise ValueError(f"arm {name!r} has no {SEED!r} list (build arms with group_runs)")
    return arm


def _metric(arms: dict, name: str, metric: str) -> tuple[list, list]:
    arm = _check_arm(arms, name)
    if metric not in arm or metric in (SEED, RUN):
        have = [k for k in arm if k not in (SEED, RUN)]
        raise ValueError(f"arm {name!r} has no metric {metric!r}; metrics: "
                         f"{', '.join(have) or 'none'}")
    seeds, values = list(arm[SEED]), list(arm[metric])
    if len(seeds) != len(values):
        raise ValueError(f"arm {name!r}, {metric}: {len(values)} values for "
                         f"{len(seeds)} seeds")
    return seeds, values


def describe_arm(arms: dict, name: str, metric: str) -> dict:
    """:func:`describe` of one arm's metric over its seeds, plus ``seeds``."""
    seeds, values = _metric(arms, name, metric)
    _finite(values, f"arm {name!r}, {metric}", seeds)
    return {**describe(values, f"arm {name!r}, {metric}"), "seeds": seeds}


def paired_difference(arms: dict, name: str, baseline: str, metric: str) -> dict:
    """Per-seed differences ``name - baseline`` of ``metric``, paired by seed.

    Returns :func:`describe` of the differences plus ``pair`` ("A - B"), ``arm``,
    ``baseline``, ``metric``, ``seeds`` (those paired), ``dropped_seeds`` ({arm: [seeds it
    alone has]}) and ``verdict``. No common seed is a ValueError.
    """
    _check_arm(arms, baseline, "baseline arm")
    sa, va = _metric(arms, name, metric)
    sb, vb = _metric(arms, baseline, metric)
    ia, ib = dict(zip(sa, va)), dict(zip(sb, vb))
    common = [s for s in sa if s in ib]
    dropped = {name: [s for s in sa if s not in ib], baseline: [s for s in sb if s not in ia]}
    if not common:
        raise ValueError(f"arms {name!r} and {baseline!r} share no seed ({metric}): "
                         f"{sa} against {sb}")
    a = _finite([ia[s] for s in common], f"arm {name!r}, {metric}", common)
    b = _finite([ib[s] for s in common], f"arm {baseline!r}, {metric}", common)
    d = describe(list(a - b), f"{name} - {baseline}, {metric}")
    notes = [d["note"]] if d["note"] else []
    for arm, seeds in dropped.items():
        if seeds:
            notes.append(f"seed{'s' if len(seeds) > 1 else ''} "
                         f"{', '.join(map(str, seeds))} only in {arm}: dropped")
    return {"pair": f"{name} - {baseline}", "arm": name, "baseline": baseline,
            "metric": metric, **d, "note": "; ".join(notes), "seeds": common,
            "dropped_seeds": {k: v for k, v in dropped.items() if v},
            "verdict": verdict(d)}


def arm_table(arms: dict, metrics) -> list[dict]:
    """One :func:`describe_arm` dict per (arm, metric) with ``arm`` and ``metric`` added;
    metrics an arm lacks are skipped (an unknown metric of every arm is a ValueError)."""
    metrics = list(metrics)
    _known_metrics(arms, metrics)
    out = []
    for name, arm in arms.items():
        for m in metrics:
            if m in arm:
                out.append({"arm": name, "metric": m, **describe_arm(arms, name, m)})
    return out


def paired_table(arms: dict, baseline: str, metrics) -> list[dict]:
    """:func:`paired_difference` of every other arm against ``baseline``, per metric."""
    metrics = list(metrics)
    _check_arm(arms, baseline, "baseline arm")
    _known_metrics(arms, metrics)
    return [paired_difference(arms, name, baseline, m)
            for m in metrics for name in arms
            if name != baseline and m in arms[name] and m in arms[baseline]]


def complete_metrics(arms: dict, metrics) -> tuple[list, list]:
    """``(kept, dropped)``: the metrics every arm has with a finite value for every seed, and
    the others (missing in an arm, or a run without a value)."""
    kept, dropped = [], []
    for m in metrics:
        ok = bool(arms) and all(m in a and all(_is_number(v) and math.isfinite(v) for v in a[m])
                                for a in arms.values())
        (kept if ok else dropped).append(m)
    return kept, dropped


def _known_metrics(arms: dict, metrics: list) -> None:
    if not arms:
        raise ValueError("no arms to compare (no finished runs)")
    for m in metrics:
        if not any(m in arm for arm in arms.values()):
            have = sorted({k for a in arms.values() for k in a if k not in (SEED, RUN)})
            raise ValueError(f"no arm has metric {m!r}; metrics: {', '.join(have)}")


# --------------------------------------------------------------------------------------
# Sweep rows -> arms
# --------------------------------------------------------------------------------------
def _is_number(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def _arm_params(row: dict, params, seed_key: str) -> dict:
    return {k: row.get(k) for k in params if k != seed_key and k not in LOCATION_PARAMS}


def arm_names(rows, params, seed_key: str = SEED) -> list[str]:
    """The arm name of every row: ``k=v`` of the arm parameters that vary across the rows
    (joined by ``,``), ``all`` when only the seed varies."""
    keys = [_arm_params(r, params, seed_key) for r in rows]
    varying = [k for k in (keys[0] if keys else {})
               if any(str(x.get(k)) != str(keys[0].get(k)) for x in keys)]
    return [",".join(f"{k}={x.get(k)}" for k in varying) or "all" for x in keys]


def group_runs(rows, params, seed_key: str = SEED, status: str = "ok") -> dict:
    """Rows of a sweep (:func:`t2s.sweep.collect`) -> ``{arm: {"seed": [...], "run": [...],
    metric: [value per seed], ...}}``, the seeds in ascending order.

    ``params``: the sweep's parameter names (``collect(...)["params"]``); an arm is a row's
    parameters minus ``seed_key`` and the location parameters, named by :func:`arm_names`.
    Only rows whose ``status`` is ``status`` count. A metric is every other numeric column
    (missing values as nan). Two runs of one arm with the same seed are a ValueError.
    """
    rows = list(rows)
    params = list(params)
    names = arm_names(rows, params, seed_key)
    skip = set(params) | set(ROW_KEYS)
    grouped: dict[str, list] = {}
    for name, row in zip(names, rows):
        if status is None or row.get("status") == status:
            grouped.setdefault(name, []).append(row)
    arms = {}
    for name, members in grouped.items():
        try:
            members = sorted(members, key=lambda r: r.get(seed_key))
        except TypeError:
            pass
        seeds = [r.get(seed_key) for r in members]
        dup = sorted({str(s) for s in seeds if seeds.count(s) > 1})
        if dup:
            runs = [r.get("run") for r in members if str(r.get(seed_key)) in dup]
            raise ValueError(f"arm {name!r}: seed {dup[0]} appears more than once (runs "
                             f"{', '.join(map(str, runs))}); give each run its own "
                             f"{seed_key!r}")
        arm = {SEED: seeds, RUN: [r.get("run") for r in members]}
        cols = []
        for r in members:
            cols += [k for k in r if k not in skip and k not in cols]
        for k in cols:
            vals = [r.get(k) for r in members]
            if all(v is None or _is_number(v) for v in vals) and any(_is_number(v) for v in vals):
                arm[k] = [float("nan") if v is None else float(v) for v in vals]
        arms[name] = arm
    return arms


def arm_parameters(rows, params, seed_key: str = SEED) -> dict:
    """``{arm: {parameter: value}}`` (the seed and location parameters left out)."""
    rows = list(rows)
    return {name: _arm_params(r, params, seed_key)
            for name, r in zip(arm_names(rows, params, seed_key), rows)}


def find_arm(selection, arm_params: dict) -> str:
    """The arm ``selection`` names: an arm name, or a parameter selection ``"k=v,k2=v2"``
    (or a dict) that exactly one arm matches (values compared as text)."""
    if isinstance(selection, str) and selection in arm_params:
        return selection
    if isinstance(selection, str):
        sel = {}
        for part in (p.strip() for p in selection.split(",") if p.strip()):
            if "=" not in part:
                raise ValueError(f"baseline {selection!r}: not an arm ({', '.join(arm_params)}) "
                                 f"nor a selection 'param=value,...'")
            k, v = part.split("=", 1)
            sel[k.strip()] = v.strip()
    elif isinstance(selection, dict):
        sel = dict(selection)
    else:
        raise ValueError(f"baseline {selection!r}: give an arm name or 'param=value,...'")
    if not sel:
        raise ValueError(f"baseline {selection!r} is empty; arms: {', '.join(arm_params)}")
    known = {k for p in arm_params.values() for k in p}
    unknown = sorted(set(sel) - known)
    if unknown:
        raise ValueError(f"baseline {selection!r}: {unknown[0]!r} is not an arm parameter; "
                         f"parameters: {', '.join(sorted(known))}")
    hits = [a for a, p in arm_params.items()
            if all(str(p.get(k)) == str(v) for k, v in sel.items())]
    if len(hits) != 1:
        which = f"{len(hits)} arms ({', '.join(hits)})" if hits else "no arm"
        raise ValueError(f"baseline {selection!r} matches {which}; arms: "
                         f"{', '.join(arm_params)}")
    return hits[0]


# --------------------------------------------------------------------------------------
# Tables as text
# --------------------------------------------------------------------------------------
def _f(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_interval(ci, digits: int = 3) -> str:
    """``[lo, hi]`` or ``no interval (1 seed)``."""
    return "no interval (1 seed)" if ci is None else f"[{_f(ci[0], digits)}, {_f(ci[1], digits)}]"


def format_mean_sd(s: dict, digits: int = 3) -> str:
    return _f(s["mean"], digits) + ("" if s["sd"] is None else f" ± {_f(s['sd'], digits)}")


#: columns of the per-arm table taken from the training summary / the run, when present
STEP_COLUMNS = (("train.step", "steps", 0), ("train.train_time_s", "train time (s)", 1),
                ("duration_s", "run time (s)", 1))


def arm_table_text(arms: dict, metrics, digits: int = 3) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of text: one row per arm with its seeds, the steps and wall time
    where the arms record them (one value, or min-max over the seeds), and per metric
    ``mean ± sd [95 % CI]``."""
    metrics = list(metrics)
    _known_metrics(arms, metrics)
    extra = [(k, label, d) for k, label, d in STEP_COLUMNS
             if any(k in a for a in arms.values())]
    head = ["arm", "seeds (n)", *[label for _, label, _ in extra],
            *[f"{m}: mean ± sd [95 % CI]" for m in metrics]]
    body = []
    for name, arm in arms.items():
        row = [name, f"{', '.join(map(str, arm[SEED]))} ({len(arm[SEED])})"]
        for k, _, d in extra:
            vals = [v for v in arm.get(k, []) if math.isfinite(v)]
            lo, hi = (f"{min(vals):.{d}f}", f"{max(vals):.{d}f}") if vals else ("-", "-")
            row.append(lo if lo == hi else f"{lo}-{hi}")
        for m in metrics:
            if m not in arm:
                row.append("-")
                continue
            s = describe_arm(arms, name, m)
            ci = "[no interval: 1 seed]" if s["ci95"] is None else format_interval(s["ci95"],
                                                                                 digits)
            row.append(f"{format_mean_sd(s, digits)} {ci}")
        body.append(row)
    return head, body


def paired_table_text(pairs, digits: int = 3) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of text from :func:`paired_table`: the pair, the metric, the seeds
    paired, the mean and sd of the differences, the 95 % interval, the verdict and the note
    (seeds dropped, no interval)."""
    head = ["pair", "metric", "seeds paired (n)", "mean difference", "sd", "95 % CI",
            "verdict", "note"]
    body = [[p["pair"], p["metric"], f"{', '.join(map(str, p['seeds']))} ({p['n']})",
             _f(p["mean"], digits), _f(p["sd"], digits), format_interval(p["ci95"], digits),
             p["verdict"], p["note"] or ""] for p in pairs]
    return head, body
