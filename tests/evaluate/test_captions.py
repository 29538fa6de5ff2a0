"""Caption metrics: our scorer against pycocoevalcap's COCO protocol run directly, on DriveLM's real answers and
on a hand-made Nu-X set. One METEOR (Java) process serves the whole module."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from mvlad_jax.data import nux
from mvlad_jax.errors import DataError
from mvlad_jax.evaluate import captions

NUX_REFERENCES = {
    "t1": {"narration": "the ego car is driving straight on an empty road.",
           "reasoning": "because the road ahead is clear and the light is green."},
    "t2": {"narration": "the ego car slows down and stops behind a white truck.",
           "reasoning": "since the truck in front has stopped at the red light."},
    "t3": {"narration": "the ego car turns left at the intersection.",
           "reasoning": "because the route goes left and no car is coming."},
}
NUX_EXPLANATIONS = {
    "t1": "Narration: the ego car is driving straight on an empty road. Reasoning: because the road ahead is clear "
          "and the light is green.",
    "t2": "Narration: the car stops behind a truck. Reasoning: since the light is red.",
    "t3": "Narration: the ego car turns right",  # truncated: no reasoning was generated
}


def _coco_reference(meteor, references: dict, candidates: dict) -> dict:
  """pycocoevalcap's COCOEvalCap recipe, written out: PTB-tokenise, then the four scorers."""
  from pycocoevalcap.bleu.bleu import Bleu
  from pycocoevalcap.cider.cider import Cider
  from pycocoevalcap.rouge.rouge import Rouge
  from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

  tokenizer = PTBTokenizer()
  gts = tokenizer.tokenize({k: [{"caption": v}] for k, v in references.items()})
  res = tokenizer.tokenize({k: [{"caption": candidates[k]}] for k in references})
  stdout = io.StringIO()
  with contextlib.redirect_stdout(stdout):
    bleu, _ = Bleu(4).compute_score(gts, res)
  assert "ratio" in stdout.getvalue()  # what Bleu prints, and what our scorer must keep off stdout
  return {"bleu_1": bleu[0], "bleu_2": bleu[1], "bleu_3": bleu[2], "bleu_4": bleu[3],
          "meteor": meteor.compute_score(gts, res)[0], "rouge_l": Rouge().compute_score(gts, res)[0],
          "cider": Cider().compute_score(gts, res)[0]}


@pytest.fixture(scope="module")
def scores(shared_data):
  """Every caption figure the tests check, from the process's one METEOR (shared with `mvlad evaluate` tests)."""
  drivelm = json.loads((shared_data / "DriveLM/challenge/output.json").read_text())
  references = {item["id"]: item["gt_answer"] for item in drivelm}
  candidates = {item["id"]: item["answer"] for item in drivelm}
  meteor = captions.shared_meteor()
  scorer = captions.CaptionScorer()
  stdout = io.StringIO()
  with contextlib.redirect_stdout(stdout):
    ours = scorer.score(references, candidates)
    nux = scorer.score_nux(NUX_REFERENCES, NUX_EXPLANATIONS)
    identical = scorer.score({"a": "a car waits at the red light", "b": "the road is clear so the car goes"},
                             {"a": "A car waits at the red light.", "b": "The road is clear, so the car goes."})
  nux_reference = {}
  parts = {"narration": {"t1": NUX_REFERENCES["t1"]["narration"], "t2": "the car stops behind a truck.",
                         "t3": "the ego car turns right"},
           "reasoning": {"t1": NUX_REFERENCES["t1"]["reasoning"], "t2": "since the light is red.", "t3": ""}}
  # The combined score: the whole explanation, hand-joined (no headers), against the joined reference.
  parts["explanation"] = {"t1": NUX_REFERENCES["t1"]["narration"] + " " + NUX_REFERENCES["t1"]["reasoning"],
                          "t2": "the car stops behind a truck. since the light is red.",
                          "t3": "the ego car turns right"}
  for part, part_candidates in parts.items():
    if part == "explanation":
      part_references = {token: f"{entry['narration']} {entry['reasoning']}" for token, entry in NUX_REFERENCES.items()}
    else:
      part_references = {token: entry[part] for token, entry in NUX_REFERENCES.items()}
    for name, value in _coco_reference(meteor, part_references, part_candidates).items():
      nux_reference[f"{part}_{name}"] = value
  result = {"drivelm": ours, "drivelm_reference": _coco_reference(meteor, references, candidates), "nux": nux,
            "nux_reference": nux_reference, "identical": identical, "stdout": stdout.getvalue()}
  return result


def test_drivelm_answers_match_pycocoevalcap(scores):
  ours, reference = scores["drivelm"], scores["drivelm_reference"]
  assert ours["num_captions"] == 66
  for name, value in reference.items():
    assert ours[name] == pytest.approx(value, rel=1e-9, abs=1e-12), name
  assert 0.0 < ours["bleu_4"] < ours["bleu_1"] < 1.0 and ours["cider"] > 0.0
  assert scores["stdout"] == ""  # Bleu's printout was captured


def test_nux_narration_and_reasoning_scored_separately(scores):
  for name, value in scores["nux_reference"].items():
    assert scores["nux"][name] == pytest.approx(value, rel=1e-9, abs=1e-12), name
  assert scores["nux"]["num_explanations"] == 3
  assert scores["nux"]["narration_bleu_1"] > scores["nux"]["reasoning_bleu_1"]  # t3 has no reasoning at all


def test_nux_combined_score_over_the_whole_explanation(scores):
  """The paper's one Nu-X set: explanation_* (checked against pycocoevalcap above) differs from either part."""
  nux = scores["nux"]
  for name in ("bleu_4", "meteor", "rouge_l", "cider"):
    assert nux[f"explanation_{name}"] == pytest.approx(scores["nux_reference"][f"explanation_{name}"], rel=1e-9)
    assert nux[f"explanation_{name}"] not in (nux[f"narration_{name}"], nux[f"reasoning_{name}"]), name


def test_identical_captions_score_full_marks(scores):
  identical = scores["identical"]
  assert identical["bleu_4"] == pytest.approx(1.0, abs=1e-6)
  assert identical["rouge_l"] == pytest.approx(1.0)
  assert identical["meteor"] > 0.95


def test_split_explanation_and_mismatched_ids():
  assert captions.split_explanation("Narration: a b. Reasoning: c d.") == ("a b.", "c d.")
  assert captions.split_explanation("narration:x reasoning:  y") == ("x", "y")
  assert captions.split_explanation("only text") == ("only text", "")
  assert captions.split_explanation("Narration: a b") == ("a b", "")
  assert captions.split_explanation("stuff Reasoning: r") == ("stuff", "r")
  text = nux.target_text(" the car stops. ", "red light.")
  assert text == "Narration: the car stops. Reasoning: red light."
  assert captions.split_explanation(text) == ("the car stops.", "red light.")
  with pytest.raises(DataError, match="no candidate for 'b'"):
    captions.CaptionScorer().score({"a": "x", "b": "y"}, {"a": "x"})
