"""mvlad_jax: MVLAD-AD, a masked vision-language-action diffusion planner, in JAX / Flax NNX.

Public API (docs/api.md): ``load_checkpoint(path, *, mesh=None, config=None) -> (config, model)``, the assembled
planner ``MVLAD``, and ``Planner`` / ``EgoState`` (mvlad_jax.planner): plan from raw camera images and the ego state.
"""

import importlib

__version__ = "0.1.0"

# The public names and their modules, imported on first use so that `import mvlad_jax` stays light.
_PUBLIC = {"load_checkpoint": "mvlad_jax.checkpoint", "MVLAD": "mvlad_jax.models.mvlad",
           "Planner": "mvlad_jax.planner", "EgoState": "mvlad_jax.planner"}


def __getattr__(name):
  if name in _PUBLIC:
    return getattr(importlib.import_module(_PUBLIC[name]), name)
  raise AttributeError(f"module 'mvlad_jax' has no attribute {name!r}")
