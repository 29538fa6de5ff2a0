"""The decoder's forward over an MVLAD model, with or without vision: the one builder evaluation, the planner, the
closed loop, the benchmarks and the tests use.

The decoder (mvlad_jax.diffusion.decode) sees ``forward(tokens int32 [b, T]) -> (text_logits [b, T - I, V_text],
action_logits [b, T - I, V_action])``, the logits of the suffix [I, T) it decodes (I = data.max_instruction_tokens;
the heads never run on the condition), or a ``CachedForward`` for the Fast-dLLM prefix cache. The vision tokens
(models.mvlad.vision_tokens) and the ego encoder's vectors do not change while decoding, so they are computed once per
batch (inside the jitted decode, before its while_loop); each step re-runs only the backbone over [vision tokens;
token region]. With the prefix cache the cached prefix is the vision tokens plus the instruction slot.
``build_forward(graphdef)`` is the ``build_forward(state, batch)`` that make_decoder wants: the weights are a jit
argument, so one compile serves any weights of the same shapes.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, Union

import jax
from flax import nnx

from mvlad_jax.diffusion.decode import CachedForward, ForwardFn
from mvlad_jax.models.ego_encoder import ego_vectors, insert_ego
from mvlad_jax.models.llada import KVCache
from mvlad_jax.models.mvlad import prepend_vision, vision_tokens


def make_forward(graphdef: nnx.GraphDef, state: Any, batch: Mapping[str, jax.Array], *, cached: bool = False
                 ) -> Union[ForwardFn, CachedForward]:
  """The forward of the MVLAD model (graphdef, state) for one batch: attention_mask bool [b, T] (+ images, ego
  features when the model reads them) are closed over; the forward maps the current tokens to suffix logits."""
  model = nnx.merge(graphdef, state)
  condition_length = model.config.data.max_instruction_tokens  # I
  token_mask = batch["attention_mask"].astype(bool)  # [b, T]
  vision = vision_tokens(model, batch)  # [b, V, d], once per batch
  n_vision = vision.shape[1]
  ego = ego_vectors(model.ego_encoder, batch)  # [b, k, d] or None (data.ego_state="embed"), once per batch

  def current():  # re-merged per call so the backbone's scan traces at the caller's level (the loop body)
    return nnx.merge(graphdef, state, copy=True).backbone

  def encode(backbone, tokens: jax.Array, **kwargs):
    """The backbone over [vision; token region]: hidden [b, V + T, d] (and its KVCache), and the full mask."""
    sequence, mask = prepend_vision(vision, insert_ego(backbone.embed(tokens), ego, condition_length), token_mask)
    return backbone.encode(sequence, mask, **kwargs), mask

  def heads(backbone, hidden: jax.Array) -> tuple[jax.Array, jax.Array]:
    return backbone.text_logits(hidden), backbone.action_logits(hidden)

  prefix = n_vision + condition_length  # vision tokens + the instruction slot

  def forward(tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
    backbone = current()
    hidden, _ = encode(backbone, tokens)
    return heads(backbone, hidden[:, prefix:])

  if not cached:
    return forward

  def full(tokens: jax.Array) -> tuple[jax.Array, jax.Array, KVCache]:
    """Everything, keeping the keys/values of the prefix; the suffix's logits."""
    backbone = current()
    (hidden, kv), mask = encode(backbone, tokens, return_kv=True)
    cache = KVCache(keys=kv.keys[:, :, :prefix], values=kv.values[:, :, :prefix], mask=mask[:, :prefix])
    return (*heads(backbone, hidden[:, prefix:]), cache)  # cache: [layers, b, V + I, kv_heads, head_dim]

  def suffix(cache: KVCache, suffix_tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Only [I, T) against the stored prefix keys/values (stale: the prefix saw the suffix of its step)."""
    backbone = current()
    hidden = backbone.encode(backbone.embed(suffix_tokens), token_mask[:, condition_length:], prefix_kv=cache)
    return heads(backbone, hidden)

  return CachedForward(full=full, suffix=suffix)


def build_forward(graphdef: nnx.GraphDef, *, cached: bool = False
                  ) -> Callable[[Any, Mapping[str, jax.Array]], Union[ForwardFn, CachedForward]]:
  """``build_forward(state, batch)`` for make_decoder: merges the model from ``state`` inside the trace."""
  return functools.partial(make_forward, graphdef, cached=cached)
