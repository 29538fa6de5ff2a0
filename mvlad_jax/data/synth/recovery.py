"""Recovery samples (opt-in, `synthesize(recovery=N)`): train keyframes seen from an ego that has drifted off the
expert's line, with a future that steers back to it (ChauffeurNet-style perturbations).

A clip perturbs the expert's path around keyframe k0 by a lateral offset d(sigma) along the expert's arc length
sigma (sigma = 0 at k0), applied along the expert's left normal:
- before k0, d ramps from 0 (OUT_TIME seconds of the expert's driving before k0) to D with slope tan(psi): the
  drift that led there, so the past poses and the ego state (speed, yaw rate: backward differences of those poses)
  are consistent;
- from k0, d returns from (D, tan psi) to 0 over RETURN_TIME seconds of the expert's driving, then the ego follows
  the expert.
Both pieces are quintic Hermite curves with zero second derivative at their ends (curvature continuous). The heading
turns by the angle between the perturbed path's tangent and the expert's. |D| in OFFSET_RANGE metres, |psi| in
HEADING_RANGE degrees (away from the line with probability AWAY_P), both seeded. A draw is rejected (and redrawn,
DRAWS times at most) where the expert is slower than MIN_SPEED anywhere in the clip, where the ego centre would
leave [RIGHT_EDGE - EDGE_SLACK, CENTRE_LINE - EDGE_SLACK] of the route, or where it would come nearer an agent than
the expert did and than CLEARANCE metres beyond half the agent's length. The past may swing beyond |D| (a heading
towards the line means the drift peaked earlier), and so may the return (a heading away from it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvlad_jax.data.synth.drive import KEYFRAME_STEPS, SIM_DT
from mvlad_jax.data.synth.road import CENTRE_LINE, RIGHT_EDGE

OFFSET_RANGE = (0.5, 2.0)  # metres
HEADING_RANGE = (2.0, 10.0)  # degrees
RETURN_TIME = (2.0, 3.0)  # seconds of driving to get back onto the expert's line
OUT_TIME = (2.5, 4.0)  # seconds of driving the drift took (longer than the 2 s of past keyframes)
AWAY_P = 0.75  # heading pointing further away from the line (the closed loop's drift)
MIN_SPEED = 3.0  # m/s
EDGE_SLACK = 0.3  # metres the ego centre may go past the road edge / the centre line
CLEARANCE = 2.6  # metres beyond half an agent's length
DRAWS = 6
PAST_KEYFRAMES, FUTURE_KEYFRAMES = 4, 6  # the context keyframes written around k0 (data.past/future_steps)


@dataclasses.dataclass(frozen=True)
class Clip:
  """One recovery sample: keyframes k0 - PAST_KEYFRAMES ... k0 + FUTURE_KEYFRAMES of a scene with the ego moved."""

  keyframe: int  # k0, the rendered keyframe
  keyframes: tuple[int, ...]  # the scene's keyframe indices the clip holds (k0 among them)
  xy: np.ndarray  # float64 [len(keyframes), 2] perturbed ego poses (scene-local)
  yaw: np.ndarray  # float64 [len(keyframes)]
  offset: float  # D, metres (left positive)
  heading: float  # psi, degrees (left positive), the slope's angle at k0
  return_time: float  # seconds


def _hermite(u: np.ndarray, p0: float, m0: float, p1: float, m1: float) -> np.ndarray:
  """Quintic Hermite on u in [0, 1] with values p, first derivatives m (per unit u) and zero second derivatives."""
  u2, u3 = u * u, u * u * u
  u4, u5 = u3 * u, u3 * u2
  return (p0 * (1 - 10 * u3 + 15 * u4 - 6 * u5) + m0 * (u - 6 * u3 + 8 * u4 - 3 * u5)
          + p1 * (10 * u3 - 15 * u4 + 6 * u5) + m1 * (-4 * u3 + 7 * u4 - 3 * u5))


def lateral_profile(sigma: np.ndarray, offset: float, slope: float, out_length: float,
                    return_length: float) -> np.ndarray:
  """d(sigma): 0 before -out_length, up to (offset, slope) at 0, back to 0 at return_length, 0 after."""
  d = np.zeros_like(sigma)
  out = (sigma > -out_length) & (sigma < 0.0)
  d[out] = _hermite((sigma[out] + out_length) / out_length, 0.0, 0.0, offset, slope * out_length)
  back = (sigma >= 0.0) & (sigma < return_length)
  d[back] = _hermite(sigma[back] / return_length, offset, slope * return_length, 0.0, 0.0)
  return d


def perturbed_path(ego, s0: int, first: int, last: int, offset: float, slope: float, out_time: float,
                   return_time: float) -> tuple[np.ndarray, np.ndarray]:
  """The perturbed ego (xy [n, 2], yaw [n]) at simulation steps first..last around step s0 of ``ego`` (an EgoPath).

  The ramps span the arc length the expert drives in ``out_time`` seconds before s0 (from the scene's start at
  most) and in ``return_time`` seconds after it, so the ego is back on the line ``return_time`` seconds after s0."""
  sigma = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ego.xy, axis=0), axis=1))])
  sigma -= sigma[s0]
  n = len(sigma) - 1
  out_length = -sigma[max(0, s0 - int(round(out_time / SIM_DT)))]
  return_length = sigma[min(n, s0 + int(round(return_time / SIM_DT)))]
  xy_e, yaw_e = ego.xy[first:last + 1], ego.yaw[first:last + 1]
  d = lateral_profile(sigma[first:last + 1], offset, slope, max(out_length, 1e-3), max(return_length, 1e-3))
  xy = xy_e + d[:, None] * np.stack([-np.sin(yaw_e), np.cos(yaw_e)], axis=-1)
  moved, logged = np.gradient(xy, axis=0), np.gradient(xy_e, axis=0)  # the heading turns as the path's tangent does
  turn = np.arctan2(moved[:, 1], moved[:, 0]) - np.arctan2(logged[:, 1], logged[:, 0])
  return xy, yaw_e + np.angle(np.exp(1j * turn))


def _acceptable(scene, first: int, last: int, xy: np.ndarray) -> bool:
  steps = np.arange(first, last + 1)
  ego = scene.ego
  if float(ego.speed[first:last + 1].min()) < MIN_SPEED:
    return False
  for i in range(0, len(steps), 5):
    _, lateral = scene.route.project(xy[i], float(ego.route_s[steps[i]]), window=6.0)
    if not RIGHT_EDGE - EDGE_SLACK <= lateral <= CENTRE_LINE - EDGE_SLACK:
      return False
    for track in scene.tracks:
      near = 0.5 * track.size[1] + CLEARANCE
      moved = float(np.linalg.norm(track.xy[steps[i]] - xy[i]))
      if moved < near and moved < float(np.linalg.norm(track.xy[steps[i]] - ego.xy[steps[i]])):
        return False
  return True


def recovery_clips(scene, count: int, rng: np.random.Generator) -> list[Clip]:
  """Up to ``count`` clips of ``scene`` (distinct k0, drawn from ``rng``); fewer where draws are rejected."""
  num_keyframes = scene.steps // KEYFRAME_STEPS + 1
  candidates = np.arange(PAST_KEYFRAMES, num_keyframes - FUTURE_KEYFRAMES)
  if count <= 0 or len(candidates) == 0:
    return []
  chosen = np.sort(rng.choice(candidates, size=min(count, len(candidates)), replace=False))
  clips = []
  for k0 in chosen.tolist():
    keyframes = tuple(range(k0 - PAST_KEYFRAMES, k0 + FUTURE_KEYFRAMES + 1))
    first, last, s0 = keyframes[0] * KEYFRAME_STEPS, keyframes[-1] * KEYFRAME_STEPS, k0 * KEYFRAME_STEPS
    for _ in range(DRAWS):
      side = 1.0 if rng.random() < 0.5 else -1.0
      offset = side * float(rng.uniform(*OFFSET_RANGE))
      heading = (side if rng.random() < AWAY_P else -side) * float(rng.uniform(*HEADING_RANGE))
      out_time, return_time = float(rng.uniform(*OUT_TIME)), float(rng.uniform(*RETURN_TIME))
      xy, yaw = perturbed_path(scene.ego, s0, first, last, offset, float(np.tan(np.radians(heading))), out_time,
                               return_time)
      if _acceptable(scene, first, last, xy):
        rows = (np.asarray(keyframes) - keyframes[0]) * KEYFRAME_STEPS
        clips.append(Clip(keyframe=k0, keyframes=keyframes, xy=xy[rows], yaw=yaw[rows], offset=round(offset, 4),
                          heading=round(heading, 4), return_time=round(return_time, 4)))
        break
  return clips

