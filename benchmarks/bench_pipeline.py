"""Samples/s of the grain pipeline with images decoded (0 and 2 workers) against the tiny training step.

Writes a nuScenes-format dataset with camera JPEGs of the given size (tests/helpers/nuscenes.py), prepares it,
then times batches of configs/tiny.py's shapes. The tiny train step is timed in the same process on the same batches,
so the ratio is what counts (absolute times on a shared CPU are noise).

  .venv/bin/python benchmarks/bench_pipeline.py --image-width 200 --image-height 113   # the synthetic world's size
  .venv/bin/python benchmarks/bench_pipeline.py --image-width 1600 --image-height 900  # real nuScenes cameras
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests.helpers


class NearestCentroid:
  def __init__(self, num_codes: int):
    self.centroids = np.random.default_rng(0).uniform([-2, -10], [40, 10], (num_codes, 2))

  def __call__(self, waypoints):
    return np.argmin(((waypoints[..., None, :] - self.centroids) ** 2).sum(-1), axis=-1)  # [..., T]


def time_pipeline(config, builder, workers: int, batches: int) -> float:
  from mvlad_jax.data.pipeline import make_dataset

  config = dataclasses.replace(config, data=dataclasses.replace(config.data, num_workers=workers))
  iterator = iter(make_dataset(config, "train", builder, train=True))
  next(iterator)  # worker start-up and the first batch are not throughput
  start = time.perf_counter()
  for _ in range(batches):
    next(iterator)
  elapsed = time.perf_counter() - start
  if hasattr(iterator, "close"):
    iterator.close()
  return batches * config.train.global_batch_size / elapsed


def time_train_step(config, builder, steps: int) -> float:
  import jax

  from mvlad_jax.data.pipeline import make_dataset
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import init_train_state
  from mvlad_jax.train.step import global_batch, make_train_step

  mesh = make_mesh(config.mesh)
  tx = make_optimizer(config.train, 1000)
  trainable = trainable_filter(config)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                config.mesh.logical_axis_rules, 0)
  step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, 1000)
  batch = next(iter(make_dataset(config, "train", builder, train=True)))
  arrays = global_batch(config, mesh, batch)
  state, metrics = step(state, arrays)  # compile
  jax.block_until_ready(metrics)
  start = time.perf_counter()
  for _ in range(steps):
    state, metrics = step(state, global_batch(config, mesh, batch))
  jax.block_until_ready(metrics)
  return steps * config.train.global_batch_size / (time.perf_counter() - start)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--image-width", type=int, default=200)
  parser.add_argument("--image-height", type=int, default=113)
  parser.add_argument("--scenes", type=int, default=4)
  parser.add_argument("--batches", type=int, default=8)
  parser.add_argument("--train-steps", type=int, default=5)
  parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
  args = parser.parse_args()

  from absl import flags
  flags.FLAGS.mark_as_parsed()
  from tests.helpers.tokenizer import tokenizer_corpus
  from mvlad_jax.config import load_config
  from mvlad_jax.data.prepare import prepare
  from mvlad_jax.data.sequences import SequenceBuilder
  from mvlad_jax.layout import SequenceLayout
  from mvlad_jax.data.tokenizer import load_tokenizer, train_tokenizer
  from tests.helpers.nuscenes import driving_scene, write_nuscenes

  work = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
  scenes = [driving_scene(f"scene-{n:04d}", 20, n * 100_000_000, 3.0 + n, 0.05 * n) for n in range(1, args.scenes + 1)]
  root = write_nuscenes(work / "nus", "v1.0-bench", scenes, {"train": [s.name for s in scenes]},
                        image_size=(args.image_width, args.image_height))
  prepare(root, "v1.0-bench", "train", work / "prepared")
  config = load_config(REPO / "configs" / "tiny.py")
  config = dataclasses.replace(config, data=dataclasses.replace(config.data, prepared_dir=str(work / "prepared")))
  tokenizer = load_tokenizer(train_tokenizer(tokenizer_corpus(), 512, work / "tokenizer"), config.model)
  builder = SequenceBuilder(tokenizer, SequenceLayout.from_config(config), NearestCentroid(config.action.num_codes))
  print(f"images {args.image_width}x{args.image_height} -> {config.data.image_size}, 6 cameras, "
        f"batch {config.train.global_batch_size}")
  for workers in args.workers:
    rate = time_pipeline(config, builder, workers, args.batches)
    print(f"pipeline, {workers} workers: {rate:.1f} samples/s")
  if args.train_steps:
    print(f"tiny train step (stage {config.train.stage}): {time_train_step(config, builder, args.train_steps):.1f} "
          f"samples/s")


if __name__ == "__main__":
  main()
