"""FLOP counts of a train step (for tokens/s and MFU) and per-device peak FLOP/s.

Model FLOPs per token follow PaLM's accounting: 2 per weight for the forward matmuls, 2 more for the backward pass
through the activations, and 2 more for the weight gradients only where the weights train; attention adds
4 * layers * sequence * d_model per token forward (QK^T and AV), doubled for the backward. Recomputation (remat) is not
counted, so MFU is the share of peak spent on the model's own arithmetic.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from mvlad_jax.config import Config
from mvlad_jax.models.vision import grid_size

# Dense bf16 peak FLOP/s per device (vendor figures).
PEAK_FLOPS = {
    "tpu v5p": 459e12, "tpu v5 lite": 197e12, "tpu v5e": 197e12, "tpu v6 lite": 918e12, "tpu v6e": 918e12,
    "tpu v4": 275e12, "h100": 989e12, "h200": 989e12, "a100": 312e12,
}


def backbone_weights(config: Config) -> int:
  """Matmul weights of the backbone's blocks (embedding lookups excluded, the head counted separately)."""
  m = config.model
  kv = m.num_kv_heads * m.head_dim
  per_layer = m.d_model * m.d_model * 2 + m.d_model * kv * 2 + 3 * m.d_model * m.mlp_hidden_size
  return m.num_layers * per_layer


def vision_weights(config: Config) -> int:
  v = config.vision
  layers = v.num_layers if v.feature_layer == -1 else v.feature_layer
  return layers * (4 * v.hidden_size ** 2 + 2 * v.hidden_size * v.intermediate_size)


def step_flops(config: Config, token_region_length: int) -> float:
  """Model FLOPs of one optimiser step (the whole global batch)."""
  from mvlad_jax.models.mvlad import num_vision_tokens
  m, batch = config.model, config.train.global_batch_size
  sequence = num_vision_tokens(config) + token_region_length
  backbone_trains = "backbone" in config.train.trainable
  per_weight = 6.0 if backbone_trains else 4.0
  flops = batch * sequence * per_weight * backbone_weights(config)
  flops += batch * sequence * 3 * 4.0 * m.num_layers * sequence * m.d_model  # attention fwd + bwd
  targets = config.action.num_waypoints + (config.data.max_reasoning_tokens if config.train.stage == 2 else 0)
  flops += batch * targets * 6.0 * m.d_model * (m.vocab_size + m.extra_vocab_size)  # heads at targets only
  if config.vision.enabled:
    v = config.vision
    images = batch * len(v.cameras)
    vision_trains = "vision" in config.train.trainable
    flops += images * grid_size(v) ** 2 * (6.0 if vision_trains else 2.0) * vision_weights(config)
    flops += images * (sequence - token_region_length) // len(v.cameras) * 6.0 * (
        v.hidden_size * v.projector_hidden_size + v.projector_hidden_size * m.d_model)
  return float(flops)


def device_peak_flops(device: jax.Device | None = None) -> float | None:
  """Vendor peak FLOP/s of ``device`` (None when unknown, e.g. on a CPU)."""
  device = device or jax.devices()[0]
  kind = device.device_kind.lower()
  for name, peak in PEAK_FLOPS.items():
    if name in kind:
      return peak
  return None


def measure_matmul_peak(size: int = 1024, dtype=jnp.float32, seconds: float = 0.5, device=None) -> float:
  """FLOP/s of a square matmul on one device, timed for about ``seconds`` (the practical peak on CPUs)."""
  device = device or jax.devices()[0]
  a = jax.device_put(jnp.ones((size, size), dtype), device)
  f = jax.jit(lambda x: x @ x)
  f(a).block_until_ready()
  count, start = 0, time.perf_counter()
  while True:
    f(a).block_until_ready()
    count += 1
    elapsed = time.perf_counter() - start
    if elapsed >= seconds:
      return 2.0 * size ** 3 * count / elapsed
