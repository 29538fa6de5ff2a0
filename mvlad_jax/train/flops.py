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
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.models.vision import grid_size

# Dense bf16 peak FLOP/s per device (vendor figures).
PEAK_FLOPS = {
    "tpu v5p": 459e12, "tpu v5 lite": 197e12, "tpu v5e": 197e12, "tpu v6 lite": 918e12, "tpu v6e": 918e12,
    "tpu v4": 275e12, "h100": 989e12, "h200": 989e12, "a100": 312e12,
}


def vision_layers(vision) -> int:
  """The vision tower layers that run: all of them (feature_layer -1), else the first feature_layer."""
  return vision.num_layers if vision.feature_layer == -1 else vision.feature_layer


def step_flops(config: Config, token_region_length: int) -> float:
  """Model FLOPs of one optimiser step (the whole global batch)."""
  from mvlad_jax.models.mvlad import num_vision_tokens
  m, batch = config.model, config.train.global_batch_size
  sequence = num_vision_tokens(config) + token_region_length
  # The matmul weights of the backbone's blocks (embedding lookups excluded, the head counted below).
  kv = m.num_kv_heads * m.head_dim
  weights = m.num_layers * (m.d_model * m.d_model * 2 + m.d_model * kv * 2 + 3 * m.d_model * m.mlp_hidden_size)
  per_weight = 6.0 if "backbone" in config.train.trainable else 4.0
  flops = batch * sequence * per_weight * weights
  flops += batch * sequence * 3 * 4.0 * m.num_layers * sequence * m.d_model  # attention fwd + bwd
  targets = SequenceLayout.from_config(config).num_targets  # actions + the reasoning slot (stage 2 only)
  flops += batch * targets * 6.0 * m.d_model * (m.vocab_size + m.extra_vocab_size)  # heads at targets only
  if config.vision.enabled:
    v = config.vision
    images = batch * len(v.cameras)
    weights = vision_layers(v) * (4 * v.hidden_size ** 2 + 2 * v.hidden_size * v.intermediate_size)
    flops += images * grid_size(v) ** 2 * (6.0 if "vision" in config.train.trainable else 2.0) * weights
    flops += images * (sequence - token_region_length) // len(v.cameras) * 6.0 * (
        v.hidden_size * v.projector_hidden_size + v.projector_hidden_size * m.d_model)
  return float(flops)


def device_peak_flops(device: jax.Device | None = None) -> float | None:
  """Vendor peak FLOP/s of ``device`` (None when unknown, e.g. on a CPU)."""
  kind = (device or jax.devices()[0]).device_kind.lower()
  return next((peak for name, peak in PEAK_FLOPS.items() if name in kind), None)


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


# ----------------------------------------------------------------------------------------------------------------------
# The compiled step's own cost (XLA cost analysis) and the time it implies on a target. `mvlad plan-memory` and
# `mvlad train --dry-run` both report these (mvlad_jax.train.memory_plan.plan).

# Per-chip peak dense bf16 FLOP/s and HBM bandwidth (bytes/s) of each plan-memory target (vendor figures). The cpu
# target plans for GPUs (memory_plan's docstring), so it is costed on the paper's GPU, the H100 SXM.
TARGET_PEAKS = {
    "cpu": ("NVIDIA H100 SXM (the paper's GPU; the cpu target plans for GPUs)", 989e12, 3.35e12),
    "tpu-v5p": ("TPU v5p", 459e12, 2.765e12),
    "tpu-v5e": ("TPU v5e", 197e12, 0.819e12),
    "tpu-v6e": ("TPU v6e", 918e12, 1.64e12),
}
# The share of peak a well-tuned LoRA step reaches (an assumption, stated with every estimate; MFU of 30-50% is what
# large dense training steps reach on these chips).
ESTIMATE_FRACTION = 0.4


def compiled_cost(compiled) -> dict[str, float]:
  """{"flops", "bytes_accessed"} of one device's program from XLA's cost analysis of a compiled step."""
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0] if analysis else {}
  analysis = analysis or {}
  return {"flops": float(analysis.get("flops", 0.0)), "bytes_accessed": float(analysis.get("bytes accessed", 0.0))}


def _unrolled_variant(config: Config, backbone_layers: int, vision_layers: int) -> Config:
  """``config`` with so few layers that every layer is compiled out (no loop), for the cost analysis."""
  import dataclasses

  model = dataclasses.replace(config.model, num_layers=backbone_layers, scan_layers=False, attention_query_chunk=0)
  vision = config.vision
  if vision.enabled:
    vision = dataclasses.replace(vision, num_layers=vision_layers,
                                 feature_layer=-1 if vision.feature_layer == -1 else vision_layers)
  return dataclasses.replace(config, model=model, vision=vision)


def step_cost(config: Config, compile_step) -> dict[str, float]:
  """Per-device FLOPs and bytes accessed of one train step of ``config``, from XLA's cost analysis.

  XLA's cost analysis counts a while loop's body once, whatever its trip count, so a step whose 32 backbone and 26
  vision layers run under lax.scan would be costed as one layer of each. Instead the step is compiled with every
  loop unrolled at 1 and 2 layers (backbone and vision tower apart) and the per-layer cost extrapolated linearly:
  cost = c(1, 1) + (L_backbone - 1) * [c(2, 1) - c(1, 1)] + (L_vision - 1) * [c(1, 2) - c(1, 1)]. The figures
  include what the compiled program really does (remat recomputation, the optimiser update); ``compile_step(config)``
  returns the compiled step for the plan's devices.
  """
  backbone = config.model.num_layers
  vision = vision_layers(config.vision) if config.vision.enabled else 1
  scan = jax.lax.scan

  def unrolled_scan(*args, **kwargs):
    kwargs["unroll"] = True
    return scan(*args, **kwargs)

  jax.lax.scan = unrolled_scan  # the vision tower's jax.lax.scan, compiled out for these small variants only
  try:
    base = compiled_cost(compile_step(_unrolled_variant(config, 1, 1)))
    more_backbone = compiled_cost(compile_step(_unrolled_variant(config, 2, 1)))
    more_vision = compiled_cost(compile_step(_unrolled_variant(config, 1, 2))) if config.vision.enabled else base
  finally:
    jax.lax.scan = scan
  return {key: base[key] + (backbone - 1) * (more_backbone[key] - base[key])
          + (vision - 1) * (more_vision[key] - base[key]) for key in base}


def step_time_estimate(per_device_flops: float, per_device_bytes: float, target: str,
                       fraction: float = ESTIMATE_FRACTION) -> dict[str, object]:
  """Seconds per step on ``target`` at ``fraction`` of its peak: the larger of the compute time and the memory
  traffic time (roofline), each at that fraction of the chip's peak FLOP/s and HBM bandwidth."""
  name, peak, bandwidth = TARGET_PEAKS[target]
  compute = per_device_flops / (fraction * peak)
  memory = per_device_bytes / (fraction * bandwidth)
  return {"estimated_step_seconds": max(compute, memory), "compute_seconds": compute, "memory_seconds": memory,
          "peak": name, "peak_flops": peak, "peak_bandwidth": bandwidth, "peak_fraction": fraction}
