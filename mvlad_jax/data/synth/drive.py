"""The ego driver of the synthetic world: a kinematic bicycle steered by pure pursuit along its lane, with an IDM
(intelligent driver model) longitudinal controller that follows lead vehicles, slows for curves and stops for red
lights, crossing pedestrians and lane blockers it has to pass.

The driver perceives the world with a reaction delay: lights, pedestrians and other vehicles enter its decisions only
``reaction_delay`` seconds after they change, so every reaction happens after its cause is visible in the cameras.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvlad_jax.data.synth.road import CENTRE_LINE, LANE_WIDTH, Route

SIM_DT = 0.05  # seconds per simulation step
KEYFRAME_STEPS = 10  # 2 Hz keyframes
WHEELBASE = 2.7
EGO_FRONT = 3.6  # front bumper ahead of the ego origin (rear axle), metres
EGO_SIZE = (1.85, 4.6, 1.6)  # width, length, height (nuScenes-like ego car)
MIN_ACCEL, MAX_STEER, STEER_RATE = -5.0, 0.6, 0.8


@dataclasses.dataclass(frozen=True)
class DriverParams:
  desired_speed: float  # m/s
  max_accel: float  # IDM a
  comfort_decel: float  # IDM b
  headway: float  # IDM T, seconds
  lateral_accel: float  # curve speed limit sqrt(a_lat / |k|)
  reaction_delay: float  # seconds


@dataclasses.dataclass
class Track:
  """A precomputed agent trajectory at simulation resolution."""

  kind: str  # car | truck | bus | pedestrian
  role: str  # lead | blocker | parked | oncoming | same_direction | crossing | crossing_pedestrian | pedestrian
  size: tuple[float, float, float]  # width, length, height
  colour: tuple[int, int, int]
  xy: np.ndarray  # float64 [steps + 1, 2]
  yaw: np.ndarray  # float64 [steps + 1]
  speed: np.ndarray  # float64 [steps + 1]
  braking: np.ndarray  # bool [steps + 1] (brake lights)
  route_s: np.ndarray | None = None  # arc length along the ego route (route followers)
  route_offset: float = 0.0


@dataclasses.dataclass
class EgoPath:
  xy: np.ndarray  # float64 [steps + 1, 2]
  yaw: np.ndarray  # float64 [steps + 1]
  speed: np.ndarray  # float64 [steps + 1]
  accel: np.ndarray  # float64 [steps + 1]
  route_s: np.ndarray  # float64 [steps + 1]
  reason: list[str]  # per step: what limits the speed (free | curve | zone | lead | red_light | pedestrian)
  lane_change_start: float | None  # time the lane change began
  lane_change_side: str | None = None  # left | right


def _idm_interaction(v: float, gap: float, v_obstacle: float, s0: float, p: DriverParams) -> float:
  """The IDM braking term -a (s*/s)^2 for an obstacle ``gap`` metres ahead moving at ``v_obstacle``."""
  s_star = s0 + max(0.0, v * p.headway + v * (v - v_obstacle) / (2.0 * np.sqrt(p.max_accel * p.comfort_decel)))
  return -p.max_accel * (s_star / max(gap, 0.1)) ** 2


def _curve_speed(route: Route, s: float, v: float, desired: float, p: DriverParams) -> float:
  """Highest speed that lets the ego brake comfortably to every curve's limit sqrt(a_lat/|k|) ahead."""
  ahead = s + EGO_FRONT + np.arange(0.0, 4.0 * max(v, 5.0) + 10.0, 1.0)
  k = np.abs(route.curvature_at(ahead))
  limit = np.sqrt(p.lateral_accel / np.maximum(k, 1e-4))
  allowed = np.sqrt(limit ** 2 + 2.0 * p.comfort_decel * 0.5 * (ahead - s - EGO_FRONT))
  return float(min(desired, allowed.min()))


def _zone_speed(zones, s: float, desired: float, p: DriverParams) -> float:
  """Highest speed that lets the ego be at a slow zone's limit when its front enters it (and inside it)."""
  allowed = desired
  front = s + EGO_FRONT
  for start, end, limit in zones:
    if front > end:
      continue
    gap = max(0.0, start - front)
    allowed = min(allowed, float(np.sqrt(limit ** 2 + 2.0 * p.comfort_decel * 0.5 * gap)))
  return allowed


def drive(scene, p: DriverParams, steps: int, start_s: float, start_offset: float, start_speed: float,
          speed_factor: np.ndarray, lateral_wander: np.ndarray) -> EgoPath:
  """Simulates the ego for ``steps`` steps through ``scene`` (a world.Scene).

  ``speed_factor`` [steps + 1] scales the desired speed and ``lateral_wander`` [steps + 1] (metres) shifts the lane
  target over time: the imperfect speed and lane keeping of a human driver.
  """
  route: Route = scene.route
  delay = max(1, int(round(p.reaction_delay / SIM_DT)))
  xy = np.zeros((steps + 1, 2))
  yaw, speed, accel, route_s = (np.zeros(steps + 1) for _ in range(4))
  reasons: list[str] = []
  xy[0] = route.point(start_s, start_offset)
  yaw[0], speed[0], route_s[0] = float(route.heading_at(start_s)), start_speed, start_s
  steer = 0.0
  lane_from, lane_to, lane_change_s, lane_change_t = start_offset, start_offset, None, None
  committed = set()  # junctions whose red light the ego could no longer stop for
  lane_change_length = max(25.0, 4.0 * p.desired_speed)

  def offset_at(s):
    if lane_change_s is None:
      return lane_from
    u = np.clip((s - lane_change_s) / lane_change_length, 0.0, 1.0)
    return lane_from + (lane_to - lane_from) * (u * u * (3.0 - 2.0 * u))  # smoothstep

  for i in range(steps + 1):
    s, v = route_s[i], speed[i]
    seen = max(0, i - delay)  # the world state the driver has perceived
    t_seen = seen * SIM_DT
    ego_lane = offset_at(s + EGO_FRONT)
    desired = p.desired_speed * speed_factor[i]
    terms = {"free": p.max_accel * (1.0 - (v / desired) ** 4)}
    limits = {"curve": _curve_speed(route, s, v, desired, p), "zone": _zone_speed(scene.zones, s, desired, p)}
    for name, limit in limits.items():
      terms[name] = p.max_accel * (1.0 - (v / max(limit, 0.5)) ** 4) - terms["free"]
    # Vehicles ahead in the ego's lane (blockers only until the ego decides to change lanes around them).
    for track in scene.tracks:
      if track.route_s is None or track.role in ("oncoming", "parked", "crossing"):
        continue
      if abs(track.route_offset - ego_lane) > 1.5:
        continue
      seen_s = track.route_s[seen] + track.speed[seen] * (delay * SIM_DT)
      gap = seen_s - s - EGO_FRONT - 0.5 * track.size[1]
      if gap < -1.0 or gap > 90.0:
        continue
      if track.role == "blocker":
        if lane_change_s is None and gap <= 4.5 * v + 12.0:
          lane_from, lane_to = ego_lane, (LANE_WIDTH if ego_lane < 0.5 * LANE_WIDTH else 0.0)
          lane_change_s, lane_change_t = s, i * SIM_DT
        continue
      terms["lead"] = min(terms.get("lead", 0.0), _idm_interaction(v, gap, track.speed[seen], 2.0, p))
    # Red lights: stop at the line unless it is too late to stop comfortably.
    for j, junction in enumerate(scene.intersections):
      if junction.signal_state(t_seen) != "red" or j in committed:
        continue
      gap = junction.s_stop - s - EGO_FRONT
      if gap < -0.5 or gap > 90.0:
        continue
      if gap < v * v / (2.0 * 4.0) - 0.5:
        committed.add(j)
        continue
      terms["red_light"] = min(terms.get("red_light", 0.0), _idm_interaction(v, gap + 0.5, 0.0, 0.5, p))
    # Crosswalks: yield while a pedestrian is in, or about to enter, the ego's half of the road.
    for crosswalk, walker in scene.crossings:
      gap = crosswalk.s - crosswalk.width / 2 - 1.0 - s - EGO_FRONT
      if gap < -0.5 or gap > 90.0:
        continue
      _, lateral = route.project(walker.xy[seen], crosswalk.s, window=4.0)
      heading_left = np.sin(walker.yaw[seen] - route.heading_at(crosswalk.s)) > 0
      moving = walker.speed[seen] > 0.1
      in_zone = -2.5 <= lateral <= CENTRE_LINE + 1.5
      entering = moving and ((heading_left and -4.5 <= lateral < -2.5) or
                             (not heading_left and CENTRE_LINE + 1.5 < lateral <= CENTRE_LINE + 3.5))
      if (in_zone or entering) and gap > v * v / (2.0 * 5.0) - 0.5:
        terms["pedestrian"] = min(terms.get("pedestrian", 0.0), _idm_interaction(v, gap + 0.5, 0.0, 0.5, p))
    a = sum(terms.values())
    a = float(np.clip(a, MIN_ACCEL, p.max_accel))
    limiting = {k: val for k, val in terms.items() if k != "free" and val < -0.15}
    reasons.append(min(limiting, key=limiting.get) if limiting else "free")
    if v <= 0.0 and a < 0.0:
      a = 0.0
    accel[i] = a
    if i == steps:
      break
    # Pure pursuit towards the lane centre ``lookahead`` metres ahead.
    lookahead = max(4.0, 0.9 * v + 2.0)
    target = route.point(s + lookahead, offset_at(s + lookahead) + lateral_wander[i])
    c, si = np.cos(yaw[i]), np.sin(yaw[i])
    dx, dy = target - xy[i]
    local_x, local_y = c * dx + si * dy, -si * dx + c * dy
    kappa = 2.0 * local_y / max(local_x ** 2 + local_y ** 2, 1e-6)
    wanted = float(np.clip(np.arctan(WHEELBASE * kappa), -MAX_STEER, MAX_STEER))
    steer += float(np.clip(wanted - steer, -STEER_RATE * SIM_DT, STEER_RATE * SIM_DT))
    v_next = max(0.0, v + a * SIM_DT)
    v_mid = 0.5 * (v + v_next)
    yaw_rate = v_mid * np.tan(steer) / WHEELBASE
    yaw_mid = yaw[i] + 0.5 * yaw_rate * SIM_DT
    xy[i + 1] = xy[i] + v_mid * SIM_DT * np.array([np.cos(yaw_mid), np.sin(yaw_mid)])
    yaw[i + 1] = yaw[i] + yaw_rate * SIM_DT
    speed[i + 1] = v_next
    route_s[i + 1] = route.project(xy[i + 1], s + v_mid * SIM_DT, window=6.0)[0]
  side = None if lane_change_t is None else ("left" if lane_to > lane_from else "right")
  return EgoPath(xy=xy, yaw=yaw, speed=speed, accel=accel, route_s=route_s, reason=reasons,
                 lane_change_start=lane_change_t, lane_change_side=side)
