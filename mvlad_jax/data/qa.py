"""nuScenes-QA questions: ``NuScenes_{train,val}_questions.json`` = {"questions": [{question, answer, sample_token,
num_hop, template_type, ...}]}.

How a question becomes a sample (sequences.build_qa): the instruction slot holds the keyframe's drive instruction
followed by ``"Question: <question>"``, the action slot the keyframe's ground-truth action tokens (planning stays a
target, and stays predictable from the condition), and the reasoning slot the answer text alone
followed by EOS padding; the batch's ``task`` field is 1 (0 = drive / explain). The answer is read back unambiguously
as the decoded reasoning slot up to its first EOS, normalised by ``normalize_answer`` (lower case, single spaces, no
trailing period) and compared by exact match with the normalised ground truth.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mvlad_jax.errors import DataError
from mvlad_jax.fileio import read_json


@dataclasses.dataclass(frozen=True)
class Question:
  sample_token: str
  question: str
  answer: str
  num_hop: int
  template_type: str


def normalize_answer(text: str) -> str:
  return " ".join(text.strip().lower().split()).rstrip(".").strip()


def question_text(question: str) -> str:
  """The instruction of a QA sample."""
  return f"Question: {' '.join(question.split())}"


def load_questions(path: str | Path) -> list[Question]:
  path = Path(path)
  data = read_json(path, "nuScenes-QA file")
  items = data.get("questions") if isinstance(data, dict) else None
  if not isinstance(items, list):
    raise DataError(f"{path}: expected {{\"questions\": [...]}}")
  questions = []
  for n, item in enumerate(items):
    try:
      questions.append(Question(
          sample_token=str(item["sample_token"]), question=str(item["question"]), answer=str(item["answer"]),
          num_hop=int(item.get("num_hop", 0)), template_type=str(item.get("template_type", ""))))
    except (KeyError, TypeError, ValueError) as e:
      raise DataError(f"{path}: questions[{n}] is malformed ({type(e).__name__}: {e})") from None
  return questions


def load_answer_vocabulary(directory: str | Path) -> list[str] | None:
  """The answer vocabulary from answer_dict.json (a list, a dict keyed by answer, or [that dict, its inverse]) when the
  folder has one."""
  path = Path(directory) / "answer_dict.json"
  if not path.is_file():
    return None
  data = read_json(path, "answer vocabulary")
  if isinstance(data, list) and data and isinstance(data[0], dict):
    data = data[0]  # VQA-style [answer -> index, index -> answer]
  if not isinstance(data, (list, dict)) or not all(isinstance(a, (str, int)) for a in data):
    raise DataError(f"{path}: expected a list of answers or a dict keyed by answer")
  return [normalize_answer(str(a)) for a in data]
