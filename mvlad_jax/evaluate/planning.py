"""Open-loop planning metrics on nuScenes: L2 at 1/2/3 s in both conventions, and the planning failure rate.

Conventions (../shared/reference/eval-conventions.md):
- ``l2_at_{t}s`` (UniAD "uniad"): the L2 error of the waypoint at exactly t seconds (step 2t, 0.5 s apart).
- ``l2_cumulative_{t}s`` (ST-P3 / VAD / UniAD "stp3"): the mean L2 error over the waypoints up to t seconds.
- ``*_avg``: the mean of the 1, 2 and 3 s values (BEV-Planner / the paper's "Avg.").
Only ground-truth samples with all future steps valid count (VAD practice, ``fut_valid_flag``).

Failures: a counted sample whose prediction is missing, ``null`` or not finite is a planning failure (the paper's FR,
LightEMMA's unparsable frame). Failures are excluded from the L2 means and reported as ``num_failures`` and
``failure_rate`` = failures / counted samples. Predictions for tokens the ground truth does not count are ignored and
reported as ``num_ignored_predictions``. With no scored sample the L2 values are ``None`` (JSON null).

`mvlad score --predictions P.json --ground-truth G.json --out M.json` (``main``) scores any planner's predictions:
P.json maps sample_token -> [[x, y] x 6] (null = the planner failed on that sample); G.json maps sample_token ->
{"waypoints": [[x, y] x 6], "valid": [6 ints]}, in the same frame. M.json holds num_samples, num_scored,
num_failures, failure_rate, num_ignored_predictions and the l2_at_* / l2_cumulative_* values.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any, Mapping, Optional

import numpy as np

from mvlad_jax.errors import DataError
from mvlad_jax.fileio import add_force_argument, atomic_write_json, check_output, mark_output, read_json

HORIZONS_S = (1, 2, 3)
STEPS_PER_SECOND = 2
NUM_FUTURE_STEPS = 6


def horizon_keys(prefix: str) -> list[str]:
  """{prefix}_at_{1,2,3}s, {prefix}_at_avg, {prefix}_cumulative_{1,2,3}s, {prefix}_cumulative_avg."""
  return ([f"{prefix}_at_{s}s" for s in HORIZONS_S] + [f"{prefix}_at_avg"]
          + [f"{prefix}_cumulative_{s}s" for s in HORIZONS_S] + [f"{prefix}_cumulative_avg"])


METRIC_KEYS = tuple(horizon_keys("l2"))


def horizon_means(per_step: np.ndarray, prefix: str) -> dict[str, Optional[float]]:
  """The horizon_keys(prefix) figures of per-sample, per-step values float [n, T >= 6] (0.5 s steps): the mean at the
  step at t seconds, the mean over the steps up to t seconds, and the mean of each over 1, 2 and 3 s (None if n = 0)."""
  if len(per_step) == 0:
    return dict.fromkeys(horizon_keys(prefix))
  at = [float(per_step[:, s * STEPS_PER_SECOND - 1].mean()) for s in HORIZONS_S]
  cumulative = [float(per_step[:, :s * STEPS_PER_SECOND].mean()) for s in HORIZONS_S]
  return dict(zip(horizon_keys(prefix), at + [float(np.mean(at))] + cumulative + [float(np.mean(cumulative))]))


def score(predictions: Mapping[str, Optional[np.ndarray]],
          ground_truth: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
  """Scores predicted trajectories against the ground truth.

  Args:
    predictions: sample_token -> float [6, 2] waypoints (same frame as the ground truth), or None for a sample the
      planner failed on.
    ground_truth: sample_token -> {"waypoints": float [6, 2], "valid": int [6]}.
  Returns:
    {"num_samples", "num_scored", "num_failures", "failure_rate", "num_ignored_predictions", l2 keys...}.
  """
  counted = sorted(token for token, gt in ground_truth.items() if bool(np.all(np.asarray(gt["valid"]) != 0)))
  predicted_rows, target_rows, failures = [], [], 0
  for token in counted:
    prediction = predictions.get(token)
    if prediction is None or not np.all(np.isfinite(prediction)):
      failures += 1
      continue
    predicted_rows.append(np.asarray(prediction, np.float64))
    target_rows.append(np.asarray(ground_truth[token]["waypoints"], np.float64))
  predicted, target = (np.stack(rows) if rows else np.zeros((0, NUM_FUTURE_STEPS, 2))
                       for rows in (predicted_rows, target_rows))
  counted_set = set(counted)
  result: dict[str, Any] = {
      "num_samples": len(counted),
      "num_scored": len(predicted_rows),
      "num_failures": failures,
      "failure_rate": failures / len(counted) if counted else None,
      "num_ignored_predictions": sum(1 for token in predictions if token not in counted_set),
  }
  shape = predicted.shape
  if shape != target.shape or len(shape) != 3 or shape[1] < STEPS_PER_SECOND * max(HORIZONS_S) or shape[2] != 2:
    raise ValueError(f"score wants waypoints [T >= 6, 2] of one shape, got {shape} and {target.shape}")
  result.update(horizon_means(np.sqrt(np.sum((predicted - target) ** 2, axis=-1)), "l2"))  # per-step L2 [n, T]
  return result


# ----------------------------------------------------------------------------------------------------------------------
# `mvlad score` and its JSON formats


def _waypoints(value: Any, where: str) -> np.ndarray:
  try:
    array = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):
    raise DataError(f"{where}: waypoints must be a list of {NUM_FUTURE_STEPS} [x, y] numbers") from None
  if array.shape != (NUM_FUTURE_STEPS, 2):
    raise DataError(f"{where}: waypoints must have shape [{NUM_FUTURE_STEPS}, 2], got {list(array.shape)}")
  return array


def parse_predictions(obj: Any, source: str) -> dict[str, Optional[np.ndarray]]:
  """P.json: {sample_token: [[x, y] x 6] | null} -> token -> float64 [6, 2] or None (a planning failure)."""
  if not isinstance(obj, dict):
    raise DataError(f"{source}: expected an object mapping sample_token -> [[x, y] x 6], got {type(obj).__name__}")
  return {token: None if value is None else _waypoints(value, f"{source}: sample_token {token}")
          for token, value in obj.items()}


def parse_ground_truth(obj: Any, source: str) -> dict[str, dict[str, np.ndarray]]:
  """G.json: {sample_token: {"waypoints": [[x, y] x 6], "valid": [6 ints]}}."""
  if not isinstance(obj, dict):
    raise DataError(f"{source}: expected an object mapping sample_token -> {{waypoints, valid}}, got "
                    f"{type(obj).__name__}")
  parsed: dict[str, dict[str, np.ndarray]] = {}
  for token, entry in obj.items():
    where = f"{source}: sample_token {token}"
    if not isinstance(entry, dict) or "waypoints" not in entry or "valid" not in entry:
      raise DataError(f"{where}: expected an object with keys 'waypoints' and 'valid'")
    waypoints = _waypoints(entry["waypoints"], where)
    valid = entry["valid"]
    if (not isinstance(valid, list) or len(valid) != NUM_FUTURE_STEPS
        or not all(isinstance(v, (int, bool)) for v in valid)):
      raise DataError(f"{where}: 'valid' must be a list of {NUM_FUTURE_STEPS} ints")
    parsed[token] = {"waypoints": waypoints, "valid": np.asarray(valid, np.int32)}
  return parsed


def json_safe(metrics: Mapping[str, Any]) -> dict[str, Any]:
  """Replaces NaN/inf floats by None so the metrics file is strict JSON."""
  return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--predictions", required=True, help="P.json: sample_token -> [[x, y] x 6]")
  parser.add_argument("--ground-truth", required=True, help='G.json: sample_token -> {"waypoints", "valid"}')
  parser.add_argument("--out", required=True, help="M.json to write (atomically)")
  add_force_argument(parser)


def main(args: argparse.Namespace) -> int:
  check_output(args.out, "score", inputs=(args.predictions, args.ground_truth), force=args.force, kind="file")
  predictions = parse_predictions(read_json(args.predictions, "predictions file", unique_keys=True),
                                  str(args.predictions))
  ground_truth = parse_ground_truth(read_json(args.ground_truth, "ground-truth file", unique_keys=True),
                                    str(args.ground_truth))
  for token, prediction in predictions.items():
    if prediction is not None and not np.all(np.isfinite(prediction)):
      raise DataError(f"{args.predictions}: sample_token {token}: waypoints not all finite (write null for a "
                      "sample the planner failed on)")
  counted = {token for token, entry in ground_truth.items() if entry["valid"].all()}
  if not counted:
    raise DataError(f"{args.ground_truth}: no sample with all {NUM_FUTURE_STEPS} future steps valid "
                    f"({len(ground_truth)} samples): nothing to score")
  if not counted & set(predictions):
    raise DataError(f"{args.predictions}: none of its {len(predictions)} sample tokens is a scored sample of "
                    f"{args.ground_truth} (is it the same split?)")
  metrics = json_safe(score(predictions, ground_truth))
  atomic_write_json(args.out, metrics)
  mark_output(args.out, "score")
  print(json.dumps(metrics, indent=2))
  return 0
