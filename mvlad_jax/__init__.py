"""mvlad_jax: MVLAD-AD, a masked vision-language-action diffusion planner, in JAX / Flax NNX.

Public API (docs/api.md): ``load_checkpoint(path) -> (config, model)``.
"""

__version__ = "0.1.0"


def load_checkpoint(path):
  """Loads a converted or trained checkpoint folder; returns (config, model). See docs/api.md."""
  from mvlad_jax.checkpoint import load_checkpoint as _load

  return _load(path)
