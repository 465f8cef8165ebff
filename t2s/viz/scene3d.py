"""Interactive 3D view of a frame: open3d geometry (point clouds, box line sets) shown as a
plotly figure, which works headless and inside JupyterLab without a display or WebRTC.

open3d switches on its WebRTC visualiser inside Jupyter unless
``OPEN3D_DISABLE_WEB_VISUALIZER=true``; this module sets that before importing it
(REFERENCE.md §7). Nothing here renders with open3d itself (its OffscreenRenderer needs
EGL/Vulkan); open3d holds and transforms the geometry, plotly draws it.
"""
from __future__ import annotations

import os

import numpy as np

from ..geometry import box_corners
from .frame import EDGES

os.environ.setdefault("OPEN3D_DISABLE_WEB_VISUALIZER", "true")

GT_COLOUR = (0.1, 0.8, 0.2)
PRED_COLOUR = (0.9, 0.1, 0.1)


def _o3d():
    os.environ.setdefault("OPEN3D_DISABLE_WEB_VISUALIZER", "true")
    import open3d as o3d
    return o3d


def point_cloud(points, colours=None, max_points: int | None = 30000, seed: int = 0):
    """(N, >=3) -> open3d PointCloud (random subsample to ``max_points`` for the browser).

    Default colours: height (z) mapped to grey levels."""
    o3d = _o3d()
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    idx = np.arange(len(pts))
    if max_points and len(pts) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(pts), max_points, replace=False))
    pts = pts[idx]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colours is None:
        z = pts[:, 2] if len(pts) else np.zeros(0)
        g = np.clip((z + 2.5) / 5.0, 0, 1) * 0.7 + 0.15 if len(z) else z
        colours = np.stack([g, g, g], -1)
    else:
        colours = np.asarray(colours, dtype=np.float64)
        colours = np.broadcast_to(colours, (len(idx), 3)) if colours.ndim == 1 else colours[idx]
    pc.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(colours))
    return pc


def velocity_colours(radar_lidar, vmax: float = 5.0) -> np.ndarray:
    """Radar points coloured by compensated radial velocity: blue (approaching) .. red."""
    v = np.clip(np.asarray(radar_lidar)[:, 5] / vmax, -1, 1) if len(radar_lidar) else np.zeros(0)
    return np.stack([0.5 + 0.5 * v, 0.2 * np.ones_like(v), 0.5 - 0.5 * v], -1)


def box_lineset(boxes, colour=GT_COLOUR):
    """(K, 7) LiDAR boxes -> one open3d LineSet with the 12 edges of each box."""
    o3d = _o3d()
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    corners = box_corners(boxes).reshape(-1, 3) if len(boxes) else np.zeros((0, 3))
    lines = np.array([[k * 8 + a, k * 8 + b] for k in range(len(boxes)) for a, b in EDGES],
                     dtype=np.int32).reshape(-1, 2)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(corners),
                              o3d.utility.Vector2iVector(lines))
    ls.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(colour, float), (len(lines), 1)))
    return ls


def frame_geometries(frame, sensors=("lidar", "radar"), pred_boxes=None, max_points=30000):
    """Named open3d geometries of a frame: LiDAR, radar (velocity colours), GT, predictions."""
    geoms = {}
    if "lidar" in sensors and len(frame.lidar):
        geoms["LiDAR"] = point_cloud(frame.lidar, max_points=max_points)
    if "radar" in sensors and len(frame.radar_lidar):
        geoms["radar"] = point_cloud(frame.radar_lidar, velocity_colours(frame.radar_lidar),
                                     max_points=None)
    geoms["ground truth"] = box_lineset(frame.boxes, GT_COLOUR)
    if pred_boxes is not None:
        geoms["prediction"] = box_lineset(pred_boxes, PRED_COLOUR)
    return geoms


def _rgb(c) -> str:  # one colour string (line sets)
    c = np.clip(np.asarray(c, float), 0, 1) * 255
    return f"rgb({int(c[0])},{int(c[1])},{int(c[2])})"


def to_plotly(geoms: dict, title: str = "", point_size: float = 1.5):
    """open3d PointCloud / LineSet objects -> plotly Figure (one trace per geometry)."""
    import plotly.graph_objects as go
    o3d = _o3d()
    traces = []
    for name, g in geoms.items():
        if isinstance(g, o3d.geometry.PointCloud):
            p = np.asarray(g.points)
            col = np.asarray(g.colors)
            # numeric colours (plotly validates a list of colour strings point by point, which
            # takes seconds): grey clouds by their grey level, others by red - blue, which is
            # the signed velocity of :func:`velocity_colours`
            if len(col) and np.allclose(col[:, 0], col[:, 2]) and np.allclose(col[:, 0], col[:, 1]):
                marker = dict(color=col[:, 0], colorscale="gray", cmin=0.0, cmax=1.0)
            elif len(col):
                marker = dict(color=col[:, 0] - col[:, 2], colorscale="RdBu_r", cmin=-1.0,
                              cmax=1.0)
            else:
                marker = {}
            marker["size"] = point_size * (3 if name == "radar" else 1)
            traces.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers",
                                       name=f"{name} ({len(p)})", marker=marker))
        elif isinstance(g, o3d.geometry.LineSet):
            p = np.asarray(g.points)
            lines = np.asarray(g.lines)
            # segments separated by NaN (plotly breaks a line at NaN)
            xyz = np.full((3 * len(lines), 3), np.nan)
            if len(lines):
                xyz[0::3], xyz[1::3] = p[lines[:, 0]], p[lines[:, 1]]
            col = np.asarray(g.colors)
            traces.append(go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="lines",
                                       name=f"{name} ({len(lines) // 12} boxes)",
                                       line=dict(color=_rgb(col[0]) if len(col) else "black",
                                                 width=4)))
        else:
            raise TypeError(f"{name}: cannot draw a {type(g).__name__} (PointCloud or LineSet)")
    fig = go.Figure(traces)
    fig.update_layout(title=title, margin=dict(l=0, r=0, t=30, b=0), height=500,
                      scene=dict(aspectmode="data", xaxis_title="x (m)", yaxis_title="y (m)",
                                 zaxis_title="z (m)"))
    return fig


def _plain(obj):
    """numpy arrays -> lists (NaN -> None), recursively."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f":
            return [None if not np.isfinite(v) else float(v) for v in obj.ravel()] \
                if obj.ndim == 1 else [_plain(r) for r in obj]
        return _plain(obj.tolist())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def plotly_bundle(fig) -> dict:
    """A plotly figure as a display bundle with plain JSON lists.

    Plain lists display in any frontend (and in an Output widget, where the explorer's 3D
    view goes when ticked), whatever plotly's binary encoding (``bdata``) of the arrays.
    """
    d = fig.to_dict()
    return {"application/vnd.plotly.v1+json": {"data": _plain(d["data"]),
                                               "layout": _plain(d.get("layout", {})),
                                               "config": {}},
            "text/plain": f"<3D view: {len(d['data'])} traces>"}


def display_plotly(fig) -> None:
    from IPython.display import display
    display(plotly_bundle(fig), raw=True)
