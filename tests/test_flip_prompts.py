"""The training flip keeps prompts true: side words rewritten, or the flip skipped.

Generated frames (a small root written by ``python -m t2s synth``): after the flip the
referred boxes lie on the side the rewritten prompt names; flipping back gives the original
sample; the mirrored meaning sidecar refers to the same objects in the mirrored scene.  The
grammar's side vocabulary (t2s/data/synth/prompts.py) must be known to the mapping.
"""
from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
import torch

from engine_root import synth_root
from t2s.data.dataset import flip_boxes, flip_lidar2img, flip_points_y, make_sample
from t2s.data.vod import VoDRoot

MODS = ("camera", "lidar", "radar")
RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)
SIDE_ATTRS = ("side", "lane")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    root = synth_root(tmp_path_factory.mktemp("flip"), frames=24, seed=0)
    vr = VoDRoot(root, radar="R5")
    return [vr.frame(i, split=s) for s, ids in vr.splits.items() for i in ids]


def _sided(frame):
    """The frame's side filter value ('left' / 'right') from its meaning, or None."""
    for f in (frame.meaning or {}).get("filters", ()):
        if f["attr"] in SIDE_ATTRS and str(f["value"]).split("_")[-1] in ("left", "right"):
            return str(f["value"]).split("_")[-1]
    return None


def _named(prompt):
    hits = set(re.findall(r"\b(left|right)\b", prompt.lower()))
    assert len(hits) == 1, prompt
    return hits.pop()


def _on_side(boxes, side):
    y = np.asarray(boxes)[:, 1]
    return bool(len(y)) and bool(np.all(y > 0) if side == "left" else np.all(y < 0))


# -- the flip keeps side prompts true (fails without the rewrite: 0 of N agree) ----------------
def test_after_the_flip_the_referred_boxes_are_on_the_side_the_prompt_names(frames):
    side = [f for f in frames if _sided(f)]
    assert len(side) >= 5, [f.prompt for f in frames]
    agree_plain = agree_flip = 0
    for f in side:
        plain = make_sample(f, MODS, RANGE, 0.5)
        flip = make_sample(f, MODS, RANGE, 0.5, flip=True)
        agree_plain += _on_side(plain["target"]["boxes"], _named(plain["prompt"]))
        assert flip["flipped"], flip["prompt"]            # every grammar prompt is rewritable
        agree_flip += _on_side(flip["target"]["boxes"], _named(flip["prompt"]))
    assert agree_plain == len(side)
    assert agree_flip == len(side), f"{agree_flip} of {len(side)} side prompts agree after the flip"


def _unflip(s):
    """The mirror applied once more to a flipped sample (the primitives of the dataset)."""
    from t2s.data.flip import mirror_text
    out = dict(s)
    out["prompt"] = mirror_text(s["prompt"])
    out["image"] = torch.flip(s["image"], dims=[-1])
    out["lidar"] = torch.from_numpy(flip_points_y(s["lidar"].numpy()))
    out["radar"] = torch.from_numpy(flip_points_y(s["radar"].numpy()))
    out["lidar2img"] = torch.from_numpy(
        flip_lidar2img(s["lidar2img"].numpy().astype(np.float64), s["image_hw"][1]).astype(np.float32))
    out["target"] = {"boxes": torch.from_numpy(flip_boxes(s["target"]["boxes"].numpy())),
                     "labels": s["target"]["labels"]}
    return out


def test_flipping_twice_gives_back_the_original_prompt_and_sample(frames):
    for f in frames:
        plain = make_sample(f, MODS, RANGE, 0.5)
        flip = make_sample(f, MODS, RANGE, 0.5, flip=True)
        assert flip["flipped"]
        back = _unflip(flip)
        assert back["prompt"] == plain["prompt"] == f.prompt
        for k in ("image", "lidar", "radar"):
            assert torch.equal(back[k], plain[k]), k
        assert torch.allclose(back["lidar2img"], plain["lidar2img"], rtol=1e-6, atol=1e-3)
        b, p = back["target"]["boxes"], plain["target"]["boxes"]
        d = torch.remainder(b[:, 6] - p[:, 6] + np.pi, 2 * np.pi) - np.pi
        assert torch.allclose(b[:, :6], p[:, :6]) and torch.allclose(d, torch.zeros_like(d), atol=1e-5)
        assert torch.equal(back["target"]["labels"], plain["target"]["labels"])
        # radar: only y changes (v_r, v_r_compensated are range rates, kept by a mirror)
        keep = [c for c in range(plain["radar"].shape[1]) if c != 1]
        assert torch.equal(flip["radar"][:, keep], plain["radar"][:, keep])


def test_a_prompt_without_side_words_is_unchanged(frames):
    plain = [f for f in frames if not _sided(f)]
    assert plain
    for f in plain:
        s = make_sample(f, MODS, RANGE, 0.5, flip=True)
        assert s["flipped"] and s["prompt"] == f.prompt
        assert make_sample(f, MODS, RANGE, 0.5, flip=True, side_prompts="skip")["flipped"]


def test_skip_mode_does_not_flip_side_prompts(frames):
    for f in [f for f in frames if _sided(f)]:
        s = make_sample(f, MODS, RANGE, 0.5, flip=True, side_prompts="skip")
        plain = make_sample(f, MODS, RANGE, 0.5)
        assert not s["flipped"] and s["prompt"] == f.prompt
        assert torch.equal(s["target"]["boxes"], plain["target"]["boxes"])
        assert torch.equal(s["image"], plain["image"])
    with pytest.raises(ValueError, match="data.flip_side_prompts must be one of rewrite, skip"):
        make_sample(frames[0], MODS, RANGE, 0.5, flip=True, side_prompts="mirror")


def test_mirrored_sidecars_refer_to_the_same_objects_in_the_mirrored_scene(frames):
    from t2s.data.flip import flip_meaning, flip_objects, meaning_names_side
    from t2s.data.synth.prompts import object_attributes, referred_mask
    for f in frames:
        if f.meaning is None:
            continue
        attrs = object_attributes(f.all_boxes, f.objects)
        mirrored = np.array(f.all_boxes, dtype=np.float64)
        mirrored[:, 1], mirrored[:, 6] = -mirrored[:, 1], -mirrored[:, 6]
        fattrs = object_attributes(mirrored, flip_objects(f.objects))
        mm = flip_meaning(f.meaning)
        np.testing.assert_array_equal(referred_mask(fattrs, mm), referred_mask(attrs, f.meaning))
        assert meaning_names_side(f.meaning) == bool(_sided(f))
        assert flip_meaning(mm) == f.meaning and flip_objects(flip_objects(f.objects)) == f.objects
        # what a mirror keeps: speed, distance, motion, direction (from the radial velocity)
        for k in ("speed", "distance"):
            np.testing.assert_allclose(fattrs[k], attrs[k], atol=1e-9)
        for k in ("motion", "direction", "colour", "class", "candidate"):
            np.testing.assert_array_equal(fattrs[k], attrs[k])


# -- the mapping ---------------------------------------------------------------------------------
@pytest.mark.parametrize("text, mirrored", [
    ("Find the car on the left.", "Find the car on the right."),
    ("Cyclists in the left cycle lane", "Cyclists in the right cycle lane"),
    ("the red car parked under the tree on the left", "the red car parked under the tree on the right"),
    ("a cyclist turning left for going forward", "a cyclist turning right for going forward"),
    ("LEFT-HAND side, Left of the truck", "RIGHT-HAND side, Right of the truck"),
    ("the leftmost pedestrian moving rightwards", "the rightmost pedestrian moving leftwards"),
    ("the car front-left of us and the van to our right", "the car front-right of us and the van to our left"),
    ("pedestrians on the left and right sidewalks", "pedestrians on the right and left sidewalks"),
    ("the truck right behind the car on the right", "the truck right behind the car on the left"),
    ("a car on the right turning left at the junction", "a car on the left turning right at the junction"),
    ("cars parked on both left and right sides", "cars parked on both right and left sides"),
    ("the car right ahead on our path, right now", "the car right ahead on our path, right now"),
    ("the cyclist who has the right of way", "the cyclist who has the right of way"),
    ("the bright car, the cleft, leftover cones", "the bright car, the cleft, leftover cones"),
    ("a pedestrian about 20 m away", "a pedestrian about 20 m away"),
])
def test_side_words_are_swapped_whole_word_and_case_preserving(text, mirrored):
    from t2s.data.flip import flip_prompt, mirror_text
    assert mirror_text(text) == mirrored
    assert mirror_text(mirrored) == text
    assert flip_prompt(text) == mirrored


@pytest.mark.parametrize("text", [
    "the car that left the parking bay",        # the verb
    "the only pedestrian left",                 # "remaining"
    "Right, find the bus",                      # an interjection
    "the car heading west",                     # a fixed frame the mirror changes
    "the wheel turning clockwise",
    "the car turning left now",                 # "turning right now": "immediately"?
    "the pedestrian coming right at us",        # "directly at us"
    "a cyclist crossing right in front of us",
])
def test_ambiguous_side_words_are_not_rewritten_and_the_sample_is_not_flipped(text, frames):
    from t2s.data.flip import flip_prompt, mirror_text
    assert mirror_text(text) is None and flip_prompt(text) is None
    f2 = dataclasses.replace(frames[0], prompt=text, meaning=None)
    s = make_sample(f2, MODS, RANGE, 0.5, flip=True)
    assert not s["flipped"] and s["prompt"] == text
    assert torch.equal(s["target"]["boxes"], make_sample(f2, MODS, RANGE, 0.5)["target"]["boxes"])


def test_a_meaning_that_names_a_side_the_text_does_not_say_is_not_flipped():
    from t2s.data.flip import flip_prompt
    meaning = {"classes": ["Car"], "filters": [{"cue": "lidar", "attr": "lane", "op": "eq",
                                                 "value": "sidewalk_left"}]}
    assert flip_prompt("the car on the kerb", meaning) is None
    assert flip_prompt("the car on the left sidewalk", meaning) == "the car on the right sidewalk"
    assert flip_prompt("the car on the left sidewalk", meaning, "skip") is None


# -- the synthetic grammar's side vocabulary is known to the mapping ---------------------------
def _grammar_phrases():
    """(filter, phrase) for every filter kind the grammar writes, over many draws."""
    from t2s.data.synth import prompts as P
    filters = [{"cue": "lidar", "attr": "side", "op": "eq", "value": v} for v in ("left", "right", "ahead")]
    filters += [{"cue": "lidar", "attr": "lane", "op": "eq", "value": v} for v in P._LANE_TEXT]
    filters += [{"cue": "camera", "attr": "colour", "op": "eq", "value": "red"},
                {"cue": "lidar", "attr": "distance", "op": "about", "value": 20.0},
                {"cue": "lidar", "attr": "distance", "op": "between", "value": [10.0, 20.0]},
                {"cue": "lidar", "attr": "distance", "op": "lt", "value": 15.0},
                {"cue": "lidar", "attr": "distance", "op": "gt", "value": 15.0},
                {"cue": "lidar", "attr": "size", "op": "eq", "value": "large"},
                {"cue": "lidar", "attr": "size", "op": "eq", "value": "small"},
                {"cue": "lidar", "attr": "height", "op": "gt", "value": 1.75},
                {"cue": "lidar", "attr": "height", "op": "lt", "value": 1.7}]
    filters += [{"cue": "radar", "attr": "motion", "op": "eq", "value": v} for v in ("moving", "stationary")]
    filters += [{"cue": "radar", "attr": "speed", "op": op, "value": 3.0} for op in ("gt", "lt", "about")]
    filters += [{"cue": "radar", "attr": "direction", "op": "eq", "value": v}
                for v in ("approaching", "receding", "crossing")]
    out = []
    for f in filters:
        seen = set()
        for seed in range(60):
            for plural in (False, True):
                for cls in ("Car", "Pedestrian"):
                    a, b = P._phrase(np.random.default_rng(seed), f, plural, cls)
                    seen |= {x for x in (a, b) if x}
        out += [(f, t) for t in sorted(seen)]
    return out


def test_every_side_word_of_the_grammar_is_known_to_the_mapping():
    from t2s.data import flip as F
    from t2s.data.synth import prompts as P
    phrases = _grammar_phrases()
    by_value = {}
    for f, t in phrases:
        by_value.setdefault((f["attr"], str(f["value"])), set()).add(t)
    texts = [t for _, t in phrases] + list(P._TAILS) + list(P._LEADS) + \
        [n for pair in P._NOUNS.values() for group in pair for n in group]
    # every word that spells a side is one the mapping knows, and reads as a side or an adverb
    for t in texts:
        for w in re.findall(r"[A-Za-z]+", t):
            if re.search("left|right", w, re.I) and w.lower() not in ("bright",):
                assert w.lower() in F.SWAP, f"grammar word {w!r} (in {t!r}) unknown to the flip"
        assert all(s.kind != "ambiguous" for s in F.scan(t)), (t, F.scan(t))
    for f, t in phrases:
        mf = F.flip_meaning({"filters": [f]})["filters"][0]
        m = F.mirror_text(t)
        assert m in by_value[(mf["attr"], str(mf["value"]))], (t, m, mf["value"])
        assert F.names_side(t) == (mf != f), t
    for t in list(P._TAILS) + list(P._LEADS):
        assert F.mirror_text(t) == t


def test_every_prompt_of_the_generated_frames_flips_and_says_its_side(frames):
    from t2s.data.flip import flip_prompt, names_side
    for f in frames:
        assert flip_prompt(f.prompt, f.meaning) is not None, f.prompt
        assert names_side(f.prompt) == bool(_sided(f)), f.prompt
        assert flip_prompt(flip_prompt(f.prompt, f.meaning)) == f.prompt


def test_the_config_option_reaches_the_training_dataset(frames):
    from t2s.config import ConfigError, load_config
    from t2s.data.dataset import GroundingDataset, build_dataset
    root = frames[0].image_path.parents[3]
    with pytest.raises(ConfigError, match="data.flip_side_prompts must be rewrite or skip, got 'mirror'"):
        load_config("tiny", ["data.flip_side_prompts=mirror"])
    cfg = load_config("tiny", [f"data.root={root}", "data.flip_prob=1", "data.repeat=1",
                               "data.flip_side_prompts=skip"])
    ds = build_dataset(cfg, "train", train=True)
    assert ds.side_prompts == "skip"
    side = {f.frame_id for f in frames if _sided(f)}
    for i, fid in enumerate(ds.ids):
        assert ds[i]["flipped"] == (fid not in side)
    with pytest.raises(ValueError, match="data.flip_side_prompts must be one of rewrite, skip"):
        GroundingDataset(root, "train", side_prompts="never")
