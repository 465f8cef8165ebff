"""Torch dataset over the frames of one split, augmentation, and the batch collate.

Sample -> batch layout is the contract of docs/interfaces.md ("Batch").

Conventions and choices
* Pixel coordinates are continuous with pixel ``i`` covering ``[i, i + 1)`` (its centre at
  ``i + 0.5``), the convention of ``grid_sample(align_corners=False)`` used by the camera
  sampler. Under it a resize by ``(sx, sy)`` is ``u' = sx * u`` and a horizontal mirror of an
  image ``W`` wide is ``u' = W - u``, so both fold exactly into ``lidar2img``.
* Random flip: mirror about the LiDAR x axis (``y -> -y``; the x-z plane), as the VoD /
  mmdet3d "horizontal" BEV flip. Boxes: ``y -> -y``, ``yaw -> -yaw``; LiDAR and radar points:
  ``y -> -y``; the radar radial velocities ``v_r`` and ``v_r_compensated`` are radial scalars
  and a mirror keeps every range and range rate, so they are unchanged; the image is mirrored
  horizontally and ``lidar2img`` becomes ``M_img @ lidar2img @ M_pts`` (``M_pts`` mirrors the
  points back, ``M_img`` mirrors the pixels), so a flipped point projects onto the flipped
  image where the original point projected onto the original image. The camera is not on
  the LiDAR x axis, so this is the mirror image of a slightly different camera pose; the
  composed ``lidar2img`` is exact for that pose, which is all the model uses.
* Range filtering: points outside ``point_range`` in x, y or z are dropped; boxes are kept
  when their BEV centre lies inside the x-y range (mmdet3d's object range filter).
* Augmentation randomness comes from ``numpy.random.default_rng([seed, epoch, index])``:
  the same (seed, epoch, index) always gives the same sample, so a resumed run sees exactly
  the data an uninterrupted one would, without saving worker RNG states.
* The flip keeps the prompt true (:mod:`t2s.data.flip`): its side words are swapped
  ("on the left" -> "on the right"); a prompt whose side words cannot be rewritten safely
  ("the car that left"), or with ``side_prompts="skip"`` (``data.flip_side_prompts``) any
  prompt naming a side, leaves its sample unflipped (``"flipped": False``); the random draw
  is made all the same, so the other samples' augmentation does not change.
* Training-time modality dropout (``train.modality_dropout = p``): a training sample loses
  one of its modalities with probability ``p``, drawn uniformly among those that may go
  (never the last one, nor the last BEV modality of a model whose queries come from the
  heatmap: :func:`droppable_modalities`), from a stream of its own,
  ``default_rng([seed, epoch, index, DROP_STREAM])``, so it is reproducible and leaves the
  flip and the subsampling as they were.  The data stays in the sample; ``sample["dropped"]``
  names the modality and the model leaves it out of that sample's fusion and heatmap
  (``batch["dropped"]``, one name or None a sample; present only when a sample lost one).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from ..errors import DataError, DataWarning
from ..sensors import parse_sensors
from .flip import SIDE_PROMPT_MODES, flip_prompt
from .kitti import VOD_CLASSES
from .vod import VoDRoot

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLASS_INDEX = {c: i for i, c in enumerate(VOD_CLASSES)}
DROP_STREAM = 1   # the modality-dropout draws: default_rng([seed, epoch, index, DROP_STREAM])


# -- pure transforms (numpy) --------------------------------------------------------------------
def flip_points_y(points) -> np.ndarray:
    """Mirror points (N, D>=3) about the LiDAR x axis: y -> -y; other columns unchanged."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, 1] = -out[:, 1]
    return out


def flip_boxes(boxes) -> np.ndarray:
    """Mirror LiDAR boxes (K, 7): y -> -y, yaw -> -yaw (wrapped to [-pi, pi))."""
    out = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
    out[:, 1] = -out[:, 1]
    out[:, 6] = np.mod(-out[:, 6] + np.pi, 2 * np.pi) - np.pi
    return out.astype(np.float32)


def flip_lidar2img(lidar2img, width: float) -> np.ndarray:
    """lidar2img (4, 4) of the mirrored scene and image: ``M_img(W) @ lidar2img @ M_pts``."""
    m_pts = np.diag([1.0, -1.0, 1.0, 1.0])
    m_img = np.eye(4)
    m_img[0, 0], m_img[0, 2] = -1.0, float(width)  # u*d -> (W - u)*d
    return m_img @ np.asarray(lidar2img, dtype=np.float64) @ m_pts


def scale_lidar2img(lidar2img, sx: float, sy: float) -> np.ndarray:
    """lidar2img (4, 4) of an image resized by (sx, sy): ``diag(sx, sy, 1, 1) @ lidar2img``."""
    return np.diag([sx, sy, 1.0, 1.0]) @ np.asarray(lidar2img, dtype=np.float64)


def project(points, lidar2img):
    """LiDAR points (N, 3+) -> pixels (N, 2) and depth (N,) through a 4x4 lidar2img."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    hom = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.asarray(lidar2img).T  # (N, 4)
    depth = hom[:, 2]
    return hom[:, :2] / np.where(np.abs(depth) < 1e-9, 1e-9, depth)[:, None], depth


def in_range_points(points, point_range) -> np.ndarray:
    """(N,) bool: x, y, z inside [min, max) of point_range (6,)."""
    p = np.asarray(points)
    if p.dtype == np.float32 and p.ndim == 2:
        # float32 points against each bound rounded up to float32: the same answers as the
        # float64 comparison (no float32 lies between a bound and its round-up), ~10x faster
        r = [_ceil_float32(float(v)) for v in point_range]
        keep = (p[:, 0] >= r[0]) & (p[:, 0] < r[3])
        for i in (1, 2):
            keep &= p[:, i] >= r[i]
            keep &= p[:, i] < r[i + 3]
        return keep
    r = np.asarray(point_range, dtype=np.float64)
    return np.all((p[:, :3] >= r[:3]) & (p[:, :3] < r[3:]), axis=1)


def _ceil_float32(v: float) -> np.float32:
    """The smallest float32 >= v."""
    f = np.float32(v)
    return np.nextafter(f, np.float32(np.inf)) if float(f) < v else f


def in_range_boxes(boxes, point_range) -> np.ndarray:
    """(K,) bool: BEV centre inside the x-y range."""
    r = np.asarray(point_range, dtype=np.float64)
    b = np.asarray(boxes).reshape(-1, 7)
    return (b[:, 0] >= r[0]) & (b[:, 0] < r[3]) & (b[:, 1] >= r[1]) & (b[:, 1] < r[4])


def resize_image(image: torch.Tensor, scale: float):
    """(3, H, W) float -> resized image and the exact factors (sx, sy) after rounding."""
    _, H, W = image.shape
    h, w = max(1, int(round(H * scale))), max(1, int(round(W * scale)))
    if (h, w) == (H, W):
        return image, 1.0, 1.0
    out = F.interpolate(image[None], size=(h, w), mode="bilinear", align_corners=False,
                        antialias=scale < 1.0)[0]
    return out, w / W, h / H


def _normalise(image_uint8: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32 ImageNet-normalised."""
    t = torch.from_numpy(np.array(image_uint8, dtype=np.uint8, copy=True)).permute(2, 0, 1)
    t = t.contiguous().float().div_(255.0)             # in place: the same values, fewer copies
    return t.sub_(torch.tensor(IMAGENET_MEAN).view(3, 1, 1)).div_(
        torch.tensor(IMAGENET_STD).view(3, 1, 1))


# -- datasets ---------------------------------------------------------------------------------------
_small_split_warned: set = set()


def small_scene_split(vod_root, split: str) -> str | None:
    """Why ``split`` of a synthetic root is small, in one line, or None.

    Our synthetic roots deal whole scenes (``frames_per_scene`` consecutive frames, from
    ``synth.json``) to train / val / test, so a root of few scenes gives splits far from their
    59 / 15 / 26 % share; returned when the split holds under 3/4 of its share of the frames.
    """
    import json

    from .synth.writer import SPLIT_FRACTIONS  # lazy: the generator, for synthetic roots
    meta = vod_root.root / "synth.json"
    share = dict(SPLIT_FRACTIONS).get(split)
    if share is None or not meta.is_file():
        return None
    try:
        fps = int(json.loads(meta.read_text()).get("frames_per_scene") or 0)
    except (ValueError, AttributeError, TypeError):
        return None
    total = sum(len(v) for v in vod_root.splits.values())
    n = len(vod_root.splits.get(split, ()))
    if fps <= 0 or not total or n >= 0.75 * share * total:
        return None
    scenes = lambda ids: len({int(i) // fps for i in ids})  # noqa: E731
    counts = ", ".join(f"{k} {len(v)} frames / {scenes(v)} scene{'s' * (scenes(v) != 1)}"
                       for k, v in vod_root.splits.items())
    return (f"{vod_root.root}: split '{split}' holds {n} of {total} frames ({n / total:.0%}; "
            f"{share:.0%} nominal) because the synthetic root is split by scene "
            f"({fps} frames a scene: {counts}); write more frames or fewer a scene "
            f"(t2s synth --frames N --frames-per-scene K)")


def warn_small_scene_split(vod_root, split: str) -> None:
    """:func:`small_scene_split` as a :class:`DataWarning`, once per root and split."""
    key = (str(vod_root.root), split)
    if key in _small_split_warned:
        return
    msg = small_scene_split(vod_root, split)
    if msg:
        import warnings

        _small_split_warned.add(key)
        warnings.warn(msg, DataWarning, stacklevel=3)


class GroundingDataset(Dataset):
    """Frames of one split of a VoD-layout root -> sample dicts (see :func:`collate`).

    ``train=True`` turns on the random flip (probability ``flip_prob``). Range filtering
    (``range_filter``) and the LiDAR subsampling to at most ``max_lidar_points`` (0 = all)
    apply in both modes, so that training and evaluation see the same point density; in
    evaluation the subsample is drawn from a generator seeded by the frame index alone.
    Call :meth:`set_epoch` once per epoch (the engine does).
    """

    def __init__(self, root, split: str, sensors: str = "C+L+R5",
                 point_range=(0.0, -25.6, -3.0, 51.2, 25.6, 2.0), image_scale: float = 1.0,
                 train: bool = False, flip_prob: float = 0.5, range_filter: bool = True,
                 max_lidar_points: int = 0, seed: int = 0, vod_root=None,
                 side_prompts: str = "rewrite", cache_dir=None, modality_dropout: float = 0.0,
                 droppable=None):
        if side_prompts not in SIDE_PROMPT_MODES:
            raise ValueError(f"data.flip_side_prompts must be one of "
                             f"{', '.join(SIDE_PROMPT_MODES)}, got {side_prompts!r}")
        self.side_prompts = side_prompts

        sensor_set = parse_sensors(sensors)
        self.modalities = sensor_set.modalities
        self.root = vod_root if vod_root is not None else VoDRoot(root, radar=sensor_set.radar)
        if split not in self.root.splits:
            raise DataError(f"{root}: split {split!r} not found (splits: "
                            f"{', '.join(sorted(self.root.splits))})")
        self.split = split
        self.ids = list(self.root.splits[split])
        if not self.ids:
            raise DataError(f"{root}: split {split!r} is empty")
        warn_small_scene_split(self.root, split)
        self.point_range = tuple(float(v) for v in point_range)
        self.image_scale = float(image_scale)
        self.train = bool(train)
        self.flip_prob = float(flip_prob) if train else 0.0
        self.range_filter = bool(range_filter)
        self.max_lidar_points = int(max_lidar_points)
        self.seed = int(seed)
        self.epoch = 0
        if not 0.0 <= float(modality_dropout) <= 1.0:
            raise ValueError(f"train.modality_dropout must be in [0, 1], got {modality_dropout}")
        self.modality_dropout = float(modality_dropout) if train else 0.0
        may_go = self.modalities if droppable is None else droppable
        self.droppable = (tuple(m for m in self.modalities if m in may_go)
                          if len(self.modalities) > 1 else ())
        self.cache = (SampleCache(cache_dir, self.root, self.modalities, self.point_range,
                                  self.image_scale, self.range_filter) if cache_dir else None)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.ids)

    def rng(self, index: int) -> np.random.Generator:
        if not self.train:
            return np.random.default_rng([int(index)])
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> dict:
        if self.cache is None:
            return self.item(index)[1]
        fid = self.ids[index % len(self.ids)]
        prepared = self.cache.get(fid)
        if prepared is None:
            prepared = self.cache.put(fid, prepare_sample(
                self.root.frame(fid, split=self.split), self.modalities, self.point_range,
                self.image_scale, self.range_filter))
        rng = self.rng(index)                # the same draws as item(): flip, then subsample
        flip = self.flip_prob > 0 and rng.random() < self.flip_prob
        return self._drop(finish_sample(prepared, flip, self.max_lidar_points, rng,
                                        self.side_prompts), index)

    def item(self, index: int) -> tuple:
        """``(Frame, sample dict)`` of ``index`` (evaluation keeps the frame for its records)."""
        frame = self.root.frame(self.ids[index % len(self.ids)], split=self.split)
        rng = self.rng(index)
        flip = self.flip_prob > 0 and rng.random() < self.flip_prob
        return frame, self._drop(make_sample(frame, self.modalities, self.point_range,
                                             self.image_scale, flip, self.range_filter,
                                             self.max_lidar_points, rng,
                                             side_prompts=self.side_prompts), index)

    def dropped_modality(self, index: int) -> str | None:
        """The modality sample ``index`` loses this epoch (training-time modality dropout),
        or None."""
        if not (self.modality_dropout > 0 and self.droppable):
            return None
        rng = np.random.default_rng([self.seed, self.epoch, int(index), DROP_STREAM])
        if rng.random() >= self.modality_dropout:
            return None
        return self.droppable[int(rng.integers(len(self.droppable)))]

    def _drop(self, sample: dict, index: int) -> dict:
        if self.modality_dropout > 0:
            sample["dropped"] = self.dropped_modality(index)
        return sample


def make_sample(frame, modalities, point_range, image_scale=1.0, flip=False,
                range_filter=True, max_lidar_points=0, rng=None, side_prompts="rewrite") -> dict:
    """One Frame -> sample dict of tensors (LiDAR frame), optionally flipped and filtered.

    A flip rewrites the prompt's side words; a prompt the flip cannot keep true (see
    :func:`t2s.data.flip.flip_prompt`, ``side_prompts`` = ``rewrite`` | ``skip``) is not
    flipped (``sample["flipped"]`` says what was done).
    ``= finish_sample(prepare_sample(frame, ...), flip, max_lidar_points, rng, side_prompts)``.
    """
    return finish_sample(prepare_sample(frame, modalities, point_range, image_scale, range_filter),
                         flip, max_lidar_points, rng, side_prompts)


def prepare_sample(frame, modalities, point_range, image_scale=1.0, range_filter=True) -> dict:
    """The part of :func:`make_sample` that draws nothing at random (what
    :class:`SampleCache` keeps): labels, calibration scaled to the input image, the image
    (ImageNet-normalised and resized; kept as uint8 ``image_u8`` when no resize is needed),
    range-filtered points and boxes."""
    boxes = np.asarray(frame.boxes, dtype=np.float32).reshape(-1, 7)
    try:
        labels = np.array([CLASS_INDEX[str(c)] for c in frame.classes], dtype=np.int64)
    except KeyError as e:
        raise DataError(f"frame {frame.frame_id}: class {e.args[0]!r} is not a VoD class "
                        f"({', '.join(VOD_CLASSES)})") from None
    lidar2img = np.asarray(frame.calib_lidar.sensor_to_img, dtype=np.float64)
    p = {"frame_id": str(frame.frame_id), "prompt": frame.prompt or "",
         "meaning": getattr(frame, "meaning", None)}

    # image_scale is the input size relative to VoD's full-resolution camera; a root written
    # already shrunk (synthetic --image-scale) is resized by the remaining factor only, and
    # never enlarged (a root smaller than the requested scale is used at its own size)
    image_scale = min(1.0, float(image_scale) / float(getattr(frame, "pixel_scale", 1.0) or 1.0))
    if "camera" in modalities:
        pixels = frame.image
        H, W = np.shape(pixels)[:2]
        if (max(1, int(round(H * image_scale))), max(1, int(round(W * image_scale)))) == (H, W):
            p["image_u8"] = np.ascontiguousarray(pixels, dtype=np.uint8)  # resize_image: none
            p["image_hw"] = (H, W)
            lidar2img = scale_lidar2img(lidar2img, 1.0, 1.0)
        else:
            image, sx, sy = resize_image(_normalise(pixels), image_scale)
            lidar2img = scale_lidar2img(lidar2img, sx, sy)
            p["image"], p["image_hw"] = image, tuple(image.shape[-2:])
    else:  # no camera: lidar2img kept consistent anyway (size (0, 0) when no image exists)
        W, H = frame.image_size if frame.image_size is not None else (0, 0)
        sx = sy = image_scale
        lidar2img = scale_lidar2img(lidar2img, sx, sy)
        p["image_hw"] = (int(round(H * sy)), int(round(W * sx)))

    lidar = np.asarray(frame.lidar, dtype=np.float32) if "lidar" in modalities else None
    radar = np.asarray(frame.radar_lidar, dtype=np.float32) if "radar" in modalities else None
    if range_filter:
        if lidar is not None:
            lidar = lidar[in_range_points(lidar, point_range)]
        if radar is not None:
            radar = radar[in_range_points(radar, point_range)]
        keep = in_range_boxes(boxes, point_range)
        boxes, labels = boxes[keep], labels[keep]
    p.update(boxes=boxes, labels=labels, lidar2img=lidar2img, lidar=lidar, radar=radar)
    return p


def finish_sample(p: dict, flip=False, max_lidar_points=0, rng=None,
                  side_prompts="rewrite") -> dict:
    """The rest of :func:`make_sample` on a :func:`prepare_sample` dict (left unchanged):
    the LiDAR subsample, the flip, tensors."""
    sample = {"frame_id": p["frame_id"], "prompt": p["prompt"], "flipped": flip}
    if flip:
        mirrored = flip_prompt(sample["prompt"], p["meaning"], side_prompts)
        flip = mirrored is not None
        sample.update(prompt=mirrored if flip else sample["prompt"], flipped=flip)
    image = p.get("image")
    if "image_u8" in p:
        image = _normalise(p["image_u8"])
    image_hw = p["image_hw"]
    boxes, labels, lidar2img = p["boxes"], p["labels"], p["lidar2img"]
    lidar, radar = p["lidar"], p["radar"]
    if lidar is not None and max_lidar_points and len(lidar) > max_lidar_points:
        rng = rng if rng is not None else np.random.default_rng(0)
        lidar = lidar[np.sort(rng.choice(len(lidar), max_lidar_points, replace=False))]

    if flip:
        boxes = flip_boxes(boxes)
        if lidar is not None:
            lidar = flip_points_y(lidar)
        if radar is not None:
            radar = flip_points_y(radar)  # v_r, v_r_comp (cols 4, 5) are radial: unchanged
        width = image.shape[-1] if image is not None else image_hw[1]
        lidar2img = flip_lidar2img(lidar2img, width)
        if image is not None:
            image = torch.flip(image, dims=[-1])

    sample.update(
        image=image,
        image_hw=tuple(image.shape[-2:]) if image is not None else tuple(image_hw),
        lidar2img=torch.from_numpy(lidar2img.astype(np.float32)),
        lidar=torch.from_numpy(np.ascontiguousarray(lidar)) if lidar is not None else None,
        radar=torch.from_numpy(np.ascontiguousarray(radar)) if radar is not None else None,
        target={"boxes": torch.from_numpy(np.ascontiguousarray(boxes, dtype=np.float32)),
                "labels": torch.from_numpy(np.asarray(labels, dtype=np.int64))},
    )
    return sample


# -- per-frame cache of prepared samples ------------------------------------------------------------
#: bump when prepare_sample's output changes in a way the hashed sources below do not show
CACHE_FORMAT = 1
_CACHE_SOURCES = ("t2s.data.dataset", "t2s.data.vod", "t2s.data.kitti", "t2s.data.calib",
                  "t2s.geometry", "t2s.sensors")
_ARRAYS = ("boxes", "labels", "lidar2img", "lidar", "radar", "image", "image_u8")


def _code_hash() -> str:
    """Hash of the sources that read and prepare a frame (an edit invalidates the cache)."""
    h = hashlib.sha1(str(CACHE_FORMAT).encode())
    for name in _CACHE_SOURCES:
        mod = sys.modules.get(name) or __import__(name, fromlist=["_"])
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


class SampleCache:
    """:func:`prepare_sample` results on disk, one ``.npz`` per frame (uncompressed).

    ``cache_dir/<key>/<frame id>.npz`` (``data.cache_dir``, resolved by :func:`cache_folder`:
    by default in the user's cache folder; nothing is written into the data root). ``key``
    hashes the root (its resolved path), the preparation options (sensors, radar variant,
    point range, image scale, range filter) and the sources of the data pipeline (any edit to
    them starts a new key). Every file also records the size and modification time of the
    frame's own files in the root (every file named ``<frame id>.*``) and of the root's
    top-level files: a frame whose files changed is prepared again. The random part of a
    sample (subsample, flip) is drawn after loading, so a cached sample equals an uncached one
    (tests/test_speed_equivalence.py). Old keys are not removed (delete the folder to reclaim
    the space). A folder that cannot be written (read-only, full, a file in the way) leaves
    the samples uncached, never failing the run.
    """

    def __init__(self, cache_dir, vod_root, modalities, point_range, image_scale, range_filter):
        root = Path(vod_root.root).resolve()
        self.root = root
        opts = {"root": str(root), "radar": getattr(vod_root, "radar", None),
                "modalities": list(modalities), "point_range": list(point_range),
                "image_scale": float(image_scale), "range_filter": bool(range_filter),
                "code": _code_hash()}
        key = hashlib.sha1(json.dumps(opts, sort_keys=True).encode()).hexdigest()[:20]
        self.dir = Path(cache_dir) / key
        self._stats = None

    def _frame_stats(self) -> dict:
        """frame id -> stamp of its files (and the root's top-level files), one walk."""
        if self._stats is None:
            per, top = {}, []
            for base, dirs, files in os.walk(self.root):
                dirs[:] = sorted(d for d in dirs if not d.startswith("."))
                for f in sorted(files):
                    st = os.stat(os.path.join(base, f))
                    entry = f"{os.path.relpath(os.path.join(base, f), self.root)}:{st.st_size}:" \
                            f"{st.st_mtime_ns}"
                    if base == str(self.root):
                        top.append(entry)
                    else:
                        per.setdefault(f.split(".")[0], []).append(entry)
            top = "|".join(top)
            self._stats = {k: hashlib.sha1(("|".join(v) + "#" + top).encode()).hexdigest()
                           for k, v in per.items()}
        return self._stats

    def _stamp(self, frame_id) -> str:
        return self._frame_stats().get(str(frame_id), "")

    def _path(self, frame_id) -> Path:
        return self.dir / f"{frame_id}.npz"

    def get(self, frame_id) -> dict | None:
        path = self._path(frame_id)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("stamp") != self._stamp(frame_id):
                    return None
                p = {k: (z[k] if k in z.files else None) for k in _ARRAYS}
        except (OSError, KeyError, ValueError):
            return None
        if p["image"] is not None:
            p["image"] = torch.from_numpy(p["image"])
        if p["image_u8"] is None:
            del p["image_u8"]
        p.update(frame_id=meta["frame_id"], prompt=meta["prompt"], meaning=meta["meaning"],
                 image_hw=tuple(meta["image_hw"]))
        return p

    def put(self, frame_id, p: dict) -> dict:
        """Store ``p`` (returned as it is); a failed write leaves no file behind."""
        meta = {"stamp": self._stamp(frame_id), "frame_id": p["frame_id"], "prompt": p["prompt"],
                "meaning": p["meaning"], "image_hw": list(p["image_hw"])}
        arrays = {k: (p[k].numpy() if torch.is_tensor(p[k]) else p[k])
                  for k in _ARRAYS if p.get(k) is not None}
        path = self._path(frame_id)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
            os.replace(tmp, path)
        except (OSError, TypeError, ValueError):   # read-only or full disk, odd meaning: uncached
            try:
                tmp.unlink(missing_ok=True)
            except OSError:                        # no folder to hold it (a file in the way)
                pass
        return p


class RepeatDataset(Dataset):
    """``factor`` passes over ``dataset`` per epoch (mmdet's RepeatDataset).

    Index ``i`` reads frame ``i % len(dataset)``; the augmentation seed uses ``i`` itself, so
    the repeats of a frame within one epoch are augmented independently.
    """

    def __init__(self, dataset: GroundingDataset, factor: int):
        if int(factor) < 1:
            raise ValueError(f"RepeatDataset factor must be >= 1, got {factor}")
        self.dataset, self.factor = dataset, int(factor)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return self.factor * len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        return self.dataset[index]  # GroundingDataset wraps the index itself

    @property
    def ids(self):
        return self.dataset.ids


def collate(samples: list) -> dict:
    """List of sample dicts -> the batch of docs/interfaces.md.

    Images of different sizes are zero-padded at the bottom/right to the largest (H, W);
    ``image_hw`` is that padded size (``lidar2img`` needs no change for such padding).
    """
    if not samples:
        raise ValueError("collate got an empty list of samples")
    images = [s["image"] for s in samples]
    if all(im is None for im in images):
        batch_images = None
        image_hw = tuple(max(s["image_hw"][i] for s in samples) for i in (0, 1))
    elif any(im is None for im in images):
        raise ValueError("collate: some samples have an image and some do not")
    else:
        H = max(im.shape[-2] for im in images)
        W = max(im.shape[-1] for im in images)
        batch_images = images[0].new_zeros((len(images), 3, H, W))  # (B, 3, H, W)
        for i, im in enumerate(images):
            batch_images[i, :, :im.shape[-2], :im.shape[-1]] = im
        image_hw = (H, W)

    def _list(key):
        vals = [s[key] for s in samples]
        return None if all(v is None for v in vals) else vals

    dropped = [s.get("dropped") for s in samples]
    extra = {"dropped": dropped} if any(d is not None for d in dropped) else {}
    return {
        **extra,
        "images": batch_images,
        "lidar2img": torch.stack([s["lidar2img"] for s in samples]),  # (B, 4, 4)
        "image_hw": image_hw,
        "lidar": _list("lidar"),
        "radar": _list("radar"),
        "prompts": [s["prompt"] for s in samples],
        "targets": [s["target"] for s in samples],
        "frame_ids": [s["frame_id"] for s in samples],
    }


def user_cache_root() -> Path:
    """The user's cache folder of the workbench: ``$T2S_CACHE``, else ``$XDG_CACHE_HOME/t2s``,
    else ``~/.cache/t2s``."""
    if os.environ.get("T2S_CACHE"):
        return Path(os.environ["T2S_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base).expanduser() if base else Path.home() / ".cache") / "t2s"


def cache_folder(data_cfg) -> Path | None:
    """``data.cache_dir`` as a folder; None: off (``""``).

    An absolute path (or ``~/...``) is used as it is; a relative one lies in the user's cache
    folder (:func:`user_cache_root`: ``$T2S_CACHE``, else ``$XDG_CACHE_HOME/t2s``, else
    ``~/.cache/t2s``), never inside ``data.root``: a data root is the user's, and may be
    read-only or shared.  Entries are keyed by the root's resolved path (and the options and
    code, :class:`SampleCache`), so one cache folder serves every root.
    """
    folder = getattr(data_cfg, "cache_dir", "")
    if not folder:
        return None
    folder = Path(folder).expanduser()
    return folder if folder.is_absolute() else user_cache_root() / folder


def droppable_modalities(model_cfg) -> tuple:
    """The modalities training-time dropout may remove from a sample: any but the last BEV
    one (lidar or radar) of a model whose queries come from the BEV heatmap."""
    mods = tuple(model_cfg.modalities)
    bev = [m for m in mods if m != "camera"]
    if getattr(model_cfg, "query_init", "") == "heatmap" and len(bev) == 1:
        return tuple(m for m in mods if m not in bev)
    return mods


def build_dataset(cfg, split: str, train: bool, seed: int = 0):
    """GroundingDataset (wrapped in RepeatDataset for training) from a top-level ``Config``
    (its ``data`` section, and the model's sensor set and point range)."""
    data_cfg = cfg.data
    ds = GroundingDataset(data_cfg.root, split, sensors=cfg.model.sensors,
                          point_range=cfg.model.point_range, image_scale=data_cfg.image_scale,
                          train=train, flip_prob=data_cfg.flip_prob,
                          range_filter=data_cfg.range_filter,
                          max_lidar_points=data_cfg.max_lidar_points, seed=seed,
                          side_prompts=data_cfg.flip_side_prompts,
                          cache_dir=cache_folder(data_cfg),
                          modality_dropout=cfg.train.modality_dropout if train else 0.0,
                          droppable=droppable_modalities(cfg.model))
    if train and data_cfg.repeat > 1:
        return RepeatDataset(ds, data_cfg.repeat)
    return ds
