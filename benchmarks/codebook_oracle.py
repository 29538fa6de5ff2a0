"""The closed-loop ceiling of an action vocabulary: the tracker oracle (the log's future from the driven pose) snapped
to a codebook (mvlad_jax.drive.loop.codebook_plans, `mvlad drive`'s planner codebook_oracle) drives the held-out
synthetic scenes, for codebooks of each mode and size fitted here on the config's train futures as `mvlad codebook
build` fits them (seed 0, 300 iterations, tol 1e-4). No model is trained or loaded: what a perfect planner that can
only speak the codes would score.

Usage: PYTHONPATH=. .venv/bin/python benchmarks/codebook_oracle.py [--config configs/demo.py]
           [--codebooks waypoint:64,waypoint:256,displacement:64,displacement:256] [--scenes 20] [--seconds 19.5]
           [--out FILE.json]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--config", default="configs/demo.py")
  parser.add_argument("--codebooks", default="waypoint:64,waypoint:256,displacement:64,displacement:256",
                      help="comma-separated MODE:NUM_CODES")
  parser.add_argument("--scenes", type=int, default=20)
  parser.add_argument("--seconds", type=float, default=19.5)
  parser.add_argument("--out", default="")
  args = parser.parse_args()

  from mvlad_jax.actions.codebook import Codebook, fit_codebook, trajectory_steps
  from mvlad_jax.config import load_config
  from mvlad_jax.data.synth.setup_data import ensure_data
  from mvlad_jax.demo import full_futures
  from mvlad_jax.drive import infractions, loop, report
  from mvlad_jax.drive.run import world_of
  from mvlad_jax.drive.tracker import TrackerConfig
  from mvlad_jax.drive.world import held_out_scenes, load_scene

  config = ensure_data(load_config(args.config))
  world = world_of(config)
  names = held_out_scenes(world, config.data.eval_split, [], args.scenes)
  scenes = [load_scene(world, name) for name in names]
  futures = full_futures(config.data.prepared_dir, config.data.train_split)
  oracle = loop.log_future_plans(scenes, config.action.num_waypoints)
  results = {}
  for item in ["none"] + args.codebooks.split(","):
    if item == "none":  # the tracker oracle itself
      plan = oracle
    else:
      mode, num_codes = item.split(":")
      fit = fit_codebook(trajectory_steps(futures, mode).reshape(-1, 2), int(num_codes), seed=0, max_iter=300,
                         tol=1e-4)
      plan = loop.codebook_plans(oracle, Codebook(fit.centroids, mode))
    drives = loop.run_closed_loop(scenes, [None] * len(scenes), plan, keyframes=int(round(args.seconds / 0.5)),
                                  past_steps=config.data.past_steps, tracker=TrackerConfig(), needs_images=False,
                                  timings=collections.defaultdict(list))
    overall = report.overall([infractions.evaluate_drive(s, d.xy, d.yaw, d.speed, s.ego.route_s)
                              for s, d in zip(scenes, drives)])
    results[item] = {key: overall[key] for key in ("driving_score", "route_completion", "infractions")}
    print(f"{item}: driving score {overall['driving_score']:.1f}, route completion "
          f"{overall['route_completion']:.1f}, off-road {overall['infractions']['off_road']}", flush=True)
  record = {"config": args.config, "scenes": names, "seconds": args.seconds, "train_futures": int(len(futures)),
            "codebooks": results}
  if args.out:
    from mvlad_jax.fileio import atomic_write_json
    atomic_write_json(args.out, record)


if __name__ == "__main__":
  main()
