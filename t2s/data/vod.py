"""Reader for the View-of-Delft / Talk2Sensors layout (REFERENCE.md §2-3, docs/interfaces.md).

``VoDRoot(root, radar="R5")`` indexes a root; ``.frame(id)`` reads one :class:`Frame`.

Policies (documented choices):

* Splits come from ``lidar/ImageSets/*.txt`` (else the first radar folder's ``ImageSets/``);
  a root without ``ImageSets/`` reads as one split ``all`` holding the ids found in
  ``lidar/training/velodyne``.  Frames are looked up in ``training/``; frames of the ``test``
  split in ``testing/`` first, then ``training/``.
* Test frames may lack their label file: they read with an empty referred set and
  ``has_labels=False``.  In any other split a missing label, calib, LiDAR scan or (when the
  root holds a ``prompt/`` folder) prompt raises :class:`DataError` naming the file.  A
  missing prompt raises in the test split too: the release ships test prompts.
* ``image_2``, ``label_2`` and ``pose`` of the radar folders may be symlinks, copies or
  absent: the reader only takes radar points and the radar calib from a radar folder, the
  rest from ``lidar/``.  (The example set's radar folder holds JSON labels; they are not read.)
* ``moving`` is VoD's ``truncated`` field equal to 1 (it may also hold a track id, which
  reads as not moving).
* Image, pose and sidecars are optional: absent -> ``None``.  The image is read lazily (PIL);
  ``image_size`` comes from the file header.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..geometry import camera_labels_to_lidar_boxes, radar_to_lidar_transform, transform_points
from .calib import Calib, read_calib
from .kitti import LIDAR_RECORD, RADAR_RECORD, Labels, read_labels, read_points

RADAR_FOLDERS = {"R1": "radar", "R3": "radar_3frames", "R5": "radar_5frames"}
IMAGE_EXTS = (".jpg", ".png", ".jpeg")
POSE_KEYS = ("odomToCamera", "mapToCamera", "UTMToCamera")
_ID_RE = re.compile(r"^\d+$")


def normalise_radar(radar) -> str | None:
    """``"R5"``, ``"r3"``, ``5``, ``"R"`` (= R5) or None -> ``"R1" | "R3" | "R5" | None``."""
    if radar is None or (isinstance(radar, str) and radar.lower() in ("", "none")):
        return None
    key = str(radar).upper()
    key = {"R": "R5", "1": "R1", "3": "R3", "5": "R5"}.get(key, key)
    if key not in RADAR_FOLDERS:
        raise ValueError(f"unknown radar choice {radar!r}: use R1, R3 or R5 (or None)")
    return key


def frame_id_str(frame_id) -> str:
    """An int or digit string -> VoD's zero-padded 5-digit id (longer ids are kept)."""
    s = str(frame_id).strip()
    if not _ID_RE.match(s):
        raise DataError(f"frame id {frame_id!r} is not a number")
    return s.zfill(5)


@dataclass
class Frame:
    """One frame of a VoD-layout root (fields as in docs/interfaces.md)."""

    frame_id: str
    split: str
    lidar: np.ndarray                  # (N, 4) float32, LiDAR frame
    radar: np.ndarray                  # (M, 7) float32, radar frame
    radar_lidar: np.ndarray            # (M, 7) float32, xyz in the LiDAR frame
    calib_lidar: Calib
    calib_radar: Calib | None
    image_path: Path | None
    image_size: tuple[int, int] | None  # (W, H)
    pose: dict | None                   # name -> (4, 4)
    prompt: str | None
    labels: Labels                      # referred objects, camera frame
    boxes: np.ndarray                   # (K, 7) LiDAR [x y z l w h yaw]
    classes: np.ndarray                 # (K,) str
    moving: np.ndarray                  # (K,) bool
    has_labels: bool = True
    cues: tuple | None = None
    meaning: dict | None = None
    all_labels: Labels | None = None
    all_boxes: np.ndarray | None = None
    objects: list | None = None
    radar_choice: str | None = None
    pixel_scale: float = 1.0            # image size relative to VoD's 1936 x 1216 (VoDRoot.pixel_scale)
    _image: np.ndarray | None = field(default=None, repr=False)

    @property
    def image(self) -> np.ndarray:
        """(H, W, 3) uint8, read on first access; DataError when the frame has no image."""
        if self._image is None:
            if self.image_path is None:
                raise DataError(f"frame {self.frame_id}: no image_2/{self.frame_id}"
                                f"{{{','.join(IMAGE_EXTS)}}} in the root")
            from PIL import Image
            try:
                with Image.open(self.image_path) as im:
                    self._image = np.asarray(im.convert("RGB"))
            except OSError as e:
                raise DataError(f"{self.image_path}: cannot read the image ({e})") from None
        return self._image

    def __repr__(self) -> str:
        return (f"Frame({self.frame_id!r}, split={self.split!r}, lidar={len(self.lidar)} pts, "
                f"radar {self.radar_choice}={len(self.radar)} pts, image_size={self.image_size}, "
                f"referred={list(map(str, self.classes))}, prompt={self.prompt!r})")


def _read_image_size(path: Path) -> tuple[int, int]:
    from PIL import Image
    try:
        with Image.open(path) as im:  # reads the header only
            return tuple(int(v) for v in im.size)
    except OSError as e:
        raise DataError(f"{path}: cannot read the image header ({e})") from None


def read_pose(path) -> dict:
    """VoD pose .json: one JSON object a line (or one object) -> name -> (4, 4) float64."""
    path = Path(path)
    text = path.read_text()
    objs = []
    try:
        objs = [json.loads(text)]
    except json.JSONDecodeError:
        for i, line in enumerate(text.splitlines(), start=1):
            if line.strip():
                try:
                    objs.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise DataError(f"{path}:{i}: not a JSON object ({e.msg})") from None
    pose = {}
    for obj in objs:
        if not isinstance(obj, dict):
            raise DataError(f"{path}: expected JSON objects of 4x4 matrices")
        for key, val in obj.items():
            arr = np.asarray(val, dtype=np.float64)
            if arr.size != 16:
                raise DataError(f"{path}: pose '{key}' has {arr.size} numbers, expected 16")
            pose[key] = arr.reshape(4, 4)
    return pose


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None


def read_pixel_scale(root) -> float:
    """Image size of a root relative to VoD's camera: ``image_scale`` of ``ROOT/synth.json``
    (our synthetic benchmark), 1.0 without that file."""
    meta = Path(root) / "synth.json"
    if meta.is_file():
        data = _read_json(meta)
        scale = data.get("image_scale", 1.0) if isinstance(data, dict) else None
        if not isinstance(scale, (int, float)) or not 0 < scale <= 1:
            raise DataError(f"{meta}: image_scale must be a number in (0, 1], got {scale!r}")
        return float(scale)
    return 1.0


def root_of(path, levels: int = 4) -> Path | None:
    """The VoD-layout root (a folder holding ``lidar/``) that holds ``path`` (a label folder
    such as ``ROOT/lidar/training/label_2``), looking up to ``levels`` folders up; or None."""
    p = Path(path).absolute()
    for cand in [p, *p.parents][:levels + 1]:
        if (cand / "lidar").is_dir():
            return cand
    return None


class VoDRoot:
    """Index of a VoD / Talk2Sensors root.  ``radar``: R1 | R3 | R5 | None (no radar)."""

    def __init__(self, root, radar="R5"):
        self.root = Path(root)
        self.radar = normalise_radar(radar)
        self.lidar_dir = self.root / "lidar"
        if not (self.lidar_dir / "training").is_dir():
            raise DataError(f"{self.lidar_dir / 'training'}: folder is missing "
                            f"(not a View-of-Delft root: expected lidar/training/velodyne ...)")
        if (self.root / "synth.json").is_file():   # a synthetic root of another generator version
            from .synth.writer import version_problem  # lazy: the generator, for synthetic roots
            problem = version_problem(_read_json(self.root / "synth.json"))
            if problem:
                raise DataError(f"{self.root / 'synth.json'}: {problem}")
        self.radar_found = {k: (self.root / v / "training" / "velodyne").is_dir()
                            for k, v in RADAR_FOLDERS.items()}
        if self.radar is not None and not self.radar_found[self.radar]:
            folder = self.root / RADAR_FOLDERS[self.radar] / "training" / "velodyne"
            found = [f"{RADAR_FOLDERS[k]} ({k})" for k, ok in self.radar_found.items() if ok]
            raise DataError(f"{folder}: radar folder for {self.radar} is missing (radar folders "
                            f"found: {', '.join(found) or 'none'}); choose another radar option")
        self.radar_dir = self.root / RADAR_FOLDERS[self.radar] if self.radar else None
        # folders searched for prompt/ and sidecars: lidar first, then the radar folders
        self._meta_bases = [self.lidar_dir] + [self.root / v for v in RADAR_FOLDERS.values()]
        self.has_prompts = any((b / sub / "prompt").is_dir() for b in self._meta_bases
                               for sub in ("training", "testing"))
        self.splits = self._read_splits()
        self._split_of = {}
        for name, ids in self.splits.items():
            for i in ids:
                self._split_of.setdefault(i, name)

    @property
    def pixel_scale(self) -> float:
        """Size of this root's images relative to VoD's 1936 x 1216 camera (1.0 for real data).

        Our synthetic benchmark records its ``--image-scale`` in ``ROOT/synth.json``; label 2D
        boxes are in the shrunk image's pixels, so the VoD 40 px height rule becomes
        ``40 * pixel_scale`` there (``t2s.eval.vod_protocol.evaluate_vod(min_height=...)``).
        """
        if getattr(self, "_pixel_scale", None) is not None:
            return self._pixel_scale
        self._pixel_scale = self._read_pixel_scale()
        return self._pixel_scale

    def _read_pixel_scale(self) -> float:
        return read_pixel_scale(self.root)

    # ----------------------------------------------------------------- index
    def _read_splits(self) -> dict:
        sets_dir = next((d for d in [self.lidar_dir / "ImageSets"]
                         + [self.root / v / "ImageSets" for v in RADAR_FOLDERS.values()]
                         if d.is_dir()), None)
        if sets_dir is None:
            velo = self.lidar_dir / "training" / "velodyne"
            ids = sorted(p.stem for p in velo.glob("*.bin")) if velo.is_dir() else []
            if not ids:
                raise DataError(f"{velo}: no .bin scans found (and no ImageSets/ folder)")
            return {"all": ids}
        splits = {}
        order = {"train": 0, "val": 1, "test": 2}
        for path in sorted(sets_dir.glob("*.txt"), key=lambda p: (order.get(p.stem, 3), p.stem)):
            ids = []
            for i, line in enumerate(path.read_text().splitlines(), start=1):
                s = line.strip()
                if not s:
                    continue
                if not _ID_RE.match(s):
                    raise DataError(f"{path}:{i}: frame id {s!r} is not a number")
                ids.append(s.zfill(5))
            missing = [i for i in ids if self._find(self.lidar_dir, path.stem, "velodyne", i,
                                                    ".bin") is None]
            if missing:
                raise DataError(
                    f"{path}: {len(missing)} of {len(ids)} ids have no "
                    f"lidar/*/velodyne/<id>.bin: {', '.join(missing[:5])}"
                    f"{' ...' if len(missing) > 5 else ''}")
            splits[path.stem] = ids
        if not splits:
            raise DataError(f"{sets_dir}: no split files (train.txt, val.txt, test.txt)")
        return splits

    @staticmethod
    def _subdirs(split: str) -> tuple[str, ...]:
        return ("testing", "training") if split == "test" else ("training",)

    def _find(self, base: Path, split: str, kind: str, frame_id: str, exts) -> Path | None:
        exts = (exts,) if isinstance(exts, str) else exts
        for sub in self._subdirs(split):
            for ext in exts:
                p = base / sub / kind / f"{frame_id}{ext}"
                if p.is_file():
                    return p
        return None

    def _expected(self, base: Path, split: str, kind: str, frame_id: str, ext: str) -> Path:
        return base / self._subdirs(split)[0] / kind / f"{frame_id}{ext}"

    def _find_meta(self, split, kind, frame_id, ext):
        for base in self._meta_bases:
            p = self._find(base, split, kind, frame_id, ext)
            if p is not None:
                return p
        return None

    @property
    def ids(self) -> list:
        return list(self._split_of)

    def split_of(self, frame_id) -> str:
        fid = frame_id_str(frame_id)
        if fid not in self._split_of:
            raise DataError(f"{self.root}: frame {fid} is in no split "
                            f"({', '.join(f'{k}: {len(v)}' for k, v in self.splits.items())})")
        return self._split_of[fid]

    def frames(self, split=None):
        """Frames of one split (all splits when None), in file order."""
        if split is not None and split not in self.splits:
            raise DataError(f"{self.root}: unknown split {split!r} (have {sorted(self.splits)})")
        for name, ids in self.splits.items():
            if split is None or name == split:
                for fid in ids:
                    yield self.frame(fid, split=name)

    def __len__(self) -> int:
        return len(self._split_of)

    # ----------------------------------------------------------------- parts
    def read_radar(self, frame_id, radar, split=None):
        """Radar points (M, 7) in the radar frame and the radar calib of any accumulation."""
        key = normalise_radar(radar)
        fid = frame_id_str(frame_id)
        split = split or self.split_of(fid)
        base = self.root / RADAR_FOLDERS[key]
        if not self.radar_found[key]:
            raise DataError(f"{base / 'training' / 'velodyne'}: radar folder for {key} is missing")
        bin_path = self._find(base, split, "velodyne", fid, ".bin")
        if bin_path is None:
            raise DataError(f"{self._expected(base, split, 'velodyne', fid, '.bin')}: "
                            f"radar scan is missing")
        calib_path = self._find(base, split, "calib", fid, ".txt")
        if calib_path is None:
            raise DataError(f"{self._expected(base, split, 'calib', fid, '.txt')}: radar "
                            f"calibration file is missing")
        return read_points(bin_path, RADAR_RECORD), read_calib(calib_path)

    def read_lidar_calib(self, frame_id, split=None) -> Calib:
        fid = frame_id_str(frame_id)
        split = split or self.split_of(fid)
        p = self._find(self.lidar_dir, split, "calib", fid, ".txt")
        if p is None:
            raise DataError(f"{self._expected(self.lidar_dir, split, 'calib', fid, '.txt')}: "
                            f"calibration file is missing")
        return read_calib(p)

    def read_prompt(self, frame_id, split=None) -> str | None:
        fid = frame_id_str(frame_id)
        split = split or self.split_of(fid)
        p = self._find_meta(split, "prompt", fid, ".txt")
        if p is None:
            if self.has_prompts:
                raise DataError(f"{self._expected(self.lidar_dir, split, 'prompt', fid, '.txt')}"
                                f": prompt file is missing (the root has prompt/ folders)")
            return None
        text = p.read_text(encoding="utf-8").strip()
        if not text:
            raise DataError(f"{p}: prompt file is empty (a prompt is one line of text)")
        return text

    def read_referred_labels(self, frame_id, split=None) -> tuple[Labels, bool]:
        """(labels of the referred objects, has_labels) following the per-split policy."""
        fid = frame_id_str(frame_id)
        split = split or self.split_of(fid)
        p = self._find(self.lidar_dir, split, "label_2", fid, ".txt")
        if p is None:
            if split == "test":
                return Labels(), False
            raise DataError(f"{self._expected(self.lidar_dir, split, 'label_2', fid, '.txt')}: "
                            f"label file is missing (only test frames may lack labels)")
        return read_labels(p, check_alpha=True), True

    def read_all_labels(self, frame_id, split=None) -> Labels | None:
        """Every labelled object of a frame (the ``label_all`` sidecar of our synthetic
        benchmark, referred or not, score 1), or None where the root has none."""
        fid = frame_id_str(frame_id)
        p = self._find_meta(split or self.split_of(fid), "label_all", fid, ".txt")
        return read_labels(p, check_alpha=True) if p is not None else None

    # ----------------------------------------------------------------- frame
    def frame(self, frame_id, split=None) -> Frame:
        fid = frame_id_str(frame_id)
        split = split or self.split_of(fid)
        velo = self._find(self.lidar_dir, split, "velodyne", fid, ".bin")
        if velo is None:
            raise DataError(f"{self._expected(self.lidar_dir, split, 'velodyne', fid, '.bin')}: "
                            f"LiDAR scan is missing")
        lidar = read_points(velo, LIDAR_RECORD)
        calib_lidar = self.read_lidar_calib(fid, split)
        T_lc = calib_lidar.sensor_to_cam  # (4, 4)

        if self.radar is not None:
            radar, calib_radar = self.read_radar(fid, self.radar, split)
            T = radar_to_lidar_transform(calib_radar.sensor_to_cam, T_lc)
            radar_lidar = transform_points(radar, T).astype(np.float32)  # (M, 7)
        else:
            radar = np.zeros((0, RADAR_RECORD), np.float32)
            radar_lidar, calib_radar = radar.copy(), None

        image_path = self._find(self.lidar_dir, split, "image_2", fid, IMAGE_EXTS)
        image_size = _read_image_size(image_path) if image_path is not None else None
        pose_path = self._find(self.lidar_dir, split, "pose", fid, ".json")
        pose = read_pose(pose_path) if pose_path is not None else None

        labels, has_labels = self.read_referred_labels(fid, split)
        boxes = camera_labels_to_lidar_boxes(labels.loc, labels.dims_hwl, labels.rot, T_lc)

        all_boxes = objects = cues = meaning = None
        all_labels = self.read_all_labels(fid, split)
        if all_labels is not None:
            all_boxes = camera_labels_to_lidar_boxes(all_labels.loc, all_labels.dims_hwl,
                                                     all_labels.rot, T_lc)
        p = self._find_meta(split, "objects", fid, ".json")
        if p is not None:
            data = _read_json(p)
            objects = data.get("objects") if isinstance(data, dict) else None
            if not isinstance(objects, list):
                raise DataError(f"{p}: expected {{\"objects\": [...]}}")
            if all_labels is not None and len(objects) != len(all_labels):
                raise DataError(f"{p}: {len(objects)} objects but label_all/{fid}.txt has "
                                f"{len(all_labels)} lines (they must be in the same order)")
        p = self._find_meta(split, "prompt_meta", fid, ".json")
        if p is not None:
            data = _read_json(p)
            if not isinstance(data, dict):
                raise DataError(f"{p}: expected a JSON object with 'cues' and 'meaning'")
            cues = tuple(data.get("cues", ())) if data.get("cues") is not None else None
            meaning = data.get("meaning")

        return Frame(
            frame_id=fid, split=split, lidar=lidar, radar=radar, radar_lidar=radar_lidar,
            calib_lidar=calib_lidar, calib_radar=calib_radar, image_path=image_path,
            image_size=image_size, pose=pose, prompt=self.read_prompt(fid, split),
            labels=labels, boxes=boxes.astype(np.float64),
            classes=np.asarray(labels.name, dtype=object),
            moving=np.asarray(labels.truncated) == 1, has_labels=has_labels, cues=cues,
            meaning=meaning, all_labels=all_labels, all_boxes=all_boxes, objects=objects,
            radar_choice=self.radar, pixel_scale=self.pixel_scale)

    def __repr__(self) -> str:
        sp = ", ".join(f"{k}: {len(v)}" for k, v in self.splits.items())
        return f"VoDRoot({str(self.root)!r}, radar={self.radar!r}; {sp})"


def best_radar(root) -> str | None:
    """The most accumulated radar choice present under ``root`` (R5 > R3 > R1), or None."""
    root = Path(root)
    for key in ("R5", "R3", "R1"):
        if (root / RADAR_FOLDERS[key] / "training" / "velodyne").is_dir():
            return key
    return None


def with_prompt(frame: Frame, prompt: str | None) -> Frame:
    """The same frame with another prompt (ground truth kept; cue tags dropped when changed).

    ``None`` keeps the frame's own prompt; an empty or blank prompt is a ValueError.
    """
    if prompt is None or prompt == frame.prompt:
        return frame
    if not isinstance(prompt, str) or not prompt.strip():
        raise ValueError(f"prompt for frame {frame.frame_id} is empty ({prompt!r}): type a "
                         f"prompt, or pass None for the frame's own")
    return replace(frame, prompt=prompt, cues=None, meaning=None)
