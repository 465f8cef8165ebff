"""What the training flip does to the words and sidecars of a frame.

The random flip of :mod:`t2s.data.dataset` mirrors the scene about the LiDAR x axis
(``y -> -y``): what was on the left is on the right.  Boxes, points, image and calibration
are mirrored there; this module mirrors what the frame *says*:

* the prompt: side words are swapped (``left <-> right``, ``leftmost <-> rightmost``,
  ``leftward(s) <-> rightward(s)``, ``lefthand <-> righthand``), whole words only (``left``
  in ``left-hand`` or ``front-left`` is a word, ``cleft`` is not), the case kept (``Left``
  -> ``Right``, ``LEFT`` -> ``RIGHT``).  Lane and band names are covered by their side word
  ("the left cycle lane", "the parking bay on the right"); names without one ("our lane",
  "the oncoming lane", "the side street") name the same lane in the mirrored scene;
* the meaning sidecar (``prompt_meta``): filter values ``left`` / ``right`` and lane names
  such as ``cycle_lane_left`` are swapped (:func:`flip_meaning`); the required cues do not
  change (a mirror moves no attribute from one sensor to another);
* the objects sidecar: lane names swapped and the velocity's y component negated
  (:func:`flip_objects`).

Which occurrences of ``left`` / ``right`` name a side (a documented rule, :func:`scan`):
``right`` is an adverb in "right now", "right away", "all right", "right of way" and before
a place word ("right behind the bus", "right in front of us"): kept as it is.  A word names
a side when the next word makes it one ("left side", "right-hand", "left of", "left turn",
"right lane"), when a turning verb precedes it ("turning left at the junction"), another
motion verb not followed by a place word ("walking left"; "coming right at us" is
ambiguous), a determiner, possessive or preposition ("the left", "our right", "to the
left", "front-left", "the ego's left", "both left"), or it follows "and" / "or" after
another side word ("left and right").
Any other occurrence is *ambiguous* ("the car that left", "the only one left", "Right,
...") and so are words tied to a fixed frame that a mirror changes in a way the text cannot
say (compass directions, clockwise): the prompt of such a frame is not rewritten and the
sample is not flipped.  Each occurrence is rewritten only when both ``left`` and ``right``
read as a side in its place ("turn left now" is not rewritten: "turn right now" could mean
"immediately"), so a rewritten prompt rewrites back to the original (flipping twice is the
identity).

``data.flip_side_prompts`` (:data:`SIDE_PROMPT_MODES`) chooses what a flip does with a
side-dependent prompt: ``rewrite`` (default) swaps the side words and skips the flip of an
ambiguous prompt; ``skip`` never flips a sample whose prompt (or meaning) names a side.  A
prompt without side words is never changed.  When the frame carries a meaning sidecar that
names a side but its text holds no side word the mapping knows, the flip is skipped too.

Other things a mirror changes, and where they are handled: box yaw ``-> -yaw`` and
points ``y -> -y`` (:func:`t2s.data.dataset.flip_boxes`, ``flip_points_y``); the radar
record ``[x y z RCS v_r v_r_compensated time]`` has no lateral velocity component, and
``v_r`` / ``v_r_compensated`` are range rates, which a mirror keeps (range and its rate are
the same for the mirrored point and the mirrored sensor), so only ``y`` changes; a camera
label's ``alpha`` and ``rot_y`` become ``pi - alpha`` and ``pi - rot_y`` (no sample carries
them: the sample holds LiDAR boxes).
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass

SIDE_PROMPT_MODES = ("rewrite", "skip")

# every side word the mapping rewrites -> its mirror (a bijection)
SWAP = {"left": "right", "right": "left", "leftmost": "rightmost", "rightmost": "leftmost",
        "leftward": "rightward", "rightward": "leftward", "leftwards": "rightwards",
        "rightwards": "leftwards", "lefthand": "righthand", "righthand": "lefthand"}
# words tied to a frame that the mirror changes in a way the text cannot say
FIXED_FRAME = frozenset(
    "north south east west northern southern eastern western northbound southbound "
    "eastbound westbound northward northwards southward southwards eastward eastwards "
    "westward westwards northeast northwest southeast southwest clockwise counterclockwise "
    "anticlockwise starboard lhs rhs".split())
# the next word makes "left" / "right" a side
_SIDE_NEXT = frozenset(
    "side sides hand handed lane lanes turn turns turning turned of most sidewalk sidewalks "
    "pavement pavements footpath cycle bike bicycle parking shoulder edge curb kerb corner "
    "half part portion flank wing indicator indicators blinker blinkers signal door doors "
    "mirror bay bays".split())
# a turning verb before it: "turning left", "veers right" (a side even before a place word:
# "turning right at the junction")
_TURN = frozenset(
    "turn turns turning turned veer veers veering veered swerve swerves swerving swerved "
    "steer steers steering steered".split())
# another motion verb: "walking left"; "coming right at us" is "directly at us"
_MOTION = _TURN | frozenset(
    "bear bears bearing go goes going went keep keeps keeping "
    "kept stay stays staying move moves moving moved head heads heading headed merge merges "
    "merging merged pull pulls pulling pulled cut cuts cutting drift drifts drifting drifted "
    "look looks looking looked face faces facing faced point points pointing pointed lean "
    "leans leaning angled drive drives driving ride rides riding walk walks walking cross "
    "crosses crossing come comes coming".split())
# a determiner, possessive or preposition before it: "the left", "to the right", "front-left"
_BEFORE = frozenset(
    "the our your their its his her my a to on from at toward towards far front rear back "
    "both either upper lower top bottom hard sharp slight slightly extreme very".split())
# "right" as an adverb before a place word: "right behind the bus", "right in front of us"
_PLACE_NEXT = frozenset(
    "ahead behind in next beside by at after before under over above below into through up "
    "down near outside inside along alongside across opposite around against beneath "
    "between".split())
_IDIOM_NEXT = frozenset(("now", "away"))

_WORD = re.compile(r"[A-Za-z]+(?:'[A-Za-z]+)?")


@dataclass(frozen=True)
class SideWord:
    """One side-related word of a prompt: ``kind`` is ``side`` (rewritten), ``keep`` (not a
    side: "right now") or ``ambiguous`` (the prompt cannot be rewritten safely)."""

    start: int
    end: int
    word: str
    kind: str
    why: str


def _read_as(w: str, prev: str, prev2: str, nxt: str, nxt2: str) -> tuple[str, str]:
    """How ``w`` (``left`` or ``right``) reads between its neighbours -> (kind, why)."""
    if w == "right":
        if nxt == "of" and nxt2 == "way":
            return "keep", "'right of way'"
        if prev == "all" or nxt in _IDIOM_NEXT:
            if prev in _MOTION:
                return "ambiguous", f"'{prev} right {nxt}'"
            return "keep", f"'right {nxt}'" if nxt in _IDIOM_NEXT else "'all right'"
    if nxt in _SIDE_NEXT:
        return "side", f"before '{nxt}'"
    place = w == "right" and nxt in _PLACE_NEXT
    if prev in _TURN:
        return "side", f"after '{prev}'"
    if prev in _MOTION:
        return ("ambiguous", f"'{prev} right {nxt}'") if place else ("side", f"after '{prev}'")
    if prev in _BEFORE or prev.endswith("'s"):
        return "side", f"after '{prev}'"
    if prev in ("and", "or", "nor") and prev2 in SWAP:
        return ("ambiguous", f"'{prev2} {prev} right {nxt}'") if place else \
            ("side", f"after '{prev2} {prev}'")
    if place:
        return "keep", f"'right {nxt}' (directly {nxt})"
    ctx = " ".join(x for x in (prev, w, nxt) if x)
    return "ambiguous", f"'{ctx}' does not say a side"


def scan(text: str) -> list[SideWord]:
    """Every side word, side-like word and fixed-frame word of ``text``, classified."""
    toks = [(m.start(), m.end(), m.group(0)) for m in _WORD.finditer(text or "")]
    low = [t[2].lower() for t in toks]
    at = lambda i: low[i] if 0 <= i < len(low) else ""  # noqa: E731
    out = []
    for i, (s, e, word) in enumerate(toks):
        w = low[i]
        if w in FIXED_FRAME:
            out.append(SideWord(s, e, word, "ambiguous",
                                f"'{word}' is tied to a frame the mirror changes"))
        elif w in ("left", "right"):
            mine = _read_as(w, at(i - 1), at(i - 2), at(i + 1), at(i + 2))
            if mine[0] == "side":
                other = _read_as(SWAP[w], at(i - 1), at(i - 2), at(i + 1), at(i + 2))
                if other[0] != "side":
                    mine = ("ambiguous", f"'{SWAP[w]}' in its place reads {other[1]}")
            out.append(SideWord(s, e, word, *mine))
        elif w in SWAP:
            out.append(SideWord(s, e, word, "side", "a side word"))
    return out


def _same_case(src: str, word: str) -> str:
    if len(src) > 1 and src.isupper():
        return word.upper()
    if src[:1].isupper():
        return word[:1].upper() + word[1:]
    return word


def mirror_text(text: str) -> str | None:
    """``text`` with its side words swapped, or None when an occurrence is ambiguous."""
    words = scan(text)
    if any(w.kind == "ambiguous" for w in words):
        return None
    out, last = [], 0
    for w in words:
        if w.kind == "side":
            out += [text[last:w.start], _same_case(w.word, SWAP[w.word.lower()])]
            last = w.end
    return "".join(out) + text[last:]


def names_side(text: str) -> bool:
    """Does ``text`` hold a word that names a side (or one that cannot be read safely)?"""
    return any(w.kind != "keep" for w in scan(text))


def _flip_value(v):
    if isinstance(v, str):
        if v.lower() in SWAP:
            return _same_case(v, SWAP[v.lower()])
        parts = v.split("_")
        if len(parts) > 1 and any(p.lower() in SWAP for p in parts):
            return "_".join(_same_case(p, SWAP[p.lower()]) if p.lower() in SWAP else p
                            for p in parts)
        return v
    if isinstance(v, (list, tuple)):
        return type(v)(_flip_value(x) for x in v)
    return v


def flip_meaning(meaning: dict | None) -> dict | None:
    """The meaning sidecar of the mirrored scene: side and lane values of its filters
    swapped (``left`` <-> ``right``, ``cycle_lane_left`` <-> ``cycle_lane_right``)."""
    if not isinstance(meaning, dict):
        return meaning
    out = copy.deepcopy(meaning)
    for f in out.get("filters") or ():
        if isinstance(f, dict) and "value" in f:
            f["value"] = _flip_value(f["value"])
    return out


def meaning_names_side(meaning: dict | None) -> bool:
    return isinstance(meaning, dict) and flip_meaning(meaning) != meaning


def flip_objects(objects: list | None) -> list | None:
    """The objects sidecar of the mirrored scene: lane names swapped, velocity y negated."""
    if objects is None:
        return None
    out = copy.deepcopy(objects)
    for o in out:
        if "lane" in o:
            o["lane"] = _flip_value(o["lane"])
        v = o.get("velocity")
        if isinstance(v, (list, tuple)) and len(v) >= 2:
            o["velocity"] = [v[0], -v[1], *v[2:]]
    return out


def flip_prompt(prompt: str, meaning: dict | None = None, mode: str = "rewrite") -> str | None:
    """The prompt of the mirrored scene, or None when the sample must not be flipped.

    ``mode`` (``data.flip_side_prompts``): ``rewrite`` swaps the side words (None when one
    is ambiguous, or when ``meaning`` names a side that no word of the text says);
    ``skip``: None for any prompt or meaning that names a side.  A prompt without side
    words comes back unchanged.
    """
    if mode not in SIDE_PROMPT_MODES:
        raise ValueError(f"data.flip_side_prompts must be one of {', '.join(SIDE_PROMPT_MODES)}, "
                         f"got {mode!r}")
    prompt = prompt or ""
    words = scan(prompt)
    sided = any(w.kind == "side" for w in words)
    if mode == "skip":
        if sided or any(w.kind == "ambiguous" for w in words) or meaning_names_side(meaning):
            return None
        return prompt
    if meaning_names_side(meaning) and not sided:
        return None
    return mirror_text(prompt)
