"""`mvlad plan-memory`: the AOT plan's argument bytes equal the per-device shards of state + batch, counted here from
the shapes and shardings; the JSON line; TPU targets without libtpu fail with one line."""

import importlib.util
import json
import math

import jax
import numpy as np
import pytest

from mvlad_jax.cli import main as mvlad
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.memory_plan import abstract_batch
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import abstract_train_state

from tests.helpers.train import TINY_OVERRIDES, tiny_config

PLAN_OVERRIDES = ("train.trainable=action_rows,projector,camera_embed", "mesh.shape=1,-1,1")


def _shard_bytes(tree) -> int:
  total = 0
  for leaf in jax.tree.leaves(tree):
    shard = leaf.sharding.shard_shape(leaf.shape)
    total += math.prod(shard) * np.dtype(leaf.dtype).itemsize
  return total


def test_cpu_plan_matches_the_shards_of_its_arguments(capsys):
  args = ["plan-memory", "--config", "configs/tiny.py", "--devices", "4", "--json",
          *(f"--config.{o}" for o in TINY_OVERRIDES + PLAN_OVERRIDES)]
  assert mvlad(args) == 0
  out = capsys.readouterr().out.strip().splitlines()
  result = json.loads(out[-1])
  assert "per device" in "\n".join(out[:-1])
  assert result["devices"] == 4 and result["mesh"] == {"data": 1, "fsdp": 4, "tensor": 1}
  assert result["per_device_bytes"] == (result["argument_bytes"] + result["temp_bytes"] + result["output_bytes"]
                                        - result["alias_bytes"])
  # Independent count: every state and batch leaf's shard on one device.
  config = tiny_config(*PLAN_OVERRIDES)
  mesh = make_mesh(config.mesh, jax.devices()[:4])
  _, abstract, _ = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config),
                                        make_optimizer(config.train, 10), mesh, config.mesh.logical_axis_rules)
  state_bytes, batch_bytes = _shard_bytes(abstract), _shard_bytes(abstract_batch(config, mesh))
  assert result["argument_bytes"] == pytest.approx(state_bytes + batch_bytes, rel=0.01)
  # The donated state comes back in place: outputs alias (almost) all of the state's bytes.
  assert result["alias_bytes"] == pytest.approx(state_bytes, rel=0.01)
  assert result["trainable_parameters"] > 0 and result["frozen_parameters"] > 0
  # The step's cost from XLA's cost analysis and the time it implies (train/flops.py), stated with its peak.
  assert result["step_flops"] == pytest.approx(4 * result["per_device_step_flops"]) and result["step_flops"] > 0
  assert result["estimated_step_seconds"] == max(result["compute_seconds"], result["memory_seconds"]) > 0
  assert "H100" in result["peak"] and result["peak_fraction"] == 0.4
  assert "FLOPs/step" in "\n".join(out[:-1]) and "time/step" in "\n".join(out[:-1])


@pytest.mark.skipif(importlib.util.find_spec("libtpu") is not None, reason="libtpu is installed")
def test_tpu_target_without_libtpu_is_one_line_error(capsys):
  code = mvlad(["plan-memory", "--config", "configs/tiny.py", "--devices", "4", "--target", "tpu-v5p"])
  err = capsys.readouterr().err.strip()
  assert code == 2 and len(err.splitlines()) == 1 and ".[tpu]" in err
