"""Simulator cost: one closed-loop step for a batch of scenes against one open-loop evaluation batch of the same size.

- closed-loop step (mvlad_jax.drive.loop.run_closed_loop, one keyframe): render the configured cameras of every scene
  from the ego's pose (through the world's JPEG encoding), ego state + command, build the samples
  (Planner.sample), plan-only decode (BatchDecoder), track 0.5 s;
- open-loop evaluation batch (what `mvlad evaluate` does per batch): the pipeline's SampleTransform on the same
  number of val keyframes (JPEG decode + resize from disk, sequence build), then the full decode evaluation runs
  (and, as a second peer, the plan-only decode).
Both use the same loaded model and run interleaved (benchmarks/timing.py best-of), after a compile pass.

Usage: .venv/bin/python benchmarks/bench_closed_loop.py --checkpoint DEMO/runs/model/stage2 [--scenes 20]
       [--repeats 5] [--config configs/demo.py] [--config.x=y ...]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--checkpoint", required=True)
  parser.add_argument("--config", default=str(REPO / "configs" / "demo.py"))
  parser.add_argument("--scenes", type=int, default=20)
  parser.add_argument("--repeats", type=int, default=5)
  args, overrides = parser.parse_known_args()
  overrides = [o[len("--config."):] for o in overrides if o.startswith("--config.")]

  from timing import best_times

  from mvlad_jax.config import load_config
  from mvlad_jax.data.pipeline import PreparedSource, SampleTransform
  from mvlad_jax.drive import loop
  from mvlad_jax.drive.run import world_of
  from mvlad_jax.drive.tracker import TrackerConfig
  from mvlad_jax.drive.world import SceneRenderer, load_scene
  from mvlad_jax.planner import Planner
  from mvlad_jax.data.synth import ensure_data

  config = ensure_data(load_config(args.config, ["train.stage=2", *overrides]), quiet=True)
  planner = Planner.from_checkpoint(args.checkpoint, config)
  world = world_of(config)
  names = world.splits[config.data.eval_split][:args.scenes]
  scenes = [load_scene(world, name) for name in names]
  renderers = [SceneRenderer(world, scene, tuple(config.vision.cameras)) for scene in scenes]
  timings = collections.defaultdict(list)
  plan_fn = loop.model_plans(planner, 0, timings)

  def closed_step():
    for renderer in renderers:
      renderer._cuboids = {}  # every step draws a new world state: no cached cuboids
    return loop.run_closed_loop(scenes, renderers, plan_fn, keyframes=1, past_steps=config.data.past_steps,
                                tracker=TrackerConfig(), needs_images=True, timings=timings)

  source = PreparedSource(config.data.prepared_dir, config.data.eval_split, stage=config.train.stage,
                          require_full_future=False, use_qa=False)
  source.encode_actions(planner.builder.encode_actions)
  transform = SampleTransform(planner.builder, source.store.info["nuscenes_root"], tuple(config.vision.cameras),
                              config.data.image_size, True)
  rows = np.linspace(0, len(source) - 1, len(scenes)).round().astype(int)

  def open_batch(plan_only: bool):
    import jax
    samples = [transform.map(source[int(r)]) for r in rows]
    batch = {key: np.stack([s[key] for s in samples]) for key in samples[0]}
    return planner.decoder(batch, jax.random.key(0), plan_only=plan_only)

  best, _ = best_times({"closed_loop_step": closed_step, "open_loop_batch_full": lambda: open_batch(False),
                        "open_loop_batch_plan_only": lambda: open_batch(True)}, args.repeats)
  phases = {phase: float(np.min(values)) for phase, values in timings.items()}
  print(f"batch {len(scenes)} scenes, cameras {', '.join(config.vision.cameras)}, {config.decode.steps} decode "
        f"steps, load average {os.getloadavg()[0]:.1f}")
  print("| measurement | best of %d (s) | closed / this |" % args.repeats)
  print("| --- | --- | --- |")
  for name, seconds in best.items():
    print(f"| {name} | {seconds:.3f} | {best['closed_loop_step'] / seconds:.2f} |")
  print("closed-loop step phases (best, s): " + ", ".join(f"{k} {v:.3f}" for k, v in phases.items()))


if __name__ == "__main__":
  main()
