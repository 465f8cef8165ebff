"""Figures a reader does not squint at: every loss term its own colour and the legend off the
curves; the sampling figure's panels side by side with metre axes; progressive views name
their sensor set; accuracy-vs-latency labels clear of each other and of the points."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from matplotlib.text import Text

from t2s.viz import heatmaps, plots
from t2s.viz.canvas import to_png

LITE_TERMS = ["total", "ground", "aux", "heatmap", "cls", "l1", "giou", "class",
              *[f"{t}_aux{k}" for t in ("cls", "l1", "giou", "class") for k in (0, 1)]]


def _log(names, steps=40):
    return [{"event": "train", "step": s, "lr": 1e-3, "num_targets": 4.0,
             **{n: 1.0 + i + 1.0 / s for i, n in enumerate(names)}} for s in range(1, steps)]


def test_every_loss_term_has_its_own_colour_whatever_else_was_logged():
    styles = plots.loss_styles(LITE_TERMS + ["keep", "completion"])
    colours = [v[0] for v in styles.values()]
    assert len(set(colours)) == len(colours)           # no two names share a colour
    assert styles["cls"][0] != styles["heatmap"][0] and styles["total"][0] != styles["aux"][0]
    assert styles["cls_aux0"][1] == "--" and styles["cls_aux1"][1] == ":"
    # a term's colour is fixed: the same in a run that logs fewer terms
    few = plots.loss_styles(["total", "cls", "heatmap"])
    assert all(few[k] == styles[k] for k in few)


def _renderer(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    assert to_png(fig)[:4] == b"\x89PNG"
    canvas = fig.canvas if hasattr(fig.canvas, "get_renderer") else FigureCanvasAgg(fig)
    fig.draw_without_rendering()
    return canvas.get_renderer()


def test_loss_legend_sits_outside_the_axes():
    fig = plots.plot_loss_curves(_log(LITE_TERMS))
    ax = fig.axes[0]
    r = _renderer(fig)
    legend = ax.get_legend()
    assert legend is not None and len(legend.get_texts()) == len(LITE_TERMS)
    assert legend.get_window_extent(r).x0 >= ax.get_window_extent(r).x1
    fig_box = fig.bbox
    assert legend.get_window_extent(r).x1 <= fig_box.x1 + 1     # not cut off
    lines = {ln.get_label(): ln.get_color() for ln in ax.get_lines()}
    assert len(set(map(str, lines.values()))) == len(lines)


def _boxes_overlap(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


@pytest.mark.parametrize("spread", [0.0, 0.5, 4.0])
def test_accuracy_latency_labels_do_not_overlap(spread):
    """Eight runs bunched together (the CI sweep's four sit within 2 ms and 0.02 mAP),
    even on one spot: no label covers another label or a point, all inside the axes."""
    rng = np.random.default_rng(1)
    rows = [{"run": f"fusion={f},seed={s}", "status": "ok",
             "latency_ms": 100 + spread * rng.random(), "EAA.mAP": 30 + spread * rng.random()}
            for f, s in itertools.product(("sum", "spma", "gmu", "concat_mlp"), (0, 1))]
    rows.append({"run": "failed", "status": "failed"})
    fig = plots.plot_accuracy_latency(rows)
    ax = fig.axes[0]
    r = _renderer(fig)
    texts = [t for t in ax.texts]
    assert sorted(t.get_text() for t in texts) == sorted(x["run"] for x in rows[:-1])
    boxes = [Text.get_window_extent(t, r) for t in texts]   # the text, not its leader line
    for a, b in itertools.combinations(boxes, 2):
        assert not _boxes_overlap(a, b)
    pts = ax.transData.transform([(x["latency_ms"], x["EAA.mAP"]) for x in rows[:-1]])
    for box in boxes:
        assert not any(box.contains(x, y) for x, y in pts)
    frame = ax.get_window_extent(r)
    assert all(frame.x0 <= b.x0 and b.x1 <= frame.x1 and frame.y0 <= b.y0 and b.y1 <= frame.y1
               for b in boxes)
    assert "%" in ax.get_ylabel() and "ms" in ax.get_xlabel()


def test_accuracy_latency_without_runs():
    fig = plots.plot_accuracy_latency([])
    assert "no timed runs" in fig.axes[0].get_title()


def test_sampling_panels_side_by_side_with_metre_axes():
    xy = np.array([[10.0, 1.0], [12.0, -2.0]])
    fig = heatmaps.plot_sampling({"LRPS (8 steps)": (xy, np.ones(2)), "MAFS": None},
                                 boxes=np.array([[10, 0, -1, 4, 2, 1.5, 0.0]]),
                                 lidar=np.zeros((5, 4)), title="prompt: the car")
    a, b = fig.axes
    assert a.get_position().x1 <= b.get_position().x0             # side by side
    assert a.get_xlabel() == b.get_xlabel() == "y (m, left +)"
    assert a.get_ylabel() == "x (m, forward)"
    assert a.get_title() == "LRPS (8 steps): 2 sampling points"
    assert "no sampling points" in " ".join(t.get_text() for t in b.texts)
    assert a.get_xlim() == b.get_xlim() and a.get_ylim() == b.get_ylim()


def test_frame_title_names_the_sensor_set(vod_example):
    from t2s.viz.explorer import NO_MODEL, Explorer
    from t2s.viz.frame import sensor_set
    assert sensor_set(("camera", "lidar", "radar"), "R5") == "C+L+R5"
    assert sensor_set(("lidar",)) == "L"
    ex = Explorer(vod_example, {}, radar="R1")
    for sensors in ("C", "C+L", "C+L+R5", "L+R5"):
        fig = ex.view("00549", "", NO_MODEL, sensors)["figure"]
        title = fig._suptitle.get_text()
        head = title.splitlines()[0]
        drawn = sensors.replace("R5", "R1")        # the root's radar is R1
        assert f"sensors {drawn} (" in head, head
        assert ("LiDAR" in head) == ("L" in sensors.split("+")), head
        assert head.endswith("ground truth only")
