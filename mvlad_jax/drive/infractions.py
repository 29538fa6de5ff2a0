"""Infraction detectors and the driving score of one closed-loop (or log-replay) drive through a synthetic scene.

Inputs: the ego's path at simulation resolution (synth/drive.py SIM_DT): xy float [T + 1, 2], yaw [T + 1], speed
[T + 1], in the scene's local frame, and the scene (data/synth/world.py Scene: route, junctions with their signal phases,
crosswalks with their pedestrians, slow zones, agent tracks). The ego is the world's car: box EGO_SIZE (width,
length) whose front bumper is EGO_FRONT ahead of the origin (the rear axle).

Detectors (each returns a list of events, one per occurrence, each with its time and position):
- collision: the ego box overlaps an agent box (separating-axis test on oriented rectangles); one event per agent
  (the first contact), with the agent's kind (car, truck, bus, pedestrian) and role; penalty by pedestrian / vehicle.
  Every contact counts (scripted agents do not react, as in NAVSIM's non-reactive simulation); ``ego_speed`` says
  whether the ego was moving.
- red_light: the ego's front bumper crosses a junction's stop line (route arc s_stop) in the ego's half of the road
  while the junction's signal is red.
- crosswalk (failure to yield): the front bumper enters a crosswalk (route arc s +- width / 2) while its pedestrian is
  on the crossing in the ego's half of the road (the lateral band the expert yields for, synth/drive.py drive).
- speeding: inside a slow zone (front bumper between the zone's start and end) the speed exceeds the zone's limit
  by more than SPEEDING_TOLERANCE for SPEEDING_MIN_S or longer in all; one event per zone, with the top speed and
  the seconds over.
- off_road: a corner of the ego box leaves the drivable area (the route's road between its edges, a junction box, a
  crossing road); one event per excursion, with its duration.
Route completion: the ego's progress along the route (arc length of its origin) over the expert's (the log) in the
same time, capped at 1. Comfort: maximum |longitudinal acceleration|, |lateral acceleration| and |jerk|, from the
speed and heading after a 0.5 s moving average of the acceleration (raw 0.05 s differences are dominated by the
controllers' discrete switching).

Driving score (CARLA leaderboard style, ../shared/reference/closed-loop.md): route completion (percent) x the product
of PENALTIES over the events. CARLA's coefficients: collision with a pedestrian 0.50, with a vehicle 0.60, running a
red light 0.70. The world's own rules take CARLA's nearest analogue: failure to yield at a crosswalk 0.80 (running a
stop sign), speeding in a slow zone 0.80 (the same), leaving the road 0.65 (collision with static layout).
"""

from __future__ import annotations

import numpy as np

from mvlad_jax.data.synth import EGO_FRONT, EGO_SIZE, SIM_DT, road
from mvlad_jax.evaluate.collision import box_corners

PENALTIES = {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "red_light": 0.70, "crosswalk": 0.80,
             "speeding": 0.80, "off_road": 0.65}
INFRACTION_KINDS = ("collision_pedestrian", "collision_vehicle", "red_light", "crosswalk", "speeding", "off_road")
SPEEDING_TOLERANCE = 1.0  # m/s over a slow zone's limit before it counts
SPEEDING_MIN_S = 0.5  # ... for at least this long (the expert's IDM touches limit + 1.09 m/s for 0.1 s once)
EGO_CENTRE_AHEAD = EGO_FRONT - 0.5 * EGO_SIZE[1]  # the ego box centre ahead of the rear axle
WALKER_BAND = (-2.5, road.CENTRE_LINE + 1.5)  # lateral band of the ego's half where a crossing pedestrian blocks it
COMFORT_WINDOW_S = 0.5


def ego_boxes(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
  """Ego boxes (x, y, length, width, heading) float [n, 5] of rear-axle poses xy [n, 2], yaw [n]."""
  xy, yaw = np.asarray(xy, np.float64), np.asarray(yaw, np.float64)
  centre = xy + EGO_CENTRE_AHEAD * np.stack([np.cos(yaw), np.sin(yaw)], -1)
  return np.concatenate([centre, np.full((len(yaw), 1), EGO_SIZE[1]), np.full((len(yaw), 1), EGO_SIZE[0]),
                         yaw[:, None]], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """Whether oriented boxes overlap, pairwise over the leading axes: a, b [..., 5] -> bool [...] (separating axis
  theorem: two rectangles are disjoint iff their projections on one of the four edge normals are)."""
  ca, cb = box_corners(a), box_corners(b)  # [..., 4, 2]
  overlap = np.ones(np.broadcast_shapes(ca.shape[:-2], cb.shape[:-2]), bool)
  for heading in (np.asarray(a)[..., 4], np.asarray(b)[..., 4]):
    for angle in (heading, heading + np.pi / 2):
      axis = np.stack([np.cos(angle), np.sin(angle)], -1)[..., None, :]  # [..., 1, 2]
      pa, pb = np.sum(ca * axis, -1), np.sum(cb * axis, -1)  # [..., 4]
      overlap &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
  return overlap


def project_many(line: road.Route, xy: np.ndarray, s_guess: np.ndarray, window: float = 15.0
                 ) -> tuple[np.ndarray, np.ndarray]:
  """Route.project vectorised: points [n, 2] near arcs s_guess [n] -> (arc [n], signed lateral [n])."""
  xy = np.asarray(xy, np.float64).reshape(-1, 2)
  offsets = np.arange(-window, window + road.ROUTE_DS, road.ROUTE_DS)
  idx = np.clip(np.round((np.asarray(s_guess, np.float64).reshape(-1, 1) + offsets) / road.ROUTE_DS).astype(int), 0,
                len(line.xy) - 1)  # [n, k]
  d = line.xy[idx] - xy[:, None]
  j = idx[np.arange(len(xy)), np.argmin(np.einsum("nkc,nkc->nk", d, d), axis=1)]
  h = line.heading[j]
  rel = xy - line.xy[j]
  along = j * road.ROUTE_DS + rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
  return along, -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)


def route_arcs(route: road.Route, xy: np.ndarray, start_s: float) -> np.ndarray:
  """Route arc of each point of a path [T + 1, 2] that starts near ``start_s``, followed step by step."""
  arcs = np.empty(len(xy))
  guess = start_s
  for i, point in enumerate(np.asarray(xy, np.float64)):
    arcs[i], _ = route.project(point, guess, window=8.0)
    guess = arcs[i]
  return arcs


def _event(kind: str, step: int, xy, **extra) -> dict:
  return {"kind": kind, "time": round(step * SIM_DT, 2), "position": [round(float(v), 2) for v in xy], **extra}


def collisions(scene, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray) -> list[dict]:
  ego = ego_boxes(xy, yaw)  # [T + 1, 5]
  steps = len(ego)
  events = []
  for index, track in enumerate(scene.tracks):
    w, l, _ = track.size
    agent = np.concatenate([track.xy[:steps], np.full((steps, 1), l), np.full((steps, 1), w),
                            track.yaw[:steps, None]], axis=-1)
    hit = np.flatnonzero(boxes_overlap(ego, agent))
    if len(hit):
      i = int(hit[0])
      kind = "collision_pedestrian" if track.kind == "pedestrian" else "collision_vehicle"
      events.append(_event(kind, i, xy[i], agent=index, agent_kind=track.kind, agent_role=track.role,
                           ego_speed=round(float(speed[i]), 2)))
  return events


def red_lights(scene, front_s: np.ndarray, front_lateral: np.ndarray, xy: np.ndarray) -> list[dict]:
  events = []
  for j, junction in enumerate(scene.intersections):
    crossed = np.flatnonzero((front_s[:-1] < junction.s_stop) & (front_s[1:] >= junction.s_stop)) + 1
    for i in crossed:
      in_lane = road.RIGHT_EDGE - 1.0 <= front_lateral[i] <= road.CENTRE_LINE + 1.0
      if in_lane and junction.signal_state(i * SIM_DT) == "red":
        events.append(_event("red_light", int(i), xy[i], junction=j))
        break
  return events


def crosswalk_violations(scene, front_s: np.ndarray, xy: np.ndarray) -> list[dict]:
  events = []
  for c, (crosswalk, walker) in enumerate(scene.crossings):
    near_edge = crosswalk.s - crosswalk.width / 2
    entered = np.flatnonzero((front_s[:-1] < near_edge) & (front_s[1:] >= near_edge)) + 1
    for i in entered:
      along, lateral = scene.route.project(walker.xy[i], crosswalk.s, window=4.0)
      on_crossing = abs(along - crosswalk.s) <= crosswalk.width / 2 + 1.0 and WALKER_BAND[0] <= lateral <= \
          WALKER_BAND[1]
      if on_crossing:
        events.append(_event("crosswalk", int(i), xy[i], crosswalk=c, pedestrian_lateral=round(float(lateral), 2)))
        break
  return events


def speeding(scene, front_s: np.ndarray, speed: np.ndarray, xy: np.ndarray) -> list[dict]:
  events = []
  for z, (start, end, limit) in enumerate(scene.zones):
    inside = (front_s >= start) & (front_s <= end)
    over = inside & (speed > limit + SPEEDING_TOLERANCE)
    if over.sum() * SIM_DT >= SPEEDING_MIN_S - 1e-9:
      i = int(np.flatnonzero(over)[0])
      events.append(_event("speeding", i, xy[i], zone=z, limit=round(float(limit), 2),
                           max_speed=round(float(speed[inside].max()), 2),
                           seconds_over=round(float(over.sum() * SIM_DT), 2)))
  return events


def on_road(scene, points: np.ndarray, route_s_guess: np.ndarray) -> np.ndarray:
  """Whether points [n, 2] (near route arcs s_guess [n]) are on the drivable area: bool [n]."""
  s, lateral = project_many(scene.route, points, route_s_guess)
  ok = (s >= 0.0) & (s <= scene.route.length) & (lateral >= road.RIGHT_EDGE) & (lateral <= road.LEFT_EDGE)
  for junction in scene.intersections:
    ok |= junction.box.contains(points)
    line = junction.crossing.line
    guess = np.full(len(points), 0.5 * line.length)
    cs, clat = project_many(line, points, guess, window=0.5 * line.length + 1.0)
    ok |= (cs >= 0.0) & (cs <= line.length) & (clat >= road.RIGHT_EDGE) & (clat <= road.LEFT_EDGE)
  return ok


def off_road(scene, xy: np.ndarray, yaw: np.ndarray, route_s: np.ndarray) -> list[dict]:
  corners = box_corners(ego_boxes(xy, yaw))  # [T + 1, 4, 2]
  guess = np.repeat(route_s + EGO_CENTRE_AHEAD, 4)
  off = ~on_road(scene, corners.reshape(-1, 2), guess).reshape(-1, 4).all(axis=1)
  events = []
  starts = np.flatnonzero(off & ~np.concatenate([[False], off[:-1]]))
  for i in starts:
    stop = np.flatnonzero(~off[i:])
    duration = (stop[0] if len(stop) else len(off) - i) * SIM_DT
    events.append(_event("off_road", int(i), xy[i], seconds=round(float(duration), 2)))
  return events


def comfort(speed: np.ndarray, yaw: np.ndarray) -> dict[str, float]:
  """Max |longitudinal acceleration|, |lateral acceleration| (m/s^2) and |jerk| (m/s^3) of a path."""
  window = max(1, int(round(COMFORT_WINDOW_S / SIM_DT)))
  accel = np.diff(speed) / SIM_DT
  kernel = np.ones(window) / window
  smooth = np.convolve(accel, kernel, mode="valid") if len(accel) >= window else accel
  jerk = np.diff(smooth) / SIM_DT if len(smooth) > 1 else np.zeros(1)
  yaw_rate = np.diff(np.unwrap(yaw)) / SIM_DT
  lateral = 0.5 * (speed[1:] + speed[:-1]) * yaw_rate
  lateral = np.convolve(lateral, kernel, mode="valid") if len(lateral) >= window else lateral
  return {"max_abs_accel": float(np.abs(smooth).max(initial=0.0)), "max_abs_lateral_accel":
          float(np.abs(lateral).max(initial=0.0)), "max_abs_jerk": float(np.abs(jerk).max(initial=0.0))}


def driving_score(route_completion: float, events: list[dict]) -> tuple[float, float]:
  """(driving score in percent, infraction penalty): 100 x completion x prod(PENALTIES[kind] per event)."""
  penalty = float(np.prod([PENALTIES[e["kind"]] for e in events])) if events else 1.0
  return 100.0 * route_completion * penalty, penalty


def evaluate_drive(scene, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, expert_route_s: np.ndarray) -> dict:
  """Every metric of one drive (see the module docstring); ``expert_route_s`` [T + 1] is the log ego's route arc."""
  xy, yaw, speed = np.asarray(xy, np.float64), np.asarray(yaw, np.float64), np.asarray(speed, np.float64)
  route_s = route_arcs(scene.route, xy, float(expert_route_s[0]))
  front = xy + EGO_FRONT * np.stack([np.cos(yaw), np.sin(yaw)], -1)
  front_s, front_lateral = project_many(scene.route, front, route_s + EGO_FRONT, window=8.0)
  events = (collisions(scene, xy, yaw, speed) + red_lights(scene, front_s, front_lateral, xy)
            + crosswalk_violations(scene, front_s, xy) + speeding(scene, front_s, speed, xy)
            + off_road(scene, xy, yaw, route_s))
  events.sort(key=lambda e: (e["time"], e["kind"]))
  expert_progress = float(expert_route_s[len(xy) - 1] - expert_route_s[0])
  progress = float(route_s[-1] - route_s[0])
  completion = float(np.clip(progress / max(expert_progress, 1.0), 0.0, 1.0)) if expert_progress >= 1.0 else (
      1.0 if progress >= expert_progress - 1.0 else 0.0)
  score, penalty = driving_score(completion, events)
  distance = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
  return {"driving_score": score, "route_completion": 100.0 * completion, "infraction_penalty": penalty,
          "progress_m": progress, "expert_progress_m": expert_progress, "distance_m": distance,
          "infractions": {kind: sum(e["kind"] == kind for e in events) for kind in INFRACTION_KINDS},
          "events": events, "comfort": comfort(speed, yaw)}
