"""Shortcut probe of a synthetic root: can a rule without a sensor answer the prompts tagged
as needing it?

    python benchmarks/shortcuts.py ROOT [--limit N]

For each sensor that prompts are tagged as requiring, the attributes that only this sensor
reads are replaced by a prediction from what the other sensors see, and the prompt's
meaning is evaluated again.  A prompt is a *shortcut* when the predicted referred set is
exactly the tagged one.  One line per sensor, ending ``shortcut rate: N %``:

* radar: motion, direction and speed predicted from class, lane / band, side and heading
  (eight 45-degree sectors of the box yaw);
* camera: colour predicted from class, the object's mean LiDAR reflectance (six bins) and
  its size against the class prior (four bins);
* lidar: distance, side, lane, size and height predicted from class and colour (what the
  camera alone shows), distance and height as the cell's mean.

Every rule is the majority value (mean for numbers) of its cell, fitted on the frames of
*other* scenes (leave one scene out: frames of a scene share their objects), backing off to
coarser cells (dropping the last feature) where a cell is empty.  The root needs the
synthetic sidecars (``objects/``, ``label_all/``, ``prompt_meta/``, docs/interfaces.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from t2s.data.synth.prompts import object_attributes, referred_mask
from t2s.data.vod import VoDRoot
from t2s.errors import DataError
from t2s.geometry import points_in_boxes

SENSORS = ("radar", "camera", "lidar")
READS = {"radar": ("motion", "direction", "speed"), "camera": ("colour",),
         "lidar": ("distance", "side", "lane", "size", "height")}
NUMERIC = ("speed", "distance", "size", "height")
FEATURES = {"radar": "class, lane / band, side and heading",
            "camera": "class, LiDAR reflectance and size", "lidar": "class and colour"}
REFL_BINS = 6


def heading_bins(yaw) -> np.ndarray:
    """Eight 45-degree sectors of a LiDAR box yaw, sector 0 centred on +x."""
    return np.round(np.asarray(yaw, dtype=np.float64) / (np.pi / 4)).astype(int) % 8


def mean_reflectance(lidar, boxes) -> np.ndarray:
    """Mean LiDAR reflectance inside each box (NaN where no point falls inside)."""
    out = np.full(len(boxes), np.nan)
    for k, b in enumerate(np.asarray(boxes, dtype=np.float64).reshape(-1, 7)):
        r = 0.5 * np.hypot(b[3], b[4]) + 0.1
        near = lidar[(np.abs(lidar[:, 0] - b[0]) < r) & (np.abs(lidar[:, 1] - b[1]) < r)]
        if len(near):
            inside = points_in_boxes(near, b[None])[:, 0]
            if inside.any():
                out[k] = float(near[inside, 3].mean())
    return out


def _scene_of(vr, fid):
    """A frame's scene from its prompt_meta (else the frame is a scene of its own)."""
    p = vr.root / "lidar" / "training" / "prompt_meta" / f"{fid}.json"
    try:
        return json.loads(p.read_text()).get("scene", fid)
    except (OSError, ValueError, AttributeError):
        return fid


def read_frames(root, limit=None) -> list:
    """Per prompt-tagged frame: scene, cues, meaning, attributes and reflectance per object."""
    vr = VoDRoot(root, radar=None)
    ids = [(i, s) for s, lst in vr.splits.items() for i in lst]
    seen, frames = set(), []
    for fid, split in ids:
        if fid in seen:
            continue
        seen.add(fid)
        if limit and len(frames) >= limit:
            break
        fr = vr.frame(fid, split)
        if fr.objects is None or fr.all_boxes is None:
            raise DataError(f"{Path(root) / 'lidar' / 'training'}: frame {fid} lacks the "
                            f"synthetic sidecars (objects/, label_all/, prompt_meta/)")
        attrs = object_attributes(fr.all_boxes, fr.objects)
        attrs["hbin"] = heading_bins(fr.all_boxes[:, 6])
        attrs["refl"] = mean_reflectance(fr.lidar, fr.all_boxes)
        frames.append({"id": fid, "cues": tuple(fr.cues or ()), "meaning": fr.meaning,
                       "attrs": attrs, "scene": _scene_of(vr, fid)})
    return frames


def _features(frames, sensor) -> list:
    """Per frame: (N, F) feature tuples for the sensor's rule (coarse to fine)."""
    if sensor == "camera":
        refl = np.concatenate([f["attrs"]["refl"] for f in frames])
        edges = np.zeros(REFL_BINS - 1)
        if np.isfinite(refl).any():
            edges = np.nanquantile(refl, np.linspace(0, 1, REFL_BINS + 1)[1:-1])
    out = []
    for f in frames:
        a = f["attrs"]
        if sensor == "radar":
            cols = [a["class"], a["lane"], a["side"], a["hbin"]]
        elif sensor == "camera":
            r = np.where(np.isfinite(a["refl"]), np.digitize(a["refl"], edges), -1)
            s = np.digitize(a["size"], (0.9, 1.0, 1.1))
            cols = [a["class"], r, s]
        else:
            cols = [a["class"], a["colour"]]
        out.append([tuple(str(c[k]) for c in cols) for k in range(len(a["class"]))])
    return out


class _CellRule:
    """Majority (or mean) value per feature cell, with one scene's own data left out."""

    def __init__(self):
        self.total = defaultdict(Counter)
        self.scene = defaultdict(lambda: defaultdict(Counter))
        self.sums = defaultdict(lambda: np.zeros(2))
        self.scene_sums = defaultdict(lambda: defaultdict(lambda: np.zeros(2)))

    def add(self, scene, feats, value, numeric):
        for depth in range(1, len(feats) + 1):
            key = feats[:depth]
            if numeric:
                self.sums[key] += (value, 1.0)
                self.scene_sums[scene][key] += (value, 1.0)
            else:
                self.total[key][value] += 1
                self.scene[scene][key][value] += 1

    def predict(self, scene, feats, numeric):
        for depth in range(len(feats), 0, -1):
            key = feats[:depth]
            if numeric:
                s, n = self.sums[key] - self.scene_sums[scene][key]
                if n > 0:
                    return s / n
            else:
                c = self.total[key] - self.scene[scene][key]
                if c:
                    return sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))[0][0]
        return None


def shortcut_rates(frames) -> dict:
    """sensor -> {"prompts": tagged prompts, "shortcuts": reproduced by the rule}."""
    out = {}
    for sensor in SENSORS:
        tagged = [k for k, f in enumerate(frames) if sensor in f["cues"] and f["meaning"]]
        if not tagged:
            continue
        feats = _features(frames, sensor)
        rules = {a: _CellRule() for a in READS[sensor]}
        for f, fe in zip(frames, feats):
            for j, key in enumerate(fe):
                for a, rule in rules.items():
                    v = f["attrs"][a][j]
                    rule.add(f["scene"], key, float(v) if a in NUMERIC else str(v), a in NUMERIC)
        hits = 0
        for k in tagged:
            f = frames[k]
            attrs = dict(f["attrs"])
            for a, rule in rules.items():
                pred = [rule.predict(f["scene"], key, a in NUMERIC) for key in feats[k]]
                orig = attrs[a]
                attrs[a] = np.array([orig[j] if p is None else p for j, p in enumerate(pred)],
                                    dtype=np.float64 if a in NUMERIC else object)
            truth = referred_mask(f["attrs"], f["meaning"])
            hits += bool(np.array_equal(referred_mask(attrs, f["meaning"]), truth))
        out[sensor] = {"prompts": len(tagged), "shortcuts": hits}
    return out


def format_rates(rates) -> list:
    lines = []
    for sensor in SENSORS:
        if sensor not in rates:
            lines.append(f"{sensor}: no prompt tagged as needing it: shortcut rate: - %")
            continue
        r = rates[sensor]
        lines.append(f"{sensor}: {r['shortcuts']} of {r['prompts']} prompts tagged {sensor} are "
                     f"answered from {FEATURES[sensor]} (fitted on other scenes): "
                     f"shortcut rate: {100.0 * r['shortcuts'] / r['prompts']:.1f} %")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="a synthetic root (python -m t2s synth ...)")
    ap.add_argument("--limit", type=int, default=None, help="first N frames only")
    args = ap.parse_args(argv)
    try:
        frames = read_frames(args.root, args.limit)
    except (DataError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.root}: {len(frames)} frames, {len({f['scene'] for f in frames})} scenes")
    for line in format_rates(shortcut_rates(frames)):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
