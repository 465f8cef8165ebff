"""Figures reach the reader: drawn without pyplot's global state, displayed as PNG outputs
whatever matplotlib backend the kernel runs, and present in papermill's output notebooks."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))


@pytest.fixture
def no_pyplot(monkeypatch):
    """pyplot's figure factories raise: code under test must build its own Figures."""
    import matplotlib.pyplot as plt

    def refuse(*a, **k):
        raise AssertionError("pyplot's global figure state was used")
    for name in ("figure", "subplots", "gcf", "gca", "subplot", "show"):
        monkeypatch.setattr(plt, name, refuse)
    plt.close("all")
    yield plt
    assert plt.get_fignums() == [], "a figure was registered with pyplot"


@pytest.fixture
def displayed(monkeypatch):
    """Everything passed to IPython's display(), in order."""
    import IPython.display
    shown = []
    monkeypatch.setattr(IPython.display, "display", lambda *objs, **k: shown.extend(objs))
    return shown


PNG = b"\x89PNG\r\n\x1a\n"


def _png(obj) -> bytes:
    data = obj.data                      # the raw bytes IPython sends as image/png
    assert isinstance(data, bytes) and data[:8] == PNG
    return data


def test_plots_and_heatmaps_draw_without_pyplot(no_pyplot):
    from t2s.viz import heatmaps, plots
    figs = [plots.plot_objects_per_class(["Car", "Car", "Pedestrian"]),
            plots.plot_prompt_lengths(plots.prompt_length_stats(["a red car", "the cyclist"])),
            plots.plot_cue_distribution({"LiDAR only": 60.0, "LiDAR+radar": 40.0}),
            plots.plot_word_frequency([("car", 3), ("red", 2)]),
            plots.plot_bev_heatmaps({"Car": [[10.0, 2.0]]}),
            plots.plot_loss_curves([{"event": "train", "step": 1, "total": 2.0}]),
            plots.plot_cue_gains({"LiDAR only": 1.5, "LiDAR+radar": -0.5}),
            plots.plot_dropout(["run", "set", "mAP"], [("a", "C+L+R5", 10.0), ("a", "L", 5.0)]),
            plots.plot_accuracy_latency([]),
            heatmaps.plot_bev_responses({"lidar": np.ones((8, 8))}, np.zeros((0, 7))),
            heatmaps.plot_sampling({"LRPS": (np.zeros((3, 2)), np.ones(3))}),
            heatmaps.plot_gates({"LiDAR only": {"lidar": 0.7, "radar": 0.3}})]
    from matplotlib.figure import Figure

    from t2s.viz.canvas import to_png
    for fig in figs:
        assert isinstance(fig, Figure)
        assert to_png(fig)[:4] == b"\x89PNG"


def test_frame_and_explorer_views_draw_without_pyplot(vod_example, no_pyplot):
    from t2s.viz.explorer import NO_MODEL, Explorer
    ex = Explorer(vod_example, {}, radar="R1")
    r = ex.view("00549", "", NO_MODEL, "C+L+R5")
    assert len(r["figure"].axes) >= 2
    frame = ex.root.frame("01047")
    fig = ex._figure_2d(frame, ("lidar", "radar"), frame.boxes[:1])
    assert len(fig.axes) >= 1


def test_show_figure_displays_the_written_png_under_agg(tmp_path, displayed, no_pyplot):
    import matplotlib
    matplotlib.use("Agg")  # what MPLBACKEND=Agg gives papermill and nbval kernels
    from t2s import notebook_params as nbp
    from t2s.viz.plots import plot_objects_per_class
    P = nbp.Params({"x": 1})
    P.run_dir = str(tmp_path)
    path = nbp.show_figure(P, plot_objects_per_class(["Car"]), "classes.png")
    assert len(displayed) == 1
    assert _png(displayed[0]) == path.read_bytes()
    with pytest.raises(TypeError, match="plotly"):
        nbp.show_figure(P, object(), "x.png")


def test_explorer_widget_shows_pngs_as_widget_values_not_outputs(vod_example, displayed,
                                                                  no_pyplot):
    """The explorer's figures are Image widget values: nothing is displayed (no output goes
    into an Output widget, which can hang nbclient: t2s.viz.explorer.build_explorer)."""
    pytest.importorskip("ipywidgets")
    import ipywidgets as w

    from t2s.viz.explorer import Explorer, build_explorer
    ex = Explorer(vod_example, {}, radar="R1")
    ui = build_explorer(ex, display_figures=True)
    frame_w, prompt_w, _, sensors_w, view3d_w = ui.children[:5]
    images = [c for c in ui.children if isinstance(c, w.Image)]
    assert len(images) == 2
    first = bytes(images[0].value)
    assert first[:8] == PNG and len(first) > 10_000
    sensors_w.value = "L+R5"
    frame_w.value = "01047"
    assert bytes(images[0].value) != first and bytes(images[0].value)[:8] == PNG
    assert bytes(images[1].value) == b"" and images[1].layout.display == "none"  # no model: no panel
    assert "01047" in ui.children[5].value
    assert displayed == []                         # nothing sent as an output
    outputs = [c for c in ui.children if isinstance(c, w.Output)]
    assert len(outputs) == 1 and outputs[0].outputs == ()
    view3d_w.value = True                          # the 3D view, only when asked for
    assert [type(o).__name__ for o in displayed] == ["dict"]


def test_notebooks_show_figures_through_show_figure():
    """No notebook relies on plt.show() or switches the backend (which hid every figure)."""
    for nb_path in NOTEBOOKS:
        nb = json.loads(nb_path.read_text(encoding="utf-8"))
        for cell in nb["cells"]:
            src = "".join(cell["source"])
            assert "plt.show" not in src and "matplotlib.use" not in src, nb_path.name
    for py in (REPO / "t2s").rglob("*.py"):
        assert "matplotlib.use(" not in py.read_text(encoding="utf-8"), py


FIGURE_CALL = re.compile(r"\b(show_figure\(|save_figure\(.*\.png)")


def figure_cells(nb: dict) -> list:
    """Code cells that make a figure: they show one, or write one as PNG."""
    return [c for c in nb["cells"] if c["cell_type"] == "code"
            and FIGURE_CALL.search("".join(c["source"]))]


def _images(cell) -> int:
    return sum("image/png" in o.get("data", {}) for o in cell.get("outputs", []))


@pytest.mark.slow
@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=lambda p: p.stem)
def test_papermill_output_holds_an_image_in_every_figure_cell(nb_path, tmp_path):
    """Each notebook, run by papermill with its default parameters (as CI and the demo run
    them, MPLBACKEND=Agg), has at least one ``image/png`` output in each figure cell."""
    nb = json.loads(nb_path.read_text(encoding="utf-8"))
    cells = figure_cells(nb)
    assert cells, f"{nb_path.name} shows no figure"
    out = tmp_path / nb_path.name
    env = {**os.environ, "MPLBACKEND": "Agg", "OPEN3D_DISABLE_WEB_VISUALIZER": "true"}
    cmd = [sys.executable, "-m", "papermill", str(nb_path), str(out), "--cwd", str(REPO),
           "-k", "python3", "--no-progress-bar", "--execution-timeout", "300",
           "-p", "out_dir", str(tmp_path / "run")]
    # a notebook runs in 10-45 s here; a cell over 300 s is a hung kernel client and fails
    # with papermill's message naming the cell (no retry: notebook 05 hung this way when its
    # explorer sent figures into an Output widget, see the widget-state check below)
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    except subprocess.TimeoutExpired as exc:
        res = subprocess.CompletedProcess(cmd, -9, "", f"papermill timed out: {exc}")
    assert res.returncode == 0, res.stderr[-3000:]
    done = json.loads(out.read_text(encoding="utf-8"))
    missing = [i for i, c in enumerate(done["cells"])
               if c in figure_cells(done) and _images(c) == 0]
    assert not missing, f"{nb_path.name}: figure cells without an image output: {missing}"
    assert sum(_images(c) for c in done["cells"]) >= len(cells)
    assert list((tmp_path / "run").glob("*.png")), "the PNG files were not written"
    assert not output_widget_outputs(done), (
        f"{nb_path.name}: outputs went into an Output widget (nbclient, which mimics Output "
        f"widgets, can then wait forever for a cell's reply): {output_widget_outputs(done)}")


def output_widget_outputs(nb: dict) -> dict:
    """``{model id: outputs}`` of the Output widgets whose saved state holds outputs."""
    state = (nb.get("metadata", {}).get("widgets", {})
             .get("application/vnd.jupyter.widget-state+json", {}).get("state", {}))
    return {k: v["state"]["outputs"] for k, v in state.items()
            if v.get("model_name") == "OutputModel" and v.get("state", {}).get("outputs")}
