"""Evaluation-side costs on the CPU: batch decoding latency/throughput against batch size, and the metric code.

1. The tiny stage-2 MVLAD (configs/tiny.py:stage2: 6 cameras at 64 px = 96 vision tokens, 112 + 6 + 32 token region,
   random weights) decoded by mvlad_jax.evaluate.decoding.BatchDecoder: time-to-trajectory (plan-only decode) and
   time-to-full-output (actions + explanation), median over repeats after a compile pass, and samples/s, for each
   batch size. Both decodes of one batch size run interleaved in the same process.
2. Metric code on real data when ../shared/data is there: `score` on Agent-Driver's 6,019 predictions against the
   81 mini-val keyframes, and the ST-P3 box collision check on the 69 with a full future (samples/s).

Usage: .venv/bin/python benchmarks/bench_evaluate.py [--batch-sizes 1,4,16] [--repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np
from flax import nnx

REPO = Path(__file__).resolve().parents[1]


def random_batch(config, batch_size: int, rng: np.random.Generator) -> dict:
  instruction, actions, reasoning = config.data.max_instruction_tokens, config.action.num_waypoints, \
      config.data.max_reasoning_tokens
  length = instruction + actions + reasoning
  token_ids = rng.integers(7, config.model.vocab_size, (batch_size, length)).astype(np.int32)
  attention_mask = np.ones((batch_size, length), bool)
  attention_mask[:, instruction - 12:instruction] = False  # instruction padding
  action_mask = np.zeros((batch_size, length), bool)
  action_mask[:, instruction:instruction + actions] = True
  reasoning_mask = np.zeros((batch_size, length), bool)
  reasoning_mask[:, instruction + actions:] = True
  size = config.vision.image_size
  images = rng.integers(0, 256, (batch_size, len(config.vision.cameras), size, size, 3)).astype(np.uint8)
  return {"token_ids": token_ids, "attention_mask": attention_mask, "action_mask": action_mask,
          "reasoning_mask": reasoning_mask, "images": images}


def bench_decoding(batch_sizes: list[int], repeats: int) -> None:
  from mvlad_jax.config import MeshConfig, load_config
  from mvlad_jax.evaluate.decoding import BatchDecoder
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import make_mesh

  config = load_config(f"{REPO / 'configs' / 'tiny.py'}:stage2")
  model = MVLAD(config, rngs=nnx.Rngs(0))
  mesh = make_mesh(MeshConfig(shape=(1, 1, 1)), jax.devices()[:1])
  rng = np.random.default_rng(0)
  print(f"decode: {config.name}, policy {config.decode.policy}, {config.decode.steps} steps, "
        f"{jax.devices()[0].platform}")
  print("| batch | time-to-trajectory (median) | time-to-full-output (median) | plan / full | "
        "samples/s (full) | steps to trajectory / total |")
  print("| --- | --- | --- | --- | --- | --- |")
  for batch_size in batch_sizes:
    sized = dataclasses.replace(config, decode=dataclasses.replace(config.decode, batch_size=batch_size))
    decoder = BatchDecoder(sized, model, mesh)
    batch = random_batch(config, batch_size, rng)
    key = jax.random.key(0)
    decoder(batch, key, plan_only=True)  # compile
    decoder(batch, key, plan_only=False)
    plan_times, full_times = [], []
    for _ in range(repeats):
      plan = decoder(batch, key, plan_only=True)
      full = decoder(batch, key, plan_only=False)
      plan_times.append(plan.seconds)
      full_times.append(full.seconds)
    plan_s, full_s = statistics.median(plan_times), statistics.median(full_times)
    steps = f"{full.output['steps_to_trajectory'].mean():.1f} / {full.output['total_steps'].mean():.1f}"
    print(f"| {batch_size} | {plan_s * 1e3:.1f} ms | {full_s * 1e3:.1f} ms | {plan_s / full_s:.2f}x | "
          f"{batch_size / full_s:.1f} | {steps} |")


def bench_metrics(shared: Path) -> None:
  sys.path.insert(0, str(REPO))
  from tests.helpers import nuscenes_gt  # the tests' GT builder from the raw poses and boxes

  from mvlad_jax.evaluate import collision, planning

  samples = nuscenes_gt.mini_val_future(shared)
  predictions = nuscenes_gt.agent_driver_predictions(shared)
  ground_truth = {t: {"waypoints": s["waypoints"], "valid": s["valid"]} for t, s in samples.items()}
  start = time.perf_counter()
  metrics = planning.score(predictions, ground_truth)
  score_s = time.perf_counter() - start
  full = [t for t, s in samples.items() if s["valid"].all()]
  start = time.perf_counter()
  rates = collision.collision_metrics([predictions[t] for t in full], [samples[t]["waypoints"] for t in full],
                                      [samples[t]["agent_boxes"] for t in full], initial_heading=np.pi / 2)
  collision_s = time.perf_counter() - start
  print(f"score: {len(predictions)} predictions x {len(ground_truth)} GT in {score_s * 1e3:.1f} ms; cumulative L2 "
        f"{metrics['l2_cumulative_1s']:.2f} / {metrics['l2_cumulative_2s']:.2f} / {metrics['l2_cumulative_3s']:.2f} m")
  print(f"collision: {len(full)} samples x 6 steps (pred + GT) in {collision_s * 1e3:.1f} ms "
        f"({len(full) / collision_s:.0f} samples/s); Agent-Driver collision_cumulative_3s "
        f"{rates['collision_cumulative_3s']:.4f}, GT collision rate {rates['gt_collision_rate']:.4f}")


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch-sizes", default="1,4,16")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--shared", default=str(REPO.parent / "shared" / "data"))
  args = parser.parse_args()
  bench_decoding([int(b) for b in args.batch_sizes.split(",")], args.repeats)
  if Path(args.shared).is_dir():
    bench_metrics(Path(args.shared))


if __name__ == "__main__":
  main()
