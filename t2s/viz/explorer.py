"""The interactive explorer of notebooks/05_explorer: pick a frame (or type a new prompt for
it), a checkpoint and a sensor set; see the image with ground-truth and predicted boxes, the
BEV with LiDAR, radar and velocity arrows, a 3D view, the SPMA gates and the LRPS sampling
points.

The work is done by plain functions (:meth:`Explorer.view`) that return figures and numbers;
the ipywidgets layer (:func:`build_explorer`) only wires widgets to them, so the callbacks are
tested headless: build the ``interactive``, set a child widget's value, read ``.result``
(REFERENCE.md §7). No widget is nested inside an Output widget (that breaks nbval).
"""
from __future__ import annotations

import numpy as np
from matplotlib.patches import Polygon

from ..data.vod import VoDRoot, with_prompt
from ..geometry import box_corners, project_to_image, transform_points
from ..notebook_params import resolve
from ..sensors import parse_sensors
from .canvas import png_output, subplots, to_png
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
        res["figure"] = self._figure_2d(frame, mods, boxes)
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

    def _figure_2d(self, frame, mods, pred):
        fig = draw_frame(frame, mods, width_px=1100)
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
    """An ``ipywidgets.interactive`` over :meth:`Explorer.view`.

    Children: frame (Dropdown), prompt (Text, empty = the frame's own), checkpoint
    (Dropdown), sensors (Dropdown), 3D view (Checkbox). ``.result`` holds the last
    :meth:`Explorer.view` dict (its ``figure_3d`` is always built).

    The 3D view is off by default, and the result dict is not auto-displayed: a plotly
    figure (or the dict's long repr) displayed inside the interactive's Output widget
    leaves nbclient (papermill / nbval, i.e. headless runs) waiting for an execute reply
    that never comes (seen with ipykernel 7, ipywidgets 8.1). Tick the box in JupyterLab,
    or show ``result["figure_3d"]`` in a cell of its own (notebooks/05_explorer does).
    """
    import ipywidgets as w  # lazy: widgets only in a notebook kernel

    frame_ids = list(frame_ids or explorer.frame_ids)
    if not frame_ids:
        raise ValueError("the explorer needs at least one frame id")

    def show(frame, prompt, checkpoint, sensors, view_3d):
        res = explorer.view(frame, prompt, checkpoint, sensors)
        if display_figures:
            from IPython.display import display  # lazy: only inside a kernel
            print(f"frame {frame}: {res['prompt']!r}  {res['message']}")
            # PNG bytes rendered here, on the callback's thread, from Figures pyplot does
            # not know: nothing else in the kernel can redraw them half-way
            display(png_output(to_png(res["figure"], tight=False)))
            if view_3d:
                display_plotly(res["figure_3d"])
            if res["figure_model"] is not None:
                display(png_output(to_png(res["figure_model"])))
        return res

    # auto_display off: the result dict is for callers (and tests), not for the Output widget
    return w.interactive(
        show, {"auto_display": False},
        frame=w.Dropdown(options=frame_ids, value=frame_ids[0], description="frame"),
        prompt=w.Text(value="", placeholder="type a new prompt (empty: the frame's own)",
                      description="prompt", continuous_update=False),
        checkpoint=w.Dropdown(options=[NO_MODEL, *explorer.checkpoints], description="model",
                              value=next(iter(explorer.checkpoints), NO_MODEL)),
        sensors=w.Dropdown(options=list(sensor_sets), value=sensor_sets[0],
                           description="sensors"),
        view_3d=w.Checkbox(value=show_3d, description="3D view"))
