"""Why a model drifts off the road in closed loop, in numbers: the same model planned along the log (open loop, the
observation at the log's own pose) and driven in closed loop (mvlad_jax.drive.loop) on the same held-out scenes.

Reported per mode, over all keyframes of all scenes:
- the ego's heading error and lateral offset against the route (closed loop) next to the log's own (what training
  saw: the model never sees an ego off the expert's line);
- the plan's initial heading (its first waypoint's bearing in the ego frame) and how it answers the ego's heading
  error: the least-squares slope of initial heading on heading error over keyframes with |error| <= 20 degrees
  (-1 would steer the whole error back within the first 0.5 s, 0 ignores it);
- the plan's L2 at 3 s to the log's future from the ego's pose (closed loop: includes the correction needed);
- the action codebook's code nearest to driving straight ahead for 0.5 s at a few speeds (its lateral bias is
  what re-planning every 0.5 s integrates when the plan never corrects).

Usage: PYTHONPATH=. .venv/bin/python benchmarks/closed_loop_drift.py --checkpoint CK [--scenes 20] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

MAX_ERROR_DEG = 20.0


def _wrap(a):
  return np.angle(np.exp(1j * np.asarray(a, np.float64)))


def _frame(points, xy, yaw):
  c, s = np.cos(yaw), np.sin(yaw)
  rel = np.asarray(points, np.float64) - xy
  return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)


def rows_of(scene, xy, yaw, plans, arcs):
  """Per keyframe k: heading error, lateral offset (route), the log's own, plan bearing, L2@3s to the log future."""
  log = scene.ego
  out = []
  for k, plan in enumerate(plans):
    i = 10 * k
    _, lateral = scene.route.project(xy[i], arcs[i], window=8.0)
    _, log_lateral = scene.route.project(log.xy[i], float(log.route_s[i]), window=8.0)
    error = _wrap(yaw[i] - scene.route.heading_at(arcs[i]))
    log_error = _wrap(log.yaw[i] - scene.route.heading_at(float(log.route_s[i])))
    truth = _frame(log.xy[min(i + 60, len(log.xy) - 1)], xy[i], yaw[i])
    out.append([error, lateral, log_error, log_lateral, np.arctan2(plan[0, 1], max(plan[0, 0], 1e-3)),
                float(np.linalg.norm(plan[-1] - truth)), float(np.hypot(*plan[0]) >= 1.0)])
  return out


def summary(rows: np.ndarray) -> dict:
  error, lateral, log_error, log_lateral, bearing, l2, moving = rows.T
  deg = np.degrees
  small = (np.abs(deg(error)) <= MAX_ERROR_DEG) & (moving > 0)
  slope = float(np.polyfit(error[small], bearing[small], 1)[0]) if small.sum() > 2 else None
  offset = np.abs(lateral - log_lateral)
  return {"keyframes": int(len(rows)),
          "heading_error_deg_p50_p90": [float(np.percentile(np.abs(deg(error)), q)) for q in (50, 90)],
          "log_heading_error_deg_p50_p90": [float(np.percentile(np.abs(deg(log_error)), q)) for q in (50, 90)],
          "lateral_offset_from_log_m_p50_p90": [float(np.percentile(offset, q)) for q in (50, 90)],
          "share_offset_over_1m": float(np.mean(offset > 1.0)),
          "plan_bearing_deg_mean_moving": float(deg(bearing[moving > 0]).mean()),
          "bearing_vs_heading_error_slope": slope, "slope_keyframes": int(small.sum()),
          "l2_3s_to_log_future_m": float(l2.mean())}


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--checkpoint", required=True)
  parser.add_argument("--scenes", type=int, default=20)
  parser.add_argument("--out", default="")
  args = parser.parse_args()

  from mvlad_jax.drive import infractions, loop
  from mvlad_jax.drive.run import world_of
  from mvlad_jax.drive.tracker import TrackerConfig
  from mvlad_jax.drive.world import SceneRenderer, held_out_scenes, load_scene
  from mvlad_jax.planner import Planner, stored_config
  from mvlad_jax.data.synth import ensure_data

  config = ensure_data(stored_config(Path(args.checkpoint)), quiet=True)
  world = world_of(config)
  names = held_out_scenes(world, config.data.eval_split, [], args.scenes)
  scenes = [load_scene(world, name) for name in names]
  planner = Planner.from_checkpoint(args.checkpoint, config)
  renderers = [SceneRenderer(world, s, tuple(config.vision.cameras)) if planner.uses_images else None
               for s in scenes]
  plan = loop.model_plans(planner, 0, collections.defaultdict(list))
  keyframes = min(world.keyframes[n] for n in names) - 1
  past = config.data.past_steps

  # Open loop: every observation at the log's own pose.
  routes = [world.route(n) for n in names] if config.data.route_input else None  # data.route_input models
  open_plans = [[] for _ in scenes]
  for k in range(keyframes):
    step = 10 * k
    logs = [s.ego for s in scenes]
    obs = loop.Observation(
        images=[r.images(step, log.xy[step], float(log.yaw[step])) if r else None for r, log in zip(renderers, logs)],
        ego=[loop.with_route(loop.ego_state(log.xy[:step + 1:10], log.yaw[:step + 1:10], past, log.xy[::10],
                                            log.yaw[::10]), None if routes is None else routes[i], log.xy[step],
                             float(log.yaw[step]))
             for i, log in enumerate(logs)],
        command=[loop.route_command(s, step, s.ego.xy[step], float(s.ego.yaw[step]), float(s.ego.route_s[step]))
                 for s in scenes],
        rng_index=k, xy=np.stack([log.xy[step] for log in logs]), yaw=np.array([log.yaw[step] for log in logs]))
    for i, p in enumerate(plan(obs)):
      open_plans[i].append(p)
  open_rows = np.array([r for s, p in zip(scenes, open_plans)
                        for r in rows_of(s, s.ego.xy, s.ego.yaw, p, s.ego.route_s)])
  drives = loop.run_closed_loop(scenes, renderers, plan, keyframes=keyframes, past_steps=past,
                                tracker=TrackerConfig(), needs_images=planner.uses_images,
                                timings=collections.defaultdict(list), routes=routes)
  closed_rows = np.array([r for s, d in zip(scenes, drives) for r in rows_of(
      s, d.xy, d.yaw, d.plans, infractions.route_arcs(s.route, d.xy, float(s.ego.route_s[0])))])

  codebook = planner.codebook
  centroids = np.asarray(codebook.centroids, np.float64)
  straight = {}
  for speed in (3.0, 5.0, 7.0, 9.0, 11.0, 13.0):
    j = int(np.argmin(np.sum((centroids - [0.5 * speed, 0.0]) ** 2, axis=1)))
    straight[f"{speed:g}"] = {"code": centroids[j].round(3).tolist(),
                              "bearing_deg": float(np.degrees(np.arctan2(centroids[j, 1], centroids[j, 0])))}
  result = {"checkpoint": args.checkpoint, "scenes": names, "keyframes_per_scene": keyframes,
            "codebook": {"codes": int(len(centroids)), "mode": codebook.mode, "nearest_straight_code_0.5s": straight},
            "open_loop_on_log": summary(open_rows), "closed_loop": summary(closed_rows)}
  if args.out:
    from mvlad_jax.fileio import atomic_write_json
    atomic_write_json(Path(args.out), result)
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
