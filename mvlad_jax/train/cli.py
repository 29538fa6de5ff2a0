"""`mvlad train --config FILE --workdir DIR [--config.key=value ...]`: trains, resuming from DIR's latest checkpoint.

When the config's prepared data is missing and data.synth_if_missing is set (configs/tiny.py), the synthetic world is
synthesised, prepared, tokenised and codebooked in the cache folder first (mvlad_jax.train.setup_data), and the run
says so. Multi-host: explicit --coordinator-address/--num-processes/--process-id, or auto-detected on Cloud TPU and
SLURM (mvlad_jax.train.distributed); each process reads its own rows of every global batch.
"""

from __future__ import annotations

import argparse
from typing import Any

from mvlad_jax.config import load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--config", required=True, help="config file (configs/*.py)")
  parser.add_argument("--workdir", required=True, help="run folder: checkpoints/, metrics.jsonl, tensorboard/")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")
  from mvlad_jax.train.distributed import add_distributed_arguments
  add_distributed_arguments(parser)


class PipelineBatches:
  """The grain iterator of mvlad_jax.data.pipeline behind the loop's get_state/set_state protocol."""

  def __init__(self, dataset):
    from mvlad_jax.data import pipeline
    self._pipeline = pipeline
    self.iterator = iter(dataset)

  def __next__(self) -> dict[str, Any]:
    return next(self.iterator)

  def get_state(self) -> bytes:
    return self._pipeline.iterator_state(self.iterator)

  def set_state(self, state: bytes) -> None:
    self._pipeline.restore_iterator(self.iterator, state)


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.train.distributed import initialize_from_args
  initialize_from_args(args)  # before anything touches a JAX backend

  from mvlad_jax.data.pipeline import PreparedSource, builder_from_config, make_dataset
  from mvlad_jax.train.loop import train
  from mvlad_jax.train.setup_data import ensure_data

  config = ensure_data(load_config(args.config, args.config_overrides), quiet=args.no_progress)
  data = config.data
  source = PreparedSource(data.prepared_dir, data.train_split, stage=config.train.stage,
                          require_full_future=data.require_full_future, use_qa=data.use_qa)
  dataset = make_dataset(config, data.train_split, builder_from_config(config), train=True)
  result = train(config, args.workdir, PipelineBatches(dataset), dataset_size=len(source),
                 progress=not args.no_progress)
  metrics = result.last_metrics
  if result.preempted:
    print(f"mvlad train: SIGTERM: saved a checkpoint at step {result.final_step} in {args.workdir} and stopped; "
          "the same command resumes it", flush=True)
    return 0
  summary = f"loss {metrics['loss']:.4f}" if metrics else "nothing to do"
  print(f"mvlad train: step {result.final_step} in {args.workdir} ({summary})")
  return 0
