"""The assembled MVLAD model: multi-camera vision tokens + the LLaDA backbone over one bidirectional sequence.

The full sequence is [vision (cameras * tokens_per_camera); token region], where the token region is the layout of
mvlad_jax.layout (instruction slot, action tokens, reasoning tokens). Vision tokens (``vision_tokens``) are projected
embeddings prepended (``prepend_vision``) inside ``hidden`` (and the decoder's forward, diffusion/forward.py) and
always attended; the token region follows its attention_mask. Action tokens are ids vocab_size + code: their
embedding rows (``backbone.extra_embed``) start from the geometry-aware embeddings E.npz when
``action.embedding_path`` is set (overlaid after init by the training loop), and their logits come from the action
rows of the output head (``backbone.extra_head``). With ``vision.enabled`` False the model is vision-blind: the token
region alone. With ``data.ego_state`` "embed" an EgoEncoder (models/ego_encoder.py, beyond the paper) writes
the ego state's vectors into the instruction slot's last ``data.ego_slots`` positions.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from mvlad_jax.config import Config
from mvlad_jax.data.images import to_model_range
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.models.ego_encoder import EgoEncoder, ego_vectors, insert_ego
from mvlad_jax.models.llada import LLaDA
from mvlad_jax.models.vision import MultiCameraEncoder, tokens_per_camera


def check_config(config: Config) -> None:
  """The model-level consistency checks that no single section can make."""
  if config.model.extra_vocab_size != config.action.num_codes:
    raise ConfigError(f"model.extra_vocab_size {config.model.extra_vocab_size} differs from action.num_codes "
                      f"{config.action.num_codes}: every action code needs an embedding row, and a row without a code "
                      "could be decoded and silently clipped")


def ego_feature_count(config: Config) -> int:
  """F, the length of the ego vector (data.ego_features, or sequences.ego_vector's when 0)."""
  from mvlad_jax.data.sequences import ego_vector_size
  return config.data.ego_features or ego_vector_size(config.data.past_steps, config.data.route_input)


def num_vision_tokens(config: Config) -> int:
  """Vision tokens prepended to the token region (0 for the vision-blind variant)."""
  if not config.vision.enabled:
    return 0
  return len(config.vision.cameras) * tokens_per_camera(config.vision)


def vision_tokens(model: "MVLAD", batch: Mapping[str, jax.Array]) -> jax.Array:
  """The projected camera tokens [b, V, d] that precede the token region (V = 0 for the vision-blind model).

  batch: images uint8 (or float in [-1, 1]) [b, cameras, S, S, 3] unless the model is vision-blind; token_ids
  [b, T] gives the batch size. The one place both ``MVLAD.hidden`` and the decoder's forward (diffusion/forward.py,
  once per batch) get them.
  """
  if model.vision is None:
    return jnp.zeros((batch["token_ids"].shape[0], 0, model.config.model.d_model), jnp.float32)
  if "images" not in batch:
    raise DataError("batch has no 'images' entry but vision.enabled is True (set data.use_images=true, or "
                    "vision.enabled=false for the vision-blind model)")
  images = batch["images"]
  if jnp.issubdtype(images.dtype, jnp.integer):
    images = to_model_range(images)  # uint8 -> float32 in [-1, 1]
  return model.vision(images)


def prepend_vision(vision: jax.Array, x: jax.Array, attention_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """[vision; token region]: embeddings [b, V + T, d] in x's dtype and the mask bool [b, V + T] (vision tokens are
  always attended). x and attention_mask unchanged when V = 0."""
  if vision.shape[1] == 0:
    return x, attention_mask
  ones = jnp.ones(vision.shape[:2], bool)
  return jnp.concatenate([vision.astype(x.dtype), x], axis=1), jnp.concatenate([ones, attention_mask], axis=1)


class MVLAD(nnx.Module):
  """Vision encoder (or None) + LLaDA backbone; ``hidden`` and ``logits`` run over the token region."""

  def __init__(self, config: Config, *, rngs: nnx.Rngs):
    check_config(config)
    self.config = config
    self.vision = MultiCameraEncoder(config.vision, config.model.d_model, rngs=rngs) if config.vision.enabled else None
    self.backbone = LLaDA(config.model, config.lora, rngs=rngs)
    self.ego_encoder = (EgoEncoder(ego_feature_count(config), config.data.ego_hidden, config.data.ego_slots,
                                   config.model.d_model, rngs=rngs)
                        if config.data.ego_state == "embed" else None)
    # E.npz (action.embedding_path) is not read here: construction runs under nnx.eval_shape and jit. The training
    # loop overlays it after init (mvlad_jax.train.state.overlay_action_embeddings), as init_checkpoint's weights are.

  def hidden(self, batch: Mapping[str, jax.Array]) -> jax.Array:
    """float32 hidden states over the token region [b, T, d].

    batch: token_ids int32 [b, T], attention_mask bool [b, T], and images uint8 [b, cameras, S, S, 3] unless the
    model is vision-blind.
    """
    x = self.backbone.embed(batch["token_ids"])  # [b, T, d] compute dtype
    x = insert_ego(x, ego_vectors(self.ego_encoder, batch), self.config.data.max_instruction_tokens)
    vision = vision_tokens(self, batch)  # [b, V, d]
    sequence, mask = prepend_vision(vision, x, batch["attention_mask"].astype(bool))  # [b, V + T, ...]
    return self.backbone.encode(sequence, mask)[:, vision.shape[1]:].astype(jnp.float32)

  def logits(self, batch: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """(text_logits float32 [b, T, V_text], action_logits float32 [b, T, V_action]) over the token region."""
    hidden = self.hidden(batch)
    return self.backbone.text_logits(hidden), self.backbone.action_logits(hidden)
