"""`mvlad score --predictions P.json --ground-truth G.json --out M.json`: L2 of any planner's predictions.

P.json maps sample_token -> [[x, y] x 6] (null = the planner failed on that sample); G.json maps sample_token ->
{"waypoints": [[x, y] x 6], "valid": [6 ints]}, in the same frame. Only ground-truth samples with all 6 steps valid
count; a counted sample without a usable prediction is a failure (see mvlad_jax.evaluate.planning). M.json holds
num_samples, num_scored, num_failures, failure_rate, num_ignored_predictions and the l2_at_* / l2_cumulative_* values.
"""

from __future__ import annotations

import argparse
import json

from mvlad_jax.evaluate import planning
from mvlad_jax.fileio import atomic_write_json, read_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--predictions", required=True, help="P.json: sample_token -> [[x, y] x 6]")
  parser.add_argument("--ground-truth", required=True, help='G.json: sample_token -> {"waypoints", "valid"}')
  parser.add_argument("--out", required=True, help="M.json to write (atomically)")


def main(args: argparse.Namespace) -> int:
  predictions = planning.parse_predictions(read_json(args.predictions), str(args.predictions))
  ground_truth = planning.parse_ground_truth(read_json(args.ground_truth), str(args.ground_truth))
  metrics = planning.json_safe(planning.score(predictions, ground_truth))
  atomic_write_json(args.out, metrics)
  print(json.dumps(metrics, indent=2))
  return 0
