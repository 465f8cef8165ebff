"""Notebook figures and tables: dataset statistics, loss curves, the paper's ablation tables.

Computation (pure functions over plain lists/dicts) is separate from drawing, so tests check
the numbers and notebooks only call ``plot_*``. Every ``plot_*`` returns a matplotlib Figure.

Ablation tables are rendered from a sweep's results (``t2s.sweep.collect``): one row per run,
its parameters plus the metrics the training notebook writes (layout of ``metrics.json``'s
``metrics``, written by :func:`t2s.workbench.train_and_evaluate`)::

    {"EAA": {"Car", "Pedestrian", "Cyclist", "mAP", "mAOS"}, "DCA": {...same...},
     "by_cue": {"LiDAR only": {"mAP": ...}, ...}, "dropout": {"w/o camera": {"EAA": {"mAP"}}},
     "latency_ms": ..., "fps": ..., "parameters_M": ...}

Flattened by the sweep as ``EAA.mAP``, ``by_cue.LiDAR only.mAP``, ...
Table keys follow the paper's labels (numbers as the issue counts them):
``sensors`` (Table 3, tab:experiment_benchmark), ``lrps_spma`` (Table 4, tab:ablation_main),
``samplers`` (Table 5), ``fusions`` (Table 6), ``lrps_internals`` (Table 7),
``spma_internals`` (Table 8), ``dropout`` (Fig. stat_figures (b)).
"""
from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np

from ..data.vod import VoDRoot
from ..sensors import MODALITIES
from .canvas import subplots

BEV_RANGE = (0.0, 51.2, -25.6, 25.6)   # x_min, x_max, y_min, y_max (m, LiDAR frame)
CUE_NAMES = {"camera": "camera", "lidar": "LiDAR", "radar": "radar"}
#: the paper's required-cue mix (REFERENCE.md §1); the other three groups share the rest
PAPER_CUES = {"LiDAR only": 31.7, "LiDAR+radar": 20.7, "camera+LiDAR": 18.4,
              "camera+LiDAR+radar": 2.9}
CUE_ORDER = ("camera only", "LiDAR only", "radar only", "camera+LiDAR", "camera+radar",
             "LiDAR+radar", "camera+LiDAR+radar")
PAPER_PROMPT_WORDS = (20.2, 18.0)
HEATMAP_CLASSES = ("Pedestrian", "Car", "Cyclist", "truck")
STOPWORDS = frozenset("""a an the of to in on at is are was be by and or with from for as it its
that this which who whose than then there their them they he she his her near about into over
under up down out off one two three m s""".split())


# --------------------------------------------------------------------------------------
# Dataset statistics
# --------------------------------------------------------------------------------------
def cue_label(cues) -> str:
    """``("radar", "lidar")`` -> ``"LiDAR+radar"``; one cue -> ``"LiDAR only"``; None -> unknown."""
    if not cues:
        return "unknown"
    names = [CUE_NAMES[m] for m in MODALITIES if m in set(cues)]
    if not names:
        raise ValueError(f"unknown cue name(s) in {cues!r}: use camera, lidar, radar")
    return names[0] + " only" if len(names) == 1 else "+".join(names)


def prompt_words(prompt: str) -> list[str]:
    """Lower-case words of a prompt (numbers kept, punctuation dropped)."""
    return re.findall(r"[a-z0-9]+(?:\.[0-9]+)?", prompt.lower())


def prompt_length_stats(prompts) -> dict:
    lengths = [len(prompt_words(p)) for p in prompts if p]
    if not lengths:
        return {"count": 0, "mean": None, "median": None, "lengths": []}
    return {"count": len(lengths), "mean": float(np.mean(lengths)),
            "median": float(np.median(lengths)), "lengths": lengths}


def word_frequencies(prompts, top: int = 25, stopwords=STOPWORDS) -> list[tuple[str, int]]:
    """Most frequent words (stop words and pure numbers dropped), most frequent first."""
    c = Counter(w for p in prompts if p for w in prompt_words(p)
                if w not in stopwords and not w[0].isdigit())
    return sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))[:top]


def cue_distribution(cue_sets) -> dict:
    """Percent of prompts per required-cue group, in :data:`CUE_ORDER` (+ ``unknown``)."""
    labels = [cue_label(c) for c in cue_sets]
    n = len(labels)
    c = Counter(labels)
    order = [k for k in CUE_ORDER if k in c] + sorted(set(c) - set(CUE_ORDER))
    return {k: 100.0 * c[k] / n for k in order} if n else {}


def bev_histograms(xy_by_class: dict, bev_range=BEV_RANGE, cell: float = 2.0) -> dict:
    """Per class, counts of object centres on a BEV grid: ``(ny, nx)`` array, rows along y.

    The range is split into ``round(extent / cell)`` equal cells per axis (so the grid covers
    it exactly; cells are about ``cell`` metres)."""
    x0, x1, y0, y1 = bev_range
    xe = np.linspace(x0, x1, max(1, round((x1 - x0) / cell)) + 1)
    ye = np.linspace(y0, y1, max(1, round((y1 - y0) / cell)) + 1)
    out = {}
    for cls, xy in xy_by_class.items():
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        h, _, _ = np.histogram2d(xy[:, 1], xy[:, 0], bins=(ye, xe))
        out[cls] = h
    return out


def dataset_records(root, split=None, limit: int | None = None, radar="R5") -> dict:
    """Everything the dataset figures need, read once through :class:`t2s.data.vod.VoDRoot`.

    Returns ``{"frames", "prompts", "cues", "classes" (per referred object), "xy_by_class"}``.
    ``limit`` caps the number of frames (first frames of the chosen split(s)).
    """
    vr = root if isinstance(root, VoDRoot) else VoDRoot(root, radar=radar)
    ids = vr.ids if split is None else vr.splits[split]
    ids = list(ids)[:limit] if limit else list(ids)
    rec = {"frames": 0, "prompts": [], "cues": [], "classes": [], "xy_by_class": {}}
    for fid in ids:
        f = vr.frame(fid)
        rec["frames"] += 1
        if f.prompt:
            rec["prompts"].append(f.prompt)
        rec["cues"].append(tuple(f.cues) if f.cues else None)
        for cls, box in zip(f.classes, f.boxes):
            rec["classes"].append(str(cls))
            rec["xy_by_class"].setdefault(str(cls), []).append(box[:2].tolist())
    return rec


def plot_objects_per_class(classes) -> "Figure":
    c = Counter(classes).most_common()
    fig, ax = subplots(figsize=(6, 3))
    ax.bar([k for k, _ in c], [v for _, v in c], color="#4c72b0")
    ax.set_ylabel("referred objects")
    ax.set_title(f"Referred objects per class ({sum(v for _, v in c)} in all)")
    ax.tick_params(axis="x", rotation=45, labelsize=8)
    fig.tight_layout()
    return fig


def plot_prompt_lengths(stats: dict, paper=PAPER_PROMPT_WORDS) -> "Figure":
    fig, ax = subplots(figsize=(6, 3))
    lengths = stats["lengths"]
    if lengths:
        ax.hist(lengths, bins=range(0, max(lengths) + 2), color="#55a868", edgecolor="white")
        ax.axvline(stats["mean"], color="k", lw=1.5, label=f"mean {stats['mean']:.1f}")
        ax.axvline(stats["median"], color="k", ls="--", lw=1.5,
                   label=f"median {stats['median']:.0f}")
    if paper:
        ax.axvline(paper[0], color="#c44e52", lw=1, label=f"paper mean {paper[0]}")
        ax.axvline(paper[1], color="#c44e52", ls="--", lw=1, label=f"paper median {paper[1]:.0f}")
    ax.set_xlabel("words per prompt")
    ax.set_ylabel("prompts")
    ax.set_title(f"Prompt length ({stats['count']} prompts)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_cue_distribution(dist: dict, paper=PAPER_CUES) -> "Figure":
    keys = list(dict.fromkeys([*dist, *(paper or {})]))
    x = np.arange(len(keys))
    fig, ax = subplots(figsize=(7, 3))
    ax.bar(x - 0.2, [dist.get(k, 0.0) for k in keys], 0.4, label="this root", color="#4c72b0")
    if paper:
        ax.bar(x + 0.2, [paper.get(k, np.nan) for k in keys], 0.4, label="paper",
               color="#dd8452")
    ax.set_xticks(x, keys, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("% of prompts")
    ax.set_title("Required sensor cues")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_word_frequency(freqs) -> "Figure":
    fig, ax = subplots(figsize=(6, max(2.0, 0.22 * len(freqs) + 0.8)))
    words = [w for w, _ in freqs][::-1]
    ax.barh(words, [c for _, c in freqs][::-1], color="#8172b3")
    ax.set_xlabel("occurrences")
    ax.set_title("Most frequent words (stop words removed)")
    ax.tick_params(axis="y", labelsize=8)
    fig.tight_layout()
    return fig


def plot_bev_heatmaps(xy_by_class: dict, classes=HEATMAP_CLASSES, bev_range=BEV_RANGE,
                      cell: float = 2.0) -> "Figure":
    """Paper's BEV location figure: one heatmap per class, forward (x) up, left (+y) left."""
    hists = bev_histograms({c: xy_by_class.get(c, []) for c in classes}, bev_range, cell)
    x0, x1, y0, y1 = bev_range
    fig, axes = subplots(1, len(classes), figsize=(3.0 * len(classes), 3.4))
    for ax, cls in zip(np.atleast_1d(axes), classes):
        h = hists[cls]  # (ny, nx): rows y, columns x -> show x up, y to the left
        im = ax.imshow(h.T[::-1, ::-1], extent=(y1, y0, x0, x1), cmap="magma",
                       interpolation="nearest", aspect="equal", vmin=0,
                       vmax=max(1.0, float(h.max())))
        ax.set_title(f"{cls} (n={int(h.sum())})", fontsize=9)
        ax.set_xlabel("y (m)", fontsize=8)
        ax.set_ylabel("x (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------
# Training curves
# --------------------------------------------------------------------------------------
def read_train_log(path) -> list[dict]:
    """Records of a training ``log.jsonl`` (clear error naming the file and line)."""
    path = Path(path)
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{i}: not JSON ({e})") from None
    return out


def loss_series(records) -> dict:
    """``{loss name: (steps, values)}`` from the ``train`` events (numeric keys only; counts
    such as ``num_targets`` are not losses and are left out)."""
    skip = {"step", "epoch", "lr", "grad_norm", "step_s", "data_s", "train_time_s", "event"}
    series: dict = {}
    for r in records:
        if r.get("event") != "train":
            continue
        for k, v in r.items():
            if k not in skip and not k.startswith("num_") and isinstance(v, (int, float)):
                series.setdefault(k, ([], []))
                series[k][0].append(r["step"])
                series[k][1].append(v)
    return series


#: TSFormer's loss terms in the order they take colours (t2s.models.losses); a term keeps
#: its colour from run to run, other models' terms come after them
LOSS_ORDER = ("total", "ground", "aux", "heatmap", "cls", "l1", "giou", "class")
_AUX = re.compile(r"^(?P<base>.+)_aux(?P<k>\d+)$")
_AUX_STYLES = ("--", ":", "-.", (0, (5, 1, 1, 1)))


def _loss_key(name: str):
    """Sort key of a loss name: its term in :data:`LOSS_ORDER` (others alphabetical after),
    the term before its auxiliary copies, those by decoder layer."""
    m = _AUX.match(name)
    base, k = (m.group("base"), int(m.group("k"))) if m else (name, -1)
    return (LOSS_ORDER.index(base) if base in LOSS_ORDER else len(LOSS_ORDER), base, k)


def loss_styles(names) -> dict:
    """``{loss name: (colour, linestyle, linewidth)}``, a colour of its own for every name.

    Each term of :data:`LOSS_ORDER` has its own of tab10's hues, whatever else was logged;
    other terms take the two left, then tab20b's, alphabetically; a decoder layer's auxiliary copy
    ``<term>_aux<k>`` takes a lighter shade of its term's hue (tab20's light shade for layer
    0, between the two for layer 1, ...) and a dashed, dotted, ... line."""
    from matplotlib import colormaps

    names = sorted(dict.fromkeys(names), key=_loss_key)
    others = sorted({_loss_key(n)[1] for n in names} - set(LOSS_ORDER))
    bases = [*LOSS_ORDER, *others]        # a known term's hue never depends on the others
    tab20, tab20b = colormaps["tab20"].colors, colormaps["tab20b"].colors

    def shades(i):   # (dark, light): tab20 holds tab10's hues (even) and their light shades
        pal, j = (tab20, i) if i < 10 else (tab20b, (i - 10) % 10)
        return np.array(pal[2 * j]), np.array(pal[2 * j + 1])
    out = {}
    for n in names:
        _, base, k = _loss_key(n)
        dark, light = shades(bases.index(base))
        if k < 0:
            out[n] = (tuple(map(float, dark)), "-", 2.2 if n == "total" else 1.3)
        else:
            f = (1.0, 0.5, 0.75, 0.25)[k % 4]
            out[n] = (tuple(map(float, dark + f * (light - dark))),
                      _AUX_STYLES[k % len(_AUX_STYLES)], 1.0)
    return out


def plot_loss_curves(records) -> "Figure":
    """Every loss term of the ``train`` events against the step (log scale); each name its
    own colour (:func:`loss_styles`), the legend outside the axes, on the right."""
    series = loss_series(records)
    styles = loss_styles(series)
    ncol = 1 if len(series) <= 12 else 2
    fig, ax = subplots(figsize=(6.0 + 1.3 * ncol, 3.4))
    for k, (colour, ls, lw) in styles.items():
        s, v = series[k]
        ax.plot(s, v, color=colour, ls=ls, lw=lw, label=k, zorder=3 if k == "total" else 2)
    ax.set_xlabel("step")
    ax.set_ylabel("loss (log scale)")
    ax.set_yscale("log")
    ax.set_title("Training losses")
    ax.grid(True, which="major", lw=0.4, alpha=0.5)
    if series:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  fontsize=7, ncol=ncol, frameon=False, handlelength=2.6)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------
# The paper's ablation tables from a sweep's results
# --------------------------------------------------------------------------------------
REGION_COLUMNS = ("EAA.mAP", "EAA.mAOS", "DCA.mAP", "DCA.mAOS")
CLASS_COLUMNS = tuple(f"{r}.{c}" for r in ("EAA", "DCA")
                      for c in ("Car", "Pedestrian", "Cyclist", "mAP", "mAOS"))
SAMPLER_NAMES = {"detr3d": "DETR3D Sampler", "mafs": "MAFS", "lrps": "LRPS (Ours)"}
FUSION_NAMES = {"sum": "Sum Fusion", "concat_mlp": "Concat-MLP Fusion",
                "cross_attention": "Cross-Attention Fusion", "gmu": "GMU",
                "se": "SE-style Gated Fusion", "spma": "SPMA (Ours)"}
LRPS_NAMES = {"lrps:no_modulation": "w/o Mod. Factor (plain deformable)",
              "lrps:shared_projection": "Shared text projection (phi_m -> phi)",
              "lrps:fixed_temperature": "Fixed temperature (tau_m = 1)",
              "lrps:modulation_after_softmax": "Modulation after Softmax",
              "lrps": "Full LRPS (Ours)"}
TABLES = {
    "sensors": "Table 3: sensor configurations with and without text",
    "lrps_spma": "Table 4: LRPS x SPMA (C+L+R5; baseline MAFS + sum)",
    "samplers": "Table 5: feature samplers (C+L+R5, SPMA fusion)",
    "fusions": "Table 6: fusion strategies (C+L+R5, LRPS sampler)",
    "lrps_internals": "Table 7: LRPS internals (C+L+R5)",
    "spma_internals": "Table 8: SPMA internals (C+L+R5)",
    "dropout": "Modality dropout at inference (C+L+R5 model)",
}


def _spma_variant(row) -> str:
    if row.get("gate") == "uniform":
        return "w/o modality gate (uniform weights)"
    if row.get("gate") == "per_query":
        return "Per-query gate (vs. sample-level)"
    if row.get("text_ca") is False or str(row.get("text_ca")).lower() == "false":
        return "w/o Text CA"
    k = int(row.get("topk", 2))
    return "Soft gating only (Top-K disabled)" if k == 0 else f"Top-K selection, K={k}"


def _mark(flag: bool) -> str:
    return "yes" if flag else "no"


def _num(v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def paper_table(results: dict, kind: str | None = None) -> tuple[list[str], list[list]]:
    """Rows of a paper table from sweep results: ``(header, rows)`` (numbers as floats or
    None for failed/missing runs). ``kind`` defaults to the sweep's ``table`` entry."""
    kind = kind or results.get("table")
    if kind not in TABLES:
        raise ValueError(f"unknown table {kind!r}; choose one of {sorted(TABLES)}")
    rows = results["rows"]
    metric = lambda r, c: _num(r.get(c)) if r.get("status") == "ok" else None  # noqa: E731
    if kind == "sensors":
        head = ["Sensors", "Text Encoder", *CLASS_COLUMNS]
        body = [[r.get("sensors"), "No Text" if r.get("text_encoder") == "none"
                 else (str(r.get("text_encoder")).upper() or "(preset's)"),
                 *[metric(r, c) for c in CLASS_COLUMNS]]
                for r in rows]
    elif kind == "lrps_spma":
        head = ["LRPS", "SPMA", *REGION_COLUMNS]
        body = [[_mark(str(r.get("sampler", "")).startswith("lrps")),
                 _mark(str(r.get("fusion", "")).startswith("spma")),
                 *[metric(r, c) for c in REGION_COLUMNS]] for r in rows]
        body.sort(key=lambda b: (b[0] == "yes") * 1 + (b[1] == "yes") * 1.5)
    elif kind in ("samplers", "fusions", "lrps_internals"):
        title, key, names = {"samplers": ("Samplers", "sampler", SAMPLER_NAMES),
                             "fusions": ("Fusion Strategies", "fusion", FUSION_NAMES),
                             "lrps_internals": ("Variant", "sampler", LRPS_NAMES)}[kind]
        head = [title, *REGION_COLUMNS]
        order = list(names)
        rows = sorted(rows, key=lambda r: order.index(r[key]) if r.get(key) in order
                      else len(order))
        body = [[names.get(r.get(key), r.get(key)), *[metric(r, c) for c in REGION_COLUMNS]]
                for r in rows]
    elif kind == "spma_internals":
        head = ["Variant", *REGION_COLUMNS]
        body = [[_spma_variant(r), *[metric(r, c) for c in REGION_COLUMNS]] for r in rows]
    else:  # dropout: every ok run x every dropped modality it evaluated
        head = ["Run", "Inference sensors", "EAA.mAP", "delta EAA.mAP", "DCA.mAP",
                "delta DCA.mAP"]
        body = []
        for r in rows:
            full = (metric(r, "EAA.mAP"), metric(r, "DCA.mAP"))
            body.append([r["run"], "all", full[0], 0.0 if full[0] is not None else None,
                         full[1], 0.0 if full[1] is not None else None])
            drops = sorted({k.split(".")[1] for k in r if k.startswith("dropout.")})
            for d in drops:
                e, c = metric(r, f"dropout.{d}.EAA.mAP"), metric(r, f"dropout.{d}.DCA.mAP")
                body.append([r["run"], d, e,
                             None if e is None or full[0] is None else e - full[0], c,
                             None if c is None or full[1] is None else c - full[1]])
    return head, body


def table_markdown(head, body, title: str | None = None, digits: int = 3) -> str:
    """Markdown of a table; numbers with ``digits`` decimals, missing values as ``-``."""
    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        return str(v).replace("|", "\\|")
    lines = ([f"**{title}**", ""] if title else []) + [
        "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def table_csv(head, body) -> str:
    import csv
    import io
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    w.writerows([["" if v is None else v for v in row] for row in body])
    return buf.getvalue()


def _overlap(a, b) -> float:
    """Area shared by two display-space boxes ``(x0, y0, x1, y1)``."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return max(0.0, w) * max(0.0, h)


def place_labels(ax, xy, labels, colours=None, fontsize: float = 7, pad: float = 2.0) -> list:
    """Annotate the data points ``xy`` with ``labels`` so that no label covers another label
    or a point (a simple repel): each label, in turn, takes the first free spot on rings of
    8 positions around its point (nearest ring first; a thin leader line from the second
    ring on), else the spot that overlaps least; spots leaving the axes count as taken.
    ``colours``: one per label (its point's), else black. Call after the axes' limits and
    the figure's layout are final. Returns the annotations."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = ax.figure
    renderer = (fig.canvas if hasattr(fig.canvas, "get_renderer")
                else FigureCanvasAgg(fig)).get_renderer()
    pts = ax.transData.transform(np.asarray(xy, float).reshape(-1, 2))
    scale = fig.dpi / 72.0                                  # points -> pixels
    r_pt = 4.0                                              # a marker's half size (points)
    taken = [(x - r_pt * scale, y - r_pt * scale, x + r_pt * scale, y + r_pt * scale)
             for x, y in pts]
    frame = ax.get_window_extent(renderer)
    dirs = [(1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1)]
    out = []
    colours = list(colours) if colours is not None else ["k"] * len(pts)
    for (px, py), text, colour in zip(pts, labels, colours):
        probe = ax.text(0.5, 0.5, text, fontsize=fontsize, transform=ax.transAxes)
        bb = probe.get_window_extent(renderer)
        probe.remove()
        w, h = bb.width + 2 * pad * scale, bb.height + 2 * pad * scale
        best = None
        for ring in (6.0, 16.0, 28.0, 42.0, 58.0):
            for dx, dy in dirs:
                cx = px + dx * ring * scale + (w / 2 if dx > 0 else -w / 2 if dx < 0 else 0)
                cy = py + dy * ring * scale + (h / 2 if dy > 0 else -h / 2 if dy < 0 else 0)
                box = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
                cost = sum(_overlap(box, t) for t in taken)
                if box[0] < frame.x0 or box[2] > frame.x1 or box[1] < frame.y0 \
                        or box[3] > frame.y1:
                    cost += w * h
                if best is None or cost < best[0]:
                    best = (cost, box, ring, (cx - px) / scale, (cy - py) / scale)
                if cost == 0:
                    break
            if best[0] == 0:
                break
        _, box, ring, ox, oy = best
        taken.append(box)
        arrow = dict(arrowstyle="-", lw=0.5, color="0.5", shrinkA=0, shrinkB=3) \
            if ring > 6.0 else None
        out.append(ax.annotate(text, ax.transData.inverted().transform((px, py)),
                               xytext=(ox, oy), textcoords="offset points", ha="center",
                               va="center", fontsize=fontsize, color=colour,
                               arrowprops=arrow))
    return out


def plot_accuracy_latency(rows, label_keys=("run",)) -> "Figure":
    """EAA mAP against latency (ms per frame) for every ok run (paper Fig. stat_figures a):
    a colour per run, labels placed clear of each other and of the points
    (:func:`place_labels`)."""
    from matplotlib import colormaps

    pts = [(r, _num(r.get("latency_ms")), _num(r.get("EAA.mAP"))) for r in rows
           if r.get("status") == "ok"]
    pts = [p for p in pts if p[1] is not None and p[2] is not None]
    fig, ax = subplots(figsize=(6.5, 4.0))
    colours = colormaps["tab10" if len(pts) <= 10 else "tab20"].colors
    for i, (_, lat, ap) in enumerate(pts):
        ax.scatter(lat, ap, s=30, color=colours[i % len(colours)], zorder=3)
    ax.set_xlabel("latency (ms / frame)")
    ax.set_ylabel("EAA mAP (3D AP R11, %)")
    ax.set_title("Accuracy against latency" + ("" if pts else " (no timed runs)"))
    if pts:
        xs, ys = np.array([p[1] for p in pts]), np.array([p[2] for p in pts])
        for lo, hi, setter in ((xs.min(), xs.max(), ax.set_xlim),
                               (ys.min(), ys.max(), ax.set_ylim)):
            span = (hi - lo) or max(abs(hi), 1.0) * 0.1
            setter(lo - 0.35 * span, hi + 0.35 * span)   # room for the labels inside
    fig.tight_layout()
    place_labels(ax, [(p[1], p[2]) for p in pts],
                 [" ".join(str(r.get(k)) for k in label_keys) for r, _, _ in pts],
                 [colours[i % len(colours)] for i in range(len(pts))])
    return fig


def cue_gains(rows, full: dict, baseline: dict, metric="mAP") -> dict:
    """Per required-cue group, ``full - baseline`` of ``by_cue.<group>.<metric>``; the two
    runs are picked by parameter values, e.g. ``full={"sampler": "lrps", "fusion": "spma"}``."""
    def pick(sel):
        hits = [r for r in rows if r.get("status") == "ok"
                and all(str(r.get(k)) == str(v) for k, v in sel.items())]
        if len(hits) != 1:
            raise ValueError(f"{'no' if not hits else len(hits)} finished run"
                             f"{'s' if hits else ''} with {sel}: pick exactly one run")
        return hits[0]
    a, b = pick(full), pick(baseline)
    groups = sorted({k.split(".")[1] for k in a if k.startswith("by_cue.")},
                    key=lambda g: CUE_ORDER.index(g) if g in CUE_ORDER else len(CUE_ORDER))
    out = {}
    for g in groups:
        x, y = _num(a.get(f"by_cue.{g}.{metric}")), _num(b.get(f"by_cue.{g}.{metric}"))
        out[g] = None if x is None or y is None else x - y
    return out


def plot_cue_gains(gains: dict, title="Gain by required cue (full - baseline)") -> "Figure":
    fig, ax = subplots(figsize=(6.5, 3))
    keys = list(gains)
    vals = [gains[k] if gains[k] is not None else 0.0 for k in keys]
    ax.bar(keys, vals, color=["#55a868" if v >= 0 else "#c44e52" for v in vals])
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("delta mAP")
    ax.set_title(title)
    ax.tick_params(axis="x", rotation=30, labelsize=8)
    fig.tight_layout()
    return fig


def plot_dropout(head, body) -> "Figure":
    """Bars of EAA mAP per inference sensor set, one group per run (paper Fig. b)."""
    runs = list(dict.fromkeys(b[0] for b in body))
    sets = list(dict.fromkeys(b[1] for b in body))
    fig, ax = subplots(figsize=(6.5, 3))
    w = 0.8 / max(1, len(sets))
    for j, s in enumerate(sets):
        vals = [next((b[2] for b in body if b[0] == r and b[1] == s and b[2] is not None),
                     np.nan) for r in runs]
        ax.bar(np.arange(len(runs)) + j * w, vals, w, label=s)
    ax.set_xticks(np.arange(len(runs)) + 0.4 - w / 2, runs, fontsize=7)
    ax.set_ylabel("EAA mAP")
    ax.set_title("Modality dropout at inference")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


VERDICT_COLORS = {"separated (+)": "#55a868", "separated (-)": "#c44e52"}


def plot_paired_differences(pairs, title: str | None = None) -> "Figure":
    """Forest plot of paired differences (``t2s.eval.compare.paired_table`` rows): one panel
    per metric (two a row), one row per ``arm - baseline`` pair, the 95 % interval as a bar
    (green / red when it excludes 0 above / below, grey otherwise), the mean as a dot, 0
    marked by a vertical line; a pair without an interval (one common seed) is a hollow dot."""
    pairs = list(pairs)
    metrics = list(dict.fromkeys(p["metric"] for p in pairs))
    labels = list(dict.fromkeys(p["pair"] for p in pairs))
    if not pairs:
        fig, ax = subplots(figsize=(5.0, 1.6))
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_yticks([])
        ax.set_title(title or "Paired differences (no pairs: one arm, or no common seed)")
        fig.tight_layout()
        return fig
    n_of = {}
    for p in pairs:
        n_of.setdefault(p["pair"], p["n"])
    ncols = min(2, len(metrics))
    nrows = -(-len(metrics) // ncols)
    fig, axes = subplots(nrows, ncols, figsize=(2.2 + 3.6 * ncols,
                                                (0.9 + 0.45 * len(labels)) * nrows + 0.3),
                         sharey=True, squeeze=False)
    axes = list(axes.ravel())
    for ax in axes[len(metrics):]:
        fig.delaxes(ax)
    for ax, metric in zip(axes, metrics):
        xs = [0.0]
        for p in (p for p in pairs if p["metric"] == metric):
            y = labels.index(p["pair"])
            color = VERDICT_COLORS.get(p.get("verdict"), "#8c8c8c")
            xs.append(p["mean"])
            if p.get("ci95") is not None:
                lo, hi = p["ci95"]
                xs += [lo, hi]
                ax.barh(y, hi - lo, left=lo, height=0.5, color=color, alpha=0.55)
                ax.plot([lo, hi], [y, y], "|", color=color, ms=12)
                ax.plot([p["mean"]], [y], "o", color="k", ms=4)
            else:
                ax.plot([p["mean"]], [y], "o", mfc="white", color="k", ms=5)
                ax.annotate(" no interval", (p["mean"], y), fontsize=7, va="center")
        lo, hi = min(xs), max(xs)
        pad = 0.12 * (hi - lo) if hi > lo else 1.0
        ax.set_xlim(lo - pad, hi + pad)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlabel(f"{metric}: arm - baseline")
    ax0 = axes[0]
    ax0.set_yticks(range(len(labels)), [f"{k}  (n={n_of[k]})" for k in labels], fontsize=8)
    ax0.set_ylim(len(labels) - 0.5, -0.5)   # the first pair at the top
    for ax in axes[:len(metrics)]:
        ax.tick_params(axis="y", labelsize=8)
    fig.suptitle(title or "Paired differences over seeds, 95 % t-intervals", fontsize=10)
    fig.tight_layout()
    return fig
