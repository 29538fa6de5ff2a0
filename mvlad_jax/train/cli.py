"""`mvlad train --config FILE --workdir DIR [--config.key=value ...]`: trains, resuming from DIR's latest checkpoint.

When the config's prepared data is missing and data.synth_if_missing is set (configs/tiny.py), the synthetic world is
synthesised, prepared, tokenised and codebooked in the cache folder first (mvlad_jax.data.synth.setup_data), and the run
says so. Multi-host: explicit --coordinator-address/--num-processes/--process-id, or auto-detected on Cloud TPU and
SLURM (mvlad_jax.train.distributed); each process reads its own rows of every global batch.
"""

from __future__ import annotations

import argparse

from mvlad_jax.config import load_config
from mvlad_jax.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_config_argument, add_progress_argument

  add_config_argument(parser, required=True)
  parser.add_argument("--workdir", help="run folder: checkpoints/, metrics.jsonl, tensorboard/ (not with --dry-run)")
  add_progress_argument(parser)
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


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.train.distributed import initialize_from_args
  initialize_from_args(args)  # before anything touches a JAX backend

  from mvlad_jax.data.synth import ensure_data
  from mvlad_jax.train.loop import train_from_config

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
