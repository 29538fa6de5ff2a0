"""The kinematic tracker that moves the ego along a plan in closed loop: a rear-axle bicycle model with the world's
car (data/synth/drive.py: wheelbase, steering limit and steering rate) and speed, acceleration and lateral-acceleration
limits, so a plan the car cannot drive is not followed perfectly, while a plan it can drive is followed faithfully.

A plan is ego-frame waypoints [N, 2] (x forward, y left, metres) 0.5 s apart from the ego's pose when it was made.
Per simulation step (synth/drive.py SIM_DT) the tracker
- longitudinally tracks the plan in time: the reference point r(t) runs along the waypoints at their own timing
  (piecewise linear, origin at t = 0); the acceleration is the constant one that reaches r(t + preview_time) at
  t + preview_time, a = 2 (d - v T) / T^2 with d its distance ahead along the heading and T = preview_time;
  clipped to [-max_decel, max_accel] and the speed to [0, max_speed];
- laterally follows the plan as a path (_PlanPath: the polyline from the origin through the waypoints, extended
  straight beyond its end; its heading is each segment's direction at the segment's midpoint, linear in arc length in
  between, so its curvature is piecewise constant and exact on a circle sampled at any spacing). With the rear axle's
  signed lateral error e to the path, its heading error theta and the path's curvature kappa_p read
  curvature_preview seconds ahead (the steering wheel's lag), the curvature asked for is
      kappa = kappa_p - e / L^2 - 2 sin(theta) / L,   L = max(min_convergence, convergence_time * v),
  which makes the errors decay critically damped over L metres (linearised: e'' + 2 e' / L + e / L^2 = 0 in arc
  length), i.e. in about convergence_time seconds at any speed. Pure pursuit (what this replaced) cuts a 90-degree
  junction turn and, re-planned every 0.5 s, keeps the heading error it made. The curvature is clipped to
  max_lateral_accel / v^2, the steering angle to max_steer and its rate to steer_rate, so an infeasible plan is still
  clipped by the car.
The bicycle is integrated as in synth/drive.py drive (midpoint speed and heading), vectorised over scenes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvlad_jax.data.synth import MAX_STEER, SIM_DT, STEER_RATE, WHEELBASE
from mvlad_jax.errors import ConfigError
from mvlad_jax.planner import to_ego_frame

PLAN_DT = 0.5  # seconds between waypoints
MIN_SEGMENT = 0.25  # m: shorter plan segments (a stop's jitter) give the path no heading of their own
EXTENSION = 100.0  # m: the path goes on straight beyond the plan's last waypoint


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
  max_speed: float = 20.0  # m/s
  max_accel: float = 3.0  # m/s^2
  max_decel: float = 6.0  # m/s^2 (braking)
  max_steer: float = MAX_STEER  # rad, the world's car
  steer_rate: float = STEER_RATE  # rad/s, the world's car
  max_lateral_accel: float = 4.0  # m/s^2
  preview_time: float = 0.5  # s, the longitudinal controller aims at the plan's point this far ahead in time
  convergence_time: float = 0.6  # s, lateral and heading errors decay over max(min_convergence, this x speed) metres
  min_convergence: float = 2.0  # m
  curvature_preview: float = 0.2  # s, the plan's curvature is read this far ahead (the steering rate's lag)


def parse_tracker_settings(items: list[str] | tuple[str, ...]) -> TrackerConfig:
  """``["max_accel=2.5", ...]`` -> TrackerConfig; an unknown key or a bad value is a ConfigError naming it."""
  fields = {f.name for f in dataclasses.fields(TrackerConfig)}
  values = {}
  for item in items:
    key, sep, raw = item.partition("=")
    if not sep:
      raise ConfigError(f"--tracker {item!r}: expected key=value (keys: {', '.join(sorted(fields))})")
    if key not in fields:
      raise ConfigError(f"--tracker: unknown tracker setting {key!r} (known: {', '.join(sorted(fields))})")
    try:
      value = float(raw)
    except ValueError:
      raise ConfigError(f"--tracker {key}={raw!r}: not a number") from None
    if not np.isfinite(value) or value <= 0:
      raise ConfigError(f"--tracker {key}={raw}: must be a positive number")
    values[key] = value
  return TrackerConfig(**values)


@dataclasses.dataclass
class EgoKinematics:
  """The state of a batch of egos (global frame): float64 arrays [b] (xy [b, 2])."""

  xy: np.ndarray
  yaw: np.ndarray
  speed: np.ndarray
  steer: np.ndarray
  accel: np.ndarray

  @classmethod
  def make(cls, xy, yaw, speed) -> "EgoKinematics":
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    n = len(xy)
    return cls(xy=xy.copy(), yaw=np.asarray(yaw, np.float64).reshape(n).copy(),
               speed=np.asarray(speed, np.float64).reshape(n).copy(), steer=np.zeros(n), accel=np.zeros(n))


def _reference(plan: np.ndarray, t: float) -> np.ndarray:
  """Plan point at time ``t``: plan [b, N, 2] -> [b, 2]. Beyond the last waypoint the last segment continues at its
  speed (the horizon ends, the motion does not)."""
  points = np.concatenate([np.zeros_like(plan[:, :1]), plan], axis=1)  # [b, N + 1, 2]
  u = max(t / PLAN_DT, 0.0)
  k = min(int(np.floor(u)), plan.shape[1] - 1)
  return points[:, k] + (u - k) * (points[:, k + 1] - points[:, k])


class _PlanPath:
  """One plan [N, 2] as a path (see the module docstring): polyline segments, cumulative arc length and the heading
  profile's knots (segment midpoints, unwrapped headings) of the segments at least MIN_SEGMENT long."""

  def __init__(self, plan: np.ndarray):
    points = np.concatenate([np.zeros((1, 2)), np.asarray(plan, np.float64)], axis=0)
    seg = np.diff(points, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    long = np.flatnonzero(length >= MIN_SEGMENT)
    direction = seg[long[-1]] / length[long[-1]] if len(long) else np.array([1.0, 0.0])  # no motion: straight on
    points = np.concatenate([points, points[-1:] + EXTENSION * direction], axis=0)
    self.a, self.ab = points[:-1], np.diff(points, axis=0)
    self.length = np.hypot(self.ab[:, 0], self.ab[:, 1])
    self.cumulative = np.concatenate([[0.0], np.cumsum(self.length)])
    keep = self.length >= MIN_SEGMENT  # the extension always is
    self.knot_s = (self.cumulative[:-1] + 0.5 * self.length)[keep]
    self.knot_heading = np.unwrap(np.arctan2(self.ab[keep, 1], self.ab[keep, 0]))

  def frame(self, position: np.ndarray) -> tuple[float, float, float]:
    """(arc length of the nearest path point, signed lateral offset of ``position`` from it (left +), the path's
    heading there)."""
    rel = position - self.a
    t = np.clip((rel[:, 0] * self.ab[:, 0] + rel[:, 1] * self.ab[:, 1]) / np.maximum(self.length ** 2, 1e-12), 0.0,
                1.0)
    nearest = self.a + t[:, None] * self.ab
    j = int(np.argmin(np.sum((nearest - position) ** 2, axis=1)))
    s = float(self.cumulative[j] + t[j] * self.length[j])
    heading = float(np.interp(s, self.knot_s, self.knot_heading))
    rel = position - nearest[j]
    lateral = float(np.cos(heading) * rel[1] - np.sin(heading) * rel[0])
    return s, lateral, heading

  def curvature(self, s: float) -> float:
    """The heading profile's slope at arc ``s`` (0 before the first and after the last knot)."""
    i = int(np.searchsorted(self.knot_s, s, side="right"))
    if i == 0 or i == len(self.knot_s):
      return 0.0
    return float((self.knot_heading[i] - self.knot_heading[i - 1]) / (self.knot_s[i] - self.knot_s[i - 1]))


def track(state: EgoKinematics, plan: np.ndarray, seconds: float, config: TrackerConfig) -> list[EgoKinematics]:
  """Drives every ego along its plan for ``seconds`` (a multiple of SIM_DT); returns the state after each step.

  ``plan`` float [b, N, 2] in each ego's frame at the start (the pose the plan was made from). ``state`` is not
  modified; the returned list has round(seconds / SIM_DT) states.
  """
  plan = np.asarray(plan, np.float64)
  if plan.ndim != 3 or plan.shape[0] != len(state.xy) or plan.shape[2] != 2:
    raise ValueError(f"plan must be [{len(state.xy)}, N, 2], got {plan.shape}")
  steps = int(round(seconds / SIM_DT))
  origin, origin_yaw = state.xy, state.yaw  # every step makes a new state: ``state`` stays as it is
  paths = [_PlanPath(row) for row in plan]
  current = state
  out = []
  for step in range(steps):
    pos = to_ego_frame(current.xy, origin, origin_yaw)  # the ego in the plan's frame
    heading = current.yaw - origin_yaw
    v = current.speed
    # The constant acceleration that reaches the plan's point ``preview_time`` from now (along the heading).
    ref_point = _reference(plan, step * SIM_DT + config.preview_time)
    ahead = (ref_point[:, 0] - pos[:, 0]) * np.cos(heading) + (ref_point[:, 1] - pos[:, 1]) * np.sin(heading)
    accel = 2.0 * (ahead - v * config.preview_time) / config.preview_time ** 2
    accel = np.clip(accel, -config.max_decel, config.max_accel)
    v_next = np.clip(v + accel * SIM_DT, 0.0, config.max_speed)
    accel = (v_next - v) / SIM_DT  # what the car actually did (stops at zero speed, caps at max speed)
    # Path following: the path's curvature ahead plus critically damped feedback on the lateral and heading errors.
    kappa = np.empty(len(v))
    for i, path in enumerate(paths):  # a handful of scenes: one small projection per row
      s, lateral, path_heading = path.frame(pos[i])
      error = np.angle(np.exp(1j * (heading[i] - path_heading)))
      settle = max(config.min_convergence, config.convergence_time * v[i])
      kappa[i] = (path.curvature(s + config.curvature_preview * v[i]) - lateral / settle ** 2
                  - 2.0 * np.sin(error) / settle)
    kappa_limit = config.max_lateral_accel / np.maximum(v * v, 1e-6)
    kappa = np.clip(kappa, -kappa_limit, kappa_limit)
    wanted = np.clip(np.arctan(WHEELBASE * kappa), -config.max_steer, config.max_steer)
    steer = current.steer + np.clip(wanted - current.steer, -config.steer_rate * SIM_DT, config.steer_rate * SIM_DT)
    v_mid = 0.5 * (v + v_next)
    yaw_rate = v_mid * np.tan(steer) / WHEELBASE
    yaw_mid = current.yaw + 0.5 * yaw_rate * SIM_DT
    xy = current.xy + (v_mid * SIM_DT)[:, None] * np.stack([np.cos(yaw_mid), np.sin(yaw_mid)], axis=-1)
    current = EgoKinematics(xy=xy, yaw=current.yaw + yaw_rate * SIM_DT, speed=v_next, steer=steer, accel=accel)
    out.append(current)
  return out
