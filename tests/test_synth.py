"""The synthetic benchmark: determinism, splits, round trip through the reader, prompt semantics,
radar physics, sensor honesty, image scaling and resumable writing."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t2s.cli import main as cli_main
from t2s.data.synth import rig
from t2s.data.synth.lidar import simulate_lidar
from t2s.data.synth.prompts import (filter_mask, necessary, object_attributes, referred_mask,
                                    required_cues)
from t2s.data.synth.radar import simulate_radar
from t2s.data.synth.scene import make_scene, snapshot
from t2s.data.synth.writer import (SynthSpec, frame_split_lists, generate_frame, scene_splits,
                                   write_root)
from t2s.data.vod import VoDRoot
from t2s.geometry import points_in_boxes, transform_points

SPEC = SynthSpec(frames=12, seed=3, image_scale=0.1, frames_per_scene=3)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "root"
    rc = cli_main(["synth", str(out), "--frames", "12", "--seed", "3", "--image-scale", "0.1",
                   "--workers", "1", "--frames-per-scene", "3", "--quiet"])
    assert rc == 0
    return out


def test_deterministic_for_a_seed():
    a = generate_frame(SPEC, 4)
    b = generate_frame(SPEC, 4)
    assert np.array_equal(a["lidar"], b["lidar"])
    for ra, rb in zip(a["radar"], b["radar"]):
        assert np.array_equal(ra, rb)
    assert np.array_equal(a["image"], b["image"])
    assert a["prompt"] == b["prompt"] and a["meta"] == b["meta"] and a["objects"] == b["objects"]
    c = generate_frame(SynthSpec(frames=12, seed=4, image_scale=0.1, frames_per_scene=3), 4)
    assert len(c["lidar"]) != len(a["lidar"]) or not np.array_equal(c["lidar"], a["lidar"])


def test_splits_by_scene(root):
    spec = SynthSpec(frames=205, seed=1)
    lists = frame_split_lists(spec)
    scenes = {name: {int(i) // spec.frames_per_scene for i in ids} for name, ids in lists.items()}
    assert all(scenes.values()), "every split holds at least one scene"
    names = list(scenes)
    for i in range(3):
        for j in range(i + 1, 3):
            assert not (scenes[names[i]] & scenes[names[j]]), "a scene lies in two splits"
    assert sorted(sum(lists.values(), [])) == [f"{i:05d}" for i in range(205)]
    assert len(scene_splits(spec)) == spec.scenes == 21
    # the written ImageSets hold the same lists in every sensor folder
    written = {p.stem: p.read_text().split() for p in (root / "lidar" / "ImageSets").glob("*.txt")}
    assert written == frame_split_lists(SPEC)
    for sub in ("radar", "radar_3frames", "radar_5frames"):
        assert (root / sub / "ImageSets" / "val.txt").read_text() == \
            (root / "lidar" / "ImageSets" / "val.txt").read_text()


def test_round_trip_through_the_reader(root):
    for radar, k in (("R1", 0), ("R3", 1), ("R5", 2)):
        vr = VoDRoot(root, radar=radar)
        for fid in ("00000", "00007"):
            data = generate_frame(SPEC, int(fid))
            fr = vr.frame(fid)
            assert np.array_equal(fr.lidar, data["lidar"])
            assert np.array_equal(fr.radar, data["radar"][k])
            if k == 2:
                assert set(np.unique(fr.radar[:, 6])) <= {0.0, -1.0, -2.0, -3.0, -4.0}
            assert fr.prompt == data["prompt"]
            assert np.allclose(fr.calib_lidar.P2, data["calib_lidar"].P2)
            assert np.allclose(fr.calib_radar.Tr_velo_to_cam, data["calib_radar"].Tr_velo_to_cam)
            la = data["labels_all"]
            assert list(fr.all_labels.name) == list(la.name)
            assert np.allclose(fr.all_labels.loc, la.loc, atol=1e-5)
            assert np.allclose(fr.all_labels.dims_hwl, la.dims_hwl, atol=1e-5)
            assert np.allclose(fr.all_labels.rot, la.rot, atol=1e-5)
            assert np.allclose(fr.all_labels.bbox, la.bbox, atol=1e-3)
            assert np.allclose(fr.all_boxes, data["boxes_all"], atol=1e-4)
            ref = data["referred"]
            assert np.allclose(fr.boxes, data["boxes_all"][ref], atol=1e-4)
            assert list(fr.moving) == [o["moving"] for o, r in zip(data["objects"], ref) if r]
            assert fr.objects == data["objects"]
            assert list(fr.cues) == data["meta"]["cues"] and fr.meaning == data["meta"]["meaning"]
            assert fr.image.shape == (rig.image_size(0.1)[1], rig.image_size(0.1)[0], 3)
            assert set(fr.pose) == {"odomToCamera", "mapToCamera", "UTMToCamera"}
    # VoD conventions in the label file: yaw_lidar = -(rot + pi/2), moving flag in field 2
    fr = VoDRoot(root, radar=None).frame("00000")
    yaw = -(fr.all_labels.rot + np.pi / 2)
    assert np.allclose(np.cos(yaw), np.cos(fr.all_boxes[:, 6]), atol=1e-5)
    assert set(fr.all_labels.truncated) <= {0.0, 1.0}


def test_referred_set_is_recomputed_from_sidecars(root):
    vr = VoDRoot(root, radar=None)
    for fid in vr.ids:
        fr = vr.frame(fid)
        attrs = object_attributes(fr.all_boxes, fr.objects)
        mask = referred_mask(attrs, fr.meaning)
        assert list(mask) == [o["referred"] for o in fr.objects], fid
        assert mask.sum() == len(fr.labels) >= 1
        assert sorted(fr.classes) == sorted(np.asarray(fr.all_labels.name)[mask])


def test_a_tagged_cue_is_really_needed(root):
    """For each filter a distractor of the class passes all other filters but not this one;
    camera distractors differ in colour, LiDAR ones in geometry, radar ones in motion."""
    vr = VoDRoot(root, radar=None)
    checked = 0
    for fid in vr.ids:
        fr = vr.frame(fid)
        if not fr.cues:
            continue
        assert list(fr.cues) == required_cues(fr.meaning)
        attrs = object_attributes(fr.all_boxes, fr.objects)
        assert all(necessary(attrs, fr.meaning))
        target = referred_mask(attrs, fr.meaning)
        for k, f in enumerate(fr.meaning["filters"]):
            distractors = referred_mask(attrs, fr.meaning, skip=k) & ~target
            assert distractors.any()
            assert not filter_mask(attrs, f)[distractors].any()
            d = np.nonzero(distractors)[0][0]
            assert fr.objects[d]["class"] in fr.meaning["classes"]
            if f["cue"] == "camera":
                assert fr.objects[d]["colour"] != f["value"]
            checked += 1
    assert checked >= 10


def test_radar_velocity_is_the_radial_component():
    scene = make_scene(np.random.default_rng(11), 0)
    T_r2l = rig.radar_to_lidar()
    scans, owners = simulate_radar(scene, 0.8, T_r2l, np.random.default_rng(5), n_scans=1)
    pts, own = scans[0], owners[0]
    snap = snapshot(scene, 0.8)
    xyz = transform_points(pts[:, :3].astype(np.float64), T_r2l)
    u = xyz - T_r2l[:3, 3]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    obj = own >= 0
    assert obj.sum() > 20 and (~obj).sum() > 50
    v_abs = np.where(obj[:, None], snap.velocities[np.maximum(own, 0)], 0.0)
    ego = np.array([scene.ego_speed, 0.0, 0.0])
    # (noise: 0.08 m/s on the velocity, and the direction error of the position noise)
    assert np.abs(pts[obj, 5] - np.sum(v_abs[obj] * u[obj], 1)).max() < 0.6
    assert np.median(np.abs(pts[obj, 5] - np.sum(v_abs[obj] * u[obj], 1))) < 0.15
    assert np.median(np.abs(pts[:, 4] - np.sum((v_abs - ego) * u, 1))) < 0.15
    moving = np.array([scene.objects[o].moving for o in np.maximum(own, 0)]) & obj
    assert moving.any() and np.abs(pts[moving, 5]).max() > 1.0
    # the relative velocity differs from the absolute one by the ego motion
    if scene.ego_speed > 0:
        assert np.allclose(pts[:, 4] - pts[:, 5], -np.sum(ego * u, 1), atol=0.5)


def test_colour_never_reaches_lidar_or_radar():
    scene = make_scene(np.random.default_rng(2), 0)
    T = rig.radar_to_lidar()
    snap = snapshot(scene, 0.0)
    p1, _, _ = simulate_lidar(snap, scene.layout, np.random.default_rng(9))
    r1, _ = simulate_radar(scene, 0.0, T, np.random.default_rng(9), n_scans=2)
    for o in scene.objects:
        o.colour = "pink" if o.colour != "pink" else "green"
    snap2 = snapshot(scene, 0.0)
    p2, _, _ = simulate_lidar(snap2, scene.layout, np.random.default_rng(9))
    r2, _ = simulate_radar(scene, 0.0, T, np.random.default_rng(9), n_scans=2)
    assert np.array_equal(p1, p2) and all(np.array_equal(a, b) for a, b in zip(r1, r2))
    assert not np.array_equal(snap.part_rgb, snap2.part_rgb)


def test_motion_never_reaches_lidar_or_image():
    scene = make_scene(np.random.default_rng(4), 0)
    snap = snapshot(scene, 0.0)
    p1, _, _ = simulate_lidar(snap, scene.layout, np.random.default_rng(1))
    for o in scene.objects:
        o.velocity = o.velocity * 0.0 + np.array([3.0, -1.0, 0.0])
    snap2 = snapshot(scene, 0.0)     # same positions at t = 0, other velocities
    p2, _, _ = simulate_lidar(snap2, scene.layout, np.random.default_rng(1))
    assert np.array_equal(p1, p2)


def test_image_scale_changes_image_and_intrinsics_together():
    a = generate_frame(SynthSpec(frames=2, seed=0, image_scale=0.5), 1)
    b = generate_frame(SynthSpec(frames=2, seed=0, image_scale=0.25), 1)
    wa, ha = rig.image_size(0.5)
    wb, hb = rig.image_size(0.25)
    assert a["image"].shape == (ha, wa, 3) and b["image"].shape == (hb, wb, 3)
    assert np.isclose(a["calib_lidar"].P2[0, 0] / b["calib_lidar"].P2[0, 0], wa / wb)
    assert np.isclose(a["calib_lidar"].P2[1, 2] / b["calib_lidar"].P2[1, 2], ha / hb)
    # the same objects, 2D boxes in the pixels of each image
    assert np.allclose(a["labels_all"].loc, b["labels_all"].loc)
    assert np.allclose(a["labels_all"].bbox / 2.0, b["labels_all"].bbox, atol=1.5)
    with pytest.raises(ValueError, match="image scale"):
        rig.image_size(1.5)


def test_rerun_resumes_and_refuses_other_parameters(tmp_path):
    spec = SynthSpec(frames=4, seed=5, image_scale=0.1, frames_per_scene=2)
    out = tmp_path / "r"
    st = write_root(out, spec, workers=1, progress=False)
    assert st["written"] == 4
    lid = out / "lidar" / "training" / "velodyne" / "00002.bin"
    before = lid.read_bytes()
    lid.unlink()
    (out / "lidar" / "training" / "prompt_meta" / "00002.json").unlink()   # an unfinished frame
    st = write_root(out, spec, workers=1, progress=False)
    assert st == {**st, "written": 1, "skipped": 3}
    assert lid.read_bytes() == before
    assert not list(out.rglob("*.tmp"))
    with pytest.raises(ValueError, match="other parameters"):
        write_root(out, SynthSpec(frames=4, seed=6, image_scale=0.1, frames_per_scene=2),
                   workers=1, progress=False)
    meta = json.loads((out / "synth.json").read_text())
    assert meta["seed"] == 5 and meta["frames"] == 4


def test_radar_folders_link_into_lidar(root):
    for sub in ("radar", "radar_3frames", "radar_5frames"):
        for kind in ("image_2", "label_2", "pose"):
            p = root / sub / "training" / kind
            assert p.is_symlink() and (p / "00000.json").exists() == (kind == "pose")
            assert p.resolve() == (root / "lidar" / "training" / kind).resolve()


def test_cli_rejects_bad_scale(tmp_path, capsys):
    assert cli_main(["synth", str(tmp_path / "x"), "--frames", "2", "--image-scale", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: --image-scale")
    assert not (tmp_path / "x").exists()
