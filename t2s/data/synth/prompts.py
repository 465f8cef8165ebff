"""Grounding prompts: the cue taxonomy, a structured meaning, its referred set and a grammar.

Cue taxonomy (which sensor can observe an attribute):

* camera: ``colour`` (paint or clothing colour; never reaches LiDAR or radar);
* lidar:  ``distance`` (about / between / closer / farther), ``side`` (left / ahead / right),
  ``lane`` (ego lane, oncoming lane, cycle lane, sidewalk, parking bay, side street),
  ``size`` (large / small against the class prior), ``height`` (taller / shorter than);
* radar:  ``motion`` (moving / stationary), ``speed`` (faster / slower than, about),
  ``direction`` (approaching / receding / crossing, from the absolute radial velocity).

A *meaning* is ``{"classes": [cls], "filters": [{"cue", "attr", "op", "value"}, ...]}``; its
referred set is **every** candidate object of the class that passes all filters
(:func:`referred_mask`).  Candidates are the annotated objects that are visible (``visible``
in the objects sidecar: enough LiDAR returns to be seen at all).  A prompt's required cues
are the cues of its filters, and every filter is *required* (:func:`required`):

* it is necessary: the scene holds a same-class candidate that passes all the *other*
  filters but not this one (a distractor that only this filter excludes);
* no other sensor already tells the referred objects from the distractors it excludes
  (:func:`separated_by`).  A radar or camera filter counts only when no LiDAR-visible
  attribute separates them: for each of lane or band, side, heading sector, size class,
  distance band and height class (:func:`visible_classes`) some referred object and some
  excluded distractor share a class.  A LiDAR filter counts only when colour (what the
  camera alone shows) does not separate them in the same way.

A filter that fails this would be a cue the prompt does not need (moving cars in the lane
against parked ones in the bay: the lane answers it), so the sampler drops that meaning and
draws another; it starts from an anchor object that has a same-class twin (same lane, side,
heading, size and height class) differing in what the radar or camera cue reads.

The text is written from a small grammar (lead-ins, determiners, class synonyms, several
paraphrases per filter, clause orders, question and statement forms, neutral tails) so that
no cue has a single fixed template.
"""
from __future__ import annotations

import numpy as np

from .scene import MOVING_SPEED, SIZE_PRIORS

CUES = ("camera", "lidar", "radar")
ATTRS = {"camera": ("colour",), "lidar": ("distance", "side", "lane", "size", "height"),
         "radar": ("motion", "speed", "direction")}

# required-cue mix of the paper (REFERENCE.md §1); the rest split over C, R, C+R
PAPER_CUE_MIX = {("lidar",): 0.317, ("lidar", "radar"): 0.207, ("camera", "lidar"): 0.184,
                 ("camera", "lidar", "radar"): 0.029}
# proposal weights used by the generator (tuned once, for generator version 2, so that the
# realised mix lands as near the paper's as the tag rule allows: it passes fewer radar prompts
# than the paper's mix holds; combinations that fail in a scene fall through to the next draw)
PROPOSAL = {("lidar",): 0.12, ("lidar", "radar"): 0.4, ("camera", "lidar"): 0.12,
            ("camera", "lidar", "radar"): 0.1, ("camera",): 0.03, ("radar",): 0.15,
            ("camera", "radar"): 0.05}
CLASS_WEIGHTS = {"Car": 0.38, "Pedestrian": 0.25, "Cyclist": 0.29, "truck": 0.02,
                 "bicycle": 0.03, "rider": 0.03}
APPROACH = 0.5      # m/s of absolute radial speed for approaching / receding
SIDE_Y = 1.75       # m: |y| above this is left / right, else ahead
# what the tag rule compares (module docstring): LiDAR-visible attributes, as classes
LIDAR_VISIBLE = ("lane", "side", "heading", "size", "distance", "height")
DISTANCE_BANDS = (15.0, 30.0)      # m: near / mid / far
PERSON_CLASSES = ("Pedestrian", "Cyclist", "rider")


# ----- attributes -----------------------------------------------------------------------------
def object_attributes(boxes, objects) -> dict:
    """Attributes of every object (N) from LiDAR boxes (N, 7) and the objects sidecar list."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    vel = np.array([o["velocity"] for o in objects], dtype=np.float64).reshape(n, 3)
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    u = boxes[:, :2] / np.maximum(dist, 1e-6)[:, None]
    radial = np.sum(vel[:, :2] * u, axis=1)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    cls = np.array([o["class"] for o in objects], dtype=object)
    prior = np.array([np.prod(SIZE_PRIORS.get(c, ((1, 1, 1), None))[0]) for c in cls])
    side = np.where(boxes[:, 1] > SIDE_Y, "left", np.where(boxes[:, 1] < -SIDE_Y, "right", "ahead"))
    moving = speed > MOVING_SPEED
    direction = np.full(n, "none", dtype=object)
    direction[moving & (radial < -APPROACH)] = "approaching"
    direction[moving & (radial > APPROACH)] = "receding"
    crossing = moving & (np.abs(radial) < 0.5 * speed)
    direction[crossing & (direction == "none")] = "crossing"
    return {
        "class": cls,
        "colour": np.array([o["colour"] for o in objects], dtype=object),
        "distance": dist,
        "side": side.astype(object),
        "lane": np.array([o.get("lane", "") for o in objects], dtype=object),
        "size": boxes[:, 3] * boxes[:, 4] * boxes[:, 5] / prior,
        "height": boxes[:, 5],
        "motion": np.where(moving, "moving", "stationary").astype(object),
        "speed": speed,
        "direction": direction,
        "candidate": np.array([bool(o.get("visible", True)) for o in objects], dtype=bool),
        "heading": heading_sector(boxes[:, 6]),
    }


def heading_sector(yaw) -> np.ndarray:
    """Heading of a LiDAR box in four sectors: along (+x), against (-x), leftward, rightward."""
    yaw = (np.asarray(yaw, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi
    a = np.abs(yaw)
    out = np.where(a <= np.pi / 4, "along", np.where(a >= 3 * np.pi / 4, "against",
                   np.where(yaw > 0, "leftward", "rightward")))
    return out.astype(object)


def size_class(size) -> np.ndarray:
    s = np.asarray(size, dtype=np.float64)
    return np.where(s > 1.1, "large", np.where(s < 0.9, "small", "medium")).astype(object)


def visible_classes(attrs: dict) -> dict:
    """Each object's attributes as classes, as the tag rule compares them -> {name: (N,) str}.

    LiDAR-visible: lane or band, side, heading sector, size class, distance band (near /
    mid / far, :data:`DISTANCE_BANDS`), height class (people: short / mid / tall as the height
    filters draw them); camera alone: colour.
    """
    if "_classes" in attrs:
        return attrs["_classes"]
    h = attrs["height"]
    person = np.isin(attrs["class"].astype(str), PERSON_CLASSES)
    height = np.where(~person, "-", np.where(h > 1.78, "tall", np.where(h < 1.66, "short", "mid")))
    return {"lane": attrs["lane"].astype(str), "side": attrs["side"].astype(str),
            "heading": attrs["heading"].astype(str), "size": size_class(attrs["size"]).astype(str),
            "distance": np.digitize(attrs["distance"], DISTANCE_BANDS).astype(str),
            "height": height.astype(str), "colour": attrs["colour"].astype(str)}


def separated_by(attrs: dict, target, excluded, names=LIDAR_VISIBLE):
    """The first attribute of ``names`` whose classes over the ``target`` objects and over the
    ``excluded`` ones do not overlap (it alone tells them apart), or None."""
    cl = visible_classes(attrs)
    for name in names:
        if not set(cl[name][target].tolist()) & set(cl[name][excluded].tolist()):
            return name
    return None


def filter_mask(attrs: dict, f: dict) -> np.ndarray:
    """Objects passing one filter ``{"attr", "op", "value"}`` -> (N,) bool."""
    a = attrs[f["attr"]]
    op, v = f["op"], f["value"]
    if f["attr"] == "size":
        a = size_class(a)
    if op == "eq":
        return a == v
    if op == "in":
        return np.isin(a.astype(str), list(v))
    if op == "between":
        return (a >= v[0]) & (a <= v[1])
    if op == "about":
        return np.abs(a - v) <= max(2.0, 0.15 * v) if f["attr"] == "distance" else np.abs(a - v) <= max(1.0, 0.2 * v)
    if op == "lt":
        return a < v
    if op == "gt":
        return a > v
    raise ValueError(f"unknown filter op {op!r} in {f}")


def referred_mask(attrs: dict, meaning: dict, skip: int | None = None) -> np.ndarray:
    """Every candidate of the meaning's classes passing all filters (but ``skip``) -> (N,) bool."""
    m = attrs["candidate"] & np.isin(attrs["class"].astype(str), list(meaning["classes"]))
    for k, f in enumerate(meaning["filters"]):
        if k != skip:
            m &= filter_mask(attrs, f)
    return m


def necessary(attrs: dict, meaning: dict) -> list:
    """For each filter: does a candidate pass all other filters but fail this one? -> [bool]"""
    full = referred_mask(attrs, meaning)
    return [bool((referred_mask(attrs, meaning, skip=k) & ~full).any())
            for k in range(len(meaning["filters"]))]


def required(attrs: dict, meaning: dict) -> list:
    """For each filter: is it needed, by a sensor that no other one stands in for? -> [bool]

    Needed: it excludes a distractor.  Not stood in for: no LiDAR-visible attribute
    (:data:`LIDAR_VISIBLE`) separates the referred objects from the distractors a radar or
    camera filter excludes, and colour (what the camera alone shows) does not separate them
    from those a LiDAR filter excludes.
    """
    target = referred_mask(attrs, meaning)
    out = []
    for k, f in enumerate(meaning["filters"]):
        excluded = referred_mask(attrs, meaning, skip=k) & ~target
        if not excluded.any() or not target.any():
            out.append(False)
            continue
        names = ("colour",) if f["cue"] == "lidar" else LIDAR_VISIBLE
        out.append(separated_by(attrs, target, excluded, names) is None)
    return out


def required_cues(meaning: dict) -> list:
    return [c for c in CUES if any(f["cue"] == c for f in meaning["filters"])]


# ----- sampling a meaning ---------------------------------------------------------------------
def _filter_from_anchor(rng, attrs, i, cue):
    """A random filter of ``cue`` that the anchor object i passes (or None)."""
    choices = list(ATTRS[cue])
    rng.shuffle(choices)
    for attr in choices:
        a = attrs[attr][i]
        if attr == "colour":
            return {"cue": cue, "attr": attr, "op": "eq", "value": str(a)}
        if attr == "distance":
            d = float(a)
            kind = rng.choice(["about", "between", "lt", "gt"], p=[0.3, 0.4, 0.15, 0.15])
            if kind == "about":
                return {"cue": cue, "attr": attr, "op": "about", "value": float(round(d))}
            if kind == "between":
                w = float(rng.choice([5.0, 10.0, 15.0]))
                lo = max(0.0, 5.0 * np.floor((d - rng.uniform(0, w)) / 5.0))
                return {"cue": cue, "attr": attr, "op": "between", "value": [lo, lo + w if lo + w > d else lo + w + 5.0]}
            if kind == "lt":
                return {"cue": cue, "attr": attr, "op": "lt", "value": float(5.0 * np.ceil((d + 0.5) / 5.0))}
            if d > 7.0:
                return {"cue": cue, "attr": attr, "op": "gt", "value": float(5.0 * np.floor((d - 0.5) / 5.0))}
            continue
        if attr in ("side", "lane"):
            if a:
                return {"cue": cue, "attr": attr, "op": "eq", "value": str(a)}
            continue
        if attr == "size":
            s = "large" if a > 1.1 else ("small" if a < 0.9 else None)
            if s:
                return {"cue": cue, "attr": attr, "op": "eq", "value": s}
            continue
        if attr == "height":
            if attrs["class"][i] not in ("Pedestrian", "Cyclist", "rider"):
                continue
            h = float(a)
            if h > 1.78:
                return {"cue": cue, "attr": attr, "op": "gt", "value": 1.75}
            if h < 1.66:
                return {"cue": cue, "attr": attr, "op": "lt", "value": 1.7}
            continue
        if attr == "motion":
            return {"cue": cue, "attr": attr, "op": "eq", "value": str(a)}
        if attr == "speed":
            v = float(a)
            if v < 1.0:
                continue
            kind = rng.choice(["gt", "lt", "about"])
            if kind == "gt":
                return {"cue": cue, "attr": attr, "op": "gt", "value": float(max(0.5, np.floor(v * 0.8)))}
            if kind == "lt":
                return {"cue": cue, "attr": attr, "op": "lt", "value": float(np.ceil(v * 1.2 + 0.5))}
            return {"cue": cue, "attr": attr, "op": "about", "value": float(round(v))}
        if attr == "direction":
            if a != "none":
                return {"cue": cue, "attr": attr, "op": "eq", "value": str(a)}
            continue
    return None


_TWIN_KEYS = ("lane", "side", "heading", "size", "height")   # distance: the filters pick it


def _twin_partners(attrs, members, combo):
    """(anchor, partner) pairs of same-class members with the same lane, side, heading, size
    and height class that differ in what the combination's radar or camera cue reads: the
    anchors whose filters can pass the tag rule.  None for LiDAR-only combinations."""
    reads = [a for cue in combo if cue != "lidar" for a in ATTRS[cue]]
    if not reads or len(members) < 2:
        return None
    cl = visible_classes(attrs)
    key = np.array(["|".join(t) for t in zip(*[cl[k][members] for k in _TWIN_KEYS])])
    diff = np.zeros((len(members), len(members)), dtype=bool)
    for a in reads:
        v = np.asarray(attrs[a][members]).astype(str) if a != "speed" else \
            np.round(np.asarray(attrs[a][members], dtype=np.float64)).astype(str)
        diff |= v[:, None] != v[None, :]
    i, j = np.nonzero((key[:, None] == key[None, :]) & diff)
    return np.stack([members[i], members[j]], axis=1)


def _meaning_from_anchor(rng, attrs, cls, i, partner, combo, redraws: int = 6):
    """A meaning of the combination's cues whose filters the anchor i passes and which are
    all required, or None.  Radar and camera filters come first; a LiDAR filter is redrawn
    (up to ``redraws`` times) until the whole meaning passes the tag rule, which keeps the
    twin ``partner`` (if any) among the distractors of the radar / camera filter."""
    filters = []
    for cue in [c for c in combo if c != "lidar"]:
        f = _filter_from_anchor(rng, attrs, i, cue)
        if f is None:
            return None
        filters.append(f)
    if "lidar" not in combo:
        meaning = {"classes": [cls], "filters": filters}
        return meaning if all(required(attrs, meaning)) else None
    for _ in range(redraws):
        f = _filter_from_anchor(rng, attrs, i, "lidar")
        if f is None:
            return None
        extra = []
        if len(combo) == 1 and rng.random() < 0.25:
            g = _filter_from_anchor(rng, attrs, i, "lidar")
            if g is not None and g["attr"] != f["attr"]:
                extra = [g]
        if partner is not None and not filter_mask(attrs, f)[partner]:
            continue
        meaning = {"classes": [cls], "filters": [f] + extra + filters}
        if all(required(attrs, meaning)):
            return meaning
    return None


def sample_meaning(rng, attrs: dict, desired: int, tries: int = 40):
    """A meaning with required filters whose referred set size is near ``desired``.

    Cue combinations are drawn from :data:`PROPOSAL`; a combination that no anchor object
    supports in this scene is dropped and the next is drawn.  Returns (meaning, mask) or
    (None, None) when the scene allows no valid prompt.
    """
    cand = attrs["candidate"]
    if "_classes" not in attrs:
        attrs = dict(attrs, _classes=visible_classes(attrs))
    classes = [c for c in CLASS_WEIGHTS if (cand & (attrs["class"] == c)).sum() >= 2]
    if not classes:
        return None, None
    combos = list(PROPOSAL)
    weights = np.array([PROPOSAL[c] for c in combos])
    while len(combos):
        k = rng.choice(len(combos), p=weights / weights.sum())
        combo = combos.pop(k)
        weights = np.delete(weights, k)
        best = None
        for _ in range(tries):
            cw = np.array([CLASS_WEIGHTS[c] for c in classes])
            cls = classes[rng.choice(len(classes), p=cw / cw.sum())]
            members = np.nonzero(cand & (attrs["class"] == cls))[0]
            pairs = _twin_partners(attrs, members, combo)
            if pairs is not None:
                if not len(pairs):
                    continue        # no twin in this class: the tag rule cannot pass
                i, partner = (int(v) for v in pairs[rng.integers(len(pairs))])
            else:
                i, partner = int(rng.choice(members)), None
            meaning = _meaning_from_anchor(rng, attrs, cls, i, partner, combo)
            if meaning is None:
                continue
            mask = referred_mask(attrs, meaning)
            score = abs(int(mask.sum()) - desired)
            if best is None or score < best[0]:
                best = (score, meaning, mask)
            if score == 0:
                break
        if best is not None:
            return best[1], best[2]
    return None, None


def desired_count(rng) -> int:
    """Target size of the referred set (mean about 2.4, like the real prompts)."""
    return int(rng.choice([1, 2, 3, 4, 5, 6, 7], p=[0.15, 0.2, 0.19, 0.16, 0.13, 0.09, 0.08]))


# ----- text -----------------------------------------------------------------------------------
_NOUNS = {
    "Car": (["car", "vehicle", "passenger car", "automobile"], ["cars", "vehicles", "passenger cars", "automobiles"]),
    "Pedestrian": (["pedestrian", "person on foot", "pedestrian", "pedestrian"],
                   ["pedestrians", "people on foot", "pedestrians", "persons on foot"]),
    "Cyclist": (["cyclist", "bike rider", "person on a bicycle", "cyclist"],
                ["cyclists", "bike riders", "people on bicycles", "cyclists"]),
    "truck": (["truck", "lorry"], ["trucks", "lorries"]),
    "bicycle": (["bicycle", "bike"], ["bicycles", "bikes"]),
    "rider": (["rider", "person on a bike"], ["riders", "people on bikes"]),
}
_LANE_TEXT = {
    "ego_lane": ["in our lane", "in the same lane as us", "in the lane we are driving in"],
    "oncoming_lane": ["in the oncoming lane", "in the opposite lane", "in the lane for oncoming traffic"],
    "cycle_lane_left": ["in the bike lane on the left", "in the left cycle lane"],
    "cycle_lane_right": ["in the bike lane on the right", "in the right cycle lane"],
    "sidewalk_left": ["on the left sidewalk", "on the pavement to the left"],
    "sidewalk_right": ["on the right sidewalk", "on the pavement to the right"],
    "parking_left": ["in the parking bay on the left", "in the left parking lane"],
    "parking_right": ["in the parking bay on the right", "in the right parking lane"],
    "crossing": ["on the pedestrian crossing", "at the pedestrian crossing"],
    "cross_street": ["on the side street", "in the cross street"],
}
_LEADS = ["Find", "Locate", "Please find", "Point out", "Show me", "Detect", "Can you find",
          "I am looking for", "Identify", "Please locate", "Mark", "Help me find", "Search for"]
# neutral tails: they name no side, distance, direction or motion (a cue word in filler would
# read as a cue that the meaning does not hold; tests/test_synth_v2.py checks the words)
_TAILS = ["in this scene", "in the current frame", "in this picture", "on this street",
          "at this moment", "in the sensor data", "in this snapshot", "in the data of this frame",
          "in these readings", "for me", "if you can", "in this recording"]


def _num(v):
    return f"{v:g}"


def _metres(rng):
    return str(rng.choice(["metres", "meters", "m"]))


def _phrase(rng, f, plural, cls):
    """(pre-noun adjective or None, post-noun phrase or None) for one filter."""
    attr, op, v = f["attr"], f["op"], f["value"]
    be = "are" if plural else "is"
    person = cls in ("Pedestrian", "Cyclist", "rider")
    if attr == "colour":
        if person:
            return None, str(rng.choice([f"wearing {v}", f"dressed in {v}", f"in {v} clothes",
                                         f"wearing {v} clothing"]))
        if rng.random() < 0.6:
            return v, None
        return None, str(rng.choice([f"painted {v}", f"that {be} {v}", f"with a {v} colour"]))
    if attr == "distance":
        m = _metres(rng)
        if op == "about":
            return None, str(rng.choice([f"about {_num(v)} {m} away", f"roughly {_num(v)} {m} from us",
                                         f"at a distance of around {_num(v)} {m}",
                                         f"approximately {_num(v)} {m} from us"]))
        if op == "between":
            return None, str(rng.choice([f"between {_num(v[0])} and {_num(v[1])} {m} away",
                                         f"somewhere {_num(v[0])} to {_num(v[1])} {m} from us",
                                         f"at a range of {_num(v[0])}-{_num(v[1])} {m}"]))
        if op == "lt":
            return None, str(rng.choice([f"within {_num(v)} {m}", f"closer than {_num(v)} {m}",
                                         f"less than {_num(v)} {m} away"]))
        return None, str(rng.choice([f"more than {_num(v)} {m} away", f"farther than {_num(v)} {m}",
                                     f"beyond {_num(v)} {m}"]))
    if attr == "side":
        if v == "ahead":
            return None, str(rng.choice(["straight ahead of us", "directly in front of us",
                                         "straight ahead on our path"]))
        return None, str(rng.choice([f"on the {v}", f"on our {v} side", f"to the {v}",
                                     f"on the {v}-hand side"]))
    if attr == "lane":
        return None, str(rng.choice(_LANE_TEXT.get(v, [f"in the {v}"])))
    if attr == "size":
        return str(rng.choice(["large", "big"] if v == "large" else ["small", "compact"])), None
    if attr == "height":
        m = _metres(rng)
        if op == "gt":
            return None, str(rng.choice([f"taller than {_num(v)} {m}", f"over {_num(v)} {m} tall"]))
        return None, str(rng.choice([f"shorter than {_num(v)} {m}", f"under {_num(v)} {m} tall"]))
    if attr == "motion":
        if v == "moving":
            return None, str(rng.choice([f"that {be} moving", "in motion", f"that {be} on the move"]))
        return None, str(rng.choice([f"that {be} standing still", f"that {be} not moving",
                                     "that stay stationary" if plural else "that stays stationary",
                                     "at a standstill"]))
    if attr == "speed":
        if rng.random() < 0.3:
            kmh = v * 3.6
            vv = f"{kmh:.0f} km/h"
        else:
            vv = f"{_num(v)} {rng.choice(['m/s', 'metres per second', 'meters per second'])}"
        if op == "gt":
            return None, str(rng.choice([f"moving faster than {vv}", f"going quicker than {vv}"]))
        if op == "lt":
            return None, str(rng.choice([f"moving slower than {vv}", f"going at less than {vv}"]))
        return None, str(rng.choice([f"travelling at about {vv}", f"moving at roughly {vv}"]))
    if attr == "direction":
        if v == "approaching":
            return None, str(rng.choice(["coming towards us", "approaching the ego vehicle",
                                         "heading our way"]))
        if v == "receding":
            return None, str(rng.choice(["moving away from us", "heading away from the ego car",
                                         "driving off away from us" if cls in ("Car", "truck") else "going away from us"]))
        return None, str(rng.choice(["crossing our path", "moving across the road",
                                     "passing across the street"]))
    raise ValueError(f"no phrase for filter {f}")


def realise(rng, meaning: dict, count: int) -> str:
    """Text of a meaning for a referred set of ``count`` objects (grammatical number)."""
    cls = meaning["classes"][0]
    plural = count != 1
    nouns = _NOUNS.get(cls, ([cls], [cls + "s"]))
    noun = str(rng.choice(nouns[1] if plural else nouns[0]))
    pre, post = [], []
    for f in meaning["filters"]:
        a, b = _phrase(rng, f, plural, cls)
        if a:
            pre.append(a)
        if b:
            post.append(b)
    rng.shuffle(post)
    np_ = " ".join(pre + [noun])
    if len(post) == 0:
        tail_np = np_
    elif len(post) == 1:
        tail_np = f"{np_} {post[0]}"
    else:
        tail_np = f"{np_} {', '.join(post[:-1])} and {post[-1]}"
    form = rng.random()
    if plural:
        det = str(rng.choice(["all the", "the", "every one of the", "all of the", "any"]))
    else:
        det = str(rng.choice(["the", "the one", "that"])) if rng.random() < 0.8 else "the only"
    if det == "the one":
        det, tail_np = "the", tail_np
    target = int(np.clip(round(rng.gamma(6.0, 2.9)), 10, 40))
    words = len(tail_np.split()) + 3
    tails = []
    pool = list(_TAILS)
    rng.shuffle(pool)
    while words < target - 2 and pool:
        t = pool.pop()
        tails.append(t)
        words += len(t.split())
    tail = (" " + " ".join(tails[:1])) if tails else ""
    extra = (" " + ", ".join(tails[1:])) if len(tails) > 1 else ""
    if form < 0.55:
        lead = str(rng.choice(_LEADS))
        s = f"{lead} {det} {tail_np}{tail}{extra}"
        return s[0].upper() + s[1:] + ("?" if lead in ("Can you find",) else ".")
    if form < 0.75:
        q = "Which" if plural else "Which"
        verb = "are" if plural else "is"
        return f"{q} {noun if not pre else np_} {verb} the {'ones' if plural else 'one'} " \
               f"{', '.join(post) if post else 'here'}{tail}{extra}?".replace("  ", " ")
    if form < 0.9:
        there = "There are some" if plural else ("There is an" if tail_np[0] in "aeiou" else "There is a")
        ask = str(rng.choice(["can you locate", "please mark", "find", "show me where"]))
        if ask == "show me where":
            pron = "they are" if plural else "it is"
        else:
            pron = "them" if plural else "it"
        s = f"{there} {tail_np}{tail}{extra}; {ask} {pron}"
        return s + ("?" if ask == "can you locate" else ".")
    what = "objects" if plural else "object"
    s = f"Look for {det} {tail_np}{tail}{extra} and return the {what} you find"
    return s + "."
