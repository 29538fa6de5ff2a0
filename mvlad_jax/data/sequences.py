"""Per-sample token sequences with fixed shapes, in the layout of mvlad_jax.layout.SequenceLayout: [instruction slot
(I); N_a action tokens; reasoning slot (R)] (the paper's [X^i; X^a; X^r], MVLAD-AD.tex "Framework Overview").

- Instruction slot: LLaDA's chat template around the instruction text, right-padded with EOS that are NOT attended.
  Too long: content tokens are cut from the end (the template's closing tokens stay) and counted in ``truncations``.
- With ``data.ego_state`` "embed" the instruction text carries only the command and the last ``data.ego_slots``
  positions of the instruction slot are reserved for the ego encoder (models/ego_encoder.py: attended condition
  positions holding EOS, whose embeddings the model replaces); the sample also carries ego_features / ego_valid
  float32 [F] (ego_vector).
- Action slot at I .. I+N_a-1: ``text_vocab_size + code``. A future step that is not valid (only when a caller builds
  samples without a full future, e.g. evaluation) holds the mask token: never a made-up code.
- Reasoning slot at I+N_a ..: drive samples "Narration: ... Reasoning: ..." (nux.target_text), QA samples the answer
  (qa.py); then EOS up to R. EOS padding is attended and is a target (LLaDA SFT).
Masks (bool [T]): attention_mask (False only on instruction padding), condition_mask (real instruction tokens),
action_mask, reasoning_mask. ``task``: 0 drive / explain, 1 QA.
"""

from __future__ import annotations

import collections
import warnings
from typing import Optional, Protocol

import numpy as np

from mvlad_jax.data import nux, qa
from mvlad_jax.data.route import ROUTE_AHEAD_M
from mvlad_jax.data.tokenizer import BOS, END_HEADER, EOT, START_HEADER, special_ids
from mvlad_jax.errors import DataError
from mvlad_jax.layout import SequenceLayout

COMMAND_TEXT = ("turn left", "turn right", "go straight")  # ids 0 left, 1 right, 2 straight
TASK_DRIVE, TASK_QA = 0, 1
PROMPT_PREFIX = f"{BOS}{START_HEADER}user{END_HEADER}\n\n"
PROMPT_SUFFIX = f"{EOT}{START_HEADER}assistant{END_HEADER}\n\n"


class ActionEncoder(Protocol):
  def __call__(self, waypoints: np.ndarray) -> np.ndarray:
    """float32 [..., N_a, 2] ego-frame waypoints -> int [..., N_a] codes (encode_trajectory semantics)."""


class CodebookEncoder:
  """An ActionEncoder over a mvlad_jax.actions.codebook.Codebook (a class, so it pickles into data workers)."""

  def __init__(self, codebook):
    self.codebook = codebook

  def __call__(self, waypoints: np.ndarray) -> np.ndarray:
    from mvlad_jax.actions.codebook import encode_trajectory
    return np.asarray(encode_trajectory(self.codebook, waypoints))


def instruction_text(command: int, speed: float, acceleration: float, yaw_rate: float, past_waypoints: np.ndarray,
                     past_valid: np.ndarray) -> str:
  """The drive instruction: command, ego state and the valid past waypoints (oldest first), two decimals."""
  points = " ".join(f"({x:.2f}, {y:.2f})" for (x, y), ok in zip(np.asarray(past_waypoints), past_valid) if ok)
  speed, acceleration, yaw_rate = (f"{v:.{d}f}" if np.isfinite(v) else "unknown"  # NaN: unknown (nuscenes.py)
                                   for v, d in ((speed, 2), (acceleration, 2), (yaw_rate, 3)))
  return (f"Command: {COMMAND_TEXT[int(command)]}. Speed: {speed} m/s. Acceleration: {acceleration} m/s2. "
          f"Yaw rate: {yaw_rate} rad/s. Past waypoints: {points or 'none'}.")


# ego_vector's scales: every entry O(1) for driving (m/s, m/s^2, rad/s, metres).
EGO_SCALES = {"speed": 10.0, "acceleration": 3.0, "yaw_rate": 0.5, "position": 10.0}


def ego_vector_size(past_steps: int, route: bool = False) -> int:
  """F of ego_vector: speed, acceleration, yaw rate, the command one-hot (3), 2 per past waypoint, and with the
  route 2 per route point (data/route.py ROUTE_AHEAD_M)."""
  return 6 + 2 * past_steps + (2 * len(ROUTE_AHEAD_M) if route else 0)


def ego_history_columns(past_steps: int, route: bool = False) -> np.ndarray:
  """bool [F] over ego_vector's entries: those of the past motion (the acceleration and the yaw rate, differences over
  past poses, and the past waypoints), which data.ego_history_dropout masks. Speed, command and route stay."""
  columns = np.zeros(ego_vector_size(past_steps, route), bool)
  columns[1:3] = True
  columns[6:6 + 2 * past_steps] = True
  return columns


def ego_vector(command: int, ego_state: np.ndarray, past_waypoints: np.ndarray, past_valid: np.ndarray,
               route_points: Optional[np.ndarray] = None, route_valid: Optional[np.ndarray] = None
               ) -> tuple[np.ndarray, np.ndarray]:
  """The ego state as numbers for the ego encoder: (features, valid) float32 [6 + 2P (+ 2R)] each, scaled by
  EGO_SCALES.

  Order: speed, acceleration, yaw rate, command one-hot (left, right, straight), then x, y of each past waypoint
  (oldest first), then (with route_points) x, y of each route point ahead (nearest first). valid is 0 where a value
  is unknown (a non-finite ego state, i.e. no CAN bus / pose history; a past pose before the scene start; a route
  point past the route's end or a dataset without routes): its feature is 0 and the encoder sees the 0 in valid,
  not a made-up value.
  """
  state = np.asarray(ego_state, np.float64).reshape(3)
  state_ok = np.isfinite(state)
  scaled = np.where(state_ok, state, 0.0) / np.array([EGO_SCALES["speed"], EGO_SCALES["acceleration"],
                                                       EGO_SCALES["yaw_rate"]])
  onehot = np.eye(3)[int(command)]
  past = np.asarray(past_waypoints, np.float64).reshape(-1, 2)
  past_ok = np.asarray(past_valid, bool).reshape(-1) & np.all(np.isfinite(past), axis=1)
  points = np.where(past_ok[:, None], past, 0.0) / EGO_SCALES["position"]
  features = [scaled, onehot, points.reshape(-1)]
  valid = [state_ok, np.ones(3, bool), np.repeat(past_ok, 2)]
  if route_points is not None:
    route = np.asarray(route_points, np.float64).reshape(-1, 2)
    route_ok = np.asarray(route_valid, bool).reshape(-1) & np.all(np.isfinite(route), axis=1)
    features.append((np.where(route_ok[:, None], route, 0.0) / EGO_SCALES["position"]).reshape(-1))
    valid.append(np.repeat(route_ok, 2))
  return np.concatenate(features).astype(np.float32), np.concatenate(valid).astype(np.float32)


def row_ego_vector(row: dict, route: bool) -> tuple[np.ndarray, np.ndarray]:
  """ego_vector of a keyframe store row (or a pipeline batch row); ``route``: with its route points."""
  if route and "route_points" not in row:
    raise DataError("data.route_input: the prepared split has no route_points column (prepared before routes "
                    "existed: re-run `mvlad data prepare`)")
  return ego_vector(row["command"], row["ego_state"], row["past_waypoints"], row["past_valid"],
                    *((row["route_points"], row["route_valid"]) if route else ()))


class SequenceBuilder:
  """Builds the token/mask arrays of one sample; counts truncations (``truncations``, a Counter)."""

  def __init__(self, tokenizer, layout: SequenceLayout, encode_actions: ActionEncoder):
    self.tokenizer = tokenizer
    self.backend = tokenizer.backend_tokenizer  # tokenizers.Tokenizer: what the HF fast tokenizer runs
    self.layout = layout
    self.encode_actions = encode_actions
    self.ids = special_ids(tokenizer)
    self.suffix_ids = self._encode(PROMPT_SUFFIX)
    self.truncations: collections.Counter = collections.Counter()
    # ego_state "embed": samples whose ego vector had unknown entries, by kind (no ego state, short past).
    self.ego_incomplete: collections.Counter = collections.Counter()

  def __getstate__(self) -> dict:
    # Data workers get only the Rust tokenizer (``tokenizers``): they need not import transformers to start.
    return {**self.__dict__, "tokenizer": None}

  def _encode(self, text: str) -> list[int]:
    return self.backend.encode(text, add_special_tokens=False).ids

  def prompt_ids(self, instruction: str) -> list[int]:
    """The chat-templated instruction, cut to the instruction slot if needed (the template's end is kept)."""
    ids = self._encode(PROMPT_PREFIX + instruction.strip() + PROMPT_SUFFIX)
    limit = self.layout.instruction_tokens - self.layout.ego_slots
    if len(ids) > limit:
      self._truncated("instruction", len(ids), limit)
      ids = ids[:limit - len(self.suffix_ids)] + self.suffix_ids
    return ids

  def _truncated(self, slot: str, length: int, limit: int) -> None:
    """Counts a cut; the first one of each slot also warns (data workers have no other channel to the user)."""
    if not self.truncations[slot]:
      config_key = "max_instruction_tokens" if slot == "instruction" else "max_reasoning_tokens"
      warnings.warn(f"{slot} of {length} tokens cut to {limit}: raise data.{config_key} (further cuts are only "
                    f"counted)", stacklevel=3)
    self.truncations[slot] += 1

  def action_ids(self, future_waypoints: np.ndarray, future_valid: np.ndarray,
                 codes: Optional[np.ndarray] = None) -> np.ndarray:
    """Action token ids; ``codes`` precomputed for the whole split (pipeline.py) skip the encoder."""
    if codes is None:
      codes = self.encode_actions(np.asarray(future_waypoints, np.float32))
    codes = np.asarray(codes, np.int64).reshape(-1)
    if codes.shape != (self.layout.num_actions,):
      raise DataError(f"action encoder returned shape {codes.shape}, expected ({self.layout.num_actions},)")
    if codes.min() < 0 or codes.max() >= self.layout.num_codes:
      raise DataError(f"action code out of range [0, {self.layout.num_codes}): {codes.tolist()}")
    ids = self.layout.text_vocab_size + codes
    return np.where(np.asarray(future_valid, bool), ids, self.ids.mask).astype(np.int32)

  def reasoning_ids(self, text: str) -> list[int]:
    ids = self._encode(text) + [self.ids.eos]
    if len(ids) > self.layout.reasoning_tokens:
      self._truncated("reasoning", len(ids), self.layout.reasoning_tokens)
      ids = ids[:self.layout.reasoning_tokens]
    return ids

  def build(self, instruction: str, future_waypoints: np.ndarray, future_valid: np.ndarray,
            reasoning: Optional[str], task: int, codes: Optional[np.ndarray] = None) -> dict[str, np.ndarray]:
    """The sequence arrays for one sample (reasoning is ignored in stage-1 layouts)."""
    layout, prompt = self.layout, self.prompt_ids(instruction)
    positions = np.arange(layout.length)
    condition_mask = positions < len(prompt)
    if layout.ego_slots:  # the ego encoder's positions: attended condition (their EOS embedding is replaced)
      condition_mask |= (positions >= layout.instruction_tokens - layout.ego_slots) & (positions < layout.action_start)
    token_ids = np.full(layout.length, self.ids.eos, np.int32)
    token_ids[:len(prompt)] = prompt
    token_ids[layout.action_start:layout.reasoning_start] = self.action_ids(future_waypoints, future_valid, codes)
    if layout.reasoning_tokens:
      if reasoning is None:
        raise DataError("stage-2 layout needs a reasoning target for every sample")
      ids = self.reasoning_ids(reasoning)
      token_ids[layout.reasoning_start:layout.reasoning_start + len(ids)] = ids
    # Only the instruction slot's padding is not attended; the reasoning slot's EOS padding is (a target).
    return {"token_ids": token_ids, "attention_mask": condition_mask | (positions >= layout.action_start),
            "condition_mask": condition_mask,
            "action_mask": (positions >= layout.action_start) & (positions < layout.reasoning_start),
            "reasoning_mask": positions >= layout.reasoning_start, "task": np.int32(task)}

  def drive_instruction(self, row: dict) -> str:
    """The drive instruction of a keyframe store row: command, ego state, past waypoints (only the command with
    ego_state "embed": the numbers go through the ego encoder)."""
    if self.layout.ego_state == "embed":
      return f"Command: {COMMAND_TEXT[int(row['command'])]}."
    return instruction_text(row["command"], *map(float, row["ego_state"]), row["past_waypoints"], row["past_valid"])

  def add_ego(self, sample: dict, row: dict) -> dict:
    """ego_features / ego_valid of a keyframe row into ``sample`` ("embed" only); incomplete ones are counted."""
    if self.layout.ego_state != "embed":
      return sample
    features, valid = row_ego_vector(row, self.layout.route_input)
    past_end = ego_vector_size(len(row["past_valid"]))
    if not valid[:3].all():
      self.ego_incomplete["no_ego_state"] += 1
    if not valid[6:past_end].all():
      self.ego_incomplete["short_past"] += 1
    if self.layout.route_input and not valid[past_end:].all():
      self.ego_incomplete["short_route"] += 1
    sample["ego_features"], sample["ego_valid"] = features, valid
    return sample

  def build_drive(self, row: dict) -> dict[str, np.ndarray]:
    """A drive / explain sample from a keyframe store row (reasoning from its Nu-X text)."""
    instruction = self.drive_instruction(row)
    reasoning = nux.target_text(row["narration"], row["reasoning"]) if row.get("has_nux") else None
    if self.layout.reasoning_tokens and reasoning is None:
      raise DataError(f"keyframe {row.get('sample_token')}: stage 2 needs its Nu-X narration and reasoning")
    return self.add_ego(self.build(instruction, row["future_waypoints"], row["future_valid"], reasoning, TASK_DRIVE,
                                   row.get("action_codes")), row)

  def build_qa(self, row: dict, question: str, answer: str) -> dict[str, np.ndarray]:
    """A QA sample: the drive instruction followed by the question, the keyframe's actions, the answer as the
    reasoning target. The drive instruction stays so that the actions, still targets, remain predictable: without it
    a QA sample would train the plan on a condition that does not determine it."""
    if not self.layout.reasoning_tokens:
      raise DataError("QA samples need the stage-2 layout (a reasoning slot for the answer)")
    instruction = f"{self.drive_instruction(row)} {qa.question_text(question)}"
    return self.add_ego(self.build(instruction, row["future_waypoints"], row["future_valid"],
                                   qa.normalize_answer(answer), TASK_QA, row.get("action_codes")), row)

  def decode_reasoning(self, token_ids: np.ndarray) -> str:
    """The text of a (decoded) sequence's reasoning slot up to its first EOS."""
    slot = [int(t) for t in np.asarray(token_ids)[self.layout.reasoning_start:]]
    if self.ids.eos in slot:
      slot = slot[:slot.index(self.ids.eos)]
    slot = [t for t in slot if t < self.layout.text_vocab_size and t != self.ids.mask]
    return self.backend.decode(slot, skip_special_tokens=True).strip()
