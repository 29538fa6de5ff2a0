"""`mvlad score --predictions P.json --ground-truth G.json --out M.json`: L2 of any planner's predictions.

P.json maps sample_token -> [[x, y] x 6] (null = the planner failed on that sample); G.json maps sample_token ->
{"waypoints": [[x, y] x 6], "valid": [6 ints]}, in the same frame. Only ground-truth samples with all 6 steps valid
count; a counted sample without a usable prediction is a failure (see mvlad_jax.evaluate.planning). M.json holds
num_samples, num_scored, num_failures, failure_rate, num_ignored_predictions and the l2_at_* / l2_cumulative_* values.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from mvlad_jax.errors import DataError
from mvlad_jax.evaluate import planning
from mvlad_jax.fileio import add_force_argument, atomic_write_json, check_output, mark_output, read_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--predictions", required=True, help="P.json: sample_token -> [[x, y] x 6]")
  parser.add_argument("--ground-truth", required=True, help='G.json: sample_token -> {"waypoints", "valid"}')
  parser.add_argument("--out", required=True, help="M.json to write (atomically)")
  add_force_argument(parser)


def main(args: argparse.Namespace) -> int:
  check_output(args.out, "score", inputs=(args.predictions, args.ground_truth), force=args.force, kind="file")
  predictions = planning.parse_predictions(read_json(args.predictions, "predictions file", unique_keys=True),
                                          str(args.predictions))
  ground_truth = planning.parse_ground_truth(read_json(args.ground_truth, "ground-truth file", unique_keys=True),
                                            str(args.ground_truth))
  for token, prediction in predictions.items():
    if prediction is not None and not np.all(np.isfinite(prediction)):
      raise DataError(f"{args.predictions}: sample_token {token}: waypoints not all finite (write null for a "
                      "sample the planner failed on)")
  counted = {token for token, entry in ground_truth.items() if entry["valid"].all()}
  if not counted:
    raise DataError(f"{args.ground_truth}: no sample with all {planning.NUM_FUTURE_STEPS} future steps valid "
                    f"({len(ground_truth)} samples): nothing to score")
  if not counted & set(predictions):
    raise DataError(f"{args.predictions}: none of its {len(predictions)} sample tokens is a scored sample of "
                    f"{args.ground_truth} (is it the same split?)")
  metrics = planning.json_safe(planning.score(predictions, ground_truth))
  atomic_write_json(args.out, metrics)
  mark_output(args.out, "score")
  print(json.dumps(metrics, indent=2))
  return 0
