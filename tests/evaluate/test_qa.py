"""nuScenes-QA exact-match accuracy on a hand-made question set."""

from __future__ import annotations

import pytest

from mvlad_jax.errors import DataError
from mvlad_jax.evaluate.qa import normalize_answer, qa_accuracy


def _question(answer, hop, template):
  return {"question": "?", "answer": answer, "num_hop": hop, "template_type": template, "sample_token": "s"}


QUESTIONS = [
    _question("yes", 0, "exist"),  # 0: right ("Yes.")
    _question("no", 1, "exist"),  # 1: wrong
    _question("2", 0, "count"),  # 2: right (" 2 ")
    _question("3", 1, "count"),  # 3: unanswered
    _question("car", 1, "object"),  # 4: right ("Car")
    _question("moving", 0, "status"),  # 5: wrong ("parked")
    _question("yes", 1, "comparison"),  # 6: right
]
PREDICTIONS = {0: "Yes.", 1: "yes", 2: " 2 ", 4: "Car", 5: "parked", 6: "yes"}


def test_breakdown_by_hop_and_template():
  metrics = qa_accuracy(QUESTIONS, PREDICTIONS)
  assert metrics["qa_accuracy_all"] == pytest.approx(4 / 7)
  assert metrics["qa_accuracy_h0"] == pytest.approx(2 / 3)  # questions 0, 2, 5
  assert metrics["qa_accuracy_h1"] == pytest.approx(2 / 4)  # questions 1, 3, 4, 6
  assert metrics["qa_accuracy_exist"] == 0.5 and metrics["qa_accuracy_count"] == 0.5
  assert metrics["qa_accuracy_object"] == 1.0 and metrics["qa_accuracy_status"] == 0.0
  assert metrics["qa_accuracy_comparison"] == 1.0
  assert metrics["qa_accuracy_exist_h0"] == 1.0 and metrics["qa_accuracy_exist_h1"] == 0.0
  assert metrics["qa_accuracy_object_h0"] is None  # no zero-hop object question
  assert (metrics["qa_num_all"], metrics["qa_num_h0"], metrics["qa_num_h1"]) == (7, 3, 4)
  assert metrics["qa_num_unanswered"] == 1


def test_normalisation_and_bad_questions():
  assert normalize_answer("  Two  Cars. ") == "two cars"
  assert normalize_answer("yes!") == "yes" and normalize_answer("no,") == "no"
  with pytest.raises(DataError, match="question 1: missing or malformed field"):
    qa_accuracy([QUESTIONS[0], {"answer": "x"}], {})
  with pytest.raises(DataError, match="question 0: num_hop 2"):
    qa_accuracy([_question("yes", 2, "exist")], {})
