"""Sequence layout, tokens and masks, checked against the tokenizer's own chat template and a numpy codebook."""

import numpy as np
import pytest

from mvlad_jax.config import load_config
from mvlad_jax.data import nux, qa
from mvlad_jax.actions.codebook import Codebook
from mvlad_jax.data.sequences import CodebookEncoder, SequenceBuilder, instruction_text
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.data.tokenizer import load_tokenizer
from mvlad_jax.errors import DataError
from mvlad_jax.evaluate import captions

TINY = load_config("configs/tiny.py")


class NumpyCodebook:
  """Nearest-centroid waypoint codes: the semantics of actions.codebook.encode_trajectory in waypoint mode."""

  def __init__(self, num_codes, seed=0):
    self.centroids = np.random.default_rng(seed).uniform([-2, -10], [40, 10], (num_codes, 2)).astype(np.float32)

  def __call__(self, waypoints):
    return np.argmin(((waypoints[..., None, :] - self.centroids) ** 2).sum(-1), axis=-1)  # [..., T]


def _row(has_nux=True):
  return {"ego_state": np.array([5.2, 0.31, 0.012], np.float32), "command": np.int32(0),
          "past_waypoints": np.array([[-8.1, 0.1], [-6.0, 0.05], [-4.1, 0.02], [-2.0, 0.0]], np.float32),
          "past_valid": np.array([0, 1, 1, 1]), "future_waypoints": np.cumsum(np.full((6, 2), [2.5, 0.4]), 0),
          "future_valid": np.ones(6, int), "has_nux": has_nux, "narration": "the ego car turns left",
          "reasoning": "the road curves to the left", "sample_token": "tok"}


@pytest.fixture(scope="module")
def tokenizer(tiny_tokenizer_dir):
  return load_tokenizer(tiny_tokenizer_dir, TINY.model)


def test_stage2_layout_tokens_and_masks(tokenizer):
  layout = SequenceLayout.from_config(TINY, stage=2)
  codebook = NumpyCodebook(TINY.action.num_codes)  # the reference; the builder uses the project's Codebook
  encoder = CodebookEncoder(Codebook(centroids=codebook.centroids, mode="waypoint"))
  sample = SequenceBuilder(tokenizer, layout, encoder).build_drive(_row())
  I, A, R = TINY.data.max_instruction_tokens, TINY.action.num_waypoints, TINY.data.max_reasoning_tokens
  assert sample["token_ids"].shape == (I + A + R,) and sample["token_ids"].dtype == np.int32
  text = instruction_text(0, 5.2, 0.31, 0.012, _row()["past_waypoints"], _row()["past_valid"])
  assert text == ("Command: turn left. Speed: 5.20 m/s. Acceleration: 0.31 m/s2. Yaw rate: 0.012 rad/s. "
                  "Past waypoints: (-6.00, 0.05) (-4.10, 0.02) (-2.00, 0.00).")
  prompt = list(tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=True,
                                             return_dict=True)["input_ids"])
  n = len(prompt)
  assert prompt[0] == TINY.model.bos_token_id and n <= I
  np.testing.assert_array_equal(sample["token_ids"][:n], prompt)
  np.testing.assert_array_equal(sample["token_ids"][n:I], TINY.model.eos_token_id)
  codes = codebook(_row()["future_waypoints"])
  np.testing.assert_array_equal(sample["token_ids"][I:I + A], TINY.model.vocab_size + codes)
  target = tokenizer("Narration: the ego car turns left. Reasoning: the road curves to the left.",
                     add_special_tokens=False)["input_ids"]
  np.testing.assert_array_equal(sample["token_ids"][I + A:I + A + len(target)], target)
  np.testing.assert_array_equal(sample["token_ids"][I + A + len(target):], TINY.model.eos_token_id)
  expected_attention = np.ones(I + A + R, bool)
  expected_attention[n:I] = False  # only the instruction padding is not attended
  np.testing.assert_array_equal(sample["attention_mask"], expected_attention)
  np.testing.assert_array_equal(np.flatnonzero(sample["condition_mask"]), np.arange(n))
  np.testing.assert_array_equal(np.flatnonzero(sample["action_mask"]), np.arange(I, I + A))
  np.testing.assert_array_equal(np.flatnonzero(sample["reasoning_mask"]), np.arange(I + A, I + A + R))
  assert int(sample["task"]) == 0


def test_stage1_has_no_reasoning_slot(tokenizer):
  layout = SequenceLayout.from_config(TINY, stage=1)
  sample = SequenceBuilder(tokenizer, layout, NumpyCodebook(64)).build_drive(_row(has_nux=False))
  assert sample["token_ids"].shape == (TINY.data.max_instruction_tokens + 6,)
  assert not sample["reasoning_mask"].any()


def test_qa_sample_answer_reads_back_by_exact_match(tokenizer):
  builder = SequenceBuilder(tokenizer, SequenceLayout.from_config(TINY, stage=2), NumpyCodebook(64))
  sample = builder.build_qa(_row(), "How many pedestrians are there?", " 2. ")
  assert int(sample["task"]) == 1
  prompt_text = tokenizer.decode(sample["token_ids"][sample["condition_mask"]])
  # The drive instruction comes first (the actions stay targets and must stay predictable), then the question.
  assert prompt_text.index("Command:") < prompt_text.index("Question: How many pedestrians are there?")
  assert builder.decode_reasoning(sample["token_ids"]) == "2" == qa.normalize_answer(" 2. ")


def test_truncation_keeps_template_end_and_is_counted(tokenizer):
  layout = SequenceLayout(instruction_tokens=24, num_actions=6, reasoning_tokens=8, text_vocab_size=512,
                          num_codes=64, mask_token_id=TINY.model.mask_token_id)
  builder = SequenceBuilder(tokenizer, layout, NumpyCodebook(64))
  with pytest.warns(UserWarning, match="raise data.max_instruction_tokens"), pytest.warns(
      UserWarning, match="raise data.max_reasoning_tokens"):
    sample = builder.build_drive(_row())
  end = tokenizer("<|eot_id|><|start_header_id|>assistant<|end_header_id|>\n\n", add_special_tokens=False)["input_ids"]
  np.testing.assert_array_equal(sample["token_ids"][24 - len(end):24], end)
  assert sample["condition_mask"][:24].all()
  assert builder.truncations == {"instruction": 1, "reasoning": 1}
  assert sample["token_ids"][-1] != TINY.model.eos_token_id  # cut reasoning: no EOS room left


def test_invalid_future_steps_hold_the_mask_token_and_bad_codes_error(tokenizer):
  layout = SequenceLayout.from_config(TINY, stage=1)
  builder = SequenceBuilder(tokenizer, layout, NumpyCodebook(64))
  row = _row(has_nux=False) | {"future_valid": np.array([1, 1, 1, 0, 0, 0])}
  actions = builder.build_drive(row)["token_ids"][layout.action_start:]
  assert (actions[:3] >= 512).all() and (actions[3:] == TINY.model.mask_token_id).all()
  with pytest.raises(DataError, match="out of range"):
    SequenceBuilder(tokenizer, layout, lambda w: np.full(6, 64)).build_drive(_row(has_nux=False))
  with pytest.raises(DataError, match="Nu-X"):
    SequenceBuilder(tokenizer, SequenceLayout.from_config(TINY, stage=2), NumpyCodebook(64)).build_drive(
        _row(has_nux=False))


def test_nux_target_round_trip():
  text = nux.target_text(" the ego car  stops", "the light is red.")
  assert text == "Narration: the ego car stops. Reasoning: the light is red."
  assert captions.split_explanation(text) == ("the ego car stops.", "the light is red.")


def test_tokenizer_ids_are_checked_against_the_model_config(tiny_tokenizer_dir):
  import dataclasses
  with pytest.raises(DataError, match="mask token id 3 != model.mask_token_id 126336"):
    load_tokenizer(tiny_tokenizer_dir, dataclasses.replace(TINY.model, mask_token_id=126336))
  with pytest.raises(DataError, match="tokenizer folder not found"):
    load_tokenizer(tiny_tokenizer_dir / "nope")


def test_digit_tokenisation_round_trips_with_stable_ids(tmp_path):
  """data.ego_state="digits": one token per digit, sign and decimal point; the same ids whatever the corpus."""
  from mvlad_jax.data.tokenizer import train_tokenizer

  corpus_a = [instruction_text(2, 12.34, -0.5, 0.031, np.array([[-4.0, 0.12]]), np.array([1]))] * 40
  corpus_b = ["Past actions (speed, curvature): (3.25, -0.012) (10.50, 0.100)."] * 40 + ["turn left"] * 9
  tokenizers = [load_tokenizer(train_tokenizer(c, 320, tmp_path / name, split_digits=True))
                for name, c in (("a", corpus_a), ("b", corpus_b))]
  text = "Speed: -12.34 m/s (7.05, -0.031) 1990"
  numbers = ["-12.34", "7.05", "-0.031", "1990"]
  ids = []
  for tok in tokenizers:
    assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text  # round trip
    for number in numbers:
      pieces = tok(number, add_special_tokens=False)["input_ids"]
      assert [tok.decode([p]) for p in pieces] == list(number)  # one token per character
    ids.append([tok.convert_tokens_to_ids(ch) for ch in "0123456789-."])
  assert ids[0] == ids[1] and len(set(ids[0])) == 12  # stable, distinct
  plain = load_tokenizer(train_tokenizer(corpus_a, 320, tmp_path / "plain"))
  assert len(plain("-12.34", add_special_tokens=False)["input_ids"]) < 6  # without it BPE merges digits


def test_embed_layout_reserves_the_ego_slots(tokenizer):
  config = load_config("configs/tiny.py", ["data.ego_state=embed", "data.ego_slots=4"])
  builder = SequenceBuilder(tokenizer, SequenceLayout.from_config(config, stage=2), NumpyCodebook(64))
  row = _row()
  sample = builder.build_drive(row)
  I = config.data.max_instruction_tokens
  assert sample["attention_mask"][I - 4:I].all() and sample["condition_mask"][I - 4:I].all()
  text = builder.backend.decode([int(t) for t in sample["token_ids"][:I - 4]], skip_special_tokens=True)
  assert "Command: turn left." in text and "Speed" not in text  # the numbers go through the encoder
  assert sample["ego_features"].shape == sample["ego_valid"].shape == (14,)
  assert sample["ego_valid"][6:8].tolist() == [0, 0]  # the first past pose is invalid in this row
  assert builder.ego_incomplete["short_past"] == 1 and not builder.ego_incomplete["no_ego_state"]
