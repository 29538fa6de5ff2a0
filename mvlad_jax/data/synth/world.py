"""Scenarios of the synthetic world: each scene picks a theme whose cause is visible in the cameras before the ego
reacts (a light turning red or green, a braking lead car, a crossing pedestrian, a blocked lane to pass, a curve or a
junction turn), adds slow zones behind visible gates and traffic around it, and drives the ego through it
(drive.py). Roads bend gently now and then, and the driver's speed and lane keeping wander a little.

Everything is drawn from one ``numpy.random.Generator`` per scene, so a (seed, scene index) pair fixes the scene.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import mvlad_jax.data.synth.road as road
from mvlad_jax.data.synth.drive import EGO_FRONT, SIM_DT, DriverParams, EgoPath, Track, drive
from mvlad_jax.errors import ConfigError

THEMES = ("light", "lead", "pedestrian", "curve", "turn", "lane_change")
THEME_WEIGHTS = (0.23, 0.17, 0.13, 0.15, 0.21, 0.11)
START_S = 60.0  # the ego starts this far along its route, so the rear cameras see road behind it
CAR_COLOURS = ((200, 30, 30), (30, 60, 170), (230, 230, 230), (40, 40, 40), (120, 120, 130), (20, 110, 60),
               (220, 170, 30), (110, 60, 30))
PED_COLOURS = ((240, 120, 20), (250, 210, 40), (160, 40, 160), (30, 170, 200))
SIZES = {"car": (1.9, 4.6, 1.6), "truck": (2.5, 7.5, 3.2), "bus": (2.9, 11.0, 3.3), "pedestrian": (0.6, 0.6, 1.75)}


@dataclasses.dataclass
class Scene:
  theme: str
  variant: str
  route: road.Route
  strips: list[road.Strip]
  intersections: list[road.Intersection]
  crosswalks: list[road.Crosswalk]
  crossings: list[tuple[road.Crosswalk, Track]]  # crosswalks with the pedestrian that uses them
  tracks: list[Track]
  params: DriverParams
  steps: int
  zones: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)  # slow zones (s0, s1, m/s)
  ego: EgoPath | None = None

  def times(self) -> np.ndarray:
    return np.arange(self.steps + 1) * SIM_DT


def _vehicle_kind(rng: np.random.Generator, truck_p: float = 0.15, bus_p: float = 0.05) -> str:
  u = rng.random()
  return "truck" if u < truck_p else "bus" if u < truck_p + bus_p else "car"


def _size(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
  w, l, h = SIZES[kind]
  jitter = rng.uniform(0.92, 1.08, size=3)
  return (round(w * jitter[0], 3), round(l * jitter[1], 3), round(h * jitter[2], 3))


def _route_track(route: road.Route, kind, role, size, colour, s: np.ndarray, offset: float, opposite: bool,
                 braking: np.ndarray | None = None) -> Track:
  xy = route.point(s, np.full_like(s, offset))
  yaw = route.heading_at(s) + (np.pi if opposite else 0.0)
  speed = np.abs(np.gradient(s, SIM_DT)) if len(s) > 1 else np.zeros_like(s)
  return Track(kind=kind, role=role, size=size, colour=colour, xy=xy, yaw=yaw, speed=speed,
               braking=np.zeros(len(s), bool) if braking is None else braking,
               route_s=None if opposite else s, route_offset=offset)


def speed_profile(steps: int, v_cruise: float, brake_at: float, decel: float, v_low: float, hold: float,
                  reaccel: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
  """Speed [steps + 1] of a vehicle that cruises, brakes at ``brake_at`` to ``v_low``, holds, then speeds up again;
  and its brake-light flags."""
  v = np.empty(steps + 1)
  braking = np.zeros(steps + 1, bool)
  current, phase, low_since = v_cruise, "cruise", 0.0
  for i in range(steps + 1):
    t = i * SIM_DT
    if phase == "cruise" and t >= brake_at:
      phase = "brake"
    if phase == "brake":
      current = max(v_low, current - decel * SIM_DT)
      braking[i] = True
      if current <= v_low:
        phase, low_since = "hold", t
    elif phase == "hold":
      braking[i] = current < 0.5  # a stopped car keeps its brake lights on
      if t - low_since >= hold:
        phase = "go"
    elif phase == "go":
      current = min(v_cruise, current + reaccel * SIM_DT)
    v[i] = current
  return v, braking


def _positions(s0: float, v: np.ndarray) -> np.ndarray:
  return s0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * SIM_DT)])


def build_scene(rng: np.random.Generator, num_keyframes: int, theme: str | None = None) -> Scene:
  """Draws one scene (theme, road, traffic) and drives the ego through it.

  ``theme`` forces the theme (one of THEMES), optionally with its variant: "light/turns_red", "turn/left".
  """
  steps = (num_keyframes - 1) * 10
  duration = steps * SIM_DT
  forced_variant = None
  if theme is None:
    theme = THEMES[int(rng.choice(len(THEMES), p=THEME_WEIGHTS))]
  else:
    theme, _, forced_variant = theme.partition("/")
    if theme not in THEMES:
      raise ConfigError(f"unknown synth theme {theme!r} (known: {', '.join(THEMES)})")
  v0 = float(rng.uniform(5.5, 11.5))
  params = DriverParams(desired_speed=v0, max_accel=float(rng.uniform(1.0, 1.5)), comfort_decel=2.0,
                        headway=float(rng.uniform(1.0, 1.6)), lateral_accel=float(rng.uniform(1.6, 2.4)),
                        reaction_delay=round(float(rng.uniform(0.8, 1.5)) / SIM_DT) * SIM_DT)
  heading0 = float(rng.uniform(-np.pi, np.pi))
  start_xy = np.zeros(2)
  length = START_S + 13.0 * duration + 150.0
  start_speed, start_offset = v0, 0.0
  segments: list[tuple[float, float, float]] = []
  junctions: list[tuple[float, str, float, list | None]] = []  # (s_stop, turn, radius, signal)
  crosswalks: list[road.Crosswalk] = []
  variant = theme
  if theme in ("light", "turn"):
    options = ["turns_red", "red_then_green", "green"] if theme == "light" else ["left", "right"]
    if forced_variant:
      if forced_variant not in options:
        raise ConfigError(f"unknown variant {forced_variant!r} of synth theme {theme!r} (known: {', '.join(options)})")
      variant = forced_variant
    else:
      variant = str(rng.choice(options, p=[0.4, 0.3, 0.3] if theme == "light" else None))
    turn = "straight"
    if theme == "turn" or (variant == "green" and rng.random() < 0.5):
      turn = str(rng.choice(["left", "right"])) if theme == "light" else variant
    if variant == "red_then_green":
      distance = float(rng.uniform(6.0, 70.0))
      start_speed = 0.0 if distance < 15.0 else v0 * float(rng.uniform(0.6, 1.0))
      signal = [(0.0, "red"), (float(rng.uniform(2.0, 16.0)), "green")]
    elif variant == "turns_red":
      distance = v0 * float(rng.uniform(6.0, 11.0))
      red_at = max(1.0, (distance - float(rng.uniform(35.0, 60.0))) / v0)
      signal = [(0.0, "green"), (red_at, "red"), (red_at + float(rng.uniform(6.0, 16.0)), "green")]
    else:
      distance = v0 * float(rng.uniform(4.0, 11.0))
      signal = [(0.0, "green")]  # junctions to turn at have a (green) gantry too: visible from far
    radius = float(rng.uniform(13.0, 20.0) if turn == "left" else rng.uniform(9.0, 14.0))
    s_stop = START_S + EGO_FRONT + distance
    segments = _gentle(rng, s_stop - 40.0)  # a straight last 40 m before the junction
    segments += [(s_stop - sum(seg[0] for seg in segments), 0.0, 0.0)] + road.turn_segments(turn, radius)
    junctions.append((s_stop, turn, radius, signal))
  elif theme == "curve":
    segments = _gentle(rng, START_S + float(rng.uniform(10.0, 70.0)))
    for _ in range(int(rng.integers(1, 3))):
      radius = float(rng.uniform(25.0, 150.0))
      angle = float(rng.uniform(np.radians(25), np.radians(90)))
      k = float(rng.choice([-1.0, 1.0])) / radius
      ramp = 10.0
      segments += [(ramp, 0.0, k), (max(1.0, radius * angle - ramp), k, k), (ramp, k, 0.0)]
      segments += _gentle(rng, float(rng.uniform(15.0, 60.0)))
  else:
    # Straight roads, sometimes with a gentle bend, for the traffic themes.
    segments = _gentle(rng, START_S + float(rng.uniform(30.0, 120.0)))
    if rng.random() < 0.4:
      k = float(rng.choice([-1.0, 1.0]) / rng.uniform(150.0, 400.0))
      segments += [(15.0, 0.0, k), (float(rng.uniform(20.0, 60.0)), k, k), (15.0, k, 0.0)]
  segments += _gentle(rng, max(20.0, length - sum(seg[0] for seg in segments)))
  route = road.build_route(start_xy, heading0, segments)
  intersections = [road.junction(route, s_stop, turn, radius, signal, float(route.heading_at(s_stop)))
                   for s_stop, turn, radius, signal in junctions]
  strips = [road.Strip(route, (0.0, route.length))] + [j.crossing for j in intersections]
  tracks: list[Track] = []
  crossings: list[tuple[road.Crosswalk, Track]] = []
  times = np.arange(steps + 1) * SIM_DT

  if theme == "lead":
    v_lead = v0 * float(rng.uniform(0.75, 0.95))
    start_speed = v_lead
    gap = 2.0 + v_lead * params.headway + float(rng.uniform(2.0, 12.0))
    v_low = 0.0 if rng.random() < 0.6 else v_lead * float(rng.uniform(0.3, 0.6))
    brake_at = float(rng.uniform(2.5, max(2.6, 0.6 * duration)))
    v, braking = speed_profile(steps, v_lead, brake_at, float(rng.uniform(1.5, 3.0)), v_low,
                               float(rng.uniform(1.5, 8.0)))
    kind = _vehicle_kind(rng)
    size = _size(rng, kind)
    s_lead = _positions(START_S + EGO_FRONT + gap + 0.5 * size[1], v)
    tracks.append(_route_track(route, kind, "lead", size, CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))], s_lead,
                               0.0, False, braking))
  elif theme == "pedestrian":
    s_cw = START_S + v0 * float(rng.uniform(6.0, 11.0))
    crosswalk = road.Crosswalk(s=s_cw)
    crosswalks.append(crosswalk)
    from_right = rng.random() < 0.6
    walk_speed = float(rng.uniform(1.1, 1.6))
    lateral_from, lateral_to = (-3.4, road.LEFT_EDGE + 1.7) if from_right else (road.LEFT_EDGE + 1.7, -3.4)
    # Start walking so as to reach the ego's half of the road when the ego is 25-50 m from the crosswalk.
    to_zone = 0.0 if from_right else lateral_from - (road.CENTRE_LINE + 3.5)
    walk_at = max(0.5, (s_cw - START_S - EGO_FRONT - float(rng.uniform(25.0, 50.0))) / v0 - to_zone / walk_speed)
    progress = np.clip((times - walk_at) * walk_speed, 0.0, abs(lateral_to - lateral_from))
    lateral = lateral_from + np.sign(lateral_to - lateral_from) * progress
    along = s_cw + float(rng.uniform(-1.0, 1.0))
    xy = route.point(np.full(steps + 1, along), lateral)
    yaw = np.full(steps + 1, float(route.heading_at(along)) + (np.pi / 2 if from_right else -np.pi / 2))
    speed = np.where((times >= walk_at) & (progress < abs(lateral_to - lateral_from)), walk_speed, 0.0)
    walker = Track(kind="pedestrian", role="crossing_pedestrian", size=_size(rng, "pedestrian"),
                   colour=PED_COLOURS[int(rng.integers(len(PED_COLOURS)))], xy=xy, yaw=yaw, speed=speed,
                   braking=np.zeros(steps + 1, bool))
    tracks.append(walker)
    crossings.append((crosswalk, walker))
  elif theme == "lane_change":
    start_offset = float(rng.choice([0.0, road.LANE_WIDTH]))
    kind = _vehicle_kind(rng, truck_p=0.4, bus_p=0.0)
    size = _size(rng, kind)
    s_block = START_S + v0 * float(rng.uniform(7.0, 12.0))
    tracks.append(_route_track(route, kind, "blocker", size, CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))],
                               np.full(steps + 1, s_block), start_offset, False,
                               np.ones(steps + 1, bool)))
  tracks += _traffic(rng, route, intersections, crosswalks, theme, start_offset, steps)
  scene = Scene(theme=theme, variant=variant, route=route, strips=strips, intersections=intersections,
                crosswalks=crosswalks, crossings=crossings, tracks=tracks, params=params, steps=steps,
                zones=_slow_zones(rng, v0, intersections, crosswalks, route.length))
  # Drivers do not hold speed or lane position perfectly: slow Ornstein-Uhlenbeck wander of both.
  speed_factor = 1.0 + _ou(rng, steps, sigma=0.04, tau=3.0)
  lateral_wander = _ou(rng, steps, sigma=0.08, tau=3.0)
  scene.ego = drive(scene, params, steps, START_S, start_offset, start_speed, speed_factor, lateral_wander)
  return scene


def _slow_zones(rng: np.random.Generator, v0: float, intersections, crosswalks, route_length: float):
  """Zero to two slow zones (a red-surfaced school-zone stretch with a low limit) ahead of the ego, clear of
  junctions and crosswalks: the ego brakes for them in advance, so only the image shows why and when."""
  zones = []
  for _ in range(int(rng.choice([0, 1, 2], p=[0.2, 0.45, 0.35]))):
    start = START_S + v0 * float(rng.uniform(1.5, 14.0))
    end = start + float(rng.uniform(30.0, 90.0))
    if end < route_length - 10.0 and _clear_of(start, end, intersections, crosswalks, 12.0) and all(
        end + 20.0 < z0 or start > z1 + 20.0 for z0, z1, _ in zones):
      zones.append((start, end, float(rng.uniform(3.0, 5.0))))
  return sorted(zones)


def _ou(rng: np.random.Generator, steps: int, sigma: float, tau: float) -> np.ndarray:
  """A stationary Ornstein-Uhlenbeck path [steps + 1] with standard deviation ``sigma`` and time constant ``tau``."""
  out = np.empty(steps + 1)
  x = float(rng.normal(0.0, sigma))
  decay = np.exp(-SIM_DT / tau)
  kicks = rng.normal(0.0, sigma * np.sqrt(1.0 - decay ** 2), steps + 1)
  for i in range(steps + 1):
    out[i] = x
    x = x * decay + kicks[i]
  return out


def _gentle(rng: np.random.Generator, length: float) -> list[tuple[float, float, float]]:
  """Curvature segments covering ``length`` metres of road that bends gently (radius >= 250 m) now and then."""
  segments, left = [], length
  while left > 0.0:
    piece = min(left, float(rng.uniform(30.0, 80.0)))
    k = float(rng.uniform(-1.0, 1.0) / 250.0) if rng.random() < 0.6 and piece >= 30.0 else 0.0
    segments += [(10.0, 0.0, k), (piece - 20.0, k, k), (10.0, k, 0.0)] if k else [(piece, 0.0, 0.0)]
    left -= piece
  return segments


def _clear_of(s_lo: float, s_hi: float, intersections, crosswalks, margin: float) -> bool:
  """Whether the route interval [s_lo, s_hi] stays ``margin`` metres away from every junction and crosswalk."""
  return (not any(s_lo <= j.s_exit + margin and s_hi >= j.s_stop - margin for j in intersections)
          and all(s_hi < c.s - margin or s_lo > c.s + margin for c in crosswalks))


def _traffic(rng: np.random.Generator, route: road.Route, intersections, crosswalks, theme: str, ego_offset: float,
             steps: int) -> list[Track]:
  """Background agents: oncoming cars, cars in the other same-direction lane, parked cars, sidewalk pedestrians,
  and cross traffic through junctions while the ego's light is red."""
  tracks: list[Track] = []
  times = np.arange(steps + 1) * SIM_DT
  last_s = min(route.length - 5.0, START_S + 13.0 * times[-1] + 60.0)
  colour = lambda: CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))]  # noqa: E731
  for _ in range(int(rng.integers(1, 5))):
    kind = _vehicle_kind(rng)
    lane = float(rng.choice([2.0, 3.0])) * road.LANE_WIDTH
    v = float(rng.uniform(6.0, 12.0))
    s0 = float(rng.uniform(START_S + 20.0, last_s))
    s = np.clip(s0 - v * times, 0.0, route.length)
    if not _clear_of(s.min(), s.max(), intersections, crosswalks, 8.0):
      continue  # background traffic has no signals to obey: it never drives through junctions or crosswalks
    tracks.append(_route_track(route, kind, "oncoming", _size(rng, kind), colour(), s, lane, True))
  if theme not in ("lane_change", "turn"):
    other = road.LANE_WIDTH if ego_offset < 0.5 * road.LANE_WIDTH else 0.0
    for _ in range(int(rng.integers(0, 3))):
      kind = _vehicle_kind(rng)
      v = float(rng.uniform(6.0, 12.0))
      s = np.clip(_positions(float(rng.uniform(START_S - 30.0, START_S + 80.0)), np.full(steps + 1, v)), 0.0,
                  route.length)
      if not _clear_of(s.min(), s.max(), intersections, crosswalks, 8.0):
        continue
      tracks.append(_route_track(route, kind, "same_direction", _size(rng, kind), colour(), s, other, False))
  for _ in range(int(rng.integers(0, 5))):
    s = float(rng.uniform(START_S - 20.0, last_s))
    if not _clear_of(s, s, intersections, crosswalks, 12.0):
      continue
    kind = "car" if rng.random() < 0.85 else "truck"
    tracks.append(_route_track(route, kind, "parked", _size(rng, kind), colour(), np.full(steps + 1, s),
                               road.RIGHT_EDGE - 1.15, False))
  for _ in range(int(rng.integers(0, 4))):
    s = float(rng.uniform(START_S - 20.0, last_s))
    if not _clear_of(s, s, intersections, crosswalks, 10.0):
      continue
    lateral = float(rng.choice([road.RIGHT_EDGE - 2.2, road.LEFT_EDGE + 2.2]))
    size = _size(rng, "pedestrian")
    tracks.append(Track(kind="pedestrian", role="pedestrian", size=size,
                        colour=PED_COLOURS[int(rng.integers(len(PED_COLOURS)))],
                        xy=route.point(np.full(steps + 1, s), lateral),
                        yaw=np.full(steps + 1, float(route.heading_at(s)) + float(rng.uniform(-np.pi, np.pi))),
                        speed=np.zeros(steps + 1), braking=np.zeros(steps + 1, bool)))
  for j in intersections:
    if j.signal is None:
      continue
    phases = list(j.signal) + [(times[-1] + 1.0, "end")]
    for (t0, state), (t1, _) in zip(phases[:-1], phases[1:]):
      if state != "red" or t1 - t0 < 4.0:
        continue
      kind = _vehicle_kind(rng, bus_p=0.0)
      v = float(rng.uniform(7.0, 11.0))
      lane = float(rng.choice([0.0, road.LANE_WIDTH]))
      # The crossing line's midpoint (70 m of 140) is at the junction: pass it in the middle of the red phase.
      s = 70.0 + v * (times - 0.5 * (t0 + min(t1, times[-1])))
      crossing = _route_track(j.crossing.line, kind, "crossing", _size(rng, kind), colour(),
                              np.clip(s, 0.0, j.crossing.line.length), lane, False)
      crossing.route_s = None  # it follows the crossing road, not the ego's route
      tracks.append(crossing)
  return tracks
