"""nuScenes-QA exact-match accuracy: overall, zero-hop (H0), one-hop (H1), per template type and per type x hop.

NuScenes-QA (qiantianwen/NuScenes-QA) answers come from a closed 30-word vocabulary (yes/no, counts 0-10, object
classes, statuses), so a generated answer is right when it equals the reference after normalisation: lower case,
whitespace collapsed, surrounding spaces and trailing sentence punctuation removed ("Yes." == "yes"). A question
without a prediction is counted wrong. Accuracies are fractions in [0, 1]; groups with no question are None.
"""

from __future__ import annotations

import collections
import re
from typing import Any, Mapping, Optional, Sequence

from mvlad_jax.errors import DataError

TEMPLATE_TYPES = ("exist", "count", "object", "status", "comparison")
HOPS = (0, 1)


def normalize_answer(text: str) -> str:
  text = re.sub(r"\s+", " ", str(text)).strip().lower()
  return text.rstrip(".!?;,").strip()


def qa_accuracy(questions: Sequence[Mapping[str, Any]], predictions: Mapping[int, Optional[str]]) -> dict[str, Any]:
  """Exact-match accuracy of ``predictions`` (question index -> answer text) on nuScenes-QA ``questions``.

  Each question is {"answer": str, "num_hop": 0 | 1, "template_type": str, ...} as in NuScenes_val_questions.json.
  Returns qa_accuracy_all / _h0 / _h1, qa_accuracy_<template_type>, qa_accuracy_<template_type>_h<hop>, the question
  counts qa_num_all / _h0 / _h1 / _<template_type>, and qa_num_unanswered.
  """
  correct: dict[str, int] = collections.Counter()
  total: dict[str, int] = collections.Counter()
  unanswered = 0
  for index, question in enumerate(questions):
    try:
      reference, hop, template = question["answer"], int(question["num_hop"]), str(question["template_type"])
    except (KeyError, TypeError, ValueError) as e:
      raise DataError(f"nuScenes-QA question {index}: missing or malformed field ({e})") from None
    if hop not in HOPS:
      raise DataError(f"nuScenes-QA question {index}: num_hop {hop} is not 0 or 1")
    prediction = predictions.get(index)
    unanswered += prediction is None
    right = prediction is not None and normalize_answer(prediction) == normalize_answer(reference)
    for group in ("all", f"h{hop}", template, f"{template}_h{hop}"):
      total[group] += 1
      correct[group] += right
  groups = ["all"] + [f"h{hop}" for hop in HOPS]
  templates = list(TEMPLATE_TYPES) + sorted({g for g in total if "_h" not in g and g not in groups
                                             and g not in TEMPLATE_TYPES})
  groups += templates + [f"{t}_h{hop}" for t in templates for hop in HOPS]
  return {**{f"qa_accuracy_{g}": (correct[g] / total[g] if total[g] else None) for g in groups},
          **{f"qa_num_{g}": total[g] for g in ["all"] + [f"h{hop}" for hop in HOPS] + templates},
          "qa_num_unanswered": unanswered}
