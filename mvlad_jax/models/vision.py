"""SigLIP vision tower, mlp2x_gelu projector and the multi-camera encoder, in Flax NNX.

SiglipVisionTower is HF's SiglipVisionModel (without the attention-pooling head) on NHWC pixels in [-1, 1]:
patch embedding (a VALID stride-patch convolution, written as a reshape + einsum; pixels past grid * patch are dropped
exactly as the convolution drops them: 384 px / patch 14 -> a 27 x 27 grid), learned position embeddings, pre-LN
encoder blocks (attention with biases, gelu_tanh MLP), post-layernorm. The encoder layers are stacked along a leading
``layers`` axis and run by ``nnx.scan`` (one compiled layer, remat policy from ``VisionConfig.remat``).

``VisionConfig.feature_layer``: -1 returns the last hidden state after the post-layernorm (HF ``last_hidden_state``);
k >= 1 returns the output of encoder layer k before the post-layernorm (HF ``hidden_states[k]``; LLaDA-V uses k = 26
of 27); only the first k layers are run.

MultiCameraEncoder: images [b, cameras, H, W, 3] -> tower -> average pooling over the patch grid with window
``VisionConfig.pool`` in ceil mode (a window that overhangs the grid averages only its in-grid patches, like torch
``avg_pool2d(ceil_mode=True)``) -> mlp2x_gelu projector (Linear, exact GELU, Linear) -> + learned per-camera embedding.
Token count per camera = ceil(grid / pool) ** 2: at 384 px, patch 14, pool 2 that is 14 x 14 = 196 (the issue's
"~182" is 729 / 4; ceil mode keeps the last row and column of patches, so we implement 196). Camera order is
``VisionConfig.cameras`` (mvlad_jax.data.images.NUSCENES_CAMERAS order), see mvlad_jax.data.images.

Parameters are stored in ``param_dtype``; matmuls run in ``compute_dtype``; LayerNorm statistics and the softmax run in
float32; both modules return float32. Every parameter carries logical axis names (``out_sharding``); built under
``mvlad_jax.sharding.activate(mesh, rules)`` the parameters are sharded at creation, without a mesh they are not.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from mvlad_jax.config import VisionConfig
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.models.attention import attention
from mvlad_jax.models.compute import LAYERS, REMAT_POLICIES
from mvlad_jax.sharding import constrain_batch, sharding_context


def _param(rngs: nnx.Rngs | None, init, shape: Sequence[int], axes: Sequence[str | None], dtype) -> nnx.Param:
  """A parameter of ``shape`` from ``init(key, shape, dtype)`` annotated with logical ``axes``."""
  value = init(rngs.params() if rngs is not None else None, tuple(shape), dtype)
  with sharding_context():
    return nnx.Param(value, out_sharding=tuple(axes))


def _normal(std: float):
  return lambda key, shape, dtype: (std * jax.random.normal(key, shape, jnp.float32)).astype(dtype)


def grid_size(config: VisionConfig) -> int:
  """Patches per side: floor(image_size / patch_size), as HF's VALID convolution gives."""
  return config.image_size // config.patch_size


def tokens_per_camera(config: VisionConfig) -> int:
  """Tokens one camera image contributes after pooling: ceil(grid / pool) ** 2 (196 at 384 px, patch 14, pool 2)."""
  pooled = -(-grid_size(config) // max(config.pool, 1))
  return pooled * pooled


def validate_vision_config(config: VisionConfig) -> None:
  """Raises ConfigError for a vision config the tower cannot be built from."""
  if config.patch_size < 1 or grid_size(config) < 1:
    raise ConfigError(f"vision.image_size {config.image_size} is smaller than vision.patch_size {config.patch_size}")
  if config.hidden_size % config.num_heads:
    raise ConfigError(f"vision.hidden_size {config.hidden_size} is not divisible by vision.num_heads {config.num_heads}")
  if config.feature_layer != -1 and not 1 <= config.feature_layer <= config.num_layers:
    raise ConfigError(
        f"vision.feature_layer {config.feature_layer} must be -1 or in 1..vision.num_layers ({config.num_layers})")


def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
  """LayerNorm over the last axis with float32 statistics (biased variance, eps inside the sqrt); returns x's dtype."""
  x32 = x.astype(jnp.float32)
  mean = x32.mean(-1, keepdims=True)
  var = jnp.square(x32 - mean).mean(-1, keepdims=True)
  y = (x32 - mean) * jax.lax.rsqrt(var + eps)
  return (y * scale.astype(jnp.float32) + bias.astype(jnp.float32)).astype(x.dtype)


class LayerNorm(nnx.Module):
  """LayerNorm parameters ``scale`` and ``bias`` [*stack, dim]; norm vectors are replicated."""

  def __init__(self, dim: int, *, stack: tuple[int, ...] = (), dtype=jnp.float32, rngs: nnx.Rngs | None = None):
    axes = ("layers",) * len(stack) + (None,)
    self.scale = _param(rngs, nnx.initializers.ones, (*stack, dim), axes, dtype)
    self.bias = _param(rngs, nnx.initializers.zeros, (*stack, dim), axes, dtype)

  def __call__(self, x: jax.Array, eps: float) -> jax.Array:
    return layer_norm(x, self.scale[...], self.bias[...], eps)


class Dense(nnx.Module):
  """A linear map with bias: ``kernel`` [*stack, in, out] (x @ kernel, the transpose of torch's weight), ``bias``."""

  def __init__(self, in_features: int, out_features: int, axes: tuple[str | None, str | None], *,
               stack: tuple[int, ...] = (), dtype=jnp.float32, std: float = 0.02, rngs: nnx.Rngs):
    lead = ("layers",) * len(stack)
    self.kernel = _param(rngs, _normal(std), (*stack, in_features, out_features), lead + axes, dtype)
    self.bias = _param(rngs, nnx.initializers.zeros, (*stack, out_features), lead + axes[1:], dtype)

  def __call__(self, x: jax.Array, compute_dtype=jnp.float32) -> jax.Array:
    """x @ kernel + bias with the matmul in ``compute_dtype`` and float32 accumulation; returns compute_dtype."""
    y = jnp.einsum("...i,io->...o", constrain_batch(x.astype(compute_dtype)), self.kernel[...].astype(compute_dtype),
                   preferred_element_type=jnp.float32)
    return (y + self.bias[...].astype(jnp.float32)).astype(compute_dtype)


class EncoderLayers(nnx.Module):
  """``num_layers`` pre-LN SigLIP encoder blocks with their parameters stacked on a leading ``layers`` axis, run
  by ``nnx.scan`` one layer at a time (as LLaDA's blocks: ``block`` sees one layer's slice of every parameter).

  The stack is drawn whole (one normal draw per [layers, in, out] kernel), so a seed gives the weights it always
  gave."""

  def __init__(self, config: VisionConfig, *, rngs: nnx.Rngs):
    d, f, stack = config.hidden_size, config.intermediate_size, (config.num_layers,)
    dtype = jnp.dtype(config.param_dtype)
    self.norm1 = LayerNorm(d, stack=stack, dtype=dtype)
    self.query = Dense(d, d, ("vision_embed", "vision_heads"), stack=stack, dtype=dtype, rngs=rngs)
    self.key = Dense(d, d, ("vision_embed", "vision_heads"), stack=stack, dtype=dtype, rngs=rngs)
    self.value = Dense(d, d, ("vision_embed", "vision_heads"), stack=stack, dtype=dtype, rngs=rngs)
    self.out = Dense(d, d, ("vision_heads", "vision_embed"), stack=stack, dtype=dtype, rngs=rngs)
    self.norm2 = LayerNorm(d, stack=stack, dtype=dtype)
    self.fc1 = Dense(d, f, ("vision_embed", "vision_mlp"), stack=stack, dtype=dtype, rngs=rngs)
    self.fc2 = Dense(f, d, ("vision_mlp", "vision_embed"), stack=stack, dtype=dtype, rngs=rngs)
    self.num_layers = config.num_layers
    self.num_heads = config.num_heads
    self.eps = config.layer_norm_eps
    self.compute_dtype = jnp.dtype(config.compute_dtype)
    self.remat = config.remat

  def block(self, x: jax.Array) -> jax.Array:
    """One SigLIP block (this module holding one layer) on x [b, n, d]: x + attn(ln1(x)), then
    + fc2(gelu_tanh(fc1(ln2(x))))."""
    b, n, d = x.shape
    heads, compute_dtype = self.num_heads, self.compute_dtype
    h = self.norm1(x, self.eps)
    q = self.query(h, compute_dtype).reshape(b, n, heads, d // heads)
    k = self.key(h, compute_dtype).reshape(b, n, heads, d // heads)
    v = self.value(h, compute_dtype).reshape(b, n, heads, d // heads)
    attended = attention(q, k, v)  # [b, n, heads, head_dim]
    x = x + self.out(attended.reshape(b, n, d), compute_dtype).astype(x.dtype)
    h = jax.nn.gelu(self.fc1(self.norm2(x, self.eps), compute_dtype), approximate=True)
    return x + self.fc2(h, compute_dtype).astype(x.dtype)

  def __call__(self, x: jax.Array, num_layers: int) -> jax.Array:
    """Runs the first ``num_layers`` blocks on x [b, tokens, d] (compute dtype)."""
    layers = self
    if num_layers != self.num_layers:  # LLaDA-V's feature layer: the first k layers only
      graphdef, state = nnx.split(self)
      layers = nnx.merge(graphdef, jax.tree.map(lambda w: w[:num_layers], state))

    def layer(one: EncoderLayers, h: jax.Array) -> jax.Array:
      return one.block(h)

    if self.remat != "none":
      layer = nnx.remat(layer, policy=REMAT_POLICIES[self.remat])
    return nnx.scan(layer, in_axes=(0, nnx.Carry), out_axes=nnx.Carry, transform_metadata=LAYERS)(layers, x)


class SiglipVisionTower(nnx.Module):
  """SigLIP ViT: pixels float32 [b, H, W, C] in [-1, 1] -> float32 [b, grid * grid, hidden] (see module docstring)."""

  def __init__(self, config: VisionConfig, *, rngs: nnx.Rngs):
    validate_vision_config(config)
    self.config = config
    p, c, d = config.patch_size, config.num_channels, config.hidden_size
    dtype = jnp.dtype(config.param_dtype)
    # kernel [patch, patch, channels, hidden] = torch conv weight [hidden, channels, patch, patch] transposed.
    self.patch_kernel = _param(rngs, _normal(1.0 / math.sqrt(p * p * c)), (p, p, c, d),
                               (None, None, None, "vision_embed"), dtype)
    self.patch_bias = _param(rngs, nnx.initializers.zeros, (d,), ("vision_embed",), dtype)
    self.position_embed = _param(rngs, _normal(0.02), (grid_size(config) ** 2, d), (None, "vision_embed"), dtype)
    self.encoder = EncoderLayers(config, rngs=rngs)
    self.post_norm = LayerNorm(d, dtype=dtype)

  def __call__(self, pixels: jax.Array) -> jax.Array:
    cfg = self.config
    want = (cfg.image_size, cfg.image_size, cfg.num_channels)
    if len(pixels.shape) != 4 or tuple(pixels.shape[1:]) != want:  # a DataError, not a shape error deep inside
      raise DataError(f"vision tower expects pixels [batch, {want[0]}, {want[1]}, {want[2]}] (NHWC), "
                      f"got shape {tuple(pixels.shape)}")
    compute_dtype = jnp.dtype(cfg.compute_dtype)
    b, p, g = pixels.shape[0], cfg.patch_size, grid_size(cfg)
    patches = pixels[:, :g * p, :g * p, :].reshape(b, g, p, g, p, cfg.num_channels)  # [b, gy, py, gx, px, c]
    x = jnp.einsum("bypxqc,pqcd->byxd", patches.astype(compute_dtype), self.patch_kernel[...].astype(compute_dtype),
                   preferred_element_type=jnp.float32)
    x = x.reshape(b, g * g, cfg.hidden_size) + self.patch_bias[...].astype(jnp.float32)
    x = (x + self.position_embed[...].astype(jnp.float32)).astype(compute_dtype)  # [b, tokens, hidden]
    if cfg.feature_layer == -1:
      x = self.encoder(x, cfg.num_layers)
      x = self.post_norm(x, cfg.layer_norm_eps)
    else:
      x = self.encoder(x, cfg.feature_layer)
    return x.astype(jnp.float32)


def average_pool_grid(features: jax.Array, grid: int, pool: int) -> jax.Array:
  """Ceil-mode average pooling of tokens [b, grid * grid, d] over the grid -> [b, ceil(grid/pool) ** 2, d].

  Windows that overhang the grid average only their in-grid tokens (torch avg_pool2d(ceil_mode=True)).
  """
  if pool == 1:
    return features
  b, _, d = features.shape
  pooled = -(-grid // pool)
  pad = pooled * pool - grid
  x = features.astype(jnp.float32).reshape(b, grid, grid, d)
  x = jnp.pad(x, ((0, 0), (0, pad), (0, pad), (0, 0)))
  sums = x.reshape(b, pooled, pool, pooled, pool, d).sum(axis=(2, 4))
  counts = jnp.minimum(pool, grid - jnp.arange(pooled) * pool).astype(jnp.float32)  # in-grid rows per window
  sums = sums / (counts[:, None] * counts[None, :])[None, :, :, None]
  return sums.reshape(b, pooled * pooled, d)


class Projector(nnx.Module):
  """mlp2x_gelu: Linear(hidden -> projector_hidden), exact GELU, Linear(-> d_model); LLaDA-V's mm_projector.{0,2}."""

  def __init__(self, config: VisionConfig, d_model: int, *, rngs: nnx.Rngs):
    dtype = jnp.dtype(config.param_dtype)
    h = config.projector_hidden_size
    self.fc1 = Dense(config.hidden_size, h, ("vision_embed", "vision_mlp"), dtype=dtype, rngs=rngs)
    self.fc2 = Dense(h, d_model, ("vision_mlp", "embed"), dtype=dtype, rngs=rngs)
    self.compute_dtype = jnp.dtype(config.compute_dtype)

  def __call__(self, x: jax.Array) -> jax.Array:
    """x [..., hidden] -> float32 [..., d_model]."""
    h = jax.nn.gelu(self.fc1(x, self.compute_dtype).astype(jnp.float32), approximate=False)
    return self.fc2(h, self.compute_dtype).astype(jnp.float32)


class MultiCameraEncoder(nnx.Module):
  """images float32 [b, cameras, H, W, 3] in [-1, 1] -> float32 [b, cameras * tokens_per_camera, d_model].

  Tokens are camera-major: camera 0's pooled grid (row-major), then camera 1's, ... in ``config.cameras`` order.
  """

  def __init__(self, config: VisionConfig, d_model: int, *, rngs: nnx.Rngs):
    from mvlad_jax.data.images import validate_camera_config

    validate_camera_config(config.cameras)
    self.config = config
    self.tower = SiglipVisionTower(config, rngs=rngs)
    self.projector = Projector(config, d_model, rngs=rngs)
    self.camera_embed = _param(rngs, _normal(0.02), (len(config.cameras), d_model), ("cameras", "embed"),
                               jnp.dtype(config.param_dtype))

  @property
  def num_tokens(self) -> int:
    return len(self.config.cameras) * tokens_per_camera(self.config)

  def __call__(self, images: jax.Array) -> jax.Array:
    cfg = self.config
    cams = len(cfg.cameras)
    if len(images.shape) != 5 or images.shape[1] != cams:
      raise DataError(f"multi-camera encoder expects images [batch, {cams} cameras ({', '.join(cfg.cameras)}), "
                      f"{cfg.image_size}, {cfg.image_size}, {cfg.num_channels}], got shape {tuple(images.shape)}")
    b = images.shape[0]
    pixels = images.reshape(b * cams, *images.shape[2:])
    features = self.tower(pixels)  # [b * cams, grid * grid, hidden]
    features = average_pool_grid(features, grid_size(cfg), cfg.pool)  # [b * cams, tokens_per_camera, hidden]
    tokens = self.projector(features)  # [b * cams, tokens_per_camera, d_model]
    tokens = tokens.reshape(b, cams, -1, tokens.shape[-1]) + self.camera_embed[...].astype(jnp.float32)[None, :, None]
    return tokens.reshape(b, -1, tokens.shape[-1])
