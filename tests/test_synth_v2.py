"""Synthetic benchmark, generator version 2: motion that is not a function of position, cue
tags that mean what they say, radar that reads like View-of-Delft's, neutral filler, the
shortcut probe (benchmarks/shortcuts.py) and the refusal of roots of another version."""
from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from benchmark_script import load_benchmark
from t2s.cli import main as cli_main
from t2s.data.calib import format_calib
from t2s.data.kitti import Labels, format_labels
from t2s.data.stats import radar_stats
from t2s.data.synth import rig
from t2s.data.synth.prompts import (_TAILS, LIDAR_VISIBLE, object_attributes, realise,
                                    referred_mask, required, separated_by)
from t2s.data.synth.scene import SIZE_PRIORS, make_scene
from t2s.data.synth.writer import VERSION, SynthSpec, write_root
from t2s.data.vod import VoDRoot
from t2s.errors import DataError
from t2s.geometry import alpha_from_rot, boxes_to_2d, lidar_boxes_to_camera_labels


def _load_probe():
    return load_benchmark("shortcuts")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A fresh root: 24 frames, two a scene (12 scenes), small images."""
    out = tmp_path_factory.mktemp("synth_v2") / "root"
    write_root(out, SynthSpec(frames=24, seed=11, image_scale=0.05, frames_per_scene=2),
               workers=1, progress=False)
    return out


# ----- scenes ------------------------------------------------------------------------------------
def _scene_objects(n=400):
    out = []
    for s in range(n):
        sc = make_scene(np.random.default_rng([21, 1, s]), s)
        out += [o for o in sc.objects if 0.0 < o.box0[0] < 50.0]
    return out


def test_motion_is_not_a_function_of_position():
    objs = _scene_objects()
    lanes = ("ego_lane", "oncoming_lane")

    def share(sel, moving):
        m = [o.moving == moving for o in objs if sel(o)]
        return np.mean(m), len(m)

    stopped_in_lane, n_lane = share(lambda o: o.cls == "Car" and o.lane in lanes, False)
    moving_parked, n_park = share(lambda o: o.cls == "Car" and o.lane.startswith("parking"), True)
    stopped_cyc, _ = share(lambda o: o.cls == "Cyclist" and o.lane.startswith("cycle"), False)
    assert n_lane > 300 and n_park > 300
    assert 0.2 < stopped_in_lane < 0.6, stopped_in_lane       # queues at lights and held up
    assert 0.01 < moving_parked < 0.1, moving_parked           # pulling in and out
    assert 0.03 < stopped_cyc < 0.2, stopped_cyc               # at red lights, waiting
    # the odd cyclist against the flow of its lane
    right = [o for o in objs if o.cls == "Cyclist" and o.lane == "cycle_lane_right" and o.moving]
    against = np.mean([o.velocity[0] < 0 for o in right])
    assert 0.03 < against < 0.12, against
    # the (class, lane) majority no longer reads motion off the position
    cells = Counter((o.cls, o.lane, o.moving) for o in objs if o.cls in ("Car", "Cyclist"))
    for cls in ("Car", "Cyclist"):
        for lane in ("ego_lane", "oncoming_lane"):
            assert cells[(cls, lane, True)] and cells[(cls, lane, False)], (cls, lane)


def test_walking_and_standing_pedestrians_share_their_headings():
    peds = [o for o in _scene_objects() if o.cls == "Pedestrian"]

    def hist(moving):
        s = np.abs(np.sin([o.box0[6] for o in peds if o.moving == moving]))
        return np.histogram(s, bins=[0, 0.3, 0.8, 1.0001])[0] / len(s)

    walking, standing = hist(True), hist(False)
    assert len(peds) > 2000
    assert np.abs(walking - standing).max() < 0.04, (walking, standing)
    # standing at a crossing, facing the road (heading across the street, on the sidewalk)
    waiting = [o for o in peds if not o.moving and o.lane.startswith("sidewalk")
               and abs(np.sin(o.box0[6])) > 0.9]
    assert len(waiting) > 100


# ----- tags --------------------------------------------------------------------------------------
def _attrs(rows):
    """Attributes of hand-placed objects: (class, colour, x, y, yaw, speed, lane)."""
    boxes, objs = [], []
    for cls, colour, x, y, yaw, speed, lane in rows:
        (l, w, h), _ = SIZE_PRIORS[cls]
        boxes.append([x, y, -1.5 + h / 2, l, w, h, yaw])
        objs.append({"class": cls, "colour": colour, "lane": lane, "visible": True,
                     "velocity": [speed * np.cos(yaw), speed * np.sin(yaw), 0.0]})
    return object_attributes(np.array(boxes), objs)


def test_a_cue_is_tagged_only_when_no_other_sensor_separates():
    moving = {"classes": ["Car"], "filters": [{"cue": "radar", "attr": "motion", "op": "eq",
                                               "value": "moving"}]}
    # moving cars in the lane, parked ones in the bay: the lane separates them
    a = _attrs([("Car", "white", 20, 3.5, np.pi, 8, "oncoming_lane"),
                ("Car", "white", 22, -4.0, 0.0, 0, "parking_right")])
    assert required(a, moving) == [False]
    assert separated_by(a, referred_mask(a, moving), ~referred_mask(a, moving)) == "lane"
    # a queue: a stopped car and a moving one in the same lane, side, heading, size, range
    a = _attrs([("Car", "white", 20, 3.5, np.pi, 8, "oncoming_lane"),
                ("Car", "grey", 24, 3.5, np.pi, 0, "oncoming_lane")])
    assert required(a, moving) == [True]
    # ... but not when one of them is far away: distance separates them
    a = _attrs([("Car", "white", 8, 3.5, np.pi, 8, "oncoming_lane"),
                ("Car", "grey", 40, 3.5, np.pi, 0, "oncoming_lane")])
    assert required(a, moving) == [False]
    # a LiDAR cue whose excluded objects all differ in colour is answered by the camera
    lane = {"classes": ["Car"], "filters": [{"cue": "lidar", "attr": "lane", "op": "eq",
                                             "value": "oncoming_lane"}]}
    a = _attrs([("Car", "white", 20, 3.5, np.pi, 8, "oncoming_lane"),
                ("Car", "red", 22, -4.0, 0.0, 0, "parking_right")])
    assert required(a, lane) == [False]
    a = _attrs([("Car", "white", 20, 3.5, np.pi, 8, "oncoming_lane"),
                ("Car", "white", 22, -4.0, 0.0, 0, "parking_right")])
    assert required(a, lane) == [True]


def test_tagged_cues_of_a_written_root_pass_the_rule(root):
    vr = VoDRoot(root, radar=None)
    checked = Counter()
    for fid in vr.ids:
        fr = vr.frame(fid)
        if not fr.cues:
            continue
        attrs = object_attributes(fr.all_boxes, fr.objects)
        target = referred_mask(attrs, fr.meaning)
        for k, f in enumerate(fr.meaning["filters"]):
            excluded = referred_mask(attrs, fr.meaning, skip=k) & ~target
            assert excluded.any(), (fid, f)
            names = ("colour",) if f["cue"] == "lidar" else LIDAR_VISIBLE
            assert separated_by(attrs, target, excluded, names) is None, (fid, f)
            checked[f["cue"]] += 1
    assert checked["lidar"] >= 5 and checked["radar"] >= 2 and checked["camera"] >= 2, checked


def test_info_reports_the_cue_mix(root, capsys):
    from t2s.data.stats import cue_mix
    vr = VoDRoot(root, radar=None)
    want = Counter("+".join(sorted(vr.frame(i).cues)) or "none" for i in vr.ids)
    got = cue_mix(root)
    assert got["count"] == len(vr.ids) == 24
    assert got["mix"] == {k: v / 24 for k, v in want.items()}
    assert cli_main(["info", str(root)]) == 0
    assert "required cues (prompt_meta, 24 prompts): " in capsys.readouterr().out


# ----- filler ------------------------------------------------------------------------------------
CUE_WORDS = {"left", "right", "ahead", "front", "behind", "near", "nearby", "far", "close",
             "closer", "away", "distance", "metres", "meters", "m", "around", "moving", "move",
             "still", "standing", "stationary", "parked", "approaching", "towards", "toward",
             "across", "crossing", "driving", "walking", "riding", "lane", "side", "next",
             "beside", "here", "there", "us", "our", "ego", "street"}


def test_filler_names_no_side_distance_or_motion():
    for tail in _TAILS:
        words = set(re.findall(r"[a-z]+", tail.lower())) - {"street"}
        assert not words & CUE_WORDS, tail
    # a colour-only meaning: every word outside the colour and the noun is filler
    rng = np.random.default_rng(0)
    colour = {"classes": ["Pedestrian"], "filters": [{"cue": "camera", "attr": "colour",
                                                      "op": "eq", "value": "red"}]}
    allowed = {"there", "here"}          # "There is a ...", "the one here" (no place named)
    for _ in range(300):
        text = realise(rng, colour, int(rng.integers(1, 4)))
        words = set(re.findall(r"[a-z]+", text.lower())) - allowed
        assert not words & (CUE_WORDS - {"street"}), text


# ----- radar -------------------------------------------------------------------------------------
def test_radar_reads_like_view_of_delft(root, vod_example):
    real, ours = radar_stats(vod_example), radar_stats(root)
    pc = ours["classes"]["Pedestrian+Cyclist"]
    assert pc["returns"] > 100
    assert pc["rcs_vs_frame"] <= 3.0, pc          # no brighter than the frame on average
    assert pc["rcs_positive"] <= 0.25, pc
    assert abs(ours["frame_rcs_mean"] - real["frame_rcs_mean"]) < 4.0
    assert 0.5 < ours["returns_per_scan"] / real["returns_per_scan"] < 1.5
    assert abs(ours["outside_rcs_positive"] - real["outside_rcs_positive"]) < 0.1
    assert abs(ours["moving_clutter"] - real["moving_clutter"]) < 0.08
    # the real frames themselves: pedestrians and cyclists at or below the frame's mean
    assert real["classes"]["Pedestrian+Cyclist"]["rcs_vs_frame"] < 0.0


# ----- version -----------------------------------------------------------------------------------
def test_roots_of_another_version_are_refused_with_the_way_out(root, tmp_path, capsys):
    meta = json.loads((root / "synth.json").read_text())
    assert meta["version"] == VERSION == 2 and meta["generator"] == "t2s.data.synth"
    old = tmp_path / "old"
    old.mkdir()
    (old / "lidar").symlink_to(root / "lidar")
    (old / "synth.json").write_text(json.dumps({**meta, "version": 1}))
    with pytest.raises(DataError, match=r"synth\.json: written by synthetic generator version 1, "
                                        r"this t2s reads version 2 .*regenerate it into an empty "
                                        r"folder: python -m t2s synth NEW_ROOT --frames 24 --seed 11 "
                                        r"--image-scale 0.05 --frames-per-scene 2"):
        VoDRoot(old, radar=None)
    assert cli_main(["info", str(old)]) == 2
    cap = capsys.readouterr()
    err = (cap.out + cap.err).strip()         # `t2s info` prints its errors on stdout
    assert err.startswith("error: ") and "python -m t2s synth NEW_ROOT" in err and "\n" not in err
    assert cli_main(["synth", str(old), "--frames", "24", "--seed", "11", "--quiet"]) == 2
    assert "written by synthetic generator version 1" in capsys.readouterr().err
    # a hand-made synth.json (not the generator's) is not a version question
    (old / "synth.json").write_text(json.dumps({"image_scale": 0.05}))
    assert VoDRoot(old, radar=None).pixel_scale == 0.05


def test_a_notebook_root_of_an_older_version_is_written_anew(tmp_path):
    from t2s import workbench as wb
    out = tmp_path / "nb"
    write_root(out, SynthSpec(frames=2, seed=0, image_scale=0.05), workers=1, progress=False)
    meta = json.loads((out / "synth.json").read_text())
    (out / "synth.json").write_text(json.dumps({**meta, "version": 1}))
    (out / "lidar" / "training" / "prompt" / "00000.txt").write_text("a version 1 prompt\n")
    logs = []
    assert wb.data_root(out, 2, 0, 0.05, log=logs.append) == out
    assert json.loads((out / "synth.json").read_text())["version"] == VERSION
    assert any("written by synthetic generator version 1" in m and "writing it anew" in m
               for m in logs), logs
    fr = VoDRoot(out, radar=None).frame("00000")
    assert fr.prompt != "a version 1 prompt" and len(VoDRoot(out).ids) == 2


# ----- shortcut probe ----------------------------------------------------------------------------
def _write_hand_root(out: Path, frames: list) -> Path:
    """A VoD-layout root with the synthetic sidecars, one scene a frame.  ``frames``: list of
    (rows, meaning, cues) with rows (class, colour, x, y, yaw, speed, lane, reflectance)."""
    lid, _, size = rig.calibs(1.0)
    T = lid.sensor_to_cam
    lt = out / "lidar" / "training"
    for sub in ("velodyne", "calib", "label_2", "label_all", "objects", "prompt", "prompt_meta"):
        (lt / sub).mkdir(parents=True, exist_ok=True)
    ids = []
    rng = np.random.default_rng(0)
    for k, (rows, meaning, cues) in enumerate(frames):
        fid = f"{k:05d}"
        ids.append(fid)
        attrs = _attrs([r[:7] for r in rows])
        boxes = np.array([[r[2], r[3], -1.5 + SIZE_PRIORS[r[0]][0][2] / 2, *SIZE_PRIORS[r[0]][0],
                           r[4]] for r in rows])
        pts = [np.c_[rng.uniform(-30, 60, (200, 2)), np.full(200, -1.6), np.full(200, 10.0)]]  # ground
        for b, r in zip(boxes, rows):            # LiDAR returns on each object
            u = rng.uniform(-0.4, 0.4, (40, 3)) * b[3:6]
            c, s = np.cos(b[6]), np.sin(b[6])
            pts.append(np.c_[b[0] + c * u[:, 0] - s * u[:, 1], b[1] + s * u[:, 0] + c * u[:, 1],
                             b[2] + u[:, 2], np.full(40, float(r[7]))])
        np.concatenate(pts).astype(np.float32).tofile(lt / "velodyne" / f"{fid}.bin")
        (lt / "calib" / f"{fid}.txt").write_text(format_calib(lid))
        loc, dims, rot = lidar_boxes_to_camera_labels(boxes, T)
        bb, valid = boxes_to_2d(boxes, T, lid.P2, size)
        assert valid.all()
        mask = referred_mask(attrs, meaning)
        labels = Labels(name=np.array([r[0] for r in rows], dtype=object),
                        truncated=np.array([float(r[5] > 0.3) for r in rows]),
                        occluded=np.zeros(len(rows), dtype=np.int64),
                        alpha=alpha_from_rot(rot, loc).reshape(-1), bbox=bb, dims_hwl=dims,
                        loc=loc, rot=np.asarray(rot).reshape(-1), score=np.ones(len(rows)))
        (lt / "label_all" / f"{fid}.txt").write_text(format_labels(labels, with_score=True))
        (lt / "label_2" / f"{fid}.txt").write_text(format_labels(labels.select(mask), with_score=True))
        objs = [{"class": r[0], "colour": r[1], "lane": r[6], "visible": True,
                 "velocity": [r[5] * np.cos(r[4]), r[5] * np.sin(r[4]), 0.0],
                 "moving": bool(r[5] > 0.3), "referred": bool(m)} for r, m in zip(rows, mask)]
        (lt / "objects" / f"{fid}.json").write_text(json.dumps({"objects": objs}))
        (lt / "prompt" / f"{fid}.txt").write_text("Find them.\n")
        (lt / "prompt_meta" / f"{fid}.json").write_text(json.dumps(
            {"cues": cues, "meaning": meaning, "scene": k, "n_referred": int(mask.sum())}))
    (out / "lidar" / "ImageSets").mkdir(parents=True, exist_ok=True)
    (out / "lidar" / "ImageSets" / "train.txt").write_text("".join(i + "\n" for i in ids))
    return out


MOVING = {"classes": ["Car"], "filters": [{"cue": "radar", "attr": "motion", "op": "eq",
                                           "value": "moving"}]}
RED = {"classes": ["Car"], "filters": [{"cue": "camera", "attr": "colour", "op": "eq",
                                        "value": "red"}]}


def _rates(probe, root, capsys) -> dict:
    assert probe.main([str(root)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()[1:]
    assert [ln.split(":")[0] for ln in lines] == ["radar", "camera", "lidar"]
    return {ln.split(":")[0]: float(re.search(r"shortcut rate: ([\d.]+|-) %$", ln).group(1))
            for ln in lines if not ln.endswith("- %")}


def test_shortcut_probe_finds_a_planted_shortcut(tmp_path, capsys):
    probe = _load_probe()
    planted, fair = [], []
    for k in range(6):
        x = 12.0 + k
        # radar: moving cars always in the oncoming lane, parked ones always stationary
        planted.append(([("Car", "white", x, 3.5, np.pi, 8.0, "oncoming_lane", 40),
                         ("Car", "grey", x + 9, 3.5, np.pi, 8.0, "oncoming_lane", 40),
                         ("Car", "white", x + 2, -4.0, 0.0, 0.0, "parking_right", 40),
                         ("Car", "grey", x + 11, -4.0, 0.0, 0.0, "parking_right", 40)],
                        MOVING, ["radar"]))
        # camera: red cars reflect far more than white ones in the LiDAR
        planted.append(([("Car", "red", x, -4.0, 0.0, 0.0, "parking_right", 200),
                         ("Car", "white", x + 6, -4.0, 0.0, 0.0, "parking_right", 30),
                         ("Car", "red", x + 12, -4.0, 0.0, 0.0, "parking_right", 200)],
                        RED, ["camera"]))
        # the same prompts where neither position nor reflectance tells (queues; paint)
        fair.append(([("Car", "white", x, 3.5, np.pi, 8.0, "oncoming_lane", 40),
                      ("Car", "grey", x + 7, 3.5, np.pi, 0.0, "oncoming_lane", 40),
                      ("Car", "white", x + 14, 3.5, np.pi, 0.0, "oncoming_lane", 40),
                      ("Car", "grey", x + 21, 3.5, np.pi, 8.0, "oncoming_lane", 40)],
                     MOVING, ["radar"]))
        fair.append(([("Car", "red", x, -4.0, 0.0, 0.0, "parking_right", 60),
                      ("Car", "white", x + 6, -4.0, 0.0, 0.0, "parking_right", 60),
                      ("Car", "red", x + 12, -4.0, 0.0, 0.0, "parking_right", 60),
                      ("Car", "white", x + 18, -4.0, 0.0, 0.0, "parking_right", 60)],
                     RED, ["camera"]))
    got = _rates(probe, _write_hand_root(tmp_path / "planted", planted), capsys)
    assert got == {"radar": 100.0, "camera": 100.0}
    got = _rates(probe, _write_hand_root(tmp_path / "fair", fair), capsys)
    assert got == {"radar": 0.0, "camera": 0.0}


def test_fresh_root_has_few_shortcuts(root, capsys):
    got = _rates(_load_probe(), root, capsys)
    assert got.get("radar", 0.0) <= 20.0 and got.get("camera", 0.0) <= 20.0, got


# ----- frozen defaults ---------------------------------------------------------------------------
def _defaults() -> dict:
    import dataclasses

    from t2s.data.synth import prompts, radar, scene, writer
    from t2s.data.synth.lidar import LidarConfig
    return {"scene": {k: getattr(scene, k) for k in dir(scene) if k.startswith("P_")}
            | {"PED_HEADING": scene.PED_HEADING, "JAM_GAP": scene.JAM_GAP},
            "radar": dataclasses.asdict(radar.RadarConfig()) | {"RCS_CLASS": radar.RCS_CLASS},
            "lidar": dataclasses.asdict(LidarConfig()),
            "prompts": {"PROPOSAL": {"+".join(k): v for k, v in prompts.PROPOSAL.items()},
                        "CLASS_WEIGHTS": prompts.CLASS_WEIGHTS,
                        "DISTANCE_BANDS": prompts.DISTANCE_BANDS},
            "writer": {"MIN_LIDAR_HITS": writer.MIN_LIDAR_HITS,
                       "SPLIT_FRACTIONS": writer.SPLIT_FRACTIONS}}


FROZEN_V2 = "9f9a09a43f"     # first hex digits of the sha256 of _defaults() for version 2


def test_the_defaults_are_frozen_with_the_version():
    """A default that changes changes the benchmark: it goes with a new writer.VERSION (and
    re-measured README / RESULTS figures), never silently."""
    import hashlib
    text = json.dumps(_defaults(), sort_keys=True, default=list)
    digest = hashlib.sha256(text.encode()).hexdigest()[:10]
    assert (VERSION, digest) == (2, FROZEN_V2), \
        f"generator defaults changed ({digest}): bump writer.VERSION and re-measure; {text}"
