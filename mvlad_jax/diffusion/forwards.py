"""Forward functions of the LLaDA backbone in the decoder's form (mvlad_jax.diffusion.decode).

The decoder sees ``forward(tokens int32 [b, T]) -> (text_logits [b, T, V_text], action_logits [b, T, V_action])``
over the token region, or a ``CachedForward`` for the Fast-dLLM prefix cache. These builders close over a batch's
attention mask; ``llada_build_forward`` gives the ``build_forward(state, batch)`` that make_decoder wants, so the
weights are a jit argument (one compile for any weights of the same shapes).
"""

from __future__ import annotations

from typing import Any, Callable, Union

import jax
from flax import nnx

from mvlad_jax.diffusion.decode import CachedForward, ForwardFn
from mvlad_jax.models.llada import LLaDA, KVCache


def _pure(model: LLaDA) -> Callable[[], LLaDA]:
  """The model as (graphdef, state), re-merged at each call: nnx transforms inside the backbone (scan) then run at
  the trace level of the caller (e.g. the decoder's while_loop body), not the level the module was made at."""
  graphdef, state = nnx.split(model)
  return lambda: nnx.merge(graphdef, state, copy=True)


def llada_forward(model: LLaDA, attention_mask: jax.Array | None, logits_from: int = 0) -> ForwardFn:
  """Exact logits of positions [logits_from, T) of the token region; attention_mask bool [b, T] (None = all)."""
  current = _pure(model)

  def forward(tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
    model = current()
    hidden = model.encode(model.embed(tokens), attention_mask)[:, logits_from:]  # float32 [b, T - from, d]
    return model.text_logits(hidden), model.action_logits(hidden)

  return forward


def llada_cached_forward(model: LLaDA, attention_mask: jax.Array | None, condition_length: int) -> CachedForward:
  """The prefix-cache pair: ``full`` runs everything, keeps the keys/values of positions [0, condition_length) and
  returns the suffix's logits; ``suffix`` runs only [condition_length, T) against them (stale: the prefix saw the suffix of the first step)."""
  current = _pure(model)

  def full(tokens: jax.Array) -> tuple[jax.Array, jax.Array, KVCache]:
    model = current()
    mask = attention_mask
    if mask is None:
      mask = jax.numpy.ones(tokens.shape, bool)
    hidden, kv = model.encode(model.embed(tokens), mask, return_kv=True)
    cache = KVCache(keys=kv.keys[:, :, :condition_length], values=kv.values[:, :, :condition_length],
                    mask=mask[:, :condition_length])  # [layers, b, I, kv_heads, head_dim]
    hidden = hidden[:, condition_length:]  # logits of the suffix only
    return model.text_logits(hidden), model.action_logits(hidden), cache

  def suffix(cache: KVCache, suffix_tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
    model = current()
    mask = None if attention_mask is None else attention_mask[:, condition_length:]
    hidden = model.encode(model.embed(suffix_tokens), mask, prefix_kv=cache)  # [b, T - I, d]
    return model.text_logits(hidden), model.action_logits(hidden)

  return CachedForward(full=full, suffix=suffix)


def llada_build_forward(graphdef: nnx.GraphDef, condition_length: int, *, cached: bool = False) -> Callable[[Any, dict], Union[ForwardFn, CachedForward]]:
  """``build_forward(state, batch)`` for make_decoder: merges the model from ``state`` inside the trace."""

  def build_forward(state: Any, batch: dict) -> Union[ForwardFn, CachedForward]:
    model = nnx.merge(graphdef, state)
    mask = batch.get("attention_mask")
    if cached:
      return llada_cached_forward(model, mask, condition_length)
    return llada_forward(model, mask, condition_length)

  return build_forward
