"""The kinematic tracker that moves the ego along a plan in closed loop: a rear-axle bicycle model with the world's
car (synth_drive: wheelbase, steering limit and steering rate) and speed, acceleration and lateral-acceleration
limits, so a plan the car cannot drive is not followed perfectly.

A plan is ego-frame waypoints [N, 2] (x forward, y left, metres) 0.5 s apart from the ego's pose when it was made.
Per simulation step (synth_drive.SIM_DT) the tracker
- longitudinally tracks the plan in time: the reference point r(t) runs along the waypoints at their own timing
  (piecewise linear, origin at t = 0); the acceleration is the constant one that reaches r(t + preview_time) at
  t + preview_time, a = 2 (d - v T) / T^2 with d its distance ahead along the heading and T = preview_time;
  clipped to [-max_decel, max_accel] and the speed to [0, max_speed];
- laterally runs pure pursuit on the plan polyline (extended straight beyond its end) with lookahead
  max(min_lookahead, lookahead_time * v); the steering angle is clipped to max_steer, its rate to steer_rate, and the
  curvature to max_lateral_accel / v^2.
The bicycle is integrated as in synth_drive.drive (midpoint speed and heading), vectorised over scenes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvlad_jax.data.synth import MAX_STEER, SIM_DT, STEER_RATE, WHEELBASE
from mvlad_jax.errors import ConfigError

PLAN_DT = 0.5  # seconds between waypoints


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
  max_speed: float = 20.0  # m/s
  max_accel: float = 3.0  # m/s^2
  max_decel: float = 6.0  # m/s^2 (braking)
  max_steer: float = MAX_STEER  # rad, the world's car
  steer_rate: float = STEER_RATE  # rad/s, the world's car
  max_lateral_accel: float = 4.0  # m/s^2
  preview_time: float = 0.5  # s, the longitudinal controller aims at the plan's point this far ahead in time
  lookahead_time: float = 0.8  # s
  min_lookahead: float = 3.0  # m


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

  def copy(self) -> "EgoKinematics":
    return EgoKinematics(*(np.array(getattr(self, f.name)) for f in dataclasses.fields(self)))


def _reference(plan: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
  """Plan point at time ``t`` and the speed of the segment holding t: plan [b, N, 2] -> ([b, 2], [b]). Beyond the
  last waypoint the last segment continues at its speed (the horizon ends, the motion does not)."""
  points = np.concatenate([np.zeros_like(plan[:, :1]), plan], axis=1)  # [b, N + 1, 2]
  u = max(t / PLAN_DT, 0.0)
  k = min(int(np.floor(u)), plan.shape[1] - 1)
  f = u - k
  segment = points[:, k + 1] - points[:, k]
  return points[:, k] + f * segment, np.hypot(segment[:, 0], segment[:, 1]) / PLAN_DT


def _lookahead_point(plan: np.ndarray, position: np.ndarray, distance: np.ndarray) -> np.ndarray:
  """The point ``distance`` metres ahead of the projection of ``position`` on the plan polyline (plan frame)."""
  points = np.concatenate([np.zeros_like(plan[:, :1]), plan], axis=1)  # [b, N + 1, 2]
  tail = points[:, -1] - points[:, -2]
  tail_norm = np.maximum(np.hypot(tail[:, 0], tail[:, 1]), 1e-6)[:, None]
  points = np.concatenate([points, points[:, -1:] + (100.0 * tail / tail_norm)[:, None]], axis=1)  # extended
  a, b = points[:, :-1], points[:, 1:]  # segments [b, S, 2]
  ab = b - a
  length = np.hypot(ab[..., 0], ab[..., 1])  # [b, S]
  t = np.clip(np.einsum("bsk,bsk->bs", position[:, None] - a, ab) / np.maximum(length ** 2, 1e-12), 0.0, 1.0)
  nearest = a + t[..., None] * ab
  d2 = np.sum((nearest - position[:, None]) ** 2, axis=-1)
  seg = np.argmin(d2, axis=1)  # [b]
  cumulative = np.concatenate([np.zeros((len(plan), 1)), np.cumsum(length, axis=1)], axis=1)  # [b, S + 1]
  rows = np.arange(len(plan))
  target_s = cumulative[rows, seg] + t[rows, seg] * length[rows, seg] + distance  # arc of the lookahead point
  out = np.empty((len(plan), 2))
  for i in range(len(plan)):  # a handful of scenes: interpolation per row is clear and cheap
    out[i, 0] = np.interp(target_s[i], cumulative[i], points[i, :, 0])
    out[i, 1] = np.interp(target_s[i], cumulative[i], points[i, :, 1])
  return out


def track(state: EgoKinematics, plan: np.ndarray, seconds: float, config: TrackerConfig) -> list[EgoKinematics]:
  """Drives every ego along its plan for ``seconds`` (a multiple of SIM_DT); returns the state after each step.

  ``plan`` float [b, N, 2] in each ego's frame at the start (the pose the plan was made from). ``state`` is not
  modified; the returned list has round(seconds / SIM_DT) states.
  """
  plan = np.asarray(plan, np.float64)
  if plan.ndim != 3 or plan.shape[0] != len(state.xy) or plan.shape[2] != 2:
    raise ValueError(f"plan must be [{len(state.xy)}, N, 2], got {plan.shape}")
  steps = int(round(seconds / SIM_DT))
  origin, origin_yaw = state.xy.copy(), state.yaw.copy()
  c0, s0 = np.cos(origin_yaw), np.sin(origin_yaw)
  current = state.copy()
  out = []
  for step in range(steps):
    # The ego in the plan's frame.
    rel = current.xy - origin
    pos = np.stack([c0 * rel[:, 0] + s0 * rel[:, 1], -s0 * rel[:, 0] + c0 * rel[:, 1]], axis=-1)
    heading = current.yaw - origin_yaw
    v = current.speed
    # The constant acceleration that reaches the plan's point ``preview_time`` from now (along the heading).
    ref_point, _ = _reference(plan, step * SIM_DT + config.preview_time)
    ahead = (ref_point[:, 0] - pos[:, 0]) * np.cos(heading) + (ref_point[:, 1] - pos[:, 1]) * np.sin(heading)
    accel = 2.0 * (ahead - v * config.preview_time) / config.preview_time ** 2
    accel = np.clip(accel, -config.max_decel, config.max_accel)
    v_next = np.clip(v + accel * SIM_DT, 0.0, config.max_speed)
    accel = (v_next - v) / SIM_DT  # what the car actually did (stops at zero speed, caps at max speed)
    # Pure pursuit on the plan polyline.
    lookahead = np.maximum(config.min_lookahead, config.lookahead_time * v)
    target = _lookahead_point(plan, pos, lookahead)
    dx, dy = target[:, 0] - pos[:, 0], target[:, 1] - pos[:, 1]
    local_x = np.cos(heading) * dx + np.sin(heading) * dy
    local_y = -np.sin(heading) * dx + np.cos(heading) * dy
    kappa = 2.0 * local_y / np.maximum(local_x ** 2 + local_y ** 2, 1e-6)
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
