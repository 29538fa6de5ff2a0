"""No replicated LoRA state on the 8B mesh: with the shipped 8B rules (configs/llada8b.py fsdp_mesh) on a
4-device FSDP mesh, every LoRA factor and both of its Adam moments are split over "fsdp" (tiny shapes, same rules)."""

import dataclasses
import importlib.util
import math

import jax
from jax.sharding import PartitionSpec

from mvlad_jax.models.lora import LORA_TARGETS
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import logical_to_spec, make_mesh
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import abstract_train_state

from tests.helpers.train import tiny_config


def _fsdp_mesh_config():
  spec = importlib.util.spec_from_file_location("_stage1", "configs/llada8b.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.fsdp_mesh()


def test_every_lora_factor_and_adam_moment_is_split_over_fsdp():
  mesh_config = dataclasses.replace(_fsdp_mesh_config(), shape=(1, 4, 1))
  config = dataclasses.replace(tiny_config(f"lora.targets={','.join(LORA_TARGETS)}", "lora.rank=8"),
                               mesh=mesh_config)
  mesh = make_mesh(config.mesh, jax.devices()[:4])
  _, abstract, shardings = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config),
                                                make_optimizer(config.train, 10), mesh, mesh_config.logical_axis_rules)
  factors = {}
  for path, leaf in jax.tree_util.tree_leaves_with_path(abstract):
    keys = [str(getattr(k, "key", getattr(k, "name", k))) for k in path]
    if keys[-1] in ("lora_a", "lora_b"):
      factors[tuple(keys)] = leaf
  # params + Adam mu + nu, for an a and a b of each of the seven projections
  assert len(factors) == 3 * 2 * len(LORA_TARGETS), sorted(factors)
  for keys, leaf in factors.items():
    assert "fsdp" in jax.tree.leaves(tuple(leaf.sharding.spec)), (keys, leaf.sharding.spec)
    assert math.prod(leaf.sharding.shard_shape(leaf.shape)) * 4 == math.prod(leaf.shape), keys
  # The frozen kernels keep their FSDP split too (the two LoRA rank names do not take "fsdp" from them).
  for path, sharding in jax.tree_util.tree_leaves_with_path(shardings.frozen):
    name = jax.tree_util.keystr(path)
    if name.endswith("['kernel']") and "['layers']" in name:
      assert "fsdp" in jax.tree.leaves(tuple(sharding.spec)), name


def test_a_dim_the_mesh_axis_does_not_divide_stays_replicated():
  mesh = make_mesh(dataclasses.replace(_fsdp_mesh_config(), shape=(1, 4, 1)), jax.devices()[:4])
  rules = _fsdp_mesh_config().logical_axis_rules
  assert logical_to_spec(("layers", "lora_rank", "heads", "kv"), rules, (2, 8, 4, 16), mesh) == \
      PartitionSpec(None, "fsdp", "tensor", None)
  assert logical_to_spec(("layers", "lora_rank", "heads", "kv"), rules, (2, 6, 4, 16), mesh) == \
      PartitionSpec(None, None, "tensor", None)
  assert logical_to_spec(("embed", "lora"), rules, (64, 8), mesh) == PartitionSpec("fsdp", None)
  assert logical_to_spec(("embed", "embed"), rules) == PartitionSpec("fsdp", None)
