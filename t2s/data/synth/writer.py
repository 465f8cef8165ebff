"""Write a synthetic Talk2Sensors root in the real VoD layout (docs/interfaces.md) + sidecars.

``generate_frame(spec, index)`` simulates one frame in memory (pure function of the seed and
the frame index); ``write_root(out, spec)`` writes every frame with a process pool.

Determinism and splits: scene ``s`` holds frames ``s*F .. s*F+F-1`` (``F`` frames per scene,
``frame_dt`` apart) and is drawn from ``default_rng([seed, 1, s])``; each frame's sensor noise
from ``default_rng([seed, 2, index])`` and its prompt from ``default_rng([seed, 3, index])``.
Scenes, not frames, are dealt to train / val / test (59 / 15 / 26 %, VoD's proportions), so no
scene lies in two splits.  All frames are written under ``training/`` (test labels included:
the benchmark is ours; the reader also looks in ``training/`` for test frames).

Crash safety: each file is written atomically; a frame's ``prompt_meta`` file is written last
and marks it complete, so a rerun with the same parameters skips finished frames (a root
written with other parameters is refused: ``synth.json`` records them).

Annotation (a choice): label decisions never depend on the image scale: an object is
annotated when its box projects into the full-resolution image and it lies 0.5..50 m ahead;
it is a prompt candidate (``visible``) when at least ``MIN_LIDAR_HITS`` LiDAR rays hit it.
Written 2D boxes are in the pixels of the written (possibly scaled) image.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...geometry import (alpha_from_rot, boxes_to_2d,
                         lidar_boxes_to_camera_labels, wrap_angle)
from ...io import atomic_write_bytes, atomic_write_json, atomic_write_text
from ..calib import format_calib
from ..kitti import Labels, format_labels, write_points
from . import rig
from .camera import encode_jpeg, render
from .lidar import LidarConfig, simulate_lidar
from .prompts import (desired_count, object_attributes, realise, referred_mask,
                      required_cues, sample_meaning)
from .radar import RadarConfig, simulate_radar
from .scene import ANNOT_MAX_X, make_scene, snapshot

SPLIT_FRACTIONS = (("train", 0.59), ("val", 0.15), ("test", 0.26))
MIN_LIDAR_HITS = 10
SENSOR_DIRS = ("lidar", "radar", "radar_3frames", "radar_5frames")
VERSION = 2           # of the generator; synth.json records it, readers refuse others
UTM_ORIGIN = np.array([593000.0, 5762000.0, 0.0])


@dataclass(frozen=True)
class SynthSpec:
    frames: int
    seed: int = 0
    image_scale: float = 1.0
    frames_per_scene: int = 10
    frame_dt: float = 0.4
    jpeg_quality: int = 90

    @property
    def scenes(self) -> int:
        return (self.frames + self.frames_per_scene - 1) // self.frames_per_scene


def scene_splits(spec: SynthSpec) -> dict:
    """scene index -> split name (deterministic for the seed; every split non-empty if >= 3)."""
    n = spec.scenes
    order = np.random.default_rng([spec.seed, 0]).permutation(n)
    counts = [int(round(f * n)) for _, f in SPLIT_FRACTIONS]
    if n >= 3:
        counts = [max(1, c) for c in counts]
    counts[0] = n - sum(counts[1:])
    out, k = {}, 0
    for (name, _), c in zip(SPLIT_FRACTIONS, counts):
        for s in order[k:k + c]:
            out[int(s)] = name
        k += c
    return out


def frame_split_lists(spec: SynthSpec) -> dict:
    sp = scene_splits(spec)
    lists = {name: [] for name, _ in SPLIT_FRACTIONS}
    for i in range(spec.frames):
        lists[sp[i // spec.frames_per_scene]].append(f"{i:05d}")
    return lists


def _pose_lines(ego_world, T_l2c, map_origin) -> str:
    """VoD pose json: three lines {name: row-major 4x4} (x -> camera)."""
    T_odom_to_lidar = np.eye(4)
    T_odom_to_lidar[:3, 3] = -ego_world
    odom = T_l2c @ T_odom_to_lidar
    T_map_to_odom = np.eye(4)
    T_map_to_odom[:3, 3] = -map_origin
    mp = odom @ T_map_to_odom
    T_utm_to_map = np.eye(4)
    T_utm_to_map[:3, 3] = -UTM_ORIGIN
    utm = mp @ T_utm_to_map
    return "\n".join(json.dumps({k: [float(v) for v in m.ravel()]})
                     for k, m in (("odomToCamera", odom), ("mapToCamera", mp), ("UTMToCamera", utm))) + "\n"


def _fallback_meaning(attrs):
    """Used only when a scene allows no prompt with necessary cues: nearest object's class."""
    cand = np.nonzero(attrs["candidate"])[0]
    if len(cand) == 0:
        return None
    i = cand[np.argmin(attrs["distance"][cand])]
    d = float(5.0 * np.ceil((attrs["distance"][i] + 0.5) / 5.0))
    return {"classes": [str(attrs["class"][i])],
            "filters": [{"cue": "lidar", "attr": "distance", "op": "lt", "value": d}]}


def generate_frame(spec: SynthSpec, index: int, lidar_cfg: LidarConfig = LidarConfig(),
                   radar_cfg: RadarConfig = RadarConfig(), render_image: bool = True) -> dict:
    """Simulate frame ``index``: every array and text that :func:`write_frame` writes."""
    s_id, k = divmod(index, spec.frames_per_scene)
    scene = make_scene(np.random.default_rng([spec.seed, 1, s_id]), s_id,
                       spec.frames_per_scene, spec.frame_dt)
    rng = np.random.default_rng([spec.seed, 2, index])
    prng = np.random.default_rng([spec.seed, 3, index])
    t = k * spec.frame_dt
    snap = snapshot(scene, t)
    lid_full, _, full_size = rig.calibs(1.0)
    lid_c, rad_c, size = rig.calibs(spec.image_scale)
    T_l2c = lid_full.sensor_to_cam
    lidar, hits, unocc = simulate_lidar(snap, scene.layout, rng, lidar_cfg)
    # hits of a rider = hits of its cyclist (the rider's body is part of the cyclist's shape)
    for i, o in enumerate(scene.objects):
        if o.parent >= 0:
            hits[i], unocc[i] = hits[o.parent], unocc[o.parent]
    # annotation region (independent of the image scale)
    boxes = snap.boxes
    bb_full, valid = boxes_to_2d(boxes, T_l2c, lid_full.P2, full_size)
    loc_c, _, _ = lidar_boxes_to_camera_labels(boxes, T_l2c)
    centre_cam = loc_c
    uc = lid_full.P2[0, 0] * centre_cam[:, 0] / np.maximum(centre_cam[:, 2], 1e-6) + lid_full.P2[0, 2]
    annot = valid & (boxes[:, 0] > 0.5) & (boxes[:, 0] <= ANNOT_MAX_X) & (centre_cam[:, 2] > 0.5) \
        & (uc >= 0) & (uc < full_size[0])
    ann = np.nonzero(annot)[0]
    objs = []
    for i in ann:
        o = scene.objects[i]
        objs.append({"class": o.cls, "colour": o.colour,
                     "velocity": [float(v) for v in o.velocity],
                     "moving": bool(o.moving), "referred": False, "lane": o.lane,
                     "visible": bool(hits[i] >= MIN_LIDAR_HITS), "scene_object": int(i)})
    ann_boxes = boxes[ann].copy()
    ann_boxes[:, 6] = wrap_angle(ann_boxes[:, 6])
    attrs = object_attributes(ann_boxes, objs)
    meaning, mask = sample_meaning(prng, attrs, desired_count(prng))
    if meaning is None:
        meaning = _fallback_meaning(attrs)
        mask = referred_mask(attrs, meaning) if meaning is not None else np.zeros(len(objs), bool)
        cues = []
    else:
        cues = required_cues(meaning)
    for j in np.nonzero(mask)[0]:
        objs[j]["referred"] = True
    prompt = realise(prng, meaning, int(mask.sum())) if meaning is not None else "Find the objects."
    # labels in VoD conventions (camera frame, bottom centre, rot, alpha, moving flag, 2D box)
    loc, dims, rot = lidar_boxes_to_camera_labels(ann_boxes, T_l2c)
    bb, _ = boxes_to_2d(ann_boxes, T_l2c, lid_c.P2, size)
    vis_frac = hits[ann] / np.maximum(unocc[ann] * (1 - lidar_cfg.dropout), 1)
    occl = np.where(vis_frac >= 0.75, 0, np.where(vis_frac >= 0.3, 1, 2))
    labels = Labels(name=np.array([o["class"] for o in objs], dtype=object),
                    truncated=np.array([1.0 if o["moving"] else 0.0 for o in objs]),
                    occluded=occl.astype(np.int64), alpha=alpha_from_rot(rot, loc).reshape(-1),
                    bbox=bb.reshape(-1, 4), dims_hwl=dims.reshape(-1, 3), loc=loc.reshape(-1, 3),
                    rot=np.asarray(rot).reshape(-1), score=np.ones(len(objs)))
    # radar: 5 scans, the 1- and 3-scan files are their first 1 and 3
    scans, _ = simulate_radar(scene, t, rig.radar_to_lidar(), rng, 5, radar_cfg)
    image = None
    if render_image:
        image = render(snap, scene.layout, lid_c, size, scene.sun, scene.exposure, rng)
    map_origin = np.array([float(s_id) * 1000.0, 0.0, 0.0])
    return {
        "frame_id": f"{index:05d}", "scene": s_id, "lidar": lidar,
        "radar": [scans[0], np.concatenate(scans[:3]), np.concatenate(scans[:5])],
        "image": image, "calib_lidar": lid_c, "calib_radar": rad_c,
        "labels_all": labels, "referred": mask, "objects": objs, "prompt": prompt,
        "meta": {"cues": cues, "meaning": meaning, "scene": s_id,
                 "n_referred": int(mask.sum())},
        "pose": _pose_lines(scene.ego_position(t), T_l2c, map_origin),
        "boxes_all": ann_boxes,
    }


def write_frame(root: Path, data: dict, jpeg_quality: int = 90) -> None:
    """Write one generated frame; ``prompt_meta`` last (the completion marker)."""
    fid = data["frame_id"]
    lt = root / "lidar" / "training"
    write_points(lt / "velodyne" / f"{fid}.bin", data["lidar"])
    for sub, pts in zip(SENSOR_DIRS[1:], data["radar"]):
        write_points(root / sub / "training" / "velodyne" / f"{fid}.bin", pts)
        atomic_write_text(root / sub / "training" / "calib" / f"{fid}.txt", format_calib(data["calib_radar"]))
    atomic_write_text(lt / "calib" / f"{fid}.txt", format_calib(data["calib_lidar"]))
    if data["image"] is not None:
        atomic_write_bytes(lt / "image_2" / f"{fid}.jpg", encode_jpeg(data["image"], jpeg_quality))
    atomic_write_text(lt / "pose" / f"{fid}.json", data["pose"])
    labels = data["labels_all"]
    atomic_write_text(lt / "label_all" / f"{fid}.txt", format_labels(labels, with_score=True))
    atomic_write_text(lt / "label_2" / f"{fid}.txt",
                      format_labels(labels.select(data["referred"]), with_score=True))
    atomic_write_json(lt / "objects" / f"{fid}.json", {"objects": data["objects"]})
    atomic_write_text(lt / "prompt" / f"{fid}.txt", data["prompt"] + "\n")
    atomic_write_json(lt / "prompt_meta" / f"{fid}.json", data["meta"])


def spec_params(spec: SynthSpec) -> dict:
    """What ``synth.json`` records for ``spec``."""
    return {"generator": "t2s.data.synth", "version": VERSION} | asdict(spec)


def regenerate_command(meta: dict, out: str = "NEW_ROOT") -> str:
    """The ``python -m t2s synth`` call that writes a root like ``meta`` with this generator."""
    defaults = SynthSpec(frames=1)
    args = [f"--frames {meta.get('frames', 500)}", f"--seed {meta.get('seed', 0)}"]
    for key, opt in (("image_scale", "--image-scale"), ("frames_per_scene", "--frames-per-scene")):
        if key in meta and meta[key] != getattr(defaults, key):
            args.append(f"{opt} {meta[key]}")
    return f"python -m t2s synth {out} " + " ".join(args)


def version_problem(meta: dict) -> str | None:
    """Why a root's ``synth.json`` (as a dict) cannot be read by this generator's readers, or
    None when it is of this version (or not written by the generator at all)."""
    if not isinstance(meta, dict) or meta.get("generator") != "t2s.data.synth":
        return None
    if meta.get("version") == VERSION:
        return None
    return (f"written by synthetic generator version {meta.get('version')!r}, this t2s reads "
            f"version {VERSION} (scenes, radar and prompt tags changed); regenerate it into an "
            f"empty folder: {regenerate_command(meta)}")


def _prepare_root(root: Path, spec: SynthSpec) -> None:
    root.mkdir(parents=True, exist_ok=True)
    params = spec_params(spec)
    p = root / "synth.json"
    if p.exists():
        old = json.loads(p.read_text())
        problem = version_problem(old)
        if problem:
            raise ValueError(f"{p}: {problem}")
        if old != params:
            diff = "; ".join(f"{k}: {old.get(k)!r} written, {params.get(k)!r} asked"
                             for k in params | old if old.get(k) != params.get(k))
            raise ValueError(f"{p}: this root was written with other parameters ({diff}); "
                             f"write into an empty folder or use the same parameters to resume")
    else:
        atomic_write_json(p, params)
    lists = frame_split_lists(spec)
    for sub in SENSOR_DIRS:
        for name, ids in lists.items():
            atomic_write_text(root / sub / "ImageSets" / f"{name}.txt", "".join(i + "\n" for i in ids))
        (root / sub / "training").mkdir(parents=True, exist_ok=True)
    for sub in ("image_2", "label_2", "pose"):
        (root / "lidar" / "training" / sub).mkdir(parents=True, exist_ok=True)
        for rsub in SENSOR_DIRS[1:]:
            link = root / rsub / "training" / sub
            if not link.exists() and not link.is_symlink():
                os.symlink(Path("..") / ".." / "lidar" / "training" / sub, link, target_is_directory=True)


def _is_done(root: Path, fid: str) -> bool:
    return (root / "lidar" / "training" / "prompt_meta" / f"{fid}.json").is_file()


def _work(args):
    root, spec, index = args
    data = generate_frame(spec, index)
    write_frame(Path(root), data, spec.jpeg_quality)
    return index, len(data["lidar"]), len(data["radar"][0]), int(data["referred"].sum())


def write_root(out, spec: SynthSpec, workers: int | None = None, progress: bool = True) -> dict:
    """Write (or finish) a synthetic root; returns {"written", "skipped", "lidar_mean", ...}."""
    root = Path(out)
    _prepare_root(root, spec)
    todo = [i for i in range(spec.frames) if not _is_done(root, f"{i:05d}")]
    workers = max(1, int(workers or os.cpu_count() or 1))
    stats = {"written": 0, "skipped": spec.frames - len(todo), "lidar_points": 0, "radar_points": 0}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(todo), unit="frame", desc="synth")
    jobs = [(str(root), spec, i) for i in todo]
    if workers == 1 or len(todo) <= 1:
        it = map(_work, jobs)
        pool = None
    else:
        import multiprocessing as mp
        pool = mp.get_context("fork" if hasattr(os, "fork") else "spawn").Pool(workers)
        it = pool.imap_unordered(_work, jobs, chunksize=4)
    try:
        for _, n_l, n_r, _ in it:
            stats["written"] += 1
            stats["lidar_points"] += n_l
            stats["radar_points"] += n_r
            if bar is not None:
                bar.update(1)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return stats
