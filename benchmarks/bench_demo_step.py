"""CPU time per training step of the demo's model (configs/demo.py), with and without images, at two batch sizes.

Process CPU time (time.process_time) is reported beside wall time because the shared machine's wall clock says more
about the other jobs than about this one; on an idle 2-core machine the wall time of a step is at most its CPU time.
The data pipeline runs in threads of this process, so its cost is inside the CPU figure.

  MVLAD_CACHE=/tmp/cache .venv/bin/python benchmarks/bench_demo_step.py [--steps 8] [--batch-sizes 16,64]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from mvlad_jax.config import load_config
from mvlad_jax.data.pipeline import builder_from_config, make_dataset
from mvlad_jax.demo import DEFAULT_CONFIG, variant_config
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.data.synth import ensure_data
from mvlad_jax.train.state import init_train_state
from mvlad_jax.train.step import global_batch, make_train_step


def time_steps(config, steps: int) -> dict[str, float]:
  mesh = make_mesh(config.mesh)
  tx, trainable = make_optimizer(config.train, 100), trainable_filter(config)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                config.mesh.logical_axis_rules, 0)
  step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, 100)
  batches = iter(make_dataset(config, "train", builder_from_config(config), train=True))
  cpu, wall = time.process_time(), time.perf_counter()
  state, metrics = step(state, global_batch(config, mesh, next(batches)))
  jax.block_until_ready(metrics)
  first_cpu, first_wall = time.process_time() - cpu, time.perf_counter() - wall
  cpu, wall = time.process_time(), time.perf_counter()
  for _ in range(steps):
    state, metrics = step(state, global_batch(config, mesh, next(batches)))
    jax.block_until_ready(metrics)
  return {"first_step_cpu_s": first_cpu, "first_step_wall_s": first_wall,
          "cpu_s_per_step": (time.process_time() - cpu) / steps, "wall_s_per_step": (time.perf_counter() - wall) / steps}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--steps", type=int, default=8)
  parser.add_argument("--batch-sizes", default="16,64")
  args = parser.parse_args()
  base = ensure_data(load_config(DEFAULT_CONFIG), quiet=True)
  for stage in (1, 2):
    for variant in ("model", "vision_blind"):
      for batch in (int(b) for b in args.batch_sizes.split(",")):
        config = variant_config(base, variant, stage, 100)
        config = dataclasses.replace(config, train=dataclasses.replace(config.train, global_batch_size=batch))
        result = time_steps(config, args.steps)
        print(f"stage {stage} {variant:12s} batch {batch:3d}: " + ", ".join(f"{k} {v:.3f}" for k, v in result.items()),
              flush=True)


if __name__ == "__main__":
  main()
