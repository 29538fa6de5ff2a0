"""L2 metrics and `mvlad score`: hand-computed cases, input checking, and a real peer's predictions on real poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mvlad_jax import cli
from mvlad_jax.errors import DataError
from mvlad_jax.evaluate import planning
from mvlad_jax.fileio import read_json


def _offset(errors):
  """A displacement of the given per-step lengths along the 3-4-5 direction: [6] -> [6, 2]."""
  return np.asarray(errors, np.float64)[:, None] * np.array([0.6, 0.8])


def _hand_case():
  rng = np.random.default_rng(0)
  gt = {token: {"waypoints": rng.normal(size=(6, 2)), "valid": np.ones(6, np.int32)} for token in ("a", "b", "c")}
  gt["c"]["valid"][5] = 0  # not counted: its future is incomplete
  predictions = {
      "a": gt["a"]["waypoints"] + _offset([1, 2, 3, 4, 5, 6]),
      "b": gt["b"]["waypoints"] - _offset([0, 0, 0, 0, 0, 12]),
      "c": gt["c"]["waypoints"] + 100.0,
  }
  return predictions, gt


def test_l2_both_conventions_hand_computed():
  predictions, gt = _hand_case()
  metrics = planning.score(predictions, gt)
  # Errors a = [1..6], b = [0, 0, 0, 0, 0, 12].
  expected = {
      "num_samples": 2, "num_scored": 2, "num_failures": 0, "failure_rate": 0.0, "num_ignored_predictions": 1,
      "l2_at_1s": (2 + 0) / 2, "l2_at_2s": (4 + 0) / 2, "l2_at_3s": (6 + 12) / 2, "l2_at_avg": (1 + 2 + 9) / 3,
      "l2_cumulative_1s": 3 / 4, "l2_cumulative_2s": 10 / 8, "l2_cumulative_3s": 33 / 12,
      "l2_cumulative_avg": (3 / 4 + 10 / 8 + 33 / 12) / 3,
  }
  assert metrics.keys() == expected.keys()
  for key, value in expected.items():
    assert metrics[key] == pytest.approx(value, abs=1e-12), key


def test_missing_null_and_nonfinite_predictions_are_failures():
  predictions, gt = _hand_case()
  gt["d"] = {"waypoints": np.zeros((6, 2)), "valid": np.ones(6, np.int32)}
  gt["e"] = {"waypoints": np.zeros((6, 2)), "valid": np.ones(6, np.int32)}
  predictions["d"] = None
  predictions["e"] = np.full((6, 2), np.nan)
  gt["f"] = {"waypoints": np.zeros((6, 2)), "valid": np.ones(6, np.int32)}  # no prediction at all
  metrics = planning.score(predictions, gt)
  assert (metrics["num_samples"], metrics["num_scored"], metrics["num_failures"]) == (5, 2, 3)
  assert metrics["failure_rate"] == pytest.approx(3 / 5)
  assert metrics["l2_at_3s"] == pytest.approx(9.0)  # failures do not enter the L2 means


def test_no_scored_sample_gives_nulls():
  gt = {"a": {"waypoints": np.zeros((6, 2)), "valid": np.ones(6, np.int32)}}
  metrics = planning.score({}, gt)
  assert metrics["failure_rate"] == 1.0 and metrics["l2_cumulative_3s"] is None
  assert planning.score({}, {})["failure_rate"] is None


@pytest.mark.parametrize("payload, message", [
    ({"tok1": [[0, 0]] * 5}, "sample_token tok1: waypoints must have shape \\[6, 2\\]"),
    ({"tok2": [["a", 0]] * 6}, "sample_token tok2: waypoints must be a list"),
    ([1, 2], "expected an object"),
])
def test_malformed_predictions_name_file_and_token(tmp_path, payload, message):
  path = tmp_path / "P.json"
  path.write_text(json.dumps(payload))
  with pytest.raises(DataError, match=message) as info:
    planning.parse_predictions(read_json(path), str(path))
  assert str(path) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("entry, message", [
    ({"waypoints": [[0, 0]] * 6}, "keys 'waypoints' and 'valid'"),
    ({"waypoints": [[0, 0]] * 6, "valid": [1] * 5}, "'valid' must be a list of 6 ints"),
    ({"waypoints": [[0, 0, 0]] * 6, "valid": [1] * 6}, "shape \\[6, 2\\]"),
])
def test_malformed_ground_truth_names_token(entry, message):
  with pytest.raises(DataError, match=f"G.json: sample_token t9: .*{message}"):
    planning.parse_ground_truth({"t9": entry}, "G.json")


def test_score_cli_writes_metrics_and_reports_bad_json(tmp_path, capsys):
  predictions, gt = _hand_case()
  p_path, g_path, m_path = tmp_path / "P.json", tmp_path / "G.json", tmp_path / "out" / "M.json"
  p_path.write_text(json.dumps({k: v.tolist() for k, v in predictions.items()}))
  g_path.write_text(json.dumps({k: {"waypoints": v["waypoints"].tolist(), "valid": v["valid"].tolist()}
                                for k, v in gt.items()}))
  assert cli.main(["score", "--predictions", str(p_path), "--ground-truth", str(g_path), "--out", str(m_path)]) == 0
  written = json.loads(m_path.read_text())
  assert written["num_samples"] == 2 and written["l2_cumulative_2s"] == pytest.approx(1.25)
  p_path.write_text("{not json")
  assert cli.main(["score", "--predictions", str(p_path), "--ground-truth", str(g_path), "--out", str(m_path),
                   "--force"]) == 2
  error = capsys.readouterr().err.strip()
  assert str(p_path) in error and "malformed JSON" in error and len(error.splitlines()) == 1


def test_agent_driver_on_real_mini_val_poses(mini_val_future, agent_driver_predictions, tmp_path):
  """Agent-Driver's val predictions vs GT from the real v1.0-mini poses: cumulative 0.19 / 0.45 / 0.89 m on 69."""
  gt = {token: {"waypoints": s["waypoints"], "valid": s["valid"]} for token, s in mini_val_future.items()}
  assert len(gt) == 81
  p_path, g_path, m_path = tmp_path / "P.json", tmp_path / "G.json", tmp_path / "M.json"
  p_path.write_text(json.dumps({k: v.tolist() for k, v in agent_driver_predictions.items()}))
  g_path.write_text(json.dumps({k: {"waypoints": v["waypoints"].tolist(), "valid": v["valid"].tolist()}
                                for k, v in gt.items()}))
  assert cli.main(["score", "--predictions", str(p_path), "--ground-truth", str(g_path), "--out", str(m_path)]) == 0
  metrics = json.loads(m_path.read_text())
  assert metrics["num_samples"] == 69 and metrics["num_failures"] == 0
  assert metrics["num_ignored_predictions"] == 6019 - 69
  assert [round(metrics[f"l2_cumulative_{s}s"], 2) for s in (1, 2, 3)] == [0.19, 0.45, 0.89]
  # The at-t convention from the same errors, by a direct numpy transcription.
  tokens = [t for t in gt if gt[t]["valid"].all()]
  errors = np.linalg.norm(np.stack([agent_driver_predictions[t] for t in tokens])
                          - np.stack([gt[t]["waypoints"] for t in tokens]), axis=-1)
  for seconds in (1, 2, 3):
    assert metrics[f"l2_at_{seconds}s"] == pytest.approx(errors[:, 2 * seconds - 1].mean(), rel=1e-12)
