"""Draw one :class:`t2s.data.vod.Frame`: camera view with projected boxes and points beside a
bird's-eye view (BEV) of LiDAR + radar points, radar radial-velocity arrows and the boxes.

Camera view: LiDAR (small dots) and radar (large dots, black edge) points projected with the
calib and coloured by depth; the referred boxes' 12 edges projected from their LiDAR corners.
BEV: LiDAR frame seen from above with x (forward) up and y (left) to the left, LiDAR points
shaded by height, radar points coloured by the ego-motion-compensated radial velocity with
an arrow of that radial velocity (1 s of motion along the ray from the radar).  Moving
objects (VoD flag) are drawn solid, static ones dashed.  The title holds the prompt.
"""
from __future__ import annotations

import io
import textwrap

import numpy as np
from matplotlib.colors import Normalize

from ..geometry import box_corners, project_to_image, radar_to_lidar_transform, transform_points
from ..io import atomic_write_bytes
from .canvas import new_figure, to_png

BEV_RANGE = (0.0, 51.2, -25.6, 25.6)  # x_min, x_max, y_min, y_max (m, LiDAR frame)
CLASS_COLOURS = {
    "Car": "#e6194b", "Pedestrian": "#3cb44b", "Cyclist": "#ffe119", "rider": "#f58231",
    "bicycle": "#42d4f4", "truck": "#911eb4", "motor": "#f032e6", "moped_scooter": "#bfef45",
    "bicycle_rack": "#9a6324", "human_depiction": "#fabed4", "ride_other": "#aaffc3",
    "ride_uncertain": "#808000", "vehicle_other": "#ffd8b1",
}
EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
         (0, 4), (1, 5), (2, 6), (3, 7))


def _colour(name) -> str:
    return CLASS_COLOURS.get(str(name), "#ffffff")


def sensor_set(sensors, radar_label=None) -> str:
    """Modalities -> their sensor-set string (``("camera", "lidar")`` -> ``"C+L"``; radar as
    ``radar_label``, e.g. ``R5``, or ``R``)."""
    tokens = {"camera": "C", "lidar": "L", "radar": radar_label or "R"}
    return "+".join(tokens[m] for m in ("camera", "lidar", "radar") if m in set(sensors))


def frame_title(frame, radar_label=None, width=150, sensors=None, note=None) -> str:
    """Two lines (and more for a long prompt): what the figure shows, then the prompt.

    With ``sensors`` (the drawn modalities) the first line names the sensor set and counts
    the points of the drawn sensors only; ``note`` ends it (e.g. the model's name)."""
    boxes = f"{len(frame.boxes)} referred box{'es' if len(frame.boxes) != 1 else ''}"
    if sensors is None:
        head = (f"frame {frame.frame_id} ({frame.split}) - LiDAR {len(frame.lidar):,} pts"
                + (f", radar {radar_label} {len(frame.radar):,} pts" if radar_label else "")
                + f", {boxes}")
    else:
        parts = (["camera"] if "camera" in sensors else []) \
            + ([f"LiDAR {len(frame.lidar):,} pts"] if "lidar" in sensors else []) \
            + ([f"radar {radar_label or ''} {len(frame.radar):,} pts".replace("  ", " ")]
               if "radar" in sensors else [])
        head = (f"frame {frame.frame_id} ({frame.split}) - sensors "
                f"{sensor_set(sensors, radar_label)} ({', '.join(parts)}) - {boxes}")
    if note:
        head += f" - {note}"
    prompt = frame.prompt if frame.prompt else "(no prompt in this root)"
    return head + "\n" + "\n".join(textwrap.wrap(f'"{prompt}"' if frame.prompt else prompt, width))


def draw_camera(ax, frame, sensors, max_lidar=40000, seed=0):
    """Image with projected points (coloured by depth) and projected 3D box edges."""
    W, H = frame.image_size
    img = frame.image
    step = 2 if W > 1200 else 1  # display resolution is below the image's; keeps PNGs small
    ax.imshow(img[::step, ::step], extent=(0, W, H, 0), interpolation="bilinear")
    T = frame.calib_lidar.sensor_to_cam
    P2 = frame.calib_lidar.P2
    norm = Normalize(0.0, 50.0)
    sc = None
    clouds = []
    if "lidar" in sensors:
        clouds.append((frame.lidar, 1.2, None, 0.7))
    if "radar" in sensors and len(frame.radar_lidar):
        clouds.append((frame.radar_lidar, 14.0, "k", 1.0))
    rng = np.random.default_rng(seed)
    for pts, size, edge, alpha in clouds:
        uv, depth = project_to_image(transform_points(pts[:, :3], T), P2)
        ok = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        idx = np.flatnonzero(ok)
        if edge is None and len(idx) > max_lidar:
            idx = np.sort(rng.choice(idx, max_lidar, replace=False))
        idx = idx[np.argsort(-depth[idx])]  # far first, near on top
        sc = ax.scatter(uv[idx, 0], uv[idx, 1], c=depth[idx], s=size, cmap="turbo", norm=norm,
                        edgecolors=edge, linewidths=0.4 if edge else 0, alpha=alpha)
    if len(frame.boxes):
        corners = box_corners(frame.boxes).reshape(-1, 3)  # (K*8, 3) LiDAR
        uv, depth = project_to_image(transform_points(corners, T), P2)
        uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
        for k in range(len(frame.boxes)):
            if (depth[k] < 0.1).any():
                continue
            ls = "-" if frame.moving[k] else "--"
            for a, b in EDGES:
                ax.plot(uv[k, [a, b], 0], uv[k, [a, b], 1], color=_colour(frame.classes[k]),
                        lw=1.3, ls=ls)
            top = uv[k, :, 1].argmin()
            ax.text(uv[k, top, 0], uv[k, top, 1] - 6, str(frame.classes[k]), fontsize=6.5,
                    color="k", clip_on=True, bbox=dict(fc=_colour(frame.classes[k]), ec="none", pad=0.8,
                                         alpha=0.85))
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_axis_off()
    return sc


def draw_bev(ax, frame, sensors, bev_range=BEV_RANGE, arrow_seconds=1.0):
    """BEV of LiDAR (grey by height) and radar (coloured by v_r compensated, with arrows)."""
    from matplotlib.patches import Polygon
    x0, x1, y0, y1 = bev_range
    ax.set_facecolor("white")
    if "lidar" in sensors and len(frame.lidar):
        p = frame.lidar
        m = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
        p = p[m]
        ax.scatter(p[:, 1], p[:, 0], c=np.clip(p[:, 2], -2.5, 2.5), s=0.15, cmap="Greys",
                   vmin=-5.0, vmax=2.0, linewidths=0, rasterized=True)
    sc = None
    if "radar" in sensors and len(frame.radar_lidar):
        r = frame.radar_lidar
        m = (r[:, 0] >= x0) & (r[:, 0] <= x1) & (r[:, 1] >= y0) & (r[:, 1] <= y1)
        r = r[m]
        # colour range: 95th percentile of |v_r| (at least 2 m/s) so a few outliers don't wash
        # out the rest; arrows keep their true length
        vmax = max(2.0, float(np.percentile(np.abs(r[:, 5]), 95)) if len(r) else 2.0)
        norm = Normalize(-vmax, vmax)
        # radial direction from the radar origin (in the LiDAR frame) to each point
        origin = _radar_origin_lidar(frame)
        ray = r[:, :2] - origin[:2]
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-6)
        v = r[:, 5:6] * ray * arrow_seconds  # (M, 2) metres travelled in arrow_seconds
        moving = np.abs(r[:, 5]) > 0.3
        if moving.any():
            ax.quiver(r[moving, 1], r[moving, 0], v[moving, 1], v[moving, 0], r[moving, 5],
                      cmap="coolwarm", norm=norm, angles="xy", scale_units="xy", scale=1.0,
                      width=0.003, headwidth=3.5, headlength=4)
        sc = ax.scatter(r[:, 1], r[:, 0], c=r[:, 5], s=9, cmap="coolwarm", norm=norm,
                        edgecolors="k", linewidths=0.3, zorder=3)
    if frame.all_boxes is not None and len(frame.all_boxes):
        for c in box_corners(frame.all_boxes)[:, :4, :2]:
            ax.add_patch(Polygon(c[:, ::-1], closed=True, fill=False, ec="0.55", lw=0.6))
    if len(frame.boxes):
        for k, c in enumerate(box_corners(frame.boxes)[:, :4, :2]):
            col = _colour(frame.classes[k])
            ls = "-" if frame.moving[k] else "--"
            ax.add_patch(Polygon(c[:, ::-1], closed=True, fill=False, ec=col, lw=1.4, ls=ls,
                                 zorder=4))
            ax.add_patch(Polygon(c[:, ::-1], closed=True, fill=False, ec="k", lw=2.4, ls=ls,
                                 zorder=3.9, alpha=0.5))
            front = (c[0] + c[3]) / 2.0
            centre = c.mean(0)
            ax.plot([centre[1], front[1]], [centre[0], front[0]], color=col, lw=1.2, zorder=4)
    ax.set_xlim(y1, y0)  # +y (left) on the left
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left +)", fontsize=8)
    ax.set_ylabel("x (m, forward)", fontsize=8)
    ax.tick_params(labelsize=7)
    return sc


def _radar_origin_lidar(frame) -> np.ndarray:
    if frame.calib_radar is None:
        return np.zeros(3)
    T = radar_to_lidar_transform(frame.calib_radar.sensor_to_cam, frame.calib_lidar.sensor_to_cam)
    return T[:3, 3]


def draw_frame(frame, sensors=("camera", "lidar", "radar"), bev_range=BEV_RANGE,
               width_px=1400, dpi=100, note=None):
    """Figure of ``frame``: camera view (when the camera is chosen and present) + BEV; the
    title names the sensor set drawn (:func:`frame_title`), then ``note``."""
    sensors = tuple(sensors)
    with_cam = "camera" in sensors and frame.image_path is not None
    fig_w = width_px / dpi  # inches
    title_h = 0.5
    if with_cam:
        W, H = frame.image_size
        cam_w = 0.60 * fig_w
        cam_h = cam_w * H / W
        fig_h = cam_h + title_h + 0.1
        fig = new_figure(figsize=(fig_w, fig_h), dpi=dpi)
        ax_cam = fig.add_axes((0.05 / fig_w, 0.05 / fig_h, cam_w / fig_w, cam_h / fig_h))
        side = min(cam_h - 0.55, fig_w - cam_w - 1.75)
        left = cam_w + 1.0
        ax_bev = fig.add_axes((left / fig_w, 0.45 / fig_h, side / fig_w, side / fig_h))
        sc = draw_camera(ax_cam, frame, sensors)
        if sc is not None:
            cax = fig.add_axes(((cam_w + 0.12) / fig_w, 0.45 / fig_h, 0.1 / fig_w,
                                0.75 * cam_h / fig_h))
            cb = fig.colorbar(sc, cax=cax)
            cb.set_label("depth (m)", fontsize=7)
            cb.ax.tick_params(labelsize=6)
    else:
        fig_w = 0.5 * fig_w
        side = fig_w - 1.9
        fig_h = side + title_h + 0.6
        fig = new_figure(figsize=(fig_w, fig_h), dpi=dpi)
        ax_bev = fig.add_axes((0.75 / fig_w, 0.45 / fig_h, side / fig_w, side / fig_h))
    sc = draw_bev(ax_bev, frame, sensors, bev_range)
    if sc is not None:
        pos = ax_bev.get_position()
        cax = fig.add_axes((pos.x1 + 0.1 / fig_w, pos.y0, 0.1 / fig_w, pos.height))
        cb = fig.colorbar(sc, cax=cax)
        cb.set_label("radar v_r compensated (m/s)", fontsize=7)
        cb.ax.tick_params(labelsize=6)
    radar_label = frame.radar_choice if "radar" in sensors and frame.radar_choice else None
    drawn = tuple(m for m in sensors if m != "camera" or with_cam)
    fig.suptitle(frame_title(frame, radar_label, width=int(fig_w * 11), sensors=drawn,
                             note=note), fontsize=9, y=0.995, va="top")
    return fig


def save_png(fig, path, colours: int | None = 256) -> int:
    """Save ``fig`` as PNG atomically; ``colours`` quantises to a palette (small files).

    Returns the number of bytes written.
    """
    from PIL import Image

    data = to_png(fig, tight=False)
    if colours:
        im = Image.open(io.BytesIO(data)).convert("RGB")
        im = im.quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        out = io.BytesIO()
        im.save(out, format="PNG", optimize=True)
        data = out.getvalue()
    atomic_write_bytes(path, data)
    return len(data)
