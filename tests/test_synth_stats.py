"""Statistics of a small generated set against the paper (Table 2 factor, prompts)."""
from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from t2s.data.stats import PAPER_TABLE2, table2
from t2s.data.synth import rig
from t2s.data.synth.writer import SynthSpec, generate_frame, write_root
from t2s.geometry import count_points_in_boxes, transform_points
from t2s.data.vod import VoDRoot

FACTOR = 1.5


@pytest.fixture(scope="module")
def small_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth40") / "root"
    write_root(out, SynthSpec(frames=40, seed=0, image_scale=0.05, frames_per_scene=4),
               workers=1, progress=False)
    return out


def _counts_in_memory(spec, indices=None):
    """Point counts per referred object, straight from the generator (no files)."""
    T = rig.radar_to_lidar()
    out = {"class": [], "LiDAR": [], "R1": [], "R3": [], "R5": []}
    for i in (range(spec.frames) if indices is None else indices):
        d = generate_frame(spec, i, render_image=False)
        boxes = d["boxes_all"][d["referred"]]
        out["class"] += list(d["labels_all"].name[d["referred"]])
        out["LiDAR"] += list(count_points_in_boxes(d["lidar"], boxes))
        for k, pts in zip(("R1", "R3", "R5"), d["radar"]):
            out[k] += list(count_points_in_boxes(transform_points(pts[:, :3], T), boxes))
    return {k: np.asarray(v) for k, v in out.items()}


def _check_factor(table, min_objects):
    for row in ("Car", "Pedestrian", "Cyclist"):
        assert table[row]["n"] >= min_objects, f"too few referred {row} objects to compare"
        for col in ("R1", "R3", "R5", "LiDAR"):
            ours, paper = table[row][col], PAPER_TABLE2[row][col]
            assert paper / FACTOR <= ours <= paper * FACTOR, \
                f"{row} {col}: {ours:.1f} points per object vs the paper's {paper}"


@pytest.mark.slow
def test_table2_within_factor_of_the_paper():
    """200 frames spread over 100 scenes (frames 2 and 7 of each): a per-object mean over a
    few hundred objects.  (The count per object spans three orders of magnitude with range and
    occlusion, and objects of one scene are alike, so means over the 4 scenes of 40
    consecutive frames scatter by up to ~1.7x between seeds.)"""
    spec = SynthSpec(frames=1000, seed=0)
    counts = _counts_in_memory(spec, [s * 10 + k for s in range(100) for k in (2, 7)])
    _check_factor(table2(None, counts=counts), min_objects=50)


def test_table2_of_a_written_root_matches_the_generator(small_root):
    """``t2s.data.stats.table2`` on the written files equals the generator's own counts."""
    spec = SynthSpec(frames=40, seed=0, image_scale=0.05, frames_per_scene=4)
    ref = table2(None, counts=_counts_in_memory(spec))
    got = table2(small_root)
    for row in ("Car", "Pedestrian", "Cyclist"):
        assert got[row]["n"] == ref[row]["n"] > 0
        for col in ("R1", "R3", "R5", "LiDAR"):
            assert got[row][col] == pytest.approx(ref[row][col], rel=0.02, abs=0.05), (row, col)


def test_per_frame_point_counts_are_of_the_real_order(small_root, vod_example):
    vr, real = VoDRoot(small_root, radar="R1"), VoDRoot(vod_example, radar="R1")
    ours = [vr.frame(i) for i in vr.ids[:4]]
    theirs = [real.frame(i) for i in real.ids]
    n_l, r_l = np.mean([len(f.lidar) for f in ours]), np.mean([len(f.lidar) for f in theirs])
    n_r, r_r = np.mean([len(f.radar) for f in ours]), np.mean([len(f.radar) for f in theirs])
    assert r_l / 2 < n_l < r_l * 2, (n_l, r_l)
    assert r_r / 3 < n_r < r_r * 3, (n_r, r_r)
    refl = np.concatenate([f.lidar[:, 3] for f in ours])
    assert refl.min() >= 1 and refl.max() <= 255


def test_prompts_length_cues_and_referred_counts(small_root):
    vr = VoDRoot(small_root, radar=None)
    frames = [vr.frame(i) for i in vr.ids]
    words = [len(f.prompt.split()) for f in frames]
    assert 15 <= np.mean(words) <= 25
    assert 1.6 <= np.mean([len(f.labels) for f in frames]) <= 3.2
    mix = Counter(tuple(f.cues) for f in frames)
    assert mix[("lidar",)] >= 4 and sum(v for k, v in mix.items() if "radar" in k) >= 4
    assert sum(v for k, v in mix.items() if "camera" in k) >= 4
    # many paraphrases: prompts of the same cue set are not one template
    openings = Counter(" ".join(f.prompt.split()[:2]) for f in frames)
    assert len(openings) >= 10
