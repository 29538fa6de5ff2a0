"""`mvlad demo --out DIR [--quick] [--config FILE[:VARIANT]]`: the command line of mvlad_jax/demo.py (run_demo)."""

from __future__ import annotations

import argparse
import dataclasses

from mvlad_jax.cli import add_config_argument, add_progress_argument
from mvlad_jax.config import apply_overrides, load_config
from mvlad_jax.demo import DEFAULT_CONFIG, QUICK, QUICK_SCENES, DemoSettings, run_demo
from mvlad_jax.errors import ConfigError
from mvlad_jax.fileio import add_force_argument, check_output, mark_output


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--out", required=True, help="output folder (replaced atomically when the demo completes)")
  add_config_argument(parser, default=str(DEFAULT_CONFIG), missing="default: configs/demo.py")
  parser.add_argument("--quick", action="store_true", help="a few steps and scenes: checks the plumbing only")
  parser.add_argument("--stage1-steps", type=int, default=None, help="override the stage-1 step count")
  parser.add_argument("--stage2-steps", type=int, default=None, help="override the stage-2 step count")
  add_progress_argument(parser)
  add_force_argument(parser)


def settings_from_args(args: argparse.Namespace) -> DemoSettings:
  settings = QUICK if args.quick else DemoSettings()
  for name in ("stage1_steps", "stage2_steps"):
    value = getattr(args, name)
    if value is not None:
      if value < 1:
        raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
      settings = dataclasses.replace(settings, **{name: value})
  return settings


def main(args: argparse.Namespace) -> int:
  check_output(args.out, "demo", inputs=(args.config,), force=args.force)
  config = load_config(args.config)
  if args.quick:  # before the overrides, which may set it
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, synth_scenes=QUICK_SCENES))
  config = apply_overrides(config, args.config_overrides)
  settings = settings_from_args(args)
  run_demo(args.out, config, settings, progress=not args.no_progress)
  mark_output(args.out, "demo")
  return 0
