"""The closed loop: every 0.5 s each planner sees the world from the ego's actual pose, plans, and the tracker drives
the plan for 0.5 s; all scenes step together (one decode batch per step).

Per keyframe k (t = 0.5 k s, simulation step 10 k) and scene:
- images: the configured cameras rendered from the ego's pose with the agents and lights of step 10 k
  (world.SceneRenderer; other agents follow their scripted tracks: non-reactive);
- ego state as `mvlad data prepare` computes it (nuscenes.pose_state: backward differences of the keyframe poses),
  over the poses the ego has driven; at k = 0 the ego is at the log's first pose and gets the log's state (the
  prepared keyframe's forward differences); with one driven pose before (k = 1) the acceleration is unknown (NaN:
  masked / "unknown", as in a prepared keyframe with fewer than 3 poses), since the forward difference would read
  the future;
- route (models with data.route_input): data/route.py route_ahead on the world's route.json from the ego's pose;
- past waypoints: the driven keyframe poses of the last data.past_steps keyframes in the current ego frame (invalid
  before the start, as in the log);
- command: VAD's rule (nuscenes.command_of) on the point the expert's log reaches 3 s later, carried over to the ego:
  the route point (expert's arc advance over those 3 s ahead of the ego's own arc, at the expert's lateral offset
  then). At the log's own pose this is the log's command.
Then the plan (ego frame) is tracked for 0.5 s (tracker.track). The loop runs ``keyframes`` steps (default: the
whole log, keyframes - 1); decoding keys are jax.random.fold_in(key(seed), k), so a seed fixes the run.

Planners: a Planner (the model; its vision-blind twin), constant velocity (the last driven 0.5 s step repeated;
at k = 0 the log's speed straight ahead), the tracker oracle (the log's next 6 keyframe positions in the ego's frame,
tracked: what the tracker alone loses) and the expert (the log replayed: the scene's ceiling).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import numpy as np

from mvlad_jax.data.nuscenes import command_of, pose_state
from mvlad_jax.data.route import route_ahead
from mvlad_jax.data.synth import KEYFRAME_STEPS, SIM_DT, yaw_quaternion
from mvlad_jax.drive.tracker import PLAN_DT, EgoKinematics, TrackerConfig, track
from mvlad_jax.planner import EgoState, to_ego_frame

COMMAND_HORIZON_STEPS = 6 * KEYFRAME_STEPS  # the log's command looks 3 s ahead (its last future waypoint)


@dataclasses.dataclass
class Drive:
  """One planner's drive through one scene: the path at simulation resolution and the plan of each keyframe."""

  xy: np.ndarray  # float64 [S + 1, 2] local frame
  yaw: np.ndarray  # [S + 1]
  speed: np.ndarray  # [S + 1]
  plans: list[np.ndarray]  # per keyframe, ego-frame waypoints [N, 2]


@dataclasses.dataclass
class Observation:
  """What a planner gets at one keyframe for each scene."""

  images: list[Optional[dict[str, np.ndarray]]]
  ego: list[EgoState]
  command: list[int]
  rng_index: int  # the keyframe k (simulation step 10 k)
  xy: np.ndarray  # float64 [b, 2]: the egos' poses (scene-local frame), for planners that read the world (oracle)
  yaw: np.ndarray  # [b]


def ego_state(poses_xy: np.ndarray, poses_yaw: np.ndarray, past_steps: int, log_xy=None, log_yaw=None) -> EgoState:
  """The EgoState at the last of the driven keyframe poses [k + 1, 2] / [k + 1] (see the module docstring)."""
  from pyquaternion import Quaternion

  k = len(poses_xy) - 1
  # At the log's first pose (k = 0) the state is the log's own (forward differences over its poses).
  source = zip(log_xy, log_yaw) if k == 0 else zip(poses_xy, poses_yaw)
  poses = [(np.array([*xy, 0.0]), Quaternion(yaw_quaternion(float(y)))) for xy, y in source]
  state, _ = pose_state(poses, np.arange(len(poses)) * PLAN_DT, k)
  past_idx = np.arange(k - past_steps, k)
  valid = (past_idx >= 0).astype(np.int32)
  past_poses = np.stack([np.append(poses_xy[max(j, 0)], poses_yaw[max(j, 0)]) for j in past_idx])
  ego = EgoState.from_poses(past_poses, np.append(poses_xy[k], poses_yaw[k]), *state, past_valid=valid)
  return dataclasses.replace(ego, past_waypoints=np.where(valid[:, None] > 0, ego.past_waypoints, 0.0))


def with_route(ego: EgoState, route: Optional[np.ndarray], xy: np.ndarray, yaw: float) -> EgoState:
  """``ego`` with the route points ahead of the pose (xy, yaw) on the polyline ``route`` (unchanged when None)."""
  if route is None:
    return ego
  points, valid = route_ahead(route, xy, yaw)
  return dataclasses.replace(ego, route_points=points, route_valid=valid)


def route_command(scene, step: int, ego_xy: np.ndarray, ego_yaw: float, ego_s: float) -> int:
  """The navigation command at simulation step ``step`` for an ego at (xy, yaw, route arc s)."""
  log = scene.ego
  ahead = min(step + COMMAND_HORIZON_STEPS, len(log.xy) - 1)
  advance = float(log.route_s[ahead] - log.route_s[step])
  _, lateral = scene.route.project(log.xy[ahead], float(log.route_s[ahead]), window=6.0)
  local = to_ego_frame(scene.route.point(ego_s + advance, lateral), ego_xy, ego_yaw)[None]
  return command_of(local, np.ones(1, np.int32)) if ahead > step else 2


def constant_velocity_plans(obs: Observation, num_waypoints: int) -> np.ndarray:
  """[b, N, 2]: the last driven step (the newest valid past waypoint to the origin) repeated; without a driven past
  the ego's speed straight ahead (an unknown speed: standing still)."""
  k = np.arange(1, num_waypoints + 1, dtype=np.float64)[:, None]
  return np.stack([k * (-np.asarray(ego.past_waypoints[-1], np.float64) if np.asarray(ego.past_valid)[-1] > 0
                        else np.array([ego.speed * PLAN_DT if np.isfinite(ego.speed) else 0.0, 0.0]))
                   for ego in obs.ego])


def log_future_plans(scenes: list, num_waypoints: int) -> Callable[[Observation], np.ndarray]:
  """The tracker's oracle: the expert's logged positions at the next ``num_waypoints`` keyframes, in the ego's
  current frame (absolute targets, so a drift is steered back; beyond the log's end its last 0.05 s step goes on).
  A feasible plan by construction: the drive it gets is what the tracker alone loses against the log replay."""

  def plan(obs: Observation) -> np.ndarray:
    step = obs.rng_index * KEYFRAME_STEPS
    plans = []
    for scene, xy, yaw in zip(scenes, obs.xy, obs.yaw):
      log = scene.ego.xy
      want = step + KEYFRAME_STEPS * np.arange(1, num_waypoints + 1)
      last = len(log) - 1
      future = log[np.minimum(want, last)] + np.maximum(want - last, 0)[:, None] * (log[last] - log[last - 1])
      plans.append(to_ego_frame(future, xy, yaw))
    return np.stack(plans)

  return plan


def codebook_plans(plan_fn: Callable[[Observation], np.ndarray], codebook) -> Callable[[Observation], np.ndarray]:
  """``plan_fn``'s plans snapped to an action codebook (encoded and decoded: the nearest plan the model's action
  tokens can say). Over log_future_plans it is the codebook's oracle: the closed-loop score of the action vocabulary
  itself, the ceiling of any planner that speaks it."""
  from mvlad_jax.actions.codebook import decode_trajectory, encode_trajectory

  def plan(obs: Observation) -> np.ndarray:
    plans = np.asarray(plan_fn(obs), np.float32)
    return np.asarray(decode_trajectory(codebook, encode_trajectory(codebook, plans)), np.float64)

  return plan


def model_plans(planner, seed: int, timings: dict) -> Callable[[Observation], np.ndarray]:
  """A plan function over a Planner: builds training's samples from the observation, decodes plan-only."""
  import jax

  def plan(obs: Observation) -> np.ndarray:
    start = time.perf_counter()
    samples = [planner.sample(images, ego, command) for images, ego, command in zip(obs.images, obs.ego, obs.command)]
    timings["build"].append(time.perf_counter() - start)
    key = jax.random.fold_in(jax.random.key(seed), obs.rng_index)
    result = planner.plan_samples(samples, rng=key)
    timings["decode"].append(result.seconds)
    return np.asarray(result.waypoints, np.float64)

  return plan


def run_closed_loop(scenes: list, renderers: list, plan_fn: Callable[[Observation], np.ndarray], *, keyframes: int,
                    past_steps: int, tracker: TrackerConfig, needs_images: bool, timings: dict,
                    routes: Optional[list] = None) -> list[Drive]:
  """Drives every scene for ``keyframes`` planning steps with ``plan_fn``; all scenes step together. ``routes``:
  per scene its route polyline [n, 2] (local frame), given to the planners as route points ahead; None: none."""
  b = len(scenes)
  start_xy = np.stack([s.ego.xy[0] for s in scenes])
  state = EgoKinematics.make(start_xy, [s.ego.yaw[0] for s in scenes], [s.ego.speed[0] for s in scenes])
  path = [state]
  plans: list[list[np.ndarray]] = [[] for _ in range(b)]
  arcs = np.array([s.ego.route_s[0] for s in scenes])
  for k in range(keyframes):
    step = k * KEYFRAME_STEPS
    keyframe_states = path[::KEYFRAME_STEPS]
    tick = time.perf_counter()
    images = [renderers[i].images(step, state.xy[i], float(state.yaw[i])) if needs_images else None
              for i in range(b)]
    timings["render"].append(time.perf_counter() - tick)
    tick = time.perf_counter()
    egos, cmds = [], []
    for i, scene in enumerate(scenes):
      xy = np.stack([s.xy[i] for s in keyframe_states])
      yaw = np.array([s.yaw[i] for s in keyframe_states])
      ego = ego_state(xy, yaw, past_steps, scene.ego.xy[::KEYFRAME_STEPS], scene.ego.yaw[::KEYFRAME_STEPS])
      egos.append(with_route(ego, None if routes is None else routes[i], state.xy[i], float(state.yaw[i])))
      arcs[i], _ = scene.route.project(state.xy[i], arcs[i], window=8.0)
      cmds.append(route_command(scene, step, state.xy[i], float(state.yaw[i]), float(arcs[i])))
    timings["state"].append(time.perf_counter() - tick)
    plan = plan_fn(Observation(images=images, ego=egos, command=cmds, rng_index=k, xy=state.xy.copy(),
                               yaw=state.yaw.copy()))
    tick = time.perf_counter()
    for i in range(b):
      plans[i].append(np.asarray(plan[i], np.float64))
    moved = track(state, plan, KEYFRAME_STEPS * SIM_DT, tracker)
    timings["track"].append(time.perf_counter() - tick)
    path += moved
    state = moved[-1]
  return [Drive(xy=np.stack([s.xy[i] for s in path]), yaw=np.array([s.yaw[i] for s in path]),
                speed=np.array([s.speed[i] for s in path]), plans=plans[i]) for i in range(b)]


def expert_drive(scene, keyframes: int) -> Drive:
  """The log replayed for ``keyframes`` planning steps, to be scored; it plans nothing (``plans`` is empty)."""
  log, end = scene.ego, keyframes * KEYFRAME_STEPS
  return Drive(xy=log.xy[:end + 1].copy(), yaw=log.yaw[:end + 1].copy(), speed=log.speed[:end + 1].copy(), plans=[])
