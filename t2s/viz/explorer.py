"""The interactive explorer of notebooks/05_explorer: pick a frame (or type a new prompt for
it), a checkpoint and a sensor set; see the image with ground-truth and predicted boxes, the
BEV with LiDAR, radar and velocity arrows, a 3D view, the SPMA gates and the LRPS sampling
points.

The work is done by plain functions (:meth:`Explorer.view`) that return figures and numbers;
the ipywidgets layer (:func:`build_explorer`) only wires widgets to them, so the callbacks are
tested headless: build the widgets, set a child widget's value, read ``.result``
(REFERENCE.md §7). Figures reach the browser as Image widget values, never as outputs sent
into an Output widget (that can hang headless runs: :func:`build_explorer`).
"""
from __future__ import annotations

import numpy as np
from matplotlib.patches import Polygon

from ..data.vod import VoDRoot, with_prompt
from ..geometry import box_corners, project_to_image, transform_points
from ..notebook_params import resolve
from ..sensors import parse_sensors
from .canvas import subplots, to_png
from .frame import EDGES, draw_frame
from .heatmaps import _bev_axes, _draw_boxes, sampling_points, top_queries
from .scene3d import display_plotly, frame_geometries, to_plotly

NO_MODEL = "(ground truth only)"
SENSOR_SETS = ("C+L+R5", "L+R5", "C+L", "C+R5", "L", "C", "R5")


class Explorer:
    """State of the explorer: a data root and named predictors.

    ``predictors``: ``{name: callable(frame, sensors) -> dict}`` returning ``outputs`` (the
    model's output dict), ``detections`` (one frame's ``{boxes, scores, labels}``),
    ``modalities`` (the model's), ``point_range`` and ``dropped``; raising ValueError when it
    cannot run on ``sensors``. :func:`t2s.workbench.predictors` makes them from run folders;
    the explorer never loads a model itself.
    """

    def __init__(self, root, predictors: dict | None = None, radar: str = "R5",
                 top_k: int = 3):
        self.root = root if isinstance(root, VoDRoot) else VoDRoot(resolve(root), radar=radar)
        self.predictors = dict(predictors or {})
        self.top_k = top_k

    @property
    def frame_ids(self) -> list:
        return list(self.root.ids)

    @property
    def checkpoints(self) -> list:
        """The names offered in the model menu."""
        return list(self.predictors)

    def view(self, frame_id, prompt: str = "", checkpoint: str = NO_MODEL,
             sensors: str = "C+L+R5") -> dict:
        """Everything one explorer state shows, as plain objects.

        Returns ``{"frame", "prompt", "sensors", "detections" ({boxes, scores, labels} or
        None), "gates" ({modality: weight} or None), "sampling" ((K, 2) metres, (K,) weights)
        or None, "figure" (matplotlib: image + BEV), "figure_3d" (plotly), "figure_model"
        (gates + sampling points, or None), "message"}``.
        """
        frame = with_prompt(self.root.frame(frame_id), prompt.strip() or None)
        mods = parse_sensors(sensors)[0]
        res = {"frame": frame, "prompt": frame.prompt, "sensors": sensors, "detections": None,
               "gates": None, "sampling": None, "figure_model": None, "message": ""}
        pred = None
        if checkpoint not in (None, "", NO_MODEL):
            if checkpoint not in self.predictors:
                raise KeyError(f"unknown model {checkpoint!r}; known: {sorted(self.predictors)}")
            try:
                pred = self.predictors[checkpoint](frame, sensors)
            except ValueError as e:   # no shared sensor, heatmap queries without a BEV sensor
                res["message"] = f"{checkpoint} cannot run on {sensors}: {e}"
        if pred is not None:
            out, d = pred["outputs"], pred["detections"]
            res["detections"] = {k: (v.cpu().numpy() if hasattr(v, "cpu") else np.asarray(v))
                                 for k, v in d.items()}
            g = out["extras"].get("gates")
            if g is not None:
                res["gates"] = {m: float(g[0, j]) for j, m in enumerate(pred["modalities"])}
            res["sampling"] = self._sampling(out, pred["point_range"])
            drop = pred["dropped"]
            res["message"] = (f"{checkpoint}: {len(res['detections']['boxes'])} boxes kept"
                              + (f", dropped {'+'.join(drop)}" if drop else ""))
        boxes = res["detections"]["boxes"][: self.top_k] if pred is not None else None
        note = (f"model {checkpoint}" if pred is not None else "ground truth only"
                if checkpoint in (None, "", NO_MODEL) else f"model {checkpoint} cannot run")
        res["figure"] = self._figure_2d(frame, mods, boxes, note=note)
        res["figure_3d"] = to_plotly(frame_geometries(frame, mods, boxes),
                                     title=f"frame {frame.frame_id}")
        if pred is not None:
            res["figure_model"] = self._figure_model(res, frame)
        return res

    @staticmethod
    def _sampling(out, point_range):
        bev = [m for m in ("lidar", "radar") if m in out["extras"].get("sampling", {})]
        if not bev:
            return None
        q = top_queries(out, 0, 1)
        try:
            return sampling_points(out, bev[0], q, point_range)
        except ValueError:
            return None

    def _figure_2d(self, frame, mods, pred, note=None):
        fig = draw_frame(frame, mods, width_px=1100, note=note)
        if pred is not None and len(pred):
            ax_bev = fig.axes[1] if ("camera" in mods and frame.image_path is not None) \
                else fig.axes[0]
            for c in box_corners(np.asarray(pred, float))[:, :4, :2]:
                ax_bev.add_patch(Polygon(c[:, ::-1], closed=True, fill=False, ec="#d62728",
                                         lw=1.6, zorder=5))
            if "camera" in mods and frame.image_path is not None:
                self._draw_pred_camera(fig.axes[0], frame, pred)
        return fig

    @staticmethod
    def _draw_pred_camera(ax, frame, pred):
        T, P2 = frame.calib_lidar.sensor_to_cam, frame.calib_lidar.P2
        for corners in box_corners(np.asarray(pred, float)):
            cam = transform_points(corners, T)
            if (cam[:, 2] <= 0.1).any():
                continue
            uv, _ = project_to_image(cam, P2)
            for a, b in EDGES:
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], color="#d62728", lw=1.2)

    def _figure_model(self, res, frame):
        fig, (a, b) = subplots(1, 2, figsize=(8, 3.2))
        if res["gates"]:
            a.bar(list(res["gates"]), list(res["gates"].values()), color="#4c72b0")
            a.set_ylim(0, 1)
            a.set_title("SPMA gates (this prompt)", fontsize=9)
        else:
            a.text(0.5, 0.5, "fusion without gates", ha="center", va="center")
            a.set_axis_off()
        if res["sampling"] is not None:
            xy, w = res["sampling"]
            if len(frame.lidar):
                b.scatter(frame.lidar[:, 1], frame.lidar[:, 0], s=0.1, c="0.75",
                          linewidths=0, rasterized=True)
            b.scatter(xy[:, 1], xy[:, 0], s=4 + 60 * w / max(float(w.max()), 1e-9),
                      c="#d62728", alpha=0.6, linewidths=0)
            _draw_boxes(b, frame.boxes, "#1f77b4", 1.5)
            _bev_axes(b)
            b.set_title("sampling points of the top query", fontsize=9)
        else:
            b.text(0.5, 0.5, "no BEV sampling points", ha="center", va="center")
            b.set_axis_off()
        fig.tight_layout()
        return fig


def build_explorer(explorer: Explorer, frame_ids=None, sensor_sets=SENSOR_SETS,
                   display_figures: bool = True, show_3d: bool = False):
    """The explorer's widgets over :meth:`Explorer.view`: an ``ipywidgets.VBox``.

    Children, in order: frame (Dropdown), prompt (Text, empty = the frame's own), checkpoint
    (Dropdown), sensors (Dropdown), 3D view (Checkbox), then what they show: a message
    (HTML), the image + BEV figure (Image), the gates + sampling figure (Image) and the 3D
    view (Output, used only while the box is ticked). Each change of a control calls
    :meth:`Explorer.view` once; ``.result`` holds the last view dict (its ``figure_3d`` is
    always built) and ``.update()`` redraws.

    Why no ``interactive`` and no Output widget for the figures: a headless client
    (nbclient: papermill, ``pytest --nbval`` does not) mimics every Output widget, and each
    output the kernel sends into one makes it send the widget's new state back on the shell
    socket while it awaits the cell's execute reply on that same socket; now and then
    (2 runs in 7 of notebook 05, every run of a cell that displays a few images into an
    Output) that reply is never seen and the run waits forever on an idle kernel. Widget
    values (Image bytes, HTML text) go one way, kernel to client, and cannot do that. The
    3D view is the one output sent into an Output widget, and only when the box is ticked
    (off by default; ``result["figure_3d"]`` shows it in a cell of its own).
    """
    import html

    import ipywidgets as w  # lazy: widgets only in a notebook kernel

    frame_ids = list(frame_ids or explorer.frame_ids)
    if not frame_ids:
        raise ValueError("the explorer needs at least one frame id")
    controls = [
        w.Dropdown(options=frame_ids, value=frame_ids[0], description="frame"),
        w.Text(value="", placeholder="type a new prompt (empty: the frame's own)",
               description="prompt", continuous_update=False),
        w.Dropdown(options=[NO_MODEL, *explorer.checkpoints], description="model",
                   value=next(iter(explorer.checkpoints), NO_MODEL)),
        w.Dropdown(options=list(sensor_sets), value=sensor_sets[0], description="sensors"),
        w.Checkbox(value=show_3d, description="3D view"),
    ]
    frame_w, prompt_w, ckpt_w, sensors_w, view3d_w = controls
    message = w.HTML(value="")
    image = w.Image(format="png", layout=w.Layout(max_width="100%"))
    image_model = w.Image(format="png", layout=w.Layout(max_width="100%"))
    out_3d = w.Output()
    ui = w.VBox([*controls, message, image, image_model, out_3d])
    ui.add_class("t2s-explorer")     # a stable selector for browser checks
    ui.result, state = None, {"shown_3d": False}

    def update(change=None):
        try:
            res = explorer.view(frame_w.value, prompt_w.value, ckpt_w.value, sensors_w.value)
        except Exception as e:   # shown in the widget (a frontend change has no cell), raised
            message.value = f"<b style='color:#d62728'>{html.escape(repr(e))}</b>"
            raise
        ui.result = res
        if display_figures:
            message.value = html.escape(f"frame {res['frame'].frame_id}: {res['prompt']!r}  "
                                        f"{res['message']}")
            image.value = to_png(res["figure"], tight=False)
            has_model = res["figure_model"] is not None
            image_model.value = to_png(res["figure_model"]) if has_model else b""
            image_model.layout.display = None if has_model else "none"
        if view3d_w.value:        # the only output sent into an Output widget (see above)
            with out_3d:
                out_3d.clear_output(wait=True)
                display_plotly(res["figure_3d"])
            state["shown_3d"] = True
        elif state["shown_3d"]:
            out_3d.clear_output()
            state["shown_3d"] = False
        return res

    for c in controls:
        c.observe(update, names="value")
    ui.update = update
    update()
    return ui
