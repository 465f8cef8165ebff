"""Street scenes of the synthetic benchmark: layouts, objects, class size priors, colours, motion.

A *scene* is a short drive (``frames_per_scene`` frames spaced ``frame_dt`` seconds apart)
through one street.  Everything is expressed in the scene's *world* frame, which is the
LiDAR frame of the ego vehicle at time 0 (x forward along the street, y left, z up; the
ground is the plane ``z = -LIDAR_HEIGHT``).  The ego drives along +x at a constant speed
(0 when stopped), so at time t the LiDAR frame is the world frame shifted by
``(ego_speed * t, 0, 0)``: no rotation, which keeps the odometry exact and simple.

Each object has a class, a colour name (seen only by the camera), a box with class size
priors (metric geometry, seen mainly by the LiDAR) and a constant velocity (seen only by the
radar through the radial velocity).  Its shape is a few oriented boxes (*parts*: body and
cabin of a car, legs/torso/head of a pedestrian, frame and rider of a cyclist) inside its
label box.  Background structure (building facades with gaps at side streets, poles and tree
trunks) is shared by all sensors.

Choice (the issue leaves it open): objects outside the camera's annotation region (behind
the ego, outside the field of view, farther than 50 m) are simulated for every sensor but
not labelled, like unannotated objects in View-of-Delft.

Who stands still, and where (generator version 2).  Motion is not a function of position:
cars stand in the lanes and move in the parking bays, cyclists stand at lights and ride
against the flow, pedestrians walk and stand with the same headings.  The frequencies (the
``P_*`` constants below) are rough shares of urban traffic, written down once and frozen;
none was set from a model's results:

* ``P_MAIN_RED = 0.5``: a two-phase signal gives each approach green for about half its
  cycle (the usual split of signal-timing manuals such as the Highway Capacity Manual, less
  the intergreen), so an intersection scene finds the main street on red half the time.  On
  red both main-street lanes queue at their stop lines, a few cars roll up to the tails,
  cyclists within 25 m of the stop line stand, and the side street moves; on green the
  side-street traffic waits.
* ``P_HELD_UP = 0.15``: cars in city traffic stand about a quarter of their driving time
  (idle shares of urban drive cycles, e.g. about 25 % in WLTC's low-speed phase and a little
  more in the Artemis urban cycle); with the junction scenes' red phases
  (0.3 x 0.5) a lane elsewhere is held up in a queue with probability 0.15, so that about a
  quarter of all lanes stand (0.15 + 0.7 x 0.15).
* ``P_PARKING_MANOEUVRE = 0.12``: a row of about ten spaces in view, each turned over every
  hour or two, with 15-30 s per manoeuvre (pulling out or in), holds a moving car a few
  percent of the time; doubled for cars stopping to load or waiting for a space.
* ``P_CYCLIST_WRONG_WAY = 0.07``: observation studies of one-way cycle tracks in the
  Netherlands and Denmark count a few up to about ten percent of cyclists riding against
  the flow; ``P_CYCLIST_STOPPED = 0.04`` away from red lights (waiting, giving way).
* ``P_PED_MOVING = 0.65``: surveys of public-space use (pedestrian counts of the
  public-life studies kind) find roughly a third of the people on a shopping street
  standing or staying; walkers and standers share one heading mixture (``PED_HEADING``:
  60 % along the street, 30 % across it, facing the road or the houses, 10 % any), so a
  heading tells nothing about motion; those across it at a junction wait at the kerb facing
  the road on green or walk over the crossing on red.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LIDAR_HEIGHT = 1.5          # m, LiDAR above the ground (VoD label bottoms sit near z = -1.5)
LANE_WIDTH = 3.5            # m
CYCLE_LANE_WIDTH = 1.6      # m
PARKING_WIDTH = 2.2         # m
SIDEWALK_WIDTH = 3.0        # m
ANNOT_MAX_X = 50.0          # m, objects are annotated up to 50 m ahead (VoD)
MOVING_SPEED = 0.3          # m/s, the moving flag threshold

# class -> (mean l, w, h), (std l, w, h)   [m]; priors in the range of VoD's labels
SIZE_PRIORS = {
    "Car": ((4.35, 1.80, 1.52), (0.35, 0.08, 0.10)),
    "Pedestrian": ((0.70, 0.62, 1.72), (0.08, 0.06, 0.09)),
    "Cyclist": ((1.92, 0.70, 1.72), (0.10, 0.05, 0.08)),
    "rider": ((0.90, 0.70, 1.55), (0.10, 0.05, 0.08)),
    "bicycle": ((1.85, 0.62, 1.15), (0.08, 0.08, 0.08)),
    "bicycle_rack": ((2.60, 1.60, 1.10), (0.40, 0.30, 0.10)),
    "moped_scooter": ((1.80, 0.65, 1.30), (0.12, 0.06, 0.08)),
    "motor": ((2.15, 0.80, 1.40), (0.12, 0.06, 0.08)),
    "truck": ((8.00, 2.50, 3.20), (1.50, 0.10, 0.30)),
    "human_depiction": ((0.60, 0.35, 1.75), (0.10, 0.05, 0.10)),
    "vehicle_other": ((3.20, 1.60, 1.90), (0.50, 0.15, 0.20)),
}

# colour palettes: name -> RGB; class -> (names, weights)
COLOURS = {
    "white": (232, 232, 228), "black": (28, 28, 30), "grey": (120, 122, 125),
    "silver": (185, 188, 192), "red": (190, 30, 35), "blue": (35, 70, 175),
    "green": (40, 130, 60), "yellow": (225, 195, 40), "orange": (230, 120, 30),
    "brown": (110, 70, 40), "purple": (110, 50, 140), "pink": (230, 130, 170),
}
PALETTES = {
    "Car": (("white", "black", "grey", "silver", "red", "blue", "green", "yellow"),
            (0.22, 0.2, 0.17, 0.14, 0.1, 0.1, 0.04, 0.03)),
    "person": (("black", "white", "grey", "red", "blue", "green", "yellow", "orange", "brown",
                "purple", "pink"),
               (0.22, 0.12, 0.12, 0.1, 0.12, 0.07, 0.06, 0.05, 0.06, 0.04, 0.04)),
    "truck": (("white", "red", "blue", "grey", "yellow", "green"), (0.4, 0.15, 0.15, 0.15, 0.1, 0.05)),
    "small": (("black", "grey", "red", "blue", "white", "green", "yellow"),
              (0.3, 0.2, 0.12, 0.12, 0.12, 0.07, 0.07)),
}
PALETTE_OF = {"Car": "Car", "Pedestrian": "person", "Cyclist": "person", "rider": "person",
              "human_depiction": "person", "truck": "truck", "vehicle_other": "truck"}

LAYOUTS = ("straight", "intersection", "cycle_lanes")


@dataclass
class Layout:
    """Cross-section of the street (lateral y bands, left positive) and an optional side street.

    The ego lane is centred on y = 0; the oncoming lane is to its left.  Bands are
    ``(name, y_min, y_max)`` from right to left.
    """

    kind: str
    bands: list
    facade_left: float
    facade_right: float
    building_heights: tuple
    cross_x: float | None = None      # centre of the side street (world x), if any
    cross_width: float = 0.0

    def band_index(self, y):
        """Index into ``bands`` of lateral positions y (N,) -> (N,) int, -1 beyond the facades."""
        y = np.asarray(y, dtype=np.float64)
        edges = np.array([b[1] for b in self.bands] + [self.bands[-1][2]])
        k = np.searchsorted(edges, y, side="right") - 1
        return np.where((k >= 0) & (k < len(self.bands)), k, -1)

    def band(self, name):
        for n, lo, hi in self.bands:
            if n == name:
                return lo, hi
        return None

    def in_cross_street(self, x):
        x = np.asarray(x, dtype=np.float64)
        if self.cross_x is None:
            return np.zeros(x.shape, dtype=bool)
        return np.abs(x - self.cross_x) < self.cross_width / 2.0


def make_layout(rng, kind: str) -> Layout:
    half = LANE_WIDTH / 2.0
    bands = [("ego_lane", -half, half), ("oncoming_lane", half, half + LANE_WIDTH)]
    right, left = -half, half + LANE_WIDTH
    if kind == "cycle_lanes" or rng.random() < 0.6:
        bands.insert(0, ("cycle_lane_right", right - CYCLE_LANE_WIDTH, right))
        bands.append(("cycle_lane_left", left, left + CYCLE_LANE_WIDTH))
        right -= CYCLE_LANE_WIDTH
        left += CYCLE_LANE_WIDTH
    if rng.random() < 0.85:
        bands.insert(0, ("parking_right", right - PARKING_WIDTH, right))
        right -= PARKING_WIDTH
    if rng.random() < 0.7:
        bands.append(("parking_left", left, left + PARKING_WIDTH))
        left += PARKING_WIDTH
    sw_r = SIDEWALK_WIDTH + rng.uniform(-0.8, 1.5)
    sw_l = SIDEWALK_WIDTH + rng.uniform(-0.8, 1.5)
    bands.insert(0, ("sidewalk_right", right - sw_r, right))
    bands.append(("sidewalk_left", left, left + sw_l))
    heights = (rng.uniform(7, 18), rng.uniform(7, 18))
    cross_x = rng.uniform(14, 40) if kind == "intersection" else None
    return Layout(kind=kind, bands=bands, facade_left=left + sw_l, facade_right=right - sw_r,
                  building_heights=heights, cross_x=cross_x, cross_width=rng.uniform(9, 13))


@dataclass
class SceneObject:
    """One object: class, colour, box at time 0 in the world frame, constant velocity."""

    cls: str
    colour: str
    box0: np.ndarray          # (7,) x y z_centre l w h yaw, world frame at t = 0
    velocity: np.ndarray      # (3,) m/s, world frame (absolute)
    lane: str
    parent: int = -1          # a rider points at its Cyclist
    shape: bool = True        # False: label only (rider: its body is part of the Cyclist)

    def box_at(self, t: float) -> np.ndarray:
        b = self.box0.copy()
        b[:3] += self.velocity * t
        return b

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.velocity[:2]))

    @property
    def moving(self) -> bool:
        return self.speed > MOVING_SPEED


@dataclass
class Scene:
    scene_id: int
    layout: Layout
    ego_speed: float
    objects: list
    poles: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # (P, 7) static boxes
    sun: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.2, 0.9]))
    exposure: float = 1.0
    frame_dt: float = 0.4
    frames_per_scene: int = 10

    def ego_position(self, t: float) -> np.ndarray:
        return np.array([self.ego_speed * t, 0.0, 0.0])


def _size(rng, cls):
    mean, std = SIZE_PRIORS[cls]
    lwh = rng.normal(mean, std)
    return np.maximum(lwh, np.asarray(mean) * 0.6)


def _colour(rng, cls):
    names, w = PALETTES[PALETTE_OF.get(cls, "small")]
    w = np.asarray(w) / np.sum(w)
    return str(names[rng.choice(len(names), p=w)])


def _box(x, y, lwh, yaw):
    return np.array([x, y, -LIDAR_HEIGHT + lwh[2] / 2.0, lwh[0], lwh[1], lwh[2], yaw])


def _heading_velocity(yaw, speed):
    return np.array([np.cos(yaw) * speed, np.sin(yaw) * speed, 0.0])


# ----- traffic: who stands still, and where ---------------------------------------------------
# Frequencies of generator version 2 (frozen with it; where each comes from is in the module
# docstring).  None was set from a model's results.
P_MAIN_RED = 0.5            # intersection scenes: the main street's signal shows red
P_HELD_UP = 0.15           # other streets: a lane's traffic stands in a queue
P_EGO_IN_QUEUE = 0.5        # a queue in the ego lane: the ego waits in it (else it rolls up)
P_EGO_STOPPED = 0.25        # free-flowing ego lane: the ego waits anyway (giving way, parking)
P_PARKING_MANOEUVRE = 0.12  # a parking row in view holds a car pulling in or out
P_SLOW_CAR = 0.1            # free-flowing traffic: a car slowing or turning (1-3 m/s)
P_CYCLIST_WRONG_WAY = 0.07  # cyclists riding against the flow of their lane
P_CYCLIST_STOPPED = 0.04    # cyclists standing away from a red light
P_PED_MOVING = 0.65         # pedestrians walking (the rest stand: waiting, talking, looking)
# pedestrian heading classes, the same for walking and standing ones: along the street,
# across it (facing or turning from the road), anything else
PED_HEADING = (("along", 0.6), ("across", 0.3), ("any", 0.1))
JAM_GAP = (1.0, 3.0)        # m between queued cars (bumper to bumper)


def _rider_of(rng, objs, i, lane):
    c = objs[i]
    rb = c.box0.copy()
    rb[3] = min(c.box0[3], _size(rng, "rider")[0])
    rb[5] = c.box0[5] * 0.92
    rb[2] = -LIDAR_HEIGHT + c.box0[5] - rb[5] / 2.0
    objs.append(SceneObject("rider", c.colour, rb, c.velocity.copy(), lane, parent=i, shape=False))


def make_scene(rng, scene_id: int, frames_per_scene: int = 10, frame_dt: float = 0.4) -> Scene:
    """Sample one scene (layout, signal phase, ego motion, objects, poles, lighting) from ``rng``."""
    kind = LAYOUTS[rng.choice(len(LAYOUTS), p=[0.45, 0.3, 0.25])]
    layout = make_layout(rng, kind)
    duration = frames_per_scene * frame_dt
    junction = layout.cross_x is not None
    main_red = junction and rng.random() < P_MAIN_RED
    # stop lines (world x): ours before the junction, the oncoming lane's after it
    stop_ego = layout.cross_x - layout.cross_width / 2 - 2.0 if junction else None
    stop_onc = layout.cross_x + layout.cross_width / 2 + 2.0 if junction else None
    queued = {"ego_lane": main_red or (not junction and rng.random() < P_HELD_UP),
              "oncoming_lane": main_red or (not junction and rng.random() < P_HELD_UP)}
    if queued["ego_lane"]:
        ego_speed = 0.0 if rng.random() < P_EGO_IN_QUEUE else rng.uniform(1.5, 4.0)
    else:
        ego_speed = 0.0 if rng.random() < P_EGO_STOPPED else rng.uniform(3.0, 10.0)
    ego_travel = ego_speed * duration
    x_lo, x_hi = -8.0, ego_travel + ANNOT_MAX_X + 8.0
    objs: list[SceneObject] = []

    def free(box, margin=0.3):
        for o in objs:
            if not o.shape:
                continue
            b = o.box0
            r1 = 0.5 * np.hypot(box[3], box[4]) + margin
            r2 = 0.5 * np.hypot(b[3], b[4])
            if np.hypot(box[0] - b[0], box[1] - b[1]) < r1 + r2 * 0.8:
                return False
        return True

    def add(cls, x, y, yaw, vel, lane, lwh=None):
        lwh = _size(rng, cls) if lwh is None else lwh
        box = _box(x, y, lwh, yaw)
        if not free(box):
            return None
        objs.append(SceneObject(cls, _colour(rng, cls), box, np.asarray(vel, float), lane))
        return len(objs) - 1

    def vehicle_cls():
        return "Car" if rng.random() < 0.85 else ("truck" if rng.random() < 0.5 else "motor")

    # parked rows (cars, a few trucks / vehicle_other), bumper to bumper with gaps; now and
    # then one car pulls out of its space or into one (slowly, turned towards the lane)
    for side in ("parking_right", "parking_left"):
        band = layout.band(side)
        if band is None:
            continue
        yc = 0.5 * (band[0] + band[1])
        forward = 1.0 if side == "parking_right" else -1.0     # parked facing the traffic flow
        to_lane = 1.0 if side == "parking_right" else -1.0     # +y towards the road on the right
        slots = []
        x = x_lo + rng.uniform(0, 4)
        fill = rng.uniform(0.25, 0.75)
        while x < x_hi:
            if rng.random() < fill:
                cls = "Car" if rng.random() < 0.9 else ("truck" if rng.random() < 0.4 else "vehicle_other")
                lwh = _size(rng, cls)
                slots.append((cls, x + lwh[0] / 2, lwh))
                x += lwh[0] + rng.uniform(0.6, 2.0)
            else:
                x += rng.uniform(3.0, 9.0)
        manoeuvre, skip = -1, set()
        cars = [k for k, s in enumerate(slots) if s[0] == "Car" and 2.0 < s[1] < ANNOT_MAX_X]
        if cars and rng.random() < P_PARKING_MANOEUVRE:
            manoeuvre = int(rng.choice(cars))
            # the space ahead of it stays free for the seconds of the scene
            skip = {j for j, s in enumerate(slots)
                    if j != manoeuvre and 0.0 < forward * (s[1] - slots[manoeuvre][1]) < 9.0}
        for k, (cls, xc, lwh) in enumerate(slots):
            if k in skip:
                continue
            yaw = (0.0 if forward > 0 else np.pi) + rng.normal(0, 0.03)
            if k == manoeuvre:
                # out of the space (nose towards the lane) or into it (tail still in the lane)
                out = rng.random() < 0.5
                turn = np.radians(rng.uniform(8.0, 25.0)) * to_lane * forward * (1.0 if out else -1.0)
                yaw = (0.0 if forward > 0 else np.pi) + turn
                y = yc + to_lane * (rng.uniform(0.2, 0.8) if out else rng.uniform(0.8, 1.6))
                add(cls, xc, y, yaw, _heading_velocity(yaw, rng.uniform(0.5, 1.5)), side, lwh)
                continue
            add(cls, xc, yc + rng.normal(0, 0.15), yaw, (0, 0, 0), side, lwh)

    # traffic in the lanes: flowing, or queued (at the junction's red light, else held up
    # further on) with a few cars still rolling up to the tail and a few past the stop line
    for lane, yaw in (("ego_lane", 0.0), ("oncoming_lane", np.pi)):
        lo, hi = layout.band(lane)
        yc = 0.5 * (lo + hi)
        sgn = 1.0 if lane == "ego_lane" else -1.0               # driving direction along x
        x_min = max(8.0, ego_travel + 8.0) if lane == "ego_lane" else 6.0

        def car(x, speed, lane=lane, yaw=yaw, yc=yc):
            return add(vehicle_cls(), x, yc + rng.normal(0, 0.25), yaw + rng.normal(0, 0.02),
                       _heading_velocity(yaw, speed), lane)

        if queued[lane]:
            if junction:
                head = stop_ego if lane == "ego_lane" else stop_onc
            else:
                head = rng.uniform(20.0, 45.0) + (ego_travel if lane == "ego_lane" else 0.0)
            x, tail = head, head
            for _ in range(1 + rng.poisson(2.0)):
                lwh = _size(rng, "Car")
                xc = x - sgn * lwh[0] / 2
                if lane == "ego_lane" and xc < x_min:
                    break
                if add("Car", xc, yc + rng.normal(0, 0.2), yaw + rng.normal(0, 0.02),
                       (0, 0, 0), lane, lwh) is not None:
                    tail = xc - sgn * lwh[0] / 2
                x = xc - sgn * (lwh[0] / 2 + rng.uniform(*JAM_GAP))
            for _ in range(rng.poisson(0.8)):            # rolling up to the tail
                # in the ego lane no slower than the ego behind them
                speed = rng.uniform(max(1.5, ego_speed) if lane == "ego_lane" else 1.5, 6.0)
                x = tail - sgn * (speed * duration + 3.0 + rng.uniform(0.0, 15.0))
                if lane == "ego_lane" and x < x_min:
                    continue
                car(x, speed)
            if junction:                                 # cleared the junction before red
                for _ in range(rng.poisson(0.5)):
                    if lane == "ego_lane":
                        x = stop_ego + layout.cross_width + 4.0 + rng.uniform(0, 20.0)
                    else:
                        x = rng.uniform(6.0, layout.cross_x - layout.cross_width / 2)
                    car(x, rng.uniform(4.0, 11.0))
        else:
            for _ in range(rng.poisson(3.0 if lane == "oncoming_lane" else 2.0)):
                speed = rng.uniform(1.0, 3.0) if rng.random() < P_SLOW_CAR else rng.uniform(4.0, 13.0)
                if lane == "ego_lane" and ego_speed > 0:
                    speed = max(speed, ego_speed * rng.uniform(0.9, 1.3))
                car(rng.uniform(x_min, x_hi), speed)

    # cyclists: cycle lanes when present, else the lane edges; at a red light those near the
    # stop line stand; the odd one rides against the flow
    for side, yaw0 in (("right", 0.0), ("left", np.pi)):
        band = layout.band(f"cycle_lane_{side}")
        if band is None:
            lo, hi = layout.band("ego_lane" if side == "right" else "oncoming_lane")
            band = (lo, lo + 1.0) if side == "right" else (hi - 1.0, hi)
            lane = "ego_lane" if side == "right" else "oncoming_lane"
            n = rng.poisson(2.5)
        else:
            lane = f"cycle_lane_{side}"
            n = rng.poisson(8.0)
        for _ in range(n):
            x = rng.uniform(3.0, x_hi)
            wrong_way = rng.random() < P_CYCLIST_WRONG_WAY
            yaw = yaw0 + (np.pi if wrong_way else 0.0)
            at_red = main_red and not wrong_way and (
                (side == "right" and stop_ego - 25.0 < x < stop_ego)
                or (side == "left" and stop_onc < x < stop_onc + 25.0))
            stopped = at_red or rng.random() < P_CYCLIST_STOPPED
            speed = 0.0 if stopped else rng.uniform(3.5, 7.5)
            y = 0.5 * (band[0] + band[1]) + rng.normal(0, 0.2)
            i = add("Cyclist", x, y, yaw + rng.normal(0, 0.05), _heading_velocity(yaw, speed), lane)
            if i is not None:
                _rider_of(rng, objs, i, lane)

    # pedestrians: walking or standing independently of their heading class, so a heading
    # tells nothing about motion; at a junction some are at the crossing, walking over it on
    # red for the main street and waiting at the kerb, facing the road, on green
    names = [h for h, _ in PED_HEADING]
    pw = np.array([w for _, w in PED_HEADING])

    def pedestrian_pose(side, moving, heading):
        """(x, y, yaw, speed, lane) of a pedestrian of the given motion and heading class."""
        lo, hi = layout.band(side)
        kerb, wall = (hi, lo) if side == "sidewalk_right" else (lo, hi)
        facing_road = np.pi / 2 if side == "sidewalk_right" else -np.pi / 2
        x = rng.uniform(2.0, x_hi)
        inside = rng.uniform(min(lo, hi) + 0.4, max(lo, hi) - 0.4)
        if heading == "along":
            yaw = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.12)
            return x, inside, yaw, rng.uniform(0.7, 1.9), side
        if heading == "any":
            return x, inside, rng.uniform(-np.pi, np.pi), rng.uniform(0.5, 1.2), side
        yaw = facing_road + rng.normal(0, 0.12)
        if junction and moving == main_red and rng.random() < 0.6:
            # at the crossing when its motion fits the signal (so that motion stays independent
            # of heading): walking over it on red for the main street, waiting at the kerb on green
            x = layout.cross_x + rng.uniform(-layout.cross_width / 2, layout.cross_width / 2)
            if moving:
                y = rng.uniform(layout.band("ego_lane")[0], layout.band("oncoming_lane")[1])
                return x, y, yaw, rng.uniform(0.8, 1.8), "crossing"
            return x, kerb + (wall - kerb) * rng.uniform(0.08, 0.4), yaw, 0.0, side
        toward = rng.random() < 0.75
        if not toward:
            yaw += np.pi
        if moving:      # start on the side it walks away from
            f = rng.uniform(0.1, 0.35) if toward else rng.uniform(0.65, 0.9)
            return x, wall + (kerb - wall) * f, yaw, rng.uniform(0.5, 1.2), side
        # standing at the kerb facing the road, or at a shop front / door facing the houses
        f = rng.uniform(0.08, 0.4) if toward else rng.uniform(0.6, 0.92)
        return x, kerb + (wall - kerb) * f, yaw, 0.0, side

    for side in ("sidewalk_right", "sidewalk_left"):
        lo, hi = layout.band(side)
        for _ in range(rng.poisson(7.0)):
            moving = rng.random() < P_PED_MOVING
            heading = names[rng.choice(len(names), p=pw / pw.sum())]
            for _try in range(4):       # a crowded spot: another place, same motion and heading
                x, y, yaw, speed, lane = pedestrian_pose(side, moving, heading)
                if add("Pedestrian", x, y, yaw, _heading_velocity(yaw, speed if moving else 0.0),
                       lane) is not None:
                    break
        for _ in range(rng.poisson(1.2)):
            cls = ("bicycle", "bicycle", "bicycle_rack", "moped_scooter", "human_depiction")[rng.integers(5)]
            yaw = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) + rng.normal(0, 0.05)
            add(cls, rng.uniform(2.0, x_hi), rng.uniform(min(lo, hi) + 0.6, max(lo, hi) - 0.6), yaw,
                (0, 0, 0), side)
    # side street: its traffic crosses on red for the main street and waits on green
    if junction:
        cx = layout.cross_x
        near_edge = layout.bands[0][1]          # the road's side edges (beyond the sidewalks)
        far_edge = layout.bands[-1][2]
        for _ in range(rng.poisson(0.8)):
            towards_left = rng.random() < 0.5
            yaw = np.pi / 2 if towards_left else -np.pi / 2
            cls = "Car" if rng.random() < 0.75 else "Cyclist"
            if main_red:
                y, speed = rng.uniform(-12.0, 14.0), rng.uniform(3.0, 9.0)
            else:   # waiting before the main street, in its own lane of the side street
                y = near_edge - rng.uniform(3.0, 9.0) if towards_left else far_edge + rng.uniform(3.0, 9.0)
                speed = 0.0
            dx = 1.6 if towards_left else -1.6       # keep right
            i = add(cls, cx + dx + rng.normal(0, 0.3), y, yaw, _heading_velocity(yaw, speed),
                    "cross_street")
            if i is not None and cls == "Cyclist":
                _rider_of(rng, objs, i, "cross_street")
    # poles / tree trunks along the kerbs
    poles = []
    for side in ("sidewalk_right", "sidewalk_left"):
        lo, hi = layout.band(side)
        y = lo + 0.4 if side == "sidewalk_left" else hi - 0.4
        for x in np.arange(x_lo + rng.uniform(0, 10), x_hi + 20, rng.uniform(9, 20)):
            if layout.cross_x is not None and abs(x - layout.cross_x) < layout.cross_width / 2 + 1:
                continue
            w = rng.uniform(0.15, 0.45)
            h = rng.uniform(3.0, 7.0)
            pb = np.array([x, y, -LIDAR_HEIGHT + h / 2, w, w, h, 0.0])
            poles.append(pb)
    sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.4, 1.2)])
    return Scene(scene_id=scene_id, layout=layout, ego_speed=ego_speed, objects=objs,
                 poles=np.array(poles).reshape(-1, 7), sun=sun / np.linalg.norm(sun),
                 exposure=rng.uniform(0.7, 1.15), frame_dt=frame_dt,
                 frames_per_scene=frames_per_scene)


# ----- shapes ---------------------------------------------------------------------------------
# part specs in the object's box: (x_off/l, y_off/w, z_lo/h, z_hi/h, l_frac, w_frac, role)
_SHAPES = {
    "Car": [(0.0, 0.0, 0.18, 0.58, 1.0, 1.0, "body"), (-0.06, 0.0, 0.58, 1.0, 0.55, 0.9, "body")],
    "truck": [(0.4, 0.0, 0.15, 0.85, 0.2, 1.0, "body"), (-0.1, 0.0, 0.2, 1.0, 0.78, 1.0, "body")],
    "vehicle_other": [(0.0, 0.0, 0.15, 1.0, 1.0, 1.0, "body")],
    "Pedestrian": [(0.0, 0.0, 0.0, 0.48, 0.6, 0.7, "legs"), (0.0, 0.0, 0.48, 0.86, 0.7, 1.0, "body"),
                   (0.0, 0.0, 0.86, 1.0, 0.38, 0.4, "skin")],
    "human_depiction": [(0.0, 0.0, 0.0, 1.0, 0.3, 1.0, "body")],
    "Cyclist": [(0.0, 0.0, 0.05, 0.52, 1.0, 0.3, "frame"), (-0.12, 0.0, 0.3, 0.55, 0.35, 0.75, "legs"),
                (-0.1, 0.0, 0.55, 0.88, 0.4, 1.0, "body"), (-0.05, 0.0, 0.88, 1.0, 0.2, 0.4, "skin")],
    "bicycle": [(0.0, 0.0, 0.05, 1.0, 1.0, 0.2, "body")],
    "bicycle_rack": [(0.0, 0.4, 0.0, 1.0, 1.0, 0.06, "body"), (0.0, -0.4, 0.0, 1.0, 1.0, 0.06, "body"),
                     (0.0, 0.0, 0.8, 1.0, 1.0, 1.0, "body")],
    "moped_scooter": [(0.0, 0.0, 0.1, 0.75, 1.0, 0.6, "body"), (0.25, 0.0, 0.75, 1.0, 0.15, 0.9, "frame")],
    "motor": [(0.0, 0.0, 0.12, 0.7, 1.0, 0.7, "body"), (-0.1, 0.0, 0.7, 1.0, 0.35, 0.8, "body")],
}
SHAPE_MARGIN = 0.94     # shape extent / label extent in l and w
SHAPE_MARGIN_H = 0.97   # shape top / label height
ROLE_RGB = {"legs": (45, 50, 70), "skin": (205, 165, 140), "frame": (40, 40, 45)}


def object_parts(box, cls):
    """Parts of an object (list of (7,) boxes in the same frame as ``box``, role names)."""
    x, y, z, l, w, h, yaw = box
    bottom = z - h / 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    out = []
    for xo, yo, zlo, zhi, lf, wf, role in _SHAPES.get(cls, [(0, 0, 0, 1, 1, 1, "body")]):
        dx, dy = xo * l, yo * w
        # the shape stays a little inside its label box (annotators' boxes enclose the object)
        pz_lo, pz_hi = bottom + zlo * h, bottom + min(zhi, SHAPE_MARGIN_H) * h
        out.append((np.array([x + c * dx - s * dy, y + s * dx + c * dy, 0.5 * (pz_lo + pz_hi),
                              lf * l * SHAPE_MARGIN, wf * w * SHAPE_MARGIN, pz_hi - pz_lo, yaw]), role))
    return out


@dataclass
class Snapshot:
    """The scene at one instant, in the ego LiDAR frame of that instant.

    boxes (N, 7) label boxes of all objects; parts (P, 7) shape boxes; part_owner (P,) object
    index or -1 for poles; part_rgb (P, 3) shading colour; part_material (P,) LiDAR base
    reflectance.
    """

    boxes: np.ndarray
    velocities: np.ndarray
    parts: np.ndarray
    part_owner: np.ndarray
    part_rgb: np.ndarray
    part_refl: np.ndarray
    ego_offset: np.ndarray    # (3,) world position of the LiDAR at this instant


_REFL = {"Car": 55.0, "truck": 60.0, "vehicle_other": 50.0, "Pedestrian": 28.0, "Cyclist": 32.0,
         "bicycle": 35.0, "bicycle_rack": 70.0, "moped_scooter": 45.0, "motor": 45.0,
         "human_depiction": 40.0}


def snapshot(scene: Scene, t: float) -> Snapshot:
    """Objects and poles at time ``t`` (s since the scene start) in that instant's LiDAR frame."""
    ego = scene.ego_position(t)
    boxes, vels, parts, owner, rgb, refl = [], [], [], [], [], []
    for i, o in enumerate(scene.objects):
        b = o.box_at(t)
        b[:3] -= ego
        boxes.append(b)
        vels.append(o.velocity)
        if not o.shape:
            continue
        for pb, role in object_parts(b, o.cls):
            parts.append(pb)
            owner.append(i)
            rgb.append(ROLE_RGB.get(role, COLOURS[o.colour]))
            refl.append(_REFL.get(o.cls, 40.0) * (1.6 if role == "frame" else 1.0))
    for pb in scene.poles:
        p = pb.copy()
        p[:3] -= ego
        parts.append(p)
        owner.append(-1)
        rgb.append((95, 80, 60))
        refl.append(60.0)
    return Snapshot(boxes=np.array(boxes).reshape(-1, 7), velocities=np.array(vels).reshape(-1, 3),
                    parts=np.array(parts).reshape(-1, 7), part_owner=np.array(owner, dtype=np.int64),
                    part_rgb=np.array(rgb, dtype=np.float64).reshape(-1, 3),
                    part_refl=np.array(refl, dtype=np.float64), ego_offset=ego)
