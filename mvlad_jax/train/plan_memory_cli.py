"""`mvlad plan-memory --config FILE --devices N [--target cpu|tpu-v5p|tpu-v5e|tpu-v6e] [--json] [--no-cost]`: the command line
of mvlad_jax/train/memory_plan.py (plan)."""

from __future__ import annotations

import argparse
import json

from mvlad_jax.config import load_config
from mvlad_jax.train.memory_plan import HBM_BYTES, TARGETS, format_plan, plan, request_cpu_devices, target_devices


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_config_argument

  add_config_argument(parser, required=True)
  parser.add_argument("--devices", type=int, required=True, help="number of devices (chips) to plan for")
  parser.add_argument("--target", choices=TARGETS, default="cpu", help="what to compile for (default cpu)")
  parser.add_argument("--json", action="store_true", help="end with one JSON line (per_device_bytes, ...)")
  parser.add_argument("--no-cost", action="store_true",
                      help="memory only: skip the FLOPs / step-time estimate (three more compiles of 1-2 layer variants)")


def main(args: argparse.Namespace) -> int:
  request_cpu_devices(args.target, args.devices)
  config = load_config(args.config, args.config_overrides)
  result = plan(config, target_devices(args.target, args.devices), args.target, cost=not args.no_cost)
  result["target"] = args.target
  if args.target in HBM_BYTES:
    result["hbm_bytes"] = HBM_BYTES[args.target]
  print(format_plan(result, args.target))
  if args.json:
    print(json.dumps(result))
  return 0
