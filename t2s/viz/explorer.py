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

from .canvas import png_output, subplots, to_png

NO_MODEL = "(ground truth only)"
SENSOR_SETS = ("C+L+R5", "L+R5", "C+L", "C+R5", "L", "C", "R5")


class Explorer:
    """State of the explorer: a data root and named checkpoints (models load on first use)."""

    def __init__(self, root, checkpoints: dict | None = None, radar: str = "R5",
                 device: str = "cpu", top_k: int = 3):
        from ..data.vod import VoDRoot
        from ..notebook_params import resolve
        self.root = VoDRoot(resolve(root), radar=radar)
        self.checkpoints = dict(checkpoints or {})
        self.device, self.top_k = device, top_k
        self._models: dict = {}

    @property
    def frame_ids(self) -> list:
        return list(self.root.ids)

    def model(self, name: str):
        if name in (None, "", NO_MODEL):
            return None, None
        if name not in self.checkpoints:
            raise KeyError(f"unknown checkpoint {name!r}; known: {sorted(self.checkpoints)}")
        if name not in self._models:
            from ..workbench import load_run
            self._models[name] = load_run(self.checkpoints[name], self.device)
        return self._models[name]

    def view(self, frame_id, prompt: str = "", checkpoint: str = NO_MODEL,
             sensors: str = "C+L+R5") -> dict:
        """Everything one explorer state shows, as plain objects.

        Returns ``{"frame", "prompt", "sensors", "detections" ({boxes, scores, labels} or
        None), "gates" ({modality: weight} or None), "sampling" ((K, 2) metres, (K,) weights)
        or None, "figure" (matplotlib: image + BEV), "figure_3d" (plotly), "figure_model"
        (gates + sampling points, or None), "message"}``.
        """
        from ..sensors import parse_sensors
        from ..workbench import drop_for, frame_batch, predict, with_prompt
        from .scene3d import frame_geometries, to_plotly
        frame = with_prompt(self.root.frame(frame_id), prompt.strip() or None)
        mods = parse_sensors(sensors)[0]
        model, cfg = self.model(checkpoint)
        res = {"frame": frame, "prompt": frame.prompt, "sensors": sensors, "detections": None,
               "gates": None, "sampling": None, "figure_model": None, "message": ""}
        out = None
        if model is not None:
            try:
                drop = drop_for(sensors, model.modalities)
            except ValueError as e:
                res["message"] = str(e)
            else:
                batch = frame_batch(frame, cfg)
                try:
                    out, dets = predict(model, cfg, batch, drop)
                except ValueError as e:   # e.g. heatmap queries without a BEV sensor
                    res["message"] = f"{checkpoint} cannot run on {sensors}: {e}"
                    out = None
        if out is not None:
            d = dets[0]
            res["detections"] = {k: (v.cpu().numpy() if hasattr(v, "cpu") else np.asarray(v))
                                 for k, v in d.items()}
            g = out["extras"].get("gates")
            if g is not None:
                res["gates"] = {m: float(g[0, j]) for j, m in enumerate(model.modalities)}
            res["sampling"] = self._sampling(out, cfg)
            res["message"] = (f"{checkpoint}: {len(res['detections']['boxes'])} boxes kept"
                              + (f", dropped {'+'.join(drop)}" if drop else ""))
        pred = res["detections"]["boxes"][: self.top_k] if res["detections"] is not None else None
        res["figure"] = self._figure_2d(frame, mods, pred)
        res["figure_3d"] = to_plotly(frame_geometries(frame, mods, pred),
                                     title=f"frame {frame.frame_id}")
        if out is not None:
            res["figure_model"] = self._figure_model(res, frame)
        return res

    def _sampling(self, out, cfg):
        from .heatmaps import sampling_points, top_queries
        bev = [m for m in ("lidar", "radar") if m in out["extras"].get("sampling", {})]
        if not bev:
            return None
        q = top_queries(out, 0, 1)
        try:
            return sampling_points(out, bev[0], q, cfg.model.point_range)
        except ValueError:
            return None

    def _figure_2d(self, frame, mods, pred):
        from matplotlib.patches import Polygon

        from ..geometry import box_corners
        from .frame import draw_frame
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
        from ..geometry import box_corners, project_to_image, transform_points
        from .frame import EDGES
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
            from .heatmaps import _bev_axes, _draw_boxes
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
    import ipywidgets as w

    frame_ids = list(frame_ids or explorer.frame_ids)
    if not frame_ids:
        raise ValueError("the explorer needs at least one frame id")

    def show(frame, prompt, checkpoint, sensors, view_3d):
        res = explorer.view(frame, prompt, checkpoint, sensors)
        if display_figures:
            from IPython.display import display

            from .scene3d import display_plotly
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
