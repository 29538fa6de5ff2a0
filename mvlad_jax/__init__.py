"""mvlad_jax: MVLAD-AD, a masked vision-language-action diffusion planner, in JAX / Flax NNX.

Public API (docs/api.md): ``load_checkpoint(path, *, mesh=None, config=None) -> (config, model)``, the assembled
planner ``MVLAD``, and ``Planner`` / ``EgoState`` (mvlad_jax.planner): plan from raw camera images and the ego state.
"""

__version__ = "0.1.0"


def load_checkpoint(path, *, mesh=None, config=None):
  """Loads a converted or trained checkpoint folder; returns (config, model). See docs/api.md.

  ``mesh``: restore every array straight into its sharding on this mesh; ``config``: replaces the stored config (the
  same parameters, e.g. ``compute_dtype="float32"`` to run a bf16 checkpoint in fp32)."""
  from mvlad_jax.checkpoint import load_checkpoint as _load

  return _load(path, mesh=mesh, config=config)


def __getattr__(name):
  if name == "MVLAD":  # imported on first use, so `import mvlad_jax` stays light
    from mvlad_jax.models.mvlad import MVLAD

    return MVLAD
  if name in ("Planner", "EgoState"):
    from mvlad_jax import planner

    return getattr(planner, name)
  raise AttributeError(f"module 'mvlad_jax' has no attribute {name!r}")
