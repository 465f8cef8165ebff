"""A 4D imaging radar: sparse detections on visible object surfaces plus clutter.

The radar sits where VoD's does (the template rig in :mod:`t2s.data.synth.rig`: 2.5 m ahead
of the LiDAR and 1.15 m lower, in the front bumper).  Per scan:

* every object in the radar's field of view gets ``n ~ Poisson(lambda)`` detections, with
  ``lambda`` set by its class and falling with range (fewer resolution cells cover a far
  object).  Each detection is a random point of the object's
  shape; a ray from the radar to it must reach the object first (occlusion), and the
  detection lies where that ray enters the object's surface (for the open frames of bicycles
  and cyclists: at the sampled point itself, as wheels and frame reflect all along them);
* clutter: returns from the ground, facades and poles, along rays concentrated around the
  boresight and the horizon (as VoD's returns are), plus a few ghost (multipath) points;
* positions get range / azimuth / elevation noise (elevation is the radar's weak axis);
* ``v_r`` is the radial component of the velocity relative to the ego and
  ``v_r_compensated`` that of the absolute velocity (both as range rate: positive = moving
  away), plus noise; ``time`` the scan index;
* ``RCS`` (dBsm) is what passes the detection threshold at that range: a level rising with
  range (``RadarConfig.rcs_level``: -23 dBsm at 7 m, +25 dB a decade, at most -5 dBsm) plus
  a small class offset and a spread, the same law for objects and background.  Objects are
  therefore no brighter than the rest of the scan: radar is a sparse motion sensor here, as
  in View-of-Delft, not a bright-object detector.

Accumulated files (3 and 5 scans) add earlier scans: at scan -k (``k * scan_dt`` seconds
earlier) objects and ego are moved back along their velocities, the scan is simulated there
and brought into the current radar frame by the (slightly imperfect) ego odometry, as VoD's
accumulated folders are.  Moving objects therefore leave trails behind their current box.

Calibration (a choice, frozen once tuned; generator version 2): the per-class detection
rates, the position noise, the odometry error and ``scan_dt`` were set so that the mean radar
points per referred Car / Pedestrian / Cyclist box for 1, 3 and 5 scans fall within a factor
1.5 of the paper's Table 2.  The RCS law, the clutter rate and the spread of the clutter rays
were set against the two real frames of ``../shared/vod_example`` (single scan: returns per
scan, frame mean RCS, share of returns with RCS > 0 inside and outside the boxes, in-box RCS
of pedestrians and cyclists against the frame mean, moving clutter, median range;
``benchmarks/radar_vs_vod.py``, the table in benchmarks/RESULTS.md).  ``scan_dt`` = 0.15 s is
longer than one period of VoD's ~13 Hz radar: with a single sensor period the simulated 3-
and 5-scan counts of cars and cyclists grow almost linearly, while the real ones grow far
less (Cyclist 9.3 -> 11.3 -> 14.8); static objects still accumulate almost linearly, which
keeps parked cars' 3-scan counts high (Car R3 about 1.4x the paper's).  Changing these
constants changes the benchmark (and goes with a new generator version); do not tune them
to a model's results.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rays as R
from .scene import Layout, Scene, snapshot

# class -> (mean detections per scan at the reference range, RCS offset in dB from the
# range-dependent level of every return, see RadarConfig.rcs_level)
RCS_CLASS = {
    "Car": (18.0, 2.0), "truck": (30.0, 4.0), "vehicle_other": (10.0, 1.0),
    "Pedestrian": (8.2, -3.0), "Cyclist": (20.0, -2.0), "bicycle": (1.6, -2.0),
    "bicycle_rack": (3.0, -1.0), "moped_scooter": (4.0, -1.0), "motor": (5.0, 1.0),
    "human_depiction": (0.8, -4.0),
}


SEE_THROUGH = ("Cyclist", "bicycle")


@dataclass(frozen=True)
class RadarConfig:
    scan_dt: float = 0.15            # s between accumulated scans (calibrated, see docstring)
    fov_deg: float = 60.0            # half azimuth field of view
    max_range: float = 100.0
    ref_range: float = 12.0          # m, where lambda equals the class value
    range_exponent: float = 0.8      # lambda ~ (ref_range / r) ** exponent (capped)
    clutter: float = 200.0           # mean background returns per scan
    clutter_azimuth_deg: float = 15.0   # spread of the background rays around the boresight
    clutter_elevation_deg: tuple = (0.0, 0.8)   # mean, spread of their elevation
    ghost_fraction: float = 0.05
    range_noise: float = 0.08        # m
    azimuth_noise_deg: float = 0.6
    elevation_noise_deg: float = 1.6
    velocity_noise: float = 0.08     # m/s
    odom_yaw_noise_deg: float = 0.2   # x sqrt(scan age): odometry error of old scans
    odom_xy_noise: float = 0.05     # m x sqrt(scan age)
    # RCS (dBsm) of a return at range r: the level a detection needs to pass the threshold,
    # rcs_near at rcs_near_range rising by rcs_slope dB a decade up to rcs_cap, plus the
    # source's offset (RCS_CLASS; 0 for background) and Gaussian spread
    rcs_near: float = -23.0
    rcs_near_range: float = 7.0
    rcs_slope: float = 25.0
    rcs_cap: float = -5.0
    rcs_spread_object: float = 7.0
    rcs_spread_background: float = 12.0
    rcs_ghost_offset: float = -4.0

    def rcs_level(self, r):
        r = np.maximum(np.asarray(r, dtype=np.float64), 1.0)
        return np.minimum(self.rcs_near + self.rcs_slope * np.log10(r / self.rcs_near_range),
                          self.rcs_cap)


def _in_fov(points, origin, fwd, cfg):
    d = points[:, :2] - origin[:2]
    rng_ = np.hypot(d[:, 0], d[:, 1])
    az = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(fwd[1], fwd[0])
    az = (az + np.pi) % (2 * np.pi) - np.pi
    return (np.abs(az) < np.radians(cfg.fov_deg)) & (rng_ < cfg.max_range) & (d[:, 0] > 0.3)


def _sample_in_parts(rng, parts, n):
    """n random points inside boxes ``parts`` (Q, 7), a box chosen by its side area."""
    area = parts[:, 5] * (parts[:, 3] + parts[:, 4])
    k = rng.choice(len(parts), size=n, p=area / area.sum())
    b = parts[k]
    u = rng.uniform(-0.5, 0.5, (n, 3)) * b[:, 3:6]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    return np.stack([b[:, 0] + c * u[:, 0] - s * u[:, 1], b[:, 1] + s * u[:, 0] + c * u[:, 1],
                     b[:, 2] + u[:, 2]], axis=1)


def _one_scan(scene: Scene, t: float, T_r2l, rng, cfg: RadarConfig):
    """Detections of one scan at time t in that instant's LiDAR frame.

    Returns xyz (M, 3) (LiDAR frame at t), RCS (M,), absolute velocity (M, 3) of the source,
    and owner (M,) object index (-1 clutter).
    """
    snap = snapshot(scene, t)
    walls = R.layout_walls(scene.layout, snap.ego_offset[0])
    origin = T_r2l[:3, 3]
    fwd = T_r2l[:3, 0]
    targets, owners = [], []
    if len(snap.boxes):
        vis = _in_fov(snap.boxes, origin, fwd, cfg)
        for i in np.nonzero(vis)[0]:
            cls = scene.objects[i].cls
            if not scene.objects[i].shape or cls not in RCS_CLASS:
                continue
            r = float(np.hypot(*(snap.boxes[i, :2] - origin[:2])))
            lam = RCS_CLASS[cls][0] * min(2.5, (cfg.ref_range / max(r, 2.0)) ** cfg.range_exponent)
            n = rng.poisson(lam)
            if n == 0:
                continue
            targets.append(_sample_in_parts(rng, snap.parts[snap.part_owner == i], n))
            owners.append(np.full(n, i))
    # clutter: background surfaces seen by random rays in the field of view, plus ghosts
    n_c = rng.poisson(cfg.clutter)
    n_g = rng.binomial(n_c, cfg.ghost_fraction)
    n_b = n_c - n_g
    m = 3 * n_b + 8
    az_off = np.clip(rng.normal(0.0, cfg.clutter_azimuth_deg, m), -cfg.fov_deg, cfg.fov_deg)
    az = np.arctan2(fwd[1], fwd[0]) + np.radians(az_off)
    el = np.radians(np.clip(rng.normal(*cfg.clutter_elevation_deg, m), -8.0, 10.0))
    d_bg = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    tgt = np.concatenate(targets) if targets else np.zeros((0, 3))
    own = np.concatenate(owners) if owners else np.zeros(0, dtype=np.int64)
    dirs = np.concatenate([tgt - origin, d_bg])
    # one cast for object and clutter rays, against the parts that can be in range and ahead
    near = (np.hypot(*(snap.parts[:, :2] - origin[:2]).T) < cfg.max_range + 5) & (snap.parts[:, 0] > origin[0] - 3)
    pidx = np.nonzero(near)[0]
    tt, kind, idx = R.cast_rays(origin, dirs, walls, snap.parts[pidx])
    idx = np.where(idx >= 0, pidx[np.maximum(idx, 0)], -1)
    hit_owner = np.where(kind == R.KIND_PART, snap.part_owner[np.maximum(idx, 0)], -2)
    n_t = len(tgt)
    ok = (hit_owner[:n_t] == own) & np.isfinite(tt[:n_t])
    surface = origin + dirs[:n_t] * np.where(np.isfinite(tt[:n_t]), tt[:n_t], 0.0)[:, None]
    # open frames (bicycles): returns come from wheels and frame all along the object, not
    # only from its first surface
    open_frame = np.array([scene.objects[o].cls in SEE_THROUGH for o in own], dtype=bool)
    det = np.where(open_frame[:, None], tgt, surface)
    xyz_list = [det[ok]]
    own = own[ok]
    xyz_obj = det[ok]
    off = np.array([RCS_CLASS[scene.objects[o].cls][1] for o in own]).reshape(-1)
    rcs_list = [cfg.rcs_level(np.linalg.norm(xyz_obj - origin, axis=1)) + off
                + rng.normal(0, cfg.rcs_spread_object, len(own))]
    vel_list = [snap.velocities[own].reshape(-1, 3)]
    own_list = [own]
    tb, kb, ob = tt[n_t:], kind[n_t:], hit_owner[n_t:]
    bg = np.isfinite(tb) & (tb < cfg.max_range) & (tb > 1.0) & (
        (kb == R.KIND_GROUND) | (kb == R.KIND_WALL) | ((kb == R.KIND_PART) & (ob == -1)))
    sel = np.nonzero(bg)[0][:n_b]
    xyz_list.append(origin + d_bg[sel] * tb[sel, None])
    rcs_list.append(cfg.rcs_level(tb[sel]) + rng.normal(0, cfg.rcs_spread_background, len(sel)))
    vel_list.append(np.zeros((len(sel), 3)))
    own_list.append(np.full(len(sel), -1))
    if n_g:
        gaz = np.arctan2(fwd[1], fwd[0]) + rng.uniform(-1, 1, n_g) * np.radians(cfg.fov_deg)
        gr = rng.uniform(5.0, 80.0, n_g)
        xyz_list.append(origin + np.stack([gr * np.cos(gaz), gr * np.sin(gaz),
                                           rng.uniform(-1.0, 3.0, n_g)], axis=1))
        rcs_list.append(cfg.rcs_level(gr) + cfg.rcs_ghost_offset
                        + rng.normal(0, cfg.rcs_spread_background, n_g))
        gv = np.zeros((n_g, 3))
        gv[:, :2] = rng.normal(0, 3.0, (n_g, 2))
        vel_list.append(gv)
        own_list.append(np.full(n_g, -1))
    xyz = np.concatenate(xyz_list)
    return xyz, np.concatenate(rcs_list), np.concatenate(vel_list), np.concatenate(own_list)


def _noisy_spherical(xyz, origin, rng, cfg):
    d = xyz - origin
    r = np.linalg.norm(d, axis=1)
    az = np.arctan2(d[:, 1], d[:, 0]) + np.radians(rng.normal(0, cfg.azimuth_noise_deg, len(r)))
    el = np.arcsin(np.clip(d[:, 2] / np.maximum(r, 1e-9), -1, 1)) \
        + np.radians(rng.normal(0, cfg.elevation_noise_deg, len(r)))
    r = r + rng.normal(0, cfg.range_noise, len(r))
    return origin + np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)


def simulate_radar(scene: Scene, t: float, T_r2l, rng, n_scans: int = 5, cfg: RadarConfig = RadarConfig()):
    """Scans 0, -1, ..., -(n_scans - 1) of the radar at time t.

    Returns a list of (M_k, 7) float32 arrays ``[x y z RCS v_r v_r_compensated time]`` in the
    radar frame of time t (index k = scan age), and the owner arrays (object index, -1
    clutter) of each scan's points.
    """
    T_l2r = np.linalg.inv(T_r2l)
    origin = T_r2l[:3, 3]
    ego_v = np.array([scene.ego_speed, 0.0, 0.0])
    scans, owners = [], []
    for k in range(n_scans):
        tk = t - k * cfg.scan_dt
        xyz, rcs, vel, own = _one_scan(scene, tk, T_r2l, rng, cfg)
        xyz = _noisy_spherical(xyz, origin, rng, cfg)
        u = xyz - origin
        u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
        v_comp = np.sum(vel * u, axis=1) + rng.normal(0, cfg.velocity_noise, len(u))
        v_rel = np.sum((vel - ego_v) * u, axis=1) + rng.normal(0, cfg.velocity_noise, len(u))
        if k > 0:
            # bring scan -k into the current LiDAR frame by odometry (ego moved + small error)
            yaw_e = np.radians(rng.normal(0, cfg.odom_yaw_noise_deg * np.sqrt(k)))
            shift = np.array([-scene.ego_speed * k * cfg.scan_dt, 0.0, 0.0])
            shift[:2] += rng.normal(0, cfg.odom_xy_noise * np.sqrt(k), 2)
            c, s = np.cos(yaw_e), np.sin(yaw_e)
            xyz = np.stack([c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1], xyz[:, 2]], 1) + shift
        xyz_r = xyz @ T_l2r[:3, :3].T + T_l2r[:3, 3]
        scans.append(np.concatenate([xyz_r, rcs[:, None], v_rel[:, None], v_comp[:, None],
                                     np.full((len(u), 1), -float(k))], axis=1).astype(np.float32))
        owners.append(own)
    return scans, owners
