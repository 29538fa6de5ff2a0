"""`mvlad train --config FILE --workdir DIR [--config.key=value ...]`: trains, resuming from DIR's latest checkpoint.

When the config's prepared data is missing and data.synth_if_missing is set (configs/tiny.py), the synthetic world is
synthesised, prepared, tokenised and codebooked in the cache folder first (mvlad_jax.train.setup_data), and the run
says so. Multi-host: explicit --coordinator-address/--num-processes/--process-id, or auto-detected on Cloud TPU and
SLURM (mvlad_jax.train.distributed); each process reads its own rows of every global batch.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from mvlad_jax.config import Config, load_config
from mvlad_jax.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--config", required=True, help="config file (configs/*.py)")
  parser.add_argument("--workdir", help="run folder: checkpoints/, metrics.jsonl, tensorboard/ (not with --dry-run)")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")
  parser.add_argument("--dry-run", action="store_true",
                      help="say what the run would do (samples, steps, tokens, parameters, memory, FLOPs, time) "
                           "without training or writing anything; works with no dataset present")
  parser.add_argument("--json", action="store_true", help="with --dry-run: print one JSON object")
  parser.add_argument("--target", default=None,
                      help="with --dry-run: compile for this plan-memory target (cpu, tpu-v5p, tpu-v5e, tpu-v6e) "
                           "instead of the config's own devices")
  parser.add_argument("--devices", type=int, default=None,
                      help="with --dry-run: devices to plan for (default: the config's mesh on this host, or 4)")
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


def train_source(config: Config):
  """The PreparedSource a training run of ``config`` reads: the same selection as make_dataset(train=True), so the
  counts here are the run's (stage, full futures, the stage-2 QA mix of data.max_qa_per_keyframe)."""
  from mvlad_jax.data.pipeline import PreparedSource

  data = config.data
  return PreparedSource(data.prepared_dir, data.train_split, stage=config.train.stage,
                        require_full_future=data.require_full_future, use_qa=data.use_qa,
                        max_qa_per_keyframe=data.max_qa_per_keyframe)


def sample_mix(source) -> dict[str, Any]:
  """Samples by kind: drive keyframes (in stage 2 each carries its Nu-X explanation as reasoning targets), QA
  questions, their share, and what was excluded (and why)."""
  from mvlad_jax.data.sequences import TASK_DRIVE, TASK_QA

  tasks = source.items[:, 0]
  drive, qa = int((tasks == TASK_DRIVE).sum()), int((tasks == TASK_QA).sum())
  return {"drive": drive, "nux": drive if source.stage == 2 else 0, "qa": qa,
          "qa_fraction": round(qa / max(drive + qa, 1), 4), "max_qa_per_keyframe": source.max_qa_per_keyframe,
          "excluded": {k: int(v) for k, v in sorted(source.excluded.items())}}


def train_from_config(config: Config, workdir: str | Path, *, progress: bool = True):
  """One training run of ``config`` in ``workdir`` (resuming when it has checkpoints): `mvlad train` and the demo
  both run this, so a config means one run. Epochs count over the drive keyframes (mvlad_jax.train.loop.total_steps).
  ``config`` must point at usable data (setup_data.ensure_data). Returns the loop's RunResult."""
  from mvlad_jax.data.pipeline import builder_from_config, make_dataset
  from mvlad_jax.train.loop import train

  source = train_source(config)
  dataset = make_dataset(config, config.data.train_split, builder_from_config(config), train=True)
  return train(config, workdir, PipelineBatches(dataset), dataset_size=sample_mix(source)["drive"],
               progress=progress)


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.train.distributed import initialize_from_args
  initialize_from_args(args)  # before anything touches a JAX backend

  from mvlad_jax.data.synth import ensure_data

  config = load_config(args.config, args.config_overrides)
  if not args.dry_run and not args.workdir:
    raise ConfigError("mvlad train: --workdir is required (except with --dry-run)")
  if args.dry_run:
    from mvlad_jax.train.dry_run import main as dry_run
    return dry_run(config, args)
  config = ensure_data(config, quiet=args.no_progress)
  result = train_from_config(config, args.workdir, progress=not args.no_progress)
  metrics = result.last_metrics
  if result.preempted:
    print(f"mvlad train: SIGTERM: saved a checkpoint at step {result.final_step} in {args.workdir} and stopped; "
          "the same command resumes it", flush=True)
    return 0
  summary = f"loss {metrics['loss']:.4f}" if metrics else "nothing to do"
  print(f"mvlad train: step {result.final_step} in {args.workdir} ({summary})")
  return 0
