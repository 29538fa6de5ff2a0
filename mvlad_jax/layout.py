"""The token region's fixed layout, built from the config: [instruction slot (I); N_a actions; reasoning slot (R)].

The paper's sequence is X = [X^v; X^i; X^a; X^r] (MVLAD-AD.tex, "Framework Overview", Unified Sequence Modeling);
stage 1 drops X^r ("Training Process", Stage 1: Action-Centric Warm-up). The vision tokens X^v are prepended by the
model (mvlad_jax.models.mvlad.vision_tokens), so the token region is the rest:
  I = data.max_instruction_tokens, N_a = action.num_waypoints, R = data.max_reasoning_tokens in stage 2 and 0 in
  stage 1, T = I + N_a + R. Actions occupy [I, I + N_a), reasoning [I + N_a, T).
  Action token id = text_vocab_size + code, code in [0, num_codes).
One layout serves the data (sequences.SequenceBuilder), the loss (diffusion.loss: the static target counts), the FLOP
count (train.flops) and the decoder (diffusion.decode: vocabularies, mask token, where the actions start). A leaf
module: it imports nothing of the package.
"""

from __future__ import annotations

import dataclasses
from typing import Optional


@dataclasses.dataclass(frozen=True)
class SequenceLayout:
  instruction_tokens: int  # I: the instruction slot (the condition); actions start here
  num_actions: int  # N_a
  reasoning_tokens: int  # R; 0 = stage 1 (no reasoning slot)
  text_vocab_size: int  # V_text
  num_codes: int  # V_action: the codebook's codes (= model.extra_vocab_size, models.mvlad.check_config)
  mask_token_id: int
  ego_state: str = "text"  # data.ego_state
  ego_slots: int = 0  # instruction positions reserved for the ego encoder ("embed" only)
  route_input: bool = False  # data.route_input: the ego vector holds the route ahead ("embed" only)

  @classmethod
  def from_config(cls, config, stage: Optional[int] = None) -> "SequenceLayout":
    """The layout of ``config`` in training stage ``stage`` (default config.train.stage)."""
    stage = config.train.stage if stage is None else stage
    return cls(instruction_tokens=config.data.max_instruction_tokens, num_actions=config.action.num_waypoints,
               reasoning_tokens=config.data.max_reasoning_tokens if stage == 2 else 0,
               text_vocab_size=config.model.vocab_size, num_codes=config.action.num_codes,
               mask_token_id=config.model.mask_token_id, ego_state=config.data.ego_state,
               ego_slots=config.data.ego_slots if config.data.ego_state == "embed" else 0,
               route_input=config.data.route_input)

  @property
  def length(self) -> int:
    """T, the token region's length."""
    return self.instruction_tokens + self.num_actions + self.reasoning_tokens

  @property
  def action_start(self) -> int:
    return self.instruction_tokens

  @property
  def reasoning_start(self) -> int:
    return self.instruction_tokens + self.num_actions

  @property
  def num_targets(self) -> int:
    """Target positions per sample: the actions and the reasoning slot."""
    return self.num_actions + self.reasoning_tokens
